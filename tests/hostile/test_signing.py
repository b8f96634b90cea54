"""MAVLink 2 signing: a signed flight works; a stranger's unsigned packets change nothing."""

from __future__ import annotations

import os
import socket
import time

import pytest

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402

from onboard.config import Config, build  # noqa: E402
from onboard.mavlink import signing  # noqa: E402
from onboard.mavlink.codec import mavlink  # noqa: E402
from onboard.mavlink.link import MavlinkLink  # noqa: E402
from onboard.service import Service  # noqa: E402
from tests.replay.flight import (  # noqa: E402
    ORIGIN,
    Running,
    free_port,
    make_bridge,
    service_config,
    tcp_url,
    wait_until,
)

KEY = bytes(range(32))


@pytest.fixture
def key_file(tmp_path):
    p = tmp_path / "signing.key"
    p.write_bytes(KEY)
    return p


def test_key_file_checks(tmp_path):
    (tmp_path / "hex").write_text(KEY.hex() + "\n")
    assert signing.load_key(tmp_path / "hex") == KEY
    (tmp_path / "short").write_bytes(b"x" * 31)
    with pytest.raises(signing.SigningError, match="32 bytes"):
        signing.load_key(tmp_path / "short")
    with pytest.raises(signing.SigningError, match="cannot read"):
        signing.load_key(tmp_path / "missing")


def test_timestamp_persists_and_never_goes_back(tmp_path):
    assert signing.read_timestamp(tmp_path) is None
    signing.write_timestamp(tmp_path, 10**13)
    assert signing.read_timestamp(tmp_path) == 10**13
    # A companion whose clock came up in 1970 still starts past the stored value.
    assert signing.initial_timestamp(10**13, 0.0) > 10**13
    assert signing.initial_timestamp(None, 1420070401.0) == 100_000


def _stranger(bridge):
    return mavutil.mavlink_connection(tcp_url(bridge), source_system=200, source_component=190,
                                      autoreconnect=False)  # fmt: skip


def test_signed_flight_and_a_strangers_unsigned_commands_do_nothing(tmp_path, key_file):
    radio_port = free_port()
    bridge = make_bridge(radio_port, speedup=10.0, signing_key=KEY)
    stranger = None
    try:
        config = service_config(bridge, radio_port, tmp_path, mission="signed",
                                mavlink={"signing_key_file": str(key_file)})  # fmt: skip
        service = Service(config)
        run = Running(service)
        try:
            assert wait_until(lambda: service.pipeline.engagement.state.value == "engaged", 40)
            assert bridge.autopilot.in_guided
            # Flying the search (its first plan made and streaming) before the stranger speaks:
            # on a loaded machine the first plan can take longer than the stranger's second.
            assert wait_until(lambda: service.pipeline.targets_sent > 10, 30)
            stranger = _stranger(bridge)
            lat, lon, _ = ORIGIN.ned_to_geodetic(190.0, 190.0)
            t_end = bridge.now_s + 5.0
            sent = 0
            while bridge.now_s < t_end and sent < 200:
                stranger.mav.set_mode_send(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)  # RTL
                stranger.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                               mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 9,
                                               0, 0, 0, 0, 0)  # fmt: skip
                stranger.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                               0, 21196, 0, 0, 0, 0, 0)  # fmt: skip
                stranger.mav.set_position_target_global_int_send(
                    0, 1, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0x09F8,
                    int(lat * 1e7), int(lon * 1e7), 30.0, 0, 0, 0, 0, 0, 0, 0, 0)  # fmt: skip
                sent += 4
                time.sleep(0.02)
            assert bridge.autopilot.in_guided and bridge.autopilot.armed
            assert service.pipeline.engagement.state.value == "engaged"
            assert bridge.hub.rejected_unsigned >= sent // 2
        finally:
            summary = run.stop()
    finally:
        if stranger is not None:
            stranger.close()
        bridge.stop()
    assert summary["measurements"] > 5 and summary["targets_sent"] > 10
    assert summary["rejects"].get("mavlink.bad_signature", 0) == 0  # nothing unsigned got to us
    assert signing.read_timestamp(tmp_path / "signed") > 0


class _FakeAutopilot:
    """A signed (or unsigned) ArduPilot stand-in over UDP, with a payload component."""

    def __init__(self, port: int, key: bytes | None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.target = ("127.0.0.1", port)
        self.ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.payload = mavlink.MAVLink(None, srcSystem=1, srcComponent=158)
        if key is not None:
            start = signing.initial_timestamp(None, time.time())
            signing.apply(self.ap, key, start)
            signing.apply(self.payload, key, start, link_id=1)

    def send(self, mav, msg):
        self.sock.sendto(msg.pack(mav), self.target)

    def step(self, t_ms: int, custom_mode: int, armed: bool, bearing: float | None):
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        self.send(self.ap, self.ap.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR,
                  mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base, custom_mode,
                  mavlink.MAV_STATE_ACTIVE))  # fmt: skip
        lat, lon, _ = ORIGIN.ned_to_geodetic(50.0 + t_ms / 1000.0, 50.0)
        self.send(self.ap, self.ap.global_position_int_encode(
            t_ms, int(lat * 1e7), int(lon * 1e7), 0, 30000, 0, 0, 0, 0))  # fmt: skip
        if bearing is not None:
            self.send(self.payload, self.payload.debug_vect_encode(
                b"RADIO_BRG", (t_ms - 50) * 1000, bearing, 0.0, 0.0))  # fmt: skip


def test_service_ignores_unsigned_messages(tmp_path, key_file):
    port = free_port()
    config = build(Config, {
        "sensor": {"modality": "bearing"}, "maps": {"provider": "exact"},
        "mavlink": {"connection": f"udpin:127.0.0.1:{port}", "signing_key_file": str(key_file)},
        "radio": {"udp_listen": ""}, "logging": {"log_dir": str(tmp_path)}, "mission_id": "s",
    })  # fmt: skip
    service = Service(config)
    run = Running(service)
    signed, stranger = _FakeAutopilot(port, KEY), _FakeAutopilot(port, None)
    try:
        for k in range(40):  # 4 s of vehicle time at 10 Hz, about 1 s of wall time
            t = 1000 + 100 * k
            signed.step(t, 4, True, 90.0 if k % 5 == 0 else None)  # GUIDED, armed
            stranger.step(t + 50, 6, False, 123.0)  # RTL, disarmed, bogus readings
            time.sleep(0.02)
        wait_until(lambda: len(service.pipeline.measurements) >= 7, 5.0)
    finally:
        summary = run.stop()
        signed.sock.close()
        stranger.sock.close()
    p = service.pipeline
    assert p.vehicle.status.heartbeat.custom_mode == 4 and p.vehicle.status.heartbeat.armed
    assert summary["rejects"]["mavlink.bad_signature"] >= 100  # 3 unsigned packets a step
    assert all(m.z != pytest.approx(123.0) for m in p.measurements)
    assert len(p.measurements) >= 7
    stored = signing.read_timestamp(tmp_path / "s")
    assert stored is not None and stored > 0
    again = Service(config)  # the restarted service signs past what was stored
    try:
        assert again.link.conn.mav.signing.timestamp >= stored + signing.RESTART_MARGIN
    finally:
        again.link.conn.close()
        planning = getattr(again, "_planning", None)  # the planning worker, if the service has one
        if planning is not None:
            planning.shutdown(wait=False, cancel_futures=True)


def test_a_forged_frame_does_not_lock_out_the_genuine_stream():
    """A stranger without the key sends one frame in the vehicle's own stream (system 1,
    component 1, link 0) with a timestamp far ahead. pymavlink alone records that timestamp
    before it checks the signature, and every later genuine frame then reads as a replay."""
    got = []
    rx = free_port()
    link = MavlinkLink(f"udpin:127.0.0.1:{rx}", heartbeat_hz=0,
                       on_message=lambda m, t: got.append(m),
                       setup=lambda conn: signing.apply(conn.mav, KEY, 0))  # fmt: skip
    link.start()
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    now = signing.initial_timestamp(None, time.time())
    vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    vehicle.signing.secret_key, vehicle.signing.sign_outgoing = KEY, True
    vehicle.signing.timestamp = now
    forger = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    forger.signing.secret_key, forger.signing.sign_outgoing = bytes(32), True  # wrong key
    forger.signing.timestamp = now + 10**9  # about three hours ahead

    def send(mav, n):
        for _ in range(n):
            out.sendto(mav.heartbeat_encode(2, 3, 0, 4, 4).pack(mav), ("127.0.0.1", rx))
            time.sleep(0.01)

    try:
        send(vehicle, 5)
        send(forger, 1)
        send(vehicle, 20)
        assert wait_until(lambda: len(got) >= 25, 5.0), (len(got), link.bad_signature)
        # A genuine frame sent again (a replay) is refused.
        frame = vehicle.heartbeat_encode(2, 3, 0, 4, 4).pack(vehicle)
        out.sendto(frame, ("127.0.0.1", rx))
        out.sendto(frame, ("127.0.0.1", rx))
        assert wait_until(lambda: len(got) == 26 and link.bad_signature == 2, 5.0), (
            len(got), link.bad_signature)
    finally:
        link.stop()
        link.join(2)
        out.close()


def test_forged_and_replayed_frames_on_a_live_link_are_refused():
    """The simulator's ``link.forgeries`` fault, over TCP: a stranger sends a position 10 km
    away in the autopilot's name, signed with a wrong key and a timestamp three hours ahead,
    then replays a genuine position frame the autopilot sent a second before. Both are
    refused, and genuine positions keep coming."""
    from sim_bridge.faults import FaultConfig, LinkFaultConfig

    bridge = make_bridge(None, speedup=5.0, signing_key=KEY,
                         faults=FaultConfig(link=LinkFaultConfig(forgeries=(3.0,))))  # fmt: skip
    positions = []
    link = MavlinkLink(tcp_url(bridge), heartbeat_hz=1.0,
                       on_message=lambda m, t: positions.append(m.lat * 1e-7)
                       if m.get_type() == "GLOBAL_POSITION_INT" else None,
                       setup=lambda conn: signing.apply(
                           conn.mav, KEY, signing.initial_timestamp(None, time.time())))
    link.start()
    try:
        # The service asks for positions; a silent ArduPilot link sends none unasked.
        link.send(link.mav.command_long_encode(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                               mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                                               100_000, 0, 0, 0, 0, 0))  # fmt: skip
        assert wait_until(lambda: bridge.forged_sent == 2, 20.0), bridge.forged_sent
        before = len(positions)
        assert wait_until(lambda: len(positions) >= before + 10, 10.0)
        assert link.bad_signature == 2, link.bad_signature
        home_lat = positions[0]
        assert all(abs(lat - home_lat) < 0.01 for lat in positions)  # 10 km is 0.09 deg
    finally:
        link.stop()
        link.join(2)
        bridge.stop()


def test_a_replay_on_a_lossy_link_is_of_a_frame_the_receiver_has_seen_superseded():
    """On a link that loses frames, the autopilot's very last position frame may never have
    arrived; replayed, it would be a late genuine frame to the receiver and rightly accepted.
    The forger replays an older one, so every replay is a replay: ten forgeries on a link
    losing a third of its frames are all refused, twice ten frames."""
    from sim_bridge.faults import FaultConfig, LinkFaultConfig

    times = tuple(3.0 + 0.7 * k for k in range(10))
    bridge = make_bridge(None, speedup=5.0, signing_key=KEY, faults=FaultConfig(
        link=LinkFaultConfig(loss_pct=33.0, forgeries=times)))  # fmt: skip
    link = MavlinkLink(tcp_url(bridge), heartbeat_hz=1.0, on_message=lambda m, t: None,
                       setup=lambda conn: signing.apply(
                           conn.mav, KEY, signing.initial_timestamp(None, time.time())))
    link.start()
    try:
        for _ in range(3):  # the request itself may be lost
            link.send(link.mav.command_long_encode(
                1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 100_000, 0, 0, 0, 0, 0))
        assert wait_until(lambda: bridge.forged_sent == 2 * len(times), 30.0), bridge.forged_sent
        assert wait_until(lambda: link.bad_signature == 2 * len(times), 5.0), link.bad_signature
    finally:
        link.stop()
        link.join(2)
        bridge.stop()


def test_a_long_signed_flight_is_not_refused_by_a_peer_that_joins_late():
    """pymavlink counts one timestamp unit (10 us) per packet; ten packets a second for ten
    minutes leave a stream ten minutes behind the clock, and a ground station joining then (or
    an autopilot after a reboot) refuses a new stream more than a minute behind its own."""
    rx = free_port()
    peer = mavutil.mavlink_connection(f"udpin:127.0.0.1:{rx}", source_system=255)
    peer.setup_signing(KEY, sign_outgoing=True)  # its clock: now
    ten_minutes_ago = signing.initial_timestamp(None, time.time() - 600.0)
    link = MavlinkLink(f"udpout:127.0.0.1:{rx}", on_message=lambda m, t: None, heartbeat_hz=20,
                       setup=lambda conn: signing.apply(conn.mav, KEY, ten_minutes_ago))
    link.start()
    try:
        assert peer.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None
    finally:
        link.stop()
        link.join(2)
        peer.close()
