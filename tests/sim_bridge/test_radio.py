"""Radio payload: readings follow the onboard sensor models; both wire formats arrive."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import Client, tcp_url

from onboard.geometry import GeoOrigin, wrap_deg
from onboard.radio.wire import PAYLOAD_COMPONENT_ID, FovReading, RssiReading, decode_json
from onboard.sensors import BearingSensor, FovSensor, RssiSensor
from sim_bridge.bridge import RadioConfig
from sim_bridge.faults import RadioFaultConfig, RadioImpairment
from sim_bridge.mav import mavlink
from sim_bridge.radio import Emitter, FovStrengthModel, RadioPayload

ORIGIN = GeoOrigin(47.0, 8.0, 400.0)


def payload(sensor, emitter_ne=(100.0, 100.0), seed=7):
    rng = np.random.default_rng(seed)
    em = Emitter.place(ORIGIN, ORIGIN, field_ne_m=emitter_ne)
    return RadioPayload(sensor, em, FovStrengthModel(),
                        RadioImpairment(RadioFaultConfig(), np.random.default_rng(seed + 1)), rng)


def test_bearing_readings_match_sensor_model():
    sensor = BearingSensor(sigma_deg=10.0)
    p = payload(sensor)
    n = 4000
    z = np.array([p.measure(i, 0.0, 20.0, 50.0, 0.0).bearing_deg for i in range(n)])
    beta = math.degrees(math.atan2(100.0 - 50.0, 100.0 - 20.0))
    err = wrap_deg(z - beta)
    assert abs(err.mean()) < 4.5 * 10.0 / math.sqrt(n)
    assert abs(err.std() - 10.0) < 0.6
    assert np.all((z >= 0) & (z < 360))



def test_rssi_readings_match_sensor_model():
    sensor = RssiSensor(true_p0_dbm=-30.0)
    p = payload(sensor)
    n = 4000
    readings = [p.measure(i, 0.0, 20.0, 40.0, 0.0) for i in range(n)]
    assert all(isinstance(r, RssiReading) and r.channel == 0 for r in readings)
    z = np.array([r.rssi_dbm for r in readings])
    mean = -30.0 - 20.0 * math.log10(100.0)  # 100 m from the emitter at (100, 100)
    assert abs(z.mean() - mean) < 4.5 * 4.0 / math.sqrt(n)
    assert abs(z.std() - 4.0) < 0.3
    assert np.all((z >= sensor.z_min_dbm) & (z <= sensor.z_max_dbm))

@pytest.mark.parametrize(("yaw_deg", "p_expected"), [(0.0, 0.9), (90.0, 0.5), (180.0, 0.1)],
                         ids=["front", "side", "back"])
def test_fov_strength_order_obeys_sensor_probabilities(yaw_deg, p_expected):
    sensor = FovSensor()
    p = payload(sensor, emitter_ne=(150.0, 50.0))
    n = 3000
    ones = 0
    for i in range(n):
        r = p.measure(i, 0.0, 50.0, 50.0, yaw_deg)  # emitter due north, 100 m
        assert isinstance(r, FovReading)
        z = FovSensor.measurement_from_strengths(r.forward_dbm, r.aft_dbm)
        assert z == p.last_z
        ones += z
    sd = math.sqrt(p_expected * (1 - p_expected) / n)
    assert abs(ones / n - p_expected) < 4.5 * sd


def test_fov_strengths_fall_with_distance_and_stay_in_range():
    m = FovStrengthModel()
    rng = np.random.default_rng(3)
    near = np.mean([sum(m.strengths(1, 10.0, 0.0, rng)) / 2 for _ in range(500)])
    far = np.mean([sum(m.strengths(1, 300.0, 0.0, rng)) / 2 for _ in range(500)])
    assert near - far > 25.0  # 10 * 2.2 * log10(30) = 32 dB
    for d in (0.0, 1.0, 1e5):
        f, a = m.strengths(0, d, 30.0, rng)
        assert -200 <= f <= 30 and -200 <= a <= 30 and a > f


def test_udp_readings_arrive_at_the_configured_rate(make_bridge, radio_sink):
    make_bridge(speedup=40.0)
    readings = []
    for _ in range(200):
        if len(readings) >= 4:
            break
        try:
            readings.append(decode_json(radio_sink.recv(2048)))
        except TimeoutError:
            continue
    assert len(readings) == 4
    t = [r.time_boot_ms for r in readings]
    assert all(b - a == 1000 for a, b in zip(t, t[1:], strict=False))


def test_mavlink_payload_component_sends_debug_vect(make_bridge):
    bridge = make_bridge(radio=RadioConfig(sensor=BearingSensor(), output="mavlink"))
    c = Client(tcp_url(bridge))
    try:
        m = c.wait("DEBUG_VECT", timeout_s=5.0)
        assert m is not None and m.name == "RADIO_BRG"
        assert m.get_srcSystem() == 1 and m.get_srcComponent() == PAYLOAD_COMPONENT_ID
        assert 0 <= m.x < 360 and m.time_usec % 1000 == 0
        hb = c.wait("HEARTBEAT", lambda h: h.get_srcComponent() == PAYLOAD_COMPONENT_ID)
        assert hb.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_INVALID
    finally:
        c.close()
