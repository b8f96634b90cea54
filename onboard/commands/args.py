"""Command-line helpers shared by ``onboard`` and ``sim-bridge``."""

from __future__ import annotations

import argparse
import re

# A value that argparse would take for an option: "-35.36,149.16", "-12", "-.5".
_NEGATIVE_VALUE = re.compile(r"^-\.?\d")


def _value_options(parser: argparse.ArgumentParser) -> set[str]:
    """Option strings that take exactly one value, in the parser and its sub-commands."""
    out: set[str] = set()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                out |= _value_options(sub)
        elif action.option_strings and action.nargs in (None, 1, "?"):
            out.update(action.option_strings)
    return out


def join_negative_values(parser: argparse.ArgumentParser, argv: list[str]) -> list[str]:
    """``--origin -35.3,149.1`` as ``--origin=-35.3,149.1``.

    argparse reads a token starting with ``-`` as an option unless it is a plain negative
    number, so a southern latitude or a western longitude after its option fails with
    "expected one argument"; joining the two is what argparse itself accepts.
    """
    takes_value = _value_options(parser)
    out: list[str] = []
    for token in argv:
        if out and out[-1] in takes_value and _NEGATIVE_VALUE.match(token):
            out[-1] = f"{out[-1]}={token}"
        else:
            out.append(token)
    return out
