"""The hub's command line: ``python -m sim_bus.hub --socket PATH [--bus NAME:BITRATE[:DATA_BITRATE] ...]``."""

from __future__ import annotations

import argparse
import signal
import sys

from cdpr_rt.system.lifeline import die_with_parent

from .server import Hub


def main(argv=None) -> int:
    die_with_parent()  # started with lifeline.child_env(): end with the process that started us
    p = argparse.ArgumentParser(prog="python -m sim_bus.hub", description="sim_bus virtual CAN hub")
    p.add_argument("--socket", required=True, help="Unix socket path")
    p.add_argument(
        "--bus",
        action="append",
        default=[],
        metavar="NAME:BITRATE[:DATA_BITRATE]",
        help="declare a channel (repeatable); a data bitrate makes it a CAN FD bus",
    )
    p.add_argument("--mode", choices=("realtime", "instant"), default="realtime")
    p.add_argument("--stuffing", choices=("exact", "worst", "none"), default="exact")
    p.add_argument("--default-bitrate", type=int, default=500_000)
    p.add_argument("--no-auto-create", action="store_true", help="refuse clients of undeclared channels")
    p.add_argument("--tx-queue-len", type=int, default=1024)
    p.add_argument("--window", type=float, default=1.0, help="bus-load window in seconds")
    a = p.parse_args(argv)
    try:
        hub = Hub(
            a.socket,
            a.bus,
            mode=a.mode,
            stuffing=a.stuffing,
            default_bitrate=a.default_bitrate,
            auto_create=not a.no_auto_create,
            tx_queue_len=a.tx_queue_len,
            window=a.window,
        )
        hub.bind()
    except (ValueError, RuntimeError, OSError) as exc:  # one line, exit 2 (a parent relays it)
        print(f"sim_bus hub: {exc}", file=sys.stderr)
        return 2

    def _term(signum, frame):
        hub.stop()

    signal.signal(signal.SIGTERM, _term)
    signal.signal(signal.SIGINT, _term)
    hub.serve_forever()
