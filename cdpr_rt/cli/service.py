"""`cdpr-rt service`: the controller as a systemd ``Type=notify`` daemon (cdpr_rt.runtime.systemd).

Exit codes: 0 graceful stop; 1 runtime error / stop timeout; 2 bad configuration (rig file, factory);
3 supervisor fault (the unit sets RestartPreventExitStatus=3 so a fault is not retried blindly).
"""

from __future__ import annotations

import functools
import logging
import signal
import sys
import threading

from cdpr_rt.config import ConfigError, read_rig_dict
from cdpr_rt.runtime.systemd import (
    EXIT_CONFIG,
    Notifier,
    install_signal_handlers,
    load_factory,
    log,
    run_service,
    setup_logging,
)
from cdpr_rt.runtime.unit_dropin import unit_dropin


def cmd_service(args) -> int:
    if args.print_unit_dropin:
        return print_unit_dropin(args.rig)
    flt = setup_logging(logging.DEBUG if args.verbose else logging.INFO)
    try:
        factory = load_factory(args.runtime)
    except (ImportError, AttributeError, ValueError) as exc:
        log.error("cannot load runtime factory %s: %s", args.runtime, exc)
        return EXIT_CONFIG
    if args.lockstep:
        # the loop paced by a simulated robot (python -m sim_bus.sim_robot --mode lockstep) instead of the wall clock:
        # for tests of the service itself on a simulated rig; the factory must take lockstep=True
        factory = functools.partial(factory, lockstep=True)
    stop = threading.Event()
    old = install_signal_handlers(stop)
    notifier = Notifier()
    try:
        return run_service(args.rig, factory, notifier=notifier, stop_event=stop, stop_timeout=args.stop_timeout)
    finally:
        flt.flush()
        notifier.close()
        for sig, h in old.items():
            signal.signal(sig, h)


def print_unit_dropin(rig_path) -> int:
    """`cdpr-rt service --print-unit-dropin --rig FILE`: the drop-in (cdpr_rt.runtime.unit_dropin) on stdout."""
    try:
        text = unit_dropin(read_rig_dict(rig_path), str(rig_path))
    except (ConfigError, OSError) as exc:
        print(f"cdpr-rt service: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    sys.stdout.write(text)
    return 0
