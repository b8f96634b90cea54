"""``Inference(runtime="torchscript")`` runs frozen TorchScript graphs; they must compute
exactly what the eager network computes, single pass and D4-averaged, on fresh random beliefs;
with float16 weights in the fully connected layers (the default), what the eager network
computes with its weights rounded so. (ONNX Runtime, the default where installed, is checked
against this path in ``test_runtime.py``.)"""

import copy

import numpy as np
import pytest
import torch

from models.augment import symmetrised_log_maps, symmetrised_vectors
from models.checkpoint import Inference, checkpoint_path, distribution
from tests.conftest import random_belief
from tests.models.conftest import CASES


def _load(dry_models, config, modality, metric, kind, symmetry, fp16_linear=False,
          int8_linear=False):
    path = checkpoint_path(modality, metric, kind, dry_models)
    return Inference.load(path, config.grid_geometry, config.sensor_for(modality), metric,
                          symmetry=symmetry, fp16_linear=fp16_linear, int8_linear=int8_linear,
                          runtime="torchscript")


def _rounded(net: torch.nn.Module) -> torch.nn.Module:
    """A copy of ``net`` with the fully connected weights that ``half_linear`` packs rounded to
    float16 (the biases stay float32, as in the packed kernel)."""
    from models.checkpoint import FP16_MIN_WEIGHTS

    out = copy.deepcopy(net)
    with torch.no_grad():
        for m in out.modules():
            if isinstance(m, torch.nn.Linear) and m.weight.numel() >= FP16_MIN_WEIGHTS:
                m.weight.copy_(m.weight.half().float())
    return out


def _eager(net, belief, module=None):
    """The network's output written out with the eager module (by default the one the graphs
    are traced from, ``Inference.graph_module``) and no frozen graph, on the features that
    inference computes (numpy for the single pass, torch for the D4 views)."""
    module = net.graph_module if module is None else module
    b32 = belief.astype(np.float32)
    with torch.inference_mode():
        if net.symmetry == "d4":
            features = net.features(torch.from_numpy(b32)[None])
            if net.kind == "map":
                return symmetrised_log_maps(module, features, net.modality)
            return symmetrised_vectors(module, features, net.modality, net.order, net._mean,
                                       net._scale, net.q_step)
        return module(torch.from_numpy(net.features.numpy(b32)))[0]


@pytest.mark.parametrize("symmetry", ["none", "d4"])
@pytest.mark.parametrize("kind", ["map", "coef"])
@pytest.mark.parametrize(("modality", "metric"), CASES, ids=lambda v: str(v))
def test_frozen_inference_equals_the_eager_network(dry_models, config, modality, metric, kind,
                                                   symmetry):
    net = _load(dry_models, config, modality, metric, kind, symmetry)
    rng = np.random.default_rng()
    for shape in ("dirichlet", "peaked", "sparse"):
        belief = random_belief(rng, config.grid.n, shape)
        want = _eager(net, belief)
        if kind == "map":
            np.testing.assert_array_equal(net.map(belief), distribution(want.numpy()))
        else:
            y = (want * net._scale + net._mean).numpy()
            np.testing.assert_array_equal(net.coefficients(belief), net.decode(y))


@pytest.mark.parametrize("symmetry", ["none", "d4"])
@pytest.mark.parametrize("kind", ["map", "coef"])
@pytest.mark.parametrize(("modality", "metric"), CASES, ids=lambda v: str(v))
def test_fp16_linear_inference_equals_the_eager_network_with_rounded_weights(
        dry_models, config, modality, metric, kind, symmetry):
    from models.checkpoint import FP16_MIN_WEIGHTS, read_checkpoint

    # Fresh random weights in the fully connected layers (a dry-run network hardly uses them,
    # and the float16 rounding would hide under float32 noise), so that it reaches the output.
    ckpt = read_checkpoint(checkpoint_path(modality, metric, kind, dry_models))
    gen = torch.Generator().manual_seed(int(np.random.default_rng().integers(1 << 31)))
    for key, w in ckpt["state_dict"].items():
        if key.endswith("weight") and w.ndim == 2:
            ckpt["state_dict"][key] = torch.randn(w.shape, generator=gen) / w.shape[1] ** 0.5
    assert any(w.ndim == 2 and w.numel() >= FP16_MIN_WEIGHTS
               for w in ckpt["state_dict"].values()) or kind == "map"
    net = Inference(ckpt, symmetry=symmetry, fp16_linear=True, int8_linear=False,
                    runtime="torchscript")
    rounded = _rounded(net.graph_module)
    rng = np.random.default_rng()

    def output(y):
        if kind == "map":
            return distribution(y.numpy())
        return net.decode((y * net._scale + net._mean).numpy())

    for shape in ("dirichlet", "peaked", "sparse"):
        belief = random_belief(rng, config.grid.n, shape)
        want = output(_eager(net, belief, rounded))
        full = output(_eager(net, belief, net.net))
        got = net.map(belief) if kind == "map" else net.coefficients(belief)
        if kind == "map":  # no layer of a map network is big enough for float16
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-9 * want.max())
        else:  # far closer to the rounded network than the float32 one is to it (up to
            # 0.11 times in 36 draws, the frozen graph's own float32 rounding; float32 weights
            # would give 1)
            ratio = np.abs(got - want).max() / np.abs(full - want).max()
            assert ratio <= 0.4, (shape, ratio)


def int8_error_bound(weight: torch.Tensor, x: torch.Tensor, steps: int = 127) -> torch.Tensor:
    """Per output, the most that int8 weights (symmetric, one scale per row: max |w| / 127)
    and an input rounded over its range in ``steps`` steps (255 for 8 bits, 127 where the
    kernel reduces the range to 7) can move ``W x``: half a step of each rounding,
    ``|W - W^| |x| + |W^| |x - x^|``, plus float32 accumulation."""
    weight = weight.detach()
    w_step = weight.abs().amax(1, keepdim=True) / 127
    x_step = (x.max().clamp(min=0) - x.min().clamp(max=0)) / steps
    w_hat = weight.abs() + w_step / 2
    return ((w_step / 2) @ x.abs().sum(1, keepdim=True).T).squeeze(1) + \
        (w_hat.sum(1) * x_step / 2) + 1e-5 * (weight.abs() @ x.abs().T).squeeze(1)


def test_int8_layers_stay_within_the_rounding_bound_and_smaller_ones_float16():
    from models.checkpoint import FP16_MIN_WEIGHTS, INT8_MIN_WEIGHTS, full_range_int8, half_linear

    assert FP16_MIN_WEIGHTS <= 40 * (INT8_MIN_WEIGHTS // 100 + 1) < INT8_MIN_WEIGHTS

    torch.manual_seed(np.random.default_rng().integers(1 << 31))
    rows = INT8_MIN_WEIGHTS // 100 + 1
    module = torch.nn.Sequential(torch.nn.Linear(100, rows), torch.nn.ReLU(),
                                 torch.nn.Linear(rows, 40))  # 400 k weights: float16
    graph = half_linear(module)
    big, small = module[0], module[2]
    rounded_small = copy.deepcopy(small)
    with torch.no_grad():
        rounded_small.weight.copy_(small.weight.half().float())
    for _ in range(3):
        x = torch.randn(1, 100) * torch.rand(1)
        with torch.inference_mode():
            got = graph[0](x)
            err = (got - big(x)).abs()[0]
            # With VNNI the input's rounding has 255 steps (``full_range_int8``), else 127.
            steps = 255 if full_range_int8() else 127
            assert bool((err <= int8_error_bound(big.weight, x, steps)).all())
            assert float(err.max()) > 0  # it really is rounded
            h = torch.relu(got)
            np.testing.assert_allclose(graph[2](h).numpy(), rounded_small(h).numpy(),
                                       rtol=1e-4, atol=1e-5)
    # Small layers stay float32; without int8, the big layer is float16 too: far closer than
    # the int8 bound.
    tiny = torch.nn.Sequential(torch.nn.Linear(10, 10))
    assert half_linear(tiny) is tiny
    plain = half_linear(module, None)
    x = torch.randn(1, 100)
    with torch.inference_mode():
        err16 = (plain[0](x) - big(x)).abs()[0]
    assert float(err16.max()) <= 0.05 * float(int8_error_bound(big.weight, x).min())


def test_full_range_int8_rounds_the_input_more_finely_than_seven_bits():
    """Where the CPU allows it, the int8 layer's input gets 8 bits: its error against float32
    is well under that of the same packed weights with the 7-bit input ``torch.ao`` uses."""
    from models.checkpoint import INT8_MIN_WEIGHTS, full_range_int8, half_linear

    if not full_range_int8():
        pytest.skip("this CPU's int8 kernels need the 7-bit input (no AVX-512 VNNI)")
    torch.manual_seed(np.random.default_rng().integers(1 << 31))
    layer = torch.nn.Linear(500, INT8_MIN_WEIGHTS // 500 + 1)
    graph = half_linear(torch.nn.Sequential(layer))
    x = torch.randn(16, 500)
    with torch.inference_mode():
        exact = layer(x)
        full = graph[0](x)
        seven = torch.ops.quantized.linear_dynamic(x, graph[0].packed._packed_params,
                                                   reduce_range=True)
        rms = [float(((y - exact) ** 2).mean().sqrt()) for y in (full, seven)]
    assert rms[0] < 0.85 * rms[1], rms


def test_full_range_int8_only_on_fbgemm(monkeypatch):
    from models.checkpoint import full_range_int8

    if "qnnpack" not in torch.backends.quantized.supported_engines:
        pytest.skip("no qnnpack engine in this torch")
    monkeypatch.setattr(torch.backends.quantized, "engine", "qnnpack")
    assert not full_range_int8()


def test_frozen_falls_back_to_the_eager_module_without_torchscript(monkeypatch):
    from models.checkpoint import frozen

    module = torch.nn.Linear(2, 2)
    assert isinstance(frozen(module, torch.zeros(1, 2)), torch.jit.ScriptModule)
    monkeypatch.delattr(torch.jit, "freeze")
    assert frozen(module, torch.zeros(1, 2)) is module


def test_distribution_exponentiates_in_float32_only_above_its_underflow():
    from models.checkpoint import EXP32_MIN

    rng = np.random.default_rng()
    for low in (-20.0, -86.0, -300.0):  # the last underflows float32: the float64 path
        log_q = rng.uniform(low, 0.0, (28, 28, 36)).astype(np.float32)
        want = np.exp(log_q.astype(np.float64))
        want /= want.sum()
        got = distribution(log_q.copy())
        assert got.dtype == np.float64 and got.shape == log_q.shape
        assert abs(got.sum() - 1.0) < 1e-12
        # float32's exp within a few ulp; far inside the log-map's own float32 rounding
        np.testing.assert_allclose(got, want, rtol=5e-7, atol=0)
        if low < EXP32_MIN:
            assert got.min() < 1e-100  # the tail below float32's range is kept
