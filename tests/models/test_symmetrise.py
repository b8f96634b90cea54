"""D4-averaged inference (``symmetry="d4"``): exactly equivariant, and equal to the plain loop
over the eight elements written out one inference at a time."""

import numpy as np
import pytest
import torch

from models.augment import (
    ELEMENTS,
    inverse,
    transform_coefficients,
    transform_features,
    transform_maps,
)
from models.checkpoint import Inference, checkpoint_path
from models.coefs import half_coefficients, to_vectors
from onboard.mappers import NetworkMapper
from tests.conftest import random_belief
from tests.models.conftest import CASES, grid_np


def _load(dry_models, config, modality, metric, kind, symmetry):
    path = checkpoint_path(modality, metric, kind, dry_models)
    return Inference.load(path, config.grid_geometry, config.sensor_for(modality), metric,
                          symmetry=symmetry)


def _vector(net, coef):
    """Full coefficient array -> the flat layout ``transform_coefficients`` acts on."""
    if net.modality == "bearing":
        return torch.from_numpy(coef.reshape(1, -1))
    half = half_coefficients(coef, net.order)[None]
    return torch.from_numpy(to_vectors(half, "fov", net.q_step).astype(np.float64))


def _moved_output(net, out, element):
    if net.kind == "map":
        return transform_maps(torch.from_numpy(out)[None], element, net.modality)[0].numpy()
    return transform_coefficients(_vector(net, out), element, net.modality, net.order,
                                  q_step=net.q_step)[0].numpy()


def _as_array(net, out):
    return out if net.kind == "map" else _vector(net, out)[0].numpy()


def test_inverse_undoes_every_element():
    x = torch.from_numpy(np.random.default_rng().normal(size=(1, 2, 6, 6)))
    for g in ELEMENTS:
        assert torch.equal(transform_features(transform_features(x, g), inverse(g)), x)


@pytest.mark.parametrize("kind", ["map", "coef"])
@pytest.mark.parametrize(("modality", "metric"), CASES, ids=lambda v: str(v))
def test_symmetrised_inference_is_exactly_equivariant(dry_models, config, modality, metric,
                                                      kind):
    net = _load(dry_models, config, modality, metric, kind, "d4")
    plain = _load(dry_models, config, modality, metric, kind, "none")
    run = net.map if kind == "map" else net.coefficients
    rng = np.random.default_rng()
    belief = random_belief(rng, config.grid.n, "peaked")
    out = run(belief)
    scale = np.abs(_as_array(net, out)).max()
    broken = 0
    for g in ELEMENTS:
        want = _moved_output(net, out, g)
        got = _as_array(net, run(grid_np(belief, g)))
        assert np.abs(got - want).max() <= 2e-5 * scale, g
        # The plain network is not equivariant (which is why averaging helps).
        plain_run = plain.map if kind == "map" else plain.coefficients
        plain_out = plain_run(belief)
        plain_moved = _as_array(plain, plain_run(grid_np(belief, g)))
        broken += np.abs(plain_moved - _moved_output(plain, plain_out, g)).max() > 1e-3 * scale
    assert broken >= 1


@pytest.mark.parametrize("kind", ["map", "coef"])
@pytest.mark.parametrize(("modality", "metric"), CASES, ids=lambda v: str(v))
def test_symmetrised_inference_equals_the_loop_over_elements(dry_models, config, modality,
                                                             metric, kind):
    net = _load(dry_models, config, modality, metric, kind, "d4")
    plain = _load(dry_models, config, modality, metric, kind, "none")
    belief = random_belief(np.random.default_rng(), config.grid.n, "dirichlet")
    backs = []
    for g in ELEMENTS:
        moved = grid_np(belief, g)
        if kind == "map":
            back = _moved_output(plain, plain.map(moved), inverse(g))
            backs.append(np.log(back))
        else:
            backs.append(_moved_output(plain, plain.coefficients(moved), inverse(g)))
    mean = np.mean(backs, axis=0)
    if kind == "map":
        want = np.exp(mean - mean.max())
        want /= want.sum()
        got = net.map(belief)
        assert got.shape == want.shape and abs(got.sum() - 1.0) < 1e-9
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-7 * want.max())
    else:
        got = _as_array(net, net.coefficients(belief))
        assert np.abs(got - mean).max() <= 1e-5 * np.abs(mean).max()


def test_unknown_symmetry_is_refused(dry_models, config):
    with pytest.raises(ValueError, match="symmetry must be one of"):
        _load(dry_models, config, "bearing", "mutual", "map", "c4")


def test_network_mapper_passes_symmetry_to_both_networks(dry_models, config):
    grid, sensor = config.grid_geometry, config.sensor_for("bearing")
    mapper = NetworkMapper(grid, sensor, "mutual", folder=dry_models, symmetry="d4",
                           coefficients="network")
    assert mapper.symmetry == "d4"
    assert mapper._map.symmetry == "d4" and mapper._coef.symmetry == "d4"
    belief = random_belief(np.random.default_rng(), grid.n, "peaked")
    ref = Inference.load(checkpoint_path("bearing", "mutual", "map", dry_models),
                         config.grid_geometry, sensor, "mutual", symmetry="d4", runtime="onnx")
    want = ref.map(belief)  # the same graph over the eight views: equal to float32 rounding
    np.testing.assert_allclose(mapper.map(belief), want, rtol=2e-5, atol=1e-12)


@pytest.mark.parametrize("symmetry", ["d4", "none"])
def test_service_mapper_follows_the_maps_symmetry_key(dry_models, monkeypatch, symmetry):
    import onboard.inference.network
    from onboard.config import Config, build
    from onboard.service import build_mapper

    monkeypatch.setattr(onboard.inference.network, "NETWORKS_DIR", dry_models)
    config = build(Config, {"sensor": {"modality": "bearing"}, "maps": {"symmetry": symmetry}})
    mapper = build_mapper(config)
    assert isinstance(mapper, NetworkMapper) and mapper.symmetry == symmetry
    assert Config().maps.symmetry == "d4"


def test_d4_is_refused_at_load_for_headings_not_divisible_by_four(dry_models):
    from models.checkpoint import read_checkpoint

    ckpt = read_checkpoint(checkpoint_path("fov", "mutual", "map", dry_models))
    ckpt["grid"] = {**ckpt["grid"], "headings": 30}
    with pytest.raises(ValueError, match="divisible by 4"):
        Inference(ckpt, symmetry="d4")
    assert Inference(ckpt, symmetry="none").symmetry == "none"
