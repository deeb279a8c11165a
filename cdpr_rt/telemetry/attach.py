"""What the ``monitor`` and ``record`` commands share: a receiver attached to one rig, stop on a signal.

Each command's entry function takes the argparse Namespace and returns an exit code; an error for the user is
one line on stderr (:func:`user_error`, exit code 2).
"""

from __future__ import annotations

import signal
import sys
import threading

from cdpr_rt.errors import TelemetryError

from .receiver import Receiver


def user_error(msg: str) -> int:
    """Print ``msg`` as the command's error line; returns the exit code 2."""
    print(f"cdpr-rt: {msg}", file=sys.stderr)
    return 2


def install_stop(stop: threading.Event) -> dict:
    """SIGINT and SIGTERM set ``stop`` (main thread only); returns the old handlers for :func:`restore`."""

    def handler(signum, frame):
        stop.set()

    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            old[sig] = signal.signal(sig, handler)
        except ValueError:  # not the main thread
            pass
    return old


def restore(old: dict) -> None:
    for sig, h in old.items():
        signal.signal(sig, h)


def open_receiver(args, wait: float) -> Receiver:
    """A :class:`Receiver` on ``args.connect`` subscribed to ``args.rig`` (or the only rig answering within
    ``wait`` s); exits the command (SystemExit) with its error line when there is none."""
    try:
        rx = Receiver([args.connect], args.rig)
    except Exception as exc:  # noqa: BLE001 - zenoh.ZError and friends
        raise SystemExit(user_error(f"cannot open a Zenoh session to {args.connect}: {exc}")) from None
    try:
        rx.resolve_rig(wait=wait)
        rx.subscribe()
    except TelemetryError as exc:
        rx.close()
        print(f"cdpr-rt: {exc}", file=sys.stderr)
        raise SystemExit(1) from None
    # subscribe() declared the subscribers, then asked for the schema over the same link: the rig has seen the
    # subscriptions by now (tests wait for this line before the run starts, so no sample is missed)
    print(
        f"cdpr-rt: subscribed to cdpr/{rx.rig}/{{state,stats,events,schema}} via {args.connect}"
        f"{'' if rx.decoder.schema is not None else ' (no schema yet)'}",
        file=sys.stderr,
        flush=True,
    )
    return rx
