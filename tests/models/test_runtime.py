"""ONNX Runtime graphs (``models.runtime``): the same numbers as the eager network up to
float32 rounding, int8 layers that compute their integer arithmetic exactly, and TorchScript
where ONNX Runtime cannot run a network."""

import logging

import numpy as np
import pytest
import torch

from models import runtime
from models.checkpoint import Inference, checkpoint_path, distribution, read_checkpoint
from tests.conftest import random_belief
from tests.models.conftest import CASES
from tests.models.test_inference import _eager


def _random_fc(ckpt: dict, rng) -> dict:
    """``ckpt`` with fresh random fully connected weights (a dry-run network's output is
    nearly its bias, which would hide a wrong product)."""
    gen = torch.Generator().manual_seed(int(rng.integers(1 << 31)))
    state = {k: (torch.randn(v.shape, generator=gen) / v.shape[-1] ** 0.5
                 if k.endswith("weight") and v.ndim == 2 else v)
             for k, v in ckpt["state_dict"].items()}
    return dict(ckpt, state_dict=state)


@pytest.mark.parametrize("canonical", [False, True], ids=["plain", "canonical"])
@pytest.mark.parametrize("symmetry", ["none", "d4"])
@pytest.mark.parametrize("kind", ["map", "coef"])
@pytest.mark.parametrize(("modality", "metric"), CASES, ids=lambda v: str(v))
def test_onnx_inference_equals_the_eager_network(dry_models, modality, metric, kind, symmetry,
                                                 canonical):
    rng = np.random.default_rng()
    ckpt = _random_fc(read_checkpoint(checkpoint_path(modality, metric, kind, dry_models)), rng)
    ckpt["canonical"] = canonical
    net = Inference(ckpt, symmetry=symmetry, int8_linear=False, runtime="onnx")
    ref = Inference(ckpt, symmetry=symmetry, fp16_linear=False, int8_linear=False,
                    runtime="torchscript")
    assert net.runtime == "onnx" and ref.runtime == "torchscript"
    graph = net._views if symmetry == "d4" and not canonical else net._single
    assert isinstance(graph, runtime.OnnxGraph) and graph.int8_layers == 0
    for shape in ("dirichlet", "peaked", "sparse"):
        belief = random_belief(rng, net.n, shape)
        if kind == "map":
            got, want = net.map(belief), ref.map(belief)
            if not canonical:  # also against the eager module, no graph at all
                np.testing.assert_allclose(distribution(_eager(net, belief).numpy()), want,
                                           rtol=2e-5, atol=1e-9 * want.max())
            np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-9 * want.max())
        else:
            got, want = net.coefficients(belief), ref.coefficients(belief)
            assert got.shape == want.shape and got.dtype == want.dtype
            assert np.abs(got - want).max() <= 2e-5 * np.abs(want).max(), shape


def _int8_parts(model) -> dict:
    """The quantised layer's constants, by what they are: weights ``w`` (uint8, ``(in,
    out)``), their per-column scale and zero point, and the bias."""
    from onnx import numpy_helper

    consts = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    node = next(n for n in model.graph.node if n.op_type == "MatMulInteger")
    w_name, w_zp_name = node.input[1], node.input[3]
    scale = next(v for k, v in consts.items() if k.startswith(w_name.replace("_quantized", ""))
                 and k.endswith("_scale"))
    bias = next(v for k, v in consts.items() if v.ndim == 1 and v.dtype == np.float32
                and k.endswith("bias"))
    return {"w": consts[w_name], "w_zp": consts[w_zp_name], "w_scale": scale, "bias": bias}


def _int8_written_out(parts: dict, x: np.ndarray) -> np.ndarray:
    """ONNX's DynamicQuantizeLinear then MatMulInteger, in integers: ``x`` rounded over its
    range (with 0) in 255 steps, ``(x_q - x_zp) (w - w_zp)`` summed exactly, times both
    scales, plus the bias."""
    lo, hi = min(float(x.min()), 0.0), max(float(x.max()), 0.0)
    x_scale = np.float32((hi - lo) / 255)
    x_zp = np.clip(np.round(np.float32(-lo) / x_scale), 0, 255)
    x_q = np.clip(np.round(x / x_scale) + x_zp, 0, 255).astype(np.int64)
    acc = (x_q - int(x_zp)) @ (parts["w"].astype(np.int64) - parts["w_zp"].astype(np.int64))
    return acc.astype(np.float64) * (np.float64(x_scale) * parts["w_scale"]) + parts["bias"]


def test_int8_layer_computes_its_integer_arithmetic_exactly():
    """The int8 layer is the integer sums written out, on inputs built so that the products'
    pairs would overflow 16 bits (inputs at both ends of their range, weights far from their
    zero point): nothing saturates. Its weights are within half a step of the float32 ones,
    and it really is rounded."""
    rng = np.random.default_rng()
    torch.manual_seed(int(rng.integers(1 << 31)))
    rows = 300
    layer = torch.nn.Linear(rows, 1000 // 3 * 10)
    with torch.no_grad():  # weights at both ends of every column's range
        layer.weight.copy_(torch.sign(torch.randn_like(layer.weight)) * 0.5
                           + 0.01 * torch.randn_like(layer.weight))
    module = torch.nn.Sequential(layer)
    example = torch.zeros(1, rows)
    model = runtime.quantized(runtime.export(module, example), layer.weight.numel())
    parts = _int8_parts(model)
    graph = runtime.OnnxGraph(model)
    assert graph.int8_layers == 1
    w_hat = (parts["w"].astype(np.float64) - parts["w_zp"]) * parts["w_scale"]
    assert np.abs(w_hat - layer.weight.detach().numpy().T).max() <= 0.5001 * parts["w_scale"].max()
    for _ in range(3):
        x = np.where(rng.random((1, rows)) < 0.5, -1.0, 3.0).astype(np.float32)
        x += 0.01 * rng.standard_normal(x.shape).astype(np.float32)
        got = graph.run(x).astype(np.float64)
        want = _int8_written_out(parts, x)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
        exact = layer(torch.from_numpy(x)).detach().numpy()
        assert np.abs(got - exact).max() > 1e-4 * np.abs(exact).max()


def test_onnx_graph_puts_only_the_big_layers_in_int8(caplog):
    module = torch.nn.Sequential(torch.nn.Linear(50, 40), torch.nn.ReLU(),
                                 torch.nn.Linear(40, 2000))
    model = runtime.export(module, torch.zeros(1, 50))
    assert len(runtime.big_layers(model, 80_000)) == 1
    with caplog.at_level(logging.DEBUG):
        graph = runtime.onnx_graph(module, torch.zeros(1, 50), int8_min_weights=80_000)
    assert graph.int8_layers == 1
    assert not caplog.records  # the quantiser's line per tensor is not the service's log
    x = torch.randn(4, 50)[:1]
    with torch.inference_mode():
        want = module(x)
    err = (graph(x) - want).abs().max()
    assert 0 < float(err) <= 0.05 * float(want.abs().max())
    plain = runtime.onnx_graph(module, torch.zeros(1, 50))
    assert plain.int8_layers == 0
    np.testing.assert_allclose(plain(x).numpy(), want.numpy(), rtol=1e-5, atol=1e-6)


def test_quantized_refuses_when_the_quantiser_misses_a_layer(monkeypatch):
    module = torch.nn.Sequential(torch.nn.Linear(50, 2000))
    model = runtime.export(module, torch.zeros(1, 50))
    # A layer named as no node of the graph: the quantiser converts nothing.
    monkeypatch.setattr(runtime, "big_layers", lambda m, k: ["no such layer"])
    with pytest.raises(RuntimeError, match="converted 0 of the layers"):
        runtime.quantized(model, 1)


@pytest.fixture
def fisher_coef(dry_models):
    return read_checkpoint(checkpoint_path("bearing", "fisher", "coef", dry_models))


def test_auto_runs_torchscript_where_onnx_runtime_is_missing(fisher_coef, monkeypatch, caplog):
    def missing():
        raise runtime.RuntimeUnavailable("ONNX Runtime is not available (test)")

    monkeypatch.setattr(runtime, "_modules", missing)
    with caplog.at_level(logging.WARNING, logger="models.checkpoint"):
        net = Inference(fisher_coef, source="fisher.pt")
    assert net.runtime == "torchscript"
    assert isinstance(net._single, torch.jit.ScriptModule)
    assert "fisher.pt: ONNX Runtime cannot run this network" in caplog.text
    assert np.isfinite(net.coefficients(np.full((net.n, net.n), 1.0 / net.n**2))).all()
    with pytest.raises(runtime.RuntimeUnavailable):
        Inference(fisher_coef, runtime="onnx")


def test_auto_runs_torchscript_where_the_export_fails(fisher_coef, monkeypatch, caplog):
    def broken(module, example):
        raise RuntimeError("exporter broke")

    monkeypatch.setattr(runtime, "export", broken)
    with caplog.at_level(logging.WARNING, logger="models.checkpoint"):
        assert Inference(fisher_coef).runtime == "torchscript"
    assert "RuntimeError: exporter broke" in caplog.text
    with pytest.raises(RuntimeError, match="exporter broke"):
        Inference(fisher_coef, runtime="onnx")


def test_unknown_runtime_is_refused(fisher_coef):
    with pytest.raises(ValueError, match="runtime must be one of"):
        Inference(fisher_coef, runtime="tensorrt")
