"""``onboard demo --log-dir DIR`` keeps the flight's tlog; replaying it gives the demo's summary.

About 20 s of wall time; set ONBOARD_DEMO_TEST=1 to run it (kept out of the default budget).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest


@pytest.mark.skipif(os.environ.get("ONBOARD_DEMO_TEST") != "1", reason="set ONBOARD_DEMO_TEST=1")
def test_demo_log_dir_replays_to_the_demo_summary(tmp_path):
    demo = subprocess.run(
        [sys.executable, "-m", "onboard.cli", "demo", "--modality", "bearing", "--maps", "exact",
         "--seed", "2", "--speedup", "20", "--budget-s", "30", "--json", "--quiet",
         "--log-dir", str(tmp_path), "--png", str(tmp_path / "demo.png")],
        capture_output=True, text=True, timeout=180, check=True)  # fmt: skip
    d = json.loads(demo.stdout.strip().splitlines()[-1])
    (tlog,) = (tmp_path / "demo-bearing-2").glob("flight-*.tlog")
    assert (tmp_path / "demo-bearing-2" / "checkpoint.npz").exists()
    rep = subprocess.run(
        [sys.executable, "-m", "onboard.cli", "replay", str(tlog), "--json",
         "--emitter-ned", ",".join(str(v) for v in d["target_ned"])],
        capture_output=True, text=True, timeout=120, check=True)  # fmt: skip
    r = json.loads(rep.stdout.strip().splitlines()[-1])
    for key in ("modality", "estimate_ned", "estimate_lat_lon_deg", "radius90_m", "measurements",
                "error_m", "target_ned"):
        assert r[key] == d[key], key
    assert abs(r["targets_sent"] - d["targets_sent"]) <= 2
    assert abs(r["flight_s"] - d["flight_s"]) < 1.5
