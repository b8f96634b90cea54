"""``onboard map``: a belief in, an information map (as a distribution) and its coefficients out.

Exit status 2 with a one-line reason for unsupported combinations and malformed inputs.
"""

from __future__ import annotations

import sys
from pathlib import Path

HELP = "compute an information map (and its Fourier coefficients) from a belief"


def add_arguments(p):
    p.add_argument("--belief", help="belief .npy, shape (n, n); default: a built-in example")
    p.add_argument("--modality", choices=["bearing", "fov", "rssi"], required=True)
    p.add_argument("--metric", choices=["mutual", "fisher"], required=True)
    p.add_argument("--out", required=True, help="output .npy for the map (sums to 1)")
    p.add_argument(
        "--coefficients-out",
        help="output .npy for the coefficients: bearing and RSSI real (K+1, K+1) [k1 north, "
        "k2 east]; "
        "FOV complex (2K+1, 2K+1, K) [q+K, l+K, s-1] (docs/commands.md, 'Coefficient layout')",
    )
    p.add_argument("--method", choices=["exact", "network"], default="exact")
    p.add_argument(
        "--symmetry",
        choices=["d4", "none"],
        help="network maps: averaged over the field's 8 symmetries (d4) or one pass (none); "
        "default: the configuration's maps.symmetry (d4)",
    )
    p.add_argument("--config", help="YAML configuration (grid, sensor parameters, orders)")
    p.add_argument("--png", help="also draw the belief and the map to this PNG")


def _fail(msg: str) -> int:
    print(f"onboard map: error: {msg}", file=sys.stderr)
    return 2


def _load_belief(path: str):
    import numpy as np

    p = Path(path)
    if not p.is_file():
        raise ValueError(f"belief file {path!r} does not exist")
    try:
        return np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise ValueError(f"belief file {path!r} is not a readable .npy array ({e})") from None


def run(args) -> int:
    import numpy as np

    from onboard import mappers
    from onboard.belief import validate_belief
    from onboard.config import ConfigError, load_config
    from onboard.examples import example_belief

    if args.modality != "bearing" and args.metric == "fisher":
        return _fail(
            "Fisher information is defined for the bearing sensor only (use --metric mutual)"
        )
    try:
        config = load_config(args.config)
        grid = config.grid_geometry
        raw = _load_belief(args.belief) if args.belief else example_belief(grid)
        belief = validate_belief(raw, grid.n)
        mapper = mappers.mapper_for(config, args.method, args.modality, args.metric,
                                    args.symmetry)
        basis = mapper.basis
        phi = mapper.map(belief)
    except (ConfigError, ValueError, FileNotFoundError) as e:
        return _fail(str(e).splitlines()[0])
    from pathlib import Path

    for out in (args.out, args.coefficients_out, args.png):
        if out:
            Path(out).parent.mkdir(parents=True, exist_ok=True)
    np.save(args.out, phi)
    msg = f"map {args.modality}/{args.metric} ({args.method}) shape {phi.shape} -> {args.out}"
    if args.coefficients_out:
        coef = basis.coefficients(phi) if args.method == "exact" else mapper.coefficients(belief)
        np.save(args.coefficients_out, coef)
        msg += f"; coefficients {coef.shape} {coef.dtype} -> {args.coefficients_out}"
    if args.png:
        from onboard.plots import plot_belief_and_map

        plot_belief_and_map(belief, phi, grid, args.png, title=f"{args.modality} {args.metric}")
        msg += f"; picture -> {args.png}"
    print(msg)
    return 0
