"""Fault injection: the schedule (frozen config, from YAML and/or flags) and its runtime pieces.

All times are simulated seconds since boot (the ``time_boot_ms`` clock), so a schedule means
the same thing at any ``--speedup``. YAML layout (every key optional; unknown keys rejected
with their path)::

    link:                 # every MAVLink link, both directions, per packet
      loss_pct: 5         # independent drop probability, percent
      latency_ms: 40      # fixed one-way delay
      jitter_ms: 20       # extra delay, uniform in [0, jitter_ms]
      outages: [[30, 40]] # nothing passes for t in [30, 40) s
      garbage_rate_hz: 0  # random-byte datagrams/chunks injected toward peers (Poisson)
      forgeries: [200]    # a stranger's frames in the autopilot's name (see LinkFaultConfig)
    gps:
      loss: [[60, 75]]    # no fix: position messages stop, EKF/GPS health flags go bad
      error_m: 0          # horizontal position error, m an axis (reported as h_acc)
      error_tau_s: 300    # its time constant (Gauss-Markov)
    pilot:
      mode_changes:       # an RC mode switch at t_s, whatever the GCS/companion wants
        - {t_s: 90, mode: LOITER}
    radio:
      outlier_prob: 0.02  # reading replaced by a uniform random one
      nan_prob: 0.01      # reading replaced by NaN
      garbage_rate_hz: 0.2 # malformed datagrams to the radio UDP input (Poisson)
      loss_pct: 0         # readings dropped
      outages: []         # no readings for t in [t1, t2)
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, fields

import numpy as np
import yaml


class FaultConfigError(ValueError):
    """A bad fault schedule; the message names the key path."""


@dataclass(frozen=True)
class Interval:
    """Half-open simulated-time window ``[t1_s, t2_s)``."""

    t1_s: float
    t2_s: float

    def __post_init__(self):
        if not (math.isfinite(self.t1_s) and math.isfinite(self.t2_s) and
                0 <= self.t1_s < self.t2_s):
            raise ValueError(f"interval needs 0 <= t1 < t2, got [{self.t1_s!r}, {self.t2_s!r}]")

    def contains(self, t_s: float) -> bool:
        return self.t1_s <= t_s < self.t2_s


def _in_any(intervals: tuple[Interval, ...], t_s: float) -> bool:
    return any(iv.contains(t_s) for iv in intervals)


def _check_prob(name: str, v: float, hi: float = 1.0) -> None:
    if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= hi):
        raise ValueError(f"{name} must be in [0, {hi:g}], got {v!r}")


@dataclass(frozen=True)
class LinkFaultConfig:
    """Impairment of every MAVLink link (percent, milliseconds, Hz).

    ``forgeries``: simulated times at which a stranger on the link sends, toward every peer,
    two frames in the autopilot's name: a GLOBAL_POSITION_INT 10 km away signed with a wrong
    key and a timestamp three hours ahead, then a replay, byte for byte, of a genuine
    GLOBAL_POSITION_INT the autopilot sent a second or more before.
    """

    loss_pct: float = 0.0
    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    outages: tuple[Interval, ...] = ()
    garbage_rate_hz: float = 0.0
    forgeries: tuple[float, ...] = ()

    def __post_init__(self):
        _check_prob("loss_pct", self.loss_pct, 100.0)
        for name in ("latency_ms", "jitter_ms", "garbage_rate_hz"):
            _check_prob(name, getattr(self, name), 1e6)


@dataclass(frozen=True)
class GpsFaultConfig:
    """``loss``: intervals without a fix. ``error_m``: the receiver's horizontal position error,
    m, 1 sigma an axis, a first-order Gauss-Markov process of time constant ``error_tau_s``
    (drawn from its stationary law at boot): the EKF, and so every position message and the
    guided targets, are off by it, the radio sees the true position; GPS_RAW_INT's ``h_acc``
    then says ``error_m``."""

    loss: tuple[Interval, ...] = ()
    error_m: float = 0.0
    error_tau_s: float = 300.0

    def __post_init__(self):
        _check_prob("error_m", self.error_m, 100.0)
        if not (isinstance(self.error_tau_s, (int, float)) and 0 < self.error_tau_s < math.inf):
            raise ValueError(f"error_tau_s must be > 0 s, got {self.error_tau_s!r}")


@dataclass(frozen=True)
class ModeChange:
    """Pilot selects ``mode`` (flavour mode name) at ``t_s``."""

    t_s: float
    mode: str

    def __post_init__(self):
        if not (isinstance(self.t_s, (int, float)) and math.isfinite(self.t_s) and self.t_s >= 0):
            raise ValueError(f"t_s must be a finite time >= 0, got {self.t_s!r}")
        if not isinstance(self.mode, str) or not self.mode:
            raise ValueError(f"mode must be a mode name, got {self.mode!r}")


@dataclass(frozen=True)
class PilotFaultConfig:
    mode_changes: tuple[ModeChange, ...] = ()


@dataclass(frozen=True)
class AutopilotFaultConfig:
    """``clock_restarts``: simulated times at which the autopilot's ``time_boot_ms`` starts
    again from zero, as after a reboot (the simulated vehicle itself flies on)."""

    clock_restarts: tuple[float, ...] = ()


@dataclass(frozen=True)
class RadioFaultConfig:
    """Corruption of radio readings (probabilities per reading, Hz, percent)."""

    outlier_prob: float = 0.0
    nan_prob: float = 0.0
    garbage_rate_hz: float = 0.0
    loss_pct: float = 0.0
    outages: tuple[Interval, ...] = ()

    def __post_init__(self):
        _check_prob("outlier_prob", self.outlier_prob)
        _check_prob("nan_prob", self.nan_prob)
        _check_prob("loss_pct", self.loss_pct, 100.0)
        _check_prob("garbage_rate_hz", self.garbage_rate_hz, 1e6)


@dataclass(frozen=True)
class FaultConfig:
    link: LinkFaultConfig = field(default_factory=LinkFaultConfig)
    gps: GpsFaultConfig = field(default_factory=GpsFaultConfig)
    pilot: PilotFaultConfig = field(default_factory=PilotFaultConfig)
    radio: RadioFaultConfig = field(default_factory=RadioFaultConfig)
    autopilot: AutopilotFaultConfig = field(default_factory=AutopilotFaultConfig)


# -- parsing ------------------------------------------------------------------------------------

def _intervals(v, path: str) -> tuple[Interval, ...]:
    if not isinstance(v, list):
        raise FaultConfigError(f"{path}: must be a list of [t1, t2] pairs, got {v!r}")
    out = []
    for i, item in enumerate(v):
        if not (isinstance(item, list) and len(item) == 2):
            raise FaultConfigError(f"{path}[{i}]: must be [t1, t2], got {item!r}")
        try:
            out.append(Interval(float(item[0]), float(item[1])))
        except (TypeError, ValueError) as e:
            raise FaultConfigError(f"{path}[{i}]: {e}") from None
    return tuple(out)


def _mode_changes(v, path: str) -> tuple[ModeChange, ...]:
    if not isinstance(v, list):
        raise FaultConfigError(f"{path}: must be a list of {{t_s, mode}}, got {v!r}")
    out = []
    for i, item in enumerate(v):
        p = f"{path}[{i}]"
        if not isinstance(item, dict):
            raise FaultConfigError(f"{p}: must be a mapping with t_s and mode, got {item!r}")
        extra = set(item) - {"t_s", "mode"}
        if extra:
            raise FaultConfigError(f"{p}.{sorted(extra)[0]}: unknown key")
        if "t_s" not in item or "mode" not in item:
            raise FaultConfigError(f"{p}: needs both t_s and mode")
        try:
            out.append(ModeChange(item["t_s"], item["mode"]))
        except ValueError as e:
            raise FaultConfigError(f"{p}: {e}") from None
    return tuple(out)


def _section(cls, d, path: str):
    if d is None:
        return cls()
    if not isinstance(d, dict):
        raise FaultConfigError(f"{path}: must be a mapping, got {d!r}")
    known = {f.name for f in fields(cls)}
    kwargs = {}
    for k, v in d.items():
        p = f"{path}.{k}"
        if k not in known:
            raise FaultConfigError(f"{p}: unknown key (known: {', '.join(sorted(known))})")
        if k in ("outages", "loss"):
            kwargs[k] = _intervals(v, p)
        elif k == "mode_changes":
            kwargs[k] = _mode_changes(v, p)
        elif k in ("clock_restarts", "forgeries"):
            if not (isinstance(v, list) and all(isinstance(t, (int, float))
                                                and not isinstance(t, bool) for t in v)):
                raise FaultConfigError(f"{p}: must be a list of times, got {v!r}")
            kwargs[k] = tuple(float(t) for t in v)
        else:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise FaultConfigError(f"{p}: must be a number, got {v!r}")
            kwargs[k] = float(v)
    try:
        return cls(**kwargs)
    except ValueError as e:
        raise FaultConfigError(f"{path}: {e}") from None


def faults_from_dict(d, path: str = "faults") -> FaultConfig:
    """Build a FaultConfig from parsed YAML/JSON; raises FaultConfigError naming the key path."""
    if d is None:
        return FaultConfig()
    if not isinstance(d, dict):
        raise FaultConfigError(f"{path}: must be a mapping, got {type(d).__name__}")
    sections = {"link": LinkFaultConfig, "gps": GpsFaultConfig, "pilot": PilotFaultConfig,
                "radio": RadioFaultConfig, "autopilot": AutopilotFaultConfig}
    for k in d:
        if k not in sections:
            raise FaultConfigError(f"{path}.{k}: unknown key (known: {', '.join(sections)})")
    return FaultConfig(**{k: _section(cls, d.get(k), f"{path}.{k}") for k, cls in sections.items()})


def load_faults_yaml(path: str) -> FaultConfig:
    with open(path, encoding="utf-8") as f:
        try:
            d = yaml.safe_load(f)
        except yaml.YAMLError as e:
            raise FaultConfigError(f"{path}: not valid YAML: {e}") from None
    return faults_from_dict(d, path="faults")


# -- runtime ------------------------------------------------------------------------------------

class PoissonTimer:
    """Event times of a Poisson process of ``rate_hz`` in simulated time."""

    def __init__(self, rate_hz: float, rng: np.random.Generator, t0_s: float = 0.0):
        self.rate_hz = rate_hz
        self._rng = rng
        self._next = t0_s + self._gap() if rate_hz > 0 else math.inf

    def _gap(self) -> float:
        return float(self._rng.exponential(1.0 / self.rate_hz))

    def count_due(self, now_s: float, limit: int = 100) -> int:
        n = 0
        while self._next <= now_s and n < limit:
            n += 1
            self._next += self._gap()
        if self._next <= now_s:
            self._next = now_s + self._gap()
        return n


class LinkImpairment:
    """Per-packet fate on a MAVLink link: dropped (None) or delayed by some seconds."""

    def __init__(self, config: LinkFaultConfig, rng: np.random.Generator):
        self.config = config
        self._rng = rng
        self.dropped = 0
        self.garbage = PoissonTimer(config.garbage_rate_hz, rng)

    def in_outage(self, t_s: float) -> bool:
        return _in_any(self.config.outages, t_s)

    def fate(self, t_s: float) -> float | None:
        """Delay in seconds for a packet sent at ``t_s``, or None when it is lost."""
        c = self.config
        if self.in_outage(t_s) or (c.loss_pct > 0 and self._rng.random() * 100 < c.loss_pct):
            self.dropped += 1
            return None
        delay_ms = c.latency_ms + (self._rng.uniform(0.0, c.jitter_ms) if c.jitter_ms > 0 else 0.0)
        return delay_ms * 1e-3

    def garbage_bytes(self) -> bytes:
        """A chunk of line noise; a third start with the MAVLink 2 magic to trip parsers."""
        n = int(self._rng.integers(4, 64))
        data = self._rng.integers(0, 256, size=n, dtype=np.uint8).tobytes()
        if self._rng.random() < 1 / 3:
            data = b"\xfd" + data
        return data


def garbage_radio_datagram(rng: np.random.Generator, time_boot_ms: int) -> bytes:
    """One malformed radio datagram: random bytes, broken JSON, a wrong version, a missing
    field, a wrong type or an oversized body, picked uniformly."""
    k = int(rng.integers(0, 6))
    if k == 0:
        return rng.integers(0, 256, size=int(rng.integers(1, 80)), dtype=np.uint8).tobytes()
    if k == 1:
        return b'{"v": 1, "time_boot_ms": ' + str(time_boot_ms).encode() + b', "bearing_deg": '
    if k == 2:
        return json.dumps({"v": 99, "time_boot_ms": time_boot_ms, "bearing_deg": 10.0}).encode()
    if k == 3:
        return json.dumps({"v": 1, "time_boot_ms": time_boot_ms, "forward_dbm": -60.0}).encode()
    if k == 4:
        return json.dumps({"v": 1, "time_boot_ms": time_boot_ms, "bearing_deg": "north"}).encode()
    return b'{"v": 1, "pad": "' + b"x" * 600 + b'"}'


class RadioImpairment:
    """Applies the radio fault schedule to each reading's values."""

    def __init__(self, config: RadioFaultConfig, rng: np.random.Generator):
        self.config = config
        self._rng = rng
        self.garbage = PoissonTimer(config.garbage_rate_hz, rng)

    def dropped(self, t_s: float) -> bool:
        c = self.config
        return _in_any(c.outages, t_s) or (c.loss_pct > 0 and self._rng.random() * 100 < c.loss_pct)

    def corruption(self) -> str | None:
        """'nan', 'outlier' or None for the next reading."""
        c = self.config
        u = self._rng.random()
        if u < c.nan_prob:
            return "nan"
        if u < c.nan_prob + c.outlier_prob:
            return "outlier"
        return None

    @property
    def rng(self) -> np.random.Generator:
        return self._rng
