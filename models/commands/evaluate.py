"""``onboard evaluate``: the paper's Tables I and II (and figures) on fresh searches."""

from __future__ import annotations

HELP = "evaluate the shipped networks against exact maps on fresh searches (paper Tables I, II)"


def add_arguments(parser) -> None:
    parser.add_argument("--simulations", type=int, default=100)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0,
                        help="evaluation seed (its stream is disjoint from every training seed)")
    parser.add_argument("--controller", default="greedy", choices=["greedy", "lawnmower", "random"])
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--report", default=None, metavar="DIR",
                        help="write report.md and PNG figures to DIR")
    parser.add_argument("--config", default=None, help="YAML configuration (grid, sensor)")
    parser.add_argument("--models", default=None, metavar="DIR",
                        help="folder of network packages (.npz, as `onboard train --out` writes "
                        "them; default: the shipped onboard/networks/)")
    parser.add_argument("--workers", type=int, default=2, help="processes for the searches")
    parser.add_argument("--no-progress", action="store_true")


def run(args) -> int:
    import json
    import logging
    from pathlib import Path

    from models.evaluate import evaluate, markdown_report, write_figures
    from onboard.bench import machine_description
    from onboard.config import ConfigError, load_config

    log = logging.getLogger("onboard.evaluate")
    if args.simulations < 1 or args.steps < 1:
        log.error("--simulations and --steps must be at least 1, got %d and %d",
                  args.simulations, args.steps)
        return 2
    try:
        config = load_config(args.config)
        results, examples = evaluate(
            config, simulations=args.simulations, steps=args.steps, seed=args.seed,
            controller=args.controller, models_dir=args.models, workers=args.workers,
            progress=not args.no_progress and not args.json,
            keep_examples=args.steps if args.report else 0,
        )
    except (ConfigError, ValueError, FileNotFoundError) as e:
        log.error("%s", e)
        return 2
    if args.json:
        print(json.dumps(results, indent=1))
    else:
        for c in results["cases"]:
            t = c["time_ms"]
            print(f"{c['modality']:7s} {c['metric']:6s} kl_map {c['kl_map']:.4g}  "
                  f"kl_coef {c['kl_coef']:.4g}  kl_truncation {c['kl_truncation']:.4g}  "
                  f"ms: map exact {t['map_exact']:.3g} net {t['map_network']:.3g}, "
                  f"coef exact {t['coef_exact']:.3g} net {t['coef_network']:.3g}")
    if args.report:
        folder = Path(args.report)
        folder.mkdir(parents=True, exist_ok=True)
        text = markdown_report(results, simulations=args.simulations, steps=args.steps,
                               seed=args.seed, controller=args.controller,
                               machine=machine_description())
        (folder / "report.md").write_text(text)
        (folder / "results.json").write_text(json.dumps(results, indent=1))
        for p in write_figures(examples, folder, config.grid_geometry):
            log.info("wrote %s", p)
        log.info("wrote %s", folder / "report.md")
    return 0
