"""The full controller step shared by the offline simulation, the real-time loop and the benchmark:

    trajectory q_d(t) -> outer loop (eqs. 17, 26-29) -> tau0 -> tension distribution (eq. 25 or QP) -> tau_d
    -> inner loop (RISE eqs. 60-63, 81, or PID) -> tau_m, clamped to the drive limit.

Pure: no I/O, no clock; time and measurements come in as arguments. Arrays returned are internal and are
overwritten by the next step.
"""

from __future__ import annotations

import numpy as np

from cdpr_rt.control.inner import make_inner_loop
from cdpr_rt.control.outer import OuterLoop
from cdpr_rt.control.tension import make_solver
from cdpr_rt.control.trajectory import make_trajectory


class Controller:
    def __init__(
        self,
        rig,
        *,
        solver: str | None = None,
        inner: str | None = None,
        adapt: bool | None = None,
        theta_hat0=None,
        trajectory=None,
    ):
        self.rig = rig
        self.dof, self.n = rig.dof, rig.n
        gains = dict(rig.control["outer"])
        if adapt is not None:
            gains["adapt"] = adapt
        if theta_hat0 is not None:
            gains["theta_hat0"] = np.asarray(theta_hat0, float)
            gains["theta_min"] = np.minimum(gains["theta_min"], gains["theta_hat0"])
            gains["theta_max"] = np.maximum(gains["theta_max"], gains["theta_hat0"])
        self.outer = OuterLoop(rig.dof, gains, rig.body.gravity)
        ts = rig.tension
        kind = solver or ts["solver"]
        opts = {"fallback": ts["fallback"]}
        if kind == "qp" and ts["max_step"] > 0:
            opts["max_step"] = ts["max_step"]
        self.solver_kind = kind
        self.solver = make_solver(kind, rig.dof, rig.n, ts["t_min"], ts["t_max"], **opts)
        if inner is not None and inner != rig.control["inner"]:
            ctrl = dict(rig.control, inner=inner)
            rig_like = _RigView(rig, ctrl)
            self.inner = make_inner_loop(rig_like)
        else:
            self.inner = make_inner_loop(rig)
        self.inner_kind = inner or rig.control["inner"]
        self.inner.limit = rig.actuator["max_torque"]
        self.trajectory = trajectory if trajectory is not None else make_trajectory(rig)
        self.max_torque = rig.actuator["max_torque"]
        self.qd = np.zeros(rig.dof)
        self.qd_dot = np.zeros(rig.dof)
        self.qd_ddot = np.zeros(rig.dof)
        self.J = np.zeros((rig.dof, rig.n))
        self.tau_d = np.zeros(rig.n)
        self.tau_m = np.zeros(rig.n)
        self.tension = None  # last TensionResult
        self.n_saturated = 0  # motors clamped to max_torque in the last step

    def reset(self):
        self.outer.reset()
        self.solver.reset()
        self.inner.reset()

    def desired(self, t: float):
        self.trajectory.sample(t, self.qd, self.qd_dot, self.qd_ddot)
        return self.qd, self.qd_dot, self.qd_ddot

    def step(self, t: float, q, qdot, tau_meas, omega, dt: float, J_ready: bool = False) -> np.ndarray:
        """One control step. ``J_ready``: the caller has already put the structure matrix at this q in self.J
        (the loop does, for the encoder velocity), so it is not computed twice."""
        self.prepare(t, q, qdot, dt, J_ready)
        return self.finish(tau_meas, omega, dt)

    def prepare(self, t: float, q, qdot, dt: float, J_ready: bool = False) -> np.ndarray:
        """The part of a step that needs no tension measurement: trajectory, outer loop, structure matrix and
        tension distribution. Returns the desired tensions tau_d (internal array). The real-time loop runs it
        before the load-cell answer arrives, so that only :meth:`finish` lies between that frame and the torque
        command (the sensor-to-command latency). ``prepare`` then ``finish`` is exactly ``step``."""
        self.trajectory.sample(t, self.qd, self.qd_dot, self.qd_ddot)
        tau0 = self.outer.step(q, qdot, self.qd, self.qd_dot, self.qd_ddot, dt)
        if not J_ready:
            self.rig.geometry.structure_matrix(q, out=self.J)
        res = self.solver.solve(self.J, tau0)
        self.tension = res
        tau_d = self.tau_d
        tau_d[:] = res.tau
        return tau_d

    def finish(self, tau_meas, omega, dt: float) -> np.ndarray:
        """The inner loop on the measured tensions and winch speeds, towards the tau_d of the last
        :meth:`prepare`: the motor torques, clamped to the drive limit (internal array)."""
        tm = self.inner.step(tau_meas, self.tau_d, omega, dt)  # clamped to the drive limit by the inner loop
        self.n_saturated = self.inner.n_saturated
        self.tau_m = tm
        return tm


class _RigView:
    """The rig with another control table (for scenario overrides)."""

    def __init__(self, rig, control):
        self._rig = rig
        self.control = control

    def __getattr__(self, name):
        return getattr(self._rig, name)
