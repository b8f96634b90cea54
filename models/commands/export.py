"""``onboard export-networks``: the companion's network packages from the training checkpoints."""

from __future__ import annotations

HELP = "write the ONNX network packages the service runs (onboard/networks/) from checkpoints"


def add_arguments(parser) -> None:
    parser.add_argument("--checkpoints", default=None, metavar="DIR",
                        help="folder of <modality>_<metric>_<kind>.pt (default: models/)")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="where the .npz packages go (default: onboard/networks/)")


def run(args) -> int:
    from models.checkpoint import MODELS_DIR
    from models.export import export_all
    from onboard.inference.network import NETWORKS_DIR

    written = export_all(args.checkpoints or MODELS_DIR, args.out or NETWORKS_DIR)
    print(f"{len(written)} network packages written")
    return 0 if written else 1
