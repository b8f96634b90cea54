"""``onboard evaluate-search``: which planner finds the emitter fastest, by simulation.

For each planner x map provider (lawnmower; greedy one-step MI; ergodic with exact maps; ergodic
with network maps) the same seeded emitter positions, starts and measurement noise are flown for
a fixed budget (default 150 steps of 1 s at 5 m/s, a measurement per step). Reported per row:
median and 90th-percentile localisation error (belief mean to emitter) at the end, median time
until the 90 % radius first falls below 10 m (the budget when it never does), and the median
planning time per replan (map coefficients included).

``--scenario S`` flies a world that differs from the filter's model (docs/belief.md):

- ``nominal``: the model's own sensor, an emitter in the field;
- ``sigma20``: bearing noise 20 degrees where 10 is modelled (bearing only);
- ``outliers10``: one reading in ten replaced by a uniform one;
- ``fov-mismatch``: FOV sectors 0.8 / 0.5 / 0.2 where 0.9 / 0.5 / 0.1 are modelled (FOV only);
- ``outside``: the emitter 30 to 80 m beyond a random edge of the field;
- ``absent``: no emitter, every reading uniform.
- ``heading5``: the vehicle's heading off by 5 degrees (a compass bias): a bearing made
  absolute with the reported heading is 5 degrees off, a FOV comparison is made along the true
  heading (the received strength does not depend on the heading: no RSSI run);
- ``gnss``: the vehicle's reported position off by a GNSS error of ``GNSS_SIGMA_M`` an axis
  that wanders with a time constant of ``GNSS_TAU_S`` (a Gauss-Markov process, drawn from its
  stationary law at the start): the vehicle flies and the filter reckons on the reported
  positions, the readings come from the true ones. The filter is told the error's size, as the
  autopilot's ``h_acc`` tells the service, unless ``filter.position_sigma_m`` is configured.

With the RSSI sensor the emitter's transmit power is drawn per search uniformly over the
prior's range ``[p0_min_dbm, p0_max_dbm]`` (between the filter's levels, as a real one is),
whatever the scenario.

Each row then adds ``coverage90`` (the fraction of readings after the first 10 s at which the
truth lies inside the reported 90 % disc, the disc of the emitter if there is one, whatever
the status; a reading with no disc (status absent) counts as a miss; null for ``absent``),
``p_outside_final_median``, ``p_absent_final_median``, ``outside_by_60s`` and
``absent_by_60s`` (searches in which that probability reached 0.9 within 60 s) and
``false_fixes`` (searches that ever reported a located estimate in the field with a 90 % radius
under 20 m while the emitter was outside or absent; null otherwise).

``--json`` prints one object per modality (and scenario), one per line:
``{"modality": ..., "scenario": ..., "rows": [{"planner", "maps", "error_m_median",
"error_m_p90", "time_to_10m_s_median", "plan_ms_median", ...}, ...]}``. A row whose maps are
unavailable (no network checkpoint) has null values; the reason goes to stderr and into the
report. Error and time figures are null for ``absent``.
"""

from __future__ import annotations

import argparse
import logging

HELP = "benchmark planners (lawnmower, greedy, ergodic x exact/network maps) by simulated search"

log = logging.getLogger(__name__)

RADIUS_TARGET_M = 10.0
FALSE_FIX_RADIUS_M = 20.0
SCENARIOS = ("nominal", "sigma20", "outliers10", "fov-mismatch", "outside", "absent",
             "heading5", "gnss")
HEADING_BIAS_DEG = 5.0
GNSS_SIGMA_M = 1.5  # a standalone receiver's horizontal error, m, an axis
GNSS_TAU_S = 300.0
# Scenarios that only one modality has.
ONLY_FOR = {"sigma20": "bearing", "fov-mismatch": "fov"}
NOT_FOR = {"heading5": "rssi"}

# (planner, maps) rows in the order they are reported.
ROWS = (("lawnmower", "none"), ("greedy", "exact"), ("ergodic", "exact"), ("ergodic", "network"))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--searches", type=int, default=50, help="simulated searches per row (50)")
    p.add_argument("--seed", type=int, default=0, help="seed of emitters, starts and noise (0)")
    p.add_argument("--modality", choices=("bearing", "fov", "rssi"),
                   help="one modality (default bearing and fov)")
    p.add_argument("--steps", type=int, default=150, help="budget in 1 s steps at 5 m/s (150)")
    p.add_argument(
        "--metric",
        default="mutual",
        choices=("mutual", "fisher"),
        help="information map for the bearing sensor (FOV, RSSI: always mutual)",
    )
    p.add_argument("--processes", type=int, default=2, help="worker processes (2)")
    p.add_argument("--config",
                   help="YAML configuration (field, grid, sensors, filter, maps.symmetry)")
    p.add_argument("--json", action="store_true", help="print JSON, one object per modality")
    p.add_argument("--scenario", action="append", choices=SCENARIOS, metavar="S",
                   help="a world unlike the model: " + ", ".join(SCENARIOS)
                   + " (repeatable; default nominal)")
    p.add_argument("--rows", action="append", metavar="PLANNER/MAPS",
                   help="only these rows, e.g. ergodic/exact (repeatable; default all)")
    p.add_argument("--area-m", type=float, metavar="A",
                   help="search an area of side A metres with a grid that follows the belief "
                   "(docs/area.md); default: the configured field, fixed")
    p.add_argument("--start", choices=("random", "centre"), default="random",
                   help="where each search starts: a random pose (default) or the area's "
                   "centre, heading north")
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
        _CACHE[key + ("filter",)] = cfg.filter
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


def emitter_power_dbm(sensor, seed: int, index: int) -> float:
    """The RSSI emitter's transmit power in search ``index``: uniform over the sensor's prior
    range, the same for every row and scenario."""
    import numpy as np

    rng = np.random.default_rng([seed, index, 3])
    return float(rng.uniform(sensor.p0_min_dbm, sensor.p0_max_dbm))


def world(name: str, grid, sensor, seed: int, index: int):
    """``(target, start, measure)`` of search ``index`` in scenario ``name``; ``measure`` is
    None when the model's sensor is the truth. Starts (and in-field emitters) are those of
    ``scenario``, whatever the scenario."""
    import dataclasses
    import math

    import numpy as np

    from onboard.sensors import BearingSensor, FovSensor

    target, start = scenario(grid, seed, index)
    uniform = {"bearing": lambda r: float(r.uniform(0.0, 360.0)),
               "fov": lambda r: int(r.integers(2)),
               "rssi": lambda r: float(r.uniform(sensor.z_min_dbm, sensor.z_max_dbm)),
               }[sensor.modality]  # fmt: skip
    if name == "outside":
        r = np.random.default_rng([seed, index, 2])
        edge, along, beyond = int(r.integers(4)), r.uniform(0, grid.size_m), r.uniform(30, 80)
        target = [(-beyond, along), (grid.size_m + beyond, along), (along, -beyond),
                  (along, grid.size_m + beyond)][edge]
    if name == "absent":
        return (math.nan, math.nan), start, lambda pose, r: uniform(r)
    truth = {"sigma20": BearingSensor(sigma_deg=20.0),
             "fov-mismatch": FovSensor(p_front=0.8, p_side=0.5, p_back=0.2)}.get(name, sensor)
    if sensor.modality == "rssi":  # the emitter's power, unknown to the filter
        truth = dataclasses.replace(truth, true_p0_dbm=emitter_power_dbm(sensor, seed, index))
    if name == "outliers10":
        return target, start, lambda pose, r: (uniform(r) if r.random() < 0.1
                                               else truth.sample(pose, target, r))
    if name == "gnss":
        return target, start, gnss_error(truth, target, np.random.default_rng([seed, index, 4]))
    if name == "heading5" and sensor.modality == "bearing":  # made absolute with a wrong heading
        truth = dataclasses.replace(truth, offset_deg=truth.offset_deg + HEADING_BIAS_DEG)
    elif name == "heading5":  # the antennas point along the true heading
        return target, start, lambda pose, r: truth.sample(
            dataclasses.replace(pose, yaw_deg=pose.yaw_deg - HEADING_BIAS_DEG), target, r)
    if truth is sensor:
        return target, start, None
    return target, start, lambda pose, r: truth.sample(pose, target, r)


def gnss_error(truth, target, rng, sigma_m: float = GNSS_SIGMA_M, tau_s: float = GNSS_TAU_S,
               step_s: float = 1.0):
    """``measure(pose, r)`` for positions reported off by a ``GaussMarkov`` error ``b``, one
    step of it a reading: the reading is taken at ``pose - b``."""
    from onboard.sensors import Pose
    from onboard.simulate import GaussMarkov

    error = GaussMarkov(sigma_m, tau_s, rng)

    def measure(pose, r):
        b = error.value
        z = truth.sample(Pose(pose.north_m - b[0], pose.east_m - b[1], pose.yaw_deg), target, r)
        error.step(step_s)
        return z

    return measure


def search_metrics(res, name: str, grid, steps: int) -> dict:
    """The scenario figures of one search (module docstring)."""
    import math

    import numpy as np

    est = res.estimates
    t = res.target_ne_m
    absent = name == "absent"
    outside_truth = not absent and not (0 <= t[0] <= grid.size_m and 0 <= t[1] <= grid.size_m)

    def inside(e):
        return e.radius90_m is not None and math.hypot(
            e.mean_north_m - t[0], e.mean_east_m - t[1]) <= e.radius90_m

    def first(cond):
        k = next((k for k, e in enumerate(est) if cond(e)), None)
        return None if k is None else float(k + 1)

    ttt = first(lambda e: e.located and e.radius90_m < RADIUS_TARGET_M)
    after = est[10:]
    in_field = lambda e: 0 <= e.mean_north_m <= grid.size_m and 0 <= e.mean_east_m <= grid.size_m  # noqa: E731
    false_fix = None
    if absent or outside_truth:
        false_fix = any(e.located and e.radius90_m < FALSE_FIX_RADIUS_M and in_field(e)
                        for e in est)  # fmt: skip
    t_out = first(lambda e: e.p_outside >= 0.9)
    t_abs = first(lambda e: e.p_absent >= 0.9)
    return {
        "error_m": None if absent else float(res.errors_m()[-1]),
        "time_to_10m_s": None if absent else (ttt if ttt is not None else float(steps)),
        "coverage90": None if absent or not after else float(np.mean([inside(e) for e in after])),
        "p_outside_final": est[-1].p_outside,
        "p_absent_final": est[-1].p_absent,
        "outside_by_60s": t_out is not None and t_out <= 60.0,
        "absent_by_60s": t_abs is not None and t_abs <= 60.0,
        "false_fix": false_fix,
    }


def run_one(task):
    """Fly one search; returns summary numbers (and the trajectory when asked)."""
    import dataclasses

    import numpy as np

    from onboard.simulate import simulate_search
    from onboard.window import Window

    key, name, seed, index, steps, keep, (area_m, start_at) = task
    grid, sensor, mapper, planner = _setup(key)
    if area_m is not None:
        grid = type(grid)(size_m=area_m, n=grid.n, headings=grid.headings)
    target, start, measure = world(name, grid, sensor, seed, index)
    if start_at == "centre":
        start = type(start)(grid.size_m / 2, grid.size_m / 2, 0.0)
    noise = np.random.default_rng([seed, index, 1])
    filter_config = _CACHE[key + ("filter",)]
    if name == "gnss" and filter_config.position_sigma_m is None:  # as h_acc would say
        filter_config = dataclasses.replace(filter_config, position_sigma_m=GNSS_SIGMA_M)
    if area_m is None:
        if hasattr(planner, "reset"):
            planner.reset()
        res = simulate_search(grid, sensor, planner, target, start, steps, noise,
                              replan_every=getattr(planner, "replan_every", 1),
                              filter_config=filter_config, measure=measure,
                              record_beliefs=keep)  # fmt: skip
        window = Window(0.0, 0.0, grid.size_m)
    else:
        res = _area_search(key, grid, sensor, target, start, steps, noise, filter_config,
                           measure)  # fmt: skip
        window = res.windows[-1]
    out = {**search_metrics(res, name, grid, steps), "plan_ms": [float(v) for v in res.plan_ms]}
    if keep:
        belief = res.beliefs[-1] if res.beliefs else res.final_belief
        mapper = _planner_for(key, window.size_m)[1] if area_m is not None else mapper
        info = mapper.map(belief) if mapper is not None else None
        if info is not None and info.ndim == 3:
            info = info.sum(axis=2)
        out["trace"] = {
            "target": target,
            "poses": np.array([[p.north_m, p.east_m, p.yaw_deg] for p in [start, *res.poses]]),
            "belief": belief,
            "map": info,
            "extent": (window.east_m, window.east_m + window.size_m,
                       window.north_m, window.north_m + window.size_m),
            "area_m": grid.size_m,
        }
    return out


def _planner_for(key, size_m: float):
    """The planner and map provider of a row on a window of side ``size_m`` (built once per
    worker and side)."""
    from onboard.config import load_config
    from onboard.geometry import Grid
    from onboard.planning import make_planner

    built = _CACHE.setdefault(key + ("windows",), {})
    if size_m not in built:
        _, planner, maps, metric, options, config = key
        base, sensor, _, _ = _setup(key)
        grid = Grid(size_m=size_m, n=base.n, headings=base.headings)
        mapper = build_mapper(maps, grid, sensor, metric, load_config(config).maps.symmetry)
        kw = dict(options) if planner == "ergodic" else {}
        built[size_m] = (make_planner(planner, grid, sensor, mapper, **kw), mapper)
    return built[size_m]


def _area_search(key, area_grid, sensor, target, start, steps, noise, filter_config, measure):
    """One search over an area of side ``area_grid.size_m`` with a grid that follows the
    belief; the lawnmower mows the whole area whatever the grid does."""
    from onboard.simulate import simulate_area_search
    from onboard.window import Window, Zoom

    follow = key[1] != "lawnmower"
    first = _planner_for(key, area_grid.size_m)[0]
    for planner, _ in _CACHE[key + ("windows",)].values():
        if hasattr(planner, "reset"):
            planner.reset()
    return simulate_area_search(
        Zoom(Window(0.0, 0.0, area_grid.size_m)), area_grid.n, sensor,
        lambda grid: _planner_for(key, grid.size_m)[0], target, start, steps, noise,
        replan_every=getattr(first, "replan_every", 1), filter_config=filter_config,
        measure=measure, headings=area_grid.headings, follow=follow)


# -- aggregation and output ------------------------------------------------------------------


def summarise(results: list[dict]) -> dict:
    import numpy as np

    def median(key, digits=3):
        v = [r[key] for r in results if r[key] is not None]
        return round(float(np.median(v)), digits) if v else None

    err = [r["error_m"] for r in results if r["error_m"] is not None]
    plan = np.concatenate([r["plan_ms"] for r in results]) if results else np.array([])
    coverage = [r["coverage90"] for r in results if r["coverage90"] is not None]
    false = [r["false_fix"] for r in results if r["false_fix"] is not None]
    return {
        "error_m_median": median("error_m"),
        "error_m_p90": round(float(np.percentile(err, 90)), 3) if err else None,
        "time_to_10m_s_median": median("time_to_10m_s"),
        "plan_ms_median": round(float(np.median(plan)), 3) if plan.size else None,
        "coverage90": round(float(np.mean(coverage)), 3) if coverage else None,
        "p_outside_final_median": median("p_outside_final", 4),
        "p_absent_final_median": median("p_absent_final", 4),
        "outside_by_60s": sum(r["outside_by_60s"] for r in results),
        "absent_by_60s": sum(r["absent_by_60s"] for r in results),
        "false_fixes": sum(false) if false else None,
    }


ROW_FIELDS = ("error_m_median", "error_m_p90", "time_to_10m_s_median", "plan_ms_median",
              "coverage90", "p_outside_final_median", "p_absent_final_median", "outside_by_60s",
              "absent_by_60s", "false_fixes")


def selected_rows(items: list[str] | None) -> tuple[tuple[str, str], ...]:
    if not items:
        return ROWS
    rows = []
    for item in items:
        row = tuple(item.split("/", 1))
        if row not in ROWS:
            raise SystemExit(f"--rows {item!r}: not one of "
                             + ", ".join(f"{a}/{b}" for a, b in ROWS))  # fmt: skip
        rows.append(row)
    return tuple(rows)


def evaluate_modality(args, modality: str, options: dict, pool,
                      name: str = "nominal") -> tuple[dict, dict]:
    from tqdm import tqdm

    metric = args.metric if modality == "bearing" else "mutual"
    rows, traces, notes = [], {}, {}
    keep_n = 3 if args.report else 0
    for planner, maps in selected_rows(getattr(args, "rows", None)):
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
            rows.append({"planner": planner, "maps": maps, **dict.fromkeys(ROW_FIELDS)})
            continue
        area = (getattr(args, "area_m", None), getattr(args, "start", "random"))
        tasks = [(key, name, args.seed, i, args.steps, i < keep_n, area)
                 for i in range(args.searches)]
        it = pool.imap(run_one, tasks) if pool is not None else map(run_one, tasks)
        results = list(
            tqdm(
                it, total=len(tasks), desc=f"{modality} {name} {planner}/{maps}", disable=None,
                leave=False,
            )
        )
        rows.append({"planner": planner, "maps": maps, **summarise(results)})
        traces[(planner, maps)] = [r["trace"] for r in results if "trace" in r]
    table = {"modality": modality, "scenario": name, "rows": rows}
    return table, {"traces": traces, "notes": notes}


def markdown_table(table: dict, notes: dict) -> str:
    def fmt(v):
        return "n/a" if v is None else f"{v:g}"

    name = table.get("scenario", "nominal")
    lines = [
        f"### {table['modality']}" + ("" if name == "nominal" else f", {name}"),
        "",
        "| planner | maps | error median (m) | error p90 (m) | time to 10 m median (s) "
        "| plan ms median | coverage90 | p outside final | p absent final | outside by 60 s "
        "| absent by 60 s | false fixes |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in table["rows"]:
        lines.append(f"| {r['planner']} | {r['maps']} | "
                     + " | ".join(fmt(r[k]) for k in ROW_FIELDS) + " |")  # fmt: skip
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
            window = t.get("extent", extent)  # where the last grid lay
            ax.imshow(background, origin="lower", extent=window, cmap="Greys")
            ax.contour(
                t["belief"],
                levels=3,
                origin="lower",
                extent=window,
                colors="tab:blue",
                linewidths=0.6,
            )
            if window != extent:
                e0, e1, n0, n1 = window
                ax.plot([e0, e1, e1, e0, e0], [n0, n0, n1, n1, n0], color="tab:blue", lw=0.6)
                ax.set_xlim(extent[0], extent[1])
                ax.set_ylim(extent[2], extent[3])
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
    scenarios = args.scenario or ["nominal"]
    tables = []
    try:
        with threadpool_limits(1):
            for name in scenarios:
                for modality in modalities:
                    if ONLY_FOR.get(name, modality) != modality:
                        log.info("scenario %s is for the %s sensor only", name, ONLY_FOR[name])
                        continue
                    if NOT_FOR.get(name) == modality:
                        log.info("scenario %s does not change a %s sensor's readings", name,
                                 modality)  # fmt: skip
                        continue
                    table, extra = evaluate_modality(args, modality, options, pool, name)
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
                *(("modality", args.modality),) * bool(args.modality),
                *(("config", args.config),) * bool(args.config),
                *(("rows", r) for r in args.rows or ()),
                *(("scenario", s) for s in args.scenario or ()),
                *(("planner_option", o) for o in args.planner_option or ()),
                *((("area_m", f"{args.area_m:g}"),) if getattr(args, "area_m", None) else ()),
                *(("start", args.start),) * (getattr(args, "start", "random") != "random"),
                ("report", args.report),
            )
        )
        text = [f"# Search benchmark\n\n`{command}`\n"]
        for table, extra in tables:
            text.append(markdown_table(table, extra["notes"]))
            grid, _ = _geometry(args.config, table["modality"])
            if getattr(args, "area_m", None) is not None:
                grid = type(grid)(size_m=args.area_m, n=grid.n, headings=grid.headings)
            suffix = "" if table["scenario"] == "nominal" else f"_{table['scenario']}"
            png = f"trajectories_{table['modality']}{suffix}.png"
            plot_traces(out / png, f"{table['modality']} {table['scenario']}", extra["traces"],
                        grid)  # fmt: skip
            text.append(f"![{table['modality']} trajectories]({png})\n")
        (out / "search.md").write_text("\n".join(text))
    return 0
