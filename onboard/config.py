"""Configuration: YAML -> frozen dataclasses. Unknown keys and bad values raise ``ConfigError``
naming the key path (``sensor.fov.p_front: must be in (0, 1), got 1.5``).

Every section has built-in defaults, so an empty file (or none) is a valid configuration.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import yaml

from onboard.belief import check_parameters as check_filter_parameters
from onboard.belief import noise_prior
from onboard.geometry import GeoOrigin, Grid
from onboard.radio.udp import parse_host_port
from onboard.sensors import BearingSensor, FovSensor, RssiSensor, Sensor


class ConfigError(ValueError):
    """A configuration problem; the message starts with the key path."""


@dataclass(frozen=True)
class FieldConfig:
    """The search field: its south-west corner on the globe and its side in metres. ``centre``,
    when given, places the field around that point instead: ``origin`` is then derived from it
    (the corner ``size_m / 2`` south and west of it, at its altitude)."""

    origin: GeoOrigin = field(default_factory=lambda: GeoOrigin(-35.363261, 149.165230, 584.0))
    size_m: float = 200.0
    centre: GeoOrigin | None = None

    def __post_init__(self):
        if not (isinstance(self.size_m, (int, float)) and 0 < self.size_m < float("inf")):
            raise ValueError(f"size_m must be a positive number of metres, got {self.size_m!r}")
        if self.centre is not None:
            # The corner's frame has its own radii: a few corrections put the centre at
            # (size / 2, size / 2) in it to well under a millimetre.
            c, half = self.centre, self.size_m / 2
            lat, lon, _ = c.ned_to_geodetic(-half, -half)
            for _ in range(4):
                corner = GeoOrigin(float(lat), float(lon), c.alt_m)
                north, east, _ = corner.geodetic_to_ned(c.lat_deg, c.lon_deg)
                lat, lon, _ = corner.ned_to_geodetic(north - half, east - half)
            object.__setattr__(self, "origin", GeoOrigin(float(lat), float(lon), c.alt_m))


@dataclass(frozen=True)
class GridConfig:
    n: int = 28
    headings: int = 36

    def __post_init__(self):
        Grid(n=self.n, headings=self.headings)  # same checks as the geometry


@dataclass(frozen=True)
class SensorConfig:
    """Which payload is flown and the parameters of every model."""

    modality: Literal["bearing", "fov", "rssi"] = "fov"
    bearing: BearingSensor = field(default_factory=BearingSensor)
    fov: FovSensor = field(default_factory=FovSensor)
    rssi: RssiSensor = field(default_factory=RssiSensor)


@dataclass(frozen=True)
class FilterConfig:
    """The belief's hypotheses (docs/belief.md). Setting ``outside_prior``, ``absent_prior``
    and ``outlier_weight`` to 0 and ``noise_levels`` to ``[1]`` gives the paper's field-only
    filter."""

    floor: float = 1e-6
    diffusion: float = 0.0
    outside_prior: float = 0.2
    absent_prior: float = 0.2
    outlier_weight: float = 0.05
    noise_levels: tuple[float, ...] | None = None  # None: the modality's default
    noise_weights: tuple[float, ...] | None = None  # each level's prior weight; None: default
    outside_band_m: float | None = None  # how far past the field outside reaches; half of it
    warn_p: float = 0.5  # p_outside or p_absent at which there is no estimate and a warning
    fix_p: float = 0.01  # an estimate needs p_outside + p_absent at most this
    subdivision: int = 3  # the belief's squares per cell side
    squares: bool = True  # each hypothesis's readings as from its whole square, not its centre
    # The vehicle's horizontal position error, m (1 sigma an axis), included in the 90 % disc;
    # None: the autopilot's own figure (GPS_RAW_INT h_acc), 0 where it reports none.
    position_sigma_m: float | None = None

    def __post_init__(self):
        check_filter_parameters(**dataclasses.asdict(self))


@dataclass(frozen=True)
class FourierConfig:
    r2_order: int = 5
    se2_order: int = 17

    def __post_init__(self):
        if self.r2_order < 1 or self.se2_order < 1:
            raise ValueError("orders must be >= 1")


def _positive(obj, *names):
    for name in names:
        v = getattr(obj, name)
        if not v > 0:
            raise ValueError(f"{name} must be > 0, got {v!r}")


@dataclass(frozen=True)
class MapsConfig:
    """Map provider: trained networks by default (exact maps if they are missing)."""

    provider: Literal["network", "exact"] = "network"
    metric: Literal["mutual", "fisher"] = "mutual"
    # Network maps: average each network over the field's eight symmetries (d4: the eight
    # views in one batch, 3-5 times the inference time) or run it once (none). A network
    # trained on canonically oriented beliefs (the FOV ones, bearing Fisher coefficients) runs
    # once either way. d4 flies better (reports/search/search.md).
    symmetry: Literal["d4", "none"] = "d4"
    # Folder of the network packages (<modality>_<metric>_<kind>.npz); empty: the shipped ones.
    networks_dir: str = ""


@dataclass(frozen=True)
class AreaConfig:
    """The grid as a window on the field that follows the belief (docs/area.md). ``follow``:
    zoom in as the belief concentrates, move and grow toward the outside ring; the field
    (``field.size_m``) is the search area and stays the geofence. The rest are ``Zoom``'s."""

    follow: bool = False
    min_size_m: float = 40.0
    max_size_m: float | None = None  # None: twice the field's side
    every: int = 5
    mass: float = 0.995
    grow_p: float = 0.5


@dataclass(frozen=True)
class PlannerConfig:
    """``name``: ``default`` (the best measured planner for the modality) or a planner name."""

    name: str = "default"
    replan_s: float = 1.0  # the ergodic planner was measured best replanning every step

    def __post_init__(self):
        _positive(self, "replan_s")


@dataclass(frozen=True)
class MavlinkConfig:
    """``connection``: a pymavlink connection string (tcp:HOST:PORT, udpin:..., /dev/ttyX,...)."""

    connection: str = "tcp:127.0.0.1:5760"
    system_id: int = 1  # the vehicle's
    # Ours: 191 (MAV_COMP_ID_ONBOARD_COMPUTER) unless another program on the companion (mavros,
    # say) already uses it; 192-194 are the other onboard-computer ids.
    component_id: int = 191
    # The vehicle is system_id's autopilot (component 1) and no other: other systems'
    # heartbeats, positions and readings are ignored and counted. true: the first autopilot
    # heard is the vehicle, whatever its id (logged as a warning).
    any_system: bool = False
    heartbeat_hz: float = 1.0
    position_hz: float = 10.0
    attitude_hz: float = 10.0
    signing_key_file: str | None = None

    def __post_init__(self):
        _positive(self, "heartbeat_hz", "position_hz", "attitude_hz")
        if not 1 <= self.system_id <= 255:
            raise ValueError(f"system_id must be in [1, 255], got {self.system_id!r}")
        if not 2 <= self.component_id <= 255:
            raise ValueError(f"component_id must be in [2, 255] (1 is the autopilot's), got "
                             f"{self.component_id!r}")


@dataclass(frozen=True)
class RadioInput:
    """One front end (docs/radios.md): ``kind`` says which format, the rest how to reach it and
    how to read it. A key that its kind does not use is refused."""

    kind: Literal["kraken_http", "kraken_post", "json_udp", "named_value_float"]
    url: str = ""  # kraken_http: the page to poll, e.g. http://127.0.0.1:8081/DOA_value.html
    listen: str = ""  # kraken_post, json_udp: HOST:PORT to listen on
    period_s: float = 0.2  # kraken_http: polling period
    array_offset_deg: float = 0.0  # kraken_*: clockwise from the nose to the array's zero
    min_confidence: float = 0.0  # kraken_*: lines below it are rejected
    min_power_db: float | None = None  # kraken_*: lines below it are rejected
    clock: Literal["companion", "utc"] = "companion"  # what the epoch stamps are read in
    clock_offset_ms: float = 0.0  # the front end's clock minus that reference
    channel: int | None = None  # every reading on this channel; None: the reading's own
    name: str = ""  # named_value_float: the value's name (at most 10 characters)
    quantity: Literal["rssi_dbm", "bearing_deg", "relative_bearing_deg"] = "rssi_dbm"

    def __post_init__(self):
        kraken = {"array_offset_deg", "min_confidence", "min_power_db"}
        uses = {"kraken_http": {"url", "period_s"} | kraken, "kraken_post": {"listen"} | kraken,
                "json_udp": {"listen"}, "named_value_float": {"name", "quantity"}}[self.kind]
        for f in dataclasses.fields(self):
            if f.name not in uses | {"kind", "clock", "clock_offset_ms", "channel"} and (
                    getattr(self, f.name) != f.default):
                raise ValueError(f"a {self.kind} input does not use {f.name}")
        need = {"kraken_http": "url", "kraken_post": "listen", "json_udp": "listen",
                "named_value_float": "name"}[self.kind]
        if not getattr(self, need):
            raise ValueError(f"a {self.kind} input needs {need}")
        if self.kind == "kraken_http" and not self.url.startswith(("http://", "https://")):
            raise ValueError(f"url must start with http:// or https://, got {self.url!r}")
        if self.kind in ("kraken_post", "json_udp"):
            parse_host_port(self.listen)
        if len(self.name) > 10:
            raise ValueError(f"name must be at most 10 characters, got {self.name!r}")
        _positive(self, "period_s")
        if not (math.isfinite(self.clock_offset_ms) and math.isfinite(self.array_offset_deg)):
            raise ValueError("clock_offset_ms and array_offset_deg must be finite")
        if self.channel is not None and not 0 <= self.channel < 2**24:
            raise ValueError(f"channel must be in [0, 2^24), got {self.channel!r}")


@dataclass(frozen=True)
class RadioConfig:
    """Radio inputs: a local UDP port for the project's JSON (empty string: none), the MAVLink
    payload, and the front ends in ``inputs`` (docs/radios.md)."""

    udp_listen: str = "127.0.0.1:14580"
    mavlink_payload: bool = True
    inputs: tuple[RadioInput, ...] = ()
    # The channel searched (a frequency in kHz or a tag id); None: the first one heard.
    channel: int | None = None
    max_channels: int = 8  # beliefs kept, one per channel heard; readings on more are rejected
    timesync_period_s: float = 1.0  # TIMESYNC requests to the autopilot (the companion clock)
    max_age_s: float = 5.0  # readings older than this behind the newest pose are rejected
    future_s: float = 1.0  # readings newer than this ahead of the newest pose are rejected
    pending_max: int = 64  # readings waiting for a later pose, at most
    # Readings of one source closer together than this in their own time are a flood (or a
    # duplicate): dropped and counted, never applied as independent evidence. 0: no limit.
    min_interval_ms: int = 20

    def __post_init__(self):
        _positive(self, "max_age_s", "future_s", "pending_max", "max_channels",
                  "timesync_period_s")
        if self.channel is not None and not 0 <= self.channel < 2**24:
            raise ValueError(f"channel must be in [0, 2^24), got {self.channel!r}")
        if self.min_interval_ms < 0:
            raise ValueError(f"min_interval_ms must be >= 0, got {self.min_interval_ms!r}")


@dataclass(frozen=True)
class RatesConfig:
    """Rates in vehicle time."""

    target_hz: float = 10.0
    feedback_hz: float = 1.0
    statustext_period_s: float = 10.0
    # A position target not on the wire within this long (a stalled or reconnecting link) is
    # dropped, never sent late.
    target_max_age_s: float = 0.3
    # No reading applied for this long: a WARNING to the ground station (docs/service.md).
    radio_silence_s: float = 10.0

    def __post_init__(self):
        _positive(self, "target_hz", "feedback_hz", "statustext_period_s", "target_max_age_s",
                  "radio_silence_s")
        if self.target_hz < 10.0:
            raise ValueError(f"target_hz must be >= 10 (PX4 needs > 2 Hz), got {self.target_hz!r}")


@dataclass(frozen=True)
class SafetyConfig:
    """Geofence (the field minus a margin), altitude band and staleness limits."""

    geofence_margin_m: float = 5.0
    altitude_m: float = 30.0  # search altitude above home
    min_altitude_m: float = 10.0
    max_altitude_m: float = 60.0
    stale_position_s: float = 1.0
    heartbeat_timeout_s: float = 3.0
    # A position this much faster than any multicopter flies, from the last one, is a glitch
    # (or a spoof): it is not believed until the next positions agree with it.
    max_speed_mps: float = 50.0
    # Estimator (EKF_STATUS_REPORT / ESTIMATOR_STATUS) and GPS_RAW_INT reports older than
    # this count as missing, and missing health blocks engagement.
    health_timeout_s: float = 3.0

    def __post_init__(self):
        _positive(self, "stale_position_s", "heartbeat_timeout_s", "health_timeout_s",
                  "min_altitude_m", "max_speed_mps")  # fmt: skip
        if self.geofence_margin_m < 0:
            raise ValueError(f"geofence_margin_m must be >= 0, got {self.geofence_margin_m!r}")
        if not self.min_altitude_m <= self.altitude_m <= self.max_altitude_m:
            raise ValueError("need min_altitude_m <= altitude_m <= max_altitude_m")


@dataclass(frozen=True)
class AutonomyConfig:
    """What the service may do by itself. All off: the operator arms, takes off and selects
    the guided mode. The demo turns them on."""

    set_mode: bool = False
    arm: bool = False
    takeoff: bool = False
    # After a restart (a crash, a reboot of the companion) the belief resumes but the service
    # stays disengaged until the operator selects the guided mode again; true lets a service
    # that was engaged take command again by itself once the vehicle is (still) in it.
    reengage_after_restart: bool = False


@dataclass(frozen=True)
class LoggingConfig:
    """``checkpoint_period_s``: wall seconds between checkpoints of the mission (see
    ``onboard.checkpoint``)."""

    log_dir: str = "logs"
    tlog: bool = True
    level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    checkpoint_period_s: float = 1.0

    def __post_init__(self):
        if not 0 < self.checkpoint_period_s <= 1.0:
            raise ValueError(
                f"checkpoint_period_s must be in (0, 1], got {self.checkpoint_period_s!r}"
            )


@dataclass(frozen=True)
class WebConfig:
    """The live view (docs/gcs.md#the-live-view): ``listen`` HOST:PORT (empty: none). It binds
    to loopback unless told otherwise: reach it through an SSH tunnel, or name the companion's
    own address on a trusted network."""

    listen: str = "127.0.0.1:8090"

    def __post_init__(self):
        if self.listen:
            parse_host_port(self.listen)


@dataclass(frozen=True)
class Config:
    field: FieldConfig = dataclasses.field(default_factory=FieldConfig)
    grid: GridConfig = dataclasses.field(default_factory=GridConfig)
    sensor: SensorConfig = dataclasses.field(default_factory=SensorConfig)
    filter: FilterConfig = dataclasses.field(default_factory=FilterConfig)
    fourier: FourierConfig = dataclasses.field(default_factory=FourierConfig)
    maps: MapsConfig = dataclasses.field(default_factory=MapsConfig)
    planner: PlannerConfig = dataclasses.field(default_factory=PlannerConfig)
    area: AreaConfig = dataclasses.field(default_factory=AreaConfig)
    mavlink: MavlinkConfig = dataclasses.field(default_factory=MavlinkConfig)
    radio: RadioConfig = dataclasses.field(default_factory=RadioConfig)
    rates: RatesConfig = dataclasses.field(default_factory=RatesConfig)
    safety: SafetyConfig = dataclasses.field(default_factory=SafetyConfig)
    autonomy: AutonomyConfig = dataclasses.field(default_factory=AutonomyConfig)
    logging: LoggingConfig = dataclasses.field(default_factory=LoggingConfig)
    web: WebConfig = dataclasses.field(default_factory=WebConfig)
    mission_id: str = "default"

    def __post_init__(self):
        if self.sensor.modality != "bearing" and self.maps.metric == "fisher":
            raise ValueError("maps.metric fisher needs sensor.modality bearing")
        try:
            noise_prior(self.sensor.modality, self.filter.noise_levels, self.filter.noise_weights)
        except ValueError as e:
            raise ValueError(f"filter.{e}") from None
        try:
            self.zoom()  # its checks, with the field's side
        except ValueError as e:
            raise ValueError(f"area: {e}") from None

    def zoom(self):
        """The ``Zoom`` of ``area`` over the field, or None when the grid does not follow."""
        from onboard.window import Window, Zoom

        a = self.area
        z = Zoom(Window(0.0, 0.0, self.field.size_m), min_size_m=min(a.min_size_m,
                 self.field.size_m), max_size_m=a.max_size_m, every=a.every, mass=a.mass,
                 grow_p=a.grow_p)  # fmt: skip
        return z if a.follow else None

    @property
    def grid_geometry(self) -> Grid:
        return Grid(size_m=self.field.size_m, n=self.grid.n, headings=self.grid.headings)

    def sensor_for(self, modality: str | None = None) -> Sensor:
        modality = modality or self.sensor.modality
        if modality == "bearing":
            return self.sensor.bearing
        if modality == "fov":
            return self.sensor.fov
        if modality == "rssi":
            return self.sensor.rssi
        raise ConfigError(f"sensor.modality: must be 'bearing', 'fov' or 'rssi', got "
                          f"{modality!r}")


def _check_scalar(value, typ, path: str):
    origin = typing.get_origin(typ)
    if origin is Literal:
        if value not in typing.get_args(typ):
            raise ConfigError(f"{path}: must be one of {list(typing.get_args(typ))}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if value is None and len(args) < len(typing.get_args(typ)):
            return None
        for a in args:
            try:
                return _check_scalar(value, a, path)
            except ConfigError:
                continue
        raise ConfigError(f"{path}: {value!r} does not fit {typ}")
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: must be true or false, got {value!r}")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: must be an integer, got {value!r}")
        return value
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: must be a number, got {value!r}")
        return float(value)
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: must be a string, got {value!r}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: must be a list, got {value!r}")
        (item,) = typing.get_args(typ)[:1]
        if dataclasses.is_dataclass(item):
            return tuple(build(item, v, f"{path}[{i}]") for i, v in enumerate(value))
        return tuple(_check_scalar(v, item, f"{path}[{i}]") for i, v in enumerate(value))
    return value


def build(cls, data, path: str = ""):
    """Build dataclass ``cls`` from a mapping, recursively; reject unknown keys by path."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path or '<root>'}: must be a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f"{path}." if path else ""
        raise ConfigError(
            f"{where}{unknown[0]}: unknown key (allowed: {', '.join(sorted(fields))})"
        )
    kwargs = {}
    for name, value in data.items():
        key = f"{path}.{name}" if path else name
        typ = hints[name]
        if typing.get_origin(typ) in (typing.Union, types.UnionType) and value is not None:
            inner = [a for a in typing.get_args(typ) if a is not type(None)]
            if len(inner) == 1 and dataclasses.is_dataclass(inner[0]):
                typ = inner[0]  # an optional section, given
        if dataclasses.is_dataclass(typ):
            kwargs[name] = build(typ, value, key)
        else:
            kwargs[name] = _check_scalar(value, typ, key)
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as e:
        raise ConfigError(f"{path or '<root>'}: {e}") from None


def load_config(path: str | Path | None = None) -> Config:
    """Read a YAML file (or the built-in defaults when ``path`` is None)."""
    if path is None:
        return Config()
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {str(p)!r} does not exist")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {str(p)!r} is not valid YAML: {e}") from None
    return build(Config, data)
