"""Time one full controller step (trajectory + outer loop + tension distribution + inner loop; estimation
excluded) for the planar 4-cable and spatial 8-cable rigs, each with the closed form (eq. 25) and the QP, and
each with the reference laws instead of the kernels (closed form): keys planar4_cf, planar4_qp, spatial8_cf,
spatial8_qp, planar4_ref, spatial8_ref.

    python bench/step.py [--steps N] [--json]

Prints median and p99 in microseconds, then the spatial targets from the p99 of this run, each with whether it is
met: spatial8_ref / spatial8_cf >= 3 (the kernels), spatial8_cf / planar4_cf <= 4 (6 DOF and 8 cables against
3 and 4), spatial8_qp / spatial8_cf <= 1.5 (the QP path against the closed form). With --json the last line is
one JSON object, the ratios under "ratios".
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


def _use_reference_laws(ctrl):
    """Swap every kernel of the step for the reference beside it (outer loop, structure matrix, closed-form
    tension distribution, RISE): the vectorised law of the rig, timed against the kernels."""
    geo = ctrl.rig.geometry
    ctrl.outer.step = ctrl.outer.step_reference
    ctrl.inner.step = ctrl.inner.step_reference
    if ctrl.solver_kind == "closed_form":
        ctrl.solver.solve = ctrl.solver.solve_reference

    def structure(q, out=None):
        out[:] = geo.structure_matrix_reference(q)
        return out

    geo.structure_matrix = structure


def bench_case(rig_file: str, solver: str, steps: int, reference: bool = False) -> dict:
    rig = load_rig(ROOT / "config" / rig_file)
    ctrl = Controller(rig, solver=solver)
    if reference:
        _use_reference_laws(ctrl)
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
    return {
        "median_us": round(float(np.median(times)), 2),
        "p99_us": round(float(np.percentile(times, 99)), 2),
        "max_us": round(float(times.max()), 1),
        "feasible": bool(ctrl.tension.feasible),
    }


def spatial_ratios(out: dict) -> dict:
    """The three spatial targets from the p99 of one run: name -> (ratio, comparison, limit, met)."""
    p99 = {k: v["p99_us"] for k, v in out.items()}
    speedup = p99["spatial8_ref"] / p99["spatial8_cf"]
    vs_planar = p99["spatial8_cf"] / p99["planar4_cf"]
    qp_vs_cf = p99["spatial8_qp"] / p99["spatial8_cf"]
    return {
        "spatial8_ref/spatial8_cf": (speedup, ">=", 3.0, speedup >= 3.0),
        "spatial8_cf/planar4_cf": (vs_planar, "<=", 4.0, vs_planar <= 4.0),
        "spatial8_qp/spatial8_cf": (qp_vs_cf, "<=", 1.5, qp_vs_cf <= 1.5),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.steps < 1000:
        ap.error("--steps must be at least 1000")
    cases = {
        "planar4_cf": ("paper_planar4.toml", "closed_form"),
        "planar4_qp": ("paper_planar4.toml", "qp"),
        "spatial8_cf": ("spatial8.toml", "closed_form"),
        "spatial8_qp": ("spatial8.toml", "qp"),
    }
    out = {}
    for name, (rig, solver) in cases.items():
        r = bench_case(rig, solver, args.steps)
        out[name] = {"median_us": r["median_us"], "p99_us": r["p99_us"]}
        print(
            f"{name:12s} median {r['median_us']:7.1f} us   p99 {r['p99_us']:7.1f} us   max {r['max_us']:8.1f} us"
            f"   ({args.steps} steps)",
            flush=True,
        )
    for name, rig in (("planar4_ref", "paper_planar4.toml"), ("spatial8_ref", "spatial8.toml")):
        r = bench_case(rig, "closed_form", args.steps, reference=True)
        out[name] = {"median_us": r["median_us"], "p99_us": r["p99_us"]}
        kern = out[name.replace("_ref", "_cf")]
        print(
            f"{name:12s} median {r['median_us']:7.1f} us   p99 {r['p99_us']:7.1f} us   max {r['max_us']:8.1f} us"
            f"   (reference laws; the kernels are {r['median_us'] / kern['median_us']:.2f}x faster at the median,"
            f" {r['p99_us'] / kern['p99_us']:.2f}x at p99)",
            flush=True,
        )
    print("targets (planar4): closed form p99 <= 50 us, QP p99 <= 150 us")
    ratios = spatial_ratios(out)
    for name, (value, op, limit, met) in ratios.items():
        print(f"target {name:28s} p99 ratio {value:6.2f}  (want {op} {limit:g})  {'met' if met else 'NOT MET'}")
    out["ratios"] = {name: {"p99_ratio": round(v[0], 3), "met": v[3]} for name, v in ratios.items()}
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
