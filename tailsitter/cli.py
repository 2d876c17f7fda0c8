"""The ``tailsitter`` command line: the root parser and its subcommands.

Each subcommand lives in a module with ``register(subparsers)`` (tailsitter/cliutil.py); those
modules import only cheap ones at their top (names, catalogs, argparse), so ``tailsitter --help``
and any usage error answer without loading numba, scipy or matplotlib (benchmarks/bench_cli.py).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from tailsitter_sitl.cliutil import Parser, UsageError
from tailsitter_sitl.vehicle.airframe import AirframeError

SUBCOMMAND_MODULES = (
    "tailsitter_sitl.sim_cli",
    "tailsitter_sitl.experiment_cli",
    "tailsitter_sitl.launch",
    "tailsitter_sitl.missions_cli",
    "tailsitter_sitl.regress_cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="tailsitter", description="Tailsitter flying-wing SITL and controllers.")
    talk = parser.add_mutually_exclusive_group()
    talk.add_argument("-v", "--verbose", action="store_true", help="log lines of debug detail too")
    talk.add_argument("-q", "--quiet", action="store_true", help="log warnings and errors only")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for module in SUBCOMMAND_MODULES:
        importlib.import_module(module).register(sub)
    return parser


def setup_logging(verbose: bool = False, quiet: bool = False) -> None:
    """Log lines on stderr as ``tailsitter PROCESS: message`` (the loggers are named so); stdout
    carries only a command's results (its table, or its one --json object)."""
    level = logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO
    logging.basicConfig(level=level, format="%(name)s: %(message)s", stream=sys.stderr, force=True)


def main(argv: list[str] | None = None, parser: argparse.ArgumentParser | None = None) -> int:
    """Run the command ``argv``; ``parser``: one ``build_parser`` made before (the fork server's)."""
    parser = parser or build_parser()
    try:
        args = parser.parse_args(argv)
        setup_logging(args.verbose, args.quiet)
        return int(args.func(args))
    except (UsageError, AirframeError, KeyError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
        print(f"tailsitter: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
