"""The networks' input features in numpy against the equations written out cell by cell."""

import math

import numpy as np
import pytest

from onboard.inference.features import belief_features


def features_by_loop(b, log_clip, log_scale, residual, residual_linear):
    n = b.shape[0]
    total = sum(float(v) for v in b.ravel())
    x = [[float(b[i, j]) / total * n * n for j in range(n)] for i in range(n)]

    def log(v):
        return math.log(max(v, math.exp(-log_clip))) / log_scale

    planes = [x, [[log(v) for v in row] for row in x]]
    if residual or residual_linear:
        top = max(max(row) for row in x)
        rest = [[0.0 if v >= top else v for v in row] for row in x]
        mass = sum(sum(row) for row in rest)
        rest = [[v / mass * n * n if mass > 0 else 0.0 for v in row] for row in rest]
        if residual:
            planes.append([[log(v) for v in row] for row in rest])
        if residual_linear:
            planes.append(rest)
    return np.array(planes)[None]


@pytest.mark.parametrize("residual,residual_linear", [(False, False), (True, False),
                                                      (False, True), (True, True)])
def test_features_match_the_equations(residual, residual_linear):
    rng = np.random.default_rng()
    for k in range(6):
        b = rng.gamma(0.2, size=(7, 7)) ** (1 + k)
        if k == 5:
            b[2, 3] = b[4, 4] = b.max() * 2  # tied maxima both go
        b = b.astype(np.float32)
        got = belief_features(b, 20.0, 10.0, residual, residual_linear)
        want = features_by_loop(b, 20.0, 10.0, residual, residual_linear)
        assert got.shape == want.shape and got.dtype == np.float32
        np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-6)


def test_uniform_belief_has_an_empty_residual():
    b = np.full((5, 5), 1 / 25, dtype=np.float32)
    f = belief_features(b, 20.0, 10.0, True, True)
    np.testing.assert_allclose(f[0, 0], 1.0, rtol=1e-6)
    np.testing.assert_allclose(f[0, 2], -2.0, rtol=1e-6)  # log of the floor: -log_clip / scale
    assert not f[0, 3].any()
