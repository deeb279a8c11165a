"""The stall check: a running robot that does not move while it is asked to (pure: no clock, no I/O).

The robot does not move when, over a window, both what the winches measure and what the pose estimate says stay
still: every cable's length change (the winch encoders' speed times the pulley radius, integrated) and the pose's
change (SI norm, m/rad, as the tracking error) stay within ``stall_motion``. It is asked to move when, over the
same window, the desired pose moved at least ``stall_path``, or the tracking error is at least ``stall_error``
at the window's end (the law asks for tensions that should move it). Both for ``stall_time``: a stall.

That is a platform that is held (a start fixture that never let go, a platform caught on an obstacle), a winch
that is blocked (a brake that did not release, a jammed drum) or drives that do not apply what they are sent:
the tracking-error limit (``[safety] max_error``) would see it only once the path has run far enough away, after
seconds, and without saying why.

Windows: the first starts when the run began running (``reset(t_start)``: the cycle the pretension was reached,
whose command is the last of the ramp) or else at the first call; any motion beyond ``stall_motion`` starts
a new one at once; a window that ends without a stall (the robot still, and rightly so: the path holds) is
followed by a new one. So a robot that stops moving is reported ``stall_time`` after its last motion, if the path
moved ``stall_path`` in that time (a path that starts in the middle of a quiet window: at most 2 ``stall_time``).

The thresholds against the figures: the default rig's path moves 52 mm/s (``[trajectory]`` circle, 0.25 m in
30 s), its vision noise is 0.2 mm, the encoders' speed is exact at rest, so 2 mm of motion and 10 mm of path per
1 s window are far from both a moving and a still robot.
"""

from __future__ import annotations

import math

__all__ = ["StallCheck"]


class StallCheck:
    """One run's stall check. ``update`` once per running cycle; ``reset`` at the start of a run."""

    __slots__ = (
        "stall_time",
        "motion",
        "path",
        "error",
        "radius",
        "t_a",
        "q_a",
        "qd_a",
        "dl",
        "t_prev",
        "t_start",
    )

    def __init__(
        self,
        *,
        stall_time: float,
        motion: float,
        path: float,
        error: float,
        pulley_radius,
    ):
        if not (stall_time >= 0 and motion > 0 and path > 0 and error > 0):
            raise ValueError("stall_time must be >= 0 (0: off), stall_motion, stall_path and stall_error > 0")
        self.stall_time = float(stall_time)
        self.motion = float(motion)
        self.path = float(path)
        self.error = float(error)
        r = pulley_radius
        self.radius = [float(v) for v in r] if isinstance(r, (list, tuple)) or hasattr(r, "tolist") else float(r)
        if isinstance(self.radius, list) and not self.radius:
            raise ValueError("pulley_radius: one value or one per cable")
        self.reset()

    @classmethod
    def from_safety(cls, safety, pulley_radius) -> StallCheck:
        """From a :class:`cdpr_rt.safety.supervisor.SafetyConfig` (``stall_time``, ``stall_motion``,
        ``stall_path``, ``stall_error``) and the rig's pulley radius (m; one value or one per cable)."""
        r = pulley_radius.tolist() if hasattr(pulley_radius, "tolist") else pulley_radius
        return cls(
            stall_time=safety.stall_time,
            motion=safety.stall_motion,
            path=safety.stall_path,
            error=safety.stall_error,
            pulley_radius=r,
        )

    def reset(self, t_start: float | None = None) -> None:
        """A new run; ``t_start``: when it began running (the first window counts from there; None: from the
        first update)."""
        self.t_start = t_start
        self.t_a = None  # start of the present window (s)
        self.q_a = None  # the pose and the desired pose there
        self.qd_a = None
        self.dl = None  # each cable's length change since then (m)
        self.t_prev = 0.0

    def _anchor(self, t: float, q, q_des, n: int) -> None:
        self.t_a = t
        self.q_a = list(q)
        self.qd_a = list(q_des)
        self.dl = [0.0] * n

    def update(self, t: float, q, q_des, omega, error_norm: float) -> str | None:
        """One running cycle at time ``t`` (s): ``q`` the estimated pose, ``q_des`` the desired one (m, rad),
        ``omega`` the winches' measured speeds (rad/s at the pulley), ``error_norm`` ||q - q_des||. Returns the
        reason of a stall (one line), else None. Sequences of floats (lists are the cheapest)."""
        if self.stall_time <= 0.0:
            return None
        if self.t_a is None:
            self._anchor(t if self.t_start is None else min(t, self.t_start), q, q_des, len(omega))
            self.t_prev = t
            return None
        dt = t - self.t_prev
        self.t_prev = t
        r = self.radius
        lim = self.motion
        if isinstance(r, float):
            k = r * dt
            dl = self.dl = [a + k * w for a, w in zip(self.dl, omega)]
        else:
            dl = self.dl = [a + ri * dt * w for a, ri, w in zip(self.dl, r, omega)]
        moved = max(dl) > lim or min(dl) < -lim or math.dist(q, self.q_a) > lim
        if moved:
            self._anchor(t, q, q_des, len(omega))
            return None
        el = t - self.t_a
        if el < self.stall_time - 1e-9:
            return None
        path = math.dist(q_des, self.qd_a)
        if path >= self.path or error_norm >= self.error:
            cable = max(abs(v) for v in dl)
            pose = math.dist(q, self.q_a)
            return (
                f"no motion for {el:.2f} s while asked to move (desired pose moved {path * 1e3:.1f} mm, "
                f"tracking error {error_norm * 1e3:.1f} mm): the winches moved at most {cable * 1e3:.2f} mm of "
                f"cable and the pose {pose * 1e3:.2f} mm (limit {lim * 1e3:.1f} mm); the platform is held or "
                f"the winches are blocked"
            )
        self._anchor(t, q, q_des, len(omega))
        return None
