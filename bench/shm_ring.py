"""push + commit cost of the in-process Ring vs the shared-memory ShmRing (producer side, one process).

    python bench/shm_ring.py [--n 200000]

Bare push()+commit(), and push + four field writes + commit as the loop does (the consumer drains every 1024
records, inside the timed loop for both). Best of 5 repetitions, ns per record.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from cdpr_rt.ipc.ring import LocalRing, make_sample_dtype  # noqa: E402
from cdpr_rt.ipc.shm_ring import ShmRing  # noqa: E402


def bench(r, n):
    dt = r.dtype
    out = np.empty(4096, dt)
    q, tau = np.ones(3), np.ones(4)
    bare, full = [], []
    for _ in range(5):
        t0 = time.perf_counter_ns()
        for i in range(n):
            r.push()
            r.commit()
            if (i & 1023) == 1023:
                r.pop_batch(4096, out)
        bare.append((time.perf_counter_ns() - t0) / n)
        t0 = time.perf_counter_ns()
        for i in range(n):
            rec = r.push()
            rec["t"] = 1.0
            rec["q"] = q
            rec["tau_des"] = tau
            rec["cycle_us"] = 3.0
            r.commit()
            if (i & 1023) == 1023:
                r.pop_batch(4096, out)
        full.append((time.perf_counter_ns() - t0) / n)
    return min(bare), min(full)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200_000)
    args = ap.parse_args(argv)
    dt = make_sample_dtype(3, 4, 2)
    shm = ShmRing(dt, 8192)
    try:
        for name, r in (("LocalRing", LocalRing(dt, 8192)), ("ShmRing", shm)):
            b, f = bench(r, args.n)
            print(f"{name:8s} push+commit {b:6.0f} ns   push + 4 fields + commit {f:6.0f} ns")
    finally:
        shm.unlink()


if __name__ == "__main__":
    main()
