"""``Inference`` runs frozen TorchScript graphs; they must compute exactly what the eager
network computes, single pass and D4-averaged, on fresh random beliefs; with float16 weights in
the fully connected layers (the default), what the eager network computes with its weights
rounded so."""

import copy

import numpy as np
import pytest
import torch

from models.augment import symmetrised_log_maps, symmetrised_vectors
from models.checkpoint import Inference, checkpoint_path
from tests.conftest import random_belief
from tests.models.conftest import CASES


def _load(dry_models, config, modality, metric, kind, symmetry, fp16_linear=False):
    path = checkpoint_path(modality, metric, kind, dry_models)
    return Inference.load(path, config.grid_geometry, config.sensor_for(modality), metric,
                          symmetry=symmetry, fp16_linear=fp16_linear)


def _rounded(net: torch.nn.Module) -> torch.nn.Module:
    """A copy of ``net`` with every fully connected weight rounded to float16 (the biases stay
    float32, as in the packed kernel)."""
    out = copy.deepcopy(net)
    with torch.no_grad():
        for m in out.modules():
            if isinstance(m, torch.nn.Linear):
                m.weight.copy_(m.weight.half().float())
    return out


def _eager(net, belief, module=None):
    """The network's output written out with the eager module and no frozen graph."""
    module = net.net if module is None else module
    features = net.features(torch.from_numpy(belief.astype(np.float32))[None])
    with torch.inference_mode():
        if net.symmetry == "d4" and net.kind == "map":
            return symmetrised_log_maps(module, features, net.modality)
        if net.symmetry == "d4":
            return symmetrised_vectors(module, features, net.modality, net.order, net._mean,
                                       net._scale, net.q_step)
        return module(features)[0]


@pytest.mark.parametrize("symmetry", ["none", "d4"])
@pytest.mark.parametrize("kind", ["map", "coef"])
@pytest.mark.parametrize(("modality", "metric"), CASES, ids=lambda v: str(v))
def test_frozen_inference_equals_the_eager_network(dry_models, config, modality, metric, kind,
                                                   symmetry):
    net = _load(dry_models, config, modality, metric, kind, symmetry)
    rng = np.random.default_rng()
    for shape in ("dirichlet", "peaked", "sparse"):
        belief = random_belief(rng, config.grid.n, shape)
        want = _eager(net, belief)
        if kind == "map":
            q = np.exp(want.numpy().astype(np.float64))
            np.testing.assert_array_equal(net.map(belief), q / q.sum())
        else:
            y = (want * net._scale + net._mean).numpy()
            np.testing.assert_array_equal(net.coefficients(belief), net.decode(y))


@pytest.mark.parametrize("symmetry", ["none", "d4"])
@pytest.mark.parametrize("kind", ["map", "coef"])
@pytest.mark.parametrize(("modality", "metric"), CASES, ids=lambda v: str(v))
def test_fp16_linear_inference_equals_the_eager_network_with_rounded_weights(
        dry_models, config, modality, metric, kind, symmetry):
    net = _load(dry_models, config, modality, metric, kind, symmetry, fp16_linear=True)
    rounded = _rounded(net.net)
    rng = np.random.default_rng()

    def output(y):
        if kind == "map":
            q = np.exp(y.numpy().astype(np.float64))
            return q / q.sum()
        return net.decode((y * net._scale + net._mean).numpy())

    for shape in ("dirichlet", "peaked", "sparse"):
        belief = random_belief(rng, config.grid.n, shape)
        want = output(_eager(net, belief, rounded))
        full = output(_eager(net, belief))
        got = net.map(belief) if kind == "map" else net.coefficients(belief)
        if kind == "map":  # a dry-run map hardly reads its bottleneck: float32 noise level
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-9 * want.max())
        else:  # five times closer to the rounded network than the float32 one is to it
            # (typically 0.01-0.03 times; float32 alone would give 1)
            ratio = np.abs(got - want).max() / np.abs(full - want).max()
            assert ratio <= 0.2, (shape, ratio)


def test_frozen_falls_back_to_the_eager_module_without_torchscript(monkeypatch):
    from models.checkpoint import frozen

    module = torch.nn.Linear(2, 2)
    assert isinstance(frozen(module, torch.zeros(1, 2)), torch.jit.ScriptModule)
    monkeypatch.delattr(torch.jit, "freeze")
    assert frozen(module, torch.zeros(1, 2)) is module
