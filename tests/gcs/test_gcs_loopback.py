"""Ground stations against a running service over real loopback sockets: the simulated
autopilot routes between them as ArduPilot does. A pymavlink client lists, reads and sets
parameters and sends every command; MAVProxy's ``param show`` and ``param set`` reach the
service's component; MAVSDK's Param plugin, pointed at that component, does the same. A
parameter set from the ground survives a restart."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402

from onboard.pipeline.params import PARAMS  # noqa: E402
from onboard.service import Service  # noqa: E402
from tests.replay.flight import Running, make_bridge, service_config, tcp_url  # noqa: E402

US = 191


@pytest.fixture
def running(tmp_path):
    """A bridge and a service on it (not flying: on the ground, disarmed)."""
    bridge = make_bridge(None, speedup=2.0, start=False)
    config = service_config(bridge, None, tmp_path, mission="gcs", web={"listen": ""})
    service = Service(config)
    bridge.start()
    run = Running(service)
    yield bridge, service, config
    run.stop()
    bridge.stop()


def station(bridge):
    gcs = mavutil.mavlink_connection(tcp_url(bridge), source_system=255, source_component=190,
                                     autoreconnect=False)  # fmt: skip
    assert gcs.wait_heartbeat(timeout=10)
    return gcs


def recv(gcs, kind: str, timeout_s: float = 5.0, **match):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = gcs.recv_match(type=kind, blocking=True, timeout=0.2)
        if m is not None and m.get_srcComponent() == US and all(
                getattr(m, k) == v for k, v in match.items()):
            return m
    return None


def test_a_pymavlink_station_reads_sets_and_commands(running, tmp_path):
    bridge, service, config = running
    gcs = station(bridge)
    try:
        gcs.mav.param_request_list_send(1, 0)  # every component, as QGroundControl asks
        got = {}
        deadline = time.monotonic() + 10
        while len(got) < len(PARAMS) and time.monotonic() < deadline:
            m = recv(gcs, "PARAM_VALUE", 1.0)
            if m is not None:
                got[m.param_id] = (m.param_value, m.param_index, m.param_count)
        assert set(got) == {p.name for p in PARAMS}
        assert {c for _, _, c in got.values()} == {len(PARAMS)}
        gcs.mav.param_set_send(1, US, b"RDF_TEXT_S", 4.0, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        m = recv(gcs, "PARAM_VALUE", param_id="RDF_TEXT_S")
        assert m is not None and m.param_value == 4.0
        assert service.pipeline.config.rates.statustext_period_s == 4.0
        gcs.mav.param_set_send(1, US, b"RDF_ALT_M", 900.0, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        assert recv(gcs, "PARAM_VALUE", param_id="RDF_ALT_M").param_value == 30.0  # refused
        for cmd, p1, result in ((31011, 0, 0), (31010, 0, 0), (31012, 1, 0), (31013, 433920, 0),
                                (31013, -1, 2), (mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0, 3)):
            gcs.mav.command_long_send(1, US, cmd, 0, p1, 0, 0, 0, 0, 0, 0)
            ack = recv(gcs, "COMMAND_ACK", command=cmd)
            assert ack is not None and ack.result == result, (cmd, ack)
        assert service.pipeline.ingest.selected == 433920
    finally:
        gcs.close()
    saved = (tmp_path / "gcs" / "params.yaml").read_text()
    assert "statustext_period_s: 4.0" in saved and "channel: 433920" in saved


def test_parameters_set_from_the_ground_survive_a_restart(tmp_path):
    bridge = make_bridge(None, speedup=2.0)
    try:
        config = service_config(bridge, None, tmp_path, mission="again", web={"listen": ""})
        (tmp_path / "again").mkdir()
        (tmp_path / "again" / "params.yaml").write_text(
            "rates.statustext_period_s: 6.0\nsensor.bearing.sigma_deg: 12.5\n")
        service = Service(config)
        try:
            assert service.config.rates.statustext_period_s == 6.0
            assert service.pipeline.params.values["RDF_BRG_SIGMA"] == 12.5
            assert service.pipeline.config.sensor.bearing.sigma_deg == 12.5
        finally:
            service._planning.shutdown(wait=False, cancel_futures=True)
            service.link.stop()
    finally:
        bridge.stop()


MAVPROXY = Path(sys.executable).parent / "mavproxy.py"


@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy not installed (test extra)")
def test_mavproxy_param_show_and_set(running, tmp_path):
    bridge, service, _ = running
    proc = subprocess.Popen(
        [sys.executable, str(MAVPROXY), "--master", tcp_url(bridge), "--target-system", "1",
         "--target-component", str(US), "--default-modules", "param", "--nowait",
         "--state-basedir", str(tmp_path / "mavproxy")],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def say(command: str, until: str, timeout_s: float = 15.0) -> bool:
        """Type a command; wait (bounded) for the service's state to show its effect."""
        proc.stdin.write(command + "\n")
        proc.stdin.flush()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if until == "set" and service.pipeline.config.rates.statustext_period_s == 7.0:
                return True
            if until == "fetched" and (tmp_path / "mavproxy" / f"mav_1_{US}.parm").exists():
                return True
            time.sleep(0.1)
        return False

    try:
        time.sleep(2.0)  # MAVProxy connects and hears the heartbeats
        assert say("param fetch", "fetched")
        assert say("param set RDF_TEXT_S 7", "set")
        proc.stdin.write("param show RDF_*\n")
        proc.stdin.flush()
        time.sleep(1.0)
    finally:
        try:
            out, _ = proc.communicate(input="", timeout=15)  # end of input: MAVProxy quits
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        lines = out.splitlines()
    shown = {}
    for line in lines:  # "RDF_TEXT_S       7.0", some behind MAVProxy's "MAV> " prompt
        m = re.search(r"\b(RDF_\w+)\s+(-?[0-9.]+)\s*$", line)
        if m:
            shown[m.group(1)] = float(m.group(2))
    assert shown.get("RDF_TEXT_S") == 7.0, out[-2000:]
    assert {p.name for p in PARAMS} <= set(shown), sorted(shown)


try:
    from mavsdk.plugins.param import ParamError
except ImportError:  # no MAVSDK: the test skips itself
    ParamError = ImportError


@pytest.mark.xfail(strict=True, raises=ParamError, reason=(
    "mavsdk 4.1 (the native binding) hears component 191 (System.component_ids) but its "
    "Param.select_component answers UNKNOWN for it whatever the protocol version: no MAVSDK "
    "client reaches a non-autopilot component's parameters yet"))
def test_mavsdk_param_plugin_reaches_the_service(running):
    mavsdk = pytest.importorskip("mavsdk", reason="test extra: pip install mavsdk (4.x)")
    from mavsdk.plugins.param import Param, ProtocolVersion

    bridge, service, _ = running
    sdk = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(
        mavsdk.ComponentType.GROUND_STATION))
    try:
        url = tcp_url(bridge).replace("tcp:", "tcpout://")
        assert sdk.add_any_connection(url) == mavsdk.ConnectionResult.SUCCESS
        system = sdk.first_autopilot(10.0)
        assert system is not None
        deadline = time.monotonic() + 10
        while US not in system.component_ids() and time.monotonic() < deadline:
            time.sleep(0.2)  # the service's heartbeat, at 1 Hz
        assert US in system.component_ids()
        param = Param(system)
        param.select_component(US, ProtocolVersion.V1)
        every = param.get_all_params()
        names = {p.name for p in every.float_params}
        assert {p.name for p in PARAMS} <= names, sorted(names)
        assert param.set_param_float("RDF_TEXT_S", 9.0).name == "SUCCESS"
        assert service.pipeline.config.rates.statustext_period_s == 9.0
    finally:
        sdk.destroy()
