"""Network inference on the companion computer: ONNX Runtime and numpy, no torch.

The shipped networks live in ``onboard/networks/`` as network packages (``.npz``): the ONNX
graph, the tables that move a belief to the orientation the network expects and its output
back, and what the network was trained for. ``onboard export-networks`` writes them from the
training checkpoints (``models/*.pt``). Format: ``docs/networks.md``.
"""

from onboard.inference.network import (
    NETWORKS_DIR,
    GraphNetwork,
    NetworkMismatch,
    NonFiniteOutput,
    network_path,
)

__all__ = ["NETWORKS_DIR", "GraphNetwork", "NetworkMismatch", "NonFiniteOutput", "network_path"]
