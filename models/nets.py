"""Network definitions: belief -> information map, and belief -> Fourier coefficients.

Both read a belief ``(n, n)`` through the same input features (``BeliefFeatures``):
``b n^2`` (mean 1) and ``clip(log(b n^2), -log_clip) / log_scale``; the log channel carries
the low-mass structure that decides where information is, the linear channel the peak. With
``residual`` a third channel shows the belief without its peak, renormalised, through the same
log: a belief concentrated on one cell has an information map that is zero to first order
(one cell gives no bearing or Fisher information about itself), so its normalised map is set
by the residual mass, often 1e-12 to 1e-20 of the peak and below the log channel's clip.
With ``residual_linear`` one more channel shows that residual without the log: to first order
in its mass such a map is linear in it (the bearing networks read both).

- ``MapNet`` (paper section IV-A): strided convolutions down to ``n/4``, a fully connected
  bottleneck, transposed convolutions back to ``n`` (with U-Net skips from the encoder, which
  keep the sharp structure of Fisher maps), and a log-softmax over *all* sensor states, so the
  output is a distribution: ``(n, n)`` for bearing, ``(n, n, H)`` for FOV (heading last).
  Trained with ``D(phi || phi_nn)``.
- ``CoefNet``: the same encoder, then fully connected layers to the coefficients: the cosine
  array ``(K+1, K+1)`` for bearing, the ``q >= 0`` half of the SE(2) array as real and imaginary
  parts for FOV (``2 x (K+1) x (2K+1) x K`` numbers). Outputs are in normalised units
  (``(coef - mean) / scale``, both stored in the checkpoint).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from onboard.inference.features import belief_features


@dataclass(frozen=True)
class BeliefFeatures:
    """Input normalisation; stored in checkpoints."""

    log_clip: float = 20.0
    log_scale: float = 10.0
    # A third channel: the belief with its largest cell(s) removed, renormalised, as ``log``.
    # Absent from checkpoints made before it (False).
    residual: bool = False
    # And that residual linearly (``rest n^2``, no log): to first order in its mass, the map of a
    # belief concentrated on one cell is linear in the residual, with a kernel set by the peak.
    residual_linear: bool = False

    @property
    def channels(self) -> int:
        return 2 + int(self.residual) + int(self.residual_linear)

    def _log(self, x: torch.Tensor) -> torch.Tensor:
        return torch.log(torch.clamp(x, min=math.exp(-self.log_clip))) / self.log_scale

    def __call__(self, belief: torch.Tensor) -> torch.Tensor:
        """``(B, n, n)`` beliefs (any scale) -> ``(B, channels, n, n)`` features."""
        b = belief / belief.sum(dim=(-2, -1), keepdim=True)
        n2 = b.shape[-1] * b.shape[-2]
        x = b * n2
        channels = [x, self._log(x)]
        if self.residual or self.residual_linear:
            # Every cell equal to the maximum goes (ties included, so that the channel moves
            # with the field's symmetries exactly); nothing left (a uniform belief, or a peak
            # whose residual underflowed) gives the channel's floor everywhere.
            flat = b.flatten(-2)
            top = flat.max(dim=-1, keepdim=True).values
            rest = torch.where(flat >= top, 0.0, flat)
            mass = rest.sum(dim=-1, keepdim=True)
            rest = rest / torch.where(mass > 0, mass, 1.0)  # all zero where mass is
            rest = rest.view_as(b) * n2
            if self.residual:
                channels.append(self._log(rest))
            if self.residual_linear:
                channels.append(rest)
        return torch.stack(channels, dim=1)

    def numpy(self, belief: np.ndarray) -> np.ndarray:
        """One float32 belief ``(n, n)`` -> ``(1, channels, n, n)`` float32 features:
        ``__call__`` in numpy (``onboard.inference.features``, what the companion runs), equal
        to it up to float32 rounding (the sums' order, the log's implementation;
        ``tests/models/test_nets.py``)."""
        return belief_features(belief, self.log_clip, self.log_scale, self.residual,
                               self.residual_linear)


@dataclass(frozen=True)
class MapNetConfig:
    n: int = 28
    out_channels: int = 1  # 1 for bearing maps, H for FOV maps
    c1: int = 8
    c2: int = 16
    c3: int = 32
    hidden: int = 64
    out_kernel: int = 3
    in_channels: int = 2  # BeliefFeatures.channels


@dataclass(frozen=True)
class CoefNetConfig:
    n: int = 28
    out_dim: int = 36
    c1: int = 8
    c2: int = 16
    c3: int = 32
    hidden: int = 128
    hidden2: int = 64
    # > 0: also feed the belief's own low-order cosine coefficients (``belief_order + 1``
    # squared numbers, a fixed DCT of the linear input channel) to the first fully connected
    # layer and, linearly, to the output.
    belief_order: int = 0
    in_channels: int = 2  # BeliefFeatures.channels
    # 3: convolutions of strides 1, 2, 2 (c1, c2, c3 channels); 2: strides 2, 2 (c1, c2; c3
    # unused), the paper's two, a quarter of the first one's work and one op fewer.
    convs: int = 3
    # Multiply the second hidden layer by ``1 + W h1`` (a gate from the first, zero-initialised,
    # so training starts from the plain network): products of features, which a ReLU layer
    # builds only piecewise; a Fisher map is a quadratic form of the belief.
    gate: bool = False


def dct_matrix(n: int, order: int) -> torch.Tensor:
    """``(order + 1, n)`` orthonormal DCT-II rows: ``D[k, i] = a_k cos(pi k (i + 1/2) / n)``."""
    k = torch.arange(order + 1, dtype=torch.float64)[:, None]
    i = torch.arange(n, dtype=torch.float64)[None, :]
    d = torch.cos(math.pi * k * (i + 0.5) / n) * math.sqrt(2.0 / n)
    d[0] /= math.sqrt(2.0)
    return d.float()


class _Encoder(nn.Module):
    """3 x 3 convolutions ``n -> n -> n/2 -> n/4`` (``convs=3``) or ``n -> n/2 -> n/4``
    (``convs=2``; n divisible by 4); returns every layer's output, the last one last."""

    def __init__(self, n: int, c1: int, c2: int, c3: int, in_channels: int = 2,
                 convs: int = 3):
        super().__init__()
        if n % 4:
            raise ValueError(f"networks need the grid n divisible by 4, got {n}")
        if convs not in (2, 3):
            raise ValueError(f"the encoder has 2 or 3 convolutions, got {convs}")
        self.conv1 = nn.Conv2d(in_channels, c1, 3, stride=4 - convs, padding=1)
        self.conv2 = nn.Conv2d(c1, c2, 3, stride=2, padding=1)
        self.conv3 = nn.Conv2d(c2, c3, 3, stride=2, padding=1) if convs == 3 else None
        self.out_channels = c3 if convs == 3 else c2
        self.strided_channels_last = False  # set by ``strided_channels_last``; not stored

    def forward(self, x):
        h1 = F.relu(self.conv1(x))
        if self.strided_channels_last:
            h1 = h1.contiguous(memory_format=torch.channels_last)
        h2 = F.relu(self.conv2(h1))
        if self.conv3 is None:
            return h1, h2
        return h1, h2, F.relu(self.conv3(h2))


class MapNet(nn.Module):
    """Belief features ``(B, C, n, n)`` -> log-probabilities ``(B, n, n[, H])`` summing to one."""

    def __init__(self, cfg: MapNetConfig):
        super().__init__()
        self.cfg = cfg
        m = cfg.n // 4
        self.enc = _Encoder(cfg.n, cfg.c1, cfg.c2, cfg.c3, cfg.in_channels)
        self.fc1 = nn.Linear(cfg.c3 * m * m, cfg.hidden)
        self.fc2 = nn.Linear(cfg.hidden, cfg.c3 * m * m)
        self.up1 = nn.ConvTranspose2d(cfg.c3, cfg.c2, 4, stride=2, padding=1)
        self.up2 = nn.ConvTranspose2d(cfg.c2, cfg.c1, 4, stride=2, padding=1)
        self.out = nn.Conv2d(cfg.c1, cfg.out_channels, cfg.out_kernel,
                             padding=cfg.out_kernel // 2)
        # Start from the uniform map: with 28 224 FOV states a random output layer starts at a
        # KL of ~4 and training stalled at the uniform map's 0.28; from zero it learns at once.
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def logits(self, x):
        """``(B, C, n, n)`` unnormalised log-probabilities, channels (FOV headings) first."""
        h1, h2, h3 = self.enc(x)
        b = F.relu(self.fc1(h3.flatten(1)))
        b = self.fc2(b).view_as(h3)
        # Additive skips from the encoder (U-Net style, cheaper than concatenation).
        u = F.relu(self.up1(F.relu(b + h3)) + h2)
        u = F.relu(self.up2(u) + h1)
        return self.out(u)

    def forward(self, x):
        logits = self.logits(x)  # (B, C, n, n)
        if self.cfg.out_channels > 1:
            logits = logits.permute(0, 2, 3, 1)  # heading last
        else:
            logits = logits[:, 0]
        flat = F.log_softmax(logits.reshape(logits.shape[0], -1), dim=1)
        return flat.view_as(logits)


class CoefNet(nn.Module):
    """Belief features ``(B, C, n, n)`` -> normalised coefficients ``(B, out_dim)``."""

    def __init__(self, cfg: CoefNetConfig):
        super().__init__()
        self.cfg = cfg
        m = cfg.n // 4
        self.enc = _Encoder(cfg.n, cfg.c1, cfg.c2, cfg.c3, cfg.in_channels, cfg.convs)
        extra = (cfg.belief_order + 1) ** 2 if cfg.belief_order else 0
        self.fc1 = nn.Linear(self.enc.out_channels * m * m + extra, cfg.hidden)
        self.fc2 = nn.Linear(cfg.hidden, cfg.hidden2)
        self.fc3 = nn.Linear(cfg.hidden2, cfg.out_dim)
        if cfg.gate:
            self.gate = nn.Linear(cfg.hidden, cfg.hidden2)
            nn.init.zeros_(self.gate.weight)
            nn.init.zeros_(self.gate.bias)
        if extra:
            # Derived from the config, so not stored in checkpoints.
            self.register_buffer("dct", dct_matrix(cfg.n, cfg.belief_order), persistent=False)
            self.skip = nn.Linear(extra, cfg.out_dim, bias=False)
            nn.init.zeros_(self.skip.weight)

    def belief_coefficients(self, x):
        """``(B, (K+1)^2)``: the DCT of the linear channel ``b n^2`` (``x[:, 0]``), over ``n``
        (so the constant term of a uniform belief is 1)."""
        return (self.dct @ x[:, 0] @ self.dct.T).flatten(1) / self.cfg.n

    def _head(self, h1):
        h2 = F.relu(self.fc2(h1))
        if self.cfg.gate:
            h2 = h2 * (1.0 + self.gate(h1))
        return self.fc3(h2)

    def forward(self, x):
        h = self.enc(x)[-1].flatten(1)
        if self.cfg.belief_order:
            c = self.belief_coefficients(x)
            h = F.relu(self.fc1(torch.cat([h, c], dim=1)))
            return self._head(h) + self.skip(c)
        return self._head(F.relu(self.fc1(h)))


class FusedCoefNet(nn.Module):
    """A ``CoefNet`` for inference with its small layers merged: the same sums, fewer ops.

    On one belief each op of the frozen graph costs a few microseconds whatever its size, and
    the head after the encoder is mostly such ops. So: the belief's cosine coefficients are one
    product with ``kron(D, D) / n`` (``(D x D^T) / n`` flattened, instead of two products, a
    flatten and a division); the second hidden layer and its gate are one layer of twice the
    width, split; and the output layer and the belief skip are one layer on their
    concatenated inputs. The same output up to float32 rounding (``tests/models/test_nets.py``).
    It shares the encoder and first layer with ``net`` (they stop requiring gradients) and
    copies the rest.
    """

    def __init__(self, net: CoefNet):
        super().__init__()
        cfg = net.cfg
        self.enc = net.enc
        self.fc1 = net.fc1
        self.gated = cfg.gate
        self.hidden2 = cfg.hidden2
        self.with_belief = bool(cfg.belief_order)
        with torch.no_grad():
            if cfg.gate:
                self.fc2 = nn.Linear(cfg.hidden, 2 * cfg.hidden2)
                self.fc2.weight.copy_(torch.cat([net.fc2.weight, net.gate.weight]))
                self.fc2.bias.copy_(torch.cat([net.fc2.bias, net.gate.bias + 1.0]))
            else:
                self.fc2 = net.fc2
            if self.with_belief:
                d = net.dct.double()
                self.belief = nn.Linear(cfg.n * cfg.n, d.shape[0] ** 2, bias=False)
                self.belief.weight.copy_((torch.kron(d, d) / cfg.n).float())
                w3, skip = net.fc3.weight, net.skip.weight
                self.fc3 = nn.Linear(w3.shape[1] + skip.shape[1], w3.shape[0])
                self.fc3.weight.copy_(torch.cat([w3, skip], dim=1))
                self.fc3.bias.copy_(net.fc3.bias)
            else:
                self.fc3 = net.fc3
        for p in self.parameters():
            p.requires_grad_(False)

    def forward(self, x):
        h = self.enc(x)[-1].flatten(1)
        if self.with_belief:
            c = self.belief(x[:, 0].flatten(1))
            h = torch.cat([h, c], dim=1)
        h = F.relu(self.fc1(h))
        h2 = self.fc2(h)
        if self.gated:
            # ``1 + gate(h1)`` with the 1 in the gate half's bias.
            h2 = F.relu(h2[:, : self.hidden2]) * h2[:, self.hidden2 :]
        else:
            h2 = F.relu(h2)
        if self.with_belief:
            h2 = torch.cat([h2, c], dim=1)
        return self.fc3(h2)


def strided_channels_last(net: nn.Module) -> nn.Module:
    """Run ``net``'s strided convolutions channels-last (in place; the same numbers up to
    float32 rounding, other kernels). On one belief and one thread they are about twice as
    fast so (8 -> 16 channels 31 -> 18 us, 16 -> 32 25 -> 13 us); the first convolution, from
    2-4 input channels, is 3.5 times slower so and stays as it is. Training batches run all
    of it channels-last already (``models.train.fit``)."""
    enc = net.enc
    enc.strided_channels_last = True
    enc.conv2.to(memory_format=torch.channels_last)
    if enc.conv3 is not None:
        enc.conv3.to(memory_format=torch.channels_last)
    return net


class SubpixelUp(nn.Module):
    """A ``ConvTranspose2d(kernel 4, stride 2, padding 1)`` computed as a 3 x 3 convolution to four
    times the channels and a pixel shuffle: the same products and sums, in another order, so
    the same output up to float32 rounding (``tests/models/test_nets.py``).

    Output pixel ``(2i + a, 2j + b)`` of the transposed convolution reads input pixels
    ``(i + d, j + e)`` through tap ``(a + 1 - 2d, b + 1 - 2e)`` of its kernel, for the offsets
    ``d, e`` in ``{-1, 0, 1}`` whose tap lies in ``0..3`` (two of the three): so each output
    phase ``(a, b)`` is a 3 x 3 convolution of the input with those taps (zero elsewhere), and
    the four phases interleave as ``pixel_shuffle`` does. On one belief and one thread the
    batch-of-one transposed kernel is the slower (AVX2 CPU: 32 -> 16 channels at 7 x 7 0.19 ->
    0.10 ms, 16 -> 8 at 14 x 14 0.21 -> 0.10, measured under load).
    """

    def __init__(self, up: nn.ConvTranspose2d):
        super().__init__()
        if (up.kernel_size, up.stride, up.padding, up.output_padding, up.dilation,
                up.groups) != ((4, 4), (2, 2), (1, 1), (0, 0), (1, 1), 1):
            raise ValueError("SubpixelUp needs ConvTranspose2d(kernel 4, stride 2, padding 1)")
        w = up.weight.detach()  # (in, out, 4, 4)
        c_in, c_out = w.shape[:2]
        sub = w.new_zeros(c_out, 2, 2, c_in, 3, 3)
        for a in (0, 1):
            for d in (-1, 0, 1):
                ky = a + 1 - 2 * d
                if not 0 <= ky < 4:
                    continue
                for b in (0, 1):
                    for e in (-1, 0, 1):
                        kx = b + 1 - 2 * e
                        if 0 <= kx < 4:
                            sub[:, a, b, :, d + 1, e + 1] = w[:, :, ky, kx].T
        self.conv = nn.Conv2d(c_in, 4 * c_out, 3, padding=1, bias=up.bias is not None)
        with torch.no_grad():
            self.conv.weight.copy_(sub.reshape(4 * c_out, c_in, 3, 3))
            if up.bias is not None:
                self.conv.bias.copy_(up.bias.detach().repeat_interleave(4))

    def forward(self, x):
        return F.pixel_shuffle(self.conv(x), 2)


def subpixel_upsampling(net: MapNet) -> MapNet:
    """``net``'s transposed convolutions replaced by ``SubpixelUp`` (in place; inference only:
    the checkpoint keeps the transposed layers' weights)."""
    net.up1 = SubpixelUp(net.up1)
    net.up2 = SubpixelUp(net.up2)
    return net


def build(kind: str, config: dict) -> nn.Module:
    if kind == "map":
        return MapNet(MapNetConfig(**config))
    if kind == "coef":
        return CoefNet(CoefNetConfig(**config))
    raise ValueError(f"network kind must be 'map' or 'coef', got {kind!r}")


def config_dict(net: nn.Module) -> dict:
    return asdict(net.cfg)


def kl_loss(log_q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Mean over the batch of ``D(p || q) = sum_{p > 0} p (log p - log q)``."""
    p = p.flatten(1)
    log_q = log_q.flatten(1)
    logp = torch.log(torch.where(p > 0, p, torch.ones_like(p)))
    return (p * (logp - log_q)).sum(1).mean()
