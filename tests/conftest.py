import numpy as np
import pytest


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def random_belief(rng, n, kind="dirichlet"):
    """Fresh random beliefs of several shapes: flat-ish, peaked, and sparse."""
    if kind == "dirichlet":
        b = rng.dirichlet(np.ones(n * n)).reshape(n, n)
    elif kind == "peaked":
        c = rng.uniform(0, n, 2)
        i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        b = np.exp(-((i - c[0]) ** 2 + (j - c[1]) ** 2) / (2 * rng.uniform(0.7, 3.0) ** 2))
    else:
        b = rng.random((n, n)) * (rng.random((n, n)) < 0.2)
        b[rng.integers(n), rng.integers(n)] += 1.0
    return b / b.sum()
