"""Wrench-closure margin and tension headroom of a rig along its trajectory (the geometry study).

At each pose q of the desired path (and at q0):
- the null vector nbar of the structure matrix J(q) (4 cables, 3 DOF: one vector), scaled to unit sum; its
  smallest component is the margin of eq. 25: the pretension kappa nbar reaches t_min in every cable with
  the least kappa when the smallest component is large. (`closure_margin`, the LP value, equals it for r = 1.)
- the quasi-static tensions eq. 25 asks for the nominal wrench w = M qdd_d + G (no disturbance, no feedback),
  with the smallest tension at t_min; the headroom is t_max minus their largest value, and the largest
  disturbance wrench along the worst direction that the bounds still admit is reported as a ratio
  (tau_max - t_min) / t_max.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from cdpr_rt.config import load_rig
from cdpr_rt.control.trajectory import make_trajectory
from cdpr_rt.model.workspace import closure_margin


def null_vector(J: np.ndarray) -> np.ndarray:
    """Unit-sum null vector of J (r = 1); its sign is chosen so that the sum is positive."""
    _, _, vt = np.linalg.svd(J)
    n = vt[-1]
    return n / n.sum()


def static_tensions(J: np.ndarray, w: np.ndarray, t_min: float) -> np.ndarray:
    """Eq. 25 with kappa chosen so that min(tau) = t_min (needs an all-positive null vector)."""
    nb = null_vector(J)
    p = np.linalg.pinv(J) @ w
    kappa = np.max((t_min - p) / nb) if np.all(nb > 0) else math.nan
    return p + kappa * nb


def closure_along(rig, n_points: int = 120) -> dict:
    """Margins over one period of the desired path plus q0 (circle trajectories; a csv path is sampled over
    its duration)."""
    traj = make_trajectory(rig)
    period = rig.trajectory.get("period", rig.simulation["duration"])
    dof = rig.dof
    q, qd, qdd = np.zeros(dof), np.zeros(dof), np.zeros(dof)
    body = rig.body
    t_min, t_max = rig.tension["t_min"], rig.tension["t_max"]
    poses = [np.asarray(rig.trajectory["q0"], float)]
    accs = [np.zeros(dof)]
    # the circle part of the path (the start transfer is only a few seconds)
    t0 = rig.simulation["duration"] - period if rig.simulation["duration"] > period else 0.0
    for t in np.linspace(t0, t0 + period, n_points, endpoint=False):
        traj.sample(float(t), q, qd, qdd)
        poses.append(q.copy())
        accs.append(qdd.copy())
    min_null, min_lp, max_tau, min_tau = math.inf, math.inf, -math.inf, math.inf
    worst_pose = None
    for p, a in zip(poses, accs):
        J = rig.geometry.structure_matrix(p)
        nb = null_vector(J)
        lp = closure_margin(J)
        M = np.diag([body.mass, body.mass, float(body.inertia[0])]) if dof == 3 else None
        if M is None:
            raise ValueError("closure_along: planar rigs only")
        w = M @ a + np.array([0.0, body.mass * body.gravity, 0.0])
        tau = static_tensions(J, w, t_min)
        if nb.min() < min_null:
            min_null, worst_pose = float(nb.min()), p.copy()
        min_lp = min(min_lp, lp)
        max_tau = max(max_tau, float(np.max(tau)))
        min_tau = min(min_tau, float(np.min(tau)))
    return {
        "min_null_component": min_null,
        "min_lp_margin": min_lp,
        "worst_pose": worst_pose.tolist(),
        "static_tau_max": max_tau,
        "static_tau_min": min_tau,
        "headroom": t_max - max_tau,
        "t_min": t_min,
        "t_max": t_max,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cdpr_rt.tune.closure", description=__doc__.split("\n")[0])
    ap.add_argument("rigs", nargs="+")
    a = ap.parse_args(argv)
    print("| rig | min null component (unit sum) | LP margin | static tau max (N) | headroom to t_max (N) |")
    print("|---|---|---|---|---|")
    for path in a.rigs:
        c = closure_along(load_rig(path))
        print(
            f"| {path} | {c['min_null_component']:.3f} | {c['min_lp_margin']:.3f} | {c['static_tau_max']:.1f} | "
            f"{c['headroom']:.1f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
