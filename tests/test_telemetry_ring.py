"""Ring: layout, wrap-around, drop-newest when full, pop_batch into a buffer, SPSC under threads.

Every behaviour check runs over both implementations of the :class:`Ring` protocol: the in-process
:class:`LocalRing` and the shared-memory :class:`ShmRing` (both ends in this process)."""

import threading
import time

import numpy as np
import pytest

from cdpr_rt.ipc.ring import LocalRing, Ring, make_sample_dtype
from cdpr_rt.ipc.shm_ring import ShmRing


@pytest.fixture(params=["local", "shm"])
def make_ring(request):
    """``make_ring(dtype, capacity)`` for each implementation; shared-memory blocks are unlinked afterwards."""
    made = []

    def make(dtype, capacity):
        r = LocalRing(dtype, capacity) if request.param == "local" else ShmRing(dtype, capacity)
        made.append(r)
        return r

    try:
        yield make
    finally:
        for r in made:
            if isinstance(r, ShmRing):
                r.unlink()


def test_both_rings_implement_the_protocol(make_ring):
    r = make_ring(make_sample_dtype(1, 1, 0), 4)
    assert isinstance(r, Ring)
    assert r.capacity == 4 and r.dtype == make_sample_dtype(1, 1, 0)
    assert (r.pushed, r.dropped, r.consumed, len(r)) == (0, 0, 0, 0)


def test_dtype_fields_and_shapes():
    dt = make_sample_dtype(3, 4, 6)
    assert dt.names == (
        "t",
        "cycle",
        "state",
        "q",
        "qdot",
        "q_des",
        "e",
        "tau_des",
        "tau_meas",
        "tau_m",
        "omega",
        "theta_hat",
        "delta_hat",
        "cycle_us",
        "wake_late_us",
        "overruns",
        "misses",
        "faults",
    )
    assert dt["q"].shape == (3,) and dt["e"].shape == (3,)
    assert dt["tau_m"].shape == (4,) and dt["omega"].shape == (4,)
    assert dt["theta_hat"].shape == (6,)
    assert dt["t"] == np.dtype("<f8") and dt["cycle"] == np.dtype("<u8") and dt["state"] == np.dtype("u1")
    assert dt["cycle_us"] == np.dtype("<f4") and dt["faults"] == np.dtype("<u4")
    # packed: 8+8+1 + 4*3*8 + 4*4*8 + 6*8 + 8 + 4+4 + 3*4
    assert dt.itemsize == 17 + 96 + 128 + 48 + 8 + 8 + 12


@pytest.mark.parametrize("bad", [(0, 4, 1), (3, 0, 1), (3, 4, -1), (3.0, 4, 1), (True, 4, 1)])
def test_dtype_rejects_bad_sizes(bad):
    with pytest.raises(ValueError):
        make_sample_dtype(*bad)


def test_push_commit_pop_in_order_with_wrap(make_ring):
    r = make_ring(make_sample_dtype(2, 2, 0), 4)
    out = []
    for k in range(10):
        rec = r.push()
        rec["cycle"] = k
        rec["q"][:] = [k, -k]
        assert r.commit()
        if k % 3 == 2:
            out.extend(r.pop_batch()["cycle"].tolist())
    out.extend(r.pop_batch()["cycle"].tolist())
    assert out == list(range(10))
    assert r.dropped == 0 and r.pushed == 10 and len(r) == 0


def test_uncommitted_record_is_invisible(make_ring):
    r = make_ring(make_sample_dtype(1, 1, 0), 4)
    rec = r.push()
    rec["cycle"] = 7
    assert len(r.pop_batch()) == 0
    r.commit()
    assert r.pop_batch()["cycle"].tolist() == [7]
    with pytest.raises(RuntimeError):
        r.commit()


def test_full_ring_drops_newest_and_counts(make_ring):
    r = make_ring(make_sample_dtype(1, 1, 0), 3)
    results = [r.push_from(cycle=k) for k in range(5)]
    assert results == [True, True, True, False, False]
    assert r.dropped == 2 and r.pushed == 5
    assert r.pop_batch()["cycle"].tolist() == [0, 1, 2]
    assert r.push_from(cycle=9)
    assert r.pop_batch()["cycle"].tolist() == [9]


def test_push_from_record_and_kwargs(make_ring):
    dt = make_sample_dtype(3, 4, 2)
    r = make_ring(dt, 8)
    src = np.zeros((), dt)
    src["t"] = 1.25
    src["tau_des"] = [1, 2, 3, 4]
    r.push_from(src)
    r.push_from(src[()], cycle=5, q=np.array([1.0, 2.0, 3.0]))
    b = r.pop_batch()
    assert b["t"].tolist() == [1.25, 1.25]
    assert b["tau_des"][1].tolist() == [1, 2, 3, 4]
    assert b["cycle"].tolist() == [0, 5] and b["q"][1].tolist() == [1, 2, 3]
    with pytest.raises(ValueError):
        r.push_from(nonexistent=1)
    assert len(r) == 0  # the failed push published nothing


def test_pop_batch_max_and_out_buffer(make_ring):
    dt = make_sample_dtype(1, 1, 0)
    r = make_ring(dt, 8)
    for k in range(6):
        r.push_from(cycle=k)
    buf = np.empty(4, dt)
    got = r.pop_batch(out=buf)
    assert got.base is buf or got.base is buf.base
    assert got["cycle"].tolist() == [0, 1, 2, 3]
    assert r.pop_batch(1)["cycle"].tolist() == [4]
    assert r.pop_batch(10)["cycle"].tolist() == [5]


def test_push_returns_preallocated_views(make_ring):
    r = make_ring(make_sample_dtype(1, 1, 0), 4)
    ids = set()
    for _ in range(12):
        ids.add(id(r.push()))
        r.commit()
        r.pop_batch()
    assert len(ids) == 4  # the same 4 slot views are reused, nothing new is created


def test_spsc_threads_every_record_intact_or_counted(make_ring):
    """Producer and consumer threads: every committed record arrives once, in order, with consistent content;
    pushed == received + dropped."""
    dt = make_sample_dtype(3, 4, 8)
    r = make_ring(dt, 64)
    n = 50_000
    received = []
    bad = []
    done = threading.Event()

    def consumer():
        buf = np.empty(32, dt)
        while True:
            fin = done.is_set()
            b = r.pop_batch(out=buf)
            if len(b):
                c = b["cycle"].astype(np.int64)
                # content written by the producer: q = cycle, theta_hat = -cycle, t = cycle*1e-3
                if not (
                    np.all(b["q"] == c[:, None])
                    and np.all(b["theta_hat"] == -c[:, None])
                    and np.all(b["t"] == c * 1e-3)
                ):
                    bad.append(c.tolist())
                received.append(c.copy())
            elif fin:
                return

    th = threading.Thread(target=consumer)
    th.start()
    try:
        for k in range(n):
            rec = r.push()
            rec["cycle"] = k
            rec["t"] = k * 1e-3
            rec["q"][:] = k
            rec["theta_hat"][:] = -k
            r.commit()
            if k % 50 == 0:
                time.sleep(0)  # a real loop sleeps every cycle; let the consumer in now and then
    finally:
        done.set()
        th.join(30)
    got = np.concatenate(received)
    assert not bad
    assert np.all(np.diff(got) > 0)  # in order, no duplicates
    assert len(got) + r.dropped == n == r.pushed
    print(f"spsc: {n} pushed, {len(got)} received, {r.dropped} dropped")
