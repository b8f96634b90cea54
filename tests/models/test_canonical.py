"""Canonicalised networks: each belief moved to one orientation of the field's eight before the
network, the output moved back after it (``models.augment.canonical_elements``)."""

import numpy as np
import pytest
import torch

from models.augment import ELEMENTS, canonical_elements, per_element, transform_features
from models.checkpoint import Inference, checkpoint_path, read_checkpoint
from tests.conftest import random_belief
from tests.models.conftest import CASES, grid_np
from tests.models.test_symmetrise import _as_array, _moved_output


def _mean_offset(belief: np.ndarray) -> tuple[float, float]:
    """The belief's mean (row, column) minus the field's centre, in cells: a loop over cells."""
    n = belief.shape[0]
    total = row = col = 0.0
    for i in range(n):
        for j in range(n):
            total += belief[i, j]
            row += belief[i, j] * (i - (n - 1) / 2)
            col += belief[i, j] * (j - (n - 1) / 2)
    return row / total, col / total


@pytest.mark.parametrize("n", [9, 21, 28])
def test_canonical_element_puts_the_mean_in_the_octant(n):
    rng = np.random.default_rng()
    beliefs = np.stack([random_belief(rng, n, kind) for kind in ("dirichlet", "peaked", "sparse")
                        for _ in range(4)])
    elements = canonical_elements(torch.from_numpy(beliefs))
    for b, e in zip(beliefs, elements.tolist(), strict=True):
        row, col = _mean_offset(grid_np(b, ELEMENTS[e]))
        assert row >= col - 1e-9 and col >= -1e-9, (row, col)
        # The same canonical belief from every one of its eight views.
        want = grid_np(b, ELEMENTS[e])
        for g in ELEMENTS:
            view = grid_np(b, g)
            e2 = int(canonical_elements(torch.from_numpy(view)[None])[0])
            np.testing.assert_allclose(grid_np(view, ELEMENTS[e2]), want, rtol=0, atol=0)


def test_per_element_equals_the_loop_over_rows():
    rng = np.random.default_rng()
    x = torch.from_numpy(rng.normal(size=(20, 2, 7, 7)))
    elements = torch.from_numpy(rng.integers(0, len(ELEMENTS), 20))
    got = per_element(x, elements, transform_features)
    for row in range(20):
        want = transform_features(x[row : row + 1], ELEMENTS[int(elements[row])])[0]
        assert torch.equal(got[row], want)


def _canonical(dry_models, modality, metric, kind, symmetry="none", fp16_linear=True):
    ckpt = read_checkpoint(checkpoint_path(modality, metric, kind, dry_models))
    ckpt["canonical"] = True  # any weights: equivariance comes from the construction
    return Inference(ckpt, symmetry=symmetry, fp16_linear=fp16_linear)


@pytest.mark.parametrize("kind", ["map", "coef"])
@pytest.mark.parametrize(("modality", "metric"), CASES, ids=lambda v: str(v))
def test_canonical_inference_is_exactly_equivariant(dry_models, modality, metric, kind):
    net = _canonical(dry_models, modality, metric, kind)
    d4 = _canonical(dry_models, modality, metric, kind, "d4")
    run = net.map if kind == "map" else net.coefficients
    belief = random_belief(np.random.default_rng(), net.n, "peaked")
    out = run(belief)
    scale = np.abs(_as_array(net, out)).max()
    for g in ELEMENTS:
        got = _as_array(net, run(grid_np(belief, g)))
        assert np.abs(got - _moved_output(net, out, g)).max() <= 2e-5 * scale, g
    # "d4" on a canonical network is the single canonical pass.
    np.testing.assert_array_equal(_as_array(net, (d4.map if kind == "map" else
                                                  d4.coefficients)(belief)), _as_array(net, out))


@pytest.mark.parametrize(("modality", "kind"),
                         [("bearing", "map"), ("bearing", "coef"), ("fov", "map")])
def test_canonical_raw_batch_agrees_with_single_inference(dry_models, modality, kind):
    # float32 weights: ``raw`` is the float32 eager network (float16 weights differ by ~1e-4).
    # The FOV map's single pass leaves its graph's output headings first and puts them last
    # in the move back's gather; ``raw`` runs ``MapNet.forward`` (headings last). (The FOV
    # coefficients' one gather has its own test below.)
    net = _canonical(dry_models, modality, "mutual", kind, fp16_linear=False)
    rng = np.random.default_rng()
    beliefs = np.stack([random_belief(rng, net.n, "peaked") for _ in range(6)])
    raw = net.raw(torch.from_numpy(beliefs.astype(np.float32))).numpy()
    for b, y in zip(beliefs, raw, strict=True):
        if kind == "map":
            want = net.map(b)
            got = np.exp(y.astype(np.float64))
            np.testing.assert_allclose(got / got.sum(), want, rtol=1e-4, atol=1e-7 * want.max())
        else:
            want = _as_array(net, net.coefficients(b)).ravel()
            got = y * net._scale + net._mean.numpy()
            assert np.abs(got - want).max() <= 1e-5 * np.abs(want).max()


def test_canonical_fov_coefficients_come_out_whole_from_one_gather(dry_models):
    """A canonical SE(2) coefficient network symmetrises the q = 0 row in its output layer
    and returns the full complex array by one gather: the same coefficients as the eager
    network's output denormalised, moved back and decoded by ``from_vector``."""
    from models.coefs import from_vector

    net = _canonical(dry_models, "fov", "mutual", "coef", fp16_linear=False)
    assert net._gather_full
    # Weights whose q = 0 row is far from symmetric: the dry-run network's output is the mean.
    gen = torch.Generator().manual_seed(int(np.random.default_rng().integers(1 << 31)))
    ckpt = dict(net.ckpt, state_dict={k: (torch.randn(v.shape, generator=gen) / v.shape[-1] ** 0.5
                                          if k.startswith("fc") else v)
                                      for k, v in net.ckpt["state_dict"].items()})
    net = Inference(ckpt, fp16_linear=False)
    rng = np.random.default_rng()
    beliefs = np.stack([random_belief(rng, net.n, kind) for kind in ("dirichlet", "peaked",
                                                                    "sparse")])
    raw = net.raw(torch.from_numpy(beliefs.astype(np.float32))).numpy()
    for b, y in zip(beliefs, raw, strict=True):
        want = from_vector(y * net._scale + net._mean.numpy(), "fov", net.order, net.q_step)
        got = net.coefficients(b)
        assert got.shape == want.shape and got.dtype == np.complex128
        assert np.abs(got - want).max() <= 1e-5 * np.abs(want).max()


def test_canonical_fov_coefficients_in_int8_keep_the_rounding_of_normalised_weights(dry_models):
    """Folding the output's scale into int8 weights would shrink them under the observer's
    smallest step (float32's eps): with the shipped networks' scale (1e-5) that was 9 times
    the rounding error. The gathered coefficients' int8 error stays that of the network's
    own normalised output layer, measured in the same units."""
    from models.checkpoint import half_linear

    net = _canonical(dry_models, "fov", "mutual", "coef", fp16_linear=False)
    rng = np.random.default_rng()
    gen = torch.Generator().manual_seed(int(rng.integers(1 << 31)))
    state = {k: (torch.randn(v.shape, generator=gen) / v.shape[-1] ** 0.5 if k.startswith("fc")
                 else v) for k, v in net.ckpt["state_dict"].items()}
    ckpt = dict(net.ckpt, state_dict=state, coef_scale=1.4e-5,
                coef_mean=torch.from_numpy(1e-3 * rng.standard_normal(net._mean.shape)
                                           .astype(np.float32)))
    exact, rounded = Inference(ckpt, fp16_linear=False), Inference(ckpt)
    assert rounded.fp16_linear and rounded.int8_linear
    own = half_linear(torch.nn.Sequential(exact.net.fc3))
    inputs = []
    hook = exact.net.fc3.register_forward_hook(lambda m, args, out: inputs.append(args[0]))
    for kind in ("dirichlet", "peaked", "sparse"):
        b = random_belief(rng, exact.n, kind)
        exact.raw(torch.from_numpy(b.astype(np.float32))[None])  # the output layer's input
        with torch.inference_mode():  # that layer's own int8 error, in coefficient units
            h = inputs[-1]
            own_err = float((own(h) - exact.net.fc3(h)).pow(2).mean().sqrt()) * exact._scale
        err = np.sqrt(np.mean(np.abs(rounded.coefficients(b) - exact.coefficients(b)) ** 2))
        # About half the full array is zero (odd q), so its RMS reads about 0.7 of the layer's.
        assert err <= 1.5 * own_err, (kind, err, own_err)
    hook.remove()


def test_canonical_training_is_stored_and_kept_by_fine_tuning(tmp_path, config):
    from models.train import TrainSettings, train_case

    grid, sensor = config.grid_geometry, config.sensor_for("bearing")
    settings = TrainSettings(epochs=1, canonical=True)
    train_case(grid, sensor, "mutual", "coef", dry_run=True, out_dir=tmp_path / "a",
               settings=settings, progress=False)
    path = checkpoint_path("bearing", "mutual", "coef", tmp_path / "a")
    assert read_checkpoint(path)["canonical"] is True
    with pytest.raises(ValueError, match="canonical"):
        train_case(grid, sensor, "mutual", "coef", dry_run=True, out_dir=tmp_path / "b",
                   settings=TrainSettings(epochs=1), progress=False, init_from=path)


def test_single_belief_element_puts_the_mean_in_the_octant():
    from models.augment import canonical_element

    rng = np.random.default_rng()
    for kind in ("dirichlet", "peaked", "sparse"):
        b = random_belief(rng, 21, kind).astype(np.float32)  # the inference path's dtype
        row, col = _mean_offset(grid_np(b.astype(np.float64), ELEMENTS[canonical_element(b)]))
        assert row >= col - 1e-6 and col >= -1e-6, (kind, row, col)


@pytest.mark.parametrize("what", ["bearing map", "fov map", "cosine", "se2"])
def test_signed_permutation_reproduces_every_element(what):
    from models.augment import signed_permutation, transform_coefficients, transform_maps
    from models.coefs import vector_size

    shapes = {"bearing map": (1, 9, 9), "fov map": (1, 9, 9, 12),
              "cosine": (1, vector_size("bearing", 5)), "se2": (1, vector_size("fov", 4, 2))}
    shape = shapes[what]

    def move(y, g):
        if what.endswith("map"):
            return transform_maps(y, g, what.split()[0])
        if what == "cosine":
            return transform_coefficients(y, g, "bearing", 5)
        return transform_coefficients(y, g, "fov", 4, q_step=2)

    v = torch.from_numpy(np.random.default_rng().normal(size=shape))
    for g in ELEMENTS:
        index, sign = signed_permutation(lambda y, g=g: move(y, g), shape)
        want = move(v, g).reshape(-1).numpy()
        np.testing.assert_allclose(sign * v.reshape(-1).numpy()[index], want, rtol=0,
                                   atol=1e-12)


def test_signed_permutation_refuses_other_maps():
    from models.augment import signed_permutation

    with pytest.raises(ValueError, match="not a signed permutation"):
        signed_permutation(lambda y: 0.5 * y, (1, 4))
    with pytest.raises(ValueError, match="not a signed permutation"):
        signed_permutation(lambda y: torch.ones_like(y), (1, 4))
