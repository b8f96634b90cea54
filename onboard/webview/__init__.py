"""A live view of the search for a browser on the ground (docs/gcs.md#the-live-view).

``LiveView`` serves one small page (``index.html``) and, at ``/state.json``, the newest
``snapshot`` of the pipeline: the searched channel's belief on its grid (as bytes on a log
scale: 0 for a cell at 1e-6 of the peak or less, 255 at the peak), the window, the 90 % credible
region's outline, the track, the estimate, the engagement state and the counters. The page
fetches the state once a second and draws it on a canvas; nothing else runs in the browser and
nothing but the snapshot crosses the network (3 to 12 kB a second, the track being most of it).

The snapshot is made in the pipeline's own loop (``publish``), at most once a second of the
caller's clock, and handed to the server thread whole: the server never touches the pipeline.
"""

from __future__ import annotations

import base64
import json
import logging
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np

from onboard.geo_export import credible_cells, region_rings
from onboard.radio.udp import parse_host_port

log = logging.getLogger("onboard.service")

PAGE = (Path(__file__).parent / "index.html").read_bytes()
TRACK_POINTS = 600  # the newest poses drawn
LOG_FLOOR = 1e-6  # the belief is drawn from this fraction of its peak up


def belief_bytes(belief: np.ndarray) -> bytes:
    """The belief on a log scale, one byte a cell, row-major ``[north, east]``."""
    b = np.asarray(belief, dtype=float)
    peak = b.max()
    if not peak > 0:
        return bytes(b.size)
    with np.errstate(divide="ignore"):
        level = np.log(np.maximum(b / peak, LOG_FLOOR)) / -np.log(LOG_FLOOR) + 1.0
    return np.round(255 * np.clip(level, 0.0, 1.0)).astype(np.uint8).tobytes()


def snapshot(pipeline, seq: int, source: str = "live") -> dict:
    """What the page shows, JSON-ready."""
    ingest = pipeline.ingest
    e = pipeline.estimate()
    w = ingest.belief.window
    belief = ingest.belief.belief
    track = pipeline.trajectory_ne()[-TRACK_POINTS:]
    lat, lon = e.lat_lon(pipeline.config.field.origin)
    rejects = dict(pipeline.rejects)
    return {
        "seq": seq,
        "source": source,
        "mission_id": pipeline.config.mission_id,
        "modality": pipeline.config.sensor.modality,
        "field_m": pipeline.config.field.size_m,
        "window": {"north_m": w.north_m, "east_m": w.east_m, "size_m": w.size_m},
        "n": int(belief.shape[0]),
        "belief_b64": base64.b64encode(belief_bytes(belief)).decode(),
        "region90": [r.round(2).tolist() for r in region_rings(credible_cells(belief, 0.9), w)],
        "track": np.round(track, 2).tolist(),
        "estimate": {"north_m": e.mean_north_m, "east_m": e.mean_east_m, "lat_deg": lat,
                     "lon_deg": lon, "radius90_m": e.radius90_m, "status": e.status,
                     "p_outside": e.p_outside, "p_absent": e.p_absent},
        "engagement": pipeline.engagement.state.value,
        "paused": pipeline.authority.paused,
        "channel": ingest.selected,
        "channels": sorted(ingest.beliefs),
        "readings": pipeline.applied,
        "targets_sent": pipeline.targets_sent,
        "rejects": sum(rejects.values()),
        "top_rejects": dict(sorted(rejects.items(), key=lambda kv: -kv[1])[:5]),
    }


class LiveView:
    """The page and its state on ``listen`` (``HOST:PORT``; port 0 picks one): ``publish``
    from the pipeline's loop, ``stop`` at the end."""

    def __init__(self, listen: str):
        host, port = parse_host_port(listen)
        self._state = b"{}"
        self._lock = threading.Lock()
        self.seq = 0
        self._next_s = -np.inf
        view = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, fmt, *args):
                log.debug("live view %s: " + fmt, self.client_address[0], *args)

            def do_GET(self):  # noqa: N802 - the name http.server calls
                path = self.path.split("?", 1)[0]
                if path in ("/", "/index.html"):
                    body, kind = PAGE, "text/html; charset=utf-8"
                elif path == "/state.json":
                    with view._lock:
                        body = view._state
                    kind = "application/json"
                else:
                    self.send_error(404)
                    return
                self.send_response(200)
                self.send_header("Content-Type", kind)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

        self._server = ThreadingHTTPServer((host, port), Handler)
        self._server.daemon_threads = True
        self.address = self._server.server_address[:2]
        self._thread = threading.Thread(target=self._server.serve_forever,
                                        name=f"live-view[{listen}]", daemon=True)  # fmt: skip

    @property
    def url(self) -> str:
        return f"http://{self.address[0]}:{self.address[1]}/"

    def start(self) -> LiveView:
        self._thread.start()
        return self

    def publish(self, pipeline, now_s: float, source: str = "live", force: bool = False) -> None:
        """A new snapshot, at most once a second of ``now_s`` (unless ``force``)."""
        if not force and now_s < self._next_s:
            return
        self._next_s = now_s + 1.0
        self.seq += 1
        state = json.dumps(snapshot(pipeline, self.seq, source), allow_nan=False).encode()
        with self._lock:
            self._state = state

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()
