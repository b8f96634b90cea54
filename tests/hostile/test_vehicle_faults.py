"""A faulty or hostile vehicle link, fed to the pipeline as messages: a rogue autopilot, a wild
clock, impossible positions, NaN attitude, commands addressed to the service. Each test says
what the pipeline does and counts."""

import math
import os

os.environ["MAVLINK20"] = "1"

from onboard.mavlink.codec import mavlink  # noqa: E402
from tests.service.test_pipeline_authority import (  # noqa: E402
    ARMED,
    GUIDED,
    LOITER,
    make,
    texts,
)

LAT, LON = int(-35.3624 * 1e7), int(149.1663 * 1e7)


def targets(sent):
    return [m for m, _ in sent if m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"]


def test_a_rogue_autopilot_heard_first_is_ignored():
    p, v = make()
    rogue = mavlink.MAVLink(None, srcSystem=2, srcComponent=1)
    for _ in range(5):  # system 2 heartbeats in GUIDED, armed, and reports positions
        for m in (rogue.heartbeat_encode(2, 3, ARMED, GUIDED, 4),
                  rogue.global_position_int_encode(v.t_ms, LAT, LON, 0, 30000, 0, 0, 0, 0)):
            p.on_mavlink(mavlink.MAVLink(None).parse_char(bytearray(m.pack(rogue))), v.t_ms / 1e3)
        p.tick(v.t_ms / 1e3)
    assert p.vehicle.system_id == 1 and p.rejects["mavlink.foreign_system"] == 10
    assert p.engagement.state.value == "waiting" and not targets(v.sent)
    v.engage()
    assert p.engagement.state.value == "engaged"
    assert {m.target_system for m, _ in v.sent if hasattr(m, "target_system")} == {1}


def test_impossible_positions_are_not_believed_and_far_away_disengages(caplog):
    p, v = make()
    v.engage()
    assert p.engagement.state.value == "engaged"
    far = int((-35.3624 + 0.09) * 1e7)  # 10 km north, 100 ms later
    v.feed("GLOBAL_POSITION_INT", v.t_ms + 50, far, LON, 614000, 30000, 0, 0, 0, 0)
    for _ in range(10):
        v.step()
    assert p.rejects["vehicle.implausible_position"] == 1
    assert p.engagement.state.value == "engaged"  # one glitch: ignored
    north_before = p.vehicle.latest_pose().north_m
    # Positions that agree with each other there: a new track, but no search from 10 km off.
    for k in range(1, 4):
        v.feed("GLOBAL_POSITION_INT", v.t_ms + 10 * k, far, LON, 614000, 30000, 0, 0, 0, 0)
    v.t_ms += 50
    p.tick(v.t_ms / 1e3)
    assert p.vehicle.position_jumps == 1 and p.vehicle.latest_pose().north_m > north_before + 9e3
    assert p.engagement.state.value == "disengaged"
    assert any("far outside the field" in t for t in texts(v.sent))


def test_nan_attitude_is_refused_before_it_reaches_a_pose():
    p, v = make()
    v.heartbeat()
    for _ in range(5):
        v.step()
    yaw_before = p.vehicle.latest_pose().yaw_deg
    v.feed("ATTITUDE", v.t_ms + 1, math.nan, 0, math.nan, 0, 0, 0)
    assert p.rejects["vehicle.bad_attitude"] == 1
    assert p.vehicle.latest_pose().yaw_deg == yaw_before and math.isfinite(yaw_before)


def test_a_command_the_service_does_not_know_is_answered_unsupported():
    p, v = make()
    v.heartbeat()
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    m = gcs.command_long_encode(1, 191, mavlink.MAV_CMD_USER_5, 0, 0, 0, 0, 0, 0, 0, 0)
    p.on_mavlink(mavlink.MAVLink(None).parse_char(bytearray(m.pack(gcs))), v.t_ms / 1e3)
    acks = [m for m, _ in v.sent if m.get_type() == "COMMAND_ACK"]
    assert len(acks) == 1 and acks[0].command == mavlink.MAV_CMD_USER_5
    assert acks[0].result == mavlink.MAV_RESULT_UNSUPPORTED
    assert (acks[0].target_system, acks[0].target_component) == (255, 190)


def test_disengaged_is_repeated_to_the_ground_station():
    p, v = make()
    v.engage()
    v.pilot_selects(LOITER)
    for _ in range(250):  # 25 s of vehicle time
        v.step()
    reminders = [t for t in texts(v.sent) if t.startswith("emitter search disengaged (")]
    assert len(reminders) == 2, reminders



def test_a_flood_of_readings_is_paced_not_applied_as_evidence():
    """5,000 valid-looking bearings in one second of vehicle time: at most one per
    ``radio.min_interval_ms`` of their own time is applied, the rest counted."""

    p, v = make()
    bearing = p.config.sensor.modality == "bearing"
    v.heartbeat()
    for _ in range(5):
        v.step()
    before = len(p.measurements)
    t0 = v.t_ms
    for k in range(5000):
        body = (f'"bearing_deg": {45.0 + k % 7}' if bearing
                else f'"forward_dbm": -60.0, "aft_dbm": {-61.0 - k % 7}')
        p.on_datagram(f'{{"v": 1, "time_boot_ms": {t0 - 1000 + k // 5}, {body}}}'.encode(),
                      t0 / 1000.0)  # fmt: skip
    applied = len(p.measurements) - before + len(p.pending)
    limited = p.rejects["reading.rate_limited"] + p.rejects["reading.duplicate"]
    assert applied + limited + sum(v for k, v in p.rejects.items() if k.startswith("pose.")) \
        == 5000
    assert applied <= 1000 // p.config.radio.min_interval_ms + 1, applied
    assert limited >= 4940


def test_a_planner_that_fails_plan_after_plan_disengages():
    from onboard.config import Config
    from onboard.pipeline import Pipeline
    from tests.service.test_pipeline_authority import Vehicle

    class Broken:
        name = "broken"

        def plan(self, belief, pose):
            raise IndexError("as a NaN yaw once made the objective do")

    sent = []
    p = Pipeline(Config(), planner=Broken(), send=lambda msg, **kw: sent.append((msg, kw)))
    v = Vehicle(p)
    v.sent = sent
    v.heartbeat()
    for _ in range(60):  # 6 s: a plan is asked for every second of vehicle time
        v.step()
    assert p.rejects["planner.error"] == 3
    assert p.engagement.state.value == "disengaged"
    assert any("planner failing" in t for t in texts(sent))


def test_the_flood_bench_runs_the_loop_engaged_and_paced():
    from onboard.config import Config
    from onboard.flood import run_flood

    r = run_flood(Config(), rate_hz=2000.0, seconds=1.0, warmup_s=1.0)
    assert r["engaged"] and r["targets"] > 0
    assert r["readings_applied"] + r["rate_limited"] + r["backlog_at_end"] <= r["readings_offered"]
    assert r["readings_applied"] <= 2 * 1000 // Config().radio.min_interval_ms + 1


def test_the_flight_record_in_memory_is_bounded(monkeypatch):
    from onboard.pipeline import ingest

    monkeypatch.setattr(ingest, "RECORD_MAX", 50)
    p, v = make()  # the default FOV sensor: readings are two strengths
    v.heartbeat()
    for _ in range(5):
        v.step()
    for _ in range(200):
        v.step()
        data = f'{{"v": 1, "time_boot_ms": {v.t_ms}, "forward_dbm": -60.0, "aft_dbm": -65.0}}'
        p.on_datagram(data.encode(), v.t_ms / 1000.0)
    assert p.applied >= 190 and len(p.measurements) <= 50
    assert p.measurements[-1].time_boot_ms == v.t_ms  # the newest are the ones kept
