"""The live service: threads own the sockets, one loop runs the pipeline.

- a ``MavlinkLink`` thread owns the autopilot connection (receive, send, heartbeat);
- a ``UdpRadioSource`` thread receives local radio datagrams;
- the main loop (``onboard.loop.drive``, the same loop a replay runs) takes their events from
  ``onboard.loop.LiveEvents`` (the vehicle's messages first, then the radio's, each in arrival
  order), feeds the ``Pipeline`` and ticks it; it alone touches the belief.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import multiprocessing.connection
import os
import signal
import threading
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path

import numpy as np
import yaml

from onboard import checkpoint
from onboard.config import Config
from onboard.geo_export import MissionView, export
from onboard.loop import LiveEvents, drive
from onboard.mavlink import signing
from onboard.mavlink.codec import mavlink
from onboard.mavlink.link import MavlinkLink
from onboard.mavlink.tlog import TlogWriter
from onboard.pipeline import Pipeline, params, timed_plan
from onboard.pipeline.plans import PlannerCache
from onboard.radio import inputs as radio_inputs
from onboard.radio.udp import UdpRadioSource
from onboard.webview import LiveView

log = logging.getLogger("onboard.service")


def build_mapper(config: Config):
    """The configured map provider; network maps fall back to exact ones, with a message."""
    from onboard.mappers import mapper_for

    return mapper_for(config, fallback=True)


def build_planner(config: Config, mapper):
    """The configured planner; ``default`` is the best measured one for the modality."""
    from onboard import planning

    name = config.planner.name
    if name == "default":
        name = planning.DEFAULT_PLANNER[config.sensor.modality]
    return planning.make_planner(name, config.grid_geometry, config.sensor_for(), mapper)


# Wall seconds between writes of the mission's mission.kml and mission.geojson.
EXPORT_PERIOD_S = 10.0

_WORKER: dict = {}


def _exit_with_parent() -> None:
    """End this worker process when the service that spawned it dies: a service killed
    outright (``kill -9``, the out-of-memory killer) never shuts its pool down, and its worker
    would otherwise wait on the pool's queue for good, networks loaded, one more at every
    restart."""
    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        multiprocessing.connection.wait([parent.sentinel])
        os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _init_planning_worker(config: Config) -> None:
    _exit_with_parent()
    # Ctrl-C reaches the whole process group; the service shuts this worker down itself, so it
    # must not die on the signal with a traceback of its own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(
        level=config.logging.level,
        format="%(asctime)s %(levelname)s %(name)s[planner]: %(message)s",
    )
    # One thread for every BLAS (scipy ships its own OpenBLAS): with two, L-BFGS-B in the
    # ergodic planner ran 25 times slower on a 2-core machine. The networks' ONNX Runtime
    # sessions run on one thread of their own.
    import scipy.optimize  # noqa: F401  (load scipy's BLAS before limiting it)
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    mapper = build_mapper(config)
    _WORKER["planner"] = build_planner(config, mapper)
    _WORKER["planners"] = PlannerCache(config, _WORKER["planner"])
    _WORKER["names"] = (mapper.name, _WORKER["planner"].name)


def _describe_worker() -> tuple[str, str]:
    return _WORKER["names"]


def _worker_rss_mb() -> float:
    return _max_rss_mb()


def _max_rss_mb() -> float:
    """Peak resident memory of this process, MB (Linux reports kB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _plan_in_worker(belief, pose, size_m: float):
    """A plan on a window of side ``size_m`` (``PlannerCache``)."""
    return timed_plan(_WORKER["planners"](size_m), belief, pose)


class Service:
    """Runs one mission until ``stop()`` (or SIGTERM via the command line).

    Maps and planning run in a worker process: they hold the interpreter for tens of
    milliseconds at a time, which would otherwise delay the loop that streams targets (PX4
    leaves OFFBOARD after a second without them) and judges staleness.
    """

    def __init__(self, config: Config, log_dir: str | Path | None = None, resume: bool = True):
        self.log_dir = Path(log_dir or config.logging.log_dir) / config.mission_id
        self.log_dir.mkdir(parents=True, exist_ok=True)
        # Parameters a ground station set in an earlier run of the mission, on top of the file.
        self._saved_params = params.load_saved(self.log_dir)
        config, skipped = params.apply_saved(config, self._saved_params)
        for reason in skipped:
            log.warning("a saved parameter is not applied: %s", reason)
        if self._saved_params:
            log.info("parameters set from the ground station: %s (%s)", self._saved_params,
                     self.log_dir / params.SAVED)  # fmt: skip
        self.config = config
        # The configuration flown, beside the tlog: ``onboard replay`` reads it by default.
        plain = json.loads(json.dumps(asdict(config)))  # tuples as lists, for safe_dump
        (self.log_dir / "config.yaml").write_text(yaml.safe_dump(plain, sort_keys=False))
        self._queue = LiveEvents()
        self._stop = threading.Event()
        self._disk_faults_said: set[str] = set()
        self._link_rejects_taken: Counter[str] = Counter()
        self._planning = ProcessPoolExecutor(
            max_workers=1, mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_planning_worker, initargs=(config,),
        )  # fmt: skip
        try:
            maps_name, planner_name = self._planning.submit(_describe_worker).result(timeout=120)
        except Exception as e:
            self._planning.shutdown(wait=False, cancel_futures=True)
            raise ValueError(f"the planning worker did not start: {e}") from None
        log.info(
            "mission %s: %s sensor, %s maps (%s), planner %s", config.mission_id,
            config.sensor.modality, maps_name, config.maps.metric, planner_name,
        )  # fmt: skip
        try:
            self.link = MavlinkLink(
                config.mavlink.connection,
                on_message=lambda msg, t: self._put(("mav", msg, t)),
                source_system=config.mavlink.system_id,
                source_component=config.mavlink.component_id,
                heartbeat_hz=config.mavlink.heartbeat_hz,
                setup=self._signing_setup(),
            )
        except (OSError, ValueError) as e:
            self._planning.shutdown(wait=False, cancel_futures=True)
            raise ValueError(
                f"cannot open mavlink.connection {config.mavlink.connection!r}: {e} "
                "(is the autopilot, or the router in front of it, running there?)"
            ) from None
        self.tlog = None
        if config.logging.tlog:
            stamp = time.strftime("%Y%m%d-%H%M%S")
            self.tlog = TlogWriter(self.log_dir / f"flight-{stamp}.tlog")
            log.info("telemetry log: %s", self.tlog.path)
        self.link.tlog = self.tlog
        self.pipeline = Pipeline(
            config, send=self._send, tlog=self.tlog,
            plan_submit=lambda b, p, size: self._planning.submit(_plan_in_worker, b, p, size),
        )  # fmt: skip
        self.pipeline.params.changed = dict(self._saved_params)
        self.pipeline.params.persist = lambda values: params.save(self.log_dir, values)
        if not resume and (self.log_dir / checkpoint.NAME).exists():
            aside = checkpoint.set_aside(self.log_dir / checkpoint.NAME, "fresh")
            log.info("fresh start: previous checkpoint renamed to %s", aside.name)
        self.resumed = checkpoint.resume(self.pipeline, config, self.log_dir)
        self._targets_before = self.pipeline.targets_sent  # by the runs this one resumes
        self.checkpointer = checkpoint.Checkpointer(
            config, self.log_dir, config.logging.checkpoint_period_s
        )
        self.radio = None
        if config.radio.udp_listen:
            self.radio = UdpRadioSource(
                config.radio.udp_listen, on_datagram=lambda d, t: self._put(("udp", d, t))
            )
            log.info("radio input: udp %s:%d", *self.radio.address)
        self.sources: list = []  # the front ends' threads, started with the link
        self._next_export_s = -np.inf
        self._export_failed = False
        self.view = None  # the live view, bound when the service runs

    def _start_inputs(self) -> None:
        """A thread for each front end of ``radio.inputs`` that needs one; an input that cannot
        start (its port taken, say) is said and skipped: the others still fly."""
        for index, inp in enumerate(self.config.radio.inputs):
            def put(data: bytes, t: float, index=index) -> None:
                self._put(("radio", (index, data), t))

            try:
                source = radio_inputs.start_source(inp, put)
            except (OSError, ValueError) as e:
                log.error("radio input %s did not start: %s", radio_inputs.describe(inp), e)
                self.pipeline.out.statustext(f"emitter search: radio input {index} failed"[:50],
                                             mavlink.MAV_SEVERITY_ERROR)  # fmt: skip
                continue
            if source is not None:
                self.sources.append(source)
            log.info("radio input %d: %s", index, radio_inputs.describe(inp))

    def _signing_setup(self):
        """The link's setup hook for MAVLink 2 signing, or None when signing is off."""
        key_file = self.config.mavlink.signing_key_file
        if not key_file:
            return None
        key = signing.load_key(key_file)
        start = signing.initial_timestamp(signing.read_timestamp(self.log_dir), time.time())
        log.info("MAVLink 2 signing on (key %s); unsigned messages are rejected", key_file)
        return lambda conn: signing.apply(conn.mav, key, start)

    def _signing_timestamp(self) -> int | None:
        if not self.config.mavlink.signing_key_file:
            return None
        return int(self.link.conn.mav.signing.timestamp)

    def _put(self, event) -> None:
        self._queue.put(event)

    @property
    def dropped_events(self) -> int:
        """Events lost because a lane of the queue was full."""
        return self._queue.dropped

    @property
    def max_tick_gap_ms(self) -> float:
        return self._queue.max_tick_gap_ms

    def _send(self, msg, **kw) -> None:
        self.link.send(msg, **kw)

    def stop(self) -> None:
        self._stop.set()

    def _events(self, deadline: float | None):
        """The live source for ``onboard.loop.drive`` (``LiveEvents``)."""
        return self._queue.events(self._stop, deadline)

    def _after(self, kind: str, _payload, _t: float) -> None:
        if kind == "tick":
            self._take_link_rejects()
            self.checkpointer.maybe(time.monotonic(), self.pipeline, self._signing_timestamp())
            self._report_disk_faults()
            self._maybe_export(time.monotonic())
            self._publish(time.monotonic())

    def _start_view(self) -> None:
        listen = self.config.web.listen
        if not listen:
            return
        try:
            self.view = LiveView(listen).start()
            log.info("live view: %s", self.view.url)
        except OSError as e:  # its port taken: the search flies without it
            log.error("live view on %s did not start: %s", listen, e)

    def _publish(self, now_s: float, force: bool = False) -> None:
        if self.view is None:
            return
        try:
            self.view.publish(self.pipeline, now_s, force=force)
        except ValueError as e:  # a number JSON cannot carry: say it, keep flying
            log.warning("live view not updated: %s", e)

    def _maybe_export(self, now_s: float, force: bool = False) -> None:
        """The mission on a map (``onboard.geo_export``) in its folder, every
        ``EXPORT_PERIOD_S`` of wall time and at the end; a disk that refuses is logged once."""
        if not force and now_s < self._next_export_s:
            return
        self._next_export_s = now_s + EXPORT_PERIOD_S
        try:
            export(MissionView.of(self.pipeline), self.log_dir)
        except OSError as e:
            if not self._export_failed:
                log.error("mission.kml / mission.geojson not written: %s", e)
            self._export_failed = True

    def _take_link_rejects(self) -> None:
        """What the link thread could not parse or verify it counts instead of queueing; the
        counts join the pipeline's rejects here."""
        for key, total in (("mavlink.bad_data", self.link.bad_data),
                           ("mavlink.bad_signature", self.link.bad_signature)):
            new = total - self._link_rejects_taken[key]
            if new:
                self.pipeline.rejects[key] += new
                self._link_rejects_taken[key] = total

    def _report_disk_faults(self) -> None:
        """A log or checkpoint that cannot be written is said once to the ground station; the
        search goes on without it."""
        faults = []
        if self.tlog is not None and self.tlog.error is not None:
            faults.append(("tlog", f"log: {self.tlog.error.strerror or self.tlog.error}"))
        if self.checkpointer.errors:
            faults.append(("checkpoint", "checkpoint not written"))
        for what, text in faults:
            if what not in self._disk_faults_said:
                self._disk_faults_said.add(what)
                self.pipeline.out.statustext(f"emitter search: {text}"[:50],
                                             mavlink.MAV_SEVERITY_ERROR)  # fmt: skip

    def run(self, duration_s: float | None = None) -> dict:
        self.link.start()
        if self.radio is not None:
            self.radio.start()
        self._start_inputs()
        self._start_view()
        deadline = None if duration_s is None else time.monotonic() + duration_s
        p = self.pipeline
        try:
            drive(p, self._events(deadline), after=self._after)
        finally:
            self.link.stop()
            if self.radio is not None:
                self.radio.stop()
            for source in self.sources:
                source.stop()
            if self.view is not None:
                self.view.stop()
            self.link.join(timeout=2)
            self._take_link_rejects()
            try:
                self.worker_rss_mb = self._planning.submit(_worker_rss_mb).result(timeout=5)
            except Exception:
                self.worker_rss_mb = None
            self._planning.shutdown(wait=False, cancel_futures=True)
            if self.tlog is not None:
                self.tlog.close()
            self.checkpointer.write(p, self._signing_timestamp())
            self._maybe_export(time.monotonic(), force=True)
            summary = self.summary()
            np.save(self.log_dir / "belief.npy", self.pipeline.filter.belief)
            (self.log_dir / "summary.json").write_text(json.dumps(summary, indent=1))
            final = self.pipeline.estimate().describe(self.config.field.origin)
            log.info("stopped: %s; %s", final, json.dumps(
                {k: summary[k] for k in ("measurements", "targets_sent")}))
        return summary

    def summary(self) -> dict:
        p = self.pipeline
        e = p.estimate()
        return {
            "modality": self.config.sensor.modality,
            "estimate_ned": [e.mean_north_m, e.mean_east_m],
            "estimate_lat_lon_deg": list(e.lat_lon(self.config.field.origin)),
            "channel": p.ingest.selected,
            "channels": p.channel_summaries(),
            "clocks": p.ingest.clocks.describe(),
            "clock_sigma_ms_median": (float(np.median(p.ingest.clock_sigma_ms))
                                      if p.ingest.clock_sigma_ms else None),
            "window": asdict(p.ingest.belief.window),
            "radius90_m": e.radius90_m,
            "position_sigma_m": e.position_sigma_m,
            "p_outside": e.p_outside,
            "p_absent": e.p_absent,
            "status": e.status,
            "entropy_nats": e.entropy_nats,
            "measurements": p.applied,
            # Written to the link (earlier runs of the mission included); the rest were
            # dropped as stale or made under an ended state, or were still queued at the end.
            "targets_sent": self._targets_before + self.link.written["target"],
            "targets_expired": self.link.expired["target"],
            "hold_setpoints": p.hold_setpoints,
            "engagement": p.engagement.state.value,
            "rejects": dict(p.rejects),
            "dropped_events": self.dropped_events,
            "max_tick_gap_ms": self.max_tick_gap_ms,
            "loop_pauses": self._queue.pauses,
            "rss_mb": {"service": _max_rss_mb(), "planner": getattr(self, "worker_rss_mb", None)},
            "plan_ms_median": float(np.median(p.plan_times_ms)) if p.plan_times_ms else None,
            "resumed": self.resumed,
            "checkpoints_written": self.checkpointer.written,
            "checkpoint_errors": self.checkpointer.errors,
            "clock_resets": p.vehicle.clock.resets,
            "tlog_error": None if self.tlog is None or self.tlog.error is None
            else str(self.tlog.error),
            "trajectory_ne": p.trajectory_ne().tolist(),
            "first_reading_ms": p.measurements[0].time_boot_ms if p.measurements else None,
            "last_reading_ms": p.measurements[-1].time_boot_ms if p.measurements else None,
            "estimate": asdict(e),
            "tlog": str(self.tlog.path) if self.tlog else None,
        }
