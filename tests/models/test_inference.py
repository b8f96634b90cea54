"""``Inference`` runs frozen TorchScript graphs; they must compute exactly what the eager
network computes, single pass and D4-averaged, on fresh random beliefs."""

import numpy as np
import pytest
import torch

from models.augment import symmetrised_log_maps, symmetrised_vectors
from models.checkpoint import Inference, checkpoint_path
from tests.conftest import random_belief
from tests.models.conftest import CASES


def _load(dry_models, config, modality, metric, kind, symmetry):
    path = checkpoint_path(modality, metric, kind, dry_models)
    return Inference.load(path, config.grid_geometry, config.sensor_for(modality), metric,
                          symmetry=symmetry)


def _eager(net, belief):
    """The network's output written out with the eager module and no frozen graph."""
    features = net.features(torch.from_numpy(belief.astype(np.float32))[None])
    with torch.inference_mode():
        if net.symmetry == "d4" and net.kind == "map":
            return symmetrised_log_maps(net.net, features, net.modality)
        if net.symmetry == "d4":
            return symmetrised_vectors(net.net, features, net.modality, net.order, net._mean,
                                       net._scale, net.q_step)
        return net.net(features)[0]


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



def test_frozen_falls_back_to_the_eager_module_without_torchscript(monkeypatch):
    from models.checkpoint import frozen

    module = torch.nn.Linear(2, 2)
    assert isinstance(frozen(module, torch.zeros(1, 2)), torch.jit.ScriptModule)
    monkeypatch.delattr(torch.jit, "freeze")
    assert frozen(module, torch.zeros(1, 2)) is module
