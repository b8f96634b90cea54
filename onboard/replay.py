"""The service's pipeline over a recorded .tlog: the same code, fed from a file.

pymavlink's ``mavlink_connection`` opens a .tlog behind the same receive call as a live link, and
each message carries the local time it was logged at (``msg._timestamp``). The replay hands every
message to ``Pipeline.on_mavlink`` with that time and ticks the pipeline after it, with commanding
off (nothing is sent) and readings accepted from any source: the service logs its UDP readings
as DEBUG_VECT from its own component, a MAVProxy log has them from the payload component.

Determinism: the belief depends only on the messages and their order (each reading is matched to
the pose history by its own vehicle timestamp), and the service logs every message in the order
its pipeline processed it, readings as the float32 values it applied. Replaying a service's
tlog with the configuration it flew (``config.yaml`` beside the tlog, used by default)
reproduces its final belief bit for bit. With another configuration (sigma, grid, provider) the
same flight is reprocessed.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from onboard.config import Config
from onboard.engagement import State
from onboard.loop import drive, tlog_events
from onboard.pipeline import Pipeline

log = logging.getLogger("onboard.replay")

TARGET_TYPES = ("SET_POSITION_TARGET_GLOBAL_INT", "SET_POSITION_TARGET_LOCAL_NED")


@dataclass
class Sample:
    """The estimate after one applied reading; ``t_s`` is vehicle time since boot."""

    t_s: float
    north_m: float
    east_m: float
    radius90_m: float | None
    entropy_nats: float
    p_outside: float = 0.0
    p_absent: float = 0.0


@dataclass
class ReplayResult:
    pipeline: Pipeline
    files: list[Path]
    messages: int = 0
    bad_data: int = 0
    targets_logged: int = 0  # position targets our component sent while engaged
    engaged_ms: int | None = None
    last_ms: int | None = None
    track_ne: list[tuple[float, float]] = field(default_factory=list)  # every position
    samples: list[Sample] = field(default_factory=list)

    @property
    def flight_s(self) -> float | None:
        if self.engaged_ms is None or self.last_ms is None:
            return None
        return (self.last_ms - self.engaged_ms) / 1000.0

    def summary(self, emitter_ne: tuple[float, float] | None = None) -> dict:
        """The demo's ``--json`` fields, where the log tells them."""
        p = self.pipeline
        e = p.estimate()
        out = {
            "modality": p.config.sensor.modality,
            "estimate_ned": [e.mean_north_m, e.mean_east_m],
            "estimate_lat_lon_deg": list(e.lat_lon(p.config.field.origin)),
            "window": asdict(p.ingest.belief.window),
            "radius90_m": e.radius90_m,
            "p_outside": e.p_outside,
            "p_absent": e.p_absent,
            "status": e.status,
            "channel": p.ingest.selected,
            "channels": p.channel_summaries(),
            "flight_s": self.flight_s,
            "measurements": p.applied,
            "targets_sent": self.targets_logged,
        }
        if emitter_ne is not None:
            out["target_ned"] = [float(emitter_ne[0]), float(emitter_ne[1])]
            n, e_ = emitter_ne
            out["error_m"] = math.hypot(e.mean_north_m - n, e.mean_east_m - e_)
        out["entropy_nats"] = e.entropy_nats
        out["rejects"] = dict(p.rejects)
        out["messages"] = self.messages
        out["files"] = [str(f) for f in self.files]
        return out


def config_beside(path: str | Path) -> Path | None:
    """The ``config.yaml`` the service wrote beside its tlog, if any."""
    c = Path(path).parent / "config.yaml"
    return c if c.is_file() else None


def replay(
    paths: list[str | Path],
    config: Config,
    realtime: bool = False,
    max_sleep_s: float = 5.0,
    view=None,
) -> ReplayResult:
    """Run the pipeline over one or more tlogs, in the order given (a resumed flight's files
    in sequence); ``realtime`` paces the messages by their logged times (gaps capped);
    ``view`` (a ``LiveView``) is shown the pipeline once a second of log time."""
    pipeline = Pipeline(config)  # nothing to send to: what it would send is dropped
    files = [Path(p) for p in paths]
    result = ReplayResult(pipeline, files)
    recorder = _Recorder(result, (config.mavlink.system_id, config.mavlink.component_id))

    def after(kind: str, payload, t: float) -> None:
        recorder(kind, payload, t)
        if view is not None and kind == "tick":
            view.publish(pipeline, t, source="replay")

    drive(pipeline, tlog_events(files, realtime, max_sleep_s), after=after)
    if view is not None:
        view.publish(pipeline, math.inf, source="replay", force=True)
    return result


class _Recorder:
    """What a replay reports beyond the pipeline's state: after each message and its tick, the
    engagement time, the targets the service logged while engaged, the track, the estimates."""

    def __init__(self, result: ReplayResult, own: tuple[int, int]):
        self.result = result
        self.own = own
        self._msg = None
        self._n_before = 0
        self._pos_before = None

    def __call__(self, kind: str, payload, t: float) -> None:
        r, p = self.result, self.result.pipeline
        if kind == "mav":
            self._msg = payload
            r.messages += 1
            if payload.get_type() == "BAD_DATA":
                r.bad_data += 1
            return
        msg, self._msg = self._msg, None
        if msg is None:
            return
        if p.engagement.state == State.ENGAGED and r.engaged_ms is None:
            r.engaged_ms = p.vehicle.clock.now_ms(t)
        if msg.get_type() in TARGET_TYPES and (
            (msg.get_srcSystem(), msg.get_srcComponent()) == self.own
            and p.engagement.state == State.ENGAGED
        ):
            r.targets_logged += 1
        last = p.vehicle.positions.last_ms
        if last is not None and last != self._pos_before:
            self._pos_before = last
            n, e, _ = p.vehicle.positions.last()
            r.track_ne.append((n, e))
            r.last_ms = last if r.last_ms is None else max(r.last_ms, last)
        new = p.applied - self._n_before
        for m in (p.measurements[-new:] if new > 0 else []):
            est = m.estimate
            r.samples.append(Sample(m.time_boot_ms / 1000.0, est.mean_north_m, est.mean_east_m,
                                    est.radius90_m, est.entropy_nats, est.p_outside,
                                    est.p_absent))  # fmt: skip
        self._n_before = p.applied


def write_report(
    result: ReplayResult, directory: str | Path, emitter_ne: tuple[float, float] | None = None
) -> list[Path]:
    """PNGs (trajectory over the final belief; entropy and 90 % radius over time; error over
    time when the emitter is known) and ``summary.md``; returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from onboard.plots import plot_trajectory

    out = Path(directory)
    grid_origin = result.pipeline.config.field.origin
    out.mkdir(parents=True, exist_ok=True)
    p = result.pipeline
    grid = p.grid
    written = []
    track = np.asarray(result.track_ne, dtype=float).reshape(-1, 2)
    if len(track) == 0:
        track = p.trajectory_ne()
    traj = out / "trajectory.png"
    if len(track):
        plot_trajectory(p.filter.belief, grid, track[:, 0], track[:, 1], traj, target_ne=emitter_ne,
                        title=f"{p.config.sensor.modality} replay: final belief",
                        window=p.ingest.belief.window)  # fmt: skip
        written.append(traj)
    t = np.array([s.t_s for s in result.samples])
    if len(t):
        fig, ax1 = plt.subplots(figsize=(7, 3.5))
        ax1.plot(t, [s.entropy_nats for s in result.samples], "b-", label="entropy (nats)")
        ax1.set_xlabel("vehicle time (s)")
        ax1.set_ylabel("entropy (nats)", color="b")
        ax2 = ax1.twinx()
        ax2.plot(t, [np.nan if s.radius90_m is None else s.radius90_m for s in result.samples],
                 "r-", label="90 % radius (m)")
        ax2.set_ylabel("90 % radius (m)", color="r")
        ax1.set_title("belief over time")
        fig.tight_layout()
        path = out / "entropy_radius.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)
        if emitter_ne is not None:
            err = [math.hypot(s.north_m - emitter_ne[0], s.east_m - emitter_ne[1])
                   for s in result.samples]  # fmt: skip
            fig, ax = plt.subplots(figsize=(7, 3.5))
            ax.plot(t, err, "k-")
            ax.set_xlabel("vehicle time (s)")
            ax.set_ylabel("error of the mean (m)")
            ax.set_title("estimate error over time")
            fig.tight_layout()
            path = out / "error.png"
            fig.savefig(path, dpi=90)
            plt.close(fig)
            written.append(path)
    s = result.summary(emitter_ne)
    lines = [
        "# Flight replay",
        "",
        f"- logs: {', '.join(f'`{f}`' for f in s['files'])}",
        f"- modality: {s['modality']}; {s['messages']} messages, {s['measurements']} readings "
        f"applied, {s['targets_sent']} position targets logged while engaged",
        "- search time after engagement: "
        + (f"{s['flight_s']:.1f} s" if s["flight_s"] is not None else "never engaged"),
        f"- final estimate: {result.pipeline.estimate().describe(grid_origin)}, entropy "
        f"{s['entropy_nats']:.2f} nats",
    ]
    if emitter_ne is not None:
        lines.append(f"- emitter: north {emitter_ne[0]:.1f} m, east {emitter_ne[1]:.1f} m; "
                     f"error {s['error_m']:.1f} m")  # fmt: skip
    rejects = ", ".join(f"{k} {v}" for k, v in sorted(s["rejects"].items())) or "none"
    lines += [f"- rejects: {rejects}", ""]
    lines += [f"![{f.stem}]({f.name})" for f in written]
    md = out / "summary.md"
    md.write_text("\n".join(lines) + "\n")
    written.append(md)
    return written
