"""The command line of ``monitor``, ``record``, ``plot``: their arguments; the work is in
:func:`cdpr_rt.telemetry.monitor.monitor_main`, :func:`cdpr_rt.telemetry.recorder.record_main` and
:func:`cdpr_rt.telemetry.recorder.plot_main`."""
from __future__ import annotations

import argparse
import math
from pathlib import Path

from cdpr_rt.errors import ConfigError

from .monitor import monitor_main
from .schema import validate_rig_name
from .zenoh_session import check_endpoints


# The recorder brings MCAP and matplotlib (cdpr_rt.sim.plots), most of a second to import: every command's
# parser is built at start, so record and plot import it when they run (a heavy dependency of two entry points).
def _record_main(args) -> int:
    from .recorder import record_main
    return record_main(args)


def _plot_main(args) -> int:
    from .recorder import plot_main
    return plot_main(args)


def _endpoint(value: str) -> str:
    try:
        return check_endpoints("--connect", [value])[0]
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _positive_int(value: str) -> int:
    try:
        v = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _positive_float(value: str) -> float:
    try:
        v = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {value!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {value!r}")
    return v


def _rig_name(value: str) -> str:
    try:
        return validate_rig_name(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def register(subparsers) -> None:
    p = subparsers.add_parser("monitor", help="live view of a rig's telemetry (or JSON lines)")
    p.add_argument("--connect", required=True, type=_endpoint, metavar="ENDPOINT",
                   help="Zenoh endpoint of the controller, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--rig", type=_rig_name, help="rig name (default: the only rig answering)")
    p.add_argument("--json", action="store_true", help="print state samples as JSON lines instead of a view")
    p.add_argument("--count", type=_positive_int, help="with --json: exit after N samples")
    p.add_argument("--timeout", type=_positive_float, help="give up (exit 1) after S seconds")
    p.add_argument("--refresh", type=_positive_float, default=0.2, help="view refresh period, s (default 0.2)")
    p.set_defaults(func=monitor_main)

    p = subparsers.add_parser("record", help="record a rig's telemetry to an MCAP file")
    p.add_argument("--connect", required=True, type=_endpoint, metavar="ENDPOINT")
    p.add_argument("--rig", type=_rig_name)
    p.add_argument("--out", required=True, type=Path, metavar="FILE.mcap")
    p.add_argument("--duration", type=_positive_float, help="stop after S seconds (default: until SIGINT)")
    p.add_argument("--until-end", action="store_true",
                   help="stop when the controller publishes telemetry_end and every sample has arrived")
    p.add_argument("--wait", type=_positive_float, default=10.0,
                   help="how long to wait for the rig to answer, s (default 10)")
    p.set_defaults(func=_record_main)

    p = subparsers.add_parser("plot", help="figures from an MCAP recording")
    p.add_argument("file", type=Path, metavar="FILE.mcap")
    p.add_argument("--out", required=True, type=Path, metavar="DIR")
    p.set_defaults(func=_plot_main)
