"""Restart without loss: kill -9 the service mid-search, restart it, it resumes and converges."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import yaml

from onboard import checkpoint
from tests.replay.flight import (
    EMITTER_NE,
    ORIGIN,
    free_port,
    pilot_reselects_guided,
    wait_until,
)


def _latest(path):
    try:
        return checkpoint.load(path)
    except (checkpoint.CheckpointError, FileNotFoundError):
        return None


def _stop(proc, sig=signal.SIGTERM, timeout_s=15.0):
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def _children(pid: int) -> list[int]:
    """Process ids whose parent is ``pid`` (from ``/proc``)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_kill_9_mid_search_then_resume_and_converge(tmp_path):
    mav_port, radio_port = free_port(__import__("socket").SOCK_STREAM), free_port()
    home_lat, home_lon, _ = ORIGIN.ned_to_geodetic(40.0, 40.0)
    cfg = {
        "sensor": {"modality": "bearing"},
        "maps": {"provider": "exact"},
        "mavlink": {"connection": f"tcp:127.0.0.1:{mav_port}"},
        "radio": {"udp_listen": f"127.0.0.1:{radio_port}"},
        "autonomy": {"set_mode": True, "arm": True, "takeoff": True},
        "logging": {"log_dir": str(tmp_path), "checkpoint_period_s": 0.25},
        "mission_id": "restart",
    }
    config_path = tmp_path / "service.yaml"
    config_path.write_text(yaml.safe_dump(cfg))
    bridge = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge.cli", "--listen", f"tcp:127.0.0.1:{mav_port}",
         "--connect", "none", f"--home={home_lat:.8f},{home_lon:.8f},{ORIGIN.alt_m}",
         f"--field-origin={ORIGIN.lat_deg},{ORIGIN.lon_deg}", "--radio", "bearing",
         "--radio-udp", f"127.0.0.1:{radio_port}", "--radio-rate-hz", "2",
         "--emitter-ned", f"{EMITTER_NE[0]},{EMITTER_NE[1]}", "--speedup", "10", "--seed", "5",
         "--gps-fix-s", "1"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    run = [sys.executable, "-m", "onboard.cli", "run", "--config", str(config_path)]
    ck_path = tmp_path / "restart" / checkpoint.NAME
    first = second = None
    try:
        time.sleep(0.5)
        first = subprocess.Popen(run, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        assert wait_until(lambda: (c := _latest(ck_path)) is not None and c.ever_engaged
                          and len(c.meas_t_ms) >= 30, 60.0, 0.1), "no engaged checkpoint"
        workers = _children(first.pid)  # its planning worker
        assert workers, "the service has no planning worker"
        os.kill(first.pid, signal.SIGKILL)  # no chance to write anything more
        first.wait(timeout=10)
        assert first.returncode == -signal.SIGKILL
        # The orphaned worker ends by itself (it watches its parent), not one more per restart.
        assert wait_until(lambda: not any(_alive(w) for w in workers), 10.0, 0.1), workers
        last = checkpoint.load(ck_path)  # the last checkpoint before the crash
        shutil.copy(ck_path, tmp_path / "last.npz")
        assert not (ck_path.parent / "summary.json").exists()  # it really died mid-flight

        log2 = tmp_path / "second.log"
        with open(log2, "w") as err:
            second = subprocess.Popen(run, stdout=subprocess.DEVNULL, stderr=err)
        pat = re.compile(r"resumed mission restart .*: (\d+) readings.*belief sha256 (\w+)")
        assert wait_until(lambda: pat.search(log2.read_text()), 30.0, 0.1), log2.read_text()
        m = pat.search(log2.read_text())
        assert int(m.group(1)) == len(last.meas_t_ms)
        # The state resumed is the last one saved, exactly.
        assert m.group(2) == checkpoint.belief_digest(last.log_joint, last.log_absent)
        n0 = len(last.meas_t_ms)
        assert wait_until(lambda: (c := _latest(ck_path)) is not None
                          and len(c.meas_t_ms) >= n0 + 20, 60.0, 0.2), "readings did not go on"
        # Resumed latched: nothing is commanded until the pilot selects GUIDED again.
        assert _latest(ck_path).targets_sent == last.targets_sent
        assert "disengaged" in _latest(ck_path).engagement_state
        pilot_reselects_guided(f"tcp:127.0.0.1:{mav_port}")
        assert wait_until(lambda: (c := _latest(ck_path)) is not None
                          and c.targets_sent > last.targets_sent + 400
                          and len(c.meas_t_ms) >= n0 + 100, 90.0, 0.2), "search did not go on"
    finally:
        for p in (first, second):
            if p is not None:
                _stop(p)
        _stop(bridge)
    summary = json.loads((tmp_path / "restart" / "summary.json").read_text())
    assert summary["resumed"] is True
    assert summary["trajectory_ne"][:n0] == last.meas_pose[:, :2].tolist()  # history kept
    err = math.hypot(summary["estimate_ned"][0] - EMITTER_NE[0],
                     summary["estimate_ned"][1] - EMITTER_NE[1])  # fmt: skip
    assert err < 10.0, summary["estimate_ned"]
    assert summary["targets_sent"] > last.targets_sent  # it commanded again after the restart
