"""The shipped network packages are their checkpoints' networks, and are up to date."""

import numpy as np
import pytest

from models.checkpoint import Inference, checkpoint_path
from onboard.config import Config
from onboard.inference import GraphNetwork, network_path
from onboard.inference.network import file_sha256

CASES = [(m, k, kind) for m, k in (("bearing", "fisher"), ("bearing", "mutual"), ("fov", "mutual"))
         for kind in ("map", "coef")]  # fmt: skip


def beliefs(rng, n):
    """Fresh beliefs from flat to a few cells."""
    for power in (1, 2, 4, 8):
        b = rng.gamma(0.3, size=(n, n)) ** power
        yield b / b.sum()


@pytest.mark.parametrize("modality,metric,kind", CASES, ids=lambda v: str(v))
def test_shipped_package_matches_its_checkpoint(modality, metric, kind):
    ckpt = checkpoint_path(modality, metric, kind)
    package = network_path(modality, metric, kind)
    if not ckpt.is_file():
        pytest.skip("no shipped checkpoint")
    cfg = Config()
    grid, sensor = cfg.grid_geometry, cfg.sensor_for(modality)
    order = cfg.fourier.r2_order if modality == "bearing" else cfg.fourier.se2_order
    graph = GraphNetwork(package, grid, sensor, metric, order)
    assert graph.meta["checkpoint"] == {"name": ckpt.name, "sha256": file_sha256(ckpt)}, (
        "stale package: run `onboard export-networks`")
    rng = np.random.default_rng()
    for symmetry in ("none", "d4"):
        g = GraphNetwork(package, grid, sensor, metric, order, symmetry)
        ref = Inference.load(ckpt, grid, sensor, metric, order, symmetry, runtime="onnx")
        for b in beliefs(rng, grid.n):
            got = g.map(b) if kind == "map" else g.coefficients(b)
            want = ref.map(b) if kind == "map" else ref.coefficients(b)
            assert got.shape == want.shape and got.dtype == want.dtype
            # The same graph; only the float32 exp and the order of the D4 mean differ.
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6 * np.abs(want).max())
