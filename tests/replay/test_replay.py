"""Replay: a real flight's tlog through the same pipeline reproduces the live estimate exactly."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from onboard.cli import main as onboard_main
from onboard.config import Config, build, load_config
from onboard.replay import config_beside, replay
from onboard.service import Service
from tests.replay.flight import EMITTER_NE, fly, free_port, make_bridge, service_config


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """One bearing flight (about 40 s simulated search at 10x): tlog, summary, belief."""
    log_dir = tmp_path_factory.mktemp("flight")
    radio_port = free_port()
    bridge = make_bridge(radio_port, speedup=10.0)
    try:
        service = Service(service_config(bridge, radio_port, log_dir))
        summary = fly(bridge, service, search_sim_s=40.0)
    finally:
        bridge.stop()
    mission = log_dir / "flight"
    (tlog,) = mission.glob("flight-*.tlog")
    return {"dir": mission, "tlog": tlog, "summary": summary,
            "belief": np.load(mission / "belief.npy")}  # fmt: skip


def test_replay_reproduces_the_live_estimate_bit_for_bit(flight):
    s = flight["summary"]
    assert s["measurements"] >= 40, s
    config = load_config(config_beside(flight["tlog"]))
    r = replay([flight["tlog"]], config)
    e = r.pipeline.estimate()
    assert [e.mean_north_m, e.mean_east_m] == s["estimate_ned"]  # exact, not approximate
    assert e.radius90_m == s["radius90_m"] and e.entropy_nats == s["entropy_nats"]
    assert len(r.pipeline.measurements) == s["measurements"]
    assert np.array_equal(r.pipeline.filter.belief, flight["belief"])
    assert r.pipeline.trajectory_ne().tolist() == s["trajectory_ne"]
    assert r.flight_s is not None and r.flight_s >= 39.0
    # The replay's pipeline makes the same targets, with nowhere to send them; the log's own
    # are what the service wrote.
    assert r.targets_logged == s["targets_sent"]


def test_replay_with_another_config_reprocesses_the_flight(flight):
    s = flight["summary"]
    base = dataclasses.asdict(load_config(config_beside(flight["tlog"])))
    # A wider sigma than the true 10 deg: still consistent with the readings (a narrower one is
    # overconfident and can settle a cell or three off in a short flight).
    base["sensor"]["bearing"]["sigma_deg"] = 15.0
    base["grid"]["n"] = 20
    r = replay([flight["tlog"]], build(Config, json.loads(json.dumps(base))))
    assert r.pipeline.filter.belief.shape == (20, 20)
    e = r.pipeline.estimate()
    assert [e.mean_north_m, e.mean_east_m] != s["estimate_ned"]
    assert len(r.pipeline.measurements) == s["measurements"]  # the same readings, reprocessed
    assert np.hypot(e.mean_north_m - EMITTER_NE[0], e.mean_east_m - EMITTER_NE[1]) < 25.0


def test_replay_command_json_and_report(flight, tmp_path, capsys):
    report = tmp_path / "report"
    rc = onboard_main(["replay", str(flight["tlog"]), "--json", "--report", str(report),
                       "--emitter-ned", f"{EMITTER_NE[0]},{EMITTER_NE[1]}"])  # fmt: skip
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    s = flight["summary"]
    assert out["estimate_ned"] == s["estimate_ned"] and out["measurements"] == s["measurements"]
    assert out["target_ned"] == list(EMITTER_NE) and out["error_m"] < 20.0
    for name in ("trajectory.png", "entropy_radius.png", "error.png", "summary.md"):
        assert (report / name).stat().st_size > 0, name
    assert "final estimate" in (report / "summary.md").read_text()


def test_mavlogdump_reads_the_service_tlog(flight):
    exe = Path(sys.executable).parent / "mavlogdump.py"
    if not exe.exists():
        pytest.skip("pymavlink's mavlogdump.py not installed")
    out = subprocess.run([sys.executable, str(exe), "--types", "DEBUG_VECT,HEARTBEAT",
                          str(flight["tlog"])], capture_output=True, text=True, timeout=60,
                         check=True).stdout  # fmt: skip
    readings = [line for line in out.splitlines() if "RADIO_BRG" in line]
    assert len(readings) >= flight["summary"]["measurements"]
    assert "MAV_TYPE_ONBOARD_CONTROLLER" in out or "type : 18" in out or "HEARTBEAT" in out


def test_replay_refuses_a_missing_log(tmp_path, capsys):
    assert onboard_main(["replay", str(tmp_path / "nope.tlog")]) == 2
    assert "no such log" in capsys.readouterr().err


@pytest.mark.skipif(shutil.which("mavproxy.py") is None
                    and not (Path(sys.executable).parent / "mavproxy.py").exists(),
                    reason="MAVProxy not installed (test extra)")  # fmt: skip
def test_replay_accepts_a_mavproxy_tlog(tmp_path):
    """MAVProxy on the same link logs the payload's DEBUG_VECT readings (radio over MAVLink)."""
    from tests.replay.flight import Running, tcp_url, wait_until

    exe = shutil.which("mavproxy.py") or str(Path(sys.executable).parent / "mavproxy.py")
    bridge = make_bridge(None, speedup=10.0, start=False)
    proxy_log = tmp_path / "mavproxy.tlog"
    proc = subprocess.Popen(
        [sys.executable, exe, "--master", tcp_url(bridge), "--out", f"udp:127.0.0.1:{free_port()}",
         "--logfile", str(proxy_log), "--daemon", "--non-interactive", "--default-modules", "",
         "--state-basedir", str(tmp_path)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        service = Service(service_config(bridge, None, tmp_path, mission="proxied"))
        # Both peers are connected (in the listen backlog) before simulated time starts.
        wait_until(lambda: False, 3.0)
        bridge.start()
        run = Running(service)
        try:
            assert wait_until(lambda: service.pipeline.engagement.state.value == "engaged", 40)
            t0 = bridge.now_s
            assert wait_until(lambda: bridge.now_s >= t0 + 30.0, 40)
        finally:
            live = run.stop()
    finally:
        bridge.stop()
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
    assert live["measurements"] >= 20, live
    config = load_config(tmp_path / "proxied" / "config.yaml")
    r = replay([proxy_log], config)
    # MAVProxy saw the same stream from the bridge (in practice the estimates agree exactly).
    # It joined and left the link at other moments than the service: the readings are compared
    # where both were listening.
    live_ms = [m.time_boot_ms for m in service.pipeline.measurements]
    replay_ms = [m.time_boot_ms for m in r.pipeline.measurements]
    lo, hi = max(live_ms[0], replay_ms[0]), min(live_ms[-1], replay_ms[-1])
    both = [sum(lo <= t <= hi for t in ms) for ms in (live_ms, replay_ms)]
    assert hi - lo >= 15_000 and abs(both[0] - both[1]) <= 1, (lo, hi, both)
    # The estimates after the last reading both applied: the log goes on past the service's
    # stop for as long as the bridge took to stop (a second of wall time is 10 s of flight).
    last = max(t for t in live_ms if lo <= t <= hi and t in set(replay_ms))
    (a,) = [m.estimate for m in service.pipeline.measurements if m.time_boot_ms == last]
    (b,) = [m.estimate for m in r.pipeline.measurements if m.time_boot_ms == last]
    assert np.hypot(a.mean_north_m - b.mean_north_m, a.mean_east_m - b.mean_east_m) < 3.0


def test_the_mission_is_on_a_map_in_its_folder_and_from_the_replay(flight, tmp_path):
    import math
    import xml.etree.ElementTree as ET

    from onboard.geo_export import KML_NS

    origin = load_config(config_beside(flight["tlog"])).field.origin
    n, e = flight["summary"]["estimate_ned"]
    for folder in (flight["dir"], tmp_path / "export"):
        if folder != flight["dir"]:
            assert onboard_main(["replay", str(flight["tlog"]), "--export", str(folder)]) == 0
        doc = json.loads((folder / "mission.geojson").read_text())
        (est,) = [f for f in doc["features"] if f["properties"]["role"] == "estimate"]
        lon, lat = est["geometry"]["coordinates"]
        got_n, got_e, _ = origin.geodetic_to_ned(lat, lon)
        assert math.hypot(got_n - n, got_e - e) < 0.1
        track = [f for f in doc["features"] if f["properties"]["role"] == "track"]
        assert len(track[0]["geometry"]["coordinates"]) == flight["summary"]["measurements"]
        root = ET.parse(folder / "mission.kml").getroot()
        assert root.tag == f"{{{KML_NS}}}kml" and root.findall(f".//{{{KML_NS}}}Polygon")


def test_a_replay_is_shown_on_the_live_page(flight):
    import urllib.request

    from onboard.webview import LiveView

    view = LiveView("127.0.0.1:0").start()
    try:
        r = replay([flight["tlog"]], load_config(config_beside(flight["tlog"])), view=view)
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        with opener.open(view.url + "state.json", timeout=5) as answer:
            state = json.loads(answer.read())
    finally:
        view.stop()
    # Once a second of the log's own (wall) time while it ran (a 10x flight: seconds), and
    # the end once more.
    assert state["source"] == "replay" and state["seq"] >= 3 and r.flight_s > 30
    assert state["readings"] == flight["summary"]["measurements"]
    assert state["estimate"]["north_m"] == flight["summary"]["estimate_ned"][0]
