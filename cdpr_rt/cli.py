"""Command-line entry point (filled in as subcommands land)."""
import sys


def main(argv=None):
    print("cdpr-rt: no subcommands yet", file=sys.stderr)
    return 2
