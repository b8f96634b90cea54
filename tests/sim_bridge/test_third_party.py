"""Third-party MAVLink peers against the bridge: MAVSDK (in-process C++ library) and MAVProxy."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
import time

import pytest
from conftest import Client, free_port, tcp_url, wait_sim

from sim_bridge.mav import mavlink


def test_mavsdk_reads_position_attitude_mode_armed(make_bridge):
    mavsdk = pytest.importorskip("mavsdk", reason="test extra: pip install mavsdk (4.x)")
    from mavsdk.plugins.telemetry import Telemetry

    bridge = make_bridge(speedup=5.0)
    url = tcp_url(bridge).replace("tcp:", "tcpout://")
    sdk = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(
        mavsdk.ComponentType.GROUND_STATION))
    try:
        assert sdk.add_any_connection(url) == mavsdk.ConnectionResult.SUCCESS
        system = sdk.first_autopilot(10.0)
        assert system is not None, "MAVSDK found no autopilot"
        tel = Telemetry(system)
        # On ArduPilot, as on this bridge's ArduPilot flavour, nothing streams until asked.
        tel.set_rate_position(4.0)
        tel.set_rate_attitude_euler(10.0)
        pos = mode = None
        for _ in range(100):
            pos, mode = tel.position(), tel.flight_mode()
            if pos is not None and abs(pos.latitude_deg) > 1 and mode.name != "UNKNOWN":
                break
            time.sleep(0.05)
        home = bridge.config.autopilot.home
        assert abs(pos.latitude_deg - home.lat_deg) < 1e-5
        assert abs(pos.longitude_deg - home.lon_deg) < 1e-5
        assert mode.name == "STABILIZED", mode  # MAVSDK's name for Copter STABILIZE
        att = tel.attitude_euler()
        assert att is not None and math.isfinite(att.yaw_deg)
        assert tel.armed() is False
        c = Client(tcp_url(bridge))
        try:
            wait_sim(bridge, 1.5)
            assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
        finally:
            c.close()
        for _ in range(100):
            if tel.armed():
                break
            time.sleep(0.05)
        assert tel.armed() is True
    finally:
        sdk.destroy()


def test_mavproxy_routes_between_bridge_and_client(make_bridge):
    exe = shutil.which("mavproxy.py") or str(__import__("pathlib").Path(sys.executable).parent /
                                              "mavproxy.py")
    if not __import__("os").path.exists(exe):
        pytest.skip("test extra: pip install --no-deps MAVProxy fastcrc lxml pyserial")
    bridge = make_bridge(speedup=5.0)
    out_port = free_port(__import__("socket").SOCK_DGRAM)
    proc = subprocess.Popen(
        [sys.executable, exe, "--master", tcp_url(bridge), "--out", f"udp:127.0.0.1:{out_port}",
         "--daemon", "--non-interactive", "--default-modules", "", "--state-basedir", "/tmp"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    c = None
    try:
        c = Client(f"udpin:127.0.0.1:{out_port}")
        hb = c.wait("HEARTBEAT", lambda m: m.get_srcSystem() == 1 and m.get_srcComponent() == 1,
                    20.0)
        assert hb is not None, "no heartbeat through MAVProxy"
        c.conn.target_system, c.conn.target_component = 1, 1
        ack = None
        for _ in range(10):  # MAVProxy learns our address from our first packet
            ack = c.command(mavlink.MAV_CMD_REQUEST_MESSAGE,
                            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, timeout_s=1.0)
            if ack is not None:
                break
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
        # The ArduPilot link is silent until asked: MAVProxy asks (REQUEST_DATA_STREAM, all
        # streams at its 4 Hz) once it knows the vehicle, and then every 15 s.
        gpi = c.wait("GLOBAL_POSITION_INT", timeout_s=20.0)
        assert gpi is not None
        rate = bridge.telemetry[0].interval_s("GLOBAL_POSITION_INT")
        assert rate == pytest.approx(0.25)
    finally:
        if c is not None:
            c.close()
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
