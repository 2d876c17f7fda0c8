"""The ``tailsitter`` command line: the root parser and its subcommands.

Each subcommand lives in a module with ``register(subparsers)`` (tailsitter/cliutil.py); those
modules import only cheap ones at their top (names, catalogs, argparse), so ``tailsitter --help``
and any usage error answer without loading numba, scipy or matplotlib (benchmarks/bench_cli.py).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from tailsitter.cliutil import Parser, UsageError
from vehicle.airframe import AirframeError

SUBCOMMAND_MODULES = (
    "tailsitter.sim_cli",
    "tailsitter.experiment_cli",
    "tailsitter.launch",
    "tailsitter.missions_cli",
    "tailsitter.regress_cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="tailsitter", description="Tailsitter flying-wing SITL and controllers.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for module in SUBCOMMAND_MODULES:
        importlib.import_module(module).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        return int(args.func(args))
    except (UsageError, AirframeError, KeyError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
        print(f"tailsitter: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
