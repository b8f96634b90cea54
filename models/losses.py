"""Coefficient-network losses, on normalised vectors ``(B, D)`` (``models.coefs``).

- ``l1`` and ``mse``: of the normalised coefficients (the paper's is L1; for SE(2) the squared
  error is, by Parseval, the L2 error of the reconstruction).
- ``kl``: the evaluation's metric made a loss, ``D(phi~ || phi~_nn)`` between the clipped,
  renormalised reconstructions of the true and predicted coefficients (docs/conventions.md §5), plus
  ``l1_weight`` times the L1 loss, which keeps a gradient where the clip flattens the KL's.

Reconstruction is linear in the coefficients. For the cosine basis it is one matrix (states x
coefficients). For SE(2) that matrix would be 28 224 x 10 710; ``Se2Reconstruction``
factorises it and folds the field's quarter-turn symmetry into it. ``ClippedKL`` is the clip,
the renormalisation and the divergence in one pass with a hand-written gradient.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.nn import functional as F

from models.coefs import q_rows

COEF_LOSSES = ("l1", "mse", "kl")


def clip_normalise(rec: torch.Tensor, rel_floor: float) -> torch.Tensor:
    """Rows clipped at ``rel_floor`` times their maximum and renormalised (as
    ``onboard.fourier.clip_renormalise``, batched)."""
    top = rec.max(dim=1, keepdim=True).values.clamp(min=1e-30)
    rec = torch.maximum(rec, rel_floor * top)
    return rec / rec.sum(dim=1, keepdim=True)


def neg_entropy(p: torch.Tensor) -> torch.Tensor:
    """``sum p log p`` per row, with ``0 log 0 = 0``."""
    return (p * p.clamp(min=1e-45).log()).sum(1)


class ClippedKL(torch.autograd.Function):
    """Per row, ``D(p || clip_normalise(r))``: ``p`` normalised rows (no gradient), ``r`` raw
    reconstructions ``(B, S)``; ``plogp``, if given, is ``neg_entropy(p)``.

    With ``c = max(r, f max r)`` and ``Z = sum c`` the divergence is ``sum p log p - sum p
    log c + log Z``, and its gradient ``1 / Z - p / c`` reaches ``r`` where it is above the
    floor and, through the floor, the row's maximum for the rest. Autograd on the same lines
    keeps a dozen copies of the ``(B, S)`` array and reads them as many times again.
    """

    @staticmethod
    def forward(ctx, rec: torch.Tensor, p: torch.Tensor, rel_floor: float,
                plogp: torch.Tensor | None = None) -> torch.Tensor:
        top, arg = rec.max(dim=1, keepdim=True)
        floor = rel_floor * top.clamp(min=1e-30)
        keep = (rec >= floor).to(rec.dtype)  # float: bool masks are slow on some builds
        clipped = torch.maximum(rec, floor)
        z = clipped.sum(dim=1, keepdim=True)
        if plogp is None:
            plogp = neg_entropy(p)
        kl = plogp - (p * clipped.log()).sum(1) + z[:, 0].log()
        ctx.save_for_backward(p, clipped, keep, arg, z, top > 1e-30)
        ctx.rel_floor = rel_floor
        return kl

    @staticmethod
    def backward(ctx, grad_kl: torch.Tensor):
        p, clipped, keep, arg, z, live = ctx.saved_tensors
        d = (1.0 / z - p / clipped) * grad_kl[:, None]
        grad = d * keep
        to_floor = (d - grad).sum(1, keepdim=True) * (ctx.rel_floor * live)  # d where clipped
        grad.scatter_add_(1, arg, to_floor)
        return grad, None, None, None


def quarter_turn_orbits(grid) -> np.ndarray:
    """``(4, n^2 / 4)`` cell indices: row 0 the cells north-east of the field centre, row ``k``
    the same cells turned ``k`` quarter turns about the centre (``psi -> psi + k pi / 2``).
    Together the rows hold every cell once."""
    north, east = grid.centres_ne_m
    c = grid.size_m / 2.0
    dn, de = (north - c).ravel(), (east - c).ravel()
    cell = {(round(a, 6), round(b, 6)): i for i, (a, b) in enumerate(zip(dn, de, strict=True))}
    rows = [np.flatnonzero((dn > 0) & (de > 0))]
    for _ in range(3):  # (dn, de) -> (-de, dn) turns psi = atan2(de, dn) by +pi / 2
        rows.append(np.array([cell[(round(-de[i], 6), round(dn[i], 6))] for i in rows[-1]]))
    orbits = np.stack(rows)
    if sorted(orbits.ravel().tolist()) != list(range(dn.size)):
        raise ValueError("the SE(2) loss needs a square grid with no cell on its centre")
    return orbits


class Se2Reconstruction:
    """Normalised ``q >= 0`` vectors ``(B, D)`` -> reconstructions ``(B, S)`` in torch, float32,
    with the states in a fixed order of its own (both maps of a KL alike; the KL is a sum).

    As ``Se2Basis.reconstruct`` of ``models.coefs.from_vector``: the ``q = 0`` row made
    conjugate-symmetric, ``G_q = sum_{l,s} phi_{q,l,s} F_ls`` at the cell centres, then
    ``sum_q G_q e^{i q z}`` at the headings. Two symmetries make it cheap, both exact:

    - A quarter turn about the field centre multiplies ``F_ls`` by ``i^l``. So with ``B_m =
      sum_{l = m mod 4} phi_{q,l,s} F_ls`` on the quarter of the cells north-east of the
      centre, ``G_q`` on that quarter turned ``k`` times is ``sum_m i^(m k) B_m``: four
      products a quarter the size of the one for all cells (about 4 MFLOP a sample, not 17).
      States come in orbit order (``quarter_turn_orbits``), heading last.
    - With even ``q`` only (``q_step = 2``) the reconstruction at heading ``z + pi`` is the one
      at ``z``: only the first ``H / 2`` headings are made, and a KL over them is the KL over
      all ``H``.
    """

    def __init__(self, basis, mean: np.ndarray, scale: float, q_step: int = 1):
        K = self.order = basis.order
        H = basis.grid.headings
        self.L = L = 2 * K + 1
        q = q_rows(K, q_step)
        self.Q = len(q)
        self.orbits = quarter_turn_orbits(basis.grid)
        quarter = self.quarter = self.orbits.shape[1]
        pos = basis._pos[self.orbits[0]].reshape(quarter, L, K)  # F_ls on the first quarter
        # Orders padded to a multiple of four with zero columns: then the orders of one residue
        # ``j = l + K = r mod 4`` are a strided slice, and the split is a reshape.
        self.L4 = L4 = -(-L // 4) * 4
        pos = np.concatenate([pos, np.zeros((quarter, L4 - L, K))], axis=1)
        W = L4 // 4 * K
        P = np.zeros((4, 2 * W, 2 * quarter))  # [re, im] @ P_r -> [B_r re, B_r im]
        for r in range(4):
            f = pos[:, r::4].reshape(quarter, W)
            P[r, :W, :quarter], P[r, :W, quarter:] = f.real.T, f.imag.T
            P[r, W:, :quarter], P[r, W:, quarter:] = -f.imag.T, f.real.T
        self.P = torch.tensor(P, dtype=torch.float32)
        # [G re, G im] at turn k from [B_r re, B_r im]: i^(l k), l = r - K mod 4, as one real
        # (8 x 8) matrix, rows (part, k), columns (r, part).
        angle = np.outer(np.arange(4), (np.arange(4) - K) % 4) * np.pi / 2  # [k, r]
        c, s = np.round(np.cos(angle)), np.round(np.sin(angle))
        turn = np.zeros((2, 4, 4, 2))
        turn[0, :, :, 0], turn[0, :, :, 1] = c, -s
        turn[1, :, :, 0], turn[1, :, :, 1] = s, c
        self.turn = torch.tensor(turn.reshape(8, 8), dtype=torch.float32)
        self.headings = H // 2 if q_step == 2 and H % 2 == 0 else H
        z = 2 * np.pi * np.arange(self.headings) / H
        w = np.where(q == 0, 1.0, 2.0)[:, None] * basis._volume
        # [G re, G im] (.., 2Q) @ CS -> the map at the headings.
        self.CS = torch.tensor(np.concatenate([w * np.cos(np.outer(q, z)),
                                               -w * np.sin(np.outer(q, z))]),
                               dtype=torch.float32)
        self.mean = torch.as_tensor(mean, dtype=torch.float32)
        self.scale = float(scale)
        self.rev = torch.arange(L - 1, -1, -1)

    @property
    def states(self) -> np.ndarray:
        """``(S, 2)``: the (cell, heading) index of each output state."""
        cells = self.orbits.ravel()
        return np.stack(np.meshgrid(cells, np.arange(self.headings), indexing="ij"),
                        -1).reshape(-1, 2)

    def __call__(self, y: torch.Tensor) -> torch.Tensor:
        B, Q, L, K = y.shape[0], self.Q, self.L, self.order
        c = (y * self.scale + self.mean).view(B, 2, Q, L, K)
        re, im = c[:, 0], c[:, 1]
        re0 = 0.5 * (re[:, 0] + re[:, 0, self.rev])
        im0 = 0.5 * (im[:, 0] - im[:, 0, self.rev])
        re = torch.cat([re0[:, None], re[:, 1:]], 1)
        im = torch.cat([im0[:, None], im[:, 1:]], 1)
        parts = F.pad(torch.stack([re, im], 2), (0, 0, 0, self.L4 - L))  # (B, Q, 2, L4, K)
        parts = parts.view(B * Q, 2, self.L4 // 4, 4, K).permute(3, 0, 1, 2, 4)
        b = parts.reshape(4, B * Q, -1) @ self.P  # (4, B Q, 2 quarter): [r, ., (part, x)]
        b = b.view(4, B * Q, 2, self.quarter).permute(1, 3, 0, 2).reshape(B * Q, self.quarter, 8)
        g = b @ self.turn.T  # (B Q, quarter, 8): [., x, (part, k)]
        g = g.view(B, Q, self.quarter, 2, 4).permute(0, 4, 2, 3, 1)  # (B, k, x, part, Q)
        rec = g.reshape(B, 4 * self.quarter, 2 * Q) @ self.CS  # (B, cells, headings)
        return rec.reshape(B, -1)


class ReconstructionKL:
    """``D(phi~ || phi~_nn)`` on clipped reconstructions plus ``l1_weight`` times the L1 loss,
    as ``loss(pred, target)`` on normalised vectors ``(B, D)``.

    The true side needs no gradient and, for fixed targets (no augmentation), never changes:
    ``prepare(targets)`` computes it once, as rows ``[target, p, sum p log p]`` (``p`` its
    clipped, renormalised reconstruction), and ``prepared(pred, rows)`` is then the same loss
    on such rows without reconstructing the targets again (for the FOV network a quarter of a
    training step). ``reconstruct`` maps ``(B, D)`` to raw reconstructions ``(B, S)``.
    """

    def __init__(self, reconstruct, dim: int, l1_weight: float = 0.1, rel_floor: float = 1e-6):
        self.reconstruct = reconstruct
        self.dim = dim
        self.l1_weight = l1_weight
        self.rel_floor = rel_floor

    def _truth(self, target: torch.Tensor) -> torch.Tensor:
        with torch.no_grad(), torch.autocast("cpu", enabled=False):  # the truth is exact
            return clip_normalise(self.reconstruct(target), self.rel_floor)

    def _loss(self, pred, target, p, plogp) -> torch.Tensor:
        # Under a bfloat16 autocast (``TrainSettings.loss_precision``) the reconstruction's
        # products run in bfloat16; the divergence always in the reconstruction's own type.
        rec = self.reconstruct(pred).to(p.dtype)
        with torch.autocast("cpu", enabled=False):
            kl = ClippedKL.apply(rec, p, self.rel_floor, plogp).mean()
        return kl + self.l1_weight * (pred - target).abs().mean()

    def __call__(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return self._loss(pred, target, self._truth(target), None)

    def prepare(self, targets: torch.Tensor, chunk: int = 512) -> torch.Tensor:
        """``(N, D)`` normalised targets -> ``(N, D + S + 1)`` rows for ``prepared``."""
        first = self._truth(targets[:1])
        rows = torch.empty(len(targets), self.dim + first.shape[1] + 1, dtype=first.dtype)
        for i in range(0, len(targets), chunk):
            block = targets[i : i + chunk]
            p = self._truth(block)
            rows[i : i + chunk, : self.dim] = block
            rows[i : i + chunk, self.dim : -1] = p
            rows[i : i + chunk, -1] = neg_entropy(p)
        return rows

    def prepared(self, pred: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """The loss on rows of ``prepare``'s output."""
        D = self.dim
        return self._loss(pred, rows[:, :D], rows[:, D:-1], rows[:, -1])


def reconstruction_kl_loss(basis, mean: np.ndarray, scale: float, l1_weight: float = 0.1,
                           rel_floor: float = 1e-6, q_step: int = 1) -> ReconstructionKL:
    """``ReconstructionKL`` for a cosine basis (double precision: the clip floor, 1e-6 of the
    peak, is at float32's resolution) or an SE(2) one (``Se2Reconstruction``, float32)."""
    if len(basis.shape) == 3:
        reconstruct = Se2Reconstruction(basis, mean, scale, q_step)
    else:
        if np.iscomplexobj(basis.reconstruct(np.zeros(basis.shape))) or len(basis.shape) != 2:
            raise ValueError("the 'kl' coefficient loss needs a cosine or SE(2) basis")
        eye = np.eye(mean.size).reshape((mean.size,) + basis.shape)
        R = torch.tensor(np.stack([basis.reconstruct(e).ravel() for e in eye], 1),
                         dtype=torch.float64)
        mean_t = torch.as_tensor(mean, dtype=torch.float64)

        def reconstruct(y):
            return (y.double() * scale + mean_t) @ R.T

    return ReconstructionKL(reconstruct, len(mean), l1_weight, rel_floor)


def coefficient_loss(name: str, basis, mean: np.ndarray, scale: float, q_step: int = 1,
                     l1_weight: float = 0.1):
    """The coefficient network's loss ``name`` (``COEF_LOSSES``) on normalised vectors."""
    if name == "l1":
        return lambda pred, target: (pred - target).abs().mean()
    if name == "mse":
        return lambda pred, target: ((pred - target) ** 2).mean()
    if name == "kl":
        return reconstruction_kl_loss(basis, mean, scale, l1_weight, q_step=q_step)
    raise ValueError(f"coef_loss must be one of {COEF_LOSSES}, got {name!r}")
