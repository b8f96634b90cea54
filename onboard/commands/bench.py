"""``onboard bench``: time each pipeline stage on this machine.

Each stage is timed single-threaded (the figure that ``stages.NAME.median_ms`` reports) and
with the default thread count (``*_default_threads``), after warm-up, median and 90th
percentile over at least 20 repeats or one second. The plain-loop references are timed once
per map type (``reference_ms``).
"""

from __future__ import annotations

import json
import time

HELP = "time each stage (filter, maps, coefficients, networks, planning) on this machine"


def add_arguments(p):
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--config", help="YAML configuration (grid size etc.)")
    p.add_argument("--n", type=int, help="override the grid size n (to see how stages scale)")
    p.add_argument("--area-m", type=float, metavar="A",
                   help="override the field's side in metres (the grid keeps its cells)")
    p.add_argument("--stages", help="comma-separated name prefixes to run (default: all)")
    p.add_argument("--budget-s", type=float, default=1.0, help="seconds of repeats per stage")
    p.add_argument("--no-reference", action="store_true", help="skip the plain-loop references")
    p.add_argument("--report", metavar="FILE.md", help="also write the table as Markdown")


def _config(args):
    import dataclasses

    from onboard.config import load_config

    config = load_config(args.config)
    if args.n:
        config = dataclasses.replace(config, grid=dataclasses.replace(config.grid, n=args.n))
    if getattr(args, "area_m", None):
        config = dataclasses.replace(config, field=dataclasses.replace(config.field,
                                                                       size_m=args.area_m))
    return config


def _inputs(config, modality: str, metric: str):
    """A realistic belief (after a few readings) and its exact map, for timing."""
    import numpy as np

    from onboard.examples import example_belief
    from onboard.mappers import ExactMapper

    grid = config.grid_geometry
    belief = example_belief(grid)
    mapper = ExactMapper(grid, config.sensor_for(modality), metric)
    return {
        "belief": belief,
        "mapper": mapper,
        "map": mapper.map(belief),
        "rng": np.random.default_rng(0),
    }


def core_stages(config):
    """Filter updates, exact maps and coefficients."""
    import numpy as np

    from onboard.belief import HistogramFilter
    from onboard.infomaps import ExactMaps
    from onboard.mappers import ExactMapper, basis_for
    from onboard.sensors import Pose

    grid = config.grid_geometry
    bearing, fov = config.sensor_for("bearing"), config.sensor_for("fov")
    rssi = config.sensor_for("rssi")

    def filter_setup(sensor, z, position_sigma_m: float = 0.0):
        def setup():
            f = HistogramFilter.from_config(config.filter, grid, sensor)
            if position_sigma_m:
                f.position_sigma_m = position_sigma_m
            return f, z, Pose(0.3 * grid.size_m, 0.6 * grid.size_m, 40.0)

        return setup

    def filter_step(inp):  # what a reading costs the service: the update and the estimate
        f, z, pose = inp
        f.update(z, pose)
        f.estimate()
        if f.updates > 50:
            f.reset()

    def map_setup(sensor, metric):
        def setup():
            inp = _inputs(config, sensor.modality, metric)
            maps = ExactMaps(grid, sensor)
            maps.raw(inp["belief"], metric)  # build kernels outside the timing
            return maps, inp["belief"], metric

        return setup

    def map_step(inp):
        maps, belief, metric = inp
        maps.distribution(belief, metric)

    def open_world_setup():  # a FOV belief in doubt whether the emitter is in the field
        f = HistogramFilter.from_config(config.filter, grid, fov)
        rng = np.random.default_rng(0)
        for _ in range(10):
            f.update(int(rng.integers(2)), Pose(*rng.uniform(0, grid.size_m, 2), 40.0))
        mapper = ExactMapper(grid, fov, "mutual")
        belief = f.open_belief()
        if not mapper.open_world(belief):
            raise RuntimeError("the filter holds no outside or absent hypotheses")
        mapper.map(belief)  # the geometry, outside the timing
        return mapper, belief

    def coef_setup(sensor, metric):
        def setup():
            inp = _inputs(config, sensor.modality, metric)
            return basis_for(grid, sensor, config.fourier.r2_order, config.fourier.se2_order), inp[
                "map"
            ]

        return setup

    return {
        "filter.bearing": (filter_setup(bearing, 123.0), filter_step),
        # The disc with a GPS's 1.5 m error in it, as an autopilot's h_acc puts it there.
        "filter.bearing.gps": (filter_setup(bearing, 123.0, 1.5), filter_step),
        "filter.fov.gps": (filter_setup(fov, 1, 1.5), filter_step),
        "filter.fov": (filter_setup(fov, 1), filter_step),
        "filter.rssi": (filter_setup(rssi, -70.0), filter_step),
        "map.bearing.mutual.exact": (map_setup(bearing, "mutual"), map_step),
        "map.bearing.fisher.exact": (map_setup(bearing, "fisher"), map_step),
        "map.fov.mutual.exact": (map_setup(fov, "mutual"), map_step),
        "map.fov.open_world.exact": (open_world_setup, lambda inp: inp[0].map(inp[1])),
        "map.rssi.mutual.exact": (map_setup(rssi, "mutual"), map_step),
        "coef.r2": (coef_setup(bearing, "mutual"), lambda inp: inp[0].coefficients(inp[1])),
        "coef.se2": (coef_setup(fov, "mutual"), lambda inp: inp[0].coefficients(inp[1])),
    }


def reference_stages(config):
    """Plain-loop references, timed once each (see ``onboard.infomaps.reference``)."""
    from onboard.infomaps import reference

    grid = config.grid_geometry
    bearing, fov = config.sensor_for("bearing"), config.sensor_for("fov")

    def once(fn, sensor):
        def call():
            from onboard.examples import example_belief

            b = example_belief(grid)
            t0 = time.perf_counter()
            fn(b, grid, sensor)
            return (time.perf_counter() - t0) * 1e3

        return call

    return {
        "_reference.map.bearing.mutual.exact": once(reference.bearing_mi, bearing),
        "_reference.map.bearing.fisher.exact": once(reference.bearing_fisher, bearing),
        "_reference.map.fov.mutual.exact": once(reference.fov_mi, fov),
    }


def run(args) -> int:
    import os

    from threadpoolctl import threadpool_limits

    from onboard.bench import load_stages, machine_description, time_stage

    config = _config(args)
    stages = load_stages(config)
    prefixes = [s.strip() for s in args.stages.split(",")] if args.stages else None
    # Single-threaded: every BLAS limited to one thread (the networks' ONNX Runtime sessions
    # run on one thread anyway); default: as many as the machine has cores.
    default_threads = os.cpu_count() or 1
    out = {"stages": {}, "threads": default_threads, "machine": machine_description()}
    out["grid_n"] = config.grid.n
    out["field_m"] = config.field.size_m
    references = {}
    for name, spec in stages.items():
        if name.startswith("_reference."):
            real = name[len("_reference.") :]
            if args.no_reference or (prefixes and not any(real.startswith(p) for p in prefixes)):
                continue
            with threadpool_limits(1):
                references[real] = spec()
            continue
        if prefixes and not any(name.startswith(p) for p in prefixes):
            continue
        setup, fn = spec
        try:
            with threadpool_limits(1):
                single = time_stage(setup, fn, budget_s=args.budget_s)
            multi = time_stage(setup, fn, budget_s=args.budget_s)
        except (ValueError, OSError) as e:  # e.g. no trained network for this grid
            out.setdefault("skipped", {})[name] = str(e).splitlines()[0]
            if not args.json:
                print(f"{name:34s} skipped: {str(e).splitlines()[0]}", flush=True)
            continue
        out["stages"][name] = {
            "median_ms": single["median_ms"],
            "p90_ms": single["p90_ms"],
            "median_ms_default_threads": multi["median_ms"],
            "p90_ms_default_threads": multi["p90_ms"],
            "repeats": single["repeats"],
        }
        if not args.json:
            print(
                f"{name:34s} median {single['median_ms']:9.3f} ms  p90 {single['p90_ms']:9.3f} ms"
                f"   ({default_threads} threads: {multi['median_ms']:.3f} ms)",
                flush=True,
            )
    if not prefixes or any("loop.flood".startswith(x) or x.startswith("loop.flood")
                           for x in prefixes):  # fmt: skip
        out["stages"]["loop.flood"] = _flood_stage(config, args)
    for name, ms in references.items():
        if name in out["stages"]:
            out["stages"][name]["reference_ms"] = ms
    out["reference_ms"] = references
    if args.report:
        _write_report(out, args)
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        for name, ms in references.items():
            fast = out["stages"].get(name, {}).get("median_ms")
            ratio = f"  ({ms / fast:,.0f}x the fast path)" if fast else ""
            print(f"reference {name:28s} {ms:12.1f} ms{ratio}")
        print(f"machine: {out['machine']}; default threads {default_threads}; n = {config.grid.n}")
    return 0


# The large area ``cycle.*`` is also timed over, its grid following the belief.
CYCLE_AREA_M = 2000.0


def cycle_stages(config):
    """One reading through belief, network map, coefficients and plan to a position target.

    The service's own pieces: the filter update, the default planner over the configured map
    provider (networks when shipped; it computes the map and its coefficients), and the
    encoding of the target it streams.
    """
    import dataclasses
    import itertools

    import numpy as np

    from onboard.belief import HistogramFilter
    from onboard.mavlink import codec
    from onboard.mavlink.codec import mavlink
    from onboard.pipeline.plans import planner_on
    from onboard.sensors import Pose
    from onboard.window import WindowedFilter

    stages = {}
    for modality, area_m in itertools.product(("bearing", "fov", "rssi"), (None, CYCLE_AREA_M)):

        def setup(modality=modality, area_m=area_m):
            cfg = dataclasses.replace(
                config, sensor=dataclasses.replace(config.sensor, modality=modality)
            )
            if area_m is not None:  # a large area, the grid following the belief
                cfg = dataclasses.replace(
                    cfg, field=dataclasses.replace(cfg.field, size_m=area_m),
                    area=dataclasses.replace(cfg.area, follow=True))  # fmt: skip
            grid, sensor = cfg.grid_geometry, cfg.sensor_for()
            f = WindowedFilter(HistogramFilter.from_config(cfg.filter, grid, sensor), cfg.zoom())
            rng = np.random.default_rng(0)
            target = (0.7 * grid.size_m, 0.4 * grid.size_m)
            pose = Pose(0.3 * grid.size_m, 0.3 * grid.size_m, 30.0)
            for _ in range(8):  # a belief with some structure, as mid-search
                f.update(sensor.sample(pose, target, rng), pose)
                pose = Pose(pose.north_m + 5.0, pose.east_m + 2.0, pose.yaw_deg + 20.0)
            planner = planner_on(cfg, f.window.size_m)  # the service's, on the belief's window
            enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
            return cfg, f, planner, sensor, target, pose, rng, enc

        def cycle(inp):
            cfg, f, planner, sensor, target, pose, rng, enc = inp
            f.update(sensor.sample(pose, target, rng), pose)
            wp = planner.plan(f.open_belief(), f.window.to_grid(pose))[0]
            lat, lon, _ = cfg.field.origin.ned_to_geodetic(wp.north_m + f.window.north_m,
                                                           wp.east_m + f.window.east_m)
            codec.encode_position_target_global(
                enc, 0, 1, 1, float(lat), float(lon), cfg.safety.altitude_m, wp.yaw_deg
            ).pack(enc)

        name = f"cycle.{modality}" + ("" if area_m is None else f".area{area_m:.0f}m")
        stages[name] = (setup, cycle)
    return stages


def _write_report(out: dict, args) -> None:
    from pathlib import Path

    cmd = "onboard bench" + (f" --stages {args.stages}" if args.stages else "")
    lines = [f"# `{cmd}`", "", f"{out['machine']}; n = {out['grid_n']}; medians and 90th "
             "percentiles after warm-up, single-threaded (and with the default threads).", "",
             "| stage | median ms | p90 ms | default threads ms |", "|---|---|---|---|"]
    for name, st in out["stages"].items():
        lines.append(f"| {name} | {st['median_ms']:.3f} | {st['p90_ms']:.3f} | "
                     f"{st['median_ms_default_threads']:.3f} |")
    for name, why in out.get("skipped", {}).items():
        lines.append(f"| {name} | skipped: {why} | | |")
    path = Path(args.report)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def _flood_stage(config, args) -> dict:
    """``loop.flood``: the loop in real time under 5,000 readings a second; its medians are of
    the gaps between targets (ms), and ``max_target_gap_ms`` the longest."""
    import numpy as np

    from onboard.flood import run_flood

    r = run_flood(config, rate_hz=5000.0, seconds=max(3.0, 3.0 * args.budget_s))
    entry = {"median_ms": r["median_target_gap_ms"], "p90_ms": r["max_target_gap_ms"],
             "median_ms_default_threads": r["median_target_gap_ms"],
             "p90_ms_default_threads": r["max_target_gap_ms"], "repeats": r["targets"], **r}
    if not args.json:
        print(f"{'loop.flood':34s} target gap median {r['median_target_gap_ms']:7.1f} ms, "
              f"max {r['max_target_gap_ms']:7.1f} ms; {r['readings_offered']} readings offered, "
              f"{r['readings_applied']} applied; backlog {r['backlog_at_end']}", flush=True)
    return {k: (float(v) if isinstance(v, np.floating) else v) for k, v in entry.items()}

