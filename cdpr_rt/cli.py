"""cdpr-rt command line.

Each subcommand lives in its own module exposing ``register(subparsers)``; the module is imported only when
the command line is parsed, so ``cdpr-rt --help`` stays fast. A subcommand's handler returns an exit code.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# module path -> it registers one or more subcommands
SUBCOMMAND_MODULES = [
    "cdpr_rt.sim.cli",          # simulate
    "cdpr_rt.runtime.cli",      # run, sim-robot
    "cdpr_rt.telemetry.cli",    # monitor, record, plot
    "cdpr_rt.service",          # service (systemd daemon)
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cdpr-rt", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:  # a subcommand module not written yet
            if exc.name and name.startswith(exc.name):
                continue
            raise
        mod.register(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("cdpr-rt: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
