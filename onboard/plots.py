"""Pictures of beliefs, maps and trajectories (matplotlib, no display needed)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from onboard.geometry import Grid  # noqa: E402


def _show(ax, arr, grid: Grid, title: str, cmap="viridis"):
    # Arrays are [north, east]; draw east to the right and north up.
    im = ax.imshow(arr, origin="lower", extent=(0, grid.size_m, 0, grid.size_m), cmap=cmap)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(title)
    return im


def plot_belief_and_map(belief, phi, grid: Grid, path, title: str = "", headings=(0, 9, 18, 27)):
    """Belief beside its map; an FOV map is shown at a few headings."""
    panels = [("belief", belief)]
    if phi.ndim == 3:
        for k in headings:
            panels.append((f"map, heading {grid.headings_deg[k]:.0f} deg", phi[:, :, k]))
    else:
        panels.append(("map", phi))
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 4), squeeze=False)
    for ax, (name, arr) in zip(axes[0], panels, strict=True):
        _show(ax, arr, grid, name)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_trajectory(belief, grid: Grid, north_m, east_m, path, target_ne=None, title: str = "",
                    estimate_ne=None, window=None):
    """A trajectory over the belief, with the estimate and the true emitter where known.

    The belief is drawn on a log scale (down to 1e-12 of its peak): late in a search nearly all
    the mass sits on one cell, which a linear scale shows as one bright cell on black.
    ``window`` (a ``onboard.window.Window``): where the belief's grid lies in ``grid``'s field,
    when it follows the belief; it is outlined.
    """
    b = np.asarray(belief, dtype=float)
    peak = float(b.max()) if b.size and b.max() > 0 else 1.0
    log_b = np.log10(np.maximum(b / peak, 1e-12))
    fig, ax = plt.subplots(figsize=(5.6, 5))
    im = _show(ax, log_b, grid, title or "trajectory over belief", cmap="magma")
    if window is not None and window.size_m != grid.size_m:
        e0, n0, side = window.east_m, window.north_m, window.size_m
        im.set_extent((e0, e0 + side, n0, n0 + side))
        ax.plot([e0, e0 + side, e0 + side, e0, e0], [n0, n0, n0 + side, n0 + side, n0], "w-",
                lw=0.6)
        ax.set_xlim(0, grid.size_m)
        ax.set_ylim(0, grid.size_m)
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="log10 belief / peak")
    ax.plot(np.asarray(east_m), np.asarray(north_m), "c-", lw=1.2, label="trajectory")
    if len(north_m):
        ax.plot(east_m[0], north_m[0], "go", label="start")
    if estimate_ne is not None:
        ax.plot(estimate_ne[1], estimate_ne[0], "x", color="lime", ms=10, mew=2,
                label="estimate")
    if target_ne is not None:
        ax.plot(target_ne[1], target_ne[0], "w*", ms=12, label="emitter")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
