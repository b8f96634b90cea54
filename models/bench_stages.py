"""``onboard bench`` stages for the shipped networks (single-threaded inference, no gradients).

A case whose checkpoints are missing or were trained for another grid or sensor (e.g.
``onboard bench --n 40``) has no network stages rather than failing the whole bench.
"""

from __future__ import annotations

CASES = (("bearing", "fisher"), ("bearing", "mutual"), ("fov", "mutual"))


def _available(grid, sensor, metric) -> bool:
    from models.checkpoint import (
        CheckpointMismatch,
        check_compatible,
        checkpoint_path,
        read_checkpoint,
    )

    try:
        for kind in ("map", "coef"):
            check_compatible(read_checkpoint(checkpoint_path(sensor.modality, metric, kind)),
                             grid, sensor, metric)
    except (FileNotFoundError, CheckpointMismatch):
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
            mapper = NetworkMapper(grid, sensor, metric, basis, threads=1, coefficients="network",
                                   symmetry=symmetry)
            return mapper, example_belief(grid)

        return setup

    for modality, metric in CASES:
        if not _available(grid, config.sensor_for(modality), metric):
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
