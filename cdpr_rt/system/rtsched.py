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
import gc
import os
import sys
import threading
import time

import numpy as np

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


def freeze_heap_if_main(collect: bool = True) -> float | None:
    """freeze_heap where the caller runs its process's main thread (a hub or robot process of its own); in a
    thread (tests, an in-process hub) the process is someone else's: its collection would stall their threads."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return freeze_heap(collect)


def freeze_heap(collect: bool = True) -> float:
    """Move every object alive now (modules, numpy, scipy, the configuration, the buses) to the garbage
    collector's permanent generation, after collecting what is already garbage (``collect``). A full collection
    during a run then scans only the objects the run made, not the whole set-up. (Full collections are rare,
    CPython runs one only when the survivors since the last reach a quarter of the long-lived objects, but over
    the whole heap one stalls a 1 kHz loop or the stand-ins for several periods.) Returns the seconds it took.
    Called once set-up is done, before the timed loop, in each process."""
    t = time.perf_counter()
    if collect:
        gc.collect()
    gc.freeze()
    return time.perf_counter() - t


def wait_until(deadline: float, spin: float = 50e-6) -> float:
    """Sleep until ``spin`` s before ``deadline`` (time.monotonic), spin the rest; returns the wake-up time.

    The 1 kHz loop's wait, and bench/loop.py's machine floor measures this same wait with nothing else."""
    now = time.monotonic()
    if now < deadline:
        time.sleep(max(0.0, deadline - now - spin))
        while time.monotonic() < deadline:
            pass
        now = time.monotonic()
    return now


# ---- machine speed ----------------------------------------------------------------------------------------------
#: median of fixed_work() in a tight loop, in us, on the machines the real-time simulated rig is tuned for
#: (2 cores: the hub, the robot and the controller together use most of both at 1 kHz). This is a calibration
#: constant, not a measurement of this machine: this machine's figure is :func:`machine_speed`, which
#: ``bench/loop.py`` prints with the loop's machine floor.
FIXED_WORK_REFERENCE_US = 60.0
#: a machine slower than this factor times the reference cannot run the real-time simulated rig: the stand-ins
#: then need more than their core, and a real-time run ends in a sensor timeout, a slack cable or a tracking
#: fault within seconds (docs/realtime.md, "A slow machine").
REALTIME_SLOWDOWN_LIMIT = 2.0
#: the CAN frames per second on the buses of config/sim_planar4.toml (drivers.budget.compute_budget), the rig the
#: limit above was found on. The stand-ins (hub and simulated robot, Python, one core) handle every frame, so a rig
#: with more frames gets a proportionally lower limit: config/sim_spatial8.toml (24280 frames/s) 1.04x. It faulted
#: within 9 s in real time at 1.88x, its stand-in core at 90-100 % (docs/realtime.md).
REFERENCE_RIG_FRAMES_PER_S = 12640.0


def fixed_work(iters: int = 100, _a=None) -> float:
    """The fixed, allocation-free workload of bench/loop.py's machine floor: ``iters`` small numpy dot products,
    the kind of call the control loop is made of."""
    a = np.ones(4) if _a is None else _a
    x = 0.0
    for _ in range(iters):
        x += float(a @ a)
    return x


def machine_speed(duration: float = 0.3) -> dict:
    """Median time of fixed_work() (us) over ``duration`` s on this thread, and its ratio to the reference:
    ``{"fixed_work_median_us", "slowdown"}``. Takes about ``duration`` s; no I/O."""
    a = np.ones(4)
    ts = []
    end = time.perf_counter() + duration
    while time.perf_counter() < end or len(ts) < 20:
        c0 = time.perf_counter()
        fixed_work(100, a)
        ts.append(time.perf_counter() - c0)
    med = float(np.median(ts)) * 1e6
    return {"fixed_work_median_us": round(med, 1), "slowdown": round(med / FIXED_WORK_REFERENCE_US, 2)}


def slowdown_limit() -> float:
    """REALTIME_SLOWDOWN_LIMIT, or $CDPR_REALTIME_LIMIT where set (a number > 0; to try the real-time rig and
    its tests on a slower machine on purpose). ValueError naming the variable for anything else."""
    raw = os.environ.get("CDPR_REALTIME_LIMIT", "").strip()
    if not raw:
        return REALTIME_SLOWDOWN_LIMIT
    try:
        v = float(raw)
    except ValueError:
        v = float("nan")
    if not v > 0 or v == float("inf"):
        raise ValueError(f"CDPR_REALTIME_LIMIT must be a slowdown factor > 0 (e.g. 3), got {raw!r}")
    return v


def realtime_capable(duration: float = 0.3, frames_per_s: float | None = None) -> tuple[bool, str]:
    """(ok, message): can this machine run the real-time simulated rig (hub + simulated robot + controller)?
    ``frames_per_s``: the rig's CAN frames per second; above REFERENCE_RIG_FRAMES_PER_S the limit is scaled down
    by their ratio (never up: a lighter rig keeps the limit it was not measured below)."""
    limit = slowdown_limit()
    scaled = ""
    if frames_per_s is not None and frames_per_s > REFERENCE_RIG_FRAMES_PER_S:
        limit *= REFERENCE_RIG_FRAMES_PER_S / frames_per_s
        scaled = (
            f", scaled for the {frames_per_s:.0f} CAN frames/s the stand-ins handle for this rig against "
            f"{REFERENCE_RIG_FRAMES_PER_S:.0f}"
        )
    m = machine_speed(duration)
    msg = (
        f"a fixed workload takes {m['fixed_work_median_us']:.0f} us here (median), {m['slowdown']:.1f}x the "
        f"{FIXED_WORK_REFERENCE_US:.0f} us of the machines the real-time simulated rig was tuned on (limit "
        f"{limit:.3g}x{scaled})"
    )
    return m["slowdown"] <= limit, msg
