"""The information maps at every scale: a belief over the cells of a field scaled uniformly gives
the same normalised map, and coefficients that scale as 1 / L; the shipped networks serve any
field side."""

import numpy as np
import pytest

from onboard.geometry import Grid
from onboard.mappers import ExactMapper, NetworkMapper
from onboard.sensors import BearingSensor, FovSensor
from tests.conftest import random_belief

CASES = [("bearing", "mutual"), ("bearing", "fisher"), ("fov", "mutual")]


def sensor_of(modality):
    return BearingSensor() if modality == "bearing" else FovSensor()


@pytest.mark.parametrize("modality,metric", CASES)
def test_exact_maps_do_not_depend_on_the_fields_side(modality, metric):
    rng = np.random.default_rng()
    n = 9
    small, large = Grid(size_m=100.0, n=n), Grid(size_m=float(rng.uniform(150, 5000)), n=n)
    a = ExactMapper(small, sensor_of(modality), metric)
    b = ExactMapper(large, sensor_of(modality), metric)
    for kind in ("dirichlet", "gaussian", "sparse"):
        belief = random_belief(rng, n, kind)
        assert np.abs(a.map(belief) - b.map(belief)).max() < 1e-12
        ratio = small.size_m / large.size_m
        np.testing.assert_allclose(b.coefficients(belief), a.coefficients(belief) * ratio,
                                   rtol=1e-9, atol=1e-15)


def test_raw_fisher_information_scales_as_one_over_the_side_squared():
    from onboard.infomaps import ExactMaps

    rng = np.random.default_rng()
    belief = random_belief(rng, 9, "gaussian")
    k = float(rng.uniform(2, 20))
    raw_small = ExactMaps(Grid(size_m=100.0, n=9), BearingSensor()).raw(belief, "fisher")
    raw_large = ExactMaps(Grid(size_m=100.0 * k, n=9), BearingSensor()).raw(belief, "fisher")
    # det of a 2 x 2 matrix of 1 / r^2 terms: k^-4.
    np.testing.assert_allclose(raw_large, raw_small * k**-4, rtol=1e-10)


@pytest.mark.parametrize("modality,metric", CASES)
def test_shipped_networks_serve_a_field_of_any_side(modality, metric):
    rng = np.random.default_rng()
    home, far = Grid(), Grid(size_m=float(rng.uniform(300, 5000)))
    a = NetworkMapper(home, sensor_of(modality), metric)
    b = NetworkMapper(far, sensor_of(modality), metric)
    belief = random_belief(rng, home.n, "gaussian")
    np.testing.assert_array_equal(a.map(belief), b.map(belief))
    exact = ExactMapper(far, sensor_of(modality), metric).coefficients(belief)
    got = b.coefficients(belief)
    # As close to the exact coefficients at the far scale as at home, relative to their size.
    home_err = np.abs(a.coefficients(belief) - ExactMapper(home, sensor_of(modality),
                                                           metric).coefficients(belief)).max()
    assert np.abs(got - exact).max() == pytest.approx(home_err * home.size_m / far.size_m,
                                                      rel=1e-5)
