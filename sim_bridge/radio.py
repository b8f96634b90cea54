"""Simulated emitter and radio payload.

The payload measures from the vehicle's *true* pose (not the EKF's) with the same sensor
objects the service uses (``onboard.sensors``):

- bearing: ``BearingSensor.sample`` gives the bearing in degrees;
- RSSI: ``RssiSensor.sample`` gives the received strength in dBm, the emitter transmitting the
  sensor's ``simulated_p0_dbm`` (its ``true_p0_dbm``, or the middle of the prior range);
- FOV: ``FovSensor.sample`` draws ``z`` with exactly the configured 0.9 / 0.5 / 0.1
  probabilities, and ``FovStrengthModel`` then turns ``z`` into forward/aft strengths in dBm
  whose order is ``z`` (forward > aft iff ``z = 1``), so ``measurement_from_strengths`` on the
  wire values reproduces the sensor model's distribution exactly.

``FovStrengthModel``: log-distance path loss
``P = P_tx - PL0 - 10 n log10(d / 1 m) + X_shadow`` (``X_shadow ~ N(0, shadowing_db^2)``,
common to both antennas) plus a cardioid antenna pattern per antenna,
``G(rel) = G_max - FB (1 - cos rel) / 2`` with ``rel`` the angle off that antenna's boresight.
The mean split is ``G_fwd - G_aft``; the drawn split magnitude is
``|G_fwd - G_aft + N(0, split_noise_db^2)| + min_split_db`` and its sign is set by ``z``: when
the draw disagrees with the geometry the strengths look like a multipath fade, as they do.
"""

from __future__ import annotations

import math
import socket
from dataclasses import dataclass

import numpy as np

from onboard.geometry import GeoOrigin, bearing_deg, wrap_deg
from onboard.mavlink.link import is_loopback
from onboard.radio.wire import (
    PAYLOAD_COMPONENT_ID,
    BearingReading,
    FovReading,
    Reading,
    RssiReading,
    check_channel,
    debug_vect_fields,
    encode_json,
)
from onboard.sensors import BearingSensor, FovSensor, Pose, RssiSensor, Sensor
from sim_bridge.faults import RadioImpairment, garbage_radio_datagram
from sim_bridge.links import loopback_sender
from sim_bridge.mav import Encoder, mavlink


@dataclass(frozen=True)
class FovStrengthModel:
    """Path loss and antenna pattern (dB, dBm, dBi); see the module docstring."""

    tx_power_dbm: float = 10.0
    ref_loss_db: float = 40.0
    path_loss_exponent: float = 2.2
    antenna_gain_dbi: float = 6.0
    front_back_db: float = 15.0
    shadowing_db: float = 3.0
    split_noise_db: float = 2.0
    min_split_db: float = 0.2
    floor_dbm: float = -120.0
    ceiling_dbm: float = -10.0

    def __post_init__(self):
        for name in ("path_loss_exponent", "front_back_db", "min_split_db"):
            if not getattr(self, name) > 0:
                raise ValueError(f"strength model {name} must be > 0, got {getattr(self, name)!r}")
        if not self.floor_dbm + 50 < self.ceiling_dbm:
            raise ValueError("strength model needs floor_dbm + 50 < ceiling_dbm")

    def gain_db(self, rel_deg: float) -> float:
        """Cardioid gain ``G_max - FB (1 - cos rel) / 2``, dBi, ``rel`` off boresight in deg."""
        off = 1 - math.cos(math.radians(rel_deg))
        return self.antenna_gain_dbi - self.front_back_db * off / 2

    def strengths(self, z: int, distance_m: float, rel_deg: float,
                  rng: np.random.Generator) -> tuple[float, float]:
        """(forward_dbm, aft_dbm) for measurement ``z``; forward > aft exactly when z == 1."""
        d = max(distance_m, 1.0)
        mean = (self.tx_power_dbm - self.ref_loss_db - 10 * self.path_loss_exponent *
                math.log10(d) + rng.normal(0.0, self.shadowing_db))
        g_fwd = self.gain_db(rel_deg)
        g_aft = self.gain_db(180.0 - abs(rel_deg))
        split = abs(g_fwd - g_aft + rng.normal(0.0, self.split_noise_db)) + self.min_split_db
        split = min(split, 40.0)
        # The common level is clipped first so that the clip cannot reorder the pair.
        level = min(max(mean + (g_fwd + g_aft) / 2, self.floor_dbm + 20), self.ceiling_dbm - 20)
        sign = 1.0 if z == 1 else -1.0
        fwd = round(level + sign * split / 2, 2)
        aft = round(level - sign * split / 2, 2)
        return fwd, aft


@dataclass(frozen=True)
class Emitter:
    """Emitter position: ``north_m``/``east_m`` in the field frame (from the field's SW corner)
    and from home, and its latitude/longitude in degrees; ``channel`` is the one its readings
    carry (a frequency in kHz; 0 when not given)."""

    field_north_m: float
    field_east_m: float
    home_north_m: float
    home_east_m: float
    lat_deg: float
    lon_deg: float
    channel: int = 0

    @classmethod
    def place(cls, field_origin: GeoOrigin, home: GeoOrigin, *, field_ne_m=None, latlon=None,
              field_size_m: float = 200.0, rng: np.random.Generator | None = None,
              channel: int = 0) -> Emitter:
        """From field NED, from latitude/longitude, or uniform in the field (needs ``rng``)."""
        if latlon is not None:
            lat, lon = latlon
        else:
            if field_ne_m is None:
                if rng is None:
                    raise ValueError("a random emitter needs a numpy Generator")
                field_ne_m = tuple(rng.uniform(0.0, field_size_m, size=2))
            lat, lon, _ = field_origin.ned_to_geodetic(*field_ne_m)
        fn, fe, _ = field_origin.geodetic_to_ned(lat, lon)
        hn, he, _ = home.geodetic_to_ned(lat, lon)
        return cls(float(fn), float(fe), float(hn), float(he), float(lat), float(lon),
                   check_channel(channel))

    def describe(self) -> str:
        return (f"emitter field_north_m={self.field_north_m:.2f} "
                f"field_east_m={self.field_east_m:.2f}"
                f" lat_deg={self.lat_deg:.7f} lon_deg={self.lon_deg:.7f}"
                + (f" channel={self.channel}" if self.channel else ""))

    def distance_m(self, home_north_m: float, home_east_m: float) -> float:
        """Horizontal distance from a point in home NED metres."""
        return math.hypot(self.home_north_m - home_north_m, self.home_east_m - home_east_m)


def check_emitter_channels(emitters) -> None:
    """Several emitters (``Emitter`` or ``EmitterConfig``) are told apart by their channels
    only: each needs its own."""
    channels = [e.channel for e in emitters]
    if len(emitters) > 1 and len(set(channels)) < len(channels):
        raise ValueError(f"several emitters need distinct channels (NORTH,EAST@CHANNEL), got "
                         f"{channels}")  # fmt: skip


class UdpRadioOutput:
    """Readings as JSON datagrams (``onboard.radio.wire``) to the service's local radio input."""

    def __init__(self, host: str, port: int):
        self._sock = (loopback_sender() if is_loopback(host)
                      else socket.socket(socket.AF_INET, socket.SOCK_DGRAM))  # fmt: skip
        self._target = (host, port)
        self.sent = 0

    def send(self, reading: Reading) -> None:
        self.send_raw(encode_json(reading))

    def send_raw(self, data: bytes) -> None:
        try:
            self._sock.sendto(data, self._target)
            self.sent += 1
        except OSError:
            pass  # nobody listening yet: the datagram is lost, as on a real network

    def close(self) -> None:
        self._sock.close()


class MavlinkRadioOutput:
    """Readings as DEBUG_VECT from the payload component (``PAYLOAD_COMPONENT_ID``).

    ``sink(bytes)`` puts a packed packet on the MAVLink links.
    """

    def __init__(self, system_id: int, sink, component_id: int = PAYLOAD_COMPONENT_ID):
        self.encoder = Encoder(system_id, component_id)
        self._sink = sink
        self.sent = 0

    def send(self, reading: Reading) -> None:
        name, t_us, x, y, z = debug_vect_fields(reading)
        self._sink(self.encoder.pack(self.encoder.mav.debug_vect_encode(name.encode(), t_us,
                                                                        x, y, z)))
        self.sent += 1

    def send_raw(self, data: bytes) -> None:
        """Garbage goes to the links' garbage injector instead; nothing to do here."""

    def heartbeat(self) -> None:
        # ONBOARD_CONTROLLER/INVALID so that GCS tools do not take the payload for a vehicle.
        self._sink(self.encoder.pack(self.encoder.mav.heartbeat_encode(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
            mavlink.MAV_STATE_ACTIVE)))

    def close(self) -> None:
        pass


class RadioPayload:
    """Samples readings at the true pose and applies the radio faults."""

    def __init__(self, sensor: Sensor, emitter: Emitter, strength: FovStrengthModel,
                 impairment: RadioImpairment, rng: np.random.Generator):
        self.sensor = sensor
        self.emitter = emitter
        self.strength = strength
        self.impairment = impairment
        self._rng = rng
        self.last_z: int | None = None

    def measure(self, time_boot_ms: int, t_s: float, north_m: float, east_m: float,
                yaw_deg: float, emitter: Emitter | None = None) -> Reading | None:
        """One reading of ``emitter`` (default: the payload's), on its channel, from the pose
        (home NED metres, yaw degrees), or None when dropped."""
        if self.impairment.dropped(t_s):
            return None
        emitter = self.emitter if emitter is None else emitter
        pose = Pose(north_m, east_m, yaw_deg)
        target = (emitter.home_north_m, emitter.home_east_m)
        corrupt = self.impairment.corruption()
        if isinstance(self.sensor, BearingSensor):
            z = self.sensor.sample(pose, target, self._rng)
            if corrupt == "nan":
                z = math.nan
            elif corrupt == "outlier":
                z = float(self._rng.uniform(0.0, 360.0))
            return BearingReading(time_boot_ms, z, emitter.channel)
        if isinstance(self.sensor, RssiSensor):
            z = self.sensor.sample(pose, target, self._rng)
            if corrupt == "nan":
                z = math.nan
            elif corrupt == "outlier":
                z = float(self._rng.uniform(self.sensor.z_min_dbm, self.sensor.z_max_dbm))
            return RssiReading(time_boot_ms, z, emitter.channel)
        assert isinstance(self.sensor, FovSensor)
        z = self.sensor.sample(pose, target, self._rng)
        self.last_z = z
        d = math.hypot(target[0] - north_m, target[1] - east_m)
        rel = float(wrap_deg(bearing_deg(north_m, east_m, *target) - yaw_deg))
        fwd, aft = self.strength.strengths(z, d, rel, self._rng)
        if corrupt == "nan":
            fwd = math.nan if self._rng.random() < 0.5 else fwd
            aft = math.nan if not math.isnan(fwd) else aft
        elif corrupt == "outlier":
            fwd, aft = (round(float(v), 2) for v in self._rng.uniform(-110.0, -30.0, size=2))
        return FovReading(time_boot_ms, fwd, aft, emitter.channel)

    def garbage(self, time_boot_ms: int) -> bytes:
        return garbage_radio_datagram(self._rng, time_boot_ms)
