"""Front ends into the pipeline: epoch stamps mapped to boot time, bearings from the nose made
absolute with the yaw at the reading's time, one belief per channel, NAMED_VALUE_FLOAT,
malformed input counted. Real MAVLink messages, no sockets."""

import json
import math
import os

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"

from onboard.config import Config, build  # noqa: E402
from onboard.mavlink.codec import mavlink  # noqa: E402
from onboard.pipeline import Pipeline  # noqa: E402

AP = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
UTC0_MS = 1_767_225_600_000


def real(msg, enc=AP):
    """The message as the link would hand it over: packed and parsed."""
    return mavlink.MAVLink(None).parse_char(bytearray(msg.pack(enc)))


class Flight:
    """A pipeline fed a vehicle that flies east at 5 m/s with yaw turning 10 deg/s; local time
    runs with boot time (``local = 1000 + boot``)."""

    def __init__(self, config: Config):
        self.p = Pipeline(config, planner=None)
        self.origin = config.field.origin
        self.p.on_mavlink(real(AP.heartbeat_encode(2, 3, 0, 0, 4)), 1000.0)

    def pose(self, t_ms: int):
        return 100.0, 20.0 + 0.005 * t_ms, (10.0 * t_ms / 1000.0) % 360.0

    def fly(self, t0_ms: int, t1_ms: int, step_ms: int = 100, utc: bool = True) -> None:
        for t in range(t0_ms, t1_ms + 1, step_ms):
            north, east, yaw = self.pose(t)
            lat, lon, _ = self.origin.ned_to_geodetic(north, east)
            local = 1000.0 + t / 1000.0
            self.p.on_mavlink(real(AP.global_position_int_encode(
                t, int(round(lat * 1e7)), int(round(lon * 1e7)), 0, 30000, 0, 0, 0, 0)), local)
            yaw_rad = math.radians(yaw if yaw <= 180 else yaw - 360)
            self.p.on_mavlink(real(AP.attitude_encode(t, 0, 0, yaw_rad, 0, 0, 0)), local)
            if utc and t % 1000 == 0:
                self.p.on_mavlink(real(AP.system_time_encode((UTC0_MS + t) * 1000, t)), local)


def config(**radio) -> Config:
    return build(Config, {"sensor": {"modality": "bearing"}, "radio": radio})


def datagram(**fields) -> bytes:
    return json.dumps({"v": 1, **fields}).encode()


def test_an_epoch_stamp_is_applied_at_its_boot_time():
    f = Flight(config(inputs=[{"kind": "json_udp", "listen": "127.0.0.1:0", "clock": "utc"}]))
    f.fly(0, 3000)
    f.p.on_radio(0, datagram(epoch_ms=UTC0_MS + 2250, bearing_deg=10.0), 1003.3)
    (m,) = f.p.measurements
    assert m.time_boot_ms == 2250
    assert m.pose.east_m == pytest.approx(20.0 + 0.005 * 2250, abs=0.02)  # cm of the GPS ints


def test_before_gps_time_a_utc_stamp_is_counted_not_applied():
    f = Flight(config(inputs=[{"kind": "json_udp", "listen": "127.0.0.1:0", "clock": "utc"}]))
    f.fly(0, 3000, utc=False)
    f.p.on_radio(0, datagram(epoch_ms=UTC0_MS + 2250, bearing_deg=10.0), 1003.3)
    assert not f.p.measurements and f.p.rejects["clock.utc_unlocked"] == 1


def test_a_companion_stamp_with_a_configured_offset():
    # The front end's clock runs 1.5 s ahead of the companion's; the vehicle clock stands in
    # for TIMESYNC (local = 1000 s + boot).
    inp = {"kind": "json_udp", "listen": "127.0.0.1:0", "clock_offset_ms": 1500.0}
    f = Flight(config(inputs=[inp]))
    f.fly(0, 3000)
    f.p.on_radio(0, datagram(epoch_ms=1_000_000 + 2000 + 1500, bearing_deg=10.0), 1003.1)
    (m,) = f.p.measurements
    assert m.time_boot_ms == 2000


def test_a_bearing_from_the_nose_gets_the_yaw_at_its_own_time():
    f = Flight(config())
    f.fly(0, 3000)
    f.p.on_datagram(datagram(time_boot_ms=2450, relative_bearing_deg=350.0), 1003.1)
    (m,) = f.p.measurements
    assert m.z == pytest.approx((350.0 + 24.5) % 360.0, abs=1e-3)  # yaw 24.5 deg at 2.45 s


def test_each_channel_has_its_own_belief_and_the_first_heard_is_searched():
    f = Flight(config(max_channels=2))
    f.fly(0, 5000)
    for k in range(10):
        t = 1000 + 300 * k
        north, east, _ = f.pose(t)
        to_a = math.degrees(math.atan2(150.0 - east, 40.0 - north)) % 360.0
        to_b = math.degrees(math.atan2(30.0 - east, 180.0 - north)) % 360.0
        f.p.on_datagram(datagram(time_boot_ms=t, bearing_deg=to_a, channel=433920), 1005.1)
        f.p.on_datagram(datagram(time_boot_ms=t, bearing_deg=to_b, channel=434100), 1005.1)
        f.p.on_datagram(datagram(time_boot_ms=t, bearing_deg=1.0, channel=7), 1005.1)
    ing = f.p.ingest
    assert ing.selected == 433920 and sorted(ing.beliefs) == [433920, 434100]
    assert f.p.rejects["reading.too_many_channels"] == 10
    assert ing.applied_by_channel == {433920: 10, 434100: 10}
    a, b = ing.estimates()[433920], ing.estimates()[434100]
    assert math.hypot(a.mean_north_m - 40, a.mean_east_m - 150) < 15
    assert math.hypot(b.mean_north_m - 180, b.mean_east_m - 30) < 15
    assert f.p.estimate() == a
    ing.select(434100)
    assert f.p.estimate() == b


def test_a_configured_channel_is_searched_from_the_start():
    f = Flight(config(channel=434100))
    f.fly(0, 2000)
    f.p.on_datagram(datagram(time_boot_ms=1500, bearing_deg=90.0, channel=433920), 1002.1)
    assert f.p.ingest.selected == 434100 and f.p.filter.updates == 0
    assert f.p.ingest.beliefs[433920].filter.updates == 1


def test_named_value_float_from_the_vehicle():
    inp = {"kind": "named_value_float", "name": "RDF_BRG", "quantity": "bearing_deg",
           "channel": 5}
    f = Flight(config(inputs=[inp]))
    f.fly(0, 2000)
    lua = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)  # a Lua script on the autopilot
    f.p.on_mavlink(real(lua.named_value_float_encode(1500, b"RDF_BRG", 123.0), lua), 1002.1)
    f.p.on_mavlink(real(lua.named_value_float_encode(1600, b"OTHER", 1.0), lua), 1002.1)
    (m,) = f.p.measurements
    assert (m.time_boot_ms, m.z, m.channel) == (1500, pytest.approx(123.0), 5)


@pytest.mark.parametrize("data,reason", [
    (b"{", "udp.not_json"),
    (datagram(time_boot_ms=1, bearing_deg=1.0, channel=-1), "udp.bad_channel"),
    (datagram(time_boot_ms=1, bearing_deg=1.0, channel=2**24), "udp.bad_channel"),
    (datagram(epoch_ms="soon", bearing_deg=1.0), "udp.bad_time"),
    (datagram(epoch_ms=1e15, time_boot_ms=5, bearing_deg=1.0), "udp.bad_time"),
    (datagram(time_boot_ms=1, rssi_dbm=-60.0, bearing_deg=1.0), "udp.unknown_kind"),
])  # fmt: skip
def test_malformed_readings_are_counted(data, reason):
    f = Flight(config())
    f.fly(0, 1000)
    f.p.on_datagram(data, 1001.0)
    assert f.p.rejects[reason] == 1 and not f.p.measurements


def test_timesync_requests_go_out_and_answers_lock_the_companion_clock():
    sent = []
    f = Flight(config())
    f.p.out._send = lambda msg, **kw: sent.append(msg)
    f.fly(0, 0)
    for k in range(5):
        f.p.tick(1000.0 + k)
        (req,) = [m for m in sent if m.get_type() == "TIMESYNC"][-1:]
        assert req.tc1 == 0
        f.p.on_mavlink(real(AP.timesync_encode(int((k * 1000 + 5) * 1e6), req.ts1)),
                       1000.0 + k + 0.01)
    assert f.p.ingest.clocks.timesync.mapping is not None
    boot, sigma = f.p.ingest.clocks.to_boot_ms(1_002_500.0, "companion")
    assert boot == pytest.approx(2500.0, abs=1.0)


def test_every_channel_survives_a_restart(tmp_path):
    from onboard import checkpoint

    cfg = config(channel=434100)
    f = Flight(cfg)
    f.fly(0, 3000)
    for k, c in enumerate([433920, 434100, 433920, 434100, 433920]):
        f.p.on_datagram(datagram(time_boot_ms=1000 + 300 * k, bearing_deg=40.0 * k, channel=c),
                        1003.1)
    checkpoint.save(tmp_path / checkpoint.NAME, checkpoint.capture(f.p, cfg))
    q = Pipeline(cfg, planner=None)
    assert checkpoint.resume(q, cfg, tmp_path)
    assert q.ingest.selected == 434100 and sorted(q.ingest.beliefs) == [433920, 434100]
    for c in (433920, 434100):
        got, had = q.ingest.beliefs[c].filter, f.p.ingest.beliefs[c].filter
        assert (got.log_joint == had.log_joint).all() and got.updates == had.updates
    assert q.ingest.applied_by_channel == {433920: 3, 434100: 2}
    assert [m.channel for m in q.measurements] == [433920, 434100, 433920, 434100, 433920]


def test_the_ground_station_hears_every_channel():
    sent = []
    f = Flight(config(channel=434100))
    f.p.out._send = lambda msg, **kw: sent.append(msg)
    f.fly(0, 3000)
    for k, c in enumerate([433920, 434100, 433920]):
        f.p.on_datagram(datagram(time_boot_ms=1000 + 300 * k, bearing_deg=40.0 * k, channel=c),
                        1003.1)
    f.p.tick(1003.2)
    texts = [m.text for m in sent if m.get_type() == "STATUSTEXT"]
    channel = [m.value for m in sent if m.get_type() == "NAMED_VALUE_INT" and m.name == "CHANNEL"]
    assert channel == [434100]
    assert any(t.startswith("ch433920 ") for t in texts)
    assert not any(t.startswith("ch434100") for t in texts)  # the searched one speaks plainly


def kraken_line(epoch_ms: int, doa_deg: float, confidence: float = 19.374,
                freq_hz: int = 433920000) -> bytes:
    """One DOA_value.html line in the KrakenSDR's layout (onboard/radio/kraken.py), its
    spectrum cut to three values."""
    return (f"{epoch_ms}, {doa_deg}, {confidence}, -44.7012, {freq_hz}, UCA, 100, NOCALL, 0.0, "
            "0.0, 0.0, 0.0, GPS, R, R, R, R, 0.00, 0.41, 1.73 \n").encode()


def test_a_kraken_line_becomes_a_bearing_from_north_at_its_own_time():
    inp = {"kind": "kraken_http", "url": "http://127.0.0.1:8081/DOA_value.html", "clock": "utc",
           "array_offset_deg": 10.0, "min_confidence": 5.0}
    f = Flight(config(inputs=[inp]))
    f.fly(0, 4000)
    body = kraken_line(UTC0_MS + 2050, 237.0) + kraken_line(UTC0_MS + 2050, 100.0, 3.0)
    f.p.on_radio(0, body, 1004.1)
    (m,) = f.p.measurements
    # The frame's middle: 50 ms (half its 100 ms) before the stamp that marks its end.
    assert (m.time_boot_ms, m.channel) == (2000, 433920)
    assert m.z == pytest.approx((237.0 + 10.0 + 20.0) % 360.0, abs=1e-3)  # yaw 20 deg at 2 s
    assert f.p.rejects["kraken_http.low_confidence"] == 1
    f.p.on_radio(0, b"<doa><bearing>1</bearing></doa>\n\xff\xfe", 1004.2)
    assert f.p.rejects["kraken_http.not_csv"] == 2 and len(f.p.measurements) == 1


def test_received_strength_from_a_lua_script_is_applied():
    from onboard.sensors import Pose

    cfg = build(Config, {"sensor": {"modality": "rssi"}, "radio": {"inputs": [
        {"kind": "named_value_float", "name": "RSSI", "quantity": "rssi_dbm"}]}})
    f = Flight(cfg)
    f.fly(0, 9000)
    sensor = cfg.sensor_for()
    rng = np.random.default_rng(3)
    lua = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    for k in range(40):
        t = 4500 + 100 * k  # within the 5 s of poses behind the newest
        north, east, yaw = f.pose(t)
        z = sensor.sample(Pose(north, east, yaw), (150.0, 60.0), rng)
        f.p.on_mavlink(real(lua.named_value_float_encode(t, b"RSSI", z), lua), 1000 + t / 1000)
    f.p.on_datagram(datagram(time_boot_ms=8000, rssi_dbm=float("nan")), 1009.2)
    f.p.on_datagram(datagram(time_boot_ms=8000, bearing_deg=1.0), 1009.2)
    assert f.p.applied == 40
    assert f.p.rejects["reading.out_of_range"] == 1 and f.p.rejects["reading.wrong_modality"] == 1
    # A single pass along a line leaves a ring of places, but the readings are an emitter's:
    # "absent" is gone and the truth's cell is well above the prior's level.
    assert f.p.estimate().p_absent < 1e-6
    grid = f.p.ingest.belief.grid
    assert f.p.filter.belief[grid.cell_of(150.0, 60.0)] > 2.0 / grid.n**2


def test_a_kraken_pro_post_becomes_a_bearing_from_north():
    # The "Kraken Pro" JSON POST (onboard/radio/kraken.py): radioBearing counter-clockwise
    # from the array's zero, tStamp the frame's end in epoch ms.
    inp = {"kind": "kraken_post", "listen": "127.0.0.1:0", "clock": "utc"}
    f = Flight(config(inputs=[inp]))
    f.fly(0, 4000)
    body = json.dumps({"station_id": "NOCALL", "tStamp": UTC0_MS + 3050, "gps_timestamp": 0,
                       "latitude": "0.0", "longitude": "0.0", "gpsBearing": "0.0",
                       "speed": "0.0", "radioBearing": "123.0", "conf": "19.37",
                       "power": "-44.7", "freq": 433920000, "antType": "UCA", "latency": 100,
                       "processing_time": 31, "doaArray": "0.00,0.41,1.73,",
                       "adc_overdrive": 0, "num_corr_sources": "1", "snr_db": 21.5}).encode()
    f.p.on_radio(0, body, 1004.1)
    f.p.on_radio(0, b"radiobearing=oops&time=1", 1004.1)
    (m,) = f.p.measurements
    assert (m.time_boot_ms, m.channel) == (3000, 433920)
    assert m.z == pytest.approx((360.0 - 123.0 + 30.0) % 360.0, abs=1e-3)  # yaw 30 at 3 s
    assert sum(v for k, v in f.p.rejects.items() if k.startswith("kraken_post.")) == 1
