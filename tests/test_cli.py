"""The command-line contracts of ``onboard map`` and ``onboard bench``, run as subprocesses."""

import json
import subprocess
import sys

import numpy as np
import pytest

from onboard.examples import example_belief
from onboard.geometry import Grid
from onboard.infomaps import ExactMaps
from onboard.mappers import basis_for
from onboard.sensors import BearingSensor, FovSensor, RssiSensor


def onboard(*args, timeout=120):
    return subprocess.run(
        [sys.executable, "-m", "onboard.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.parametrize(
    "modality,metric,shape,coef_shape,dtype",
    [
        ("bearing", "mutual", (28, 28), (6, 6), np.float64),
        ("bearing", "fisher", (28, 28), (6, 6), np.float64),
        ("fov", "mutual", (28, 28, 36), (35, 35, 17), np.complex128),
        ("rssi", "mutual", (28, 28), (6, 6), np.float64),
    ],
)
def test_map_contract(tmp_path, rng, modality, metric, shape, coef_shape, dtype):
    belief = rng.dirichlet(np.ones(28 * 28)).reshape(28, 28)
    np.save(tmp_path / "b.npy", belief)
    r = onboard(
        "map", "--belief", str(tmp_path / "b.npy"), "--modality", modality, "--metric", metric,
        "--out", str(tmp_path / "m.npy"), "--coefficients-out", str(tmp_path / "c.npy"),
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    phi = np.load(tmp_path / "m.npy")
    assert phi.shape == shape and abs(phi.sum() - 1) < 1e-12 and phi.min() >= 0
    grid = Grid()
    sensor = {"bearing": BearingSensor(), "fov": FovSensor(), "rssi": RssiSensor()}[modality]
    assert np.allclose(phi, ExactMaps(grid, sensor).distribution(belief, metric), atol=1e-15)
    coef = np.load(tmp_path / "c.npy")
    assert coef.shape == coef_shape and coef.dtype == dtype
    assert np.allclose(coef, basis_for(grid, sensor).coefficients(phi))


def test_map_with_config_and_builtin_belief(tmp_path):
    (tmp_path / "c.yaml").write_text("grid: {n: 12}\nsensor: {bearing: {sigma_deg: 5}}\n")
    r = onboard(
        "map", "--modality", "bearing", "--metric", "mutual", "--out", str(tmp_path / "m.npy"),
        "--config", str(tmp_path / "c.yaml"), "--png", str(tmp_path / "m.png"),
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    grid = Grid(n=12)
    want = ExactMaps(grid, BearingSensor(sigma_deg=5)).distribution(example_belief(grid), "mutual")
    assert np.allclose(np.load(tmp_path / "m.npy"), want)
    assert (tmp_path / "m.png").stat().st_size > 1000


@pytest.mark.parametrize(
    "belief,extra,reason",
    [
        (np.ones((28, 28)), ["--modality", "fov", "--metric", "fisher"], "bearing sensor only"),
        (np.ones((27, 28)), [], "square"),
        (np.ones((20, 20)), [], "shape (28, 28)"),
        (-np.ones((28, 28)), [], "negative"),
        (np.full((28, 28), np.nan), [], "NaN"),
        (np.zeros((28, 28)), [], "sums to zero"),
        ("garbage", [], "not a readable .npy"),
        (None, [], "does not exist"),
    ],
    ids=["fov-fisher", "not-square", "wrong-n", "negative", "nan", "zero", "garbage", "missing"],
)
def test_map_rejects_bad_input(tmp_path, belief, extra, reason):
    path = tmp_path / "b.npy"
    if isinstance(belief, np.ndarray):
        np.save(path, belief)
    elif belief == "garbage":
        path.write_bytes(b"not an array")
    args = extra or ["--modality", "bearing", "--metric", "mutual"]
    r = onboard("map", "--belief", str(path), *args, "--out", str(tmp_path / "m.npy"))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and reason in lines[0], r.stderr
    assert not (tmp_path / "m.npy").exists()


def test_map_rejects_bad_config_key(tmp_path):
    (tmp_path / "c.yaml").write_text("sensor:\n  fov:\n    p_frnt: 0.8\n")
    r = onboard(
        "map", "--modality", "fov", "--metric", "mutual", "--out", str(tmp_path / "m.npy"),
        "--config", str(tmp_path / "c.yaml"),
    )  # fmt: skip
    assert r.returncode == 2 and "sensor.fov.p_frnt: unknown key" in r.stderr


def test_bench_json_shape():
    r = onboard(
        "bench", "--json", "--stages", "filter,coef.r2", "--budget-s", "0.05", "--no-reference"
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) >= {"stages", "threads", "machine"}
    assert set(out["stages"]) == {"filter.bearing", "filter.fov", "filter.rssi", "coef.r2",
                                  "filter.bearing.gps", "filter.fov.gps"}  # fmt: skip
    for s in out["stages"].values():
        assert 0 < s["median_ms"] <= s["p90_ms"]


def test_bench_reference_reported():
    r = onboard(
        "bench", "--json", "--n", "6", "--stages", "map.bearing.fisher", "--budget-s", "0.05"
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["grid_n"] == 6
    assert out["stages"]["map.bearing.fisher.exact"]["reference_ms"] > 0


def test_negative_coordinates_parse_after_their_option():
    from onboard.cli import build_parser
    from onboard.commands.args import join_negative_values
    from sim_bridge.cli import build_parser as bridge_parser

    p = bridge_parser()
    argv = ["--home", "-35.36,149.16,584", "--field-origin", "-35.37,-0.5", "--verbose",
            "--home-yaw-deg", "-90"]
    a = p.parse_args(join_negative_values(p, argv))
    assert a.home == (-35.36, 149.16, 584.0) and a.field_origin == (-35.37, -0.5)
    assert a.home_yaw_deg == -90.0 and a.verbose
    o = build_parser()
    a = o.parse_args(join_negative_values(o, ["replay", "x.tlog", "--emitter-ned", "-10,20"]))
    assert a.emitter_ned == (-10.0, 20.0) and a.logs == ["x.tlog"]
