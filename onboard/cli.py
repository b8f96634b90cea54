"""``onboard`` command line: one module per subcommand.

Each module in ``COMMANDS`` defines ``HELP`` (one line), ``add_arguments(parser)`` and
``run(args) -> int``; modules keep heavy imports inside ``run`` so that ``--help`` is fast.
Commands that train or evaluate networks live in ``models`` and are imported only when run:
the service's own code never imports training code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from onboard.commands.args import join_negative_values

COMMANDS = {
    "map": "onboard.commands.map_cmd",
    "bench": "onboard.commands.bench",
    "train": "models.commands.train",
    "evaluate": "models.commands.evaluate",
    "evaluate-search": "onboard.commands.evaluate_search",
    "run": "onboard.commands.run",
    "demo": "onboard.commands.demo",
    "replay": "onboard.commands.replay",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="onboard",
        description="Onboard radio-emitter localisation: belief, information maps, planning.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(join_negative_values(parser, argv))
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
