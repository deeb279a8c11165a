"""Benchmark of the tension solvers: median and p99 microseconds per solve.

    .venv/bin/python bench/tension.py [--n 20000] [--random] [--max-step 0]

Planar 4-cable (3 x 4, r = 1) and spatial 8-cable (6 x 8, r = 2) robots, geometry as in tests/test_tension.py.
By default the poses follow a smooth trajectory (a circle at 1 kHz with a slow rotation) and the wrench is
gravity plus a sinusoid, which is what the controller sees (and what OSQP's warm start benefits from);
--random draws an independent random pose and interior-tension wrench for every solve (worst case for warm start).
Inputs are precomputed; only ``solver.solve(J, w)`` is timed (time.perf_counter_ns around each call, and
time.thread_time_ns for the CPU time).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from cdpr_rt.control.tension import make_solver  # noqa: E402

T_MIN, T_MAX = 5.0, 200.0

PLANAR_A = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
PLANAR_B = np.array([[0.1, -0.05], [-0.1, -0.05], [-0.1, 0.05], [0.1, 0.05]])
CUBE = np.array([[x, y, z] for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)], dtype=float)
SPATIAL_B = CUBE * np.array([-1.0, 1.0, -1.0]) * np.array([0.2, 0.2, 0.05])


def planar_J(q):
    x, y, phi = q
    c, s = np.cos(phi), np.sin(phi)
    R = np.array([[c, -s], [s, c]])
    J = np.zeros((3, 4))
    for i in range(4):
        b = R @ PLANAR_B[i]
        d = np.array([x, y]) + b - PLANAR_A[i]
        u = d / np.linalg.norm(d)
        J[:2, i] = -u
        J[2, i] = -(b[0] * u[1] - b[1] * u[0])
    return J


def spatial_J(q):
    ph, th, ps = q[3:]
    Rx = np.array([[1, 0, 0], [0, np.cos(ph), -np.sin(ph)], [0, np.sin(ph), np.cos(ph)]])
    Ry = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
    Rz = np.array([[np.cos(ps), -np.sin(ps), 0], [np.sin(ps), np.cos(ps), 0], [0, 0, 1]])
    R = Rz @ Ry @ Rx
    J = np.zeros((6, 8))
    for i in range(8):
        b = R @ SPATIAL_B[i]
        d = q[:3] + b - CUBE[i]
        u = d / np.linalg.norm(d)
        J[:3, i] = -u
        J[3:, i] = -np.cross(b, u)
    return J


def make_inputs(geom: str, count: int, random: bool, seed: int = 0):
    """Up to 2000 distinct (J, w) pairs, cycled."""
    rng = np.random.default_rng(seed)
    m = min(count, 2000)
    out = []
    for k in range(m):
        t = k * 1e-3
        if geom == "planar":
            if random:
                q = np.r_[rng.uniform(-0.3, 0.3, 2), rng.uniform(-0.3, 0.3)]
            else:
                q = np.array([0.2 * np.cos(t), 0.2 * np.sin(t), 0.1 * np.sin(0.5 * t)])
            J = planar_J(q)
            w_grav = np.array([0.0, 5.0 * 9.81, 0.0])
        else:
            if random:
                q = np.r_[rng.uniform(-0.15, 0.15, 3), rng.uniform(-0.15, 0.15, 3)]
            else:
                q = np.array(
                    [
                        0.1 * np.cos(t),
                        0.1 * np.sin(t),
                        0.05 * np.sin(0.7 * t),
                        0.05 * np.sin(0.3 * t),
                        0.05 * np.cos(0.4 * t),
                        0.1 * np.sin(0.2 * t),
                    ]
                )
            J = spatial_J(q)
            w_grav = np.r_[0.0, 0.0, 5.0 * 9.81, 0.0, 0.0, 0.0]
        if random:
            w = J @ rng.uniform(T_MIN + 0.5, T_MAX - 0.5, J.shape[1])
        else:
            w = w_grav + 10.0 * np.sin(2 * np.pi * t) * np.ones(J.shape[0]) / np.sqrt(J.shape[0])
        out.append((np.ascontiguousarray(J), w))
    return out


def bench(kind: str, geom: str, count: int, random: bool, **opts):
    dof, n = (3, 4) if geom == "planar" else (6, 8)
    s = make_solver(kind, dof, n, T_MIN, T_MAX, **opts)
    inputs = make_inputs(geom, count, random)
    m = len(inputs)
    for J, w in inputs[:200]:  # warm up
        s.solve(J, w)
    s.reset()
    times = np.empty(count)
    cpu = np.empty(count)
    ok = 0
    pc = time.perf_counter_ns
    tt = time.thread_time_ns
    for k in range(count):
        J, w = inputs[k % m]
        c0 = tt()
        t0 = pc()
        r = s.solve(J, w)
        t1 = pc()
        c1 = tt()
        times[k] = t1 - t0
        cpu[k] = c1 - c0
        ok += r.feasible
    us = times * 1e-3
    cus = cpu * 1e-3
    return (
        float(np.median(us)),
        float(np.percentile(us, 99)),
        float(us.max()),
        float(np.percentile(cus, 99)),
        ok / count,
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=20000, help="solves per case (>= 20000 for the p99 figure)")
    ap.add_argument("--random", action="store_true", help="independent random pose and wrench per solve")
    ap.add_argument("--max-step", type=float, default=0.0, help="QP per-cycle step limit (N), 0 = off")
    a = ap.parse_args(argv)
    print(
        f"tension solvers, {a.n} solves per case, {'random' if a.random else 'trajectory'} inputs, "
        f"t in [{T_MIN}, {T_MAX}] N"
    )
    print(
        f"{'solver':12s} {'robot':16s} {'median us':>10s} {'p99 us':>8s} {'max us':>8s} {'cpu p99':>8s} "
        f"{'feasible':>9s}"
    )
    for geom, label in (("planar", "planar 3x4 r=1"), ("spatial", "spatial 6x8 r=2")):
        for kind in ("closed_form", "qp"):
            opts = {"max_step": a.max_step} if kind == "qp" and a.max_step > 0 else {}
            med, p99, mx, cpu99, feas = bench(kind, geom, a.n, a.random, **opts)
            print(f"{kind:12s} {label:16s} {med:10.1f} {p99:8.1f} {mx:8.1f} {cpu99:8.1f} {feas:9.1%}")
    print(
        "(wall-clock us per solve; 'cpu p99' = p99 of this thread's CPU time, which excludes preemption by other "
        "processes: a large gap to 'p99 us' means the machine was busy)"
    )


if __name__ == "__main__":
    main()
