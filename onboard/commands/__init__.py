"""Subcommands of the ``onboard`` command line (see ``onboard.cli``)."""
