"""Small Linux scheduling helpers for the real-time processes (controller loop, sim_bus hub, simulated robot).

Timer slack: Linux lets a normal (SCHED_OTHER) thread's timed sleeps end up to its timer slack late so that
wake-ups can be merged, 50 us by default; SCHED_FIFO threads get none. A 1 kHz loop that sleeps to 50 us before
its deadline and spins the rest then wakes ~50 us late on the median, and a hub that delivers frames at their bus
time delivers each late by as much. ``set_timer_slack(1)`` asks for 1 ns (per thread, inherited by threads and
processes started afterwards). Everything here is best effort: a platform without prctl keeps its defaults.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys

PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30

_libc = None


def _prctl():
    global _libc
    if _libc is None:
        if not sys.platform.startswith("linux"):
            return None
        try:
            _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        except OSError:
            return None
    return _libc.prctl


def set_timer_slack(ns: int = 1) -> bool:
    """Set this thread's timer slack to ``ns`` nanoseconds (>= 1); True if the kernel took it."""
    prctl = _prctl()
    if prctl is None:
        return False
    return prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(max(1, int(ns))), 0, 0, 0) == 0


def timer_slack() -> int | None:
    """This thread's timer slack in ns, or None where it cannot be read."""
    prctl = _prctl()
    if prctl is None:
        return None
    r = prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    return int(r) if r >= 0 else None


def wait_until(deadline: float, spin: float = 50e-6) -> float:
    """Sleep until ``spin`` s before ``deadline`` (time.monotonic), spin the rest; returns the wake-up time.

    The 1 kHz loop's wait, and bench/loop.py's machine floor measures this same wait with nothing else."""
    import time

    now = time.monotonic()
    if now < deadline:
        time.sleep(max(0.0, deadline - now - spin))
        while time.monotonic() < deadline:
            pass
        now = time.monotonic()
    return now
