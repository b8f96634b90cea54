"""ONNX Runtime for the inference graphs: a network exported at load, run on one thread.

On one belief a network is a few dozen small operators, and a call costs mostly their fixed
overhead; ONNX Runtime's per-operator overhead is a fraction of TorchScript's. Graph alone
(features in, output out) on the six shipped networks, single-threaded, median ms, the two
runtimes alternated in blocks in one process, on an AMD EPYC with AVX-512 VNNI: maps (bearing
Fisher, bearing MI, FOV) 0.16 / 0.20-0.23 / 0.22-0.28 against 0.34 / 0.42-0.48 / 0.41-0.53
for the frozen TorchScript graphs, coefficients 0.15 / 0.07-0.10 / 0.16-0.22 against
0.29-0.30 / 0.14-0.19 / 0.20-0.29; the whole call, as ``Inference`` makes it, 0.57-0.80 of
TorchScript's (``models/README.md``, Time).

The ``.pt`` checkpoint stays the only source of the weights: the graph is exported in memory
when a network is loaded (0.1-0.3 s; 1.4 s for the quantised FOV coefficient network), with
the TorchScript-based exporter (``dynamo=False``; the networks have no data-dependent control
flow, so the trace is the whole computation).

Fully connected layers with at least ``int8_min_weights`` weights (only the FOV coefficient
network's output layer, 2.6 M) get int8 weights: ONNX Runtime's dynamic quantisation, one
scale and zero point per output column, the input rounded over 8 bits at each call. Weights
are unsigned (``QUInt8``): ONNX Runtime's u8 x s8 kernel sums pairs of products in
saturating 16 bits on x86 CPUs without VNNI, its u8 x u8 kernel does not
(``tests/models/test_runtime.py`` checks the integer sums exactly on the CPU it runs on), and
the asymmetric range rounds the weights finer: RMS error of the FOV coefficient graph's output
0.0135 against 0.0190 with signed weights, on one belief. Signed weights ran that layer about
a fifth faster on the VNNI CPU (90-110 against 116-144 us, profiled). Every other layer stays
float32.
"""

from __future__ import annotations

import contextlib
import io
import logging
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch

RUNTIMES = ("auto", "onnx", "torchscript")
OPSET = 17


class RuntimeUnavailable(RuntimeError):
    """ONNX Runtime (or onnx, which quantisation needs) is not installed."""


def _modules():
    try:
        import onnx
        import onnxruntime
    except ImportError as err:
        raise RuntimeUnavailable(f"ONNX Runtime is not available ({err})") from None
    return onnx, onnxruntime


def export(module: torch.nn.Module, example: torch.Tensor):
    """``module`` on inputs shaped like ``example`` as an ``onnx.ModelProto`` with one input
    ``x`` and one output ``y``."""
    onnx, _ = _modules()
    buf = io.BytesIO()
    with warnings.catch_warnings(), torch.inference_mode(False), torch.no_grad():
        warnings.simplefilter("ignore")  # the TorchScript-based exporter is deprecated
        torch.onnx.export(module.eval(), (example,), buf, dynamo=False, input_names=["x"],
                          output_names=["y"], opset_version=OPSET)
    return onnx.load_from_string(buf.getvalue())


def big_layers(model, min_weights: int) -> list[str]:
    """Names of the ``Gemm`` / ``MatMul`` nodes whose constant weight has at least
    ``min_weights`` entries."""
    sizes = {t.name: int(np.prod(t.dims)) for t in model.graph.initializer}
    return [node.name for node in model.graph.node
            if node.op_type in ("Gemm", "MatMul")
            and any(sizes.get(name, 0) >= min_weights for name in node.input)]


class _QuantiserRecords(logging.Filter):
    """Drops the records below ERROR that ONNX Runtime's quantiser logs on the root logger:
    a line per tensor at INFO, and advice to run its shape pre-processing, which the exported
    graphs do not need (their shapes are static)."""

    def filter(self, record: logging.LogRecord) -> bool:
        path = Path(record.pathname).parts
        return record.levelno >= logging.ERROR or not (
            "onnxruntime" in path and "quantization" in path)


@contextlib.contextmanager
def _quiet_quantiser():
    root = logging.getLogger()
    drop = _QuantiserRecords()
    root.addFilter(drop)
    try:
        yield
    finally:
        root.removeFilter(drop)


def quantized(model, min_weights: int):
    """``model`` with the layers ``big_layers(model, min_weights)`` in int8 (dynamic, weights
    unsigned and per output column). Raises ``RuntimeError`` if the quantiser did not convert
    exactly those layers."""
    onnx, _ = _modules()
    from onnxruntime.quantization import QuantType, quantize_dynamic

    names = big_layers(model, min_weights)
    if not names:
        return model
    # The quantiser turns a Gemm into MatMul + Add first and quantises the MatMul, named after
    # the Gemm.
    targets = [f"{name}_MatMul" for name in names] + names
    with tempfile.TemporaryDirectory() as folder, _quiet_quantiser():
        out = Path(folder) / "int8.onnx"
        quantize_dynamic(model, out, op_types_to_quantize=["MatMul"], per_channel=True,
                         weight_type=QuantType.QUInt8, nodes_to_quantize=targets)
        result = onnx.load(out)
    converted = sum(node.op_type == "MatMulInteger" for node in result.graph.node)
    if converted != len(names):
        raise RuntimeError(f"int8 quantisation converted {converted} of the layers {names}")
    return result


class OnnxGraph:
    """An exported network in an ONNX Runtime session on one thread, operators in sequence:
    a torch tensor in, a torch tensor out, so that it stands in for a frozen TorchScript
    graph. ``int8_layers`` counts the layers with int8 weights."""

    def __init__(self, model):
        _, ort = _modules()
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.log_severity_level = 3  # errors only
        self._session = ort.InferenceSession(model.SerializeToString(), options,
                                             providers=["CPUExecutionProvider"])
        self._outputs = ["y"]
        # ``run`` with named outputs and a RunOptions made once costs a few microseconds less
        # than ``run(None, ...)``.
        self._run_options = ort.RunOptions()
        self.int8_layers = sum(node.op_type == "MatMulInteger" for node in model.graph.node)

    def run(self, x: np.ndarray) -> np.ndarray:
        return self._session.run(self._outputs, {"x": x}, self._run_options)[0]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return torch.from_numpy(self.run(x.numpy()))


def onnx_graph(module: torch.nn.Module, example: torch.Tensor,
               int8_min_weights: int | None = None) -> OnnxGraph:
    """``module`` exported on ``example``, its layers of at least ``int8_min_weights`` weights
    in int8 (None: none), in an ``OnnxGraph``. Raises ``RuntimeUnavailable`` without ONNX
    Runtime."""
    model = export(module, example)
    if int8_min_weights is not None:
        model = quantized(model, int8_min_weights)
    return OnnxGraph(model)
