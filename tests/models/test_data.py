import numpy as np
import pytest

from models.controllers import Lawnmower, RandomWalk
from models.data import DataSpec, generate, load_or_generate
from onboard.geometry import Grid
from onboard.sensors import BearingSensor, FovSensor

GRID = Grid(size_m=100.0, n=12, headings=36)
COUNTS = {"greedy": 1, "random": 1, "lawnmower": 1}


@pytest.mark.parametrize("sensor", [BearingSensor(), FovSensor()], ids=["bearing", "fov"])
def test_same_seed_same_data_whatever_the_workers(sensor):
    spec = DataSpec.make(GRID, sensor, seed=5, counts=COUNTS, steps=3, se2_order=5)
    a = generate(spec, workers=1, progress=False)
    b = generate(spec, workers=2, progress=False)
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert a["belief"].shape == (9, 12, 12) and a["belief"].dtype == np.float32
    if sensor.modality == "bearing":
        assert a["map_fisher"].shape == (9, 12, 12) and a["coef_mutual"].shape == (9, 6, 6)
    else:
        assert a["map_mutual"].shape == (9, 12, 12, 36)
        assert a["coef_mutual"].shape == (9, 6, 11, 5) and a["coef_mutual"].dtype == np.complex64
    np.testing.assert_allclose(a["map_mutual"].reshape(9, -1).sum(1), 1.0, rtol=1e-5)


def test_other_seed_or_purpose_gives_other_searches():
    base = DataSpec.make(GRID, BearingSensor(), seed=5, counts={"random": 2}, steps=2)
    other = DataSpec.make(GRID, BearingSensor(), seed=6, counts={"random": 2}, steps=2)
    held_out = DataSpec.make(GRID, BearingSensor(), seed=5, counts={"random": 2}, steps=2,
                             purpose="evaluate")
    a, b, c = (generate(s, workers=1, progress=False)["belief"] for s in (base, other, held_out))
    assert not np.array_equal(a, b) and not np.array_equal(a, c)
    assert len({base.key(), other.key(), held_out.key()}) == 3


def test_cache_round_trip(data_dir):
    """A freshly generated set comes back memory-mapped from its cache (not held in memory
    beside it), the same arrays as generated, and a second load reads the same cache."""
    spec = DataSpec.make(GRID, BearingSensor(), seed=1, counts={"random": 2}, steps=2)
    fresh = load_or_generate(spec, workers=1, progress=False)
    assert (data_dir / spec.key() / "spec.json").is_file()
    assert all(isinstance(v, np.memmap) for v in fresh.values())
    in_memory = generate(spec, workers=1, progress=False)
    cached = load_or_generate(spec, workers=1, progress=False)
    assert set(fresh) == set(in_memory) == set(cached)
    for k in fresh:
        np.testing.assert_array_equal(fresh[k], in_memory[k])
        np.testing.assert_array_equal(fresh[k], cached[k])
    assert not any(isinstance(v, np.memmap)
                   for v in load_or_generate(spec, workers=1, progress=False,
                                             cache=False).values())


@pytest.mark.parametrize("sensor", [BearingSensor(), FovSensor()], ids=["bearing", "fov"])
def test_controllers_stay_in_the_field(sensor):
    from onboard.simulate import random_start, simulate_search

    rng = np.random.default_rng(3)
    for planner in (RandomWalk(GRID, sensor, rng), Lawnmower(GRID, sensor, spacing_m=20.0)):
        r = simulate_search(GRID, sensor, planner, (50.0, 50.0), random_start(GRID, rng), 40, rng)
        assert all(GRID.contains(p.north_m, p.east_m) for p in r.poses)


def test_bad_controller_is_named():
    with pytest.raises(ValueError, match="spiral"):
        DataSpec.make(GRID, BearingSensor(), seed=1, counts={"spiral": 1})
