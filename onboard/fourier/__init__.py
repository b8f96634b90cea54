"""Fourier bases (R^2 cosine, SE(2) Fourier-Bessel), reconstruction, ergodic metric, KL."""

from onboard.fourier.kl import clip_renormalise, clipped_kl, kl_divergence
from onboard.fourier.r2 import CosineBasis
from onboard.fourier.se2 import Se2Basis

__all__ = ["CosineBasis", "Se2Basis", "clip_renormalise", "clipped_kl", "kl_divergence"]
