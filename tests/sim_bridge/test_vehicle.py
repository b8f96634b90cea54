"""Point-mass vehicle without sockets: limits hold and the physics is deterministic."""

from __future__ import annotations

import numpy as np

from sim_bridge.vehicle import PointMassVehicle, Setpoint, VehicleConfig


def fly(target, steps=3000, dt=0.01):
    v = PointMassVehicle(VehicleConfig())
    v.landed = False
    v.position_ned_m = np.array([0.0, 0.0, -10.0])
    track = []
    for _ in range(steps):
        v.step(dt, Setpoint(position_ned_m=np.array(target), yaw_deg=90.0), armed=True)
        track.append((v.position_ned_m.copy(), v.velocity_ned_mps.copy(), v.yaw_rate_dps))
    return v, track


def test_limits_and_arrival():
    v, track = fly([30.0, 40.0, -10.0])
    speeds = np.array([np.hypot(*vel[:2]) for _, vel, _ in track])
    acc = np.abs(np.diff(speeds)) / 0.01
    assert speeds.max() <= 5.0 + 1e-9
    assert acc.max() <= 2.5 + 1e-6
    assert max(abs(r) for *_, r in track) <= 45.0 + 1e-9
    arrival = next(i for i, (p, _, _) in enumerate(track) if np.hypot(p[0] - 30, p[1] - 40) < 1.0)
    assert 10.0 <= arrival * 0.01 <= 14.0
    assert abs(v.yaw_deg - 90.0) < 0.5


def test_deterministic():
    a, _ = fly([10.0, -20.0, -5.0], steps=500)
    b, _ = fly([10.0, -20.0, -5.0], steps=500)
    assert np.array_equal(a.position_ned_m, b.position_ned_m)


def test_stays_on_ground_when_disarmed_and_lands():
    v = PointMassVehicle(VehicleConfig())
    v.step(0.01, Setpoint(position_ned_m=np.array([0.0, 0.0, -10.0])), armed=False)
    assert v.landed and v.altitude_m == 0.0
    v.landed = False
    v.position_ned_m = np.array([0.0, 0.0, -1.0])
    for _ in range(500):
        v.step(0.01, Setpoint(velocity_ned_mps=np.array([0.0, 0.0, 0.5])), armed=True)
    assert v.landed and v.altitude_m == 0.0
