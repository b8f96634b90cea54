"""The service against a real ArduCopter SITL, when ``ARDUPILOT_SITL`` names its binary.

Each flight runs ``tests/sitl/flight.py`` inside its own loopback-only network namespace
(``unshare -n``; SITL listens on all interfaces), with the autopilot's stream parameters at
their defaults, so the service must ask for everything it needs. ``ARDUPILOT_DEFAULTS`` names
the defaults file (default: ``Tools/autotest/default_params/copter.parm`` of the source tree the
binary was built in); ``ARDUPILOT_SITL_SPEEDUP`` the simulation speed-up (default 1).
How to build the binary: docs/sitl.md.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

SITL = os.environ.get("ARDUPILOT_SITL", "")
ROOT = Path(__file__).resolve().parents[2]


def _defaults() -> Path | None:
    given = os.environ.get("ARDUPILOT_DEFAULTS")
    if given:
        return Path(given)
    # build/sitl/bin/arducopter -> the source tree's Tools/
    guess = Path(SITL).resolve().parents[3] / "Tools/autotest/default_params/copter.parm"
    return guess if guess.is_file() else None


def _unshare() -> list[str] | None:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return None
    return ["unshare", "-n"] if os.geteuid() == 0 else ["unshare", "-rn"]


pytestmark = [
    pytest.mark.skipif(not SITL, reason="ARDUPILOT_SITL is not set (an ArduCopter SITL binary; "
                       "docs/sitl.md says how to build one)"),  # fmt: skip
    pytest.mark.skipif(bool(SITL) and not os.access(SITL, os.X_OK),
                       reason=f"ARDUPILOT_SITL={SITL!r} is not an executable"),
    pytest.mark.skipif(_unshare() is None, reason="needs unshare and ip (util-linux, iproute2)"),
]


@pytest.mark.timeout(900)
@pytest.mark.parametrize("modality", ["bearing", "fov"])
def test_flies_a_real_arducopter_with_default_stream_rates(tmp_path, modality):
    res = _fly(tmp_path, modality, search_s=120.0, end="loiter")
    # It asked for everything it needs on a port that streams nothing by default.
    for name in ("GLOBAL_POSITION_INT", "ATTITUDE", "EKF_STATUS_REPORT", "GPS_RAW_INT",
                 "HOME_POSITION", "HEARTBEAT", "EXTENDED_SYS_STATE"):
        assert name in res["requested_hz"] and res["received"].get(name, 0) > 0, name
    assert res["engage_after_altitude_s"] < 10.0
    assert res["target_hz"] > 9.0 and res["largest_gap_s"] < 0.5
    # A target already queued may race the LOITER heartbeat by a fraction of a millisecond
    # (ArduPilot ignores it outside GUIDED); nothing is made after it.
    assert res["targets_after_loiter"] <= 1 and res["stop_latency_ms"] < 20.0, res
    assert res["engagement_at_end"] == "disengaged"
    assert res["error_m"] < (10.0 if modality == "bearing" else 20.0), res


@pytest.mark.timeout(900)
def test_the_autopilot_dying_stops_the_targets_and_is_said(tmp_path):
    res = _fly(tmp_path, "bearing", search_s=30.0, end="kill")
    # Nothing leaves once the state that made it has ended (the queue is dropped, not sent
    # late when the link comes back); at most the last tick's target races the kill.
    assert res["targets_after_kill"] <= 1, res
    assert res["said_heartbeat_lost"]


def _fly(tmp_path, modality: str, search_s: float, end: str) -> dict:
    defaults = _defaults()
    assert defaults is not None and defaults.is_file(), "set ARDUPILOT_DEFAULTS to copter.parm"
    speedup = float(os.environ.get("ARDUPILOT_SITL_SPEEDUP", "1"))
    out = tmp_path / "result.json"
    inner = (f"ip link set lo up && exec {sys.executable} -m tests.sitl.flight --sitl {SITL} "
             f"--defaults {defaults} --workdir {tmp_path / 'w'} --modality {modality} "
             f"--speedup {speedup:g} --search-s {search_s:g} --end {end} --out {out}")  # fmt: skip
    r = subprocess.run([*_unshare(), "bash", "-c", inner], cwd=ROOT, capture_output=True,
                       text=True, timeout=840)  # fmt: skip
    assert out.is_file(), r.stdout[-3000:] + r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["ok"], res.get("error")
    return res
