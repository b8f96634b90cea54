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
    BF16), as oneDNN finds it. Without, bfloat16 is emulated: on an AVX2-only CPU (thirteenth
    round) a 128 x 384 -> 10 710 layer's forward and backward took 1.49 s in bfloat16 against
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
        # layer 384 wide, not 128: 0.00051 -> 0.00038 (256: 0.00045) for two small layers
        # (twelfth round). MI's encoder is back to the default widths (fourteenth round): on
        # two threads its epochs take half the time, and 23 of them in the 840 s read
        # 0.0036 against the wide encoder's 11 on one thread, 0.0035, at 0.43 ms a call
        # against 0.60 (AVX2 CPU).
        fisher = metric == "fisher"
        widths = dict(c1=16, c2=32, c3=64) if fisher else {}
        return CoefNetConfig(n=grid.n, out_dim=vector_size(modality, order), **widths,
                             hidden=256, hidden2=384 if fisher else 128,
                             belief_order=order if fisher else 0, gate=fisher)
    # FOV: the output layer (hidden2 x 21 420, or x 10 710 for even q only) is the cost. Its
    # width bounds the rank of what the network can say: projected on the training maps' top
    # 96 principal components the greedy evaluation's true coefficients already read
    # D(phi~ || phi~_cut) 0.024, which is where the 96-wide network was (0.0236); 256 0.010,
    # 384 0.0074, 512 0.0057 (tenth round, in the beliefs' own orientations; in the canonical
    # one the networks see, every fourth belief: 128 0.0042, 256 0.0019, 384 0.0011, 512
    # 0.0007, thirteenth round). Trained, 384 read 0.0134 and 512 0.0129 (tenth round); with
    # the eleventh round's faster loss 384 read 0.0119 and 320 0.0128. With the thirteenth
    # round's recipe (float32, PCA start) 256 read 0.00994 and 384 0.00996: the KL steps that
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
warms up for two epochs, not four, and visits late beliefs once per epoch like the rest
(0.00054 -> 0.00051; the tenth round)."""
    if modality == "fov" and kind == "map":  # canonical: greedy kl_map 0.036 -> 0.020
        return TrainSettings(lr=5e-4, canonical=True)
    if modality == "fov" and kind == "coef":
        # bfloat16 network and reconstruction with the targets prepared once: a KL epoch 31
        # -> 18 s, 32 KL epochs in the 840 s instead of 19 (0.0119 -> 0.0108; twelfth round).
        # Time ends the phase, so the epoch count is set out of its way. Thirteenth round:
        # the output layer starts from the targets' principal directions (``pca_init``;
        # 0.0108 -> 0.0082 with bfloat16 matrix units), bfloat16 only where the CPU has it
        # ("auto"; emulated, it was 26 times slower than float32 on an AVX2-only CPU), and 20
        # MSE warm-up epochs, not 12 (on that CPU, float32: 0.0110 -> 0.0100; 4 read worse,
        # 28 too). Fifteenth round: the late greedy beliefs twice per epoch (``late_repeat``;
        # their error dominates): greedy 0.00994 -> 0.00937, on two more evaluation sets
        # 0.00970 -> 0.00895 and 0.01100 -> 0.01106, in 3 KL epochs instead of 8. Sixteenth
        # round: the same recipe where bfloat16 is native holds 10 KL epochs (0.00908 ->
        # 0.00816, seeds 1 / 2 0.00860 -> 0.00792, 0.01062 -> 0.00913). ``SIZES_TRIED`` has
        # the runs.
        return TrainSettings(epochs=80, coef_loss="kl", warmup_loss="mse", warmup_epochs=20,
                             warmup_lr=5e-4, lr=2e-4, schedule="cosine", canonical=True,
                             kl_l1_weight=0.01, precision="auto", loss_precision="auto",
                             pca_init=True, late_repeat=2)
    if kind == "coef":  # the KL phase diverged at 2e-3; late greedy beliefs twice per epoch
        # Fisher: two warm-up epochs, not four, mixture beliefs (``TrainSettings.mixtures``)
        # and no late repeats (its error is on early beliefs now; the card's tenth round).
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
    # them and 5 s without, to the same losses at five figures (thirteenth round). ``fit``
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


SIZES_TRIED = """\
Sixteenth round (the FOV coefficient network; the other five are the eighth (FOV map),
ninth (bearing maps), twelfth (bearing Fisher coefficients) and fourteenth (bearing MI
coefficients) rounds'), and the inference graphs on ONNX Runtime (``models.runtime``), on an
AMD EPYC with AVX-512 VNNI and native bfloat16 (the last three
stops' CPU was AVX2-only). Medians of single-belief calls on one thread, ONNX Runtime and
TorchScript alternated in blocks of 150 calls in one process (two runs).

- Whole calls (``Inference`` as the service makes them), maps bearing Fisher / bearing MI /
  FOV: 0.26 / 0.35-0.37 / 0.48-0.58 ms against 0.44-0.45 / 0.52-0.60 / 0.70-0.79;
  coefficients 0.33-0.34 / 0.17-0.22 / 0.31-0.40 against 0.44-0.45 / 0.26-0.33 / 0.39-0.53
  (0.57-0.80 of TorchScript's). Graphs alone 0.07-0.28 ms against 0.14-0.53. Bench (three
  runs): maps 0.26-0.33 / 0.25-0.28 / 0.41-0.61 ms, coefficients 0.25-0.42 / 0.17 /
  0.32-0.46, against 0.46 / 0.45 / 0.66 and 0.41-0.62 / 0.26 / 0.40-0.41 with TorchScript at
  the start of this stop.
- The FOV coefficient network's 256 x 10 115 output layer in int8, ONNX Runtime's dynamic
  quantisation per output column: unsigned weights (kept) 116-144 us for the layer
  (profiled), RMS error of the graph's output 0.0135 on the example belief; signed 90-110 us,
  0.0190 (TorchScript's fbgemm int8 layer 0.0183), and its u8 x s8 kernel saturates on CPUs
  without VNNI; the layer in float32: the graph 0.23 ms against about 0.20. On the
  fifteenth round's weights, greedy evaluation seeds 0 / 1 / 2: 0.00908 / 0.00860 / 0.01062
  against TorchScript's 0.00937 / 0.00895 / 0.01106 (its signed int8 weights). The first
  hidden layer in int8 too: 11 against 17-18 us (profiled); not taken, for 7 us.
- Bearing Fisher coefficients: every layer float32 on ONNX Runtime (TorchScript ran the
  812 k-weight first layer with float16 weights): 0.000383 on seed 0, as before.
- The FOV coefficient network retrained with the shipped recipe, unchanged: on this CPU
  ``precision: auto`` trains it in bfloat16 (native here), so the 840 s hold 10 KL epochs
  instead of the AVX2 CPU's 3 (MSE epochs 18-20 s against 29, KL epochs 33-42 s); 824 s,
  validation D(phi~ || phi~_nn) 0.00412 against 0.00455; greedy evaluation seeds 0 / 1 / 2
  0.00816 / 0.00792 / 0.00913 against 0.00908 / 0.00860 / 0.01062 (the fifteenth round's
  weights on ONNX Runtime). Shipped. Its first try was killed for memory at 24 GB: it had
  generated its data in the same process and kept it in memory beside the prepared KL
  targets (``models.data.load_or_generate`` now returns the cached, memory-mapped copy; the
  run peaks at 16 GB).
- Where the FOV coefficient call's 0.32 ms goes (in place, 1 800 calls): the graph 0.20 (the
  int8 output layer 0.12, the encoder's three convolutions 0.03, the first hidden layer
  0.02), the move back to the full SE(2) array (one gather of 41 650 doubles) 0.07, the
  canonical element, the move and the features 0.04.

Fifteenth round (the FOV coefficient network; the other five are the ninth, twelfth,
thirteenth and fourteenth rounds'), and the coefficient networks' inference path, on the same
AVX2-only CPU. Microseconds, medians of single-belief calls on one thread.

- Two more fresh evaluation sets (`onboard evaluate --seed 1`, `--seed 2`, 100 greedy
  searches each), the fourteenth round's networks: FOV coefficients 0.00970 and 0.01100
  against seed 0's 0.00994, so level with the paper's 0.010, not under it; bearing Fisher
  coefficients 0.00044 and 0.00041 (0.00038); bearing MI 0.0038 / 0.0035 (0.0036). In seed
  2 one search (88) holds a fifth of the FOV error: four beliefs with 97-99.7 % of their mass
  on one cell read D(phi~ || phi~_nn) 0.5-1.4 each; the 44 beliefs with a peak of 0.5 or
  more hold 38 % of it, the 1 655 under 0.1 23 %.
- FOV coefficients with the late greedy beliefs (step >= 10) twice per epoch
  (``late_repeat=2``), otherwise the shipped recipe: MSE epochs 29 s against 21, so 3 KL
  epochs in the time instead of 8; 825 s, validation D(phi~ || phi~_nn) 0.00455 against
  0.00489; greedy evaluation seeds 0 / 1 / 2: 0.00937 / 0.00895 / 0.01106 against 0.00994 /
  0.00970 / 0.01100 (mean 0.00979 against 0.01021). Shipped; the same architecture, so the
  same time. Seed 2's concentrated beliefs are no better (search 88 0.26 of the error against
  0.19).

- The coefficient networks run with their small layers merged (``models.nets.FusedCoefNet``,
  kept): the belief's cosine coefficients one product with ``kron(D, D) / n`` instead of two
  products, a flatten and a division; the second hidden layer and its gate one layer twice as
  wide, split; the output layer and the belief skip one layer on their concatenated inputs.
  The same sums up to float32 rounding (tested against ``CoefNet``). The shipped Fisher
  architecture's graph alone, random weights: 537 -> 484 (float32 first layer), 527 -> 489
  (float16), 454 -> 411 (int8); about 0.045 ms off every variant tried. The shipped Fisher
  call 0.73 -> 0.69 ms; bench Fisher 0.73 -> 0.70-0.72 ms, MI 0.43 -> 0.42-0.44, FOV
  0.83-0.93 -> 0.83-0.93 (level: no skip, and a small gate or none).
- The numpy input features in fewer passes (both logs in one, the residual made in its own
  plane): 52 -> 46 alone, kept.
- Where the Fisher call's 0.69 ms goes: the graph 0.49-0.53 ms alone, the rest 0.12 ms run
  without the graph, and about 0.07 ms more in sequence: each numpy step after the graph
  runs on cold caches (the features take 46 alone, about 110 right after the graph or after
  writing 8 MB).
- What a Fisher-like network costs a call on this CPU with the merged layers (the shipped
  checkpoint's path, random weights of each shape): encoder 8 / 16 / 32 with the 256 / 384
  head 0.51 ms; 256 / 512 0.52; 192 / 512 0.49-0.50; 256 / 768 0.54. The default-width
  encoder alone is about 0.2 ms of the graph, the features and the rest of the call about 0.2.
  So no network of this family meets 0.5 ms here: the narrowest read 0.00056 (fourteenth
  round), worse than the paper's 0.00045.
- A Fisher network with the paper's two convolutions (``CoefNetConfig(convs=2)``: strides 2
  and 2, c1 16, c2 32, the shipped head; 629 k parameters; the shipped recipe, `--init-seed
  2`), which costs 0.45 ms a call here: its training steps are cheaper (21.9 ms against 28.9
  for the default three-convolution encoder and 55.0 for the wide one), 34 epochs in 823 s,
  but validation D(phi~ || phi~_nn) 0.00066 and greedy 0.00077, against 0.00054 / 0.00056
  for the default encoder and 0.00039 / 0.00038 shipped. Not taken: the full-resolution
  first convolution is worth its time.
- int8 in the Fisher network's first layer (the int8 threshold at 800 000 weights): 0.60 ms
  a call against 0.69, D(phi~ || phi~_nn) 0.000411 against 0.000383 on all 2 000 greedy
  evaluation beliefs. Not taken: still over 0.5 ms, and 7 % worse.
- A correction to the fourteenth round's entry: "its epochs were not cheaper" compared epochs
  on two machines. On this CPU a training step (batch 128, two threads, the KL loss)
  takes 55.6 ms with the wide encoder and 29.1 ms with the default one (batch 256: 215 us a
  sample, 512: 198, against 238). The shipped wide network's 28 epochs in 833 s ran on the
  faster machine; here the 840 s would hold about 14.
- Not kept: the single pass outside ``torch.inference_mode`` (Fisher 695 against 683-684
  inside: the ops pay more autograd bookkeeping than entering the context costs); static int8
  convolutions (fbgemm ``quantized::conv2d``, x86 engine), slower than float32 at every shape
  (4 -> 16 channels at 28 x 28: 151-163 against 73; 16 -> 32 strided: 116-133 against 102
  channels-last; 32 -> 64 strided: 102-118 against 112); convolutions as a numpy gather
  (``np.take``) and an OpenBLAS product, faster for the default encoder's strided ones (8 ->
  16: 54 against 65; 16 -> 32 at 14 x 14: 42 against 59) but slower for the first (78 and
  97 against 71 and 84, 8 and 16 channels) and the wide 16 -> 32 (175 against 102), and a
  second library in every call;
  torch's weight-only int8 product (``_weight_int8pack_mm``), 2 760 for the FOV output layer
  against 230 for the dynamic int8 one (no fast float32 path here); glibc malloc thresholds
  (no change). One 3 172 x 256 layer alone, hot caches: float32 87, float16 175, int8 111;
  inside the Fisher graph float32 and float16 are level and int8 saves 0.08 ms (its weights
  come from memory there).
- The exact Fisher coefficients (the map and its projection) take 0.31 ms in the evaluation,
  less than the network there (0.80).

Fourteenth round (the bearing MI and FOV coefficient networks; the other four are the ninth,
twelfth and thirteenth rounds'), on the thirteenth round's AVX2-only CPU. Times are medians
of single-belief calls on one thread, in microseconds unless marked.

- Bearing MI coefficients with the default encoder widths (c1 8, c2 16, c3 32; 445 k
  parameters against 864 k), alone on two threads: 23 epochs in 836 s (the wide encoder had
  11 on one thread), validation D(phi~ || phi~_nn) 0.00177 against 0.00177, greedy 0.0036
  against 0.0035 (both every greedy evaluation belief; D4-averaged 0.0018 against 0.0015;
  random walk 0.0028 against 0.0027, lawnmower 0.0027 against 0.0025), at 0.43 ms a call
  against 0.60. Shipped: it meets the 0.5 ms budget and half the paper's 0.0074.
- Bearing Fisher coefficients with the default encoder widths too (c1 8, c2 16, c3 32; 630 k
  parameters against 1.05 M; the shipped recipe, `--init-seed 2`): its epochs are not
  cheaper (32 s against 30: the loss and the data cost more than the encoder), 26 in 827 s,
  validation D(phi~ || phi~_nn) 0.00054 against 0.00039, greedy 0.00056 against 0.00038
  (int8 first layer 0.00059), at 0.55 ms a call against 0.74. Worse than the paper's
  0.00045 and still over 0.5 ms: not taken.
- The 256-wide FOV network of the thirteenth round (below), shipped.
- Where a call's time went, this CPU: the input features in the frozen graph 110 (four
  bearing channels) and 57 (two FOV channels), in numpy 54 and 22 (``BeliefFeatures.numpy``,
  kept); the transposed convolutions 188 (32 -> 16 channels, 7 x 7) and 207 (16 -> 8,
  14 x 14), as a 3 x 3 convolution to four times the channels and a pixel shuffle 102 and
  103 (``SubpixelUp``, kept; both under load); numpy's float64 exp of a 28 224-state FOV map
  189, torch's float32 exp 37 (``distribution``, kept, with a float64 fallback below
  float32's underflow); the canonical FOV map's graph leaving its output headings first for
  the move back's gather to reorder, one copy of the map fewer (bench 1.00 -> 0.96 ms, kept).
  Bench, the thirteenth round's networks and path against this round's: maps 0.89 / 0.89 /
  1.34 ms -> 0.70 / 0.70 / 0.97, coefficients 0.76 / 0.61 / 1.02 -> 0.73 / 0.43 / 0.83-0.93
  (bearing Fisher, bearing MI, FOV).
- Not kept: oneDNN (``torch.jit.optimize_for_inference``: bearing MI coefficient graph 391
  -> 711, FOV map 871 -> 1 176; ``mkldnn_convolution`` alone 137 against 70 for the first
  bearing convolution: at a batch of one torch's own kernel wins); the first convolution as a
  gather and a product (161 against 70); the map encoders' strided convolutions
  channels-last (520 -> 511, FOV 693 -> 685: 1.5 %); the FOV coefficients' gather in torch
  with an int32 index (740 against 739); the FOV map's move back as numpy views and a
  heading take instead of one gather (151-191 against 99 on cold caches).
- Half-precision and int8 weights on this CPU (one 3 172 x 256 layer, float32 / float16 /
  int8): 100 / 127 / 60; the float16 kernel is slower than float32 here, where it was twice
  as fast on the last machine. int8 in the bearing networks' first fully connected layer
  (the int8 threshold at 300 000 weights) read Fisher 0.000411 against 0.000383, MI (wide
  encoder) 0.003567 against 0.003539, MI (shipped) 0.00370 against 0.00362, on every greedy
  evaluation belief: not taken (Fisher, which it would help most, stays over budget anyway).

Thirteenth round (the FOV coefficient network; the other five are the ninth, tenth and twelfth
rounds'). One run from scratch per try, 840 s alone on two threads; greedy evaluation (the
2 000 beliefs, `Inference` as shipped) and validation. The round ran on two machines: its
first part on the twelfth round's (bfloat16 matrix units, AVX-512 VNNI), the rest on an
AVX2-only CPU (no native bfloat16, no VNNI; about 1.9 times slower at inference).

- What bounds the FOV network: the greedy beliefs' true coefficients projected on the top k
  principal directions of the training targets, in the canonical orientation the network
  sees (every fourth belief), read D(phi~ || phi~_cut) 0.0042 (k = 128), 0.0019 (256),
  0.0011 (384), 0.0007 (512): the 384-wide layer before the output is not the limit of the
  0.0108 it read.
- The output layer started from those directions (``pca_init``,
  ``principal_output_layer``: weights the leading directions scaled by their standard
  deviations, bias the targets' mean) instead of at random, on the first machine: 53 KL
  epochs, validation 0.0038 (against 0.0054), greedy 0.0082 (early beliefs 0.0013, late
  0.0152). From random weights most of the warm-up goes into finding that subspace. That
  checkpoint was lost with the machine before it was copied.
- Subnormal floats flushed to zero while training (``fit``): on the first machine the MSE
  warm-up epochs took 13-14 s with them and 5 s without, to the same losses at five figures.
- Four warm-up epochs instead of 12, from random weights (first machine): validation 0.0068
  against 0.0054. The MSE warm-up is worth its time.
- On the AVX2 machine bfloat16 is emulated: a 128 x 384 -> 10 710 layer's forward and
  backward took 1.49 s against 0.057 s in float32, so the recipe's precisions are now "auto"
  (bfloat16 where oneDNN finds native support, ``native_bfloat16``). In float32 there an MSE
  epoch took 27 s and a KL epoch 51 s (5 and 14 s on the first machine). With ``pca_init``
  and 12 warm-up epochs (9 KL epochs): validation 0.0051, greedy 0.01095 against the shipped
  network's 0.01085 on the same machine. 4 warm-up epochs (14 KL epochs): validation 0.0062.
  20 (6 KL epochs): validation 0.0047, greedy 0.00996. Shipped: the paper's 0.010 beaten.
  28 (one KL epoch, the warm-up's rate halved on a plateau at epoch 25; 875 s): validation
  0.0054. On this CPU an MSE epoch costs half a KL epoch and lowers the divergence faster
  until late in the run.
- The shipped recipe with the second hidden layer 256 wide instead of 384 (AVX2 machine,
  ``net_overrides``): MSE epochs 21 s, KL epochs 46 s, so 8 KL epochs; 809 s, validation
  0.0049, greedy 0.00994 against 0.00996, at 0.945 ms a call in the evaluation against
  1.07 (3.0 M weights against 4.4 M). Level accuracy, 12 % less time: shipped in the
  fourteenth round (this round had no time left to rerun the evaluations and the search
  benchmark on it). On the first machine a run of it cut off at 270 s had read validation
  0.0096 against 0.0104 for 384 at 303 s.

Twelfth round (the FOV and bearing Fisher coefficient networks; the other four are the
ninth and tenth rounds'). One run from scratch per try, 840 s, each alone on two threads;
greedy evaluation (the 2 000 beliefs, `Inference` as shipped) and validation.

The FOV KL epoch from 31 s to 18 s, three changes:
- The targets' side of the KL (their reconstruction, clip, renormalisation and ``sum p log
  p``) is computed once before the phase, inside the time budget (20-23 s), instead of every
  step: exact (``ReconstructionKL.prepare``; tested against the plain loss, value and
  gradient). It was a quarter of a step. The prepared rows take 4.4 GB; the run peaks near
  14 GB.
- The network's forward pass in bfloat16 (``precision``, as tried on Fisher in the eighth
  round; weights, optimiser and validation float32).
- The prediction's SE(2) reconstruction in bfloat16 too (``loss_precision``; the divergence
  in float32 on the float32 truth).

- Prepared targets and a bfloat16 network: 27 KL epochs, 0.0111 (validation 0.0055).
- The same and the reconstruction in bfloat16: 32 KL epochs, 0.0108 (0.0054); late beliefs
  0.0198, early 0.0019. Shipped. (With ``epochs`` 80, now the default: time, not the count
  of 40, ends the phase.)
- The same at ``lr`` 3e-4: 0.0109 (0.0054). Level: the rate stays.
- The same with the first hidden layer 256 wide instead of 128 (`hidden`): 0.0107 (0.0053),
  2 % better for 8 % more time (0.691 against 0.639 ms interleaved, in a slow hour). Not
  taken: the network sits at its 0.5 ms budget.
- Averaging the coefficients of two FOV networks (0.0119 and 0.0111) reads only 0.0103: the
  FOV error is mostly what every run shares (underfitting: training greedy beliefs read
  0.0112, held-out ones 0.0120), not scatter between runs.

Bearing Fisher coefficients:
- bfloat16 (49 epochs against 30): 0.00053 (validation 0.00055), against 0.00051 (0.00057).
  Level: epochs do not bound it.
- The same with a moving average of the weights (``ema_decay`` 0.9995, the main phase only;
  a run slowed by other jobs, 44 epochs): 0.00055 (0.00058). Not taken.
- Averaging the shipped network's coefficients with the bfloat16 run's reads 0.00037 (their
  errors correlate 0.55): an ensemble of two would beat the paper's 0.00045, but two
  members cost about twice the time (one graph with both, grouped convolutions: 0.59 ms
  against 0.27 for the single graph), over the 0.5 ms budget. Not taken.
- A wider second hidden layer (``hidden2``, and the gate with it; 128 until now, never
  varied since the gate came), `--init-seed 2`, otherwise the shipped recipe (float32):
  256 wide 0.00045 (validation 0.00050, 27 epochs), random walk 0.00082; 384 wide 0.00038
  (0.00039, 28 epochs). Shipped: 0.84 times the paper's 0.00045. The two layers it widens
  are 256 x 384 each (float32: under the float16 threshold).
- Inference precision: the Fisher network reads the same with float32 and float16 weights
  (0.000505); the FOV network's int8 output layer costs 2.4 % (0.00760 against 0.00742 on
  every fourth belief).

Eleventh round (the FOV coefficient network; the other five are the ninth and tenth rounds').
One run from scratch per try, 840 s, each alone on two threads; greedy evaluation (the 2 000
beliefs, `Inference` as shipped) and validation.

The SE(2) reconstruction KL is now a quarter of its cost (`models/losses.py`, exact): a
quarter turn about the field centre multiplies the position factors by ``i^l``, so the
product over all cells is four products over a quarter of them; with even ``q`` only the
headings past 180 degrees repeat the first half and are left out; the clip, renormalisation
and divergence are one pass with a hand-written gradient. A training step of 128 went from
185-190 ms to 94-105 (the MSE warm-up's is 46-53), a KL epoch from 57 to 31 s: 19 KL epochs
in the time instead of 9.

- The default recipe with it: 0.0119 (validation 0.0060), against 0.0134 (0.0070). Late
  beliefs (step >= 10) 0.0216 against 0.0241, early 0.0022 against 0.0027. Shipped.
- With 10 000 mixture beliefs (`--mixtures 10000`, as the Fisher network; 13 % more
  beliefs per epoch): 0.0117 in a run that test runs slowed (14 KL epochs; validation
  0.0064) and 0.0120 in a clean one on a slower hour (12; 0.0065). Level with the plain
  recipe in fewer epochs: not taken.
- 320 wide (the output layer a sixth smaller, for the time): 0.0128 (validation 0.0067).
  About 0.04 ms faster; not taken.
- Where the error is: the 35 beliefs of 2 000 with a peak of 0.5 or more hold 29 % of it
  (0.20 each), the 268 with a peak of 0.1-0.5 39 % (0.034 each); the top 1 % of beliefs 23 %.
- The output's low-variance numbers held at their training mean instead of predicted (for
  the time): the 10 % with the smallest spread cost D(phi~ || phi~_cut) 0.0013, 20 % 0.0030.
  The spectrum is flat: not taken.

Bearing Fisher coefficients with the KL loss's L1 term at 0.01 instead of 0.1 (`--init-seed
2`, otherwise the shipped recipe): 0.00062 (validation 0.00070; 27 epochs, the machine a
little slower than for the shipped run's 30), against 0.00051 (0.00057). At 0.1 the L1 term
is half of the loss at the end; it helps. Not taken.

Inference (`models.checkpoint.Inference`): a canonical SE(2) coefficient network now returns
the full complex array by one gather. Its output layer carries the q = 0 row's conjugate
symmetry and the mean, and leaves out the 595 numbers of that row that repeat others (10 710
-> 10 115 rows); the strided convolutions run channels-last. Interleaved in one process: FOV
coefficients 0.668 -> 0.578 ms, bearing Fisher 0.495 -> 0.455. A first version with the
scale folded into the int8 weights too read 0.0163 against 0.0119: weights of 1e-5 fell
under the int8 observer's smallest step (float32's eps), 9 times the rounding error; the
scale is now applied in the gather, and a test holds the error to the layer's own.

Tenth round (the FOV and bearing Fisher coefficient networks; the other four are the ninth
round's). One run from scratch per try, 840 s, each alone on two threads.

FOV coefficients: the output layer's width is the rank of what the network can say, and 96
was the bound. Projecting the greedy evaluation's true coefficients (400 beliefs) on the top
principal components of 8 000 training vectors reads D(phi~ || phi~_cut) 0.034 (64
components), 0.024 (96: where the 96-wide network was, 0.0236), 0.019 (128), 0.013 (192),
0.010 (256), 0.0074 (384), 0.0057 (512). Wider second hidden layers, greedy evaluation (the
2 000 beliefs, int8 output layer as shipped) and validation:

- 384 wide, 12 warm-up epochs (the default recipe): 0.0134 (validation 0.0070), against 0.0236
  (0.0143): shipped. 9 KL epochs; test runs on the machine slowed its warm-up about 2.5
  times. On 500 of the beliefs 0.0095 with the int8 output layer, 0.0093 with float16 weights.
- 512 wide, 8 warm-up epochs: 0.0129 (0.0066); float16 weights 0.0126. 4 % better for a
  third more output layer (0.28 against 0.22 ms in int8, 23 MB): not taken.
- 384 wide, 8 warm-up epochs: 0.0139 (0.0073). The longer warm-up stays.
- Time: the 384 x 10 710 output layer costs 0.61 ms a call in float32, 0.65 in float16 and
  0.22 in int8 (fbgemm's dynamic per-channel quantisation, `models.checkpoint.half_linear`,
  now the default for layers of a million weights or more); the int8 rounding costs 2-4 % of
  D(phi~ || phi~_nn) (0.0093 -> 0.0095, 0.0126 -> 0.0129). Packed float16 and int8 kernels
  cost about 0.02 ms a call whatever their size, so layers under 300 000 weights now stay
  float32 (128 x 384: 0.010 ms against 0.023 packed).

Bearing Fisher coefficients, the ninth round's recipe on two threads alone with two warm-up
epochs instead of four: 20 epochs instead of 11, 18 of them KL. Greedy evaluation 0.00077
(validation 0.00069), random walk 0.00114, lawnmower 0.00088, against 0.00090 (0.00108),
0.00167, 0.00127. One belief of the 2 000 (search 29, step 3, 0.994 on one cell: a start
close to the emitter) read 0.54, a third of the mean; without it the mean is 0.00050.
Searches concentrate on one cell late, with the rest of the mass near the peak; that belief
was concentrated early, the rest still spread as in the first steps. Such beliefs are now
made for training (`TrainSettings.mixtures`, `--mixtures N`, `models.data.mixture_beliefs`):
``(1 - e) delta_p + e b``, ``b`` a training search's belief from its first six steps, ``p``
drawn from ``b``, ``e`` log-uniform on [1e-4, 0.3], with their exact maps (10 000 of them,
cached, under a minute).

- With 10 000 mixtures (seed 1): 0.00053, worst belief 0.050 (the same one), random walk
  0.00122, lawnmower 0.00092 (validation 0.00079, which holds no mixtures: 15 % worse).
- The same with `--init-seed 2`: 0.00054, random walk 0.00112, lawnmower 0.00086 (validation
  0.00068), the better of the two on validation and on both other controllers. The
  two runs read alike on the greedy beliefs (0.00053 and 0.00054): 1.2 times the paper's
  0.00045. (Without the mixtures, steps 0-4 read 0.0006-0.0013 each, later steps
  0.0003-0.0005.)
- The same without visiting the late greedy beliefs twice per epoch (`late_repeat=1`; the
  error is on the early ones now), `--init-seed 2`: 30 epochs instead of 20, greedy 0.00051,
  random walk 0.00099, lawnmower 0.00079 (validation 0.00057): better on all four, shipped.
  1.1 times the paper's 0.00045. Steps 0-4 read 0.0005-0.0008 each, later ones 0.0003-0.0007.
- int8 weights in the first fully connected layer (812 k weights): 0.00084 against 0.00077
  float16, for 0.03 ms: not taken (int8 only from a million weights).

Ninth round (five networks; the FOV map is the eighth round's). Two changes, each with one
run from scratch per network (840 s, one thread, two at a time; FOV alone on two threads).

The residual without its log (`BeliefFeatures(residual_linear=True)`, `--residual-linear`): a
fourth input channel, the belief without its peak, renormalised, as ``rest n^2`` itself. To
first order in its mass the map of a belief concentrated on one cell is linear in that
residual, with a kernel set by the peak's cell (the Fisher map is ``b_p u^T adj(R) u``, the MI
map's leading term ``b_p`` times a correlation of the residual), which the log channel makes
the network undo. Greedy evaluation single pass (D4-averaged), random walk, lawnmower, and
validation, against the networks replaced:

- Fisher coefficients (gated, `--init-seed 1` as the gated network it replaces): 0.00090
  (early beliefs 0.00128, late 0.00052), random walk 0.00167, lawnmower 0.00127 (validation
  0.00108), against 0.00136 (late 0.00149), 0.00211, 0.00152 (0.00133). Twice the paper's
  0.00045, from three times.
- MI coefficients: 0.0035 / 0.0015 (late 0.0051 / 0.0021), random walk 0.0027 / 0.0012,
  lawnmower 0.0025 / 0.0011 (validation 0.0018), against 0.0070 / 0.0039, 0.0043 / 0.0021,
  0.0044 / 0.0023 (0.0031). Under half the paper's 0.0074 single pass, a fifth averaged.
- Fisher map: D(phi || phi_nn) 0.0048 / 0.0028 (validation 0.0044, 15 epochs), against
  0.0156 / 0.0092 (0.0138).
- MI map: 0.0043 / 0.0022 (validation 0.0036, 16 epochs), against 0.0102 / 0.0061 (0.0084).
- Time: the fourth channel adds 0.00-0.02 ms (interleaved: maps 0.490 / 0.477 against 0.474 /
  0.479 ms for the seventh round's MI / Fisher maps, MI coefficients 0.365 against 0.352).

Then a gate on the coefficient networks' second hidden layer (`CoefNetConfig(gate=True)`,
`--gate`: ``relu(fc2 h1) * (1 + W h1)``, zero-initialised, so training starts from the plain
network), for products of features, which ReLU layers build only piecewise (a Fisher map is a
quadratic form of the belief). Measured before the linear residual channel; greedy evaluation
single pass, random walk, and validation, against the network replaced:

- FOV coefficients, two threads alone (24 epochs, 12 of them KL): 0.0236, random walk 0.0109
  (validation 0.0143), against 0.0250, 0.0124 (0.0155): shipped. Epoch for epoch it was ahead
  from the first (validation 0.0208 against 0.0262 at epoch 20). Time: the same within the
  machine's noise (0.517 against 0.518 and 0.484 against 0.464 ms, two interleaved runs).
- The same with the residual input channel (`--residual`): 0.0228, random walk 0.0113
  (validation 0.0142). Level: not taken.
- The same on one thread (17 epochs, 5 KL): 0.0257 (validation 0.0159).
- Fisher coefficients, one thread, two runs (10 and 11 epochs): 0.00162 and, with
  `--init-seed 1`, 0.00136 (validation 0.00154 and 0.00133; random walk 0.00211, lawnmower
  0.00152), against 0.00166 (0.00159; 0.00235, 0.00214) for the network replaced and
  0.00166-0.00189 for the four runs without the gate. The second is shipped: better on all
  three sets of beliefs (and replaced in turn by the linear-residual run above); the two
  runs' spread (0.00136-0.00162) is the scatter, so the gate is worth about 15 %. Its median
  belief 0.00045. Time: +0.01-0.02 ms (0.421 against 0.404 and 0.498 against 0.489 ms,
  interleaved).
- Bearing MI coefficients, one thread (12 epochs): 0.0076 / 0.0046 (validation 0.0031, random
  walk 0.0044 / 0.0026), against 0.0070 / 0.0039 (0.0031; 0.0043 / 0.0021). Worse averaged:
  not taken, and MI's default stays without the gate.
- The five ungated Fisher coefficient runs of the seventh and eighth rounds averaged (their
  coefficient vectors): 0.00134, against 0.00166-0.0030 alone. Their errors correlate 0.6-0.7
  (0.92 between the two format-3 runs of one recipe): most of the error is shared by every
  run, not scatter that averaging removes.
- Where the Fisher error is (the first gated run): the 210 of 2 000 beliefs with a peak of 0.9 or
  more 0.0072 each, 47 % of the mean; the 1 089 with no cell above 0.1, 0.0007 each. Both
  would have to fall 2-7 times for the paper's 0.00045.
- FOV coefficients have a flat spectrum: keeping the 8 000 of the 10 710 numbers with the
  largest RMS over the evaluation's maps (the rest zero) already costs D(phi~ || phi~_cut) =
  0.0034 on 200 greedy beliefs (6 000: 0.0077, 4 000: 0.015). Our truncation D(phi || phi~) is
  0.027 against the paper's 0.10: the detail our basis keeps is what the network has to
  predict.

Eighth round (the bearing MI map and coefficient networks and both FOV networks; the bearing
Fisher networks are the seventh round's): data format 3 (the MI maps of beliefs whose peak
rounds to 1.0, and the greedy controller's MI, without round-off; `models/README.md`), and a
training step on channels-last batches with the fused Adam step (same arithmetic, about 10 %
faster). One run each from scratch, 840 s, one thread, two at a time (the FOV coefficient
network alone on two threads). Greedy evaluation (format 3 truth, the 2 000 beliefs,
`Inference` on the cached beliefs), single pass / D4-averaged, and validation, against the
networks they replace measured on the same truth:

- MI coefficients: 0.0070 / 0.0039 (validation 0.0031), against 0.0107 / 0.0068 (0.0053 on
  format 2). Below the paper's 0.0074 single pass, about half of it averaged. Early beliefs
  (step < 10), whose maps format 3 left alone, fell too (0.0044 -> 0.0031 single pass): part of
  it is the twelfth epoch the faster step bought (11 before) or run-to-run scatter.
- MI map: 0.0102 / 0.0061 (validation 0.0084, 17 epochs), against 0.0121 / 0.0087 (0.0132,
  15 epochs).
- FOV coefficients: 0.0251 (validation 0.0155), against 0.0254 (0.0157): 27 epochs in the time
  (15 of them KL) against 18 (6), on a quieter machine, and level: capacity, not epochs, bounds
  it under the 0.5 ms budget. Trained with the KL loss's L1 term at 0.01 (`kl_l1_weight`).
- FOV map: D(phi || phi_nn) 0.0193 (validation 0.0147), against 0.0200 (0.0153).
- The L1 term's weight (`--kl-l1-weight`, 0.1 by default; at the end of training it was half of
  the loss): bearing MI coefficients with 0.01 read 0.0071 / 0.0042 (validation 0.0034), with
  0.1 (shipped) 0.0070 / 0.0039; Fisher with 0.01 0.00178 (0.0015). No difference.
- bfloat16 training (`--precision bfloat16`: the forward pass autocast, weights, loss and
  validation float32; a Fisher coefficient step 50 -> 25 ms, a map step 40 -> 30 ms): the
  Fisher coefficient network ran 20 epochs in the time against 11 and read 0.00189 (validation
  0.0013), with 2 warm-up epochs instead of 4 validation 0.0017. No better: not the default.
- Fisher coefficients, the default recipe on format 3: 0.00184 (validation 0.0017). Not taken:
  the shipped seventh-round network, 0.00166, is the best of the four runs of this recipe
  (0.00166-0.00189, a 13 % spread: the run-to-run scatter). The Fisher maps did not change in
  format 3 (apart from the 4 searches that fly differently), so the Fisher map network stays.

Seventh round (the four bearing networks; the FOV networks are the sixth round's): data format
2, in which the exact maps of beliefs concentrated on one cell are computed without round-off
(in format 1 they were FFT noise once the residual mass fell below about 1e-13: 10.5 % of the
greedy evaluation beliefs, where 78-90 % of every bearing network's error was), and a third
input channel, the belief without its peak (`residual=True`). Same recipes, machine and
protocol as before (one run each from scratch, 840 s, one thread, two at a time). Greedy
evaluation (100 searches, format 2 truth, the 2 000 beliefs; `Inference` run on the cached
beliefs against their stored maps and coefficients, which `onboard evaluate`, recomputing the
truth from double-precision beliefs, reads up to 2 % differently), single pass / D4-averaged,
and validation, against the networks they replace measured the same way:

- Fisher coefficients: 0.00167 (validation 0.0016), against 0.0054 (0.0029).
- MI coefficients: 0.0113 / 0.0078 (0.0053), against 0.0270 / 0.0228 (0.0053).
- Fisher map: D(phi || phi_nn) 0.0153 / 0.0089 (0.0138), against 0.0390 / 0.0313 (0.0362).
- MI map: 0.0133 / 0.0095 (0.0132), against 0.0445 / 0.0373 (0.0169).
- Which of the two did it (bearing MI, format-2 data, the same runs without the residual
  channel): coefficients 0.0136 / 0.0108 (validation 0.0053), maps 0.0254 / 0.0223 (0.0239).
  So the data alone took the MI coefficient network from 0.0228 to 0.0108 (D4) and the
  channel on to 0.0078; the map network from 0.0373 to 0.0223, and the channel on to 0.0095.
- The residual channel alone, on format-1 data and truth: Fisher coefficients 0.0054 against
  0.0063, MI 0.0185 / 0.0151 against 0.0188 / 0.0149: with noise for targets it had little
  to read.

Sixth round (the FOV map and coefficient networks and the bearing Fisher coefficient network;
the bearing maps are the third round's, the bearing MI coefficient network the fifth's): the
fifth (third, for the FOV map) round's recipes on canonically oriented beliefs
(`canonical=True`: each belief and its target moved by the one of the field's eight symmetries
that puts the belief's mean in one octant, `models.augment.canonical_elements`, instead of a
random symmetry per batch; inference does the same, so the network is exactly equivariant at
the cost of one pass). One run each from scratch, same machine and protocol as the fifth round.
D(phi~ || phi~_nn) on the 2 000 beliefs of the 100 greedy evaluation searches (single pass; D4
averaging is the same pass for a canonical network), and the validation reconstruction KL,
against the fifth round's single / D4-averaged:

- Fisher: 0.0063 (0.0029), against 0.0092 / 0.0064 (0.0068).
- MI: 0.0173 (0.0043), against 0.0188 / 0.0149 (0.0053). Late greedy beliefs (step >= 10)
  0.030 against 0.031: the canonical orientation helped the early ones only. Not taken: the
  service flies on the D4 average (0.0149), and with the canonical network the bearing search
  reached 10 m in 18.0 s against 17.0 with the fifth round's (`onboard evaluate-search`, 50
  searches, separate runs).
- FOV: 0.0254 (0.016), against 0.0538 / 0.0492 (0.029); 18 KL epochs in the time against 24
  (test runs shared the machine for about four of its minutes).
- FOV map: D(phi || phi_nn) 0.0200 (validation 0.0153), against 0.036 / 0.030 (0.0272).
- Bearing maps the same way (not taken: their D4 average, which the service flies on, stays
  better): Fisher 0.0416 (validation 0.0340), against 0.041 / 0.032 (0.0362); MI 0.0231
  (0.0158), against 0.025 / 0.020 (0.0169).
- MI coefficients with the late greedy beliefs three times per epoch (`late_repeat=3`):
  0.0180 (0.0050), 8 epochs in the time against 12; not taken.

Fifth round (the three coefficient networks): the same
recipes as the fourth round with the rate of the KL phase annealed along a half cosine of the
time left (`schedule="cosine"`) instead of halved on validation plateaus; every earlier run was
still improving when its 840 s ran out. One run each from scratch on a slower machine than the
earlier rounds' (one thread, two at a time for bearing; FOV alone on two threads). D(phi~ ||
phi~_nn) on the 2 000 beliefs of the 100 greedy evaluation searches, single pass / D4-averaged,
and the validation reconstruction KL:

- Fisher: fourth round 0.0110 / 0.0072 (validation 0.0086); cosine 0.0092 / 0.0064 (0.0068,
  shipped); the same recipe with another initialisation, batch order and augmentation
  (`--init-seed 1`) 0.0100 / 0.0067 (0.0072). That pair is the one measured run-to-run
  scatter: 8 % on the evaluation, 6 % on validation.
- MI: fourth round 0.0196 / 0.0147 (0.0064); cosine 0.0188 / 0.0149 (0.0053, shipped).
- FOV: third round 0.0581 / 0.0505 (0.033); cosine 0.0538 / 0.0492 (0.029, shipped).
- Map networks with the cosine schedule: bearing MI 0.0252 / 0.0204 -> 0.0238 / 0.0188
  (kl_map), bearing Fisher 0.0410 / 0.0325 -> 0.0421 / 0.0356, FOV validation 0.0272 ->
  0.0319 (17 epochs in the time against 20). Within the scatter or worse: not taken.
- FOV coefficients with a 64-wide bottleneck (output layer 2.7 MB instead of 4.1 MB), for
  the 0.5 ms budget: 0.42 against 0.47 ms a call (interleaved, one process), validation
  0.061 against 0.047; not taken.

Fourth round (the two bearing coefficient networks; the other four are the third round's):
one `onboard train` run from scratch each, same protocol as below. Late greedy beliefs
(step >= 10, the concentrated ones that dominate the error) visited twice per epoch
(`late_repeat=2`), and for Fisher the belief's own 6 x 6 cosine coefficients fed to the
bottleneck and linearly to the output (`belief_order=5`). Single A/B runs of 840 s, one thread,
two at a time; D(phi~ || phi~_nn) on the 2 000 beliefs of the 100 greedy evaluation searches,
single pass / D4-averaged:

- MI: third round 0.0214 / 0.0175; late_repeat 0.0196 / 0.0147 (shipped); belief_order
  0.0196 / 0.0168; both 0.0254 / 0.0195 (fewer epochs in the time).
- Fisher: third round 0.0137 / 0.0084; both 0.0110 / 0.0072 (shipped); late_repeat alone
  worse (validation 0.026 against 0.017).
- late_repeat on the bearing MI map network: validation 0.020 against 0.017; not taken.

Run-to-run scatter of one recipe is not measured; differences of 10 % may be within it.

Third round: each network is one `onboard train` run from scratch
(default settings, `--threads 1`, two runs at a time on the 2-core machine), at most 840 s of
training, with D4 augmentation (a random rotation or reflection of the field per batch;
`models/augment.py`) and 4 800 (bearing) / 1 500 (FOV) more greedy searches for training.
What decided the settings (validation figures; A/B runs in the same minutes, side by side):

- Augmentation, bearing MI map, 6 minutes: without 0.0387, with 0.0334 (KL). A wider map
  network (c1 12, c2 24, c3 48, hidden 96; 0.50 ms) reached 0.0368 in 3 epochs in the same
  time; not taken.
- Bearing coefficients from scratch: L1 for 4 epochs, then the reconstruction KL (+ 0.1 L1).
  The KL phase at lr 2e-3 diverged (0.06 -> 0.11); at 3e-4 it learns. In 5 minutes the
  default network reached D(phi~ || phi~_nn) 0.0128, one with twice the encoder and hidden
  256 / 128 reached 0.0121 (0.25 ms a vector): shipped.
- FOV coefficients: the default sensor's maps have period 180 degrees in heading, so the
  odd-q coefficients are zero (checked on the data at training time); predicting only the
  even rows halves the output layer and pays for a bottleneck of 96 instead of 48 at the same
  0.22 ms. The full-layout network trained from scratch in 14 minutes reached only 0.065
  (validation), against 0.033 for the second round's 40-minute chain of fine-tunes.

Earlier rounds (fine-tuning chains; their checkpoints are in the git history):

- Map network, first design (c1 16, c2 32, c3 32, hidden 128, 5x5 first convolution,
  concatenated skips; 467 k parameters): 4.1 ms a map single-threaded, over the 1 ms budget.
  Shipped since: c1 8, c2 16, c3 32, hidden 64, 3x3 first convolution, additive skips (219 k).
- FOV coefficient network: hidden 256 / 64 (1.8 M parameters, 2.0 ms), 256 / 128 (3.2 M,
  7.9 ms); then 128 / 48 (1.26 M): the 21 420-wide output layer dominates size and time.
- FOV map network: a randomly initialised output layer stalled at the uniform map
  (validation KL 0.33; uniform 0.28); a zero-initialised one learns at once.
- FOV coefficients with the L1 loss stalled at the mean (validation 0.124 for 3 epochs); MSE
  learns (Parseval: it is the L2 error of the reconstruction).
- Bearing coefficients: L1 alone gave validation D(phi~ || phi~_nn) 0.057 (Fisher) and
  0.045 (MI); fine-tuning with the reconstruction-KL loss brought both to 0.023.
- Second round: fine-tunes of the first round's checkpoints at lower rates, the FOV
  coefficients on the SE(2) reconstruction KL (evaluation 0.111 -> 0.062), and 1 200 more
  greedy bearing searches (bearing maps 0.092 -> 0.078 Fisher, 0.053 -> 0.045 MI): data, not
  epochs, was the limit, which the third round acted on.
"""


def card_from_checkpoint(path: Path) -> None:
    """(Re)write the model card beside a checkpoint from what the checkpoint holds."""
    from models.checkpoint import read_checkpoint

    c = read_checkpoint(path)
    write_card(Path(path).with_suffix(".md"), Path(path), c["kind"], c["modality"], c["metric"],
               c["net_config"], c["meta"], tried=SIZES_TRIED)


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


def write_card(path: Path, ckpt: Path, kind, modality, metric, cfg: dict, meta: dict,
               tried: str | None = SIZES_TRIED) -> None:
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
    if tried:
        lines += ["", "## Sizes tried", tried]
    path.write_text("\n".join(lines) + "\n")
