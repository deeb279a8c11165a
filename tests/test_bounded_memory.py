"""The controller's memory stays flat however long it runs: the figures' record is a fixed-capacity decimating
record, events are a bounded log with a count of the dropped ones, and nothing else grows per cycle.

Everything here is lockstep or pure: no assertion depends on the machine's speed (bench/soak.py measures the RSS
of a real-time run)."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from cdpr_rt.runtime.loop import Runtime
from cdpr_rt.runtime.record import DecimatingRecord
from cdpr_rt.safety.events import EventLog
from cdpr_rt.safety.supervisor import SafetyConfig, State, Supervisor
from sim_bus.rig import simulated_rig
from tests.lockstep_rig import RIG, lockstep_rig, on_cycle

SERIES_KEYS = {"t", "q", "q_des", "e_norm", "tau_meas", "tau_des", "theta_hat", "delta_hat"}


def _lockstep(duration, probe=None, **kw):
    """A lockstep run of the simulated rig (hub and robot: child processes, stopped by PID in every case), its
    own safety limits, the ideal plant; ``probe(rt, t)`` runs in every cycle after the bus drain."""
    with simulated_rig(
        RIG, lockstep_rig(lockstep_safety=False), make_runtime=Runtime, lockstep=True, ideal=True, **kw
    ) as (rt, sim):
        if probe is not None:
            errors = on_cycle(rt, lambda t: probe(rt, t))
        res = rt.run(duration)
    if probe is not None and errors:
        raise errors[0]
    return rt, res


# ---- the record and the event log alone ---------------------------------------------------------------------


def _feed(rec, cycles):
    for k in cycles:
        if rec.due(k):
            i = rec.slot(k)
            rec.arrays["x"][i] = 2.0 * k
            rec.arrays["v"][i] = (k, -k)


def test_the_record_keeps_the_whole_run_at_a_coarser_step_when_it_fills():
    rec = DecimatingRecord({"x": (), "v": (2,)}, capacity=100, every=10)
    _feed(rec, range(1000))  # 100 samples: exactly full, the 10-cycle step kept
    assert rec.n == 100 and rec.every == 10 and rec.decimations == 0
    _feed(rec, range(1000, 100_000))  # 10000 due samples at the first step
    assert rec.n <= rec.capacity
    # 100 samples over 100000 cycles need a step of 1000 at least: the step doubled up to 1280
    assert rec.every == 1280 and rec.decimations == 7
    s = rec.series()
    k = rec.cycle[: rec.n]
    assert k[0] == 0 and k[-1] == 99_840  # the start of the run and its end, both kept
    assert np.all(np.diff(k) == rec.every)  # evenly spaced, in order
    assert np.array_equal(s["x"], 2.0 * k) and np.array_equal(s["v"], np.stack([k, -k], axis=1))
    assert s["x"].shape == (rec.n,) and s["v"].shape == (rec.n, 2)
    # the arrays are the ones allocated at the start: nothing was reallocated
    assert rec.arrays["x"].shape == (100,) and rec.arrays["v"].shape == (100, 2)
    # a run whose first sample is on an odd step (the loop's first running cycle is any multiple of 10): the
    # record holds exactly the due cycles on multiples of its final step
    rec = DecimatingRecord({"x": (), "v": (2,)}, capacity=64, every=10)
    _feed(rec, range(1010, 50_000))
    k = rec.cycle[: rec.n]
    assert np.array_equal(k, [c for c in range(1010, 50_000) if c % rec.every == 0])
    assert np.array_equal(rec.arrays["x"][: rec.n], 2.0 * k) and rec.n <= 64
    assert rec._regular  # every decimation took the strided path


def test_the_record_decimates_by_cycle_number_when_cycles_were_skipped():
    """A real-time overrun skips cycles: the kept samples are those on multiples of the new step, wherever they
    sit in the arrays, and the record still never exceeds its capacity."""
    rec = DecimatingRecord({"x": (), "v": (2,)}, capacity=8, every=1)
    cycles = [0, 1, 2, 4, 5, 6, 7, 9, 10, 11, 12, 13, 14, 15, 17, 18, 20, 21, 22, 23, 24, 26, 28, 29, 30, 31, 32]
    _feed(rec, cycles)
    k = rec.cycle[: rec.n]
    assert rec.n <= 8 and np.all(k % rec.every == 0) and np.all(np.diff(k) > 0)
    assert rec.decimations >= 2
    assert np.array_equal(rec.arrays["x"][: rec.n], 2.0 * k)
    rec.reset()
    assert rec.n == 0 and rec.every == 1 and rec.series()["x"].shape == (0,)
    with pytest.raises(ValueError):
        DecimatingRecord({"x": ()}, capacity=1)


def test_the_event_log_keeps_the_newest_and_counts_the_dropped():
    log = EventLog(4)
    for i in range(10):
        log.append((float(i), "state", f"e{i}"))
    assert len(log) == 4 and log.total == 10 and log.dropped == 6
    assert [e[2] for e in log] == ["e6", "e7", "e8", "e9"]
    assert [e[2] for e in log.since(8)] == ["e8", "e9"]
    assert [e[2] for e in log.since(2)] == ["e6", "e7", "e8", "e9"]  # the older ones are gone
    assert log.since(10) == [] and log[-1][2] == "e9"


def test_the_supervisors_events_are_bounded():
    sup = Supervisor(SafetyConfig(), 1e-3)
    for i in range(3 * Supervisor.EVENTS_MAX):
        sup.transition(State.RUNNING if i % 2 == 0 else State.STOPPING, i * 1e-3, "toggle")
    assert len(sup.events) == Supervisor.EVENTS_MAX
    assert sup.events.total == 3 * Supervisor.EVENTS_MAX
    assert sup.events.dropped == 2 * Supervisor.EVENTS_MAX
    sup.trip("overruns", "test", 1, 1.0)
    assert list(sup.events)[-2][1] == "fault" and sup.state == State.FAULT


# ---- the loop (lockstep) --------------------------------------------------------------------------------------


class _MemoryProbe:
    """Samples the traced memory of this process at fixed cycles of the loop (deterministic in lockstep). Tracing
    covers only the probed window (from START to the last probe): the loop's allocations there are what is
    measured, and the cycles outside it run at full speed."""

    AT = (1500, 2000, 2500, 3000, 3500)  # running from cycle ~1000 (1 s arming ramp); 500 cycles apart
    START = 1400

    def __init__(self):
        self.mem = {}
        self.started = None  # the cycle tracing started at

    def __call__(self, rt, t):
        k = round(rt.now() / rt.T)
        if k >= self.START and self.started is None:
            tracemalloc.start()
            self.started = k
        if k in self.AT and k not in self.mem:
            self.mem[k] = tracemalloc.get_traced_memory()[0]
            if k == self.AT[-1]:
                tracemalloc.stop()


@pytest.fixture(scope="module")
def default_run():
    """One lockstep run of 3 s with the default record and the memory probe: (runtime, result, probe). The two
    tests below read it (lockstep is deterministic: tracing, which slows the probed cycles, changes nothing of
    the run)."""
    probe = _MemoryProbe()
    try:
        rt, res = _lockstep(3.0, probe=probe)
    finally:
        tracemalloc.stop()
    return rt, res, probe


@pytest.mark.slow
def test_a_long_lockstep_run_keeps_its_record_within_capacity_and_its_summary(default_run):
    """The same lockstep run with the default record (no decimation in 3 s) and with a 48-sample one (filled and
    decimated several times): the same summary, and the small record holds exactly the large one's samples
    on the cycles it kept, covering the whole run."""
    rt_big, res_big, _ = default_run
    rt_small, res_small = _lockstep(3.0, record_capacity=48)
    for r in (res_big, res_small):
        assert r["faults"] == [] and r["state"] == "stopped"
    for key in (
        "cycles",
        "tau_min",
        "tau_max",
        "rms_e_10_30",
        "events",
        "events_dropped",
        "run_t0",
        "t_end",
        "faults",
        "state",
        "deadline_miss_ratio",
    ):
        assert res_small[key] == res_big[key], key
    big, small = res_big["record"], res_small["record"]
    assert big["capacity"] == 16384 and big["every_cycles"] == 10 and big["decimations"] == 0
    assert big["samples"] == 300  # 3 s of running, a sample every 10 ms
    assert small["capacity"] == 48 and small["samples"] <= 48 and small["decimations"] >= 3
    assert small["every_cycles"] == 10 * 2 ** small["decimations"]
    sb, ss = rt_big.series, rt_small.series
    assert set(sb) == set(ss) == SERIES_KEYS
    for k in SERIES_KEYS:  # the shapes the figures and npz expect
        assert ss[k].shape[1:] == sb[k].shape[1:] and ss[k].shape[0] == small["samples"]
    kb = rt_big.record.cycle[: rt_big.record.n]
    ks = rt_small.record.cycle[: rt_small.record.n]
    idx = np.searchsorted(kb, ks)
    assert np.array_equal(kb[idx], ks)  # every kept cycle was one of the full record's
    for k in SERIES_KEYS:
        assert np.array_equal(ss[k], sb[k][idx]), k  # bit for bit (lockstep is deterministic)
    # the small record still spans the run: its first and last samples within one step of the run's
    assert ks[0] - kb[0] < small["every_cycles"] and kb[-1] - ks[-1] < small["every_cycles"]
    assert rt_small.record.arrays["t"].shape == (48,)  # allocated once, never grown


@pytest.mark.slow
def test_the_controller_allocates_nothing_per_cycle_in_a_lockstep_run(default_run):
    """tracemalloc over the running loop, probed every N = 500 cycles over 2000 cycles: the memory held grows
    by less than 4 bytes a cycle, both in the median of the four intervals and over the whole window (a record
    kept in growing lists adds ~90 bytes a cycle, 45 kB per 500 cycles; one 3-float array kept every 10th
    cycle, 7.5 kB). Growth per cycle shows in every interval; what the loop holds at the moment of a probe (a
    frame in flight, a cache filled once) moves one interval by a few kB and is not growth."""
    rt, res, probe = default_run
    assert res["faults"] == [] and res["state"] == "stopped"
    mem = probe.mem
    assert probe.started == _MemoryProbe.START and sorted(mem) == list(_MemoryProbe.AT), (probe.started, mem)
    held = [mem[k] for k in _MemoryProbe.AT]
    n = _MemoryProbe.AT[1] - _MemoryProbe.AT[0]
    steps = np.diff(held)
    assert abs(float(np.median(steps))) < 4 * n, held
    assert abs(held[-1] - held[0]) < 4 * (len(held) - 1) * n, held
    assert res["record"]["samples"] == 300
