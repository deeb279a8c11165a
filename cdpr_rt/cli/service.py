"""`cdpr-rt service`: the controller as a systemd ``Type=notify`` daemon (cdpr_rt.runtime.systemd).

Exit codes: 0 graceful stop; 1 runtime error / stop timeout; 2 bad configuration (rig file, factory);
3 supervisor fault (the unit sets RestartPreventExitStatus=3 so a fault is not retried blindly).
"""

from __future__ import annotations

import functools
import logging
import signal
import threading

from cdpr_rt.runtime.systemd import (
    EXIT_CONFIG,
    Notifier,
    install_signal_handlers,
    load_factory,
    log,
    run_service,
    setup_logging,
)


def cmd_service(args) -> int:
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
