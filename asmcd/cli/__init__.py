"""The ``asmcd`` command line: one argparse parser, one subcommand per verb.

=====================  ======================================================
``asmcd run``          the service (systemd's ExecStart): :mod:`asmcd.cli.service`
``asmcd check-config`` validate a configuration file
``asmcd demo``         the daemon stack against the in-process simulated rig
``asmcd rig``          the simulated rig as its own process (pty + CAN)
``asmcd status`` ...   clients of the command socket: :mod:`asmcd.cli.client`
``asmcd sim``          scenarios in simulation: :mod:`asmcd.cli.sim`
=====================  ======================================================

Each module registers its subcommands through ``add_*_parser(subparsers)``, which
sets ``handler`` (``args -> exit code``); :func:`main` runs the chosen handler and
turns the project's own errors into one line on stderr: exit code 2 for a
configuration error (unknown scenario, bad file, bad value), 1 for any other
:class:`~asmcd.errors.AsmcdError`. Programming errors keep their traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence

from asmcd.cli.client import add_client_parsers
from asmcd.cli.inspect import add_inspect_parsers
from asmcd.cli.service import add_service_parsers
from asmcd.cli.sim import add_sim_parser
from asmcd.errors import AsmcdError, ConfigError

Handler = Callable[[argparse.Namespace], int]


def build_parser() -> argparse.ArgumentParser:
    """The ``asmcd`` parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="asmcd",
        description="Adaptive sliding-mode position control of a hydraulic cylinder.")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    add_service_parsers(subparsers)
    add_client_parsers(subparsers)
    add_sim_parser(subparsers)
    add_inspect_parsers(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``asmcd`` console script; returns the exit code."""
    args = build_parser().parse_args(argv)
    handler: Handler = args.handler
    try:
        return handler(args)
    except BrokenPipeError:
        # the reader went away (``asmcd inspect ... | head``): not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except ConfigError as err:
        print(f"asmcd {args.command}: error: {err}", file=sys.stderr)
        return 2
    except AsmcdError as err:
        print(f"asmcd {args.command}: {type(err).__name__}: {err}", file=sys.stderr)
        return 1
