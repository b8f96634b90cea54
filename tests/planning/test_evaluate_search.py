"""``onboard evaluate-search``: JSON shape on a tiny run, and determinism from the seed."""

import json

import pytest

from onboard.cli import main
from onboard.commands import evaluate_search as es

KEYS = {"planner", "maps", *es.ROW_FIELDS}
NUMBERS = {"error_m_median", "error_m_p90", "time_to_10m_s_median", "plan_ms_median"}


def run_json(capsys, *extra):
    assert (
        main(
            [
                "evaluate-search",
                "--searches",
                "2",
                "--steps",
                "6",
                "--processes",
                "1",
                "--json",
                *extra,
            ]
        )
        == 0
    )
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.strip()]
    return [json.loads(ln) for ln in lines]


def test_json_shape_both_modalities(capsys):
    tables = run_json(capsys, "--seed", "3", "--steps", "4")
    assert [t["modality"] for t in tables] == ["bearing", "fov"]
    for t in tables:
        assert set(t) == {"modality", "scenario", "rows"} and t["scenario"] == "nominal"
        assert [(r["planner"], r["maps"]) for r in t["rows"]] == list(es.ROWS)
        for r in t["rows"]:
            assert set(r) == KEYS
            if r["maps"] != "network":  # network rows are null until checkpoints exist
                assert all(isinstance(r[k], float) for k in NUMBERS), r
                assert 0.0 < r["time_to_10m_s_median"] <= 4.0
                assert r["false_fixes"] is None  # the emitter is in the field
                assert r["coverage90"] is None  # 4 s of readings, none after the first 10 s


def test_scenarios_rows_and_their_figures(capsys):
    tables = run_json(capsys, "--modality", "fov", "--rows", "lawnmower/none", "--scenario",
                      "sigma20", "--scenario", "outside", "--scenario", "absent", "--scenario",
                      "gnss")  # fmt: skip
    # sigma20 is a bearing scenario: the FOV run skips it.
    assert [(t["scenario"], len(t["rows"])) for t in tables] == [("outside", 1), ("absent", 1),
                                                                 ("gnss", 1)]  # fmt: skip
    outside, absent, gnss = (t["rows"][0] for t in tables)
    assert isinstance(gnss["error_m_median"], float) and gnss["false_fixes"] is None
    assert isinstance(outside["error_m_median"], float) and outside["false_fixes"] in (0, 1, 2)
    assert absent["error_m_median"] is None and absent["coverage90"] is None
    assert absent["false_fixes"] in (0, 1, 2)
    assert 0.0 <= absent["p_absent_final_median"] <= 1.0


def test_worlds_unlike_the_model():
    import math

    import numpy as np

    from onboard.geometry import Grid
    from onboard.sensors import BearingSensor, FovSensor, Pose

    g = Grid()
    sensor = BearingSensor()
    for i in range(20):
        (n, e), start, measure = es.world("outside", g, sensor, 0, i)
        beyond = max(-n, n - g.size_m, -e, e - g.size_m)
        assert 30.0 <= beyond <= 80.0 and measure is None
        assert start == es.scenario(g, 0, i)[1]  # the same start as every other scenario
        target, _, measure = es.world("absent", g, sensor, 0, i)
        assert math.isnan(target[0]) and 0.0 <= measure(start, np.random.default_rng(i)) < 360
    # sigma20: the readings' spread is 20 degrees where the model says 10.
    target, _, measure = es.world("sigma20", g, sensor, 0, 0)
    rng = np.random.default_rng(7)
    pose = Pose(target[0] - 50.0, target[1])  # the emitter due north
    z = np.array([measure(pose, rng) for _ in range(2000)])
    assert np.std((z + 180) % 360 - 180) == pytest.approx(20.0, rel=0.1)
    # heading5: a bearing 5 degrees clockwise of the truth; FOV readings along the true heading.
    target, _, measure = es.world("heading5", g, sensor, 0, 0)
    z = np.array([measure(pose, rng) for _ in range(2000)])
    assert np.mean((z + 180) % 360 - 180) == pytest.approx(es.HEADING_BIAS_DEG, abs=1.0)
    fov = FovSensor()
    target, _, measure = es.world("heading5", g, fov, 0, 0)
    # The emitter due north, just inside the front sector as the vehicle really heads, just
    # outside it as it reports.
    edge = Pose(target[0] - 50.0, target[1], fov.front_deg - 2.0 + es.HEADING_BIAS_DEG)
    hits = np.mean([measure(edge, rng) for _ in range(4000)])
    assert hits == pytest.approx(fov.p_front, abs=0.03)


def test_the_gnss_world_measures_from_where_the_vehicle_really_is():
    """Readings from the reported pose less a Gauss-Markov error, against a loop over the
    recursion written out."""
    import math

    import numpy as np

    from onboard.sensors import BearingSensor, Pose

    class Where(BearingSensor):  # "reads" the pose it is read from
        def sample(self, pose, target, rng):
            return pose.north_m, pose.east_m

    measure = es.gnss_error(Where(), (0.0, 0.0), np.random.default_rng(11))
    seen = [np.subtract((10.0, 20.0), measure(Pose(10.0, 20.0), None)) for _ in range(3000)]
    a = math.exp(-1.0 / es.GNSS_TAU_S)
    r = np.random.default_rng(11)
    bias, want = r.normal(0.0, es.GNSS_SIGMA_M, 2), []
    for _ in range(3000):
        want.append(bias)
        bias = a * bias + es.GNSS_SIGMA_M * math.sqrt(1 - a * a) * r.normal(0.0, 1.0, 2)
    assert np.allclose(seen, want, atol=1e-9)


def test_a_gauss_markov_error_keeps_its_spread_and_correlation():
    """The process the GNSS world and the simulated autopilot's GPS share, run for 100,000
    steps: spread sigma an axis, correlation exp(-dt / tau) from one step to the next."""
    import math

    import numpy as np

    from onboard.simulate import GaussMarkov

    g = GaussMarkov(2.0, 5.0, np.random.default_rng(0))
    x = np.array([g.step(0.5).copy() for _ in range(100_000)])
    assert np.std(x, axis=0) == pytest.approx([2.0, 2.0], rel=0.03)
    for axis in range(2):
        r = np.corrcoef(x[:-1, axis], x[1:, axis])[0, 1]
        assert r == pytest.approx(math.exp(-0.5 / 5.0), abs=0.005)


def test_deterministic_from_seed(capsys):
    a = run_json(capsys, "--modality", "fov", "--seed", "5")
    b = run_json(capsys, "--modality", "fov", "--seed", "5")
    strip = lambda t: [{k: v for k, v in r.items() if k != "plan_ms_median"} for r in t["rows"]]  # noqa: E731
    assert strip(a[0]) == strip(b[0])


def test_scenarios_shared_and_seeded():
    from onboard.geometry import Grid

    g = Grid()
    assert es.scenario(g, 1, 4) == es.scenario(g, 1, 4)
    assert es.scenario(g, 1, 4) != es.scenario(g, 2, 4)


def test_report_writes_markdown_and_png(tmp_path, capsys):
    assert (
        main(
            [
                "evaluate-search",
                "--searches",
                "1",
                "--steps",
                "4",
                "--processes",
                "1",
                "--modality",
                "fov",
                "--report",
                str(tmp_path),
            ]
        )
        == 0
    )
    text = (tmp_path / "search.md").read_text()
    assert "| planner | maps |" in text
    # The report names the command that regenerates it, the options that shaped it included.
    assert f"--modality fov --report {tmp_path}`" in text
    assert (tmp_path / "trajectories_fov.png").stat().st_size > 1000


def test_bad_planner_option():
    with pytest.raises(ValueError, match="KEY=VALUE"):
        es.parse_options(["horizon"])


@pytest.mark.parametrize("symmetry", ["d4", "none"])
def test_network_rows_follow_the_configs_maps_symmetry(tmp_path, symmetry):
    path = tmp_path / "c.yaml"
    path.write_text(f"maps: {{symmetry: {symmetry}}}\n")
    key = ("bearing", "ergodic", "network", "mutual", (), str(path))
    try:
        _, _, mapper, _ = es._setup(key)
    finally:
        es._CACHE.pop(key, None)
    assert mapper.symmetry == symmetry


def test_an_area_of_a_kilometre_is_searched_with_a_grid_that_follows_the_belief(capsys, tmp_path):
    """The ergodic planner from the area's centre finds the emitter to well under a 28-cell
    grid's 36 m cell; the lawnmower mows the whole area meanwhile."""
    (table,) = run_json(capsys, "--modality", "bearing", "--rows", "ergodic/exact", "--rows",
                        "lawnmower/none", "--area-m", "1000", "--start", "centre", "--steps",
                        "100", "--searches", "1", "--report", str(tmp_path))
    ergodic, lawnmower = table["rows"]
    assert ergodic["error_m_median"] < 3.0 and ergodic["time_to_10m_s_median"] < 100
    assert lawnmower["planner"] == "lawnmower" and lawnmower["error_m_median"] is not None
    text = (tmp_path / "search.md").read_text()
    assert "--area-m 1000 --start centre" in text
    assert (tmp_path / "trajectories_bearing.png").stat().st_size > 1000


def test_rssi_rows_exact_and_no_network(capsys):
    """RSSI flies on exact maps; it has no networks, so its network row is null (a note)."""
    (table,) = run_json(capsys, "--modality", "rssi", "--rows", "greedy/exact", "--rows",
                        "ergodic/exact", "--rows", "ergodic/network")
    assert table["modality"] == "rssi"
    greedy, ergodic, network = table["rows"]
    for r in (greedy, ergodic):
        assert all(isinstance(r[k], float) for k in NUMBERS), r
    assert network["error_m_median"] is None and network["plan_ms_median"] is None


def test_rssi_worlds_draw_the_transmit_power_per_search():
    import numpy as np

    from onboard.geometry import Grid
    from onboard.sensors import Pose, RssiSensor

    g, sensor = Grid(), RssiSensor()
    powers = [es.emitter_power_dbm(sensor, 0, i) for i in range(8)]
    assert all(sensor.p0_min_dbm <= p <= sensor.p0_max_dbm for p in powers)
    assert len(set(powers)) == 8 and powers == [es.emitter_power_dbm(sensor, 0, i)
                                                for i in range(8)]
    target, start, measure = es.world("nominal", g, sensor, 0, 2)
    pose = Pose(target[0] + 10.0, target[1])  # 10 m away: 20 dB below the power at 1 m
    rng = np.random.default_rng(0)
    z = np.array([measure(pose, rng) for _ in range(4000)])
    assert z.mean() == pytest.approx(powers[2] - 20.0, abs=0.3)
    _, _, absent = es.world("absent", g, sensor, 0, 2)
    assert sensor.z_min_dbm <= absent(start, rng) <= sensor.z_max_dbm
