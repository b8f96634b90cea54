"""D4 augmentation against the exact maps and coefficients of the transformed belief."""

import numpy as np
import pytest
import torch

from models.augment import ELEMENTS, transform_coefficients, transform_features, transform_maps
from models.coefs import half_coefficients, to_vectors
from models.data import metrics_for
from onboard.config import Config
from onboard.infomaps import ExactMaps
from onboard.mappers import basis_for
from onboard.sensors import FovSensor
from tests.models.conftest import grid_np

CFG = Config()
GRID = CFG.grid_geometry
SENSORS = {
    "bearing": CFG.sensor_for("bearing"),
    "fov": CFG.sensor_for("fov"),
    # Not symmetric front/back: its maps are not 180-degree periodic in heading, so a wrong
    # heading shift by half a turn cannot pass.
    "fov-asymmetric": FovSensor(p_front=0.8, p_side=0.5, p_back=0.3, front_deg=40.0,
                                back_deg=150.0),
}


def _targets(maps, basis, belief, metric, modality, order):
    phi = maps.distribution(belief, metric)
    coef = basis.coefficients(phi)
    if modality == "fov":
        coef = half_coefficients(coef, order)
        vec = np.concatenate([coef.real.ravel(), coef.imag.ravel()])
    else:
        vec = coef.ravel()
    return phi, vec


@pytest.mark.parametrize("name", list(SENSORS))
def test_every_element_matches_the_exact_recomputation(name):
    sensor = SENSORS[name]
    modality = sensor.modality
    order = CFG.fourier.r2_order if modality == "bearing" else CFG.fourier.se2_order
    maps = ExactMaps(GRID, sensor)
    basis = basis_for(GRID, sensor, CFG.fourier.r2_order, CFG.fourier.se2_order)
    rng = np.random.default_rng()  # fresh inputs every run
    belief = rng.dirichlet(np.full(GRID.n**2, 0.3)).reshape(GRID.n, GRID.n)
    for metric in metrics_for(modality):
        phi, vec = _targets(maps, basis, belief, metric, modality, order)
        phi_t = torch.from_numpy(phi)[None]
        vec_t = torch.from_numpy(vec)[None]
        mean = torch.from_numpy(rng.normal(size=vec.size))
        for element in ELEMENTS:
            moved = grid_np(belief, element)
            phi_g, vec_g = _targets(maps, basis, moved, metric, modality, order)
            got_map = transform_maps(phi_t, element, modality)[0].numpy()
            assert np.abs(got_map - phi_g).max() <= 1e-12 * phi.max(), (element, metric)
            got_coef = transform_coefficients(vec_t, element, modality, order)[0].numpy()
            assert np.abs(got_coef - vec_g).max() <= 1e-12 * np.abs(vec).max(), (element, metric)
            # Normalised vectors: un-normalise, transform, normalise.
            norm = transform_coefficients((vec_t - mean) / 3.0, element, modality, order,
                                          mean=mean, scale=3.0)
            assert torch.allclose(norm * 3.0 + mean, torch.from_numpy(vec_g), atol=1e-10)
            got_b = transform_features(torch.from_numpy(belief)[None], element)[0].numpy()
            assert np.array_equal(got_b, moved)


def test_elements_are_distinct_and_the_group_is_closed():
    rng = np.random.default_rng()
    x = torch.from_numpy(rng.normal(size=(1, 2, 8, 8)))
    images = [transform_features(x, g) for g in ELEMENTS]
    for i in range(len(images)):
        for j in range(i):
            assert not torch.equal(images[i], images[j])
    for g in ELEMENTS:
        for h in ELEMENTS:
            gh = transform_features(transform_features(x, h), g)
            assert any(torch.equal(gh, im) for im in images)


def test_even_q_vectors_transform_like_the_full_ones():
    sensor = SENSORS["fov"]
    order = CFG.fourier.se2_order
    maps = ExactMaps(GRID, sensor)
    basis = basis_for(GRID, sensor, CFG.fourier.r2_order, order)
    rng = np.random.default_rng()
    belief = rng.dirichlet(np.full(GRID.n**2, 0.3)).reshape(GRID.n, GRID.n)
    half = half_coefficients(basis.coefficients(maps.distribution(belief, "mutual")), order)
    full = torch.from_numpy(to_vectors(half[None], "fov").astype(np.float64))
    even = torch.from_numpy(to_vectors(half[None], "fov", q_step=2).astype(np.float64))
    for element in ELEMENTS:
        want = transform_coefficients(full, element, "fov", order).view(2, order + 1, -1)
        got = transform_coefficients(even, element, "fov", order, q_step=2).view(2, -1,
                                                                                 want.shape[-1])
        assert torch.allclose(got, want[:, ::2], atol=1e-6 * float(full.abs().max()))


def test_fov_headings_must_divide_by_four():
    with pytest.raises(ValueError, match="divisible by 4"):
        transform_maps(torch.zeros(1, 4, 4, 6), (0, 1), "fov")


def test_vectors_layout_matches_to_vectors():
    # to_vectors is the layout the training targets use; the test above builds the same one.
    rng = np.random.default_rng()
    half = rng.normal(size=(2, 18, 35, 17)) + 1j * rng.normal(size=(2, 18, 35, 17))
    vec = to_vectors(half, "fov")
    assert np.allclose(vec[0], np.concatenate([half[0].real.ravel(), half[0].imag.ravel()]))
