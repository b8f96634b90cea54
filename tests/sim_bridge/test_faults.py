"""Fault injection: schedule parsing and its effects over real links."""

from __future__ import annotations

import json
import math

import pytest
from conftest import wait_sim

from onboard.radio.wire import WireError, decode_json
from onboard.sensors import BearingSensor
from sim_bridge.bridge import RadioConfig
from sim_bridge.faults import (
    FaultConfig,
    FaultConfigError,
    GpsFaultConfig,
    Interval,
    LinkFaultConfig,
    ModeChange,
    PilotFaultConfig,
    RadioFaultConfig,
    faults_from_dict,
    load_faults_yaml,
)
from sim_bridge.mav import mavlink

OK = mavlink.MAV_RESULT_ACCEPTED

FULL_YAML = """
link: {loss_pct: 5, latency_ms: 40, jitter_ms: 20, outages: [[30, 40]], garbage_rate_hz: 0.5}
gps: {loss: [[60, 75]]}
pilot:
  mode_changes:
    - {t_s: 90, mode: LOITER}
radio: {outlier_prob: 0.02, nan_prob: 0.01, garbage_rate_hz: 0.2, loss_pct: 1, outages: []}
autopilot: {clock_restarts: [120]}
"""


def test_yaml_full_schedule_parses(tmp_path):
    p = tmp_path / "f.yaml"
    p.write_text(FULL_YAML)
    fc = load_faults_yaml(str(p))
    assert fc.link.outages == (Interval(30, 40),)
    assert fc.gps.loss == (Interval(60, 75),)
    assert fc.pilot.mode_changes == (ModeChange(90, "LOITER"),)
    assert fc.radio.nan_prob == 0.01 and fc.link.jitter_ms == 20
    assert fc.autopilot.clock_restarts == (120.0,)


@pytest.mark.parametrize(
    ("doc", "path"),
    [
        ({"lnk": {}}, "faults.lnk"),
        ({"link": {"los_pct": 3}}, "faults.link.los_pct"),
        ({"pilot": {"mode_changes": [{"t_s": 1, "mode": "GUIDED", "x": 1}]}},
         "faults.pilot.mode_changes[0].x"),
        ({"gps": {"loss": [[5, 2]]}}, "faults.gps.loss[0]"),
        ({"radio": {"nan_prob": 2}}, "faults.radio"),
        ({"link": {"loss_pct": "lots"}}, "faults.link.loss_pct"),
        ({"autopilot": {"clock_restarts": 5}}, "faults.autopilot.clock_restarts"),
    ],
    ids=["top", "link-key", "mode-change-key", "bad-interval", "bad-prob", "bad-type",
         "bad-restarts"],
)
def test_yaml_errors_name_the_key_path(doc, path):
    with pytest.raises(FaultConfigError) as e:
        faults_from_dict(doc)
    assert str(e.value).startswith(path)


def test_packet_loss(make_bridge, client_of):
    bridge = make_bridge(faults=FaultConfig(link=LinkFaultConfig(loss_pct=50.0)))
    c = client_of(bridge)
    msgs = c.collect("ATTITUDE", 10.0, bridge)
    # 100 sent at 10 Hz; binomial(100, 0.5) is within 30..70 with overwhelming probability.
    assert 30 <= len(msgs) <= 70
    assert bridge.hub.impairment.dropped > 0


def test_latency(make_bridge, client_of):
    bridge = make_bridge(faults=FaultConfig(link=LinkFaultConfig(latency_ms=500.0)))
    c = client_of(bridge)
    wait_sim(bridge, 1.5)
    t0 = bridge.now_s
    ack = c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack is not None and bridge.now_s - t0 >= 1.0  # 0.5 s each way


def test_link_outage(make_bridge, client_of):
    bridge = make_bridge(faults=FaultConfig(link=LinkFaultConfig(outages=(Interval(3, 5),))))
    c = client_of(bridge)
    msgs = c.collect("ATTITUDE", 7.0 - bridge.now_s, bridge)
    t = [m.time_boot_ms for m in msgs]
    assert not any(3000 <= x < 5000 for x in t)
    assert any(x < 3000 for x in t) and any(x >= 5000 for x in t)


def test_gps_loss_stops_position_flags_bad_and_failsafe_lands(make_bridge, client_of):
    bridge = make_bridge(faults=FaultConfig(gps=GpsFaultConfig(loss=(Interval(6, 12),))))
    c = client_of(bridge)
    wait_sim(bridge, 1.5)
    assert c.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4).result == OK
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == OK
    assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 20).result == OK
    kinds = ["GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "GPS_RAW_INT", "EKF_STATUS_REPORT",
             "SYS_STATUS", "HEARTBEAT"]
    msgs = c.collect(kinds, 13.0 - bridge.now_s, bridge)
    during = [m for m in msgs if m.get_type() in ("GPS_RAW_INT",) and m.time_usec > 6.6e6
              and m.time_usec < 11.5e6]
    assert during and all(m.fix_type == 0 for m in during)
    pos_t = [m.time_boot_ms for m in msgs if m.get_type() in kinds[:2]]
    assert not any(6100 <= t < 12000 for t in pos_t) and any(t >= 12000 for t in pos_t)
    ekf_bad = [m for m in msgs if m.get_type() == "EKF_STATUS_REPORT"
               and not m.flags & mavlink.EKF_POS_HORIZ_ABS]
    assert ekf_bad
    sys_bad = [m for m in msgs if m.get_type() == "SYS_STATUS"
               and not m.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_SENSOR_GPS]
    assert sys_bad
    assert any(m.get_type() == "HEARTBEAT" and m.custom_mode == 9 for m in msgs)  # LAND
    assert any("EKF Failsafe" in t for t in c.texts)


def test_gps_error_moves_what_the_autopilot_reports_and_says_its_size(make_bridge, client_of):
    """The EKF is off by the receiver's error: positions (and the guided target) are in its
    frame, the vehicle itself where the error leaves it; GPS_RAW_INT claims h_acc."""
    bridge = make_bridge(faults=FaultConfig(gps=GpsFaultConfig(error_m=3.0, error_tau_s=1e4)))
    c = client_of(bridge)
    wait_sim(bridge, 1.5)
    msgs = c.collect(["GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "GPS_RAW_INT"],
                     1.0, bridge)  # fmt: skip
    n, e, _ = bridge.autopilot.true_pose()  # on the ground at home: it does not move
    local = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"][-1]
    off = bridge._gps_error.value
    assert math.hypot(off[0], off[1]) > 0.05  # a draw of N(0, 3^2) an axis, fixed by the seed
    assert (local.x - n, local.y - e) == pytest.approx(tuple(off), abs=0.05)
    gpi = [m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"][-1]
    gn, ge, _ = bridge.autopilot.home.geodetic_to_ned(gpi.lat / 1e7, gpi.lon / 1e7)
    assert (float(gn) - n, float(ge) - e) == pytest.approx(tuple(off), abs=0.05)
    assert {m.h_acc for m in msgs if m.get_type() == "GPS_RAW_INT" and m.fix_type == 3} == {3000}
    # A guided target in the EKF's frame: the vehicle goes to where that is, really.
    assert c.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4).result == OK
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == OK
    assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10).result == OK
    wait_sim(bridge, bridge.now_s + 8.0)
    c.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                             20.0, 10.0, -10.0, 0, 0, 0, 0, 0, 0, 0, 0)
    wait_sim(bridge, bridge.now_s + 15.0)
    n, e, _ = bridge.autopilot.true_pose()
    off = bridge._gps_error.value
    assert (n, e) == pytest.approx((20.0 - off[0], 10.0 - off[1]), abs=0.5)


def test_gps_error_is_checked():
    with pytest.raises(ValueError, match="error_tau_s"):
        GpsFaultConfig(error_m=1.0, error_tau_s=0.0)
    with pytest.raises(ValueError, match="error_m"):
        GpsFaultConfig(error_m=-1.0)


def test_pilot_mode_change(make_bridge, client_of):
    bridge = make_bridge(faults=FaultConfig(pilot=PilotFaultConfig((ModeChange(3.0, "LOITER"),))))
    c = client_of(bridge)
    wait_sim(bridge, 1.5)
    assert c.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4).result == OK
    hb = c.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and m.custom_mode == 5, 5.0)
    assert hb is not None and bridge.now_s >= 3.0


def _datagrams(sock, n: int, tries: int = 400) -> list[bytes]:
    out = []
    for _ in range(tries):
        if len(out) >= n:
            break
        try:
            out.append(sock.recv(2048))
        except TimeoutError:
            continue
    return out


def test_radio_nan_and_garbage(make_bridge, radio_sink):
    make_bridge(speedup=40.0, faults=FaultConfig(radio=RadioFaultConfig(
        nan_prob=0.5, garbage_rate_hz=2.0)))
    data = _datagrams(radio_sink, 60)
    assert len(data) == 60
    good, nan, bad = 0, 0, 0
    for d in data:
        try:
            r = decode_json(d)
        except WireError:
            bad += 1
            continue
        if math.isnan(r.forward_dbm) or math.isnan(r.aft_dbm):
            nan += 1
        else:
            good += 1
    assert bad >= 10 and nan >= 5 and good >= 5
    assert any(b"NaN" in d for d in data)


def test_radio_outliers_are_uniform(make_bridge, radio_sink):
    from scipy.stats import kstest

    make_bridge(speedup=100.0, radio=RadioConfig(sensor=BearingSensor(), rate_hz=20.0,
                                                 udp_target=radio_sink.getsockname()),
                faults=FaultConfig(radio=RadioFaultConfig(outlier_prob=1.0)))
    z = [json.loads(d)["bearing_deg"] for d in _datagrams(radio_sink, 300)]
    assert len(z) == 300
    assert kstest([v / 360.0 for v in z], "uniform").pvalue > 1e-4
