"""``onboard evaluate-search``: JSON shape on a tiny run, and determinism from the seed."""

import json

import pytest

from onboard.cli import main
from onboard.commands import evaluate_search as es

KEYS = {
    "planner",
    "maps",
    "error_m_median",
    "error_m_p90",
    "time_to_10m_s_median",
    "plan_ms_median",
}


def run_json(capsys, *extra):
    assert (
        main(
            [
                "evaluate-search",
                "--searches",
                "2",
                "--steps",
                "6",
                "--processes",
                "1",
                "--json",
                *extra,
            ]
        )
        == 0
    )
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.strip()]
    return [json.loads(ln) for ln in lines]


def test_json_shape_both_modalities(capsys):
    tables = run_json(capsys, "--seed", "3", "--steps", "4")
    assert [t["modality"] for t in tables] == ["bearing", "fov"]
    for t in tables:
        assert set(t) == {"modality", "rows"}
        assert [(r["planner"], r["maps"]) for r in t["rows"]] == list(es.ROWS)
        for r in t["rows"]:
            assert set(r) == KEYS
            if r["maps"] != "network":  # network rows are null until checkpoints exist
                assert all(isinstance(r[k], float) for k in KEYS - {"planner", "maps"})
                assert 0.0 < r["time_to_10m_s_median"] <= 4.0


def test_deterministic_from_seed(capsys):
    a = run_json(capsys, "--modality", "fov", "--seed", "5")
    b = run_json(capsys, "--modality", "fov", "--seed", "5")
    strip = lambda t: [{k: v for k, v in r.items() if k != "plan_ms_median"} for r in t["rows"]]  # noqa: E731
    assert strip(a[0]) == strip(b[0])


def test_scenarios_shared_and_seeded():
    from onboard.geometry import Grid

    g = Grid()
    assert es.scenario(g, 1, 4) == es.scenario(g, 1, 4)
    assert es.scenario(g, 1, 4) != es.scenario(g, 2, 4)


def test_report_writes_markdown_and_png(tmp_path, capsys):
    assert (
        main(
            [
                "evaluate-search",
                "--searches",
                "1",
                "--steps",
                "4",
                "--processes",
                "1",
                "--modality",
                "fov",
                "--report",
                str(tmp_path),
            ]
        )
        == 0
    )
    assert "| planner | maps |" in (tmp_path / "search.md").read_text()
    assert (tmp_path / "trajectories_fov.png").stat().st_size > 1000


def test_bad_planner_option():
    with pytest.raises(ValueError, match="KEY=VALUE"):
        es.parse_options(["horizon"])


@pytest.mark.parametrize("symmetry", ["d4", "none"])
def test_network_rows_follow_the_configs_maps_symmetry(tmp_path, symmetry):
    path = tmp_path / "c.yaml"
    path.write_text(f"maps: {{symmetry: {symmetry}}}\n")
    key = ("bearing", "ergodic", "network", "mutual", (), str(path))
    try:
        _, _, mapper, _ = es._setup(key)
    finally:
        es._CACHE.pop(key, None)
    assert mapper.symmetry == symmetry
