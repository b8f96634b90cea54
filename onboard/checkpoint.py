"""Mission checkpoints: belief and engagement state on disk, so a restart loses nothing.

One file per mission, ``<log_dir>/<mission_id>/checkpoint.npz``, written atomically (temp file,
fsync, rename, fsync of the folder) by the service at least every
``logging.checkpoint_period_s`` seconds of wall time (1 s by default) and at stop. It holds:

- ``identity``: mission id, grid, field origin, sensor and filter parameters. A checkpoint
  whose identity (or file format) differs from the running configuration is never used: it is
  renamed aside (``checkpoint.npz.mismatch-<stamp>``) with a message naming the first
  difference. A file that
  cannot be read is renamed aside as ``.corrupt-<stamp>``.
- the filter's state (every hypothesis's log-probability, restored bit for bit), its update
  count, the measurement table (time, pose, value, estimate after it), reject counts, targets
  sent;
- engagement: the state, the latch and whether the mission ever engaged. A service that was
  latched ``disengaged`` resumes latched (the operator must select the guided mode again);
  otherwise it resumes ``waiting`` and engages when the vehicle is seen in the guided mode. It
  never re-runs demo autonomy (arm, takeoff, mode) for a mission that already engaged.

Files hold numbers and a JSON header only (``np.load(allow_pickle=False)``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from onboard.belief import Estimate
from onboard.config import Config
from onboard.engagement import Engagement, State
from onboard.sensors import Pose
from onboard.window import Window

log = logging.getLogger("onboard.service")

FORMAT = 2
# Estimate fields in the measurement table: radius NaN when None, status as its index.
STATUSES = ("located", "outside", "absent", "unresolved")
EST_COLUMNS = 12
NAME = "checkpoint.npz"


class CheckpointError(ValueError):
    """``reason``: ``corrupt`` or ``mismatch``."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def identity(config: Config) -> dict:
    """What a checkpoint must agree with to be used (JSON-compatible)."""
    g = config.grid_geometry
    return json.loads(
        json.dumps(
            {
                "mission_id": config.mission_id,
                "grid": {"size_m": g.size_m, "n": g.n, "headings": g.headings},
                "field_origin": dataclasses.asdict(config.field.origin),
                "modality": config.sensor.modality,
                "sensor": dataclasses.asdict(config.sensor_for()),
                "filter": dataclasses.asdict(config.filter),
                "area": dataclasses.asdict(config.area),
            }
        )
    )


def _first_difference(a, b, path: str = "") -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = _first_difference(a.get(k), b.get(k), f"{path}.{k}" if path else k)
            if d:
                return d
        return None
    if a != b:
        return f"{path}: checkpoint has {a!r}, configuration has {b!r}"
    return None


@dataclass
class Checkpoint:
    identity: dict
    log_joint: np.ndarray  # (levels, points), with log_absent log-sum-exp 0
    log_absent: float
    updates: int
    engagement_state: str
    latch_cleared: bool
    ever_engaged: bool
    meas_t_ms: np.ndarray  # (M,) int64, vehicle time of each applied reading
    meas_pose: np.ndarray  # (M, 3) north_m, east_m, yaw_deg
    meas_z: np.ndarray  # (M,)
    meas_est: np.ndarray  # (M, EST_COLUMNS) Estimate fields, map_cell as two columns
    rejects: dict
    targets_sent: int
    hold_setpoints: int
    applied: int  # every reading applied (the arrays keep the newest of them)
    saved_unix_s: float
    window: tuple[float, float, float] | None = None  # the grid's window (None: the field)
    channel: int = 0  # the channel of log_joint: the one searched
    auto_select: bool = False  # still waiting for the first channel heard
    meas_channel: np.ndarray | None = None  # (M,) int64; None: all on ``channel``
    # The other channels' beliefs: (channel, updates, window, log_joint, log_absent), each.
    others: tuple = ()
    applied_by_channel: dict | None = None


def _est_row(e: Estimate) -> list[float]:
    radius = math.nan if e.radius90_m is None else e.radius90_m
    return [e.mean_north_m, e.mean_east_m, float(e.map_cell[0]), float(e.map_cell[1]),
            e.map_north_m, e.map_east_m, radius, e.entropy_nats, e.p_outside, e.p_absent,
            float(STATUSES.index(e.status)), e.position_sigma_m]  # fmt: skip


def _est_from_row(r) -> Estimate:
    radius = None if math.isnan(r[6]) else float(r[6])
    return Estimate(float(r[0]), float(r[1]), (int(r[2]), int(r[3])), float(r[4]), float(r[5]),
                    radius, float(r[7]), float(r[8]), float(r[9]),
                    STATUSES[int(r[10])], float(r[11]))  # fmt: skip


def capture(pipeline, config: Config) -> Checkpoint:
    """The pipeline's state now."""
    ms = pipeline.measurements
    return Checkpoint(
        identity=identity(config),
        log_joint=pipeline.filter.log_joint.copy(),
        log_absent=float(pipeline.filter.log_absent),
        updates=pipeline.filter.updates,
        engagement_state=pipeline.engagement.state.value,
        latch_cleared=pipeline.engagement.latch_cleared,
        ever_engaged=pipeline.ever_engaged,
        meas_t_ms=np.array([m.time_boot_ms for m in ms], dtype=np.int64),
        meas_pose=np.array([[m.pose.north_m, m.pose.east_m, m.pose.yaw_deg] for m in ms],
                           dtype=np.float64).reshape(-1, 3),
        meas_z=np.array([m.z for m in ms], dtype=np.float64),
        meas_est=np.array([_est_row(m.estimate) for m in ms],
                          dtype=np.float64).reshape(-1, EST_COLUMNS),
        rejects=dict(pipeline.rejects),
        targets_sent=pipeline.targets_sent,
        hold_setpoints=pipeline.hold_setpoints,
        applied=pipeline.applied,
        saved_unix_s=time.time(),
        window=dataclasses.astuple(pipeline.ingest.belief.window),
        channel=pipeline.ingest.selected,
        applied_by_channel=dict(pipeline.ingest.applied_by_channel),
        auto_select=pipeline.ingest._auto_select,
        meas_channel=np.array([m.channel for m in ms], dtype=np.int64),
        others=tuple((c, b.filter.updates, dataclasses.astuple(b.window),
                      b.filter.log_joint.copy(), float(b.filter.log_absent))
                     for c, b in sorted(pipeline.ingest.beliefs.items())
                     if c != pipeline.ingest.selected),  # fmt: skip
    )


def restore(pipeline, ck: Checkpoint) -> None:
    """Put a (checked) checkpoint's state into a fresh pipeline."""
    from onboard.pipeline import Measurement

    ingest = pipeline.ingest
    ingest.select(ck.channel)
    ingest._auto_select = ck.auto_select
    window = Window(*ck.window) if ck.window is not None else ingest.belief.window
    ingest.belief.restore(window, ck.log_joint, ck.log_absent)
    pipeline.filter.updates = ck.updates
    for channel, updates, other_window, log_joint, log_absent in ck.others:
        belief = ingest.beliefs.setdefault(channel, ingest._new_belief())
        belief.restore(Window(*other_window), log_joint, log_absent)
        belief.filter.updates = updates
    state = State(ck.engagement_state)
    if state == State.DISENGAGED:
        pipeline.engagement = Engagement(State.DISENGAGED, latch_cleared=ck.latch_cleared)
    elif state == State.ENGAGED and not pipeline.config.autonomy.reengage_after_restart:
        # Whoever restarted the service, the operator decides whether it commands again: it
        # engages once the vehicle has been seen out of the guided mode and back in it.
        pipeline.engagement = Engagement(State.DISENGAGED, latch_cleared=False)
    else:
        pipeline.engagement = Engagement(State.WAITING)
    pipeline.ever_engaged = ck.ever_engaged
    channels = (ck.meas_channel if ck.meas_channel is not None
                else np.full(len(ck.meas_t_ms), ck.channel))  # fmt: skip
    pipeline.measurements = [
        Measurement(int(t), Pose(float(p[0]), float(p[1]), float(p[2])), float(z),
                    _est_from_row(e), int(c))
        for t, p, z, e, c in zip(ck.meas_t_ms, ck.meas_pose, ck.meas_z, ck.meas_est, channels,
                                 strict=True)
    ]
    ingest.applied_by_channel.clear()
    ingest.applied_by_channel.update({int(c): n for c, n in ck.applied_by_channel.items()}
                                     if ck.applied_by_channel else Counter(
                                         int(c) for c in channels))
    pipeline.rejects.clear()  # the Counter every part of the pipeline counts into
    pipeline.rejects.update(ck.rejects)
    pipeline.targets_sent = ck.targets_sent
    pipeline.hold_setpoints = ck.hold_setpoints
    pipeline.applied = ck.applied


def save(path: str | Path, ck: Checkpoint) -> None:
    """Write atomically: a temp file in the same folder, fsync, rename, fsync the folder."""
    path = Path(path)
    header = {
        "format": FORMAT,
        "identity": ck.identity,
        "updates": ck.updates,
        "engagement_state": ck.engagement_state,
        "latch_cleared": ck.latch_cleared,
        "ever_engaged": ck.ever_engaged,
        "rejects": ck.rejects,
        "targets_sent": ck.targets_sent,
        "hold_setpoints": ck.hold_setpoints,
        "applied": ck.applied,
        "saved_unix_s": ck.saved_unix_s,
        "window": None if ck.window is None else [float(v) for v in ck.window],
        "channel": ck.channel,
        "auto_select": ck.auto_select,
        "applied_by_channel": {str(c): n for c, n in (ck.applied_by_channel or {}).items()},
        "others": [{"channel": c, "updates": u, "window": [float(v) for v in w]}
                   for c, u, w, _, _ in ck.others],
    }
    others = {}
    for k, (_, _, _, log_joint, log_absent) in enumerate(ck.others):
        others[f"other{k}_log_joint"] = log_joint
        others[f"other{k}_log_absent"] = np.array(log_absent)
    if ck.meas_channel is not None:
        others["meas_channel"] = ck.meas_channel
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            np.savez(
                f,
                header=np.frombuffer(json.dumps(header).encode(), dtype=np.uint8),
                log_joint=ck.log_joint,
                log_absent=np.array(ck.log_absent),
                meas_t_ms=ck.meas_t_ms,
                meas_pose=ck.meas_pose,
                meas_z=ck.meas_z,
                meas_est=ck.meas_est,
                **others,
            )
            f.flush()
            os.fsync(f.fileno())
    except OSError:
        tmp.unlink(missing_ok=True)  # a full disk leaves no half-written temp file behind
        raise
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def load(path: str | Path) -> Checkpoint:
    """Read and sanity-check a checkpoint file; raises CheckpointError('corrupt', ...)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(bytes(z["header"]).decode())
            if isinstance(header, dict) and header.get("format") != FORMAT:
                arrays = {}
            else:
                arrays = {k: np.array(z[k]) for k in
                          ("log_joint", "log_absent", "meas_t_ms", "meas_pose", "meas_z",
                           "meas_est")}  # fmt: skip
                # The channels (absent from a checkpoint of a single-channel version).
                arrays.update({k: np.array(z[k]) for k in z.files
                               if k.startswith("other") or k == "meas_channel"})
    except (OSError, ValueError, KeyError, EOFError, UnicodeDecodeError) as e:
        raise CheckpointError("corrupt", f"{path}: {type(e).__name__}: {e}") from None
    except Exception as e:  # zipfile.BadZipFile and friends: anything unreadable is corrupt
        raise CheckpointError("corrupt", f"{path}: {type(e).__name__}: {e}") from None
    if not isinstance(header, dict) or "format" not in header:
        raise CheckpointError("corrupt", f"{path}: no format in {header!r:.80}")
    if header["format"] != FORMAT:
        raise CheckpointError("mismatch", f"file format {header['format']!r}, this version "
                                          f"reads {FORMAT}")  # fmt: skip
    lj, la = arrays["log_joint"], arrays["log_absent"]
    m = len(arrays["meas_t_ms"])
    ok = (
        lj.ndim == 2
        and lj.dtype == np.float64
        and la.shape == ()
        and np.all(np.isfinite(lj))
        and not np.isnan(la)
        and abs(float(np.logaddexp(np.logaddexp.reduce(lj.ravel()), la))) < 1e-6
        and arrays["meas_pose"].shape == (m, 3)
        and arrays["meas_z"].shape == (m,)
        and arrays["meas_est"].shape == (m, EST_COLUMNS)
    )
    if not ok:
        raise CheckpointError("corrupt", f"{path}: arrays fail their checks")
    try:
        State(header["engagement_state"])
        others = tuple(_other(arrays, k, o, lj.shape)
                       for k, o in enumerate(header.get("others", [])))  # fmt: skip
        meas_channel = arrays.get("meas_channel")
        if meas_channel is not None and meas_channel.shape != (m,):
            raise ValueError("meas_channel does not match the measurement table")
        return Checkpoint(
            identity=header["identity"],
            log_joint=lj,
            log_absent=float(la),
            updates=int(header["updates"]),
            engagement_state=header["engagement_state"],
            latch_cleared=bool(header["latch_cleared"]),
            ever_engaged=bool(header["ever_engaged"]),
            meas_t_ms=arrays["meas_t_ms"].astype(np.int64),
            meas_pose=arrays["meas_pose"],
            meas_z=arrays["meas_z"],
            meas_est=arrays["meas_est"],
            rejects={str(k): int(v) for k, v in dict(header["rejects"]).items()},
            targets_sent=int(header["targets_sent"]),
            hold_setpoints=int(header["hold_setpoints"]),
            # Written before the flight record was bounded: every applied reading is there.
            applied=int(header.get("applied", len(arrays["meas_t_ms"]))),
            saved_unix_s=float(header["saved_unix_s"]),
            window=_window(header.get("window")),
            channel=int(header.get("channel", 0)),
            auto_select=bool(header.get("auto_select", False)),
            meas_channel=None if meas_channel is None else meas_channel.astype(np.int64),
            others=others,
            applied_by_channel={int(c): int(n) for c, n in
                                dict(header.get("applied_by_channel", {})).items()},
        )
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError("corrupt", f"{path}: header: {type(e).__name__}: {e}") from None


def _other(arrays: dict, k: int, entry: dict, shape: tuple) -> tuple:
    """Another channel's belief from the file; ValueError when it fails the checks."""
    lj, la = arrays[f"other{k}_log_joint"], arrays[f"other{k}_log_absent"]
    if not (lj.shape == shape and lj.dtype == np.float64 and np.all(np.isfinite(lj))
            and la.shape == () and abs(float(np.logaddexp(np.logaddexp.reduce(lj.ravel()),
                                                          la))) < 1e-6):
        raise ValueError(f"the belief of channel {entry.get('channel')!r} fails its checks")
    window = _window(entry["window"])
    if window is None:
        raise ValueError(f"channel {entry.get('channel')!r} has no window")
    return int(entry["channel"]), int(entry["updates"]), window, lj, float(la)


def check(ck: Checkpoint, config: Config) -> None:
    """Raise CheckpointError('mismatch', ...) naming the first difference from ``config``."""
    diff = _first_difference(ck.identity, identity(config))
    if diff:
        raise CheckpointError("mismatch", diff)
    from onboard.belief import HistogramFilter

    shape = HistogramFilter.from_config(config.filter, config.grid_geometry,
                                        config.sensor_for()).shape  # fmt: skip
    if ck.log_joint.shape != shape:
        raise CheckpointError("mismatch", f"belief shape {ck.log_joint.shape} != {shape}")


def _window(value) -> tuple[float, float, float] | None:
    """A header's window: None, or three finite numbers with a positive side (else
    ValueError)."""
    if value is None:
        return None
    w = Window(*(float(v) for v in value))  # its own checks
    return (w.north_m, w.east_m, w.size_m)


def set_aside(path: Path, reason: str) -> Path:
    aside = path.with_name(f"{path.name}.{reason}-{time.strftime('%Y%m%d-%H%M%S')}")
    k = 1
    while aside.exists():
        aside = aside.with_name(f"{aside.name.split('~')[0]}~{k}")
        k += 1
    os.replace(path, aside)
    return aside


def load_for(config: Config, directory: str | Path) -> Checkpoint | None:
    """The mission's checkpoint when it is usable; a bad one is renamed aside, with a message."""
    path = Path(directory) / NAME
    if not path.exists():
        return None
    try:
        ck = load(path)
        check(ck, config)
    except CheckpointError as e:
        aside = set_aside(path, e.reason)
        log.warning("checkpoint %s not used (%s); renamed to %s", path, e, aside.name)
        return None
    return ck


def belief_digest(log_joint: np.ndarray, log_absent: float) -> str:
    """Short fingerprint of a filter state's exact bytes (for logs and tests)."""
    data = np.ascontiguousarray(log_joint, dtype=np.float64).tobytes()
    return hashlib.sha256(data + np.float64(log_absent).tobytes()).hexdigest()[:16]


def resume(pipeline, config: Config, directory: str | Path) -> bool:
    """Restore the mission's checkpoint into ``pipeline`` if there is a usable one."""
    ck = load_for(config, directory)
    if ck is None:
        return False
    restore(pipeline, ck)
    e = pipeline.estimate()
    log.info(
        "resumed mission %s from %s saved %.1f s ago: %d readings, engagement %s, estimate "
        "north %.1f m east %.1f m, 90%% radius %s m, belief sha256 %s", config.mission_id,
        Path(directory) / NAME, time.time() - ck.saved_unix_s, len(ck.meas_t_ms),
        pipeline.engagement.state.value, e.mean_north_m, e.mean_east_m,
        "none" if e.radius90_m is None else f"{e.radius90_m:.1f}",
        belief_digest(ck.log_joint, ck.log_absent),
    )  # fmt: skip
    return True


class Checkpointer:
    """Writes the checkpoint (and the signing timestamp) every ``period_s`` of wall time.

    ``maybe`` only takes the snapshot (a copy of the belief and a few counters); a writer
    thread does the file work, whose fsyncs can take a tenth of a second and must not stall
    the loop that streams targets. ``write`` (at shutdown) writes in the caller's thread.
    """

    def __init__(self, config: Config, directory: str | Path, period_s: float):
        self.config = config
        self.path = Path(directory) / NAME
        self.period_s = period_s
        self._next_s = 0.0
        self.written = 0
        self.errors = 0
        self._slot: tuple | None = None
        self._wake = threading.Condition()
        self._writer: threading.Thread | None = None
        self._closing = False

    def maybe(self, now_s: float, pipeline, signing_timestamp: int | None = None) -> None:
        if now_s < self._next_s:
            return
        self._next_s = now_s + self.period_s
        snapshot = (capture(pipeline, self.config), signing_timestamp)
        with self._wake:
            self._slot = snapshot  # the newest snapshot wins; an unwritten older one is moot
            self._wake.notify()
        if self._writer is None:
            self._writer = threading.Thread(target=self._write_loop, name="checkpoint", daemon=True)
            self._writer.start()

    def _write_loop(self) -> None:
        while True:
            with self._wake:
                while self._slot is None and not self._closing:
                    self._wake.wait()
                if self._slot is None:
                    return
                snapshot, self._slot = self._slot, None
            self._save(*snapshot)

    def write(self, pipeline, signing_timestamp: int | None = None) -> None:
        """The final checkpoint, in the caller's thread; the writer thread ends."""
        with self._wake:
            self._slot = None
            self._closing = True
            self._wake.notify()
        if self._writer is not None:
            self._writer.join(timeout=5.0)  # a snapshot being written finishes first
        self._save(capture(pipeline, self.config), signing_timestamp)

    def _save(self, ck, signing_timestamp: int | None) -> None:
        from onboard.mavlink import signing

        try:
            save(self.path, ck)
            if signing_timestamp is not None:
                signing.write_timestamp(self.path.parent, signing_timestamp)
            self.written += 1
        except OSError as e:  # a full disk must not stop the search; say so, keep trying
            self.errors += 1
            if self.errors in (1, 10) or self.errors % 100 == 0:
                log.error("checkpoint %s not written (%s); %d failures", self.path, e, self.errors)
