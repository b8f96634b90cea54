"""``onboard train``: generate or load search data and train map / coefficient networks."""

from __future__ import annotations

import argparse

HELP = "train the neural information-map networks (map and/or coefficient) for one case"


def add_arguments(parser) -> None:
    parser.add_argument("--modality", required=True, choices=["bearing", "fov"])
    parser.add_argument("--metric", required=True, choices=["fisher", "mutual"])
    parser.add_argument("--kind", default="both", choices=["map", "coef", "both"])
    parser.add_argument("--seed", type=int, default=0, help="data and initialisation seed")
    parser.add_argument("--dry-run", action="store_true",
                        help="tiny data, two epochs, nothing cached (writes to runs/dry-run)")
    parser.add_argument("--config", default=None, help="YAML configuration (grid, sensor)")
    parser.add_argument("--out", default=None, help="checkpoint folder (default: models/)")
    parser.add_argument("--workers", type=int, default=2, help="processes for data generation")
    parser.add_argument("--epochs", type=int, default=None)
    parser.add_argument("--time-budget-s", type=float, default=None,
                        help="stop training a network after this many seconds")
    parser.add_argument("--lr", type=float, default=None, help="Adam learning rate (2e-3)")
    parser.add_argument("--extra-greedy", type=int, default=None, metavar="N",
                        help="also train on N greedy searches from seed S+1 (generated and "
                        "cached like the rest; validation set unchanged; default 4800 for "
                        "bearing, 1500 for fov, 0 to leave them out)")
    parser.add_argument("--weight-decay", type=float, default=None,
                        help="Adam weight decay (default 0)")
    parser.add_argument("--controllers", default=None,
                        help="comma-separated controllers whose beliefs to train on "
                        "(default: all of the data set's; e.g. greedy for fine-tuning)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default 2)")
    parser.add_argument("--coef-loss", default=None, choices=["l1", "mse", "kl"],
                        help="coefficient loss: l1 (paper), mse, or kl "
                        "(reconstruction KL + 0.1 L1; cosine or SE(2) basis)")
    parser.add_argument("--schedule", default=None, choices=["plateau", "cosine"],
                        help="learning rate: halve on a validation plateau and stop early, or "
                        "anneal along a half cosine of the time budget")
    parser.add_argument("--init-seed", type=int, default=None,
                        help="seed of the initial weights, batch order and augmentation "
                        "(default: --seed); another value on the same data measures the "
                        "run-to-run scatter")
    parser.add_argument("--canonical", action=argparse.BooleanOptionalAction, default=None,
                        help="train on beliefs moved to their canonical orientation (one of "
                        "the field's eight symmetries, by the belief's mean) instead of "
                        "augmenting; inference canonicalises too (default: on for the FOV networks "
                        "and the bearing Fisher coefficient network)")
    parser.add_argument("--residual", action=argparse.BooleanOptionalAction, default=None,
                        help="a third input channel: the belief without its peak, renormalised "
                        "(what decides the map of a belief concentrated on one cell; default: on "
                        "for the bearing networks)")
    parser.add_argument("--residual-linear", action=argparse.BooleanOptionalAction,
                        default=None, help="another input channel: that residual without the "
                        "log, in which the map of a concentrated belief is linear to first "
                        "order (default: on for the bearing networks)")
    parser.add_argument("--precision", default=None,
                        choices=["float32", "bfloat16", "auto"],
                        help="forward pass of the training batches: float32, or autocast to "
                        "bfloat16 (about twice as fast on a CPU with bfloat16 matrix units, "
                        "many times slower on one without; weights, loss and validation stay "
                        "float32), or auto: bfloat16 where the CPU has it natively (the "
                        "default for the FOV coefficient network; else float32)")
    parser.add_argument("--loss-precision", default=None,
                        choices=["float32", "bfloat16", "auto"],
                        help="the KL loss's SE(2) reconstruction of the training batches: "
                        "float32, bfloat16 (the divergence and validation stay float32) or "
                        "auto, as --precision")
    parser.add_argument("--warmup-epochs", type=int, default=None,
                        help="coefficient networks: epochs of the warm-up loss (L1 or MSE) "
                        "before the reconstruction KL (default 2 bearing Fisher, 4 bearing "
                        "MI, 12 FOV)")
    parser.add_argument("--kl-l1-weight", type=float, default=None,
                        help="weight of the L1 term in the kl coefficient loss (default 0.1)")
    parser.add_argument("--ema-decay", type=float, default=None, metavar="D",
                        help="validate and keep a moving average of the weights, updated every "
                        "step with this decay (e.g. 0.999; default 0: the weights themselves)")
    parser.add_argument("--pca-init", action=argparse.BooleanOptionalAction, default=None,
                        help="coefficient networks: start the output layer from the training "
                        "targets' principal directions instead of at random")
    parser.add_argument("--mixtures", type=int, default=None, metavar="N",
                        help="also train on N mixture beliefs: a peak on one cell plus an early "
                        "belief's spread, made from the training searches with their exact "
                        "maps (cached; default 10000 for the bearing Fisher coefficient "
                        "network, else 0)")
    parser.add_argument("--gate", action=argparse.BooleanOptionalAction, default=None,
                        help="coefficient networks: multiply the second hidden layer by 1 + a "
                        "linear function of the first (default: on for the bearing Fisher "
                        "and FOV coefficient networks)")
    parser.add_argument("--init", default=None, metavar="CKPT",
                        help="fine-tune: start from this checkpoint's weights")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args) -> int:
    import logging
    from dataclasses import replace
    from pathlib import Path

    from models.train import EXTRA_GREEDY, default_settings, train_case
    from onboard.config import load_config

    log = logging.getLogger("onboard.train")
    cfg = load_config(args.config)
    grid = cfg.grid_geometry
    sensor = cfg.sensor_for(args.modality)
    if args.metric == "fisher" and args.modality != "bearing":
        log.error("metric 'fisher' is defined only for the bearing sensor")
        return 2
    overrides = {k: v for k, v in (("epochs", args.epochs), ("time_budget_s", args.time_budget_s),
                                   ("coef_loss", args.coef_loss), ("threads", args.threads),
                                   ("lr", args.lr), ("weight_decay", args.weight_decay),
                                   ("schedule", args.schedule), ("init_seed", args.init_seed),
                                   ("canonical", args.canonical), ("residual", args.residual),
                                   ("residual_linear", args.residual_linear),
                                   ("precision", args.precision),
                                   ("loss_precision", args.loss_precision),
                                   ("warmup_epochs", args.warmup_epochs),
                                   ("kl_l1_weight", args.kl_l1_weight),
                                   ("mixtures", args.mixtures),
                                   ("ema_decay", args.ema_decay),
                                   ("pca_init", args.pca_init))
                 if v is not None}
    if args.controllers:
        overrides["controllers"] = tuple(args.controllers.split(","))
    out = Path(args.out) if args.out else (Path("runs/dry-run") if args.dry_run else None)
    kinds = ["map", "coef"] if args.kind == "both" else [args.kind]
    if args.init and len(kinds) > 1:
        log.error("--init fine-tunes one network: give --kind map or --kind coef")
        return 2
    for kind in kinds:
        settings = default_settings(kind, args.modality, args.metric)
        for field, value in overrides.items():
            settings = replace(settings, **{field: value})
        summary = train_case(
            grid, sensor, args.metric, kind, seed=args.seed, dry_run=args.dry_run, out_dir=out,
            workers=args.workers, settings=settings, r2_order=cfg.fourier.r2_order,
            se2_order=cfg.fourier.se2_order, progress=not args.no_progress,
            init_from=args.init,
            extra_greedy=(EXTRA_GREEDY[args.modality] if args.extra_greedy is None
                          else args.extra_greedy),
            net_overrides=({"gate": args.gate} if args.gate is not None and kind == "coef"
                           else None),
        )
        m = summary["metrics"]
        log.info("%s: %s, %.0f s", summary["path"],
                 ", ".join(f"{k} {v:.5g}" for k, v in m.items()), summary["train_time_s"])
    return 0
