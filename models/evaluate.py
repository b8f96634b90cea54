"""The paper's evaluation (Tables I and II, Figures 1 and 2) on fresh searches.

For each case (bearing/Fisher, bearing/MI, FOV/MI) we fly ``simulations`` searches of ``steps``
steps with a controller (greedy by default, the paper's; ``random`` or ``lawnmower`` for the
robustness check), from seeds on the evaluation stream (disjoint from training by
construction, see ``models.data``), and at every step compare:

- ``kl_map`` = ``D(phi || phi_nn)``: exact map vs network map;
- ``kl_coef`` = ``D(phi~ || phi~_nn)``: reconstruction from the true coefficients vs from the
  network's (both clipped at 1e-6 of their maximum and renormalised);
- ``kl_truncation`` = ``D(phi || phi~)``: what truncating the series loses;

and the median single-threaded times in ms of the exact map, the network map, the exact
coefficients (including making the exact map) and the network coefficients.

Each case also reports, under ``"symmetrised"``, the same network figures with the networks
averaged over the field's eight symmetries (``symmetry="d4"``, ``models.augment``), and
``kl_coef_projected``: the coefficients of the network map projected on the basis (what
``NetworkMapper`` plans on for FOV), for both.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np

from models.coefs import reconstruction_kl
from models.data import DataSpec, load_or_generate
from onboard.fourier import clipped_kl, kl_divergence
from onboard.mappers import ExactMapper, NetworkMapper, basis_for

CASES = (("bearing", "fisher"), ("bearing", "mutual"), ("fov", "mutual"))

# docs/conventions.md §7.
PAPER_KL = {
    ("bearing", "fisher"): (0.069, 0.00045, 2.78),
    ("bearing", "mutual"): (0.036, 0.0074, 0.049),
    ("fov", "mutual"): (0.038, 0.010, 0.10),
}
PAPER_TIME_S = {  # (map, coefficients) for exact and network
    ("bearing", "fisher"): {"exact": (0.0061, 0.0061), "network": (0.0031, 0.0016)},
    ("bearing", "mutual"): {"exact": (0.33, 0.33), "network": (0.0021, 0.0013)},
    ("fov", "mutual"): {"exact": (0.76, 1.33), "network": (0.0093, 0.026)},
}


CONCENTRATED_PEAK = 0.9  # a belief's largest cell holding this much of the mass


def _timed(fn, arg):
    t0 = time.perf_counter()
    out = fn(arg)
    return out, (time.perf_counter() - t0) * 1e3


def evaluate_case(data: dict, grid, sensor, metric: str, *, models_dir=None, r2_order=5,
                  se2_order=17, keep_examples: int = 0):
    """KL figures and times for one case over every recorded belief."""
    basis = basis_for(grid, sensor, r2_order, se2_order)
    exact = ExactMapper(grid, sensor, metric, basis)
    nets = {symmetry: NetworkMapper(grid, sensor, metric, basis, folder=models_dir,
                                    coefficients="network",  # the coefficient network itself
                                    symmetry=symmetry)
            for symmetry in ("none", "d4")}
    beliefs = np.asarray(data["belief"])
    kl_trunc = []
    kl = {s: {"kl_map": [], "kl_coef": [], "kl_coef_projected": []} for s in nets}
    times = {"map_exact": [], "coef_exact": []}
    times.update({s: {"map_network": [], "coef_network": []} for s in nets})
    examples = []
    for k, b32 in enumerate(beliefs):
        b = b32.astype(np.float64)
        b /= b.sum()
        phi, t = _timed(exact.map, b)
        times["map_exact"].append(t)
        coef, t = _timed(exact.coefficients, b)
        times["coef_exact"].append(t)
        kl_trunc.append(clipped_kl(phi, basis.reconstruct(coef)))
        for symmetry, net in nets.items():
            phi_nn, t = _timed(net.map, b32)
            times[symmetry]["map_network"].append(t)
            coef_nn, t = _timed(net.coefficients, b32)
            times[symmetry]["coef_network"].append(t)
            kl[symmetry]["kl_map"].append(kl_divergence(phi, phi_nn))
            kl[symmetry]["kl_coef"].append(reconstruction_kl(basis, coef, coef_nn))
            kl[symmetry]["kl_coef_projected"].append(
                reconstruction_kl(basis, coef, basis.coefficients(phi_nn)))
            if k < keep_examples and symmetry == "none":
                examples.append({"belief": b, "phi": phi, "phi_nn": phi_nn,
                                 "rec": basis.reconstruct(coef),
                                 "rec_nn": basis.reconstruct(coef_nn)})

    flat = beliefs.reshape(len(beliefs), -1).astype(np.float64)
    concentrated = flat.max(axis=1) / flat.sum(axis=1) >= CONCENTRATED_PEAK

    def figures(symmetry):
        out = {name: float(np.mean(v)) for name, v in kl[symmetry].items()}
        out["time_ms"] = {name: float(statistics.median(v))
                          for name, v in times[symmetry].items()}
        # Beliefs with nearly all their mass on one cell (maps of the order of the residual
        # mass) against the rest: where the error is.
        out["by_peak"] = {
            "fraction_concentrated": float(concentrated.mean()),
            **{f"{name}_{part}": float(np.mean(np.asarray(kl[symmetry][name])[mask]))
               if mask.any() else None
               for name in ("kl_map", "kl_coef")
               for part, mask in (("concentrated", concentrated), ("rest", ~concentrated))},
        }
        return out

    plain = figures("none")
    result = {
        "modality": sensor.modality,
        "metric": metric,
        "kl_map": plain["kl_map"],
        "kl_coef": plain["kl_coef"],
        "kl_truncation": float(np.mean(kl_trunc)),
        "kl_coef_projected": plain["kl_coef_projected"],
        "time_ms": {
            "map_exact": float(statistics.median(times["map_exact"])),
            "map_network": plain["time_ms"]["map_network"],
            "coef_exact": float(statistics.median(times["coef_exact"])),
            "coef_network": plain["time_ms"]["coef_network"],
        },
        "by_peak": plain["by_peak"],
        "symmetrised": figures("d4"),
    }
    return result, examples


def evaluate(config, *, simulations: int = 100, steps: int = 20, seed: int = 0,
             controller: str = "greedy", models_dir=None, workers: int = 2,
             progress: bool = True, cases=CASES, keep_examples: int = 0):
    """``{"cases": [...]}`` as printed by ``onboard evaluate --json``; examples for figures."""
    import torch

    torch.set_num_threads(1)
    grid = config.grid_geometry
    out, examples, datasets = [], {}, {}
    for modality, metric in cases:
        sensor = config.sensor_for(modality)
        if modality not in datasets:
            spec = DataSpec.make(grid, sensor, seed=seed, counts={controller: simulations},
                                 steps=steps, purpose="evaluate",
                                 r2_order=config.fourier.r2_order,
                                 se2_order=config.fourier.se2_order, lawnmower="onboard")
            datasets[modality] = load_or_generate(spec, workers=workers, progress=progress)
        result, ex = evaluate_case(
            datasets[modality], grid, sensor, metric, models_dir=models_dir,
            r2_order=config.fourier.r2_order, se2_order=config.fourier.se2_order,
            keep_examples=keep_examples,
        )
        out.append(result)
        examples[(modality, metric)] = ex
    return {"cases": out}, examples


def markdown_report(results: dict, *, simulations: int, steps: int, seed: int,
                    controller: str, machine: str) -> str:
    lines = [
        f"# Neural information maps: evaluation ({controller} controller)",
        "",
        f"{simulations} fresh searches x {steps} steps (evaluation seed {seed}), {machine}.",
        "Paper figures (Table I; Table II in seconds, Julia on an i7 laptop) beside ours.",
        "",
        "## KL divergence, mean over steps",
        "",
        "| modality | metric | D(phi, phi_nn) | paper | D(phi~, phi~_nn) | paper "
        "| D(phi, phi~) | paper |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in results["cases"]:
        p = PAPER_KL[(c["modality"], c["metric"])]
        lines.append(
            f"| {c['modality']} | {c['metric']} | {c['kl_map']:.4g} | {p[0]} | "
            f"{c['kl_coef']:.4g} | {p[1]} | {c['kl_truncation']:.4g} | {p[2]} |"
        )
    lines += [
        "",
        "## Time, median ms (single thread)",
        "",
        "| modality | metric | method | map | paper | coefficients | paper |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in results["cases"]:
        t = c["time_ms"]
        p = PAPER_TIME_S[(c["modality"], c["metric"])]
        for method in ("exact", "network"):
            lines.append(
                f"| {c['modality']} | {c['metric']} | {method} | {t['map_' + method]:.3g} | "
                f"{p[method][0] * 1e3:.3g} | {t['coef_' + method]:.3g} | "
                f"{p[method][1] * 1e3:.3g} |"
            )
    lines += [
        "",
        "Exact coefficient times include making the exact map.",
        "",
        "## Networks averaged over the field's symmetries",
        "",
        "`symmetry=\"d4\"`: each network run on the belief's eight rotations and reflections in",
        "one batch, outputs moved back and averaged (exactly equivariant). \"projected\": the",
        "network map's own coefficients, `basis.coefficients(phi_nn)`, instead of the",
        "coefficient network's. A network trained on canonically oriented beliefs (its card",
        "says so) is exactly equivariant already and runs once under `d4` too: its two rows",
        "differ only by timing noise.",
        "",
        "| modality | metric | symmetry | D(phi, phi_nn) | D(phi~, phi~_nn) | projected "
        "| map ms | coefficients ms |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in results["cases"]:
        rows = [("none", c), ("d4", c["symmetrised"])] if "symmetrised" in c else []
        for name, r in rows:
            lines.append(
                f"| {c['modality']} | {c['metric']} | {name} | {r['kl_map']:.4g} | "
                f"{r['kl_coef']:.4g} | {r['kl_coef_projected']:.4g} | "
                f"{r['time_ms']['map_network']:.3g} | {r['time_ms']['coef_network']:.3g} |"
            )
    lines += [
        "",
        f"## Beliefs concentrated on one cell (peak >= {CONCENTRATED_PEAK})",
        "",
        "Their maps are of the order of the residual mass and shaped by it (the residual",
        "input channel, `models/README.md`). Mean KL on them and on the rest; single pass /",
        "d4.",
        "",
        "| modality | metric | share of beliefs | D(phi, phi_nn) peaked | rest "
        "| D(phi~, phi~_nn) peaked | rest |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in results["cases"]:
        if "by_peak" not in c:
            continue
        one, d4 = c["by_peak"], c.get("symmetrised", {}).get("by_peak", c["by_peak"])

        def pair(key, one=one, d4=d4):
            return " / ".join("-" if r[key] is None else f"{r[key]:.3g}" for r in (one, d4))

        lines.append(
            f"| {c['modality']} | {c['metric']} | {one['fraction_concentrated']:.1%} | "
            f"{pair('kl_map_concentrated')} | {pair('kl_map_rest')} | "
            f"{pair('kl_coef_concentrated')} | {pair('kl_coef_rest')} |"
        )
    lines.append("")
    return "\n".join(lines)


def write_figures(examples: dict, folder: Path, grid, headings=(0, 9, 18, 27)) -> list[Path]:
    """Figures like the paper's 1 (bearing) and 2 (FOV at a few headings)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    titles = ["belief", "true map phi", "from true coef. phi~", "network map phi_nn",
              "from network coef. phi~_nn"]
    written = []
    extent = (0, grid.size_m, 0, grid.size_m)

    def show(ax, img, title):
        ax.imshow(img, origin="lower", extent=extent, cmap="viridis")
        ax.set_title(title, fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])

    for (modality, metric), ex in examples.items():
        if not ex:
            continue
        e = ex[min(len(ex) - 1, len(ex) // 2)]
        if modality == "bearing":
            fig, axes = plt.subplots(1, 5, figsize=(13, 2.9))
            for ax, key, title in zip(axes, ["belief", "phi", "rec", "phi_nn", "rec_nn"], titles,
                                      strict=True):
                show(ax, e[key], title)
        else:
            fig, axes = plt.subplots(len(headings), 5, figsize=(13, 2.7 * len(headings)))
            for r, h in enumerate(headings):
                deg = h * 360 / grid.headings
                show(axes[r, 0], e["belief"], titles[0])
                for c, key in enumerate(["phi", "rec", "phi_nn", "rec_nn"], start=1):
                    show(axes[r, c], e[key][:, :, h], f"{titles[c]}, heading {deg:.0f} deg")
        fig.suptitle(f"{modality} / {metric} (north up, east right)")
        fig.tight_layout()
        path = Path(folder) / f"figure_{modality}_{metric}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)
    return written
