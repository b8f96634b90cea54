"""Checkpoints and inference: what the onboard service imports (never the training code).

A checkpoint is a ``torch.save`` of a plain dict (loadable with ``weights_only=True``):

``kind`` ("map" | "coef"), ``modality``, ``metric``, ``net_config``, ``state_dict``,
``grid`` {size_m, n, headings}, ``sensor`` (``Sensor.params()``), ``features`` (input
normalisation), ``fourier_order``, ``coef_mean`` / ``coef_scale`` (coefficient networks), and
``meta`` (training facts for the model card).
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path

import numpy as np
import torch

from models.augment import (
    ELEMENTS,
    canonical_element,
    canonical_elements,
    grid_permutations,
    inverse,
    per_element,
    signed_permutation,
    symmetrised_log_maps,
    symmetrised_vectors,
    transform_coefficients,
    transform_features,
    transform_maps,
)
from models.coefs import from_vector, full_gather, symmetric_q0, symmetric_q0_rows
from models.nets import (
    BeliefFeatures,
    FusedCoefNet,
    build,
    strided_channels_last,
    subpixel_upsampling,
)
from models.runtime import RUNTIMES, onnx_graph
from onboard.geometry import Grid
from onboard.inference.network import (  # noqa: F401  (EXP32_MIN, grid_params: used from here)
    EXP32_MIN,
    NetworkMismatch,
    NonFiniteOutput,
    distribution,
    grid_params,
    mismatches,
)
from onboard.sensors import Sensor

log = logging.getLogger(__name__)

MODELS_DIR = Path(__file__).resolve().parent
SYMMETRIES = ("none", "d4")  # Inference: the network as trained, or averaged over D4


def frozen(module: torch.nn.Module, example: torch.Tensor) -> torch.nn.Module:
    """``module`` traced on ``example`` and frozen (weights folded in as constants).

    The same kernels on the same numbers as eager mode (``tests/models/test_inference.py``
    checks bit-equality) without the Python between the layers: a single-belief inference
    costs about 0.8 of the eager one (measured on the six shipped networks, interleaved in one
    process). The networks have no data-dependent control flow, so the trace is the whole
    computation.

    TorchScript is deprecated in favour of ``torch.compile``, which on the CPU needs a C++
    toolchain on the vehicle and seconds per network at start, and ``torch.export``'s graphs
    ran slower than eager here (about 1.35x). So the warning is silenced, and a torch without
    TorchScript gets the eager module back.
    """
    jit = getattr(torch, "jit", None)
    if not (hasattr(jit, "trace") and hasattr(jit, "freeze")):
        return module.eval()
    with warnings.catch_warnings(), torch.inference_mode(False), torch.no_grad():
        warnings.simplefilter("ignore", DeprecationWarning)
        return jit.freeze(jit.trace(module.eval(), example))


# Fully connected layers at least this big get float16 weights, and at least the second
# int8 (``half_linear``). Measured single-threaded on a batch of one (median ms, float32 /
# float16 / int8): 128 x 384 0.010 / 0.023 / 0.021, 1568 x 128 0.018 / 0.029 / 0.025,
# 3172 x 256 0.134 / 0.069 / 0.036, 96 x 10 710 0.17 / 0.17 / 0.05, 384 x 10 710
# 0.61 / 0.65 / 0.22. The packed kernels cost about 0.02 ms a call whatever the size, so
# small layers stay float32.
FP16_MIN_WEIGHTS = 300_000
INT8_MIN_WEIGHTS = 1_000_000


def half_linear(module: torch.nn.Module, int8_min_weights: int | None = INT8_MIN_WEIGHTS,
                fp16_min_weights: int = FP16_MIN_WEIGHTS) -> torch.nn.Module:
    """A copy of ``module`` whose big fully connected layers keep their weights in float16
    and compute in float32 (``torch.ao`` dynamic quantisation with the float16 config:
    fbgemm's packed half-precision GEMM), or ``module`` itself where this torch has no such
    kernel.

    The coefficient networks' cost is reading their big fully connected layers (the FOV
    output layer alone is 4 MB in float32), so half the bytes is most of the saving: the
    coefficient networks ran at 0.77-0.82 of their float32 time (the FOV map 0.95), measured
    interleaved in one process, at no measurable accuracy cost (rounding the weights to float16
    is a relative 5e-4 each; ``tests/models/test_inference.py`` checks the graph against the
    eager network with its weights so rounded). Layers under ``fp16_min_weights`` stay
    float32: there the packed kernel's fixed cost is more than the bytes it saves.

    Layers with at least ``int8_min_weights`` weights (None: none) get int8 weights instead,
    one scale per output row, and their input is rounded to 8 bits on the fly (fbgemm's
    dynamic per-channel quantisation; 7 bits where the CPU lacks VNNI, ``full_range_int8``):
    a quarter of the bytes. Only the FOV coefficient
    network's output layer is that big. The error is bounded by half a step of each rounding
    (checked in ``tests/models/test_inference.py``); on the FOV coefficient networks it moved
    D(phi~ || phi~_nn) by 2-4 % (``models/README.md``).
    """
    ao = getattr(getattr(torch, "ao", None), "quantization", None)
    if ao is None or not hasattr(ao, "float16_dynamic_qconfig"):
        return module
    import copy

    configs = {}
    for name, m in module.named_modules():
        if isinstance(m, torch.nn.Linear) and m.weight.numel() >= fp16_min_weights:
            big = int8_min_weights is not None and m.weight.numel() >= int8_min_weights
            configs[name] = (ao.per_channel_dynamic_qconfig if big and
                             hasattr(ao, "per_channel_dynamic_qconfig")
                             else ao.float16_dynamic_qconfig)
    if not configs:
        return module
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch.ao.quantization is deprecated for torchao
        try:
            out = ao.quantize_dynamic(copy.deepcopy(module).eval(), configs)
        except (RuntimeError, NotImplementedError):  # no fp16 kernel on this engine
            return module
    return _full_range_inputs(out) if full_range_int8() else out


def full_range_int8() -> bool:
    """Whether int8 layers may round their input to all 8 bits, not 7: on fbgemm (the ``x86``
    / ``fbgemm`` engines) with AVX-512 VNNI, which sums the u8 x s8 products in 32 bits.

    ``torch.ao``'s dynamic layers pass ``reduce_range=True`` on every engine, because fbgemm's
    AVX2 kernel sums pairs of products in saturating 16 bits (2 x 255 x 127 overflows). Where
    VNNI does the sum, the eighth bit halves the input's rounding step: on an FOV coefficient
    network D(phi~ || phi~_nn) 0.00743 with 7 bits, 0.00733 with 8, 0.00726
    with float16 weights (every fourth greedy evaluation belief), at the same time.
    """
    if torch.backends.quantized.engine not in ("x86", "fbgemm"):
        return False
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return False
    return "avx512_vnni" in flags


class _FullRangeInt8Linear(torch.nn.Module):
    """A ``torch.ao`` dynamic int8 ``Linear`` whose input is rounded over 8 bits
    (``reduce_range=False``; see ``full_range_int8``)."""

    def __init__(self, layer: torch.nn.Module):
        super().__init__()
        self.packed = layer._packed_params

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.ops.quantized.linear_dynamic(x, self.packed._packed_params,
                                                  reduce_range=False)


def _full_range_inputs(module: torch.nn.Module) -> torch.nn.Module:
    """``module`` with its int8 dynamic layers wrapped by ``_FullRangeInt8Linear``."""
    from torch.ao.nn.quantized.dynamic import Linear as DynamicLinear

    for name, child in list(module.named_modules()):
        if isinstance(child, DynamicLinear) and child._packed_params.dtype == torch.qint8:
            parent, _, leaf = name.rpartition(".")
            setattr(module.get_submodule(parent) if parent else module, leaf,
                    _FullRangeInt8Linear(child))
    return module


def inference_graph(module: torch.nn.Module, example: torch.Tensor,
                    fp16_linear: bool = True, int8_linear: bool = True) -> torch.nn.Module:
    """``frozen(half_linear(module))`` where that runs on ``example``, else ``frozen(module)``;
    without ``int8_linear``, no layer gets int8 weights."""
    if fp16_linear:
        try:
            graph = frozen(half_linear(module, INT8_MIN_WEIGHTS if int8_linear else None),
                           example)
            with torch.inference_mode():
                graph(example)
            return graph
        except (RuntimeError, NotImplementedError):  # the fp16 kernel is missing at run time
            pass
    return frozen(module, example)


class _HeadingsFirst(torch.nn.Module):
    """A FOV map network's log-probabilities ``(B, H n^2)`` in its output convolution's own
    order, headings first: ``MapNet.forward`` without the copy that puts headings last (a
    canonical network's move back is a gather anyway, and takes the reordering with it)."""

    def __init__(self, net: torch.nn.Module):
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.log_softmax(self.net.logits(x).flatten(1), dim=1)



class CheckpointMismatch(NetworkMismatch):
    """A checkpoint was trained for another grid, sensor, metric or Fourier order."""


def _check_finite(y: np.ndarray, source: str) -> None:
    if not np.isfinite(y.sum()):
        raise NonFiniteOutput(f"{source}: the network's output is not finite on this belief")


def checkpoint_path(modality: str, metric: str, kind: str, folder: Path | None = None) -> Path:
    return Path(folder or MODELS_DIR) / f"{modality}_{metric}_{kind}.pt"


def check_compatible(ckpt: dict, grid: Grid, sensor: Sensor, metric: str | None = None,
                     fourier_order: int | None = None, source: str = "checkpoint") -> None:
    """Raise ``CheckpointMismatch`` naming every grid / sensor field that differs."""
    problems = mismatches(ckpt, grid, sensor, metric, fourier_order)
    if problems:
        detail = "; ".join(problems)
        raise CheckpointMismatch(f"{source} does not match the configuration: {detail}")


def save_checkpoint(path: Path, net: torch.nn.Module, *, kind: str, modality: str, metric: str,
                    grid: Grid, sensor: Sensor, features: BeliefFeatures, fourier_order: int,
                    coef_mean: np.ndarray | None = None, coef_scale: float | None = None,
                    coef_q_step: int = 1, canonical: bool = False,
                    meta: dict | None = None) -> None:
    from dataclasses import asdict

    ckpt = {
        "format": 1,
        "kind": kind,
        "modality": modality,
        "metric": metric,
        "net_config": asdict(net.cfg),
        "state_dict": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()},
        "grid": grid_params(grid),
        "sensor": sensor.params(),
        "features": asdict(features),
        "fourier_order": int(fourier_order),
        "coef_mean": None if coef_mean is None else torch.as_tensor(coef_mean, dtype=torch.float32),
        "coef_scale": None if coef_scale is None else float(coef_scale),
        "coef_q_step": int(coef_q_step),
        "canonical": bool(canonical),
        "meta": meta or {},
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(ckpt, path)


def read_checkpoint(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"network checkpoint {str(path)!r} does not exist (train it with `onboard train`)"
        )
    return torch.load(path, map_location="cpu", weights_only=True)


class Inference:
    """A loaded network: numpy belief in, numpy map or coefficients out, no gradients.

    Maps come back as float64 distributions ``(n, n)`` / ``(n, n, H)``; coefficients as the
    basis' own array (cosine ``(K+1, K+1)`` real; SE(2) ``(2K+1, 2K+1, K)`` complex, rebuilt from
    the predicted ``q >= 0`` half by conjugate symmetry).

    ``symmetry="d4"`` averages the network over the field's eight rotations and reflections
    (``models.augment.symmetrised_log_maps`` / ``symmetrised_vectors``): one batch of eight,
    more accurate, 3-5 times the time of a single inference.

    ``runtime`` picks what runs the graphs: ``"onnx"`` (ONNX Runtime, ``models.runtime``),
    ``"torchscript"`` (frozen TorchScript graphs), or ``"auto"`` (default): ONNX Runtime, or
    TorchScript where ONNX Runtime is missing or cannot take a network (logged). ``runtime``
    is set to the one that does. ``fp16_linear`` (default) lets the big fully connected layers
    take smaller weights: with ``int8_linear`` (default) the few of at least
    ``INT8_MIN_WEIGHTS`` weights get int8 weights, on either runtime, and TorchScript runs the
    other big ones with float16 weights (``half_linear``; ONNX Runtime keeps them float32).
    Without ``fp16_linear`` every layer is float32. ``raw`` is always the float32 eager
    network.

    A network trained on canonical beliefs (``canonical`` in the checkpoint,
    ``TrainSettings.canonical``) is always run on the belief moved to its canonical orientation,
    its output moved back (``models.augment.canonical_elements``). That is already exactly
    equivariant, so ``"d4"`` runs it once too (the eight views would all give the same input).

    The single pass computes its input features in numpy (``BeliefFeatures.numpy``) and the map
    networks' transposed convolutions as sub-pixel convolutions (``models.nets.SubpixelUp``):
    both the same numbers up to float32 rounding, and each about half the time of its torch
    form on one belief. The coefficient networks run with their small layers merged
    (``models.nets.FusedCoefNet``; also float32 rounding). Maps are exponentiated by
    ``distribution``. ``graph_module`` is the eager module the graphs are traced from.
    """

    def __init__(self, ckpt: dict, source: str = "checkpoint", symmetry: str = "none",
                 fp16_linear: bool = True, int8_linear: bool = True, runtime: str = "auto"):
        if symmetry not in SYMMETRIES:
            raise ValueError(f"symmetry must be one of {SYMMETRIES}, got {symmetry!r}")
        if runtime not in RUNTIMES:
            raise ValueError(f"runtime must be one of {RUNTIMES}, got {runtime!r}")
        self.runtime = runtime
        self.ckpt = ckpt
        self.source = source
        self.symmetry = symmetry
        self.kind = ckpt["kind"]
        self.modality = ckpt["modality"]
        self.metric = ckpt["metric"]
        self.order = ckpt["fourier_order"]
        self.net = build(self.kind, ckpt["net_config"]).eval()
        self.net.load_state_dict(ckpt["state_dict"])
        if self.kind == "coef":
            strided_channels_last(self.net)
        else:
            subpixel_upsampling(self.net)
        for p in self.net.parameters():
            p.requires_grad_(False)
        self.features = BeliefFeatures(**ckpt["features"])
        self.n = ckpt["grid"]["n"]
        self.headings = ckpt["grid"]["headings"]
        if symmetry == "d4" and self.modality == "fov" and self.headings % 4:
            raise ValueError(f"symmetry 'd4' needs FOV headings divisible by 4, {self.source} "
                             f"has {self.headings} (use symmetry 'none')")
        # The inference path computes the input features in numpy (``BeliefFeatures.numpy``)
        # and runs one graph (``_graph``): features -> output, for the single pass or for the
        # batch of eight D4 views (``raw`` keeps the eager network for batches of any size).
        one = torch.full((1, self.n, self.n), 1.0 / self.n**2)
        self.canonical = bool(ckpt.get("canonical", False))  # absent before canonical networks
        self.fp16_linear = fp16_linear
        self.int8_linear = int8_linear
        if self.kind == "coef":
            self._mean = ckpt["coef_mean"]
            self._scale = ckpt["coef_scale"]
            self.q_step = int(ckpt.get("coef_q_step", 1))  # absent before even-q networks
        # A canonical SE(2) coefficient network returns the full complex array by one gather
        # from its output (``_move_back_tables``): its graph runs ``_full_output_net``, whose
        # output layer does what ``from_vector`` would do after it (the q = 0 row made
        # conjugate-symmetric) and adds the mean.
        self._gather_full = self.kind == "coef" and self.canonical and self.modality == "fov"
        # A canonical FOV map network's graph leaves its output headings first
        # (``_HeadingsFirst``); the move back's gather puts them last.
        self._headings_first = self.kind == "map" and self.canonical and self.modality == "fov"
        graph_net = (self._full_output_net() if self._gather_full else
                     _HeadingsFirst(self.net) if self._headings_first else self.net)
        if self.kind == "coef":
            graph_net = FusedCoefNet(graph_net)
        self.graph_module = graph_net  # the eager module the graphs are traced from
        if symmetry == "d4" and not self.canonical:
            views = self.features(one).expand(8, -1, -1, -1).contiguous()
            self._views = self._graph(graph_net, views)
        else:
            self._single = self._graph(graph_net, self._input_np(one[0].numpy()))
        self._back = self._move_back_tables() if self.canonical else None
        if self.canonical:
            self._perm = grid_permutations(self.n)

    def _graph(self, module: torch.nn.Module, example: torch.Tensor):
        """The graph of ``module`` on inputs shaped like ``example``, on ``self.runtime``
        (settling ``"auto"``)."""
        if self.runtime != "torchscript":
            try:
                int8 = self.fp16_linear and self.int8_linear
                graph = onnx_graph(module, example, INT8_MIN_WEIGHTS if int8 else None)
                self.runtime = "onnx"
                return graph
            except Exception as err:  # whatever fails to export or load falls back
                if self.runtime == "onnx":
                    raise
                log.warning("%s: ONNX Runtime cannot run this network (%s: %s); running it "
                            "on TorchScript", self.source, type(err).__name__, err)
                self.runtime = "torchscript"
        return inference_graph(module, example, self.fp16_linear, self.int8_linear)

    @classmethod
    def load(cls, path: Path, grid: Grid, sensor: Sensor, metric: str | None = None,
             fourier_order: int | None = None, symmetry: str = "none",
             fp16_linear: bool = True, int8_linear: bool = True,
             runtime: str = "auto") -> Inference:
        ckpt = read_checkpoint(path)
        check_compatible(ckpt, grid, sensor, metric, fourier_order, source=str(path))
        return cls(ckpt, source=str(path), symmetry=symmetry, fp16_linear=fp16_linear,
                   int8_linear=int8_linear, runtime=runtime)

    def _belief_np(self, belief: np.ndarray) -> np.ndarray:
        """A float32 copy of one belief, shape checked (a copy: torch wants writable memory)."""
        b = np.array(belief, dtype=np.float32)
        if b.shape != (self.n, self.n):
            raise ValueError(f"belief must have shape ({self.n}, {self.n}), got {b.shape}")
        return b

    def _belief(self, belief: np.ndarray) -> torch.Tensor:
        """``(1, n, n)`` float32 tensor of one belief."""
        return torch.from_numpy(self._belief_np(belief))[None]

    def _input(self, belief: np.ndarray) -> torch.Tensor:
        return self.features(self._belief(belief))

    def _input_np(self, belief: np.ndarray) -> torch.Tensor:
        """``(1, C, n, n)`` features of one float32 belief, computed in numpy: what the single
        pass feeds its graph."""
        return torch.from_numpy(self.features.numpy(belief))

    def raw(self, beliefs: torch.Tensor) -> torch.Tensor:
        """Batch forward on ``(B, n, n)`` float32 beliefs (log-map or normalised coefficients,
        in the beliefs' own orientation)."""
        with torch.inference_mode():
            if not self.canonical:
                return self.net(self.features(beliefs))
            elements = canonical_elements(beliefs)
            y = self.net(self.features(per_element(beliefs, elements, transform_features)))
            return per_element(y, elements, self._unmove)

    def _unmove(self, y: torch.Tensor, g, normalised: bool = True) -> torch.Tensor:
        """Network outputs ``(B, ...)`` for beliefs moved by ``g``, moved back (coefficient
        vectors normalised as the network gives them, or denormalised)."""
        back = inverse(g)
        if self.kind == "map":
            return transform_maps(y, back, self.modality)
        if normalised:
            return transform_coefficients(y, back, self.modality, self.order, self._mean,
                                          self._scale, self.q_step)
        return transform_coefficients(y, back, self.modality, self.order, q_step=self.q_step)

    def _full_output_net(self) -> torch.nn.Module:
        """A copy of the (SE(2) coefficient) network whose output is ``symmetric_q0(y s +
        m)[keep] / s`` for the original's ``y``: with a conjugate-symmetric ``q = 0`` row,
        without the entries of that row that repeat others (``symmetric_q0_rows``: 6 % of the
        output layer), and the mean in the bias, all folded into its output layer (and the
        belief skip). The scale ``s`` stays out: weights of ``s`` times their size (1e-5) fall
        under the int8 observer's smallest step (float32's eps), which measured 9 times the
        rounding error."""
        import copy

        net = copy.deepcopy(self.net)
        keep = torch.from_numpy(symmetric_q0_rows(self.order, self.q_step)[0])

        def sym(a):
            return torch.from_numpy(symmetric_q0(a, self.order, self.q_step))[keep].float()

        with torch.no_grad():
            w, b = net.fc3.weight, net.fc3.bias.numpy().astype(np.float64)
            net.fc3 = torch.nn.Linear(w.shape[1], len(keep))
            net.fc3.weight.copy_(sym(w.numpy()))
            net.fc3.bias.copy_(sym(b + self._mean.numpy().astype(np.float64) / self._scale))
            if hasattr(net, "skip"):
                skip = net.skip.weight.numpy()
                net.skip = torch.nn.Linear(skip.shape[1], len(keep), bias=False)
                net.skip.weight.copy_(sym(skip))
        return net

    def _move_back_tables(self) -> list:
        """Per element index ``e``: ``(index, gain, offset)`` moving a *normalised* output for
        a belief moved by ``ELEMENTS[e]`` back and denormalising it in one gather and one
        multiply-add: with the signed permutation ``(index, sign)`` of the denormalised output
        (``models.augment.signed_permutation``), ``(y s + m)[index] sign = y[index] (s sign) +
        m[index] sign``. Maps (log-maps, unsigned) need the gather only."""
        if self.kind == "map":
            shape = (1, self.n, self.n) + ((self.headings,) if self.modality == "fov" else ())
        else:
            shape = (1, len(self._mean))
        mean = None if self.kind == "map" else self._mean.numpy()
        if self._gather_full:
            src, conj = full_gather(self.order, self.q_step)
            keep, rep, rsign = symmetric_q0_rows(self.order, self.q_step)
        if self._headings_first:
            # Entry (i, j, h) of the headings-last map is entry (h, i, j) of the graph's output.
            first = np.arange(int(np.prod(shape))).reshape(self.headings, self.n, self.n)
            first = first.transpose(1, 2, 0).reshape(-1)
        tables = []
        for g in ELEMENTS:
            index, sign = signed_permutation(
                lambda y, g=g: self._unmove(y, g, normalised=False), shape)
            if mean is None:
                tables.append((first[index] if self._headings_first else index, None, None))
            elif self._gather_full:
                # The output holds the entries ``keep`` of the vector (over the scale ``s``):
                # the full array (re and im interleaved) is one gather from ``[s y, -s y,
                # 0]``.
                entry = index[src]
                flip = sign[src] * conj * rsign[entry]
                size = len(keep)
                tables.append((np.where(flip > 0, rep[entry], np.where(flip < 0,
                                        rep[entry] + size, 2 * size)), None, None))
            else:
                tables.append((index, (self._scale * sign).astype(np.float32),
                               (mean[index] * sign).astype(np.float32)))
        return tables

    def _run_canonical(self, belief: np.ndarray) -> np.ndarray:
        """One inference on the canonically oriented belief; the denormalised output (log-map
        or coefficient vector), moved back to the belief's own orientation.

        Few numpy calls on purpose: right after the network has run, each call pays for cold
        caches (in place, the earlier version's twenty-odd calls cost 0.15 ms, timed alone a
        fifth of that). The element is one product with ``score_matrix``, the move one gather,
        the move back one gather and one multiply-add (the signed permutation and the
        denormalisation folded together per element)."""
        b = self._belief_np(belief)
        e = canonical_element(b)
        moved = b.reshape(-1)[self._perm[e]].reshape(self.n, self.n)
        with torch.inference_mode():
            y = self._single(self._input_np(moved))[0].numpy()
        if self.kind == "coef":  # maps: ``distribution`` checks its total
            _check_finite(y, self.source)
        index, gain, offset = self._back[e]
        if self._gather_full:
            signed = np.empty(2 * y.size + 1)
            np.multiply(y, self._scale, out=signed[: y.size])
            np.multiply(y, -self._scale, out=signed[y.size : 2 * y.size])
            signed[-1] = 0.0
            K = self.order
            return signed[index].view(np.complex128).reshape(2 * K + 1, 2 * K + 1, K)
        out = y.reshape(-1)[index]
        if gain is not None:
            out = out * gain + offset
        if self._headings_first:
            return out.reshape(self.n, self.n, self.headings)
        return out.reshape(y.shape)

    def map(self, belief: np.ndarray) -> np.ndarray:
        if self.kind != "map":
            raise ValueError(f"{self.source} is a coefficient network, not a map network")
        if self.canonical:
            log_q = self._run_canonical(belief)
        else:
            with torch.inference_mode():
                if self.symmetry == "d4":
                    log_q = symmetrised_log_maps(self._views, self._input(belief),
                                                 self.modality)
                else:
                    log_q = self._single(self._input_np(self._belief_np(belief)))[0]
            log_q = log_q.numpy()
        try:
            return distribution(log_q)
        except NonFiniteOutput as err:
            raise NonFiniteOutput(f"{self.source}: {err}") from None

    def coefficients(self, belief: np.ndarray) -> np.ndarray:
        if self.kind != "coef":
            raise ValueError(f"{self.source} is a map network, not a coefficient network")
        if self.canonical:
            out = self._run_canonical(belief)
            return out if self._gather_full else self.decode(out)
        with torch.inference_mode():
            if self.symmetry == "d4":
                y = symmetrised_vectors(self._views, self._input(belief), self.modality,
                                        self.order, self._mean, self._scale, self.q_step)
            else:
                y = self._single(self._input_np(self._belief_np(belief)))[0]
            y = (y * self._scale + self._mean).numpy()
        _check_finite(y, self.source)
        return self.decode(y)

    def decode(self, y: np.ndarray) -> np.ndarray:
        """Denormalised flat network output -> the basis' coefficient array."""
        return from_vector(y, self.modality, self.order, self.q_step)
