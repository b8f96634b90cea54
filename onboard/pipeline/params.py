"""The MAVLink parameter protocol on the service's own component (docs/gcs.md#parameters).

A ground station (QGroundControl, Mission Planner, MAVProxy) lists, reads and sets a documented
set of the service's settings: PARAM_REQUEST_LIST (to our component or to all components),
PARAM_REQUEST_READ (by name or index) and PARAM_SET, each answered with PARAM_VALUE. Every value
is sent as MAV_PARAM_TYPE_REAL32, whole numbers for integers, switches and choices, so that no
ground station's integer encoding (bytewise or C cast) can misread it; a PARAM_SET is checked
against the parameter's range and kind, and against the whole configuration.

A change is applied

- **now** for the switches, rates, the altitude band and margin and the channel searched; those
  that move the vehicle (autonomy, altitude band, geofence margin) only while the service is
  not engaged, so that nothing changes under a search in flight;
- **at the next start** for the sensor model, the planner and the maps (the belief, the maps
  and the planning worker are built from them): the value is kept and reported, and the service
  says so.

A refused change is answered with the unchanged value and a STATUSTEXT naming the reason. Every
accepted change is persisted by the service beside the mission (``params.yaml``) and applied at
the next start on top of the configuration file.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import yaml

from onboard.config import Config, ConfigError, build
from onboard.mavlink.codec import mavlink

log = logging.getLogger("onboard.service")

NOW, NOW_IDLE, RESTART = "now", "now, not while engaged", "next start"


@dataclass(frozen=True)
class Param:
    """One parameter: its MAVLink name (at most 16 characters), the configuration key it sets,
    its range, and when a change applies. ``choices``: the values of a setting that is a word,
    sent as their index; ``none_as``: the number that stands for None."""

    name: str
    key: str  # dotted path into Config, e.g. "safety.altitude_m"
    lo: float
    hi: float
    applies: str
    doc: str
    integer: bool = False
    boolean: bool = False
    choices: tuple[str, ...] = ()
    none_as: float | None = None

    def to_number(self, value) -> float:
        if value is None:
            return float(self.none_as)
        if self.choices:
            return float(self.choices.index(value))
        return float(value)

    def from_number(self, x: float):
        """The configuration value of a number, or ValueError naming what is wrong."""
        if not math.isfinite(x):
            raise ValueError("not a finite number")
        if self.none_as is not None and x == self.none_as:
            return None
        if not self.lo <= x <= self.hi:
            raise ValueError(f"out of range [{self.lo:g}, {self.hi:g}]")
        if self.integer or self.boolean or self.choices:
            if x != int(x):
                raise ValueError("must be a whole number")
            x = int(x)
        if self.boolean:
            return bool(x)
        if self.choices:
            return self.choices[x]
        return x


PARAMS: tuple[Param, ...] = (
    Param("RDF_MODALITY", "sensor.modality", 0, 2, RESTART, "payload: 0 bearing, 1 fov, 2 rssi",
          choices=("bearing", "fov", "rssi")),
    Param("RDF_BRG_SIGMA", "sensor.bearing.sigma_deg", 0.5, 90, RESTART,
          "bearing noise, deg (standard deviation)"),
    Param("RDF_FOV_FRONT", "sensor.fov.p_front", 0.01, 0.99, RESTART,
          "FOV: P(forward louder) with the emitter ahead"),
    Param("RDF_FOV_BACK", "sensor.fov.p_back", 0.01, 0.99, RESTART,
          "FOV: P(forward louder) with the emitter behind"),
    Param("RDF_RSSI_SIGMA", "sensor.rssi.sigma_db", 0.5, 30, RESTART,
          "RSSI: shadowing noise, dB (standard deviation)"),
    Param("RDF_RSSI_PLE", "sensor.rssi.path_loss_exponent", 1.0, 6.0, RESTART,
          "RSSI: path-loss exponent"),
    Param("RDF_PLANNER", "planner.name", 0, 3, RESTART,
          "planner: 0 default, 1 ergodic, 2 greedy, 3 lawnmower",
          choices=("default", "ergodic", "greedy", "lawnmower")),
    Param("RDF_MAPS", "maps.provider", 0, 1, RESTART, "maps: 0 network, 1 exact",
          choices=("network", "exact")),
    Param("RDF_AUTO_MODE", "autonomy.set_mode", 0, 1, NOW_IDLE,
          "1: the service selects the guided mode itself", boolean=True),
    Param("RDF_AUTO_ARM", "autonomy.arm", 0, 1, NOW_IDLE, "1: the service arms itself",
          boolean=True),
    Param("RDF_AUTO_TKOFF", "autonomy.takeoff", 0, 1, NOW_IDLE,
          "1: the service takes off itself", boolean=True),
    Param("RDF_REENGAGE", "autonomy.reengage_after_restart", 0, 1, NOW,
          "1: after a restart, command again without the guided mode re-selected", boolean=True),
    Param("RDF_TARGET_HZ", "rates.target_hz", 10, 50, NOW, "position targets, Hz"),
    Param("RDF_FEEDBACK_HZ", "rates.feedback_hz", 0.1, 10, NOW, "NAMED_VALUE progress, Hz"),
    Param("RDF_TEXT_S", "rates.statustext_period_s", 1, 600, NOW,
          "seconds between estimate STATUSTEXTs"),
    Param("RDF_QUIET_S", "rates.radio_silence_s", 1, 600, NOW,
          "warn after this long with no radio reading, s"),
    Param("RDF_ALT_M", "safety.altitude_m", 2, 500, NOW_IDLE, "search altitude above home, m"),
    Param("RDF_ALT_MIN_M", "safety.min_altitude_m", 1, 500, NOW_IDLE,
          "lowest altitude commanded, m"),
    Param("RDF_ALT_MAX_M", "safety.max_altitude_m", 2, 500, NOW_IDLE,
          "highest altitude commanded, m"),
    Param("RDF_FENCE_M", "safety.geofence_margin_m", 0, 100, NOW_IDLE,
          "targets keep this far inside the field, m"),
    Param("RDF_CHANNEL", "radio.channel", -1, 2**24 - 1, NOW,
          "channel searched (kHz or tag id); -1: the first heard", integer=True, none_as=-1),
)
BY_NAME = {p.name: p for p in PARAMS}
assert all(len(p.name) <= 16 for p in PARAMS)


def get(config: Config, key: str):
    value = config
    for part in key.split("."):
        value = getattr(value, part)
    return value


def with_values(config: Config, values: dict[str, object]) -> Config:
    """``config`` with the dotted keys set, checked as a configuration file would be (raises
    ConfigError naming the first problem)."""
    data = dataclasses.asdict(config)
    for key, value in values.items():
        node = data
        *parents, last = key.split(".")
        for part in parents:
            node = node[part]
        node[last] = value
    return build(Config, _plain(data))


def _plain(value):
    """A dataclass dict with tuples as lists, as YAML gives them."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


SAVED = "params.yaml"


def load_saved(directory: Path) -> dict:
    """The parameter values persisted in a mission's folder (``{key: value}``); a file that
    cannot be read is named in the log and ignored."""
    path = Path(directory) / SAVED
    if not path.exists():
        return {}
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        log.error("saved parameters %s cannot be read (%s): ignored", path, e)
        return {}
    if not isinstance(data, dict):
        log.error("saved parameters %s are not a mapping: ignored", path)
        return {}
    return data


def save(directory: Path, values: dict) -> None:
    """Persist the accepted changes atomically; a disk that refuses is logged, not fatal."""
    path = Path(directory) / SAVED
    tmp = path.with_name(SAVED + ".tmp")
    try:
        tmp.write_text(yaml.safe_dump(values, sort_keys=True))
        tmp.replace(path)
    except OSError as e:
        log.error("parameters not saved to %s: %s", path, e)


def apply_saved(config: Config, saved: dict) -> tuple[Config, list[str]]:
    """``config`` with the persisted parameter values (``{key: value}``) on top; values that no
    longer fit (a changed configuration file) are skipped and named."""
    skipped = []
    for key, value in saved.items():
        if key not in {p.key for p in PARAMS}:
            skipped.append(f"{key}: not a parameter")
            continue
        try:
            config = with_values(config, {key: value})
        except ConfigError as e:
            skipped.append(str(e))
    return config, skipped


class ParamServer:
    """Answers the parameter protocol for a pipeline (module docstring).

    ``running()`` is the running configuration; ``apply(config, param)`` puts in place the
    running configuration with a change that applies now; ``engaged()`` says whether a search
    is commanding; ``persist(values)`` keeps the accepted changes (``{key: value}``, all of
    them so far); ``emit`` and ``say`` send.
    """

    def __init__(self, running: Callable[[], Config], *,
                 apply: Callable[[Config, Param], None], engaged: Callable[[], bool],
                 emit: Callable, mav, say: Callable[[str, int], None]):
        config = running()
        self.values = {p.name: p.to_number(get(config, p.key)) for p in PARAMS}
        self.pending: Config = config  # the configuration with every accepted change
        self.changed: dict[str, object] = {}  # key -> value, every accepted change
        self.persist: Callable[[dict], None] | None = None
        self._running, self._apply, self._engaged = running, apply, engaged
        self._emit, self._mav, self._say = emit, mav, say

    def handle(self, msg) -> bool:
        """One parameter message addressed to us; False when it is not one."""
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":
            for i in range(len(PARAMS)):
                self._value(i)
        elif kind == "PARAM_REQUEST_READ":
            i = msg.param_index
            if i < 0:
                i = self._index(msg.param_id)
            if i is None or not 0 <= i < len(PARAMS):
                log.info("parameter %r asked for: no such parameter", _name(msg.param_id))
                return True
            self._value(i)
        elif kind == "PARAM_SET":
            self._set(msg)
        else:
            return False
        return True

    def _index(self, param_id) -> int | None:
        p = BY_NAME.get(_name(param_id))
        return None if p is None else PARAMS.index(p)

    def _value(self, i: int) -> None:
        p = PARAMS[i]
        self._emit(self._mav.param_value_encode(
            p.name.encode(), self.values[p.name], mavlink.MAV_PARAM_TYPE_REAL32, len(PARAMS), i))

    def _set(self, msg) -> None:
        name = _name(msg.param_id)
        i = self._index(msg.param_id)
        if i is None:
            self._say(f"param {name}: no such parameter"[:50], mavlink.MAV_SEVERITY_WARNING)
            return
        self.set(PARAMS[i].name, float(msg.param_value))
        # The value now (the new one, or the unchanged one: the ground station sees it failed).
        self._value(i)

    def set(self, name: str, number: float) -> str | None:
        """Set a parameter; returns why it was refused (said to the ground station), or None."""
        p = BY_NAME[name]
        try:
            value = p.from_number(number)
            if p.applies == NOW_IDLE and self._engaged():
                raise ValueError("not while engaged")
            new = with_values(self.pending, {p.key: value})
        except (ValueError, ConfigError) as e:
            reason = str(e).split(": ", 1)[-1] if isinstance(e, ConfigError) else str(e)
            self._say(f"{p.name} refused: {reason}"[:50], mavlink.MAV_SEVERITY_WARNING)
            log.warning("parameter %s = %r refused: %s", p.name, number, e)
            return reason
        self.pending = new
        self.values[p.name] = p.to_number(value)
        self.changed[p.key] = value
        if p.applies == RESTART:
            self._say(f"{p.name} applies at the next start"[:50], mavlink.MAV_SEVERITY_NOTICE)
        else:
            self._apply(with_values(self._running(), {p.key: value}), p)
        log.info("parameter %s = %r (%s)", p.name, value, p.applies)
        if self.persist is not None:
            self.persist(dict(self.changed))
        return None


def _name(param_id) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.decode(errors="replace")
    return str(param_id).rstrip("\x00")
