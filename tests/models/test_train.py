"""Training helpers: rows gathered across data sets, in-place normalisation, schedules."""

import math

import numpy as np
import pytest
import torch

from models.train import _normalise, _RowSource, principal_output_layer


def test_row_source_gathers_across_parts_like_a_concatenation():
    rng = np.random.default_rng()
    a = {"search": np.zeros(7), "x": rng.normal(size=(7, 3))}
    b = {"search": np.zeros(5), "x": rng.normal(size=(5, 3))}
    rows = _RowSource([a, b])
    whole = np.concatenate([a["x"], b["x"]])
    idx = np.sort(rng.choice(12, size=6, replace=False))
    assert rows.size == 12
    assert np.array_equal(rows.gather("x", idx), whole[idx])
    assert np.array_equal(rows.column("x"), whole)
    with pytest.raises(ValueError, match="increasing"):
        rows.gather("x", idx[::-1])


def test_normalise_in_place_matches_the_formula():
    rng = np.random.default_rng()
    vec = rng.normal(size=(9000, 4)).astype(np.float32)
    mean, scale = vec.mean(axis=0), 2.5
    expected = (vec - mean) / scale
    out = _normalise(vec, mean, scale)
    assert out is vec
    assert np.allclose(out, expected, atol=1e-6)


def test_search_steps_count_from_each_search_start():
    from models.train import search_steps

    rng = np.random.default_rng()
    lengths = rng.integers(1, 6, size=12)
    ids = rng.permutation(100)[: len(lengths)]
    search = np.concatenate([np.full(L, i) for L, i in zip(lengths, ids, strict=True)])
    want = []
    for L in lengths:
        want += list(range(L))
    assert np.array_equal(search_steps(search), want)


@pytest.mark.parametrize("repeat", [1, 3])
def test_late_repeat_visits_late_greedy_beliefs_more_often(tmp_path, repeat):
    from models.train import TrainSettings, train_case
    from onboard.config import Config

    cfg = Config()
    settings = TrainSettings(epochs=1, threads=1, late_repeat=repeat, late_step=2)
    summary = train_case(cfg.grid_geometry, cfg.sensor_for("bearing"), "mutual", "coef",
                         dry_run=True, out_dir=tmp_path, settings=settings, progress=False)
    # Dry runs fly 5 steps from 2 greedy searches: steps 2-4 of each one in the training split
    # come back ``repeat - 1`` more times.
    extra = summary["samples_visited_per_epoch"] - summary["samples_train"]
    if repeat == 1:
        assert extra == 0
    else:
        assert extra in {(repeat - 1) * 3 * k for k in (1, 2)}


@pytest.mark.parametrize("schedule", ["cosine", "plateau"])
def test_fit_schedules(schedule):
    """cosine: the rate follows ``lr (1 + cos(pi f)) / 2``, ``f`` the fraction of the epochs
    done at the epoch's last batch (the time budget here is too long to bind), and training
    runs every epoch even when validation only gets worse. plateau: the rate halves after two
    epochs without improvement, and training stops after ``patience``."""
    from models.train import TrainSettings, fit

    gen = torch.Generator().manual_seed(0)
    x = torch.randn(40, 3)
    net = torch.nn.Linear(3, 1)
    # Validation targets the training cannot reach: after the first epoch it only worsens.
    y, y_val = x.sum(1, keepdim=True), -100.0 * x[:8].sum(1, keepdim=True)
    settings = TrainSettings(epochs=6, batch=10, lr=1e-2, patience=3, time_budget_s=1e9,
                             schedule=schedule)
    history = fit(net, lambda p, t: ((p - t) ** 2).mean(), x, y, x[:8], y_val, settings, gen,
                  progress=False)
    lrs = [h["lr"] for h in history]
    if schedule == "cosine":
        assert len(history) == 6
        want = [1e-2 * 0.5 * (1 + math.cos(math.pi * (e + 3 / 4) / 6)) for e in range(6)]
        np.testing.assert_allclose(lrs, want, rtol=1e-6)
    else:
        assert len(history) < 6
        assert lrs[0] == 1e-2 and min(lrs) < 1e-2


def test_init_seed_changes_the_run_not_the_data(tmp_path):
    """The same ``init_seed`` trains the same weights; another one, on the same data and
    split, other weights."""
    from models.checkpoint import read_checkpoint
    from models.train import TrainSettings, train_case
    from onboard.config import Config

    cfg = Config()
    runs = {}
    for name, init_seed in (("a", None), ("b", 0), ("c", 5)):
        summary = train_case(cfg.grid_geometry, cfg.sensor_for("bearing"), "mutual", "map",
                             dry_run=True, out_dir=tmp_path / name, progress=False,
                             settings=TrainSettings(epochs=1, threads=1, init_seed=init_seed))
        runs[name] = (summary, read_checkpoint(summary["path"])["state_dict"])
    (a, wa), (_, wb), (c, wc) = runs["a"], runs["b"], runs["c"]
    assert a["data_key"] == c["data_key"] and a["samples_val"] == c["samples_val"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert not all(torch.equal(wa[k], wc[k]) for k in wa)


def test_fit_in_bfloat16_learns_as_float32_does_and_keeps_float32_weights():
    """``precision="bfloat16"`` autocasts the training forward pass only: a small conv net fits
    a learnable target about as well as in float32 from the same start, and what comes back is
    float32 in the default layout (as checkpoints and inference expect). An unknown precision
    is refused."""
    from models.nets import CoefNet, CoefNetConfig
    from models.train import TrainSettings, fit

    x = torch.randn(256, 2, 8, 8, generator=torch.Generator().manual_seed(0))
    y = x.mean(dim=(2, 3))  # per-channel means
    loss = lambda p, t: ((p - t) ** 2).mean()  # noqa: E731
    after = {}
    for precision in ("float32", "bfloat16"):
        torch.manual_seed(0)
        net = CoefNet(CoefNetConfig(n=8, out_dim=2, c1=4, c2=8, c3=8, hidden=16, hidden2=16))
        with torch.no_grad():
            before = float(loss(net(x), y))
        settings = TrainSettings(epochs=15, batch=32, lr=3e-3, time_budget_s=1e9,
                                 schedule="cosine", precision=precision)
        fit(net, loss, x, y, x[:64], y[:64], settings, torch.Generator().manual_seed(1),
            progress=False)
        with torch.no_grad():
            after[precision] = float(loss(net(x), y))
        assert after[precision] < 0.5 * before, (precision, before, after)
        for p in net.parameters():
            assert p.dtype == torch.float32 and p.is_contiguous()
    assert after["bfloat16"] < 1.5 * after["float32"], after
    with pytest.raises(ValueError, match="precision"):
        fit(net, loss, x, y, x, y, TrainSettings(precision="float16"), torch.Generator(),
            progress=False)
    with pytest.raises(ValueError, match="loss_precision"):
        fit(net, loss, x, y, x, y, TrainSettings(loss_precision="float16"), torch.Generator(),
            progress=False)


def test_fit_flushes_subnormals_to_zero_while_it_runs_and_not_after():
    from models.train import TrainSettings, fit

    seen = []

    def loss(p, t):
        seen.append(float(torch.tensor([1e-39]) * 2.0))  # a subnormal float32 product
        return ((p - t) ** 2).mean()

    x, y = torch.randn(16, 3), torch.randn(16, 2)
    fit(torch.nn.Linear(3, 2), loss, x, y, x, y, TrainSettings(epochs=1, batch=8),
        torch.Generator().manual_seed(0), progress=False)
    assert seen and all(v == 0.0 for v in seen), seen
    assert float(torch.tensor([1e-39]) * 2.0) == pytest.approx(2e-39, rel=1e-6)


def test_auto_precision_is_bfloat16_only_where_the_cpu_multiplies_it_natively(monkeypatch):
    """"auto" resolves by the CPU (emulated bfloat16 was 26 times slower than float32 on an
    AVX2 CPU); an explicit precision is kept either way. The FOV coefficient network, the one
    trained in bfloat16, asks for "auto"."""
    from models import train
    from models.train import TrainSettings, default_settings, resolve_precision

    # The real probe answers a bool on this CPU (asked before it is replaced below).
    assert isinstance(train.native_bfloat16(), bool)
    for native, expect in ((True, "bfloat16"), (False, "float32")):
        monkeypatch.setattr(train, "native_bfloat16", lambda native=native: native)
        got = resolve_precision(TrainSettings(precision="auto", loss_precision="auto"))
        assert (got.precision, got.loss_precision) == (expect, expect)
        kept = resolve_precision(TrainSettings(precision="bfloat16", loss_precision="float32"))
        assert (kept.precision, kept.loss_precision) == ("bfloat16", "float32")
    fov = default_settings("coef", "fov", "mutual")
    assert (fov.precision, fov.loss_precision) == ("auto", "auto")


def test_fit_keeps_the_moving_average_of_the_weights():
    """``ema_decay``: after every step ``a <- d a + (1 - d) w``; the weights validated and
    returned are ``a``, while training itself runs on ``w`` (here against a plain loop of the
    same Adam steps on the same batches)."""
    from models.train import TrainSettings, _batches, fit

    x = torch.randn(50, 3)
    y = x @ torch.tensor([[1.0], [-2.0], [0.5]]) + 0.1 * torch.randn(50, 1)
    loss = lambda p, t: ((p - t) ** 2).mean()  # noqa: E731
    torch.manual_seed(3)
    net = torch.nn.Linear(3, 1)
    start = {k: v.clone() for k, v in net.state_dict().items()}
    settings = TrainSettings(epochs=1, batch=8, lr=5e-2, time_budget_s=1e9, schedule="plateau",
                             ema_decay=0.7)
    fit(net, loss, x, y, x[:10], y[:10], settings, torch.Generator().manual_seed(1),
        progress=False)

    ref = torch.nn.Linear(3, 1)
    ref.load_state_dict(start)
    opt = torch.optim.Adam(ref.parameters(), lr=5e-2, fused=True)
    average = [p.detach().clone() for p in ref.parameters()]
    for idx in _batches(len(x), 8, torch.Generator().manual_seed(1)):
        opt.zero_grad()
        loss(ref(x[idx]), y[idx]).backward()
        opt.step()
        average = [0.7 * a + 0.3 * p.detach() for a, p in zip(average, ref.parameters(),
                                                               strict=True)]
    for got, want, raw in zip(net.parameters(), average, ref.parameters(), strict=True):
        torch.testing.assert_close(got.detach(), want, rtol=1e-5, atol=1e-6)
        assert not torch.allclose(got, raw)  # the average, not the last weights


def test_principal_output_layer_spans_the_leading_principal_directions():
    """Against numpy's full SVD, written out: targets with a known steep spectrum; the layer's
    columns are the leading right singular vectors (up to sign) times the standard deviation
    along them, and its bias the targets' mean."""
    rng = np.random.default_rng(int(np.random.SeedSequence().entropy % 2**32))
    n, d, k = 600, 40, 5
    basis = np.linalg.qr(rng.normal(size=(d, d)))[0]
    spread = 2.0 ** -np.arange(d)  # well separated, so the directions are well defined
    y = rng.normal(size=(n, d)) * spread @ basis.T + rng.normal(size=d)
    layer = torch.nn.Linear(k, d)
    principal_output_layer(layer, torch.from_numpy(y).float(), torch.Generator().manual_seed(0))
    mean = y.mean(0)
    _, s, vt = np.linalg.svd(y - mean, full_matrices=False)
    w = layer.weight.detach().double().numpy()
    np.testing.assert_allclose(layer.bias.detach().numpy(), mean, atol=1e-5)
    for j in range(k):
        expect = vt[j] * s[j] / np.sqrt(n - 1)
        sign = np.sign(w[:, j] @ expect)
        np.testing.assert_allclose(sign * w[:, j], expect, atol=2e-3 * s[0] / np.sqrt(n))


def test_principal_output_layer_with_fewer_targets_than_inputs_sets_what_they_give():
    """Five targets have four directions about their mean: the first four inputs get them,
    the other inputs' weights stay as they were."""
    layer = torch.nn.Linear(8, 6)
    before = layer.weight.detach().clone()
    y = torch.randn(5, 6)
    principal_output_layer(layer, y, torch.Generator().manual_seed(0))
    w = layer.weight.detach()
    assert torch.equal(w[:, 4:], before[:, 4:])
    _, s, _ = np.linalg.svd((y - y.mean(0)).numpy(), full_matrices=False)
    np.testing.assert_allclose(w[:, :4].norm(dim=0).numpy(), s[:4] / 2.0, rtol=1e-4)
    with pytest.raises(ValueError, match="two targets"):
        principal_output_layer(layer, y[:1], torch.Generator().manual_seed(0))
