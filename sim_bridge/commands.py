"""MAVLink command surface of the simulated autopilot: messages in, ACKs and replies out.

Every COMMAND_LONG / COMMAND_INT addressed to the autopilot gets exactly one COMMAND_ACK on
the link it came from. Refusals use the result codes each firmware uses: ArduPilot answers
MAV_RESULT_FAILED for a failed pre-arm or mode change, PX4 MAV_RESULT_DENIED /
MAV_RESULT_TEMPORARILY_REJECTED; both answer MAV_RESULT_UNSUPPORTED for unknown commands.
SET_MODE (a message, not a command) is acknowledged as ArduPilot does, with
``command = MAVLINK_MSG_ID_SET_MODE``. Stream rates (SET_MESSAGE_INTERVAL,
REQUEST_DATA_STREAM) belong to the link the request came on, as they do in ArduPilot and PX4:
``handle`` is given that link's scheduler.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from sim_bridge.autopilot import DATA_STREAMS, Autopilot
from sim_bridge.mav import mavlink
from sim_bridge.telemetry import TelemetryScheduler

Reply = Callable[[object], None]


def _name_of(msg_id: int) -> str | None:
    cls = mavlink.mavlink_map.get(int(msg_id))
    return None if cls is None else cls.msgname


class CommandHandler:
    """Dispatches received messages to the autopilot and the telemetry scheduler."""

    def __init__(self, autopilot: Autopilot, mav: mavlink.MAVLink):
        self.ap = autopilot
        self.telemetry: TelemetryScheduler | None = None  # the current message's link's
        self._mav = mav
        self.acks_sent = 0

    # -- addressing -----------------------------------------------------------------------------

    def _for_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.ap.config.system_id) and tc in (0, self.ap.config.component_id)

    def _ack(self, reply: Reply, msg, command: int, result: int) -> None:
        self.acks_sent += 1
        reply(self._mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                           msg.get_srcComponent()))

    def _refused(self, px4_code: int = mavlink.MAV_RESULT_DENIED) -> int:
        return px4_code if self.ap.flavour.name == "px4" else mavlink.MAV_RESULT_FAILED

    # -- entry point ----------------------------------------------------------------------------

    def handle(self, msg, reply: Reply, telemetry: TelemetryScheduler) -> None:
        """React to one received message; ``reply`` sends to the link it came from, whose
        stream rates are ``telemetry``."""
        self.telemetry = telemetry
        kind = msg.get_type()
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            if not self._for_us(msg):
                return
            p = [msg.param1, msg.param2, msg.param3, msg.param4]
            if kind == "COMMAND_LONG":
                p += [msg.param5, msg.param6, msg.param7]
            else:
                p += [msg.x, msg.y, msg.z]
            result = self._command(msg.command, p, reply, msg)
            self._ack(reply, msg, msg.command, result)
        elif kind == "SET_MODE":
            if msg.target_system != self.ap.config.system_id:
                return
            result = self._set_mode(msg.base_mode, msg.custom_mode, "GCS")
            self._ack(reply, msg, mavlink.MAVLINK_MSG_ID_SET_MODE, result)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_us(msg):
                self.ap.position_target(
                    msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z),
                    (msg.vx, msg.vy, msg.vz), msg.yaw, msg.yaw_rate, geodetic=False)
        elif kind == "SET_POSITION_TARGET_GLOBAL_INT":
            if self._for_us(msg):
                self.ap.position_target(
                    msg.coordinate_frame, msg.type_mask,
                    (msg.lat_int * 1e-7, msg.lon_int * 1e-7, msg.alt),
                    (msg.vx, msg.vy, msg.vz), msg.yaw, msg.yaw_rate, geodetic=True)
        elif kind == "REQUEST_DATA_STREAM":
            if self._for_us(msg):
                self._data_stream(msg.req_stream_id, msg.req_message_rate, msg.start_stop)
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:
                # tc1: the boot time in ns, as ArduPilot's micros64() * 1000.
                reply(self._mav.timesync_encode(
                    int(round((self.ap.t_s - self.ap.boot_s) * 1e9)), msg.ts1))
        elif kind in ("MISSION_REQUEST_LIST",):
            if self._for_us(msg):
                reply(self._mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                                     0, getattr(msg, "mission_type", 0)))

    # -- commands -------------------------------------------------------------------------------

    def _command(self, cmd: int, p: list, reply: Reply, msg) -> int:
        ap = self.ap
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            force = int(round(p[1])) == 21196
            if p[0] >= 0.5:
                return mavlink.MAV_RESULT_ACCEPTED if ap.arm(force) is None else self._refused()
            return mavlink.MAV_RESULT_ACCEPTED if ap.disarm(force) is None else self._refused()
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            custom = ap.flavour.custom_mode_from_command(p[1], p[2])
            return self._set_mode(int(p[0]), custom, "GCS")
        if cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            reason = ap.takeoff(float(p[6]))
            if reason is not None:
                ap.status_text(f"Takeoff refused: {reason}", mavlink.MAV_SEVERITY_WARNING)
                return self._refused(mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd in (mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH):
            name = ap.flavour.land_mode if cmd == mavlink.MAV_CMD_NAV_LAND else ap.flavour.rtl_mode
            if not ap.armed:
                return self._refused()
            reason = ap.request_mode(ap.flavour.mode(name), "GCS")
            return mavlink.MAV_RESULT_ACCEPTED if reason is None else self._refused()
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = _name_of(p[0])
            if name is None or not ap.supported(name) or name == "AUTOPILOT_VERSION":
                return mavlink.MAV_RESULT_FAILED
            us = p[1]
            if us == 0:
                interval = None
            elif us < 0:
                interval = math.inf
            else:
                interval = us * 1e-6
            self.telemetry.set_interval(name, interval, ap.t_s)
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            name = _name_of(p[0])
            if name is None or not ap.supported(name):
                return mavlink.MAV_RESULT_FAILED
            iv = self.telemetry.interval_s(name)
            us = -1 if not math.isfinite(iv) else int(round(iv * 1e6))
            reply(self._mav.message_interval_encode(int(p[0]), us))
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_GET_HOME_POSITION,
                   mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            if cmd == mavlink.MAV_CMD_GET_HOME_POSITION:
                name = "HOME_POSITION"
            elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
                name = "AUTOPILOT_VERSION"
            else:
                name = _name_of(p[0])
            if name is None or not ap.supported(name):
                return mavlink.MAV_RESULT_FAILED
            out = ap.build(name)
            if out is None:
                return mavlink.MAV_RESULT_FAILED
            reply(out)
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _set_mode(self, base_mode: int, custom_mode: int, source: str) -> int:
        ap = self.ap
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED
        mode = ap.flavour.by_custom_mode(custom_mode)
        if mode is None:
            ap.status_text(f"Unknown mode {custom_mode}", mavlink.MAV_SEVERITY_WARNING)
            return mavlink.MAV_RESULT_UNSUPPORTED if ap.flavour.name == "px4" else (
                mavlink.MAV_RESULT_FAILED)
        if mode is ap.mode:
            return mavlink.MAV_RESULT_ACCEPTED
        reason = ap.request_mode(mode, source)
        if reason is None:
            return mavlink.MAV_RESULT_ACCEPTED
        return self._refused(mavlink.MAV_RESULT_TEMPORARILY_REJECTED)

    def _data_stream(self, stream_id: int, rate_hz: int, start: int) -> None:
        groups = DATA_STREAMS if stream_id == mavlink.MAV_DATA_STREAM_ALL else {
            stream_id: DATA_STREAMS.get(stream_id, ())}
        for names in groups.values():
            for name in names:
                if not self.ap.supported(name):
                    continue
                iv = 1.0 / rate_hz if start and rate_hz > 0 else math.inf
                self.telemetry.set_interval(name, iv, self.ap.t_s)
