"""Training checkpoints -> the network packages the companion runs (``onboard.inference``).

Each package holds the ONNX graph that ``models.checkpoint.Inference`` runs on ONNX Runtime (its
big layers in int8, as there), with the gather tables that move beliefs and outputs, so that
the companion needs numpy and ONNX Runtime only. Format: ``onboard/inference/network.py``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from models.augment import grid_permutations, score_matrix
from models.checkpoint import INT8_MIN_WEIGHTS, MODELS_DIR, Inference, read_checkpoint
from models.runtime import export, quantized
from onboard.inference.network import NETWORKS_DIR, PACKAGE_FORMAT, file_sha256

KINDS = ("map", "coef")


def _graph_bytes(module: torch.nn.Module, example: torch.Tensor) -> np.ndarray:
    model = quantized(export(module, example), INT8_MIN_WEIGHTS)
    return np.frombuffer(model.SerializeToString(), dtype=np.uint8)


def export_network(checkpoint: str | Path, out: str | Path) -> Path:
    """Write the package for one checkpoint; returns its path."""
    checkpoint, out = Path(checkpoint), Path(out)
    ckpt = read_checkpoint(checkpoint)
    inf = Inference(ckpt, source=str(checkpoint), symmetry="none", runtime="onnx")
    n = inf.n
    one = torch.full((1, n, n), 1.0 / n**2)
    arrays: dict[str, np.ndarray] = {
        "graph_1": _graph_bytes(inf.graph_module, inf._input_np(one[0].numpy())),
        "perm": grid_permutations(n).astype(np.int32),
        "score": score_matrix(n).astype(np.float64),
    }
    if not inf.canonical:
        views = inf.features(one).expand(8, -1, -1, -1).contiguous()
        arrays["graph_8"] = _graph_bytes(inf.graph_module, views)
    tables = inf._move_back_tables()
    arrays["index"] = np.stack([t[0] for t in tables]).astype(np.int32)
    if tables[0][1] is not None:
        arrays["gain"] = np.stack([t[1] for t in tables]).astype(np.float32)
        arrays["offset"] = np.stack([t[2] for t in tables]).astype(np.float32)
    if inf._gather_full:
        arrays["scale"] = np.float64(inf._scale)
    if inf.kind == "map":
        map_shape = list(inf.map(np.full((n, n), 1.0 / n**2)).shape)
    else:
        map_shape = []
    meta = {
        "format": PACKAGE_FORMAT,
        "kind": inf.kind,
        "modality": inf.modality,
        "metric": inf.metric,
        "fourier_order": int(inf.order),
        "grid": ckpt["grid"],
        "sensor": ckpt["sensor"],
        "features": ckpt["features"],
        "canonical": inf.canonical,
        "q_step": int(getattr(inf, "q_step", 1)),
        "output": "map" if inf.kind == "map" else ("se2_full" if inf._gather_full else "vector"),
        "map_shape": map_shape,
        "checkpoint": {"name": checkpoint.name, "sha256": file_sha256(checkpoint)},
    }
    arrays["meta"] = np.array(json.dumps(meta))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(out)
    return out


def export_all(checkpoints: str | Path = MODELS_DIR, out_dir: str | Path = NETWORKS_DIR,
               progress=print) -> list[Path]:
    """A package for every ``<modality>_<metric>_<kind>.pt`` in ``checkpoints``."""
    written = []
    for ckpt in sorted(Path(checkpoints).glob("*_*_*.pt")):
        out = Path(out_dir) / (ckpt.stem + ".npz")
        written.append(export_network(ckpt, out))
        progress(f"{ckpt} -> {out}")
    return written
