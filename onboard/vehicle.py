"""What the service knows of the vehicle: mode, armed state, pose history, health, clock.

Everything is in vehicle time (the autopilot's ``time_boot_ms``), so that a reading's own
timestamp can be matched to the pose at that instant, and staleness is judged on the
vehicle's clock whatever the simulator's speed-up.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from onboard.geometry import GeoOrigin, wrap_deg
from onboard.mavlink import codec
from onboard.mavlink.codec import mavlink
from onboard.sensors import Pose


class PoseRejected(ValueError):
    """A reading's timestamp has no usable pose; ``reason`` is a stable counter label."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


class TimeSeries:
    """Bounded, time-ordered samples ``(t_ms, values...)`` with linear interpolation."""

    def __init__(self, maxlen: int):
        self._t: deque[int] = deque(maxlen=maxlen)
        self._v: deque[tuple[float, ...]] = deque(maxlen=maxlen)

    def __len__(self) -> int:
        return len(self._t)

    def add(self, t_ms: int, values: tuple[float, ...]) -> bool:
        """Append; samples that go back in time are refused (a reordered or replayed packet)."""
        if self._t and t_ms <= self._t[-1]:
            return False
        self._t.append(t_ms)
        self._v.append(values)
        return True

    @property
    def first_ms(self) -> int | None:
        return self._t[0] if self._t else None

    @property
    def last_ms(self) -> int | None:
        return self._t[-1] if self._t else None

    def last(self) -> tuple[float, ...] | None:
        return self._v[-1] if self._v else None

    def clear(self) -> None:
        self._t.clear()
        self._v.clear()

    def bracket(self, t_ms: int):
        """The samples either side of ``t_ms`` and the interpolation weight of the later one."""
        i = bisect.bisect_left(self._t, t_ms)
        if i < len(self._t) and self._t[i] == t_ms:
            return self._v[i], self._v[i], 0.0, 0
        if i == 0 or i == len(self._t):
            raise IndexError(t_ms)
        t0, t1 = self._t[i - 1], self._t[i]
        return self._v[i - 1], self._v[i], (t_ms - t0) / (t1 - t0), t1 - t0


@dataclass
class VehicleStatus:
    """The latest of each piece of autopilot state."""

    heartbeat: codec.Heartbeat | None = None
    heartbeat_ms: int | None = None  # vehicle time when last heard
    landed_state: int | None = None
    relative_alt_m: float | None = None
    estimator_ok: bool | None = None  # EKF_STATUS_REPORT (ArduPilot) or ESTIMATOR_STATUS (PX4)
    estimator_ms: int | None = None  # vehicle time when last heard
    gps_fix: int | None = None
    gps_ms: int | None = None
    h_acc_m: float | None = None  # GPS_RAW_INT's horizontal accuracy at the last 3-D fix
    home: tuple[float, float, float] | None = None


class VehicleClock:
    """Vehicle time from local time: the latest ``time_boot_ms`` plus the elapsed local time
    scaled by the measured rate (1 for a real autopilot; the speed-up for a simulator).

    A sample far from where the clock says the vehicle's time is now (more than
    ``JUMP_TOLERANCE_MS``, plus half a local second at the measured rate) is a jump. One such
    sample alone is an outlier and is not adopted; a second, newer one that agrees with it (an
    autopilot that rebooted, or whose clock really moved) moves the clock there: a reset.
    """

    JUMP_TOLERANCE_MS = 3000
    # A gap between two runs of the service's loop longer than this is a pause of this computer
    # (a stalled SD card, a frozen virtual machine): nothing was read, whatever the link did.
    LOOP_PAUSE_S = 0.25

    def __init__(self):
        self._anchor: tuple[float, int] | None = None
        self._last_tick_s: float | None = None
        self._pause: tuple[float, float] | None = None  # the loop's latest pause, local s
        self._first: tuple[float, int] | None = None
        self._candidate: tuple[float, int] | None = None
        self.rate = 1.0
        self._rate_known = False  # jumps are judged only once the rate has been measured
        self.outliers = 0
        self.resets = 0

    def _tolerance_ms(self) -> float:
        return self.JUMP_TOLERANCE_MS + 500.0 * self.rate

    def observe(self, local_s: float, boot_ms: int) -> str:
        """Take one ``time_boot_ms``: ``"ok"``, ``"outlier"`` (ignore that message) or
        ``"reset"`` (the clock moved: everything timed in the old one is void)."""
        if self._anchor is not None and self._rate_known:
            jump = abs(boot_ms - self.now_ms(local_s)) > self._tolerance_ms()
            if jump and not self._confirms(local_s, boot_ms):
                self._candidate = (local_s, boot_ms)
                self.outliers += 1
                return "outlier"
            self._candidate = None
            if jump:
                self._anchor = self._first = (local_s, boot_ms)
                self.resets += 1
                return "reset"
        if self._first is None:
            self._first = (local_s, boot_ms)
        elif local_s - self._first[0] > 0.5:
            rate = (boot_ms - self._first[1]) / 1000.0 / (local_s - self._first[0])
            self.rate = float(min(max(rate, 0.05), 200.0))
            self._rate_known = True
        if self._anchor is None or boot_ms >= self._anchor[1]:
            self._anchor = (local_s, boot_ms)
        return "ok"

    def _confirms(self, local_s: float, boot_ms: int) -> bool:
        """A newer sample where the last jumped one said the clock would be by now."""
        if self._candidate is None:
            return False
        c_local, c_ms = self._candidate
        expected = c_ms + max(local_s - c_local, 0.0) * self.rate * 1000.0
        return boot_ms > c_ms and abs(boot_ms - expected) <= self._tolerance_ms()

    @property
    def latest_ms(self) -> int | None:
        """The newest vehicle time seen in any message."""
        return None if self._anchor is None else self._anchor[1]

    def note_tick(self, local_s: float) -> float:
        """The service's loop runs at ``local_s``; returns the pause before it (0 if none)."""
        last, self._last_tick_s = self._last_tick_s, local_s
        if last is None or local_s - last <= self.LOOP_PAUSE_S:
            return 0.0
        self._pause = (last, local_s)
        return local_s - last

    def silence_s(self, local_s: float) -> float:
        """Local seconds the service has listened since the newest timed message arrived.

        The loop's latest pause is not counted: after the computer stalls, the first run of the
        loop comes before its link thread has read what queued meanwhile, and that silence is
        this computer's, not the link's. A dead link is still judged dead once the loop has
        listened to nothing for the stale time, one pause later at most.
        """
        if self._anchor is None:
            return math.inf
        heard = self._anchor[0]
        silence = max(local_s - heard, 0.0)
        if self._pause is not None:
            start, end = self._pause
            silence -= max(min(end, local_s) - max(start, heard), 0.0)
        return silence

    def now_ms(self, local_s: float) -> int | None:
        if self._anchor is None:
            return None
        t0, b0 = self._anchor
        return int(b0 + max(local_s - t0, 0.0) * self.rate * 1000.0)

    def boot_ms_at(self, local_s: float) -> float | None:
        """Vehicle time at local time ``local_s``, before or after the newest message."""
        if self._anchor is None:
            return None
        t0, b0 = self._anchor
        return b0 + (local_s - t0) * self.rate * 1000.0


class VehicleTracker:
    """Consumes the autopilot's messages; answers "where was the vehicle at time t"."""

    def __init__(
        self,
        origin: GeoOrigin,
        history_s: float = 30.0,
        max_gap_ms: int = 1500,
        max_age_ms: int = 5000,
        future_ms: int = 1000,
        system_id: int | None = None,
        max_speed_mps: float = 50.0,
    ):
        self.origin = origin
        self.max_speed_mps = max_speed_mps
        self._jump: tuple[int, tuple] | None = None  # an implausible position, held
        self.position_jumps = 0  # new tracks started after a confirmed jump
        # GLOBAL_POSITION_INT and ATTITUDE arrive at up to ~50 Hz; keep history_s of them.
        self.positions = TimeSeries(maxlen=int(history_s * 50))
        self.yaws = TimeSeries(maxlen=int(history_s * 50))
        self.status = VehicleStatus()
        self.clock = VehicleClock()
        self.max_gap_ms = max_gap_ms
        self.max_age_ms = max_age_ms
        self.future_ms = future_ms
        # The vehicle's system id: pinned from the configuration, or (None) the first autopilot
        # whose heartbeat is heard.
        self.system_id: int | None = system_id
        self.foreign = 0  # messages from other systems' autopilots, ignored

    # -- ingest ----------------------------------------------------------------------------

    def is_autopilot(self, msg) -> bool:
        """Messages from the vehicle's autopilot (component 1 of its system) only; another
        system's autopilot is counted in ``foreign`` and ignored."""
        if msg.get_srcComponent() != mavlink.MAV_COMP_ID_AUTOPILOT1:
            return False
        if self.system_id is None:
            if msg.get_type() == "HEARTBEAT" and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
                self.system_id = msg.get_srcSystem()
                return True
            return False
        if msg.get_srcSystem() != self.system_id:
            self.foreign += 1
            return False
        return True

    def handle(self, msg, local_s: float) -> str | None:
        """Update from one autopilot message; returns the message type it understood."""
        kind = msg.get_type()
        t = getattr(msg, "time_boot_ms", None)
        if isinstance(t, int):
            verdict = self.clock.observe(local_s, t)
            if verdict == "outlier":
                return "clock_outlier"
            if verdict == "reset":
                self._forget_timed()
        if kind == "HEARTBEAT":
            # HEARTBEAT has no timestamp of its own: it is as new as the newest vehicle time.
            self.status.heartbeat = codec.decode_heartbeat(msg)
            self.status.heartbeat_ms = self.clock.latest_ms
        elif kind == "GLOBAL_POSITION_INT":
            p = codec.decode_global_position(msg)
            if not (abs(p.lat_deg) <= 90.0 and abs(p.lon_deg) <= 180.0):
                return "bad_position"
            north, east, _ = self.origin.geodetic_to_ned(p.lat_deg, p.lon_deg)
            sample = (p.time_boot_ms, (float(north), float(east), p.relative_alt_m))
            verdict = self._plausible(*sample)
            if verdict != "GLOBAL_POSITION_INT":
                return verdict
            if self.positions.add(*sample):
                self.status.relative_alt_m = p.relative_alt_m
        elif kind == "ATTITUDE":
            a = codec.decode_attitude(msg)
            if not all(math.isfinite(v) for v in (a.roll_deg, a.pitch_deg, a.yaw_deg)):
                return "bad_attitude"
            self.yaws.add(a.time_boot_ms, (a.yaw_deg,))
        elif kind == "EXTENDED_SYS_STATE":
            self.status.landed_state = msg.landed_state
        elif kind in ("EKF_STATUS_REPORT", "ESTIMATOR_STATUS"):
            # Neither carries a boot time: each is as new as the newest vehicle time.
            self.status.estimator_ok = codec.estimator_healthy(kind, msg.flags)
            self.status.estimator_ms = self.clock.latest_ms
        elif kind == "GPS_RAW_INT":
            self.status.gps_fix = msg.fix_type
            self.status.gps_ms = self.clock.latest_ms
            if msg.fix_type >= mavlink.GPS_FIX_TYPE_3D_FIX:  # without a fix its accuracy is moot
                h_acc_mm = getattr(msg, "h_acc", 0) or 0  # a MAVLink 2 extension; 0: none given
                self.status.h_acc_m = h_acc_mm / 1000.0 if 0 < h_acc_mm <= 1_000_000 else None
        elif kind in ("HOME_POSITION", "GPS_GLOBAL_ORIGIN"):
            self.status.home = codec.decode_home(msg)
        else:
            return None
        return kind

    def _speed_mps(self, a: tuple[int, tuple], b: tuple[int, tuple]) -> float:
        dt_s = (b[0] - a[0]) / 1000.0
        d_m = math.hypot(b[1][0] - a[1][0], b[1][1] - a[1][1])
        return math.inf if dt_s <= 0 else d_m / dt_s

    def _plausible(self, t_ms: int, values: tuple) -> str:
        """A position reachable from the last one at ``max_speed_mps`` is believed. One that is
        not is held: the next one that agrees with it (the vehicle really is there: a GPS fix
        regained elsewhere) starts a new track, the history before it dropped; until then the
        positions stay stale."""
        last_t = self.positions.last_ms
        if last_t is None or t_ms <= last_t:
            return "GLOBAL_POSITION_INT"  # the first, or reordered (the history refuses it)
        if self._speed_mps((last_t, self.positions.last()), (t_ms, values)) <= self.max_speed_mps:
            self._jump = None
            return "GLOBAL_POSITION_INT"
        if self._jump is not None and t_ms > self._jump[0] and (
            self._speed_mps(self._jump, (t_ms, values)) <= self.max_speed_mps
        ):
            self.positions.clear()
            self.positions.add(*self._jump)
            self._jump = None
            self.position_jumps += 1
            return "GLOBAL_POSITION_INT"
        self._jump = (t_ms, values)
        return "implausible_position"

    def _forget_timed(self) -> None:
        """The vehicle's clock moved (a reboot): poses and report times of the old one go."""
        self.positions.clear()
        self.yaws.clear()
        st = self.status
        # The link is alive (a fresh message moved the clock); health must be reported anew.
        st.heartbeat_ms = self.clock.latest_ms if st.heartbeat is not None else None
        st.estimator_ms = st.gps_ms = None

    # -- queries ---------------------------------------------------------------------------

    def pose_at(self, t_ms: int) -> Pose:
        """Interpolated pose at vehicle time ``t_ms``; raises PoseRejected."""
        last = self.positions.last_ms
        if last is None:
            raise PoseRejected("no_position", "no position received yet")
        if t_ms > last + self.future_ms:
            raise PoseRejected("future", f"t={t_ms} ms is {t_ms - last} ms after the newest pose")
        if t_ms < last - self.max_age_ms:
            raise PoseRejected("too_old", f"t={t_ms} ms is {last - t_ms} ms before the newest pose")
        try:
            p0, p1, w, gap = self.positions.bracket(t_ms)
        except IndexError:
            if t_ms > last:
                raise PoseRejected("pending", "no pose after the reading yet") from None
            raise PoseRejected("outside_history", f"t={t_ms} ms precedes the history") from None
        if gap > self.max_gap_ms:
            raise PoseRejected("position_gap", f"poses {gap} ms apart around t={t_ms} ms")
        north = p0[0] + w * (p1[0] - p0[0])
        east = p0[1] + w * (p1[1] - p0[1])
        return Pose(north, east, self.yaw_at(t_ms))

    def yaw_at(self, t_ms: int) -> float:
        try:
            y0, y1, w, _ = self.yaws.bracket(t_ms)
        except IndexError:
            last = self.yaws.last()
            if last is None:
                return float("nan")
            return last[0]
        return float(np.mod(y0[0] + w * wrap_deg(y1[0] - y0[0]), 360.0))

    def latest_pose(self) -> Pose | None:
        p = self.positions.last()
        if p is None:
            return None
        y = self.yaws.last()
        return Pose(p[0], p[1], y[0] if y else 0.0)

    def _age_ms(self, last_ms: int | None, local_s: float) -> float:
        """Age of a sample in vehicle time, or the link's local silence if that is longer.

        Vehicle time answers "telemetry flows but positions stopped" (GPS loss) exactly, and
        does not mistake a scheduling hiccup of this computer (messages arriving late, all
        together) for a stale position; local silence catches a dead link.
        """
        latest = self.clock.latest_ms
        if latest is None or last_ms is None:
            return math.inf
        return max(float(latest - last_ms), self.clock.silence_s(local_s) * 1000.0)

    def position_age_ms(self, local_s: float) -> float:
        return self._age_ms(self.positions.last_ms, local_s)

    def heartbeat_age_ms(self, local_s: float) -> float:
        return self._age_ms(self.status.heartbeat_ms, local_s)

    def estimator_message(self) -> str:
        """The estimator report this autopilot sends."""
        hb = self.status.heartbeat
        px4 = hb is not None and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
        return "ESTIMATOR_STATUS" if px4 else "EKF_STATUS_REPORT"

    def health_problems(self, local_s: float, timeout_ms: float) -> tuple[str, ...]:
        """Why the vehicle's navigation cannot be trusted now; empty when it can.

        A report that never came, or stopped, counts as a problem: an autopilot that is not
        asked for its estimator status (ArduPilot's default stream rates are zero) must not pass
        for a healthy one.
        """
        st = self.status
        out = []
        if self._age_ms(st.estimator_ms, local_s) > timeout_ms:
            out.append(f"no {self.estimator_message()}")
        elif not st.estimator_ok:
            out.append("bad estimator")
        if self._age_ms(st.gps_ms, local_s) > timeout_ms:
            out.append("no GPS_RAW_INT")
        elif st.gps_fix is None or st.gps_fix < mavlink.GPS_FIX_TYPE_3D_FIX:
            out.append("no 3D GPS fix")
        return tuple(out)

    @property
    def airborne(self) -> bool:
        if self.status.landed_state is not None:
            return self.status.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR
        return (self.status.relative_alt_m or 0.0) > 1.0
