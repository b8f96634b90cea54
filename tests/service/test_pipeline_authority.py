"""The pipeline's authority and telemetry logic, fed synthetic autopilot messages (no sockets):
what it asks for on a silent port, why it does not engage, when its targets stop being valid,
and that a lost heartbeat is reported in every state."""

import logging
import os

import pytest

os.environ["MAVLINK20"] = "1"

from onboard.config import Config  # noqa: E402
from onboard.mavlink.codec import mavlink  # noqa: E402
from onboard.pipeline import MISSING_GRACE_S, Pipeline  # noqa: E402

GUIDED, LOITER = 4, 5
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
EKF_OK = mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_POS_HORIZ_ABS


class Vehicle:
    """An ArduPilot-like autopilot as messages: ``step`` emits one 100 ms slice of telemetry."""

    def __init__(self, pipeline: Pipeline, health: bool = True):
        self.p = pipeline
        self.enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.t_ms = 10_000
        self.mode = GUIDED
        self.health = health
        self.sent: list[tuple[object, dict]] = []

    def feed(self, name: str, *fields, local_s: float | None = None) -> None:
        m = getattr(self.enc, f"{name.lower()}_encode")(*fields)
        msg = mavlink.MAVLink(None).parse_char(bytearray(m.pack(self.enc)))
        self.p.on_mavlink(msg, self.t_ms / 1000.0 if local_s is None else local_s)

    def heartbeat(self) -> None:
        self.feed("HEARTBEAT", mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                  ARMED, self.mode, mavlink.MAV_STATE_ACTIVE)  # fmt: skip

    def step(self, telemetry: bool = True) -> None:
        self.t_ms += 100
        if telemetry:
            lat, lon = int(-35.3624 * 1e7), int(149.1663 * 1e7)
            self.feed("GLOBAL_POSITION_INT", self.t_ms, lat, lon, 614000, 30000, 0, 0, 0, 0)
            self.feed("ATTITUDE", self.t_ms, 0, 0, 0, 0, 0, 0)
            self.feed("EXTENDED_SYS_STATE", 0, mavlink.MAV_LANDED_STATE_IN_AIR)
            if self.t_ms % 1000 == 0:
                self.heartbeat()
                if self.health:
                    self.feed("EKF_STATUS_REPORT", EKF_OK, 0, 0, 0, 0, 0)
                    self.feed("GPS_RAW_INT", 0, 3, lat, lon, 0, 0, 0, 0, 0, 10)
        self.p.tick(self.t_ms / 1000.0)

    def engage(self) -> None:
        """A heartbeat, then 3 s of telemetry: guided, armed, airborne, healthy: engaged."""
        self.heartbeat()
        for _ in range(30):
            self.step()

    def pilot_selects(self, mode: int) -> None:
        self.mode = mode
        self.heartbeat()
        self.step()


def make(health: bool = True) -> tuple[Pipeline, Vehicle]:
    sent = []
    p = Pipeline(Config(), planner=None, send=lambda msg, **kw: sent.append((msg, kw)))
    v = Vehicle(p, health)
    v.sent = sent
    return p, v


def requested_ids(sent) -> set[int]:
    return {int(m.param1) for m, _ in sent if m.get_type() == "COMMAND_LONG"
            and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL}  # fmt: skip


def texts(sent) -> list[str]:
    return [m.text for m, _ in sent if m.get_type() == "STATUSTEXT"]


def test_a_heartbeat_alone_starts_the_requests():
    p, v = make()
    v.heartbeat()
    p.tick(v.t_ms / 1000.0)  # no vehicle clock yet: the port is silent but for HEARTBEAT
    ids = requested_ids(v.sent)
    for name in ("HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE", "EXTENDED_SYS_STATE",
                 "SYS_STATUS", "GPS_RAW_INT", "EKF_STATUS_REPORT", "HOME_POSITION"):
        assert getattr(mavlink, f"MAVLINK_MSG_ID_{name}") in ids, name
    assert p.engagement.state.value == "waiting"


def test_missing_health_blocks_engagement_and_says_why(caplog):
    p, v = make(health=False)
    v.heartbeat()
    with caplog.at_level(logging.WARNING, logger="onboard.service"):
        for _ in range(int(10 * (MISSING_GRACE_S + 2))):
            v.step()
    assert p.engagement.state.value == "ready"
    assert not [m for m, _ in v.sent if m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"]
    said = " | ".join(texts(v.sent))
    assert "not engaging: no EKF_STATUS_REPORT no GPS_RAW_INT" in said
    assert "no telemetry:" in said and "EKF_STATUS_REPORT" in said and "GPS_RAW_INT" in said
    assert "not engaging: no EKF_STATUS_REPORT, no GPS_RAW_INT" in caplog.text
    # The health reports arrive: it engages, and streams targets.
    v.health = True
    for _ in range(20):
        v.step()
    assert p.engagement.state.value == "engaged"
    assert [m for m, _ in v.sent if m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"]


def test_targets_are_valid_only_briefly_and_while_their_state_lasts():
    p, v = make()
    v.engage()
    assert p.engagement.state.value == "engaged"
    targets = [(m, kw) for m, kw in v.sent if m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"]
    _, kw = targets[-1]
    assert kw["tag"] == "target" and kw["still_valid"]()
    assert kw["expires_s"] == pytest.approx(v.t_ms / 1000.0 + 0.3, abs=1e-6)
    v.pilot_selects(LOITER)  # the pilot takes over
    assert p.engagement.state.value == "disengaged"
    assert not kw["still_valid"]()  # queued but not yet written: the link drops it


def test_heartbeat_loss_is_reported_while_disengaged(caplog):
    p, v = make()
    v.engage()
    v.pilot_selects(LOITER)
    assert p.engagement.state.value == "disengaged"
    with caplog.at_level(logging.WARNING, logger="onboard.service"):
        for _ in range(50):  # 5 s of silence
            v.step(telemetry=False)
    assert "autopilot heartbeat lost" in caplog.text
    assert "emitter search: autopilot heartbeat lost" in texts(v.sent)


def test_a_stall_of_this_computer_does_not_disengage_and_a_dead_link_still_does():
    p, v = make()
    v.engage()
    # The computer stalls 2 s: the loop's first run after it comes before the link thread
    # has read what the autopilot sent meanwhile (a real autopilot's clock went on).
    v.t_ms += 2000
    p.tick(v.t_ms / 1000.0)
    assert p.engagement.state.value == "engaged"
    for _ in range(10):
        v.step()
    assert p.engagement.state.value == "engaged"
    # The link dies while the loop runs: stale after a second of listening to nothing.
    steps = 0
    while p.engagement.state.value == "engaged" and steps < 20:
        v.step(telemetry=False)
        steps += 1
    assert p.engagement.state.value == "disengaged" and steps == 11, steps
    assert "stale position" in p.authority._last_reason


def reading(v: Vehicle, bearing_deg: float = 45.0) -> None:
    data = f'{{"v": 1, "time_boot_ms": {v.t_ms}, "bearing_deg": {bearing_deg}}}'.encode()
    v.p.on_datagram(data, v.t_ms / 1000.0)


def test_one_wild_timestamp_is_an_outlier_not_the_new_clock():
    p, v = make()
    v.engage()
    assert p.engagement.state.value == "engaged"
    # One GLOBAL_POSITION_INT stamped a thousand seconds ahead, arriving now.
    v.feed("GLOBAL_POSITION_INT", v.t_ms + 1_000_000, int(-35.3624 * 1e7), int(149.1663 * 1e7),
           614000, 30000, 0, 0, 0, 0, local_s=v.t_ms / 1000.0)  # fmt: skip
    for _ in range(20):
        v.step()
    assert p.rejects["vehicle.clock_outlier"] == 1
    assert p.engagement.state.value == "engaged"  # not blinded: poses keep matching
    assert abs(p.vehicle.clock.latest_ms - v.t_ms) < 200


def test_a_reboot_resets_the_pose_history_and_measurement_resumes(caplog):
    from dataclasses import replace

    sent = []
    config = replace(Config(), sensor=replace(Config().sensor, modality="bearing"))
    p = Pipeline(config, send=lambda msg, **kw: sent.append((msg, kw)))
    v = Vehicle(p)
    v.sent = sent
    v.heartbeat()
    for _ in range(30):
        v.step()
        reading(v)
    before = len(p.measurements)
    assert before > 10 and p.engagement.state.value == "engaged"
    with caplog.at_level(logging.WARNING, logger="onboard.service"):
        v.t_ms = 1_000  # the autopilot rebooted: its clock starts again
        for _ in range(30):
            v.step()
            reading(v)
    assert "emitter search: autopilot clock reset" in texts(sent)
    assert "pose history reset" in caplog.text and "heartbeat lost" not in caplog.text
    assert p.vehicle.clock.resets == 1
    assert p.engagement.state.value == "disengaged"  # its positions went with the old clock
    assert len(p.measurements) >= before + 20  # and readings match the new clock's poses
    assert p.measurements[-1].time_boot_ms < 5_000


def test_the_disc_includes_the_autopilots_own_position_accuracy():
    """GPS_RAW_INT's h_acc widens every channel's disc (the whole belief sits where the
    vehicle thinks it measured from); a fix without it, or filter.position_sigma_m, does not."""
    from dataclasses import replace

    from onboard.config import FilterConfig

    def flown(h_acc_mm: int, position_sigma_m=None):
        config = replace(Config(), filter=FilterConfig(position_sigma_m=position_sigma_m))
        p = Pipeline(config, planner=None, send=lambda msg, **kw: None)
        v = Vehicle(p)
        v.engage()
        for k in range(40):  # readings from one spot: a wide belief along a bearing
            v.step()
            reading(v, 45.0 + (k % 3))
        v.feed("GPS_RAW_INT", 0, 3, 0, 0, 0, 0, 0, 0, 0, 10, 0, h_acc_mm, 0, 0, 0, 0)
        return p.estimate()

    plain, given = flown(0), flown(4000)
    assert plain.position_sigma_m == 0.0 and given.position_sigma_m == 4.0
    assert given.radius90_m > plain.radius90_m
    assert (given.mean_north_m, given.mean_east_m) == (plain.mean_north_m, plain.mean_east_m)
    assert flown(4000, position_sigma_m=0.0) == plain  # the configured figure wins
    assert flown(0, position_sigma_m=4.0).radius90_m == given.radius90_m
