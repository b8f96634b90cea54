"""One search flown by the service against a real ArduCopter SITL (``python -m tests.sitl.flight``).

Run only inside a loopback-only network namespace (``unshare -n``): SITL listens on all
interfaces. The script refuses to start where any other interface exists.

Wiring, all on 127.0.0.1 and with the autopilot's stream parameters at their defaults (zero):

- SERIAL0 (tcp 5760): the pilot's ground station (this script): GUIDED, arm, take off; after the
  search, LOITER.
- SERIAL1 (tcp 5762): ``onboard run``, which must ask for its own telemetry.
- SERIAL2 (tcp 5763): ``sim-bridge radio``, the simulated payload, which asks for the pose and
  sends readings to the service over UDP.

``--end loiter`` (default) ends the search as a pilot would; ``--end kill`` kills the autopilot
instead (SIGKILL), to see what the service sends and says once its vehicle is gone.

The flight's figures are read back from the service's tlog and summary and written as JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

os.environ["MAVLINK20"] = "1"

import yaml  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from onboard.geometry import GeoOrigin  # noqa: E402
from onboard.mavlink.codec import mavlink  # noqa: E402

HOME = GeoOrigin(-35.363261, 149.165230, 584.0)
# The field's south-west corner 100 m south and west of home: home is its centre.
FIELD_ORIGIN = GeoOrigin(*(float(v) for v in HOME.ned_to_geodetic(-100.0, -100.0)[:2]), HOME.alt_m)
EMITTER_NE = (160.0, 70.0)  # field metres
ALTITUDE_M = 30.0
GUIDED, LOITER = 4, 5


def only_loopback() -> bool:
    return [name for _, name in socket.if_nameindex()] == ["lo"]


class Pilot:
    """The pilot's ground station on SERIAL0: modes, arming, take-off; vehicle time."""

    def __init__(self, url: str):
        self.conn = mavutil.mavlink_connection(url, source_system=255, source_component=190,
                                               autoreconnect=True)  # fmt: skip
        self.vehicle_ms = 0
        self.mode: int | None = None
        self.armed = False
        self.relative_alt_m = 0.0
        self.texts: list[tuple[int, str]] = []

    def pump(self, timeout_s: float = 0.1):
        msg = self.conn.recv_match(blocking=True, timeout=timeout_s)
        if msg is None:
            return None
        t = getattr(msg, "time_boot_ms", None)
        if isinstance(t, int):
            self.vehicle_ms = max(self.vehicle_ms, t)
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
            self.mode = msg.custom_mode
            self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        elif kind == "GLOBAL_POSITION_INT":
            self.relative_alt_m = msg.relative_alt / 1000.0
        elif kind == "STATUSTEXT":
            self.texts.append((self.vehicle_ms, f"[{msg.get_srcComponent()}] {msg.text}"))
        return msg

    def until(self, pred, wall_s: float, every_s: float = 0.0, action=None) -> bool:
        deadline = time.monotonic() + wall_s
        next_action = 0.0
        while time.monotonic() < deadline:
            if pred():
                return True
            if action is not None and time.monotonic() >= next_action:
                action()
                next_action = time.monotonic() + every_s
            self.pump()
        return pred()

    def command(self, cmd: int, *params) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(1, 1, cmd, 0, *p)

    def set_mode(self, mode: int) -> None:
        self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)

    def streams(self) -> None:
        # The ground station's own port; the service's port is left at its defaults.
        self.conn.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_ALL, 4, 1)


def analyse(tlog: Path, summary: dict) -> dict:
    """Figures from the service's own tlog (vehicle time from the autopilot's messages)."""
    conn = mavutil.mavlink_connection(str(tlog))
    latest_ms = 0
    asked: dict[str, float] = {}
    data_streams: list[int] = []
    received: dict[str, int] = {}
    targets: list[tuple[int, float]] = []  # (vehicle ms, local s)
    at_altitude_ms = loiter_ms = loiter_local = first_hb_local = None
    while (m := conn.recv_match()) is not None:
        kind = m.get_type()
        src = m.get_srcComponent()
        t = getattr(m, "time_boot_ms", None)
        if src == 1:
            received[kind] = received.get(kind, 0) + 1
            if isinstance(t, int):
                latest_ms = max(latest_ms, t)
            if kind == "HEARTBEAT" and first_hb_local is None:
                first_hb_local = m._timestamp
            if kind == "GLOBAL_POSITION_INT" and at_altitude_ms is None and (
                m.relative_alt >= 0.9 * ALTITUDE_M * 1000
            ):
                at_altitude_ms = t
            if kind == "HEARTBEAT" and targets and m.custom_mode == LOITER and loiter_ms is None:
                loiter_ms, loiter_local = latest_ms, m._timestamp
        elif src == 191:
            if kind == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                name = mavlink.mavlink_map[int(m.param1)].msgname
                asked[name] = round(1e6 / m.param2, 2) if m.param2 > 0 else 0.0
            elif kind == "REQUEST_DATA_STREAM":
                data_streams.append(m.req_stream_id)
            elif kind == "SET_POSITION_TARGET_GLOBAL_INT":
                targets.append((m.time_boot_ms, m._timestamp))
    out: dict = {"requested_hz": asked, "data_streams": sorted(set(data_streams)),
                 "received": received, "targets": len(targets)}  # fmt: skip
    if targets:
        engaged_ms = targets[0][0]
        during = [t for t, _ in targets if loiter_ms is None or t <= loiter_ms]
        gaps = [b - a for a, b in zip(during, during[1:], strict=False)]
        span_s = (during[-1] - during[0]) / 1000.0
        out.update({
            "engage_after_altitude_s": None if at_altitude_ms is None
            else (engaged_ms - at_altitude_ms) / 1000.0,
            "target_hz": (len(during) - 1) / span_s if span_s > 0 else None,
            "largest_gap_s": max(gaps) / 1000.0 if gaps else None,
        })  # fmt: skip
        if loiter_local is not None:
            after = [lt for _, lt in targets if lt > loiter_local]
            before = [lt for _, lt in targets if lt <= loiter_local]
            out["targets_after_loiter"] = len(after)
            # Local time from the LOITER heartbeat's arrival to the last target before it.
            out["stop_latency_ms"] = (
                1000.0 * (max(after) - loiter_local) if after else
                -1000.0 * (loiter_local - max(before))
            )  # fmt: skip
    n, e = summary["estimate_ned"]
    out["error_m"] = math.hypot(n - EMITTER_NE[0], e - EMITTER_NE[1])
    out["radius90_m"] = summary["radius90_m"]
    out["measurements"] = summary["measurements"]
    out["engagement_at_end"] = summary["engagement"]
    return out


def target_times(tlog: Path) -> list[float]:
    """Local times (s since the epoch) at which the service's targets were written."""
    conn = mavutil.mavlink_connection(str(tlog))
    out = []
    while (m := conn.recv_match(type="SET_POSITION_TARGET_GLOBAL_INT")) is not None:
        if m.get_srcComponent() == 191:
            out.append(m._timestamp)
    return out


def stop(proc: subprocess.Popen, sig=signal.SIGTERM, wait_s: float = 20.0) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(wait_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.sitl.flight")
    ap.add_argument("--sitl", required=True, help="the arducopter SITL binary")
    ap.add_argument("--defaults", required=True, help="copter.parm")
    ap.add_argument("--workdir", required=True)
    ap.add_argument("--modality", choices=("bearing", "fov"), default="bearing")
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--search-s", type=float, default=120.0, help="vehicle seconds engaged")
    ap.add_argument("--end", choices=("loiter", "kill"), default="loiter")
    ap.add_argument("--out", required=True, help="result JSON")
    a = ap.parse_args(argv)
    if not only_loopback():
        print("refusing to run: not in a loopback-only network namespace (unshare -n)",
              file=sys.stderr)  # fmt: skip
        return 2
    work = Path(a.workdir)
    work.mkdir(parents=True, exist_ok=True)
    procs: list[subprocess.Popen] = []
    result: dict = {"modality": a.modality, "speedup": a.speedup}
    py = sys.executable
    try:
        sitl = subprocess.Popen(
            [a.sitl, "--model", "+", "--speedup", f"{a.speedup:g}", "--defaults", a.defaults,
             "-I0", "--home", f"{HOME.lat_deg},{HOME.lon_deg},{HOME.alt_m:g},353", "-w",
             "--serial0", "tcp:0"],
            cwd=work, stdout=open(work / "sitl.out", "w"), stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # fmt: skip
        procs.append(sitl)
        time.sleep(2.0)
        pilot = Pilot("tcp:127.0.0.1:5760")
        if not pilot.until(lambda: pilot.mode is not None, 60):
            raise RuntimeError("no heartbeat from SITL")
        pilot.streams()
        radio_port = 14580
        config = {
            "mission_id": "sitl",
            "field": {"origin": {"lat_deg": FIELD_ORIGIN.lat_deg, "lon_deg": FIELD_ORIGIN.lon_deg,
                                 "alt_m": FIELD_ORIGIN.alt_m}},
            "sensor": {"modality": a.modality},
            "mavlink": {"connection": "tcp:127.0.0.1:5762"},
            "radio": {"udp_listen": f"127.0.0.1:{radio_port}"},
            "safety": {"altitude_m": ALTITUDE_M},
            "logging": {"log_dir": str(work / "logs")},
        }  # fmt: skip
        (work / "onboard.yaml").write_text(yaml.safe_dump(config))
        service = subprocess.Popen(
            [py, "-m", "onboard.cli", "run", "--config", str(work / "onboard.yaml")],
            stdout=open(work / "service.out", "w"), stderr=subprocess.STDOUT,
        )  # fmt: skip
        procs.append(service)
        radio = subprocess.Popen(
            [py, "-m", "sim_bridge.cli", "radio", "--mavlink", "tcp:127.0.0.1:5763",
             "--radio", a.modality, "--field-origin",
             f"{FIELD_ORIGIN.lat_deg:.7f},{FIELD_ORIGIN.lon_deg:.7f}",
             "--emitter-ned", f"{EMITTER_NE[0]},{EMITTER_NE[1]}",
             "--radio-udp", f"127.0.0.1:{radio_port}", "--seed", "1"],
            stdout=open(work / "radio.out", "w"), stderr=subprocess.STDOUT,
        )  # fmt: skip
        procs.append(radio)
        # GUIDED right before arming (the simulated RC selects STABILIZE after boot); arming
        # is refused until the EKF has its origin, about 40 s of vehicle time.
        def arm():
            pilot.set_mode(GUIDED)
            pilot.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)

        if not pilot.until(lambda: pilot.armed and pilot.mode == GUIDED, 180 / a.speedup + 60,
                           every_s=2.0 / a.speedup, action=arm):  # fmt: skip
            raise RuntimeError("could not arm in GUIDED")
        pilot.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, ALTITUDE_M)
        if not pilot.until(lambda: pilot.relative_alt_m >= 0.9 * ALTITUDE_M, 60 / a.speedup + 30):
            raise RuntimeError("did not reach altitude")
        if not pilot.until(lambda: any("search engaged" in x for _, x in pilot.texts),
                           30 / a.speedup + 20):  # fmt: skip
            raise RuntimeError("the service did not engage")
        engaged = next(t for t, text in pilot.texts if "search engaged" in text)
        pilot.until(lambda: pilot.vehicle_ms >= engaged + a.search_s * 1000,
                    a.search_s / a.speedup + 60)
        if a.end == "loiter":
            pilot.set_mode(LOITER)
            pilot.until(lambda: pilot.mode == LOITER, 10)
            t_loiter = pilot.vehicle_ms
            pilot.until(lambda: pilot.vehicle_ms >= t_loiter + 5000, 5 / a.speedup + 10)
        else:
            killed_s = time.time()
            os.killpg(sitl.pid, signal.SIGKILL)
            time.sleep(20.0)
        stop(service)
        summary = json.loads((work / "logs" / "sitl" / "summary.json").read_text())
        result.update(analyse(Path(summary["tlog"]), summary))
        result["targets_expired"] = summary["targets_expired"]
        if a.end == "kill":
            late = [t for t in target_times(Path(summary["tlog"])) if t > killed_s]
            result["targets_after_kill"] = len(late)
            result["last_target_after_kill_s"] = max(late) - killed_s if late else None
            log_text = (work / "service.out").read_text()
            result["said_heartbeat_lost"] = "autopilot heartbeat lost" in log_text
        result["gcs_texts"] = [x for _, x in pilot.texts if x.startswith("[191]")][:40]
        result["ok"] = True
    except Exception as e:  # noqa: BLE001 - reported in the result
        result["ok"] = False
        result["error"] = f"{type(e).__name__}: {e}"
    finally:
        for p in reversed(procs):
            stop(p, wait_s=10)
        if procs:
            try:
                os.killpg(procs[0].pid, signal.SIGKILL)  # SITL and anything it started
            except ProcessLookupError:
                pass
        Path(a.out).write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    return 0 if result.get("ok") else 1


if __name__ == "__main__":
    sys.exit(main())
