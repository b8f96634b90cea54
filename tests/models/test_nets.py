import numpy as np
import pytest
import torch

from models.coefs import from_vector, full_coefficients, to_vectors, vector_size
from models.nets import BeliefFeatures, CoefNetConfig, MapNetConfig, build
from onboard.mappers import ExactMapper, NetworkMapper, basis_for
from tests.conftest import random_belief
from tests.models.conftest import CASES


@pytest.mark.parametrize("out_channels", [1, 36], ids=["bearing", "fov"])
def test_map_net_outputs_a_distribution(out_channels):
    net = build("map", {"n": 28, "out_channels": out_channels}).eval()
    x = BeliefFeatures()(torch.rand(3, 28, 28))
    with torch.inference_mode():
        log_q = net(x)
    shape = (3, 28, 28) if out_channels == 1 else (3, 28, 28, 36)
    assert log_q.shape == shape
    np.testing.assert_allclose(log_q.exp().flatten(1).sum(1).numpy(), 1.0, rtol=1e-5)


def test_features_are_scale_free_and_finite():
    b = torch.zeros(1, 28, 28)
    b[0, 3, 4] = 1.0
    f = BeliefFeatures()
    x = f(b)
    assert x.shape == (1, 2, 28, 28) and torch.isfinite(x).all()
    torch.testing.assert_close(f(b * 7.0), x)


def test_coef_net_shape():
    cfg = CoefNetConfig(n=28, out_dim=vector_size("fov", 17))
    assert build("coef", vars(cfg)).eval()(torch.zeros(2, 2, 28, 28)).shape == (2, 21420)
    assert vector_size("bearing", 5) == 36
    assert MapNetConfig().n == 28


def test_two_convolution_encoder_is_strides_two_and_two():
    """``convs=2``: conv1 (stride 2, c1) -> conv2 (stride 2, c2) -> the fully connected layers,
    written out here with ``F.conv2d``; no third convolution, nothing stored for it."""
    import torch.nn.functional as F

    rng = np.random.default_rng()
    torch.manual_seed(int(rng.integers(1 << 31)))
    net = build("coef", {"n": 12, "out_dim": 5, "c1": 3, "c2": 4, "c3": 0, "hidden": 6,
                         "hidden2": 7, "in_channels": 2, "convs": 2}).eval()
    assert net.enc.conv3 is None and not any(k.startswith("enc.conv3") for k in net.state_dict())
    x = torch.from_numpy(rng.random((3, 2, 12, 12))).float()
    e = net.enc
    h = F.relu(F.conv2d(x, e.conv1.weight, e.conv1.bias, stride=2, padding=1))
    h = F.relu(F.conv2d(h, e.conv2.weight, e.conv2.bias, stride=2, padding=1))
    assert h.shape == (3, 4, 3, 3)
    h = F.relu(net.fc1(h.flatten(1)))
    want = net.fc3(F.relu(net.fc2(h)))
    with torch.no_grad():
        torch.testing.assert_close(net(x), want)
    with pytest.raises(ValueError, match="2 or 3 convolutions"):
        build("coef", {"n": 12, "convs": 4})


@pytest.mark.parametrize(("modality", "metric"), CASES, ids=lambda v: str(v))
def test_network_mapper_contract(dry_models, config, modality, metric, rng):
    grid, sensor = config.grid_geometry, config.sensor_for(modality)
    basis = basis_for(grid, sensor)
    net = NetworkMapper(grid, sensor, metric, basis, folder=dry_models)
    exact = ExactMapper(grid, sensor, metric, basis)
    belief = random_belief(rng, grid.n, "peaked")
    phi, phi_nn = exact.map(belief), net.map(belief)
    assert phi_nn.shape == phi.shape and phi_nn.dtype == np.float64
    assert np.all(phi_nn > 0) and phi_nn.sum() == pytest.approx(1.0)
    coef, coef_nn = exact.coefficients(belief), net.coefficients(belief)
    assert coef_nn.shape == coef.shape and coef_nn.dtype == coef.dtype
    if modality == "fov":
        K = basis.order
        np.testing.assert_allclose(coef_nn[::-1, ::-1], np.conj(coef_nn), atol=1e-12)
        assert coef_nn.shape == (2 * K + 1, 2 * K + 1, K)
    rec = basis.reconstruct(coef_nn)
    assert rec.shape == phi.shape and np.isrealobj(rec)


@pytest.mark.parametrize(("modality", "metric"), CASES, ids=lambda v: str(v))
def test_network_mapper_coefficient_sources(dry_models, config, modality, metric, rng):
    """'projected' is the map network's output on the basis; 'network' the coefficient net."""
    from models.checkpoint import Inference, checkpoint_path
    from onboard.mappers import NETWORK_COEFFICIENTS

    grid, sensor = config.grid_geometry, config.sensor_for(modality)
    basis = basis_for(grid, sensor)
    belief = random_belief(rng, grid.n, "peaked")
    proj = NetworkMapper(grid, sensor, metric, basis, folder=dry_models, coefficients="projected")
    np.testing.assert_allclose(proj.coefficients(belief),
                               basis.coefficients(proj.map(belief)), rtol=0, atol=1e-15)
    net = NetworkMapper(grid, sensor, metric, basis, folder=dry_models, coefficients="network")
    coef_net = Inference.load(checkpoint_path(modality, metric, "coef", dry_models), grid,
                              sensor, metric, basis.order, symmetry=net.symmetry,
                              runtime="onnx")
    want = coef_net.coefficients(belief)
    np.testing.assert_allclose(net.coefficients(belief), want, rtol=1e-5,
                               atol=1e-6 * np.abs(want).max())
    default = NetworkMapper(grid, sensor, metric, basis, folder=dry_models)
    assert default.coefficient_source == NETWORK_COEFFICIENTS[modality]
    with pytest.raises(ValueError, match="'network' or 'projected'"):
        NetworkMapper(grid, sensor, metric, basis, folder=dry_models, coefficients="exact")


@pytest.mark.parametrize(("modality", "metric"), CASES, ids=lambda v: str(v))
def test_network_mapper_computes_exactly_where_a_network_output_is_not_finite(
        dry_models, config, modality, metric, rng, caplog):
    """A network whose output is NaN (or infinite) on a belief never reaches the planner: that
    belief's map and coefficients come from ``ExactMapper``, counted and logged; the next
    finite output is the network's again."""
    grid, sensor = config.grid_geometry, config.sensor_for(modality)
    basis = basis_for(grid, sensor)
    belief = random_belief(rng, grid.n, "peaked")
    exact = ExactMapper(grid, sensor, metric, basis)
    for source in ("network", "projected"):
        net = NetworkMapper(grid, sensor, metric, basis, folder=dry_models, coefficients=source,
                            symmetry="none")
        want_map, want_coef = net.map(belief), net.coefficients(belief)
        graphs = [net._map] + ([net._coef] if source == "network" else [])
        real = [g._run for g in graphs]
        for bad in (float("nan"), float("inf")):
            for g, r in zip(graphs, real, strict=True):
                g._run = lambda x, r=r, bad=bad: np.full_like(r(x), bad)
            with caplog.at_level("WARNING", logger="onboard.mappers"):
                np.testing.assert_array_equal(net.map(belief), exact.map(belief))
                np.testing.assert_array_equal(net.coefficients(belief),
                                              exact.coefficients(belief))
            assert "not finite" in caplog.text
        assert net.fallbacks == 4
        for g, r in zip(graphs, real, strict=True):
            g._run = r
        np.testing.assert_array_equal(net.map(belief), want_map)
        np.testing.assert_array_equal(net.coefficients(belief), want_coef)
        assert net.fallbacks == 4


def test_se2_half_round_trip(config, rng):
    grid, sensor = config.grid_geometry, config.sensor_for("fov")
    basis = basis_for(grid, sensor)
    coef = ExactMapper(grid, sensor, "mutual", basis).coefficients(random_belief(rng, grid.n))
    K = basis.order
    vec = to_vectors(coef[None, K:], "fov")[0]
    np.testing.assert_allclose(from_vector(vec, "fov", K), coef, atol=1e-6)
    np.testing.assert_allclose(full_coefficients(coef[K:], K), coef, atol=1e-12)


@pytest.mark.parametrize("q_step", [1, 2])
def test_full_gather_is_from_vector_of_a_symmetric_vector(q_step):
    """``symmetric_q0`` is the symmetrisation ``from_vector`` does (so it changes nothing
    there, and twice is once), and on such vectors ``full_gather`` is ``from_vector``."""
    from models.coefs import full_gather, symmetric_q0, symmetric_q0_rows

    rng = np.random.default_rng()
    K = 5
    y = rng.standard_normal(vector_size("fov", K, q_step))
    ys = symmetric_q0(y, K, q_step)
    np.testing.assert_allclose(from_vector(ys, "fov", K, q_step), from_vector(y, "fov", K, q_step),
                               atol=1e-15)
    np.testing.assert_array_equal(symmetric_q0(ys, K, q_step), ys)
    # Along axis 0 of a weight matrix: column by column.
    w = rng.standard_normal((y.size, 3))
    np.testing.assert_array_equal(symmetric_q0(w, K, q_step)[:, 1], symmetric_q0(w[:, 1], K,
                                                                                 q_step))
    index, sign = full_gather(K, q_step)
    want = from_vector(ys, "fov", K, q_step)
    got = (ys[index] * sign).view(np.complex128).reshape(want.shape)
    np.testing.assert_array_equal(got, want)
    # Such a vector is its independent entries, repeated.
    keep, rep, sign = symmetric_q0_rows(K, q_step)
    # Of the q = 0 row, the re parts at l < 0 and the im parts at l <= 0 (each for K values of s).
    assert keep.size == y.size - (2 * K + 1) * K
    np.testing.assert_array_equal(sign * ys[keep][rep], ys)


def test_even_q_layout_round_trip_and_the_odd_rows_vanish(config, rng):
    """The default FOV sensor's maps have period 180 degrees in heading: odd-q rows are zero,
    and the even-q vectors (half the size) lose nothing."""
    from models.coefs import odd_q_negligible, vector_size

    grid, sensor = config.grid_geometry, config.sensor_for("fov")
    basis = basis_for(grid, sensor)
    K = basis.order
    coef = ExactMapper(grid, sensor, "mutual", basis).coefficients(random_belief(rng, grid.n))
    assert odd_q_negligible(coef[None, K:], tol=1e-12)
    vec = to_vectors(coef[None, K:], "fov", q_step=2)[0]
    assert vec.size == vector_size("fov", K, q_step=2) == vector_size("fov", K) // 2  # K = 17
    np.testing.assert_allclose(from_vector(vec, "fov", K, q_step=2), coef, atol=1e-6)
    # An asymmetric sensor has odd rows, and the check says so.
    from onboard.sensors import FovSensor

    odd = FovSensor(p_front=0.8, p_side=0.5, p_back=0.3, front_deg=40.0, back_deg=150.0)
    c2 = ExactMapper(grid, odd, "mutual", basis).coefficients(random_belief(rng, grid.n))
    assert not odd_q_negligible(c2[None, K:])


def test_coef_net_belief_coefficients_match_the_dct_sum():
    """The fixed DCT input of ``CoefNetConfig(belief_order=K)`` against the double sum
    ``c[k, l] = sum_ij a_k a_l cos(pi k (i + 1/2) / n) cos(pi l (j + 1/2) / n) x[i, j] / n``."""
    import math

    from models.nets import dct_matrix

    n, K = 12, 3
    net = build("coef", {"n": n, "out_dim": 7, "belief_order": K})
    x = torch.from_numpy(np.random.default_rng().random((2, 2, n, n))).float()
    got = net.belief_coefficients(x).view(2, K + 1, K + 1).double()

    def a(k):
        return math.sqrt((1.0 if k else 0.5) * 2.0 / n)

    for b in range(2):
        for k in range(K + 1):
            for ell in range(K + 1):
                want = sum(a(k) * a(ell) * math.cos(math.pi * k * (i + 0.5) / n)
                           * math.cos(math.pi * ell * (j + 0.5) / n) * float(x[b, 0, i, j])
                           for i in range(n) for j in range(n))
                want /= n  # scaled so that a uniform belief's constant term is 1
                assert abs(float(got[b, k, ell]) - want) < 1e-4 * (1 + abs(want))
    d = dct_matrix(n, n - 1).double()
    assert torch.allclose(d @ d.T, torch.eye(n, dtype=torch.float64), atol=1e-5)
    # The skip starts at zero and the buffer is not part of the checkpoint.
    assert "dct" not in net.state_dict()
    assert net(x).shape == (2, 7)
    rebuilt = build("coef", {"n": n, "out_dim": 7, "belief_order": K})
    rebuilt.load_state_dict(net.state_dict())
    assert torch.equal(rebuilt(x), net(x))


def test_coef_net_gate_matches_its_equation_and_starts_as_the_plain_network():
    """``gate=True``: ``out = fc3(relu(fc2 h1) * (1 + gate h1)) + skip(c)``, h1 the first hidden
    layer, written out here with the layers' weights; zero-initialised, so a new gated network
    computes what the plain one with the same other weights computes."""
    rng = np.random.default_rng()
    config = {"n": 12, "out_dim": 5, "c1": 4, "c2": 4, "c3": 4, "hidden": 6, "hidden2": 3,
              "belief_order": 2, "in_channels": 3}
    torch.manual_seed(int(rng.integers(1 << 31)))
    gated = build("coef", {**config, "gate": True}).eval()
    plain = build("coef", config).eval()
    plain.load_state_dict({k: v for k, v in gated.state_dict().items()
                           if not k.startswith("gate.")})
    x = torch.from_numpy(rng.random((4, 3, 12, 12))).float()
    with torch.no_grad():
        torch.testing.assert_close(gated(x), plain(x))
        for p in gated.gate.parameters():
            p.copy_(torch.from_numpy(rng.normal(size=tuple(p.shape))).float())
        got = gated(x).double()
    w = {k: v.double() for k, v in gated.state_dict().items()}
    with torch.no_grad():
        c = gated.belief_coefficients(x).double()
        h = torch.cat([gated.enc(x)[-1].flatten(1).double(), c], dim=1)
    for b in range(4):
        h1 = [max(0.0, float(w["fc1.bias"][i] + w["fc1.weight"][i] @ h[b])) for i in range(6)]
        h1 = torch.tensor(h1, dtype=torch.float64)
        h2 = [max(0.0, float(w["fc2.bias"][j] + w["fc2.weight"][j] @ h1))
              * (1.0 + float(w["gate.bias"][j] + w["gate.weight"][j] @ h1)) for j in range(3)]
        h2 = torch.tensor(h2, dtype=torch.float64)
        for o in range(5):
            want = float(w["fc3.bias"][o] + w["fc3.weight"][o] @ h2 + w["skip.weight"][o] @ c[b])
            assert abs(float(got[b, o]) - want) < 1e-4 * (1 + abs(want))


@pytest.mark.parametrize(("belief_order", "gate", "convs"),
                         [(0, False, 3), (0, True, 3), (2, False, 3), (5, True, 3), (5, True, 2)])
def test_fused_coef_net_computes_what_the_coef_net_computes(belief_order, gate, convs):
    """``FusedCoefNet`` merges layers (the DCT into one product, the gate into the second
    layer, the skip into the output layer): the same output as ``CoefNet`` up to float32
    rounding, on fresh random weights (gate and skip too) and inputs, in batches and alone."""
    from models.nets import FusedCoefNet

    rng = np.random.default_rng()
    torch.manual_seed(int(rng.integers(1 << 31)))
    net = build("coef", {"n": 12, "out_dim": 9, "c1": 4, "c2": 6, "c3": 8, "hidden": 10,
                         "hidden2": 7, "belief_order": belief_order, "in_channels": 3,
                         "gate": gate, "convs": convs}).eval()
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.from_numpy(rng.normal(size=tuple(p.shape)) / 3).float())
    fused = FusedCoefNet(net).eval()
    assert not any(p.requires_grad for p in fused.parameters())
    x = torch.from_numpy(rng.random((5, 3, 12, 12))).float()
    with torch.no_grad():
        want = net(x)
        for got in (fused(x), torch.cat([fused(x[i : i + 1]) for i in range(5)])):
            torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5 * float(want.abs().max()))
        # ... and the network's weights are untouched (the fused layers are copies).
        torch.testing.assert_close(net(x), want, rtol=0, atol=0)


def _feature_beliefs(rng, n=28):
    """Fresh beliefs for the feature tests: the three random shapes, one with two cells tied at
    its peak, one whose residual sits far below the log clip, the uniform one (all cells tied:
    no residual), float64 and unnormalised."""
    out = [random_belief(rng, n, shape) for shape in ("dirichlet", "peaked", "sparse")]
    tied = random_belief(rng, n, "sparse")
    tied.flat[rng.choice(n * n, 2, replace=False)] = 2 * tied.max()
    deep = np.zeros((n, n))
    deep.flat[rng.integers(n * n)] = 1.0
    deep.flat[rng.choice(n * n, 30, replace=False)] += 10.0 ** rng.uniform(-30, -12, 30)
    # A residual of float32 subnormals: its mass is under n^2 / float32's largest number, so
    # dividing by it must come before scaling by n^2 (a fresh evaluation belief had one).
    subnormal = np.zeros((n, n))
    subnormal.flat[rng.integers(n * n)] = 1.0
    subnormal.flat[rng.choice(n * n, 5, replace=False)] += 10.0 ** rng.uniform(-44, -39, 5)
    return out + [tied, deep, subnormal, np.full((n, n), 3.0)]


@pytest.mark.parametrize(("residual", "residual_linear"),
                         [(False, False), (True, False), (True, True)])
def test_numpy_features_match_the_torch_features(residual, residual_linear):
    features = BeliefFeatures(residual=residual, residual_linear=residual_linear)
    for belief in _feature_beliefs(np.random.default_rng()):
        b32 = belief.astype(np.float32)
        want = features(torch.from_numpy(b32)[None]).numpy()
        got = features.numpy(b32)
        assert got.shape == want.shape == (1, features.channels, 28, 28)
        assert got.dtype == np.float32 and np.all(np.isfinite(got))
        # Float32 rounding: the sums' order and the log's implementation (a few ulp).
        np.testing.assert_allclose(got, want, rtol=2e-6, atol=1e-7)


def _transposed_conv_loop(x, weight, bias):
    """``ConvTranspose2d(kernel 4, stride 2, padding 1)`` from its definition: input pixel
    ``(m, n)`` adds ``x[c, m, n] W[c, o, ky, kx]`` to output pixel ``(2m - 1 + ky, 2n - 1 + kx)``
    where that lies inside the ``2H x 2W`` output."""
    c_in, h, w = x.shape
    out = np.tile(bias[:, None, None], (1, 2 * h, 2 * w)).astype(np.float64)
    for c in range(c_in):
        for m in range(h):
            for n in range(w):
                for ky in range(4):
                    for kx in range(4):
                        y, z = 2 * m - 1 + ky, 2 * n - 1 + kx
                        if 0 <= y < 2 * h and 0 <= z < 2 * w:
                            out[:, y, z] += x[c, m, n] * weight[c, :, ky, kx]
    return out


def test_subpixel_up_equals_the_transposed_convolution():
    from models.nets import SubpixelUp

    torch.manual_seed(int(np.random.default_rng().integers(1 << 31)))
    up = torch.nn.ConvTranspose2d(3, 5, 4, stride=2, padding=1)
    sub = SubpixelUp(up)
    x = torch.randn(2, 3, 5, 6)
    with torch.no_grad():
        got, want = sub(x), up(x)
    assert got.shape == want.shape == (2, 5, 10, 12)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    loop = _transposed_conv_loop(x[1].double().numpy(), up.weight.detach().double().numpy(),
                                 up.bias.detach().double().numpy())
    np.testing.assert_allclose(got[1].numpy(), loop, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="kernel 4, stride 2"):
        SubpixelUp(torch.nn.ConvTranspose2d(3, 5, 3, stride=2, padding=1))
