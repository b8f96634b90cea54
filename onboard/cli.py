"""``onboard`` command line: one module per subcommand.

Each module defines ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``;
modules keep heavy imports inside ``run`` so that ``--help`` is fast. The service's own commands
are listed here; other packages add theirs through the ``onboard.commands`` entry-point group
(the training package's ``train``, ``evaluate`` and ``export-networks``), so the service never
imports them. A command whose package is not installed is left out, with a note in ``--help``.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from importlib.metadata import entry_points

from onboard.commands.args import join_negative_values

COMMANDS = {
    "map": "onboard.commands.map_cmd",
    "bench": "onboard.commands.bench",
    "evaluate-search": "onboard.commands.evaluate_search",
    "run": "onboard.commands.run",
    "demo": "onboard.commands.demo",
    "replay": "onboard.commands.replay",
}


def _plugins() -> dict[str, str]:
    return {ep.name: ep.value for ep in entry_points(group="onboard.commands")}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="onboard",
        description="Onboard radio-emitter localisation: belief, information maps, planning.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    missing = []
    for name, module_name in {**COMMANDS, **_plugins()}.items():
        try:
            module = importlib.import_module(module_name)
        except ImportError as e:  # e.g. training commands without the [train] extra
            missing.append(f"{name} ({e.name or e})")
            continue
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    if missing:
        parser.epilog = "not installed: " + ", ".join(missing)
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
    except ModuleNotFoundError as e:
        if e.name not in ("torch", "onnx"):
            raise
        print(f"onboard {args.command}: needs {e.name}, which the companion install leaves out: "
              "install the training extra (pip install -c constraints.txt -e '.[train]')",
              file=sys.stderr)  # fmt: skip
        return 2


if __name__ == "__main__":
    sys.exit(main())
