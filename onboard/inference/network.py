"""A shipped network as data: its ONNX graph on ONNX Runtime, and numpy around it.

A network package (``.npz``, written by ``onboard export-networks``; ``docs/networks.md``):

- ``meta``: JSON: ``kind`` ("map" | "coef"), ``modality``, ``metric``, ``fourier_order``,
  ``grid`` {size_m, n, headings}, ``sensor`` (``Sensor.params()``), ``features`` (input
  normalisation), ``canonical``, ``q_step``, ``output`` ("map" | "vector" | "se2_full"),
  ``map_shape``, ``checkpoint`` (the training checkpoint's name and SHA-256).
- ``graph_1``: the ONNX graph (bytes) on one belief's features ``(1, C, n, n)``; ``graph_8``
  on a batch of eight (the eight D4 views), for a network not trained on canonical beliefs.
- ``perm`` ``(8, n^2)``: ``(g_e . b).ravel() == b.ravel()[perm[e]]`` for the eight elements of
  the field's symmetry group D4 (rotations and reflections of the square); ``score``
  ``(8, n^2)``: the canonical element of a belief is ``argmax(score @ b.ravel())``.
- ``index``, ``gain``, ``offset`` ``(8, L)``: the output for a belief moved by ``g_e``, moved
  back and denormalised in one gather and one multiply-add: ``y.ravel()[index[e]] * gain[e] +
  offset[e]`` (maps: the gather only). For ``output == "se2_full"`` the gather reads
  ``[s y, -s y, 0]`` (``scale`` s) and gives the complex SE(2) array (re, im interleaved).

Running: a canonical network sees the belief in its canonical orientation, once; any other runs
once as it is (``symmetry="none"``) or on all eight views, averaged (``"d4"``: log-maps averaged
then normalised, coefficient vectors averaged).
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import numpy as np

from onboard.geometry import Grid
from onboard.inference.coefs import from_vector
from onboard.inference.features import belief_features
from onboard.sensors import Sensor

log = logging.getLogger(__name__)

NETWORKS_DIR = Path(__file__).resolve().parent.parent / "networks"
SYMMETRIES = ("none", "d4")
PACKAGE_FORMAT = 1
# Above this, float32's exp is good to about an ulp (1e-7 relative); the network's log-map is
# float32 itself, so good only to |log q| times 6e-8: a float64 exp of it buys nothing. Below,
# float32 underflows (its smallest normal is exp(-87.3)); the peaky Fisher maps get there.
EXP32_MIN = -87.0


class NetworkMismatch(ValueError):
    """A network package was made for another grid, sensor, metric or Fourier order."""


class NonFiniteOutput(ValueError):
    """A network's output on one belief is not finite (NaN or infinite), so neither is the map
    or the coefficient vector made from it. Checked on a sum, so it costs a scalar."""


def network_path(modality: str, metric: str, kind: str, folder: str | Path | None = None) -> Path:
    return Path(folder or NETWORKS_DIR) / f"{modality}_{metric}_{kind}.npz"


def grid_params(grid: Grid) -> dict:
    return {"size_m": float(grid.size_m), "n": int(grid.n), "headings": int(grid.headings)}


def mismatches(stored: dict, grid: Grid, sensor: Sensor, metric: str | None = None,
               fourier_order: int | None = None, any_size: bool = False) -> list[str]:
    """Every grid / sensor / metric / order field where ``stored`` (a checkpoint's or a
    package's description) differs from what is wanted, as readable lines. ``any_size``: the
    field's side in metres may differ (the maps are functions of the belief over cells, the
    same at every scale; docs/conventions.md §4)."""
    wanted = grid_params(grid)
    if any_size:
        wanted["size_m"] = stored["grid"].get("size_m")
    problems = _diff("grid", stored["grid"], wanted)
    problems += _diff("sensor", stored["sensor"], sensor.params())
    if metric is not None and stored["metric"] != metric:
        problems.append(f"metric: network has {stored['metric']!r}, wanted {metric!r}")
    if (fourier_order is not None and stored["kind"] == "coef"
            and stored["fourier_order"] != fourier_order):  # fmt: skip
        problems.append(f"fourier order: network has {stored['fourier_order']!r}, "
                        f"configuration has {fourier_order!r}")  # fmt: skip
    return problems


def _diff(name: str, stored: dict, wanted: dict) -> list[str]:
    return [
        f"{name}.{k}: network has {stored.get(k)!r}, configuration has {wanted.get(k)!r}"
        for k in sorted(set(stored) | set(wanted))
        if stored.get(k) != wanted.get(k)
    ]


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def distribution(log_q: np.ndarray) -> np.ndarray:
    """Float32 log-probabilities (any shape) -> the float64 distribution they stand for, summing
    to one (exp in float32 where no entry is below ``EXP32_MIN``, else in float64)."""
    if float(log_q.min()) > EXP32_MIN:
        q = np.exp(log_q.astype(np.float32, copy=False)).astype(np.float64)
    else:
        q = np.exp(log_q.astype(np.float64))
    total = q.sum()
    if not (np.isfinite(total) and total > 0):
        raise NonFiniteOutput(f"log-probabilities without a finite positive total ({total})")
    q /= total
    return q


def _session(graph: bytes):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.log_severity_level = 3  # errors only
    return ort.InferenceSession(graph, options, providers=["CPUExecutionProvider"])


class GraphNetwork:
    """A loaded network package: numpy belief in, numpy map or coefficients out.

    Maps come back as float64 distributions ``(n, n)`` / ``(n, n, H)``; coefficients as the
    basis' own array (cosine ``(K+1, K+1)`` real; SE(2) ``(2K+1, 2K+1, K)`` complex). Each
    graph runs in an ONNX Runtime session on one thread, operators in sequence.
    """

    runtime = "onnx"

    def __init__(self, path: str | Path, grid: Grid, sensor: Sensor, metric: str | None = None,
                 fourier_order: int | None = None, symmetry: str = "none"):
        if symmetry not in SYMMETRIES:
            raise ValueError(f"symmetry must be one of {SYMMETRIES}, got {symmetry!r}")
        self.source = str(path)
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"network package {self.source!r} does not exist "
                                    "(write it with `onboard export-networks`)")  # fmt: skip
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
            meta = json.loads(str(data["meta"]))
        except (OSError, ValueError, KeyError) as e:
            raise NetworkMismatch(f"{self.source} is not a network package ({e})") from None
        if meta.get("format") != PACKAGE_FORMAT:
            raise NetworkMismatch(f"{self.source}: package format {meta.get('format')!r}, "
                                  f"this service reads {PACKAGE_FORMAT}")  # fmt: skip
        problems = mismatches(meta, grid, sensor, metric, fourier_order, any_size=True)
        if problems:
            raise NetworkMismatch(f"{self.source} does not match the configuration: "
                                  + "; ".join(problems))  # fmt: skip
        self.meta = meta
        self.kind = meta["kind"]
        self.modality = meta["modality"]
        self.metric = meta["metric"]
        self.order = int(meta["fourier_order"])
        self.q_step = int(meta["q_step"])
        self.canonical = bool(meta["canonical"])
        self.output = meta["output"]
        self.map_shape = tuple(meta["map_shape"])
        self.n = int(meta["grid"]["n"])
        # The bases' functions carry 1 / L (docs/conventions.md §5): a map's coefficients on a
        # field of side L are those on the network's field times L_network / L.
        self.coefficient_scale = float(meta["grid"]["size_m"]) / float(grid.size_m)
        f = meta["features"]
        self._features = (float(f["log_clip"]), float(f["log_scale"]),
                          bool(f.get("residual", False)), bool(f.get("residual_linear", False)))
        self.symmetry = symmetry
        # A canonical network is exactly equivariant already: "d4" runs it once too.
        self._views = symmetry == "d4" and not self.canonical
        if self._views and "graph_8" not in data:
            raise NetworkMismatch(f"{self.source} has no graph for the eight D4 views")
        self._graph = _session(bytes(data["graph_8" if self._views else "graph_1"]))
        self._perm = data["perm"]
        self._score = data["score"]
        self._index = data["index"]
        self._gain = data.get("gain")
        self._offset = data.get("offset")
        self._scale = float(data["scale"]) if "scale" in data else None
        self._outputs = ["y"]
        self._identity = 0  # ELEMENTS[0] is the identity

    # -- inference -------------------------------------------------------------------------

    def _belief(self, belief: np.ndarray) -> np.ndarray:
        b = np.array(belief, dtype=np.float32)
        if b.shape != (self.n, self.n):
            raise ValueError(f"belief must have shape ({self.n}, {self.n}), got {b.shape}")
        return b

    def _run(self, x: np.ndarray) -> np.ndarray:
        return self._graph.run(self._outputs, {"x": x})[0]

    def _moved_back(self, y: np.ndarray, e: int) -> np.ndarray:
        """One flat output for a belief moved by element ``e``, moved back, denormalised."""
        if self.output == "se2_full":
            signed = np.empty(2 * y.size + 1)
            np.multiply(y, self._scale, out=signed[: y.size])
            np.multiply(y, -self._scale, out=signed[y.size : 2 * y.size])
            signed[-1] = 0.0
            return signed[self._index[e]]
        out = y.reshape(-1)[self._index[e]]
        if self._gain is not None:
            out = out * self._gain[e] + self._offset[e]
        return out

    def raw(self, belief: np.ndarray) -> np.ndarray:
        """The denormalised flat output (log-map, or coefficient vector; for ``se2_full`` the
        interleaved complex array) in the belief's own orientation."""
        b = self._belief(belief)
        flat = b.reshape(-1)
        if self._views:
            x = np.concatenate([belief_features(flat[p].reshape(b.shape), *self._features)
                                for p in self._perm])  # fmt: skip
            y = self._run(x)
            if not np.isfinite(y.sum()):
                raise NonFiniteOutput(f"{self.source}: the network's output is not finite")
            return np.mean([self._moved_back(y[e], e) for e in range(len(y))], axis=0)
        e = int(np.argmax(self._score @ flat)) if self.canonical else self._identity
        moved = b if e == self._identity else flat[self._perm[e]].reshape(b.shape)
        y = self._run(belief_features(moved, *self._features))[0]
        if not np.isfinite(y.sum()):
            raise NonFiniteOutput(f"{self.source}: the network's output is not finite")
        return self._moved_back(y, e)

    def map(self, belief: np.ndarray) -> np.ndarray:
        if self.kind != "map":
            raise ValueError(f"{self.source} is a coefficient network, not a map network")
        try:
            return distribution(self.raw(belief).reshape(self.map_shape))
        except NonFiniteOutput as err:
            raise NonFiniteOutput(f"{self.source}: {err}") from None

    def coefficients(self, belief: np.ndarray) -> np.ndarray:
        if self.kind != "coef":
            raise ValueError(f"{self.source} is a map network, not a coefficient network")
        y = self.raw(belief)
        if self.output == "se2_full":
            K = self.order
            coef = y.view(np.complex128).reshape(2 * K + 1, 2 * K + 1, K)
        else:
            coef = from_vector(y, self.modality, self.order, self.q_step)
        return coef if self.coefficient_scale == 1.0 else coef * self.coefficient_scale
