"""The packages' dependencies point one way, and the companion runtime loads no torch."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("onboard", "sim_bridge", "models")
# Who may import whom: the simulator and the training code sit on the service, never under it.
ALLOWED = {"onboard": set(), "sim_bridge": {"onboard"}, "models": {"onboard"}}


def imports_of(package: str) -> dict[str, set[str]]:
    """Top-level packages of this project each module of ``package`` imports (at any depth)."""
    out = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        names = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module.split(".")[0])
        out[str(path.relative_to(ROOT))] = (names & set(PACKAGES)) - {package}
    return out


def test_dependencies_point_one_way():
    bad = [f"{module} imports {other}"
           for package in PACKAGES
           for module, others in imports_of(package).items()
           for other in sorted(others - ALLOWED[package])]  # fmt: skip
    assert not bad, bad


def test_no_cycle_between_packages():
    edges = {p: set().union(*imports_of(p).values()) for p in PACKAGES}

    def reaches(a, b, seen=()):
        return any(c == b or (c not in seen and reaches(c, b, (*seen, c))) for c in edges[a])

    assert not [p for p in PACKAGES if reaches(p, p)]


def test_the_runtime_loads_no_torch():
    code = """
import sys
from onboard.config import Config
from onboard.mappers import NetworkMapper
from onboard.examples import example_belief
import onboard.service, onboard.replay, onboard.cli, sim_bridge.cli
cfg = Config()
for modality, metric in (("bearing", "fisher"), ("fov", "mutual")):
    m = NetworkMapper(cfg.grid_geometry, cfg.sensor_for(modality), metric)
    b = example_belief(cfg.grid_geometry)
    m.map(b), m.coefficients(b)
print(sorted(k for k in sys.modules if k.split(".")[0] in ("torch", "models")))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout


def module_graph() -> dict[str, set[str]]:
    """Project module -> the project modules it imports (at any depth in the file)."""
    names = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            mod = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            names[mod.removesuffix(".__init__")] = path
    graph = {}
    for mod, path in names.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            deps |= {t for t in targets if t in names and t != mod}
        graph[mod] = deps
    return graph


def test_no_two_modules_import_each_other():
    g = module_graph()
    mutual = sorted({tuple(sorted((a, b))) for a, deps in g.items() for b in deps
                     if a in g.get(b, ()) and not (a.startswith(b + ".") or b.startswith(a + "."))})
    assert not mutual, mutual
