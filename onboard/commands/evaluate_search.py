"""``onboard evaluate-search``: which planner finds the emitter fastest, by simulation.

For each planner x map provider (lawnmower; greedy one-step MI; ergodic with exact maps; ergodic
with network maps) the same seeded emitter positions, starts and measurement noise are flown for
a fixed budget (default 150 steps of 1 s at 5 m/s, a measurement per step). Reported per row:
median and 90th-percentile localisation error (belief mean to emitter) at the end, median time
until the 90 % radius first falls below 10 m (the budget when it never does), and the median
planning time per replan (map coefficients included).

``--json`` prints one object per modality, one per line:
``{"modality": ..., "rows": [{"planner", "maps", "error_m_median", "error_m_p90",
"time_to_10m_s_median", "plan_ms_median"}, ...]}``. A row whose maps are unavailable (no
network checkpoint) has null values; the reason goes to stderr and into the report.
"""

from __future__ import annotations

import argparse
import logging

HELP = "benchmark planners (lawnmower, greedy, ergodic x exact/network maps) by simulated search"

log = logging.getLogger(__name__)

RADIUS_TARGET_M = 10.0

# (planner, maps) rows in the order they are reported.
ROWS = (("lawnmower", "none"), ("greedy", "exact"), ("ergodic", "exact"), ("ergodic", "network"))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--searches", type=int, default=50, help="simulated searches per row (50)")
    p.add_argument("--seed", type=int, default=0, help="seed of emitters, starts and noise (0)")
    p.add_argument("--modality", choices=("bearing", "fov"), help="one modality (default both)")
    p.add_argument("--steps", type=int, default=150, help="budget in 1 s steps at 5 m/s (150)")
    p.add_argument(
        "--metric",
        default="mutual",
        choices=("mutual", "fisher"),
        help="information map for the bearing sensor (FOV: always mutual)",
    )
    p.add_argument("--processes", type=int, default=2, help="worker processes (2)")
    p.add_argument("--config", help="YAML configuration (field, grid, sensors, maps.symmetry)")
    p.add_argument("--json", action="store_true", help="print JSON, one object per modality")
    p.add_argument("--report", metavar="DIR", help="write Markdown tables and trajectory PNGs")
    p.add_argument(
        "--planner-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="ergodic planner keyword (e.g. horizon=20), repeatable",
    )


# -- one search (in a worker process) --------------------------------------------------------

_CACHE: dict = {}


def _worker_init() -> None:
    # Tiny matrix products: BLAS threads only contend (L-BFGS-B was 25x slower with two).
    # scipy ships its own OpenBLAS: load it before limiting, or it keeps its threads.
    import scipy.optimize  # noqa: F401
    from threadpoolctl import threadpool_limits

    global _LIMITS
    _LIMITS = threadpool_limits(1)


def parse_options(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--planner-option must be KEY=VALUE, got {item!r}")
        for cast in (int, float):
            try:
                out[key] = cast(value)
                break
            except ValueError:
                continue
        else:
            out[key] = value
    return out


_BASES: dict = {}


def _basis(grid, sensor):
    """One Fourier basis per grid and sensor (the SE(2) one takes a while to tabulate)."""
    from onboard.mappers import basis_for

    key = (grid, sensor.modality)
    if key not in _BASES:
        _BASES[key] = basis_for(grid, sensor)
    return _BASES[key]


def build_mapper(maps: str, grid, sensor, metric: str, symmetry: str = "d4"):
    """The map provider of a row, or raise RuntimeError saying why it is unavailable."""
    from onboard import mappers

    if maps == "exact":
        return mappers.ExactMapper(grid, sensor, metric, _basis(grid, sensor))
    if maps == "network":
        try:
            return mappers.make_mapper("network", grid, sensor, metric, _basis(grid, sensor),
                                       symmetry=symmetry)
        except (FileNotFoundError, ValueError, ImportError) as e:
            raise RuntimeError(f"network maps unavailable: {e}") from e
    return None


def _setup(key):
    if key not in _CACHE:
        from onboard.config import load_config
        from onboard.planning import make_planner

        modality, planner, maps, metric, options, config = key
        cfg = load_config(config)
        grid, sensor = cfg.grid_geometry, cfg.sensor_for(modality)
        mapper = build_mapper(maps, grid, sensor, metric, cfg.maps.symmetry)
        kw = dict(options) if planner == "ergodic" else {}
        _CACHE[key] = (grid, sensor, mapper, make_planner(planner, grid, sensor, mapper, **kw))
    return _CACHE[key]


def _geometry(config_path, modality):
    from onboard.config import load_config

    cfg = load_config(config_path)
    return cfg.grid_geometry, cfg.sensor_for(modality)


def scenario(grid, seed: int, index: int):
    """Emitter position and start pose of search ``index``: the same for every row."""
    import numpy as np

    from onboard.simulate import random_start

    rng = np.random.default_rng([seed, index])
    target = tuple(float(v) for v in rng.uniform(0.0, grid.size_m, 2))
    return target, random_start(grid, rng)


def run_one(task):
    """Fly one search; returns summary numbers (and the trajectory when asked)."""
    import numpy as np

    from onboard.simulate import simulate_search

    key, seed, index, steps, keep = task
    grid, sensor, mapper, planner = _setup(key)
    if hasattr(planner, "reset"):
        planner.reset()
    target, start = scenario(grid, seed, index)
    noise = np.random.default_rng([seed, index, 1])
    res = simulate_search(
        grid,
        sensor,
        planner,
        target,
        start,
        steps,
        noise,
        replan_every=getattr(planner, "replan_every", 1),
        record_beliefs=keep,
    )
    radius = np.array([e.radius90_m for e in res.estimates])
    below = np.flatnonzero(radius < RADIUS_TARGET_M)
    out = {
        "error_m": float(res.errors_m()[-1]),
        "time_to_10m_s": float(below[0] + 1) if below.size else float(steps),
        "plan_ms": [float(v) for v in res.plan_ms],
    }
    if keep:
        belief = res.beliefs[-1]
        info = mapper.map(belief) if mapper is not None else None
        if info is not None and info.ndim == 3:
            info = info.sum(axis=2)
        out["trace"] = {
            "target": target,
            "poses": np.array([[p.north_m, p.east_m, p.yaw_deg] for p in [start, *res.poses]]),
            "belief": belief,
            "map": info,
        }
    return out


# -- aggregation and output ------------------------------------------------------------------


def summarise(results: list[dict]) -> dict:
    import numpy as np

    err = np.array([r["error_m"] for r in results])
    ttt = np.array([r["time_to_10m_s"] for r in results])
    plan = np.concatenate([r["plan_ms"] for r in results]) if results else np.array([])
    return {
        "error_m_median": round(float(np.median(err)), 3),
        "error_m_p90": round(float(np.percentile(err, 90)), 3),
        "time_to_10m_s_median": round(float(np.median(ttt)), 3),
        "plan_ms_median": round(float(np.median(plan)), 3),
    }


def evaluate_modality(args, modality: str, options: dict, pool) -> tuple[dict, dict]:
    from tqdm import tqdm

    metric = args.metric if modality == "bearing" else "mutual"
    rows, traces, notes = [], {}, {}
    keep_n = 3 if args.report else 0
    for planner, maps in ROWS:
        key = (
            modality,
            planner,
            maps,
            metric,
            tuple(sorted(options.items())) if planner == "ergodic" else (),
            args.config,
        )
        try:
            _setup(key)  # fails here, once, when the maps are unavailable
        except RuntimeError as e:
            log.warning("%s %s/%s: %s", modality, planner, maps, e)
            notes[(planner, maps)] = str(e)
            rows.append(
                {
                    "planner": planner,
                    "maps": maps,
                    "error_m_median": None,
                    "error_m_p90": None,
                    "time_to_10m_s_median": None,
                    "plan_ms_median": None,
                }
            )
            continue
        tasks = [(key, args.seed, i, args.steps, i < keep_n) for i in range(args.searches)]
        it = pool.imap(run_one, tasks) if pool is not None else map(run_one, tasks)
        results = list(
            tqdm(
                it, total=len(tasks), desc=f"{modality} {planner}/{maps}", disable=None, leave=False
            )
        )
        rows.append({"planner": planner, "maps": maps, **summarise(results)})
        traces[(planner, maps)] = [r["trace"] for r in results if "trace" in r]
    return {"modality": modality, "rows": rows}, {"traces": traces, "notes": notes}


def markdown_table(table: dict, notes: dict) -> str:
    def fmt(v):
        return "n/a" if v is None else f"{v:g}"

    lines = [
        f"### {table['modality']}",
        "",
        "| planner | maps | error median (m) | error p90 (m) | time to 10 m median (s) "
        "| plan ms median |",
        "|---|---|---|---|---|---|",
    ]
    for r in table["rows"]:
        lines.append(
            f"| {r['planner']} | {r['maps']} | {fmt(r['error_m_median'])} | {fmt(r['error_m_p90'])}"
            f" | {fmt(r['time_to_10m_s_median'])} | {fmt(r['plan_ms_median'])} |"
        )
    for (planner, maps), why in notes.items():
        lines.append(f"\n{planner}/{maps}: {why}")
    return "\n".join(lines) + "\n"


def plot_traces(path, modality: str, traces: dict, grid) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [k for k in traces if traces[k]]
    cols = max((len(traces[k]) for k in rows), default=0)
    if not rows or not cols:
        return
    fig, axes = plt.subplots(len(rows), cols, figsize=(3.2 * cols, 3.2 * len(rows)), squeeze=False)
    extent = (0.0, grid.size_m, 0.0, grid.size_m)  # east, north
    for r, key in enumerate(rows):
        for c in range(cols):
            ax = axes[r][c]
            ax.set_xticks([])
            ax.set_yticks([])
            if c >= len(traces[key]):
                ax.axis("off")
                continue
            t = traces[key][c]
            background = t["map"] if t["map"] is not None else t["belief"]
            ax.imshow(background, origin="lower", extent=extent, cmap="Greys")
            ax.contour(
                t["belief"],
                levels=3,
                origin="lower",
                extent=extent,
                colors="tab:blue",
                linewidths=0.6,
            )
            p = t["poses"]
            ax.plot(p[:, 1], p[:, 0], "-", color="tab:orange", lw=0.8)
            ax.plot(p[0, 1], p[0, 0], "o", color="tab:green", ms=4)
            ax.plot(t["target"][1], t["target"][0], "*", color="tab:red", ms=9)
            if c == 0:
                ax.set_ylabel(f"{key[0]}/{key[1]}")
    fig.suptitle(f"{modality}: trajectories (orange) over the final map (grey) and belief (blue)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args) -> int:
    import json
    import multiprocessing
    from pathlib import Path

    import scipy.optimize  # noqa: F401  (its OpenBLAS must be loaded to be limited)
    from threadpoolctl import threadpool_limits

    if args.searches < 1 or args.steps < 1:
        raise SystemExit("--searches and --steps must be >= 1")
    options = parse_options(args.planner_option)
    modalities = [args.modality] if args.modality else ["bearing", "fov"]
    pool = None
    if args.processes > 1:
        pool = multiprocessing.get_context("spawn").Pool(args.processes, initializer=_worker_init)
    tables = []
    try:
        with threadpool_limits(1):
            for modality in modalities:
                table, extra = evaluate_modality(args, modality, options, pool)
                tables.append((table, extra))
                if args.json:
                    print(json.dumps(table), flush=True)
                else:
                    print(markdown_table(table, extra["notes"]), flush=True)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    if args.report:
        out = Path(args.report)
        out.mkdir(parents=True, exist_ok=True)
        command = "onboard evaluate-search " + " ".join(
            f"--{k.replace('_', '-')} {v}"
            for k, v in (
                ("searches", args.searches),
                ("seed", args.seed),
                ("steps", args.steps),
                ("metric", args.metric),
            )
        )
        text = [f"# Search benchmark\n\n`{command}`\n"]
        for table, extra in tables:
            text.append(markdown_table(table, extra["notes"]))
            grid, _ = _geometry(args.config, table["modality"])
            png = f"trajectories_{table['modality']}.png"
            plot_traces(out / png, table["modality"], extra["traces"], grid)
            text.append(f"![{table['modality']} trajectories]({png})\n")
        (out / "search.md").write_text("\n".join(text))
    return 0
