"""Desired trajectories and the whole-trajectory check.

- `CircleTrajectory`: the paper's eq. 92 (x = c_x + R cos(2 pi t / P), y = c_y + R sin(2 pi t / P), other
  coordinates at their centre value), on any two coordinates.
- `SplineTrajectory`: time-stamped poses (from a CSV file: header `t,x,y,phi` or `t,x,y,z,phi,theta,psi`)
  through a C2 cubic spline with zero velocity at both ends, so velocity and acceleration are continuous.
  Before the first time the trajectory holds the first pose, after the last it holds the last.
- `check_trajectory(rig, traj)`: every sample wrench-feasible with tensions within [t_min, t_max] for the nominal
  feedforward wrench, inside the wrench-closure workspace, and within the speed and acceleration limits;
  the first bad sample is named.

`sample(t, q, qd, qdd)` fills three preallocated arrays (real-time path: no allocation).
"""

from __future__ import annotations

import bisect
import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

from cdpr_rt.control.tension import make_solver
from cdpr_rt.errors import TrajectoryError
from cdpr_rt.model.dynamics import friction, regressor


class CircleTrajectory:
    def __init__(self, center, radius: float, period: float, axes=(0, 1), duration: float = math.inf):
        self.center = np.asarray(center, float)
        self.dof = self.center.size
        self.R = float(radius)
        self.w = 2.0 * math.pi / float(period)
        self.ax, self.ay = int(axes[0]), int(axes[1])
        self.duration = duration

    def sample(self, t: float, q, qd, qdd):
        c, s = math.cos(self.w * t), math.sin(self.w * t)
        R, w = self.R, self.w
        q[:] = self.center
        qd[:] = 0.0
        qdd[:] = 0.0
        q[self.ax] += R * c
        q[self.ay] += R * s
        qd[self.ax] = -R * w * s
        qd[self.ay] = R * w * c
        qdd[self.ax] = -R * w * w * c
        qdd[self.ay] = -R * w * w * s


class SplineTrajectory:
    def __init__(self, times, poses):
        t = np.asarray(times, float)
        P = np.asarray(poses, float)
        if t.ndim != 1 or P.ndim != 2 or P.shape[0] != t.size:
            raise TrajectoryError(f"times {t.shape} and poses {P.shape} do not match")
        if t.size < 2:
            raise TrajectoryError("a trajectory needs at least two time-stamped poses")
        if not np.all(np.isfinite(t)) or not np.all(np.isfinite(P)):
            raise TrajectoryError("times and poses must be finite")
        bad = np.nonzero(np.diff(t) <= 0)[0]
        if bad.size:
            raise TrajectoryError(
                f"times must increase strictly: row {bad[0] + 2} (t={t[bad[0] + 1]}) does not come after t={t[bad[0]]}"
            )
        self.dof = P.shape[1]
        self.t0, self.t1 = float(t[0]), float(t[-1])
        self.duration = self.t1
        sp = CubicSpline(t, P, axis=0, bc_type="clamped")
        self._breaks = [float(x) for x in sp.x]
        # coefficients c[k, i, j]: order k (3..0), interval i, coordinate j
        self._c = np.ascontiguousarray(sp.c)
        self._first = P[0].copy()
        self._last = P[-1].copy()

    @classmethod
    def from_csv(cls, path) -> SplineTrajectory:
        path = Path(path)
        try:
            with path.open(newline="") as f:
                rows = list(csv.reader(f))
        except OSError as exc:
            raise TrajectoryError(f"{path}: cannot read trajectory: {exc.strerror}") from None
        if not rows:
            raise TrajectoryError(f"{path}: empty file")
        header = [h.strip() for h in rows[0]]
        if not header or header[0] != "t" or len(header) not in (4, 7):
            raise TrajectoryError(f"{path}: header must be 't,x,y,phi' or 't,x,y,z,phi,theta,psi', got {rows[0]}")
        data = []
        for i, row in enumerate(rows[1:], start=2):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != len(header):
                raise TrajectoryError(f"{path}: line {i}: expected {len(header)} values, got {len(row)}")
            try:
                data.append([float(c) for c in row])
            except ValueError:
                raise TrajectoryError(f"{path}: line {i}: not a number in {row}") from None
        a = np.asarray(data, float)
        if a.ndim != 2 or a.shape[0] < 2:
            raise TrajectoryError(f"{path}: need at least two poses")
        try:
            return cls(a[:, 0], a[:, 1:])
        except TrajectoryError as exc:
            raise TrajectoryError(f"{path}: {exc}") from None

    def sample(self, t: float, q, qd, qdd):
        if t <= self.t0:
            q[:] = self._first
            qd[:] = 0.0
            qdd[:] = 0.0
            return
        if t >= self.t1:
            q[:] = self._last
            qd[:] = 0.0
            qdd[:] = 0.0
            return
        i = bisect.bisect_right(self._breaks, t) - 1
        x = t - self._breaks[i]
        c3, c2, c1, c0 = self._c[0, i], self._c[1, i], self._c[2, i], self._c[3, i]
        q[:] = ((c3 * x + c2) * x + c1) * x + c0
        qd[:] = (3.0 * c3 * x + 2.0 * c2) * x + c1
        qdd[:] = 6.0 * c3 * x + 2.0 * c2


def make_trajectory(rig):
    t = rig.trajectory
    if t["kind"] == "circle":
        return CircleTrajectory(t["center"], t["radius"], t["period"], t["axes"])
    traj = SplineTrajectory.from_csv(t["file"])
    if traj.dof != rig.dof:
        raise TrajectoryError(f"{t['file']}: poses have {traj.dof} coordinates, the rig has {rig.dof} DOF")
    return traj


@dataclass
class TrajectoryReport:
    ok: bool
    samples: int
    first_bad: int | None = None
    t_bad: float | None = None
    reason: str = ""
    tau_min: float = math.nan
    tau_max: float = math.nan

    def __str__(self):
        if self.ok:
            return (
                f"trajectory ok: {self.samples} samples, feasible tensions in "
                f"[{self.tau_min:.1f}, {self.tau_max:.1f}] N"
            )
        return f"trajectory refused at sample {self.first_bad} (t = {self.t_bad:.3f} s): {self.reason}"


# the most samples check_trajectory looks at for a request (the command channel's uploads): at dt = 0.01 s a
# trajectory of up to 2000 s; each sample is one tension solve, so the work of a check is bounded
MAX_SAMPLES = 200_000


def check_trajectory(
    rig, traj, duration: float | None = None, dt: float = 0.01, theta=None, max_samples: int | None = None
) -> TrajectoryReport:
    """Check every sample (every dt seconds over [0, duration]) and name the first bad one. With
    ``max_samples``, a trajectory that would need more samples is refused unchecked (bounded work)."""
    duration = (
        duration
        if duration is not None
        else (traj.duration if math.isfinite(traj.duration) else rig.simulation["duration"])
    )
    theta = rig.body.theta if theta is None else np.asarray(theta, float)
    ts = rig.tension
    solver = make_solver("closed_form", rig.dof, rig.n, ts["t_min"], ts["t_max"])
    q, qd, qdd = np.zeros(rig.dof), np.zeros(rig.dof), np.zeros(rig.dof)
    lim_v, lim_a = rig.trajectory["max_speed"], rig.trajectory["max_accel"]
    lo, hi = math.inf, -math.inf
    if not (math.isfinite(duration) and duration >= 0 and math.isfinite(dt) and dt > 0):
        return TrajectoryReport(False, 0, 0, 0.0, f"duration {duration} s / step {dt} s cannot be checked")
    n_samples = int(math.floor(duration / dt + 1e-9)) + 1
    if max_samples is not None and n_samples > max_samples:
        return TrajectoryReport(
            False,
            n_samples,
            0,
            0.0,
            f"{duration:.6g} s needs {n_samples} samples at {dt} s, more than the cap of "
            f"{max_samples} ({max_samples * dt:.0f} s): not checked",
        )
    for k in range(n_samples):
        t = k * dt
        traj.sample(t, q, qd, qdd)
        v = float(np.abs(qd).max())
        a = float(np.abs(qdd).max())
        bad = None
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(qdd))):
            bad = "non-finite pose"
        elif v > lim_v:
            bad = f"speed {v:.3f} exceeds max_speed {lim_v}"
        elif a > lim_a:
            bad = f"acceleration {a:.3f} exceeds max_accel {lim_a}"
        else:
            J = rig.geometry.structure_matrix(q)
            w = regressor(rig.dof, q, qd, qdd, rig.body.gravity) @ theta + friction(rig.body, qd)
            res = solver.solve(J, w)
            if not res.feasible:
                bad = (
                    f"pose {np.array2string(q, precision=3)} has no tensions within "
                    f"[{ts['t_min']}, {ts['t_max']}] N for the feedforward wrench ({res.status})"
                )
            else:
                lo, hi = min(lo, float(res.tau.min())), max(hi, float(res.tau.max()))
        if bad:
            return TrajectoryReport(False, n_samples, k, t, bad)
    return TrajectoryReport(True, n_samples, tau_min=lo, tau_max=hi)


def validate_trajectory(rig, t, q):
    """(ok, message) for time-stamped poses, checked like the rig's trajectory; pure (no buses), so the telemetry
    process can run it for the command channel."""
    try:
        tr = SplineTrajectory(t, q)
    except TrajectoryError as exc:
        return False, str(exc)
    if tr.dof != rig.dof:
        return False, f"poses have {tr.dof} coordinates, the rig has {rig.dof}"
    # samples every 10 ms, and at least 4 per interval between two poses: a spline's speed and acceleration
    # peak inside an interval, and one sample at each end (where a clamped spline is at rest) would miss them.
    # Bounded work: at most MAX_SAMPLES tension solves, whatever the request's times say.
    gaps = np.diff(np.asarray(t, float))
    dt = min(0.01, float(gaps.min()) / 4) if gaps.size else 0.01
    rep = check_trajectory(rig, tr, duration=tr.duration, dt=dt, max_samples=MAX_SAMPLES)
    return rep.ok, str(rep)
