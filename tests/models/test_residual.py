"""The residual input channel (``BeliefFeatures.residual``): the belief without its peak."""

import math

import numpy as np
import pytest
import torch

from models.augment import ELEMENTS, score_matrix, transform_features
from models.checkpoint import Inference, read_checkpoint
from models.nets import BeliefFeatures, build
from models.train import checkpoint_path
from tests.conftest import random_belief
from tests.models.conftest import CASES, grid_np
from tests.models.test_symmetrise import _as_array, _moved_output


def _residual_loop(belief: np.ndarray, clip: float = 20.0, scale: float = 10.0,
                   linear: bool = False) -> np.ndarray:
    """The channel written out cell by cell from its definition, in float64 (``linear``: the
    renormalised residual times n^2 itself, without the clipped log)."""
    n1, n2 = belief.shape
    b = belief / belief.sum()
    top = max(b[i, j] for i in range(n1) for j in range(n2))
    rest = np.zeros_like(b)
    for i in range(n1):
        for j in range(n2):
            if b[i, j] < top:
                rest[i, j] = b[i, j]
    mass = rest.sum()
    out = np.empty_like(b)
    for i in range(n1):
        for j in range(n2):
            value = rest[i, j] / mass * n1 * n2 if mass > 0 else 0.0
            out[i, j] = value if linear else math.log(max(value, math.exp(-clip))) / scale
    return out


def _beliefs(rng, n):
    """Broad, peaked, one cell with residual mass 1e-20 of it, a tie, uniform, a bare delta."""
    spike = np.exp(-60.0 + 10.0 * rng.random((n, n)))
    spike[rng.integers(n), rng.integers(n)] = 1.0
    tie = rng.random((n, n)) * 1e-6
    tie[1, 2] = tie[n - 2, n - 3] = 1.0
    delta = np.zeros((n, n))
    delta[3, 4] = 1.0
    return [random_belief(rng, n, "broad"), random_belief(rng, n, "peaked"), spike, tie,
            np.ones((n, n)), delta]


@pytest.mark.parametrize("n", [9, 28])
def test_residual_channel_matches_the_loop(n):
    rng = np.random.default_rng()
    features = BeliefFeatures(residual=True)
    for belief in _beliefs(rng, n):
        x = features(torch.from_numpy(belief.astype(np.float32))[None])
        assert x.shape == (1, 3, n, n) and torch.isfinite(x).all()
        np.testing.assert_allclose(x[0, 2].numpy(), _residual_loop(belief.astype(np.float32)),
                                   atol=2e-6)
        # The first two channels are the two-channel features unchanged.
        base = BeliefFeatures()(torch.from_numpy(belief.astype(np.float32))[None])
        torch.testing.assert_close(x[:, :2], base)


@pytest.mark.parametrize("with_log", [True, False])
def test_linear_residual_channel_matches_the_loop(with_log):
    """``residual_linear``: one more channel, last, with or without the log one."""
    rng = np.random.default_rng()
    n = 9
    features = BeliefFeatures(residual=with_log, residual_linear=True)
    assert features.channels == 3 + with_log
    for belief in _beliefs(rng, n):
        b32 = belief.astype(np.float32)
        x = features(torch.from_numpy(b32)[None])
        assert x.shape == (1, features.channels, n, n) and torch.isfinite(x).all()
        want = _residual_loop(b32, linear=True)
        np.testing.assert_allclose(x[0, -1].numpy(), want, rtol=1e-5, atol=1e-6 * want.max())
        if with_log:
            np.testing.assert_allclose(x[0, 2].numpy(), _residual_loop(b32), atol=2e-6)
        torch.testing.assert_close(x[:, :2], BeliefFeatures()(torch.from_numpy(b32)[None]))


def test_residual_channel_shows_what_the_log_channel_clips():
    """A peak holding all but 1e-15 of the mass: the log channel sees one cell, the residual
    channel the shape of the rest."""
    rng = np.random.default_rng()
    belief = rng.random((28, 28)) * 1e-15 / 784
    belief[5, 7] = 1.0
    x = BeliefFeatures(residual=True)(torch.from_numpy(belief.astype(np.float32))[None])[0]
    floor = -2.0
    assert int((x[1] > floor).sum()) == 1
    assert int((x[2] > floor).sum()) == 28 * 28 - 1


def test_residual_channel_moves_with_the_field_symmetries():
    rng = np.random.default_rng()
    features = BeliefFeatures(residual=True)
    for belief in _beliefs(rng, 28):
        b = belief.astype(np.float32)
        x = features(torch.from_numpy(b)[None])
        for g in ELEMENTS:
            moved = features(torch.from_numpy(grid_np(b, g))[None])
            torch.testing.assert_close(moved, transform_features(x, g), rtol=1e-6, atol=1e-6)


def _residual_inference(dry_models, modality, metric, kind, symmetry="none", canonical=False,
                        fp16_linear=True):
    """A dry checkpoint rebuilt with the residual channel and random weights."""
    ckpt = read_checkpoint(checkpoint_path(modality, metric, kind, dry_models))
    ckpt["features"] = {**ckpt["features"], "residual": True}
    ckpt["net_config"] = {**ckpt["net_config"], "in_channels": 3}
    with torch.random.fork_rng():
        torch.manual_seed(0)
        net = build(kind, ckpt["net_config"])
    if kind == "map":  # the shipped output layer starts at zero: give it something to move
        torch.nn.init.normal_(net.out.weight, std=0.1)
    ckpt["state_dict"] = net.state_dict()
    ckpt["canonical"] = canonical
    return Inference(ckpt, symmetry=symmetry, fp16_linear=fp16_linear)


@pytest.mark.parametrize("symmetry", ["d4", "canonical"])
@pytest.mark.parametrize("kind", ["map", "coef"])
@pytest.mark.parametrize(("modality", "metric"), CASES, ids=lambda v: str(v))
def test_residual_networks_are_exactly_equivariant(dry_models, modality, metric, kind,
                                                    symmetry):
    """A residual-channel network loads, runs in its frozen graph, and its D4 average or
    canonical pass is exactly equivariant, ties included (the channel is). The canonical pass
    is exact off the octant's edges only: a belief whose best two orientations score alike
    (the spike landing on a diagonal) has two canonical forms, and round-off picks one."""
    net = _residual_inference(dry_models, modality, metric, kind, symmetry="d4",
                              canonical=symmetry == "canonical")
    run = net.map if kind == "map" else net.coefficients
    checked = 0
    for belief in _beliefs(np.random.default_rng(), net.n)[1:4]:
        scores = np.sort(score_matrix(net.n) @ belief.ravel())
        if symmetry == "canonical" and scores[-1] - scores[-2] < 1e-6 * np.abs(scores).max():
            continue
        checked += 1
        out = run(belief)
        scale = np.abs(_as_array(net, out)).max()
        for g in ELEMENTS:
            got = _as_array(net, run(grid_np(belief, g)))
            # float32 round-off of a peaked random-weight map reaches 2.5e-5 of its peak; a
            # broken symmetry would be of the order of the peak
            assert np.abs(got - _moved_output(net, out, g)).max() <= 1e-4 * scale, g
    assert checked >= 2


@pytest.mark.parametrize("kind", ["map", "coef"])
def test_residual_network_graph_agrees_with_the_eager_network(dry_models, kind):
    net = _residual_inference(dry_models, "bearing", "mutual", kind, fp16_linear=False)
    for belief in _beliefs(np.random.default_rng(), net.n)[1:4]:
        y = net.raw(torch.from_numpy(belief.astype(np.float32))[None])[0].numpy()
        if kind == "map":
            want = np.exp(y.astype(np.float64))
            np.testing.assert_allclose(net.map(belief), want / want.sum(), rtol=1e-4,
                                       atol=1e-7 * want.max())
        else:
            want = y * net._scale + net._mean.numpy()
            got = _as_array(net, net.coefficients(belief)).ravel()
            assert np.abs(got - want).max() <= 1e-5 * np.abs(want).max()


def test_fine_tuning_refuses_other_features(tmp_path, config):
    from models.train import TrainSettings, train_case

    grid, sensor = config.grid_geometry, config.sensor_for("bearing")
    train_case(grid, sensor, "mutual", "coef", dry_run=True, out_dir=tmp_path / "a",
               settings=TrainSettings(epochs=1, residual=True), progress=False)
    path = checkpoint_path("bearing", "mutual", "coef", tmp_path / "a")
    ckpt = read_checkpoint(path)
    assert ckpt["features"]["residual"] is True and ckpt["net_config"]["in_channels"] == 3
    with pytest.raises(ValueError, match="input features"):
        train_case(grid, sensor, "mutual", "coef", dry_run=True, out_dir=tmp_path / "b",
                   settings=TrainSettings(epochs=1), progress=False, init_from=path)
