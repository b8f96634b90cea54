"""Mixture beliefs (``models.data.mixture_beliefs``): a peak on one cell plus an early belief's
spread, made from training searches with their exact maps."""

import numpy as np

from models.data import (
    MIXTURE_LOG10_REST,
    DataSpec,
    _exact,
    generate,
    load_or_make_mixtures,
    mixture_beliefs,
)
from onboard.geometry import Grid
from onboard.sensors import BearingSensor
from tests.conftest import random_belief

GRID = Grid(size_m=100.0, n=12, headings=36)


def test_each_mixture_is_a_peak_plus_its_source_scaled():
    rng = np.random.default_rng()
    sources = np.stack([random_belief(rng, 9, kind) for kind in ("dirichlet", "sparse")] * 3)
    mix, source = mixture_beliefs(sources, 40, np.random.default_rng(rng.integers(1 << 31)))
    assert mix.shape == (40, 9, 9) and source.shape == (40,)
    lo, hi = (10.0 ** e for e in MIXTURE_LOG10_REST)
    for m, s in zip(mix, source, strict=True):
        b = sources[s] / sources[s].sum()
        np.testing.assert_allclose(m.sum(), 1.0, rtol=1e-12)
        peak = np.unravel_index(np.argmax(m), m.shape)
        assert b[peak] > 0  # the peak sits where the source has mass
        off = np.ones(m.shape, dtype=bool)
        off[peak] = False
        # Off the peak, mixture = e * source, the same e everywhere.
        ratio = m[off][b[off] > 0] / b[off][b[off] > 0]
        e = ratio.mean()
        np.testing.assert_allclose(ratio, e, rtol=1e-9)
        assert lo * (1 - 1e-9) <= e <= hi * (1 + 1e-9)
        np.testing.assert_allclose(m[peak], 1.0 - e + e * b[peak], rtol=1e-12)


def test_mixtures_carry_their_exact_maps_and_are_cached(data_dir):
    spec = DataSpec.make(GRID, BearingSensor(), seed=3, counts={"greedy": 2, "random": 1},
                         steps=8, se2_order=5)
    data = generate(spec, workers=1, progress=False)
    rows = np.arange(len(data["search"]))[: 2 * spec.steps]  # the greedy searches only
    mix = load_or_make_mixtures(spec, data, rows, 6, seed=1, progress=False)
    assert mix["belief"].shape == (6, 12, 12)
    assert set(mix) == set(data)
    np.testing.assert_array_equal(mix["search"], -1 - np.arange(6))
    assert (np.asarray(mix["controller"]) == 0).all()  # greedy sources only
    _, _, maps, basis = _exact(spec)
    for k in range(6):
        b = np.asarray(mix["belief"][k], dtype=np.float64)
        assert b.max() >= 1 - 10.0 ** MIXTURE_LOG10_REST[1] - 1e-6
        for metric in ("fisher", "mutual"):
            phi = np.asarray(mix[f"map_{metric}"][k], dtype=np.float64)
            want = maps.distribution(b / b.sum(), metric)
            # the map was made from the float64 belief, the stored belief is float32
            np.testing.assert_allclose(phi, want, rtol=2e-3, atol=1e-6 * want.max())
            np.testing.assert_allclose(np.asarray(mix[f"coef_{metric}"][k]),
                                       basis.coefficients(phi), rtol=1e-4, atol=1e-6)
    again = load_or_make_mixtures(spec, data, rows, 6, seed=1, progress=False)
    assert isinstance(again["belief"], np.memmap)  # from the cache
    for key in mix:
        np.testing.assert_array_equal(np.asarray(again[key]), np.asarray(mix[key]))
    other = load_or_make_mixtures(spec, data, rows, 6, seed=2, progress=False)
    assert not np.array_equal(np.asarray(other["belief"]), np.asarray(mix["belief"]))


def test_training_with_mixtures_adds_them_to_the_training_set_only(tmp_path, config):
    from models.checkpoint import checkpoint_path, read_checkpoint
    from models.train import TrainSettings, train_case

    grid, sensor = config.grid_geometry, config.sensor_for("bearing")
    plain = train_case(grid, sensor, "fisher", "coef", dry_run=True, out_dir=tmp_path / "a",
                       settings=TrainSettings(epochs=1), progress=False)
    mixed = train_case(grid, sensor, "fisher", "coef", dry_run=True, out_dir=tmp_path / "b",
                       settings=TrainSettings(epochs=1, mixtures=12), progress=False)
    assert mixed["samples_train"] == plain["samples_train"] + 12
    assert mixed["samples_val"] == plain["samples_val"]
    meta = read_checkpoint(checkpoint_path("bearing", "fisher", "coef", tmp_path / "b"))["meta"]
    assert meta["settings"]["mixtures"] == 12 and meta["mixtures"].startswith("12 from")
    assert "mixture beliefs" in (tmp_path / "b" / "bearing_fisher_coef.md").read_text()
