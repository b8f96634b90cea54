"""Benchmark registry for ``onboard bench``.

A stage provider is a function ``(config) -> dict[name, (setup, fn)]`` where ``setup()`` builds
the inputs once and ``fn(inputs)`` is the timed call. Providers live beside the code they time
and are listed in ``PROVIDERS`` as ``"module:function"`` strings.
"""

from __future__ import annotations

import importlib
import os
import platform
import statistics
import time
from collections.abc import Callable

PROVIDERS = [
    "onboard.commands.bench:core_stages",
    "onboard.commands.bench:reference_stages",
    "onboard.inference.bench_stages:network_stages",
    "onboard.planning.bench_stages:planning_stages",
    "onboard.commands.bench:cycle_stages",
]


def load_stages(config) -> dict[str, tuple[Callable, Callable]]:
    stages: dict = {}
    for spec in PROVIDERS:
        module_name, func = spec.split(":")
        module = importlib.import_module(module_name)
        stages.update(getattr(module, func)(config))
    return stages


def time_stage(setup: Callable, fn: Callable, min_repeats: int = 20, budget_s: float = 1.0):
    """Median and 90th percentile (ms) after warm-up; repeats until ``budget_s`` or 2000 runs."""
    inputs = setup()
    for _ in range(3):
        fn(inputs)
    times = []
    start = time.perf_counter()
    while len(times) < 2000 and (
        len(times) < min_repeats or time.perf_counter() - start < budget_s
    ):
        t0 = time.perf_counter()
        fn(inputs)
        times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    return {
        "median_ms": statistics.median(times),
        "p90_ms": times[min(len(times) - 1, int(0.9 * len(times)))],
        "repeats": len(times),
    }


def machine_description() -> str:
    cpu = platform.processor() or platform.machine()
    return (
        f"{cpu}, {os.cpu_count()} cpus, "
        f"{platform.python_implementation()} {platform.python_version()}"
    )
