"""Time one full controller step (trajectory + outer loop + tension distribution + inner loop; estimation
excluded) for the planar 4-cable and spatial 8-cable rigs, each with the closed form (eq. 25) and the QP.

    python bench/step.py [--steps N] [--json]

Prints median and p99 in microseconds; with --json the last line is one JSON object.
"""
from __future__ import annotations

import argparse
import gc
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cdpr_rt.config import load_rig  # noqa: E402
from cdpr_rt.control.controller import Controller  # noqa: E402


def _use_numpy_reference(ctrl):
    """The straightforward vectorised laws (what the scalar fast paths replace), for the ratio."""
    geo = ctrl.rig.geometry
    ctrl.outer.step = ctrl.outer.step_reference
    ctrl.inner.step = ctrl.inner.step_reference

    def structure(q, out=None):
        out[:] = -(geo.jacobian_bar(q) @ geo.upsilon(q)).T
        return out
    geo.structure_matrix = structure


def bench_case(rig_file: str, solver: str, steps: int, reference: bool = False) -> dict:
    rig = load_rig(ROOT / "config" / rig_file)
    ctrl = Controller(rig, solver=solver)
    if reference:
        _use_numpy_reference(ctrl)
    T = rig.control["period"]
    rng = np.random.default_rng(0)
    # realistic inputs: poses near the trajectory, tensions near a feasible distribution
    q = np.zeros(rig.dof)
    qdot = np.zeros(rig.dof)
    qddot = np.zeros(rig.dof)
    tau = np.full(rig.n, 40.0)
    omega = np.zeros(rig.n)
    noise_q = rng.normal(0, 2e-3, (1024, rig.dof))
    noise_t = rng.normal(0, 1.0, (1024, rig.n))
    times = np.empty(steps)
    clock = time.perf_counter_ns
    gc.collect()
    gc.disable()
    try:
        for k in range(steps + 2000):
            t = k * T
            ctrl.trajectory.sample(t, q, qdot, qddot)
            q += noise_q[k & 1023]
            tau_m = tau + noise_t[k & 1023]
            t0 = clock()
            ctrl.step(t, q, qdot, tau_m, omega, T)
            t1 = clock()
            if k >= 2000:  # warm-up excluded
                times[k - 2000] = (t1 - t0) * 1e-3
    finally:
        gc.enable()
    return {"median_us": round(float(np.median(times)), 2), "p99_us": round(float(np.percentile(times, 99)), 2),
            "max_us": round(float(times.max()), 1), "feasible": bool(ctrl.tension.feasible)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.steps < 1000:
        ap.error("--steps must be at least 1000")
    cases = {"planar4_cf": ("paper_planar4.toml", "closed_form"), "planar4_qp": ("paper_planar4.toml", "qp"),
             "spatial8_cf": ("spatial8.toml", "closed_form"), "spatial8_qp": ("spatial8.toml", "qp")}
    out = {}
    for name, (rig, solver) in cases.items():
        r = bench_case(rig, solver, args.steps)
        out[name] = {"median_us": r["median_us"], "p99_us": r["p99_us"]}
        print(f"{name:12s} median {r['median_us']:7.1f} us   p99 {r['p99_us']:7.1f} us   max {r['max_us']:8.1f} us"
              f"   ({args.steps} steps)", flush=True)
    ref = bench_case("paper_planar4.toml", "closed_form", args.steps, reference=True)
    print(f"{'planar4_cf, vectorised numpy laws (reference)':12s}: median {ref['median_us']:.1f} us, p99 "
          f"{ref['p99_us']:.1f} us; fast path is {ref['median_us'] / out['planar4_cf']['median_us']:.2f}x faster "
          f"at the median, {ref['p99_us'] / out['planar4_cf']['p99_us']:.2f}x at p99 (same run)")
    print("targets (planar4): closed form p99 <= 50 us, QP p99 <= 150 us")
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
