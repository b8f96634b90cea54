"""A short real flight over loopback: the simulated bridge (in-process thread) and the Service
(in-process, its own threads), every wait bounded in wall time."""

from __future__ import annotations

import os
import socket
import threading
import time
from dataclasses import replace

os.environ["MAVLINK20"] = "1"

from onboard.config import Config, build  # noqa: E402
from onboard.service import Service  # noqa: E402
from sim_bridge.autopilot import AutopilotConfig  # noqa: E402
from sim_bridge.bridge import Bridge, BridgeConfig, EmitterConfig, FieldConfig  # noqa: E402
from sim_bridge.bridge import RadioConfig as BridgeRadio  # noqa: E402
from sim_bridge.clock import ClockConfig  # noqa: E402

ORIGIN = Config().field.origin
EMITTER_NE = (120.0, 70.0)


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tcp_url(bridge: Bridge) -> str:
    for kind, addr in bridge.hub.addresses():
        if kind == "tcp_listen":
            return f"tcp:{addr[0]}:{addr[1]}"
    raise AssertionError("bridge has no TCP listener")


def make_bridge(radio_port: int | None, speedup: float = 10.0, modality: str = "bearing",
                start: bool = True, **overrides) -> Bridge:
    """Home at (40, 40) m in the field; emitter at ``EMITTER_NE``."""
    from onboard.sensors import BearingSensor, FovSensor

    home_lat, home_lon, _ = ORIGIN.ned_to_geodetic(40.0, 40.0)
    from onboard.geometry import GeoOrigin

    cfg = BridgeConfig(
        autopilot=AutopilotConfig(home=GeoOrigin(float(home_lat), float(home_lon), ORIGIN.alt_m),
                                  ahrs_ready_s=0.5, gps_fix_s=1.0),
        clock=ClockConfig(speedup=speedup),
        listen=("tcp:127.0.0.1:0",),
        connect=(),
        search_field=FieldConfig(ORIGIN.lat_deg, ORIGIN.lon_deg, 200.0),
        emitter=EmitterConfig(field_ne_m=EMITTER_NE),
        radio=BridgeRadio(sensor=BearingSensor() if modality == "bearing" else FovSensor(),
                          udp_target=("127.0.0.1", radio_port or 9), rate_hz=2.0,
                          output="udp" if radio_port else "mavlink"),
        seed=4321,
    )
    b = Bridge(replace(cfg, **overrides))
    return b.start() if start else b


def service_config(bridge: Bridge, radio_port: int | None, log_dir, mission: str = "flight",
                   modality: str = "bearing", **sections) -> Config:
    data = {
        "sensor": {"modality": modality},
        "maps": {"provider": "exact"},
        "mavlink": {"connection": tcp_url(bridge)},
        "radio": {"udp_listen": f"127.0.0.1:{radio_port}" if radio_port else ""},
        "autonomy": {"set_mode": True, "arm": True, "takeoff": True},
        "logging": {"log_dir": str(log_dir)},
        "mission_id": mission,
    }
    for k, v in sections.items():
        data[k] = {**data.get(k, {}), **v} if isinstance(v, dict) else v
    return build(Config, data)


def start_flight(tmp_path, modality: str = "bearing", speedup: float = 10.0,
                 bridge_overrides: dict | None = None, **sections):
    """A bridge and a Service on it, the simulated clock started once the service is built
    (starting its planning worker takes seconds of wall time, a minute of flight at 20x);
    returns ``(bridge, service, radio_port)``."""
    radio = free_port()
    bridge = make_bridge(radio, speedup=speedup, modality=modality, start=False,
                         **(bridge_overrides or {}))  # fmt: skip
    service = Service(service_config(bridge, radio, tmp_path, modality=modality, **sections))
    bridge.start()
    return bridge, service, radio


class Running:
    """A Service in a thread; ``stop()`` returns its summary."""

    def __init__(self, service: Service):
        self.service = service
        self.summary: dict | None = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        try:
            self.summary = self.service.run()
        except BaseException as e:  # noqa: BLE001 - reported by stop()
            self.error = e

    def stop(self, timeout_s: float = 15.0) -> dict:
        self.service.stop()
        self.thread.join(timeout_s)
        assert not self.thread.is_alive(), "service did not stop"
        if self.error is not None:
            raise self.error
        return self.summary


def pilot_reselects_guided(url: str, signing_key: bytes | None = None) -> None:
    """A ground station on the vehicle's link switches to LOITER and back to GUIDED."""
    from pymavlink import mavutil

    gcs = mavutil.mavlink_connection(url, source_system=255, source_component=190,
                                     autoreconnect=False)  # fmt: skip
    if signing_key is not None:
        gcs.setup_signing(signing_key, sign_outgoing=True)
    try:
        assert gcs.wait_heartbeat(timeout=10)
        for mode in (5, 4):  # LOITER, GUIDED
            # As a ground station does: resend until the HEARTBEAT shows the mode (a command
            # may be lost on a lossy link, or answered late on a loaded machine); 15 tries.
            for _ in range(15):
                gcs.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0,
                                          mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                          mode, 0, 0, 0, 0, 0)  # fmt: skip
                if gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=2,
                                  condition=f"HEARTBEAT.custom_mode=={mode}") is not None:
                    break
            else:
                raise AssertionError(f"the vehicle never reported mode {mode}")
            time.sleep(0.5)  # the service hears each mode (HEARTBEAT at 4 Hz)
    finally:
        gcs.close()


def rss_kb() -> int:
    """This process's resident memory, kB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def wait_until(pred, timeout_s: float, step_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return pred()


def fly(bridge: Bridge, service: Service, search_sim_s: float, wall_limit_s: float = 40.0) -> dict:
    """Run until ``search_sim_s`` of simulated time after engagement; returns the summary."""
    run = Running(service)
    try:
        engaged = wait_until(lambda: service.pipeline.engagement.state.value == "engaged",
                             wall_limit_s)  # fmt: skip
        assert engaged, f"never engaged: {service.pipeline.engagement.state}"
        t0 = bridge.now_s
        assert wait_until(lambda: bridge.now_s >= t0 + search_sim_s, wall_limit_s)
    finally:
        summary = run.stop()
    return summary
