"""The service against the simulated autopilot over real loopback sockets.

Each flight runs the bridge (in-process thread, its own sockets) and the Service (its own
threads and planning process) at a simulator speed-up; every wait is bounded in wall time.
What the service sent is read back from its own .tlog.
"""

import logging
import math
import os
import subprocess
from dataclasses import replace

import pytest

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402

from onboard.mavlink.codec import mavlink, px4_custom_mode  # noqa: E402
from sim_bridge.faults import (  # noqa: E402
    FaultConfig,
    GpsFaultConfig,
    Interval,
    ModeChange,
    PilotFaultConfig,  # noqa: E402
    RadioFaultConfig,
)
from tests.replay.flight import (  # noqa: E402
    EMITTER_NE,
    Running,
    fly,
    make_bridge,
    start_flight,
    tcp_url,
    wait_until,
)


def read_tlog(path):
    """(targets, heartbeats): our position targets' vehicle times, and the autopilot's modes."""
    conn = mavutil.mavlink_connection(str(path))
    targets, modes, latest_ms = [], [], 0
    while True:
        m = conn.recv_match()
        if m is None:
            break
        t = getattr(m, "time_boot_ms", None)
        if m.get_srcComponent() == 1 and isinstance(t, int):
            latest_ms = max(latest_ms, t)
        if m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT" and m.get_srcComponent() == 191:
            targets.append(m.time_boot_ms)
        elif m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
            modes.append((latest_ms, m.custom_mode))
    return targets, modes


def _start(tmp_path, modality="bearing", speedup=10.0, bridge_overrides=None, **sections):
    bridge, service, _ = start_flight(tmp_path, modality, speedup, bridge_overrides, **sections)
    return bridge, service


@pytest.mark.parametrize(
    "modality,search_s,limit_m", [("bearing", 100.0, 10.0), ("fov", 150.0, 15.0)]
)
def test_localises_the_emitter(tmp_path, modality, search_s, limit_m):
    # At 5x a wall millisecond of loop latency is 5 ms of vehicle time, not 10: the stream's
    # rate is judged on vehicle time without the test suite's own load deciding it.
    bridge, service = _start(tmp_path, modality, speedup=5.0, maps={"provider": "network"})
    run = Running(service)
    try:
        assert wait_until(lambda: service.pipeline.engagement.state.value == "engaged", 60)
        t0 = bridge.now_s
        assert wait_until(lambda: bridge.now_s >= t0 + search_s, 90)
    finally:
        summary = run.stop()
        bridge.stop()
    n, e = summary["estimate_ned"]
    error = math.hypot(n - EMITTER_NE[0], e - EMITTER_NE[1])
    assert error <= limit_m, summary
    assert summary["engagement"] == "engaged"
    # 10 Hz of vehicle time: judged on the targets' own stamps, which a loaded machine delays
    # now and then (a late loop iteration) but does not thin out.
    targets, _ = read_tlog(summary["tlog"])
    gaps = sorted(b - a for a, b in zip(targets, targets[1:], strict=False))
    assert gaps[len(gaps) // 2] <= 110, gaps[len(gaps) // 2]
    assert (targets[-1] - targets[0]) / 1000 >= 0.9 * search_s


def _select_guided(bridge, flavour="ardupilot"):
    """A pilot's ground station on the bridge's TCP port selects the guided mode."""
    gcs = mavutil.mavlink_connection(tcp_url(bridge), source_system=255, source_component=190)
    try:
        assert gcs.wait_heartbeat(timeout=5)
        custom, sub = (4, 0) if flavour == "ardupilot" else (6, 0)
        gcs.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                  mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom, sub,
                                  0, 0, 0, 0)  # fmt: skip
        ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
    finally:
        gcs.close()


def test_pilot_mode_change_stops_commands_until_guided_again(tmp_path):
    change_s = 35.0
    faults = FaultConfig(pilot=PilotFaultConfig(mode_changes=(ModeChange(change_s, "LOITER"),)))
    bridge, service = _start(tmp_path, speedup=5.0, bridge_overrides={"faults": faults})
    run = Running(service)
    try:
        assert wait_until(lambda: service.pipeline.engagement.state.value == "engaged", 30)
        assert bridge.now_s < change_s, "engaged too late for the schedule"
        assert wait_until(lambda: bridge.now_s >= change_s + 8.0, 30)
        assert service.pipeline.engagement.state.value == "disengaged"
        reselect_ms = bridge.now_s * 1000
        _select_guided(bridge)
        assert wait_until(lambda: service.pipeline.engagement.state.value == "engaged", 10)
        resumed_by = bridge.now_s
        assert wait_until(lambda: bridge.now_s >= resumed_by + 3.0, 10)
    finally:
        summary = run.stop()
        bridge.stop()
    targets, _ = read_tlog(summary["tlog"])
    before = [t for t in targets if t < change_s * 1000]
    after_change = [t for t in targets if change_s * 1000 <= t < reselect_ms]
    resumed = [t for t in targets if t >= reselect_ms]
    assert len(before) > 50
    assert not after_change or max(after_change) <= change_s * 1000 + 500, after_change[-5:]
    assert len(resumed) > 10


def _fly_through(tmp_path, faults, fault: Interval, after_s: float):
    """Engage before ``fault`` begins and fly until ``after_s`` past its end at 5x: the service
    and its summary."""
    bridge, service = _start(tmp_path, speedup=5.0, bridge_overrides={"faults": faults})
    run = Running(service)
    try:
        assert wait_until(lambda: service.pipeline.engagement.state.value == "engaged", 30)
        assert bridge.now_s < fault.t1_s
        assert wait_until(lambda: bridge.now_s >= fault.t2_s + after_s, 40)
    finally:
        summary = run.stop()
        bridge.stop()
    return service, summary


def test_gps_loss_stops_commands_and_recovery_resumes_measurements(tmp_path):
    loss = Interval(35.0, 45.0)
    service, summary = _fly_through(tmp_path, FaultConfig(gps=GpsFaultConfig(loss=(loss,))),
                                    loss, 10.0)
    p = service.pipeline
    targets, _ = read_tlog(summary["tlog"])
    during = [t for t in targets if t >= loss.t1_s * 1000]
    # Stale after 1 s without a position; a tick later no more targets.
    assert not during or max(during) <= (loss.t1_s + 1.3) * 1000, during[-3:]
    applied = [m.time_boot_ms for m in p.measurements]
    assert any(t > loss.t2_s * 1000 + 1000 for t in applied), "no reading used after recovery"
    assert not any(loss.t1_s * 1000 + 1500 < t < loss.t2_s * 1000 for t in applied)
    assert sum(v for k, v in p.rejects.items() if k.startswith("pose.")) > 0
    assert p.engagement.state.value == "disengaged"  # the autopilot landed: the pilot re-engages


def test_a_radio_gone_quiet_is_said_to_the_ground_station(tmp_path):
    quiet = Interval(40.0, 55.0)
    _, summary = _fly_through(tmp_path, FaultConfig(radio=RadioFaultConfig(outages=(quiet,))),
                              quiet, 5.0)
    # Our STATUSTEXTs, each at the newest autopilot time logged before it.
    conn = mavutil.mavlink_connection(summary["tlog"])
    said, latest_ms = [], 0
    while (m := conn.recv_match()) is not None:
        t = getattr(m, "time_boot_ms", None)
        if m.get_srcComponent() == 1 and isinstance(t, int):
            latest_ms = max(latest_ms, t)
        if m.get_type() == "STATUSTEXT" and m.get_srcComponent() == 191:
            said.append((latest_ms / 1000.0, m.severity, m.text))
    quiet_texts = [x for x in said if "radio readings" in x[2]]
    assert [(sev, text.split(" after ")[0]) for _, sev, text in quiet_texts] == [
        (mavlink.MAV_SEVERITY_WARNING, "no radio readings for 10 s"),
        (mavlink.MAV_SEVERITY_INFO, "radio readings again")], said
    (warned_s, _, _), (back_s, _, back) = quiet_texts
    # The last reading came within a second before the outage; the warning ten seconds later.
    assert quiet.t1_s + 8.5 <= warned_s <= quiet.t1_s + 11.5, quiet_texts
    assert quiet.t2_s <= back_s <= quiet.t2_s + 2.0, quiet_texts
    assert 14 <= int(back.split(" after ")[1].split()[0]) <= 17, back
    assert summary["engagement"] == "engaged"  # the search flew on


def test_a_stall_of_this_computer_does_not_disengage(tmp_path, caplog):
    """The whole process stops for 1.5 s (SIGSTOP, as a stalled SD card or a frozen virtual
    machine stops a companion computer), the simulated autopilot with it: at 2.5x that is
    more than the stale time of vehicle and local time both. The loop's first run after the
    stall comes before its link thread has read anything; that silence is the computer's,
    not the link's, and the search flies on."""
    bridge, service = _start(tmp_path, speedup=2.5)
    run = Running(service)
    engaged = lambda: service.pipeline.engagement.state.value == "engaged"  # noqa: E731
    try:
        assert wait_until(engaged, 60)
        t0 = bridge.now_s
        assert wait_until(lambda: bridge.now_s >= t0 + 5.0, 30)
        with caplog.at_level(logging.WARNING, logger="onboard.service"):
            pid = os.getpid()
            subprocess.run(["sh", "-c", f"kill -STOP {pid}; sleep 1.5; kill -CONT {pid}"],
                           check=True, timeout=30)  # fmt: skip
            t1 = bridge.now_s
            assert wait_until(lambda: bridge.now_s >= t1 + 10.0, 30)
            assert engaged(), service.pipeline.authority._last_reason
    finally:
        summary = run.stop()
        bridge.stop()
    assert summary["loop_pauses"] >= 1 and summary["max_tick_gap_ms"] >= 1400
    assert "the service's loop did not run for 1." in caplog.text
    assert summary["engagement"] == "engaged"


def test_the_disc_holds_the_emitter_whatever_the_gps_error(tmp_path):
    """A receiver off by metres (3 m an axis, nearly constant over the flight): the belief is
    sharp where the vehicle thinks it measured from, so the estimate misses by the GPS error;
    the 90 % disc includes the autopilot's own h_acc and holds the emitter."""
    gps = GpsFaultConfig(error_m=3.0, error_tau_s=10_000.0)
    bridge, service = _start(tmp_path, bridge_overrides={"faults": FaultConfig(gps=gps)})
    summary = fly(bridge, service, search_sim_s=100.0)
    n, e = summary["estimate_ned"]
    miss = math.hypot(n - EMITTER_NE[0], e - EMITTER_NE[1])
    assert summary["position_sigma_m"] == 3.0
    assert miss > 0.8  # the offset of the GPS error's draw (1.7 m) shows in the estimate
    assert miss <= summary["radius90_m"] <= 15.0, (miss, summary["radius90_m"])


def test_px4_offboard_is_kept_alive_by_the_stream(tmp_path):
    template = make_bridge(None, start=False)  # the usual autopilot settings, PX4 flavour
    px4 = replace(template.config.autopilot, flavour="px4")
    template.close()
    bridge, service = _start(tmp_path, speedup=5.0, bridge_overrides={"autopilot": px4})
    run = Running(service)
    try:
        assert wait_until(lambda: service.pipeline.engagement.state.value == "engaged", 40)
        t0 = bridge.now_s
        assert wait_until(lambda: bridge.now_s >= t0 + 30.0, 20)
        assert service.pipeline.engagement.state.value == "engaged"
    finally:
        summary = run.stop()
        bridge.stop()
    targets, modes = read_tlog(summary["tlog"])
    offboard = px4_custom_mode(6)
    engaged_at = next(t for t, m in modes if (m >> 16) & 0xFF == 6)
    later = [m for t, m in modes if t >= engaged_at]
    assert later and all((m >> 16) & 0xFF == (offboard >> 16) & 0xFF for m in later)
    stream = [t for t in targets if t >= engaged_at]
    gaps = [b - a for a, b in zip(stream, stream[1:], strict=False)]
    assert len(stream) > 200 and max(gaps) < 500  # PX4 needs > 2 Hz; we send 10 Hz


def test_withheld_health_blocks_engagement_and_says_why(tmp_path):
    """An autopilot that never sends EKF_STATUS_REPORT: airborne in GUIDED, never engaged."""
    template = make_bridge(None, start=False)
    ap = replace(template.config.autopilot, withheld=("EKF_STATUS_REPORT",))
    template.close()
    bridge, service = _start(tmp_path, speedup=10.0, bridge_overrides={"autopilot": ap})
    run = Running(service)
    try:
        assert wait_until(lambda: bridge.autopilot.vehicle.altitude_m > 25.0, 60)
        t0 = bridge.now_s
        assert wait_until(lambda: bridge.now_s >= t0 + 20.0, 30)
        assert bridge.autopilot.in_guided and bridge.autopilot.armed
    finally:
        summary = run.stop()
        bridge.stop()
    assert summary["engagement"] == "ready" and summary["targets_sent"] == 0
    conn = mavutil.mavlink_connection(summary["tlog"])
    texts, asked = [], set()
    while (m := conn.recv_match()) is not None:
        if m.get_srcComponent() != 191:
            continue
        if m.get_type() == "STATUSTEXT":
            texts.append(m.text)
        elif m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            asked.add(int(m.param1))
    assert mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT in asked
    assert any(t.startswith("not engaging: no EKF_STATUS_REPORT") for t in texts), texts
    assert any(t.startswith("no telemetry:") and "EKF_STATUS_REPORT" in t for t in texts), texts
