"""Training: data -> network -> checkpoint and model card (a trainer that knows no model).

``train_case`` loads (or generates) the case's search data (plus ``extra_greedy`` greedy
searches from the next seed, for training only), splits it by search (10 % of the searches
held out), fits one network with Adam on batches moved by a random symmetry of the field
(``models.augment``), reports the validation loss every epoch, stops early when it has not
improved for ``patience`` epochs or before an epoch would end past the time budget, keeps the
best epoch's weights, and writes ``models/<modality>_<metric>_<kind>.pt`` plus a card ``.md``
beside it.

Losses: map networks minimise ``D(phi || phi_nn)`` (the evaluation metric itself; the
log-softmax output keeps the very peaky Fisher maps representable). Coefficient networks
minimise, after ``warmup_epochs`` of ``warmup_loss``, one of the mean absolute error of the
normalised coefficients (``l1``, the paper's), the squared error (``mse``) or the
reconstruction KL (``kl``, the evaluation's ``D(phi~ || phi~_nn)`` plus 0.1 L1; the default,
after L1 for bearing and MSE for FOV); the card records every epoch's loss.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from models.augment import (
    canonical_elements,
    per_element,
    transform_coefficients,
    transform_features,
    transform_maps,
)
from models.checkpoint import MODELS_DIR, checkpoint_path, save_checkpoint
from models.coefs import (
    from_vector,
    odd_q_negligible,
    reconstruction_kl,
    to_vectors,
    vector_size,
)
from models.data import DataSpec, load_or_generate
from models.losses import coefficient_loss
from models.nets import BeliefFeatures, CoefNetConfig, MapNetConfig, build, kl_loss
from onboard.geometry import Grid
from onboard.mappers import basis_for
from onboard.sensors import Sensor

log = logging.getLogger(__name__)

# Searches per controller (x 20 steps). Mixed controllers make the networks robust to beliefs
# from planners other than the greedy one (see the evaluation's --controller).
TRAIN_COUNTS = {
    "bearing": {"greedy": 1200, "random": 400, "lawnmower": 400},
    "fov": {"greedy": 500, "random": 150, "lawnmower": 150},
}
# More greedy searches from seed + 1, training only (``onboard train``'s default
# ``--extra-greedy``): the evaluation flies the greedy controller, and data, not epochs, limited
# the first networks.
EXTRA_GREEDY = {"bearing": 4800, "fov": 1500}
DRY_RUN_COUNTS = {"greedy": 2, "random": 1, "lawnmower": 1}
SCHEDULES = ("plateau", "cosine")  # TrainSettings.schedule
PRECISIONS = ("float32", "bfloat16", "auto")  # TrainSettings.precision, .loss_precision


def native_bfloat16() -> bool:
    """Whether this CPU multiplies bfloat16 matrices natively (AVX-512 BF16, AMX, or Arm's
    BF16), as oneDNN finds it. Without, bfloat16 is emulated: on an AVX2-only CPU a
    128 x 384 -> 10 710 layer's forward and backward took 1.49 s in bfloat16 against
    0.057 s in float32, where a CPU with bfloat16 matrix units had halved the float32 time."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def resolve_precision(settings: TrainSettings) -> TrainSettings:
    """``settings`` with each "auto" precision made "bfloat16" where the CPU has it natively
    (``native_bfloat16``) and "float32" elsewhere; the card then says which ran."""
    native = "bfloat16" if native_bfloat16() else "float32"
    return replace(settings, **{name: native for name in ("precision", "loss_precision")
                                if getattr(settings, name) == "auto"})


def default_net(kind: str, modality: str, grid: Grid, order: int,
                q_step: int = 1, metric: str | None = None) -> MapNetConfig | CoefNetConfig:
    if kind == "map":
        out = 1 if modality == "bearing" else grid.headings
        return MapNetConfig(n=grid.n, out_channels=out)
    if modality == "bearing":
        # Twice the default encoder: with augmentation it learned a little faster per epoch
        # (validation D(phi~ || phi~_nn) 0.0121 against 0.0128 in 5 minutes) at 0.25 ms.
        # Fisher also reads the belief's own cosine coefficients: with them (and late_repeat)
        # greedy-evaluation D(phi~ || phi~_nn) 0.0137 -> 0.0110 in the same 840 s. And the
        # gate: Fisher 0.00136 and 0.00162 in two runs against 0.00166-0.00189 in four
        # without; bearing MI 0.0076 against 0.0070, so not for MI. Fisher's second hidden
        # layer 384 wide, not 128: 0.00051 -> 0.00038 (256: 0.00045) for two small layers.
        # MI's encoder has the default widths: on two threads its epochs take half the time,
        # and 23 of them in the 840 s read 0.0036 against the wide encoder's 11 on one thread,
        # 0.0035, at 0.43 ms a call against 0.60 (AVX2 CPU).
        fisher = metric == "fisher"
        widths = dict(c1=16, c2=32, c3=64) if fisher else {}
        return CoefNetConfig(n=grid.n, out_dim=vector_size(modality, order), **widths,
                             hidden=256, hidden2=384 if fisher else 128,
                             belief_order=order if fisher else 0, gate=fisher)
    # FOV: the output layer (hidden2 x 21 420, or x 10 710 for even q only) is the cost. Its
    # width bounds the rank of what the network can say: projected on the training maps' top
    # 96 principal components the greedy evaluation's true coefficients already read
    # D(phi~ || phi~_cut) 0.024, which is where the 96-wide network was (0.0236); 256 0.010,
    # 384 0.0074, 512 0.0057 (in the beliefs' own orientations; in the canonical one the
    # networks see, every fourth belief: 128 0.0042, 256 0.0019, 384 0.0011, 512 0.0007).
    # Trained with the current recipe (float32, PCA start), 256 read 0.00994 and 384
    # 0.00996: the KL steps that
    # fit in the 840 s bound it, not the width, and 256 is a third fewer weights (its output
    # layer in int8, ``models.checkpoint.half_linear``, for the time). The gate
    # (products of hidden features ahead of that layer) took the 96-wide network from 0.0250
    # to 0.0236.
    return CoefNetConfig(n=grid.n, out_dim=vector_size(modality, order, q_step), hidden=128,
                         hidden2=256 if q_step == 2 else 192, gate=True)


@dataclass(frozen=True)
class TrainSettings:
    epochs: int = 40
    batch: int = 128
    lr: float = 2e-3
    weight_decay: float = 0.0
    patience: int = 4
    time_budget_s: float = 840.0
    coef_loss: str = "l1"
    # Epochs with ``warmup_loss`` before ``coef_loss`` (coefficient networks): the
    # reconstruction KL learns slowly from a random start, the plain losses quickly.
    warmup_epochs: int = 0
    warmup_loss: str = "l1"
    warmup_lr: float = 2e-3
    augment: bool = True  # a random D4 element per batch (models/augment.py)
    even_q: bool = True  # FOV: predict only the even-q rows when the odd ones are zero
    threads: int = 2
    val_fraction: float = 0.1
    controllers: tuple[str, ...] | None = None  # train on these controllers' beliefs only
    # Greedy beliefs from step ``late_step`` on (concentrated, the hardest) appear this many
    # times per epoch.
    late_repeat: int = 1
    late_step: int = 10
    # "plateau": halve the rate after two epochs without a better validation loss, stop early
    # after ``patience``. "cosine": anneal the rate from ``lr`` to zero along a half cosine of
    # the phase's time budget (or its epochs, whichever runs out first), every batch, and train
    # to the end of it; the best validation epoch is still the one kept.
    schedule: str = "plateau"
    # Seed of the initial weights, the batch order and the augmentation; None: the data seed.
    # Another value on the same data measures a recipe's run-to-run scatter.
    init_seed: int | None = None
    # Move every belief (and its target) to its canonical orientation
    # (``models.augment.canonical_elements``) instead of augmenting: the network learns one
    # octant of the input space, and inference canonicalises too (stored in the checkpoint).
    canonical: bool = False
    # A third input channel, the belief without its peak (``BeliefFeatures.residual``).
    residual: bool = False
    # Another, the same residual without the log (``BeliefFeatures.residual_linear``).
    residual_linear: bool = False
    # The training batches' forward pass: "bfloat16" autocasts it (the weights, the loss, the
    # optimiser and validation stay float32; inference is float32 whatever the training); on a
    # CPU with bfloat16 matrix units a step takes about half the time, on one without many
    # times longer. "auto": bfloat16 where the CPU has it natively (``resolve_precision``).
    precision: str = "float32"
    # The training batches' loss: "bfloat16" autocasts the KL loss's SE(2) reconstruction
    # products (the divergence and validation stay float32; cosine reconstructions are float64
    # and unaffected). "auto" as for ``precision``.
    loss_precision: str = "float32"
    # Weight of the L1 term added to the "kl" coefficient loss (a gradient where the clip
    # flattens the KL's).
    kl_l1_weight: float = 0.1
    # This many mixture beliefs for training only: a peak on one cell plus an early belief's
    # spread (``models.data.mixture_beliefs``), the early concentration searches rarely make.
    mixtures: int = 0
    # > 0: validate and keep an exponential moving average of the weights, updated after every
    # step with this decay (0.999: a half-life of about 700 steps), instead of the weights
    # themselves; training goes on from the raw weights. Main phase only (not the warm-up).
    ema_decay: float = 0.0
    # Coefficient networks: start the output layer from the training targets' principal
    # directions (``principal_output_layer``) instead of at random.
    pca_init: bool = False


def default_settings(kind: str, modality: str, metric: str | None = None) -> TrainSettings:
    """Per-case defaults that worked: the FOV map needs a gentler rate; coefficient networks
    warm up on L1 (bearing) or MSE (FOV, which stalls on L1), then train on the evaluation's
    reconstruction KL with the rate annealed over the time that is left (all three were still
    improving when the 840 s ran out; the anneal lowered their validation reconstruction KL by
    12-22 %, see the cards). ``canonical`` where one canonical pass beat the augmented
    network's D4 average on the greedy evaluation (FOV map 0.020 against 0.030, FOV
    coefficients 0.025 against 0.049, Fisher coefficients 0.0063 against 0.0064); not for the
    bearing maps and bearing MI coefficients (0.017 against 0.015), whose average is better.
    ``residual`` (the belief without its peak as a third input) for the bearing networks,
    whose late searches concentrate on one cell (10 % of greedy beliefs; FOV 0.2 %), and
    ``residual_linear`` (the same residual without the log: such a belief's map is linear in it
    to first order) for them too (greedy D(phi~ || phi~_nn) Fisher 0.00136 -> 0.00090, MI
    0.0070 / 0.0039 -> 0.0035 / 0.0015 single / D4-averaged; D(phi || phi_nn) Fisher 0.0156 /
    0.0092 -> 0.0048 / 0.0028, MI 0.0102 / 0.0061 -> 0.0043 / 0.0022). The KL
    loss's L1 term weighs 0.1, or 0.01 for FOV, the weight its shipped network was trained
    with: the weight made no measurable difference (greedy D(phi~ || phi~_nn) with 0.01
    against 0.1: bearing MI 0.0071 against 0.0070, Fisher 0.0018 against 0.0017, FOV 0.0251
    against 0.0254, the last on other data). The Fisher coefficient network trains on 10 000
mixture beliefs too (a peak on one cell and an early belief's spread, which searches rarely
make: one such belief held a third of its greedy-evaluation error, 0.00077 -> 0.00053),
warms up for two epochs, not four, and visits late beliefs once per epoch (0.00054 ->
0.00051)."""
    if modality == "fov" and kind == "map":  # canonical: greedy kl_map 0.036 -> 0.020
        return TrainSettings(lr=5e-4, canonical=True)
    if modality == "fov" and kind == "coef":
        # bfloat16 network and reconstruction with the targets prepared once (a KL epoch 31 ->
        # 18 s) where the CPU has bfloat16 ("auto"; emulated it is 26 times slower than
        # float32); time ends the KL phase, so the epoch count is set out of its way. The
        # output layer starts from the targets' principal directions (``pca_init``: 0.0108 ->
        # 0.0082), 20 MSE warm-up epochs (float32: 0.0110 against 0.0100 with 12; 4 and 28
        # read worse), late greedy beliefs twice per epoch (their error dominates: 0.00994 ->
        # 0.00937).
        return TrainSettings(epochs=80, coef_loss="kl", warmup_loss="mse", warmup_epochs=20,
                             warmup_lr=5e-4, lr=2e-4, schedule="cosine", canonical=True,
                             kl_l1_weight=0.01, precision="auto", loss_precision="auto",
                             pca_init=True, late_repeat=2)
    if kind == "coef":  # the KL phase diverged at 2e-3; late greedy beliefs twice per epoch
        # Fisher: two warm-up epochs, not four, mixture beliefs (``TrainSettings.mixtures``)
        # and no late repeats (its error is on early beliefs).
        fisher = metric == "fisher"
        return TrainSettings(coef_loss="kl", warmup_loss="l1", warmup_epochs=2 if fisher else 4,
                             lr=3e-4, late_repeat=1 if fisher else 2, schedule="cosine",
                             canonical=metric != "mutual", residual=True, residual_linear=True,
                             mixtures=10_000 if fisher else 0)
    bearing = modality == "bearing"
    return TrainSettings(residual=bearing, residual_linear=bearing)


def split_by_search(search_ids: np.ndarray, fraction: float, rng: np.random.Generator):
    """Row indices of training and validation sets; whole searches go to one side."""
    ids = np.unique(search_ids)
    n_val = max(1, int(round(fraction * len(ids))))
    val_ids = rng.choice(ids, size=n_val, replace=False)
    is_val = np.isin(search_ids, val_ids)
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def _batches(n: int, batch: int, gen: torch.Generator | None):
    order = torch.randperm(n, generator=gen) if gen is not None else torch.arange(n)
    for i in range(0, n, batch):
        yield order[i : i + batch]


def fit(net, loss_fn, x, y, x_val, y_val, settings: TrainSettings, gen: torch.Generator,
        progress: bool = True, label: str = "", augment=None, first_epoch: int = 1,
        time_offset_s: float = 0.0):
    """Adam with ``settings.schedule`` (plateau and early stopping, or a cosine anneal over the
    time budget); returns the history (best weights kept).

    ``augment(x, y, element)`` transforms a training batch by a D4 element drawn from ``gen``
    (validation batches are left as they are). Stops after ``settings.epochs`` epochs, after
    ``patience`` epochs without improvement, or before an epoch that would end past
    ``time_budget_s`` (of this call). Epochs are numbered from ``first_epoch`` and timed from
    ``time_offset_s``, so a second phase continues the first one's history.
    """
    if settings.schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {SCHEDULES}, got {settings.schedule!r}")
    for name in ("precision", "loss_precision"):
        if getattr(settings, name) not in PRECISIONS:
            raise ValueError(f"{name} must be one of {PRECISIONS}, got "
                             f"{getattr(settings, name)!r}")
    settings = resolve_precision(settings)
    # Flush subnormal floats (under float32's 1.2e-38) to zero while training: arithmetic on
    # them is microcoded, many times slower, and a training step makes them (squares of tiny
    # gradients, for one). The FOV coefficient network's MSE warm-up epochs took 13-14 s with
    # them and 5 s without, to the same losses at five figures. ``fit``
    # turns it off again on return.
    flushing = torch.set_flush_denormal(True)
    try:
        return _fit(net, loss_fn, x, y, x_val, y_val, settings, gen, progress, label, augment,
                    first_epoch, time_offset_s)
    finally:
        if flushing:
            torch.set_flush_denormal(False)


def _fit(net, loss_fn, x, y, x_val, y_val, settings, gen, progress, label, augment,
         first_epoch, time_offset_s):
    from tqdm import tqdm

    from models.augment import ELEMENTS

    cosine = settings.schedule == "cosine"
    # Channels-last convolutions (image batches) and the fused Adam step: the same arithmetic,
    # about 10 % faster.
    images = x.dim() == 4
    net.to(memory_format=torch.channels_last if images else torch.contiguous_format)
    opt = torch.optim.Adam(net.parameters(), lr=settings.lr, weight_decay=settings.weight_decay,
                           fused=True)
    params = list(net.parameters())
    average = [p.detach().clone() for p in params] if settings.ema_decay > 0 else None

    def forward(xb):
        if images:
            xb = xb.contiguous(memory_format=torch.channels_last)
        if settings.precision == "float32":
            return net(xb)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return net(xb).float()
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=1)
    steps = math.ceil(len(x) / settings.batch)
    best, best_state, since_best = math.inf, None, 0
    history = []
    t0 = time.perf_counter()

    def anneal(epoch_done: float) -> None:
        """Cosine rate at the larger of the time and epoch fractions of the phase done."""
        frac = max((time.perf_counter() - t0) / settings.time_budget_s,
                   epoch_done / settings.epochs) if settings.time_budget_s > 0 else 1.0
        for group in opt.param_groups:
            group["lr"] = settings.lr * 0.5 * (1.0 + math.cos(math.pi * min(frac, 1.0)))

    for epoch in range(first_epoch, first_epoch + settings.epochs):
        net.train()
        total, count = 0.0, 0
        bar = tqdm(_batches(len(x), settings.batch, gen), total=steps, leave=False,
                   desc=f"{label} epoch {epoch}", disable=not progress)
        for step, idx in enumerate(bar):
            if cosine:
                anneal(epoch - first_epoch + step / steps)
            xb, yb = x[idx], y[idx]
            if augment is not None:
                g = ELEMENTS[int(torch.randint(len(ELEMENTS), (1,), generator=gen))]
                xb, yb = augment(xb, yb, g)
            pred = forward(xb)
            with torch.autocast("cpu", dtype=torch.bfloat16,
                                enabled=settings.loss_precision == "bfloat16"):
                loss = loss_fn(pred, yb)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if average is not None:
                with torch.no_grad():
                    torch._foreach_lerp_(average, params, 1.0 - settings.ema_decay)
            total += loss.item() * len(idx)
            count += len(idx)
        net.eval()
        if average is not None:  # validate (and keep) the average; train on from the raw
            raw = [p.detach().clone() for p in params]
            with torch.no_grad():
                torch._foreach_copy_(params, average)
        with torch.inference_mode():
            val = sum(
                float(loss_fn(net(x_val[i]), y_val[i])) * len(i)
                for i in _batches(len(x_val), 512, None)
            ) / len(x_val)
        if not cosine:
            sched.step(val)
        elapsed = time.perf_counter() - t0
        improved = val < best
        if improved:
            best, since_best = val, 0
            best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
        else:
            since_best += 1
        if average is not None:
            with torch.no_grad():
                torch._foreach_copy_(params, raw)
        lr = opt.param_groups[0]["lr"]
        history.append({"epoch": epoch, "train": total / count, "val": val,
                        "time_s": time_offset_s + elapsed, "lr": lr})
        msg = (f"{label} epoch {epoch:3d}  train {total / count:.5f}  val {val:.5f}"
               f"{'  *' if improved else ''}  lr {lr:.1e}  {time_offset_s + elapsed:.0f} s")
        log.info(msg)
        if since_best >= settings.patience and not cosine:
            log.info("%s early stop: no improvement for %d epochs", label, settings.patience)
            break
        done = epoch - first_epoch + 1
        if elapsed * (done + 1) / done > settings.time_budget_s:
            log.info("%s time budget %.0f s: no time for another epoch", label,
                     settings.time_budget_s)
            break
    net.to(memory_format=torch.contiguous_format)
    net.load_state_dict(best_state)
    return history


class _RowSource:
    """Rows of several cached data sets, addressed by one global index (without loading whole
    arrays: an FOV set with its maps and coefficients runs to gigabytes)."""

    def __init__(self, parts: list[dict]):
        self.parts = parts
        self.starts = np.cumsum([0] + [len(p["search"]) for p in parts])
        self.size = int(self.starts[-1])

    def column(self, key: str) -> np.ndarray:
        return np.concatenate([np.asarray(p[key]) for p in self.parts])

    def gather(self, key: str, idx: np.ndarray) -> np.ndarray:
        """Rows ``idx`` (increasing) of ``key``, in memory."""
        idx = np.asarray(idx)
        if np.any(np.diff(idx) <= 0):
            raise ValueError("row indices must be strictly increasing")
        out = []
        for p, lo, hi in zip(self.parts, self.starts[:-1], self.starts[1:], strict=True):
            out.append(np.asarray(p[key][idx[(idx >= lo) & (idx < hi)] - lo]))
        return np.concatenate(out)


PCA_ROWS = 16_000  # targets the principal directions are estimated from


def principal_output_layer(layer: torch.nn.Linear, targets: torch.Tensor, gen: torch.Generator,
                           rows: int = PCA_ROWS) -> None:
    """Set ``layer`` (``in -> D``) to the ``in`` leading principal directions of ``targets``
    ``(N, D)`` (of ``rows`` of them drawn with ``gen``), each scaled by its standard deviation,
    and its bias to their mean: an input of independent unit-variance coordinates then gives
    targets with the data's leading covariance. With fewer directions than inputs (fewer
    targets, as in a dry run) the weights of the inputs left over stay as they were.

    The directions come from a randomised SVD (``torch.svd_lowrank``, four power iterations);
    the FOV targets' spectrum falls steeply (the 384 leading directions leave 0.09 % of their
    variance), which is where that is accurate. A coefficient network's output layer is its
    largest (384 x 10 710 for FOV): from random weights most of the warm-up goes to finding
    this subspace, which the data gives at once.
    """
    if len(targets) < 2:
        raise ValueError(f"principal_output_layer needs two targets or more, got {len(targets)}")
    pick = torch.randperm(len(targets), generator=gen)[: min(rows, len(targets))]
    y = targets[pick].float()
    mean = y.mean(0)
    k = min(layer.in_features, len(y) - 1, y.shape[1])
    with torch.random.fork_rng():
        torch.manual_seed(int(torch.randint(2**31, (1,), generator=gen)))
        _, s, v = torch.svd_lowrank(y - mean, q=min(k + 16, *y.shape), niter=4)
    with torch.no_grad():
        layer.weight[:, :k] = v[:, :k] * (s[:k] / math.sqrt(len(y) - 1))
        layer.bias.copy_(mean)


def search_steps(search: np.ndarray) -> np.ndarray:
    """Step of each row within its search (rows of one search are stored consecutively)."""
    search = np.asarray(search)
    start = np.r_[True, search[1:] != search[:-1]]
    first = np.maximum.accumulate(np.where(start, np.arange(len(search)), 0))
    return np.arange(len(search)) - first


def _normalise(vec: np.ndarray, mean: np.ndarray, scale: float) -> np.ndarray:
    """``(vec - mean) / scale`` in place, in chunks (no second copy of a large array)."""
    for chunk in np.array_split(np.arange(len(vec)), max(1, len(vec) // 4096)):
        vec[chunk] -= mean
        vec[chunk] /= scale
    return vec


def train_case(grid: Grid, sensor: Sensor, metric: str, kind: str, *, seed: int = 0,
               dry_run: bool = False, out_dir: Path | None = None, workers: int = 2,
               settings: TrainSettings = TrainSettings(), net_config=None,
               r2_order: int = 5, se2_order: int = 17, progress: bool = True,
               init_from: Path | None = None, extra_greedy: int = 0,
               net_overrides: dict | None = None) -> dict:
    """Train one network; returns the summary written to its card.

    ``init_from``: start from that checkpoint's weights and network config (fine-tuning).
    ``net_overrides``: fields of the default network config to change (e.g. ``{"gate": True}``).
    """
    modality = sensor.modality
    order = r2_order if modality == "bearing" else se2_order
    torch.set_num_threads(settings.threads)
    counts = DRY_RUN_COUNTS if dry_run else TRAIN_COUNTS[modality]
    steps = 5 if dry_run else 20
    if dry_run:
        settings = replace(settings, epochs=min(settings.epochs, 2),
                           warmup_epochs=min(settings.warmup_epochs, 1))
    settings = resolve_precision(settings)
    spec = DataSpec.make(grid, sensor, seed=seed, counts=counts, steps=steps,
                         r2_order=r2_order, se2_order=se2_order)
    data = load_or_generate(spec, workers=1 if dry_run else workers, progress=progress,
                            cache=not dry_run)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    train_idx, val_idx = split_by_search(np.asarray(data["search"]), settings.val_fraction, rng)
    extra_key = None
    parts = [data]
    if extra_greedy and not dry_run:
        # More greedy searches from the next seed's stream, all for training: the validation
        # set stays the one above, so figures compare with runs without them.
        extra = DataSpec.make(grid, sensor, seed=seed + 1, counts={"greedy": extra_greedy},
                              steps=steps, r2_order=r2_order, se2_order=se2_order)
        parts.append(load_or_generate(extra, workers=workers, progress=progress))
        extra_key = extra.key()
        first = len(data["search"])
        train_idx = np.concatenate([train_idx, first + np.arange(len(parts[1]["search"]))])
    mixture_key = None
    if settings.mixtures:
        from models.data import load_or_make_mixtures

        count = min(settings.mixtures, 40) if dry_run else settings.mixtures
        base_train = train_idx[train_idx < len(data["search"])]
        mix = load_or_make_mixtures(spec, data, base_train, count, seed, progress=progress,
                                    cache=not dry_run)
        first = sum(len(p["search"]) for p in parts)
        parts.append(mix)
        mixture_key = f"{count} from `{spec.key()}` (seed {seed})"
        train_idx = np.concatenate([train_idx, first + np.arange(count)])
    rows = _RowSource(parts)
    if settings.controllers:
        from models.data import CONTROLLERS

        keep = np.isin(rows.column("controller"),
                       [CONTROLLERS.index(c) for c in settings.controllers])
        train_idx, val_idx = train_idx[keep[train_idx]], val_idx[keep[val_idx]]
    # Positions in train_idx that an epoch visits: all once, late greedy ones late_repeat times.
    visits = np.arange(len(train_idx))
    if settings.late_repeat > 1:
        from models.data import CONTROLLERS

        step = np.concatenate([search_steps(p["search"]) for p in rows.parts])[train_idx]
        greedy = rows.column("controller")[train_idx] == CONTROLLERS.index("greedy")
        late = np.flatnonzero(greedy & (step >= settings.late_step))
        visits = np.concatenate([visits] + [late] * (settings.late_repeat - 1))
    beliefs = torch.from_numpy(rows.gather("belief", np.arange(rows.size)))
    features = BeliefFeatures(residual=settings.residual,
                              residual_linear=settings.residual_linear)
    with torch.no_grad():
        x_all = torch.cat([features(beliefs[i : i + 4096]) for i in range(0, len(beliefs), 4096)])
        elements = canonical_elements(beliefs) if settings.canonical else None
    del beliefs
    if elements is not None:
        x_all = per_element(x_all, elements, transform_features)

    extras = {}
    label = f"{modality}/{metric}/{kind}"
    q_step = 1
    if kind == "map":
        y_train = torch.from_numpy(rows.gather(f"map_{metric}", train_idx))
        y_val = torch.from_numpy(rows.gather(f"map_{metric}", val_idx))
        losses = {"kl": kl_loss}
        phases = [("kl", settings)]

        def augment(xb, yb, g):
            return transform_features(xb, g), transform_maps(yb, g, modality)

        def move_targets(yb, g):
            return transform_maps(yb, g, modality)
    else:
        coef_val = rows.gather(f"coef_{metric}", val_idx)
        if init_from is not None:  # a fine-tune keeps its checkpoint's layout
            from models.checkpoint import read_checkpoint

            q_step = int(read_checkpoint(init_from).get("coef_q_step", 1))
        elif modality == "fov" and settings.even_q and odd_q_negligible(coef_val):
            q_step = 2
            log.info("%s: odd-q coefficients are zero (maps of period 180 deg in heading); "
                     "predicting the even rows only", label)
        vec_val = to_vectors(coef_val, modality, q_step)
        del coef_val
        vec_train = to_vectors(rows.gather(f"coef_{metric}", train_idx), modality, q_step)
        mean = vec_train.mean(axis=0)
        scale = float(np.sqrt(sum(float(((v - mean) ** 2).sum())
                                  for v in np.array_split(vec_train, 64)) / vec_train.size))
        extras = {"coef_mean": mean, "coef_scale": scale, "coef_q_step": q_step}
        y_train = torch.from_numpy(_normalise(vec_train, mean, scale))
        y_val = torch.from_numpy((vec_val - mean) / scale)
        basis = basis_for(grid, sensor, r2_order, se2_order)
        phases = [(settings.coef_loss, settings)]
        if settings.warmup_epochs and init_from is None:
            # The anneal and the weight average are the main phase's (an average over a
            # couple of warm-up epochs would still hold much of the random start).
            warmup = replace(settings, epochs=settings.warmup_epochs, lr=settings.warmup_lr,
                             schedule="plateau", ema_decay=0.0)
            phases.insert(0, (settings.warmup_loss, warmup))
        losses = {name: coefficient_loss(name, basis, mean, scale, q_step, settings.kl_l1_weight)
                  for name, _ in phases}
        mean_t = torch.from_numpy(mean)

        def augment(xb, yb, g):
            return (transform_features(xb, g),
                    transform_coefficients(yb, g, modality, order, mean_t, scale, q_step))

        def move_targets(yb, g):
            return transform_coefficients(yb, g, modality, order, mean_t, scale, q_step)

    if elements is not None:
        y_train = per_element(y_train, elements[train_idx], move_targets)
        y_val = per_element(y_val, elements[val_idx], move_targets)

    cfg = net_config or replace(default_net(kind, modality, grid, order, q_step, metric),
                                in_channels=features.channels, **(net_overrides or {}))
    init = None
    if init_from is not None:
        from models.checkpoint import check_compatible, read_checkpoint

        init = read_checkpoint(init_from)
        check_compatible(init, grid, sensor, metric, order, source=str(init_from))
        cfg = type(cfg)(**init["net_config"])
        was = bool(init.get("canonical", False))
        if was != settings.canonical:
            raise ValueError(f"{init_from} was trained with canonical={was}, this run has "
                             f"canonical={settings.canonical}")
        if BeliefFeatures(**init["features"]) != features:
            raise ValueError(f"{init_from} reads the input features {init['features']}, this "
                             f"run {asdict(features)}")
    run_seed = seed if settings.init_seed is None else settings.init_seed
    with torch.random.fork_rng():
        torch.manual_seed(run_seed)
        net = build(kind, asdict(cfg))
    if init is not None:
        net.load_state_dict(init["state_dict"])
    gen = torch.Generator().manual_seed(run_seed)
    t0 = time.perf_counter()
    if settings.pca_init and kind == "coef" and init is None:
        principal_output_layer(net.fc3, y_train, gen)
        log.info("%s: output layer from the targets' principal directions in %.0f s", label,
                 time.perf_counter() - t0)
    x_train, x_val = x_all[train_idx[visits]], x_all[val_idx]
    if len(visits) > len(train_idx):
        y_train = y_train[torch.from_numpy(visits)]
    history: list[dict] = []
    for name, phase in phases:
        spent = time.perf_counter() - t0
        phase = replace(phase, time_budget_s=max(settings.time_budget_s - spent, 0.0))
        moved = augment if settings.augment and not settings.canonical else None
        loss, y_fit, y_val_fit = losses[name], y_train, y_val
        if moved is None and hasattr(loss, "prepare"):
            # Fixed targets: the loss's true side once, inside the time budget (the KL's
            # reconstruction of the targets; exact, ``ReconstructionKL.prepare``).
            y_fit, y_val_fit, loss = loss.prepare(y_train), loss.prepare(y_val), loss.prepared
            log.info("%s [%s]: targets prepared in %.0f s", label, name,
                     time.perf_counter() - t0 - spent)
            spent = time.perf_counter() - t0
            phase = replace(phase, time_budget_s=max(settings.time_budget_s - spent, 0.0))
        part = fit(net, loss, x_train, y_fit, x_val, y_val_fit, phase, gen,
                   progress=progress, label=f"{label} [{name}]", augment=moved,
                   first_epoch=len(history) + 1, time_offset_s=spent)
        del y_fit, y_val_fit
        history += [{**h, "loss": name} for h in part]
    train_s = time.perf_counter() - t0

    final = phases[-1][0]
    best = min((h for h in history if h["loss"] == final), key=lambda h: h["val"])
    metrics = {"val_loss": best["val"], "best_epoch": best["epoch"]}
    net.eval()
    sub = np.arange(0, len(val_idx), max(1, len(val_idx) // 400))  # positions in val_idx
    with torch.inference_mode():
        out = net(x_val[sub]).numpy()
    if kind == "coef":
        kls = []
        truths = y_val[sub].numpy() * extras["coef_scale"] + extras["coef_mean"]  # as net sees
        for truth_vec, y in zip(truths, out, strict=True):
            truth = from_vector(truth_vec, modality, order, q_step)
            pred = from_vector(y * extras["coef_scale"] + extras["coef_mean"], modality, order,
                               q_step)
            kls.append(reconstruction_kl(basis, truth, pred))
        metrics["val_kl_coef"] = float(np.mean(kls))
    else:
        metrics["val_kl_map"] = best["val"]

    n_params = sum(p.numel() for p in net.parameters())
    meta = {
        "seed": seed,
        "data_key": spec.key(),
        "extra_data_key": extra_key,
        "mixtures": mixture_key,
        "searches": dict(spec.counts),
        "steps": steps,
        "samples_train": int(len(train_idx)),
        "samples_visited_per_epoch": int(len(visits)),
        "samples_val": int(len(val_idx)),
        "settings": asdict(settings),
        "history": history,
        "metrics": metrics,
        "train_time_s": train_s,
        "parameters": int(n_params),
        "init_from": None if init_from is None else Path(init_from).name,
        "history_before": [] if init is None else init["meta"].get("history", []),
        "earlier_runs": [] if init is None else earlier_runs(init["meta"], Path(init_from).name),
        "torch": str(torch.__version__),
    }
    folder = Path(out_dir) if out_dir is not None else MODELS_DIR
    path = checkpoint_path(modality, metric, kind, folder)
    save_checkpoint(path, net, kind=kind, modality=modality, metric=metric, grid=grid,
                    sensor=sensor, features=features, fourier_order=order, meta=meta,
                    canonical=settings.canonical, **extras)
    write_card(path.with_suffix(".md"), path, kind, modality, metric, asdict(cfg), meta)
    # What the companion runs: the shipped folder for the shipped checkpoints, else beside them.
    from models.export import export_network
    from onboard.inference import NETWORKS_DIR

    package_dir = NETWORKS_DIR if folder == MODELS_DIR else folder
    package = export_network(path, package_dir / (path.stem + ".npz"))
    log.info("%s wrote %s and %s (%d parameters, %.0f s)", label, path, package, n_params,
             train_s)
    return {"path": str(path), **meta}


def _run_summary(name: str, meta: dict) -> dict:
    hist = meta.get("history") or []
    return {"name": name, "epochs": len(hist), "time_s": float(meta.get("train_time_s", 0.0)),
            "threads": meta.get("settings", {}).get("threads"),
            "lr": meta.get("settings", {}).get("lr"),
            "best_val": min((h["val"] for h in hist), default=None)}


def earlier_runs(init_meta: dict, init_name: str) -> list[dict]:
    """Every run before this fine-tune, oldest first (the init checkpoint's own included)."""
    runs = list(init_meta.get("earlier_runs") or [])
    if not runs and init_meta.get("init_from"):  # checkpoints made before this field
        before = init_meta.get("history_before") or []
        runs = [{"name": init_meta["init_from"], "epochs": len(before),
                 "time_s": float(before[-1]["time_s"]) if before else 0.0, "threads": None,
                 "lr": None, "best_val": min((h["val"] for h in before), default=None)}]
    return runs + [_run_summary(init_name, init_meta)]


ARCH_NOTES = {
    "map": ("input in_channels x n x n (b n^2, log[, residual log][, residual]) -> conv3 c1 "
            "-> conv3/2 c2 -> conv3/2 c3 -> FC hidden -> FC c3 (n/4)^2 (+ skip) -> tconv4/2 c2 "
            "(+ skip) -> tconv4/2 c1 (+ skip) -> conv out_kernel out_channels "
            "(zero-initialised) -> log-softmax over all states; ReLU throughout"),
    "coef": ("input in_channels x n x n (b n^2, log[, residual log][, residual]) -> conv3 c1 "
             "-> conv3/2 c2 -> conv3/2 c3 -> FC hidden -> FC hidden2 -> FC out (normalised "
             "coefficients), or with convs 2 conv3/2 c1 -> conv3/2 c2 -> FC hidden (c3 "
             "unused); ReLU throughout; with belief_order K > 0 the belief's (K+1)^2 "
             "cosine coefficients (fixed DCT of b n^2, over n) join the first FC input and "
             "reach the output through a linear skip (zero-initialised); with gate the second "
             "hidden layer is multiplied by 1 + a linear function of the first "
             "(zero-initialised)"),
}


def card_from_checkpoint(path: Path) -> None:
    """(Re)write the model card beside a checkpoint from what the checkpoint holds."""
    from models.checkpoint import read_checkpoint

    c = read_checkpoint(path)
    write_card(Path(path).with_suffix(".md"), Path(path), c["kind"], c["modality"], c["metric"],
               c["net_config"], c["meta"])


def _channel_note(settings: dict) -> str:
    residual, linear = settings.get("residual"), settings.get("residual_linear")
    if not (residual or linear):
        return "b n^2 and its log"
    rest = "the belief without its peak cell, renormalised"
    if residual and linear:
        return (f"b n^2, its log, the log of {rest} (`BeliefFeatures.residual`), and that "
                "residual itself (`residual_linear`)")
    if residual:
        return f"b n^2, its log, and the log of {rest} (`BeliefFeatures.residual`)"
    return f"b n^2, its log, and {rest} (`BeliefFeatures.residual_linear`)"


def write_card(path: Path, ckpt: Path, kind, modality, metric, cfg: dict, meta: dict) -> None:
    m = meta["metrics"]
    lines = [
        f"# {modality} / {metric} {kind} network",
        "",
        f"Checkpoint `{ckpt.name}` ({ckpt.stat().st_size / 1e6:.2f} MB, "
        f"{meta['parameters']:,} parameters).",
        "",
        "## Data",
        f"- seed {meta['seed']}, cache key `{meta['data_key']}`",
        f"- searches per controller: {meta['searches']}, {meta['steps']} steps each",
        f"- {meta['samples_train']} training / {meta['samples_val']} validation beliefs "
        "(10 % of searches held out)",
    ]
    if meta.get("extra_data_key"):
        lines.append(f"- plus, for training only, greedy searches `{meta['extra_data_key']}` "
                     "(seed + 1)")
    if meta.get("mixtures"):
        lines.append(f"- plus, for training only, mixture beliefs (a peak on one cell and an "
                     f"early belief's spread, `models.data.mixture_beliefs`): {meta['mixtures']}")
    lines += [
        "",
        "## Architecture",
        f"- {ARCH_NOTES[kind]}",
        f"- config: `{cfg}`",
        "",
        "## Training",
        f"- settings: `{meta['settings']}`",
        "- beliefs: " + ("moved to their canonical orientation, here and at inference "
                         "(`models.augment.canonical_elements`)"
                         if meta["settings"].get("canonical") else
                         "a random rotation or reflection of the field per batch"
                         if meta["settings"].get("augment", True) else "as recorded"),
        "- input channels: " + _channel_note(meta["settings"]),
        f"- time: {meta['train_time_s']:.0f} s on {meta['settings']['threads']} CPU threads, "
        f"best epoch {m['best_epoch']} of {len(meta['history'])}",
    ]
    before = meta.get("history_before") or []
    runs = meta.get("earlier_runs") or []
    if runs:
        lines.append(f"- fine-tuned from `{meta['init_from']}`; the runs before this one:")
        for r in runs:
            val = "" if r["best_val"] is None else f", best validation {r['best_val']:.5g}"
            lr = "" if r.get("lr") is None else f", lr {r['lr']:g}"
            lines.append(f"  - `{r['name']}`: {r['epochs']} epochs in {r['time_s']:.0f} s{lr}{val}"
                         " (with its own loss)")
        total = sum(r["time_s"] for r in runs) + meta["train_time_s"]
        lines.append(f"- total training time, all runs: {total:.0f} s")
    elif meta.get("init_from"):
        t_before = before[-1]["time_s"] if before else 0.0
        lines.append(
            f"- fine-tuned from `{meta['init_from']}`, which had trained {len(before)} epochs "
            f"in {t_before:.0f} s (best validation {min((h['val'] for h in before), default=0):.5g}"
            f" with its own loss); total {t_before + meta['train_time_s']:.0f} s"
        )
    lines += ["", "## Validation"]
    lines += [f"- {k}: {v:.6g}" for k, v in m.items() if isinstance(v, float)]
    lines += ["", "| epoch | loss | train | val | time s | lr at its end |",
              "|---|---|---|---|---|---|"]
    for h in meta["history"]:
        lr = f"{h['lr']:.2g}" if "lr" in h else ""  # recorded since the cosine schedule
        lines.append(f"| {h['epoch']} | {h.get('loss', '')} | {h['train']:.6g} | "
                     f"{h['val']:.6g} | {h['time_s']:.0f} | {lr} |")
    lines += ["", "## Evaluation",
              "`onboard evaluate` (`models/report/<controller>/report.md`) measures every "
              "shipped network against the exact maps on 100 fresh searches; `onboard bench` "
              "times it (`reports/bench.md`)."]
    path.write_text("\n".join(lines) + "\n")
