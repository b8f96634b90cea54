"""``onboard bench`` stages for the shipped networks (single-threaded, ONNX Runtime).

A case whose packages are missing or were made for another grid or sensor (e.g.
``onboard bench --n 40``) has no network stages rather than failing the whole bench.
"""

from __future__ import annotations

CASES = (("bearing", "fisher"), ("bearing", "mutual"), ("fov", "mutual"))


def _available(config, grid, sensor, metric) -> bool:
    import json

    import numpy as np

    from onboard.inference.network import mismatches, network_path

    try:
        for kind in ("map", "coef"):
            path = network_path(sensor.modality, metric, kind, config.maps.networks_dir or None)
            with np.load(path) as z:
                if mismatches(json.loads(str(z["meta"])), grid, sensor, metric):
                    return False
    except (FileNotFoundError, KeyError, ValueError):
        return False
    return True


def network_stages(config):
    """``map.<modality>.<metric>.network`` and ``coef.<modality>.<metric>.network``, and the
    same averaged over the field's eight symmetries (``...network.d4``)."""
    from onboard.examples import example_belief
    from onboard.mappers import NetworkMapper, basis_for

    grid = config.grid_geometry
    stages = {}

    def setup_for(modality, metric, symmetry):
        def setup():
            sensor = config.sensor_for(modality)
            basis = basis_for(grid, sensor, config.fourier.r2_order, config.fourier.se2_order)
            mapper = NetworkMapper(grid, sensor, metric, basis, coefficients="network",
                                   folder=config.maps.networks_dir or None,
                                   symmetry=symmetry)
            return mapper, example_belief(grid)

        return setup

    for modality, metric in CASES:
        if not _available(config, grid, config.sensor_for(modality), metric):
            continue
        for symmetry, suffix in (("none", ""), ("d4", ".d4")):
            setup = setup_for(modality, metric, symmetry)
            stages[f"map.{modality}.{metric}.network{suffix}"] = (
                setup, lambda inp: inp[0].map(inp[1])
            )
            stages[f"coef.{modality}.{metric}.network{suffix}"] = (
                setup, lambda inp: inp[0].coefficients(inp[1])
            )
    return stages
