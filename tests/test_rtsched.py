"""cdpr_rt/system/rtsched.py: the machine-speed precondition of the real-time simulated rig (no timing assertions)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from cdpr_rt.system import rtsched

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_slowdown_limit_default_and_override(monkeypatch):
    monkeypatch.delenv("CDPR_REALTIME_LIMIT", raising=False)
    assert rtsched.slowdown_limit() == rtsched.REALTIME_SLOWDOWN_LIMIT
    monkeypatch.setenv("CDPR_REALTIME_LIMIT", " 3.5 ")
    assert rtsched.slowdown_limit() == 3.5
    for bad in ("abc", "0", "-1", "inf", "nan"):
        monkeypatch.setenv("CDPR_REALTIME_LIMIT", bad)
        with pytest.raises(ValueError, match="CDPR_REALTIME_LIMIT"):
            rtsched.slowdown_limit()


def test_realtime_capable_compares_the_measured_slowdown_with_the_limit(monkeypatch):
    m = rtsched.machine_speed(0.05)
    assert m["fixed_work_median_us"] > 0
    assert m["slowdown"] == pytest.approx(m["fixed_work_median_us"] / rtsched.FIXED_WORK_REFERENCE_US, abs=0.01)
    monkeypatch.setenv("CDPR_REALTIME_LIMIT", "1e9")
    ok, msg = rtsched.realtime_capable(0.05)
    assert ok and "limit 1e+09x" in msg
    monkeypatch.setenv("CDPR_REALTIME_LIMIT", "1e-9")
    ok, msg = rtsched.realtime_capable(0.05)
    assert not ok and "us here (median)" in msg


def test_the_limit_scales_with_the_frames_the_stand_ins_handle(monkeypatch):
    """The reference frame rate is config/sim_planar4.toml's bus plan; the spatial rig's twice as many frames
    halve the limit, a lighter rig keeps it."""
    from cdpr_rt.config import load_rig
    from drivers.budget import compute_budget, frames_per_s

    def frames(name):
        return frames_per_s(compute_budget(load_rig(os.path.join(ROOT, "config", name)).raw))

    assert frames("sim_planar4.toml") == rtsched.REFERENCE_RIG_FRAMES_PER_S
    spatial = frames("sim_spatial8.toml")
    assert spatial == 24280.0
    monkeypatch.delenv("CDPR_REALTIME_LIMIT", raising=False)
    monkeypatch.setattr(rtsched, "machine_speed", lambda d: {"fixed_work_median_us": 90.0, "slowdown": 1.5})
    ok, msg = rtsched.realtime_capable(0.05, frames_per_s=rtsched.REFERENCE_RIG_FRAMES_PER_S)
    assert ok and "limit 2x)" in msg
    ok, msg = rtsched.realtime_capable(0.05, frames_per_s=spatial)
    assert not ok and "limit 1.04x, scaled for the 24280 CAN frames/s" in msg
    ok, _ = rtsched.realtime_capable(0.05, frames_per_s=frames("sim_planar4_odrive.toml"))  # 10040 frames/s
    assert ok
    monkeypatch.setattr(rtsched, "machine_speed", lambda d: {"fixed_work_median_us": 60.0, "slowdown": 1.0})
    assert rtsched.realtime_capable(0.05, frames_per_s=spatial)[0]


def test_run_refuses_a_bad_limit_with_a_message_naming_it():
    env = dict(os.environ, CDPR_REALTIME_LIMIT="fast")
    r = subprocess.run(
        [sys.executable, "-m", "cdpr_rt.cli", "run", "--rig", "config/sim_planar4.toml", "--duration", "1", "--quiet"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "CDPR_REALTIME_LIMIT must be a slowdown factor" in r.stderr, r.stderr


def test_freeze_heap_moves_start_up_objects_out_of_the_collectors_way():
    """After freeze_heap a full collection scans only what was made since: the objects alive before are in the
    permanent generation (and garbage made before was collected first)."""
    import gc
    import weakref

    from cdpr_rt.system.rtsched import freeze_heap

    class Node:
        pass

    a, b = Node(), Node()
    a.other, b.other = b, a  # a reference cycle: only the collector frees it
    dead = weakref.ref(a)
    del a, b
    kept = Node()
    try:
        dt = freeze_heap()
        assert dt >= 0.0
        assert dead() is None  # the cycle was collected first, not frozen
        assert gc.get_freeze_count() > 1000  # this process' modules, pytest's objects, numpy ...
        assert not any(o is kept for o in gc.get_objects())  # alive before: frozen, no longer scanned
        new = Node()
        assert any(o is new for o in gc.get_objects())  # made after: scanned as usual
    finally:
        gc.unfreeze()


def test_freeze_heap_only_in_the_main_thread_of_a_process():
    """A hub or robot started in a thread of someone else's process (tests) leaves that process' heap alone."""
    import gc
    import threading

    from cdpr_rt.system.rtsched import freeze_heap_if_main

    box = {}
    n0 = gc.get_freeze_count()  # (an earlier test's real-time runtime may have frozen some)
    th = threading.Thread(target=lambda: box.update(r=freeze_heap_if_main(), n=gc.get_freeze_count()))
    th.start()
    th.join(30)
    assert box == {"r": None, "n": n0}
    try:
        assert freeze_heap_if_main(collect=False) >= 0.0 and gc.get_freeze_count() > n0
    finally:
        gc.unfreeze()
