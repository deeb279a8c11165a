"""Time one full controller step (trajectory + outer loop + tension distribution + inner loop; estimation
excluded) for the planar 4-cable and spatial 8-cable rigs, each with the closed form (eq. 25) and the QP, and
each with the reference laws instead of the kernels (closed form): keys planar4_cf, planar4_qp, spatial8_cf,
spatial8_qp, planar4_ref, spatial8_ref. The six cases take turns in chunks of 200 timed steps (after a warm-up
of each; every turn starts with 3 untimed steps that bring the case's data back into the caches), so a drift of
the machine's speed during the run reaches all of them alike.

    python bench/step.py [--steps N] [--lead K] [--json]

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


class Case:
    """One timed case: a controller on its rig, fed poses near the trajectory and tensions near a feasible
    distribution; :meth:`run` times ``k`` more steps."""

    def __init__(self, rig_file: str, solver: str, reference: bool = False):
        rig = load_rig(ROOT / "config" / rig_file)
        self.ctrl = Controller(rig, solver=solver)
        if reference:
            _use_reference_laws(self.ctrl)
        self.T = rig.control["period"]
        rng = np.random.default_rng(0)
        self.q = np.zeros(rig.dof)
        self.qdot = np.zeros(rig.dof)
        self.qddot = np.zeros(rig.dof)
        self.tau = np.full(rig.n, 40.0)
        self.omega = np.zeros(rig.n)
        self.noise_q = rng.normal(0, 2e-3, (1024, rig.dof))
        self.noise_t = rng.normal(0, 1.0, (1024, rig.n))
        self.k = 0
        self.times: list[float] = []

    def run(self, steps: int, record: bool = True) -> None:
        ctrl, q, T = self.ctrl, self.q, self.T
        clock = time.perf_counter_ns
        times = self.times
        for k in range(self.k, self.k + steps):
            t = k * T
            ctrl.trajectory.sample(t, q, self.qdot, self.qddot)
            q += self.noise_q[k & 1023]
            tau_m = self.tau + self.noise_t[k & 1023]
            t0 = clock()
            ctrl.step(t, q, self.qdot, tau_m, self.omega, T)
            t1 = clock()
            if record:
                times.append((t1 - t0) * 1e-3)
        self.k += steps

    def figures(self) -> dict:
        a = np.array(self.times)
        return {
            "median_us": round(float(np.median(a)), 2),
            "p99_us": round(float(np.percentile(a, 99)), 2),
            "max_us": round(float(a.max()), 1),
            "feasible": bool(self.ctrl.tension.feasible),
        }


def bench_cases(cases: dict, steps: int, chunk: int = 200, lead: int = 3) -> dict:
    """Time every case side by side: after a warm-up of each, the cases take turns in chunks of ``chunk``
    steps until each has ``steps``, so a drift of the machine's speed within the run reaches all of them alike
    and the ratios between cases stay fair. Each turn starts with ``lead`` untimed steps: the first steps after
    a switch find the other cases' data in the caches (the first takes about twice the median), a cost of the
    interleaving that a case running alone does not pay. Returns name -> figures."""
    built = {name: Case(*spec) for name, spec in cases.items()}
    for c in built.values():
        c.run(2000, record=False)  # warm-up excluded
    gc.collect()
    gc.disable()
    try:
        done = 0
        while done < steps:
            k = min(chunk, steps - done)
            for c in built.values():
                c.run(lead, record=False)
                c.run(k)
            done += k
    finally:
        gc.enable()
    return {name: c.figures() for name, c in built.items()}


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
    ap.add_argument("--lead", type=int, default=3, help="untimed steps at the start of every turn (default 3)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.lead < 0:
        ap.error("--lead must be >= 0")
    if args.steps < 1000:
        ap.error("--steps must be at least 1000")
    cases = {
        "planar4_cf": ("paper_planar4.toml", "closed_form"),
        "planar4_qp": ("paper_planar4.toml", "qp"),
        "spatial8_cf": ("spatial8.toml", "closed_form"),
        "spatial8_qp": ("spatial8.toml", "qp"),
        "planar4_ref": ("paper_planar4.toml", "closed_form", True),
        "spatial8_ref": ("spatial8.toml", "closed_form", True),
    }
    figs = bench_cases(cases, args.steps, lead=args.lead)
    out = {}
    for name, r in figs.items():
        out[name] = {"median_us": r["median_us"], "p99_us": r["p99_us"]}
        line = (
            f"{name:12s} median {r['median_us']:7.1f} us   p99 {r['p99_us']:7.1f} us   max {r['max_us']:8.1f} us"
            f"   ({args.steps} steps)"
        )
        if name.endswith("_ref"):
            kern = figs[name.replace("_ref", "_cf")]
            line += (
                f"   reference laws; the kernels are {r['median_us'] / kern['median_us']:.2f}x faster at the median,"
                f" {r['p99_us'] / kern['p99_us']:.2f}x at p99"
            )
        print(line, flush=True)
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
