"""The start fixture of the simulated robot: the plant is held at ``[trajectory].q0`` until it is let go
(docs/sim_robot.md, "Physics"; docs/architecture.md, "Start-up").

While every drive is enabled, the fixture lets go at the first round at which either

- the cables carry the platform: ``||J tau - G|| <= 0.1 ||G||`` with the tensions the applied torques give at
  rest (it lifts off by itself; ``released_by = "balance"``), or
- the arming step lets it go: ``[sim_robot] release_after`` s of sim time since every drive was enabled
  (default ``[safety] arm_ramp_time``, the controller's pretension ramp) have passed and every cable pulls at
  least ``[sim_robot] release_tension`` N (default 0.8 x ``[tension] t_min``): the pretension is reached, and the
  operator (or the rig's clamp) releases the platform whatever the wrench balance (``released_by =
  "pretension"``). A fixture is never let go with a slack cable.

From then on the plant moves under the cable forces. The fault hook :meth:`Fixture.fixture_hold` (control command
``fixture``) makes the fixture hold on (a jammed clamp: never let go) or catch the platform where it is, at rest
(a platform caught on an obstacle), until it is cleared.
"""

from __future__ import annotations

import logging

import numpy as np

from .bus import EPS

log = logging.getLogger("sim_robot")


def _number(rig, table: str, key: str, default: float) -> float:
    sec = rig.raw.get(table, {}) or {}
    v = sec.get(key, default) if isinstance(sec, dict) else default
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0:
        raise ValueError(f"{rig.source}: [{table}].{key} must be a number >= 0, got {v!r}")
    return float(v)


def fixture_options(rig) -> dict:
    """``after`` (s) and ``tension`` (N) of the arming step's release, from ``[sim_robot]`` (defaults: ``[safety]
    arm_ramp_time``, 0.8 x ``[tension] t_min``)."""
    ramp = _number(rig, "safety", "arm_ramp_time", 1.0)
    t_min = _number(rig, "tension", "t_min", 0.0)
    return {
        "after": _number(rig, "sim_robot", "release_after", ramp),
        "tension": _number(rig, "sim_robot", "release_tension", 0.8 * t_min),
    }


class Fixture:
    """The fixture's release (a mixin of :class:`~sim_bus.sim_robot.robot.SimRobot`): :meth:`_init_fixture`
    once, :meth:`_release_check` at the start of every plant advance while the plant is frozen."""

    def _init_fixture(self, rig) -> None:
        opt = fixture_options(rig)
        self.release_after = opt["after"]
        self.release_tension = opt["tension"]
        self.released_by: str | None = None  # "balance" | "pretension" | None (on the fixture)
        self.fixture_jammed = False  # fault hook: the fixture holds on
        self._enabled_at: float | None = None  # sim time since which every drive is enabled (on the fixture)

    def _release_check(self, tau_m: np.ndarray) -> None:
        """Let the plant go if one of the two rules holds at sim time ``self.t`` (``tau_m``: applied torques)."""
        if not self.all_enabled():
            self._enabled_at = None
            return
        if self._enabled_at is None:
            self._enabled_at = self.t
        if self.fixture_jammed:
            return
        p = self.plant
        if self.stepper is not None:
            err, gn = self.stepper.wrench_error(p, tau_m.tolist()), float(np.linalg.norm(self.G))
        else:
            err, gn = self.wrench_error(tau_m)
        if err <= 0.1 * gn:
            by = "balance"
        elif (
            self.t - self._enabled_at >= self.release_after - EPS
            and float(np.min(tau_m / p.rp)) >= self.release_tension
        ):
            by = "pretension"
        else:
            return
        self.frozen = False
        self.released_at = self.t
        self.released_by = by
        log.info(
            "released from the fixture at t=%.4f s by %s (||J tau - G|| = %.3g N, ||G|| = %.3g N, lowest tension "
            "at rest %.3g N)",
            self.t,
            "the cables carrying the platform" if by == "balance" else "the arming step (pretension reached)",
            err,
            gn,
            float(np.min(tau_m / p.rp)),
        )

    def fixture_hold(self, on: bool) -> None:
        """``on``: the fixture holds on (not released yet: it never lets go; released: it catches the platform
        where it is, at rest). ``off``: the release rules apply again from the next round."""
        self.fixture_jammed = bool(on)
        if on and not self.frozen:
            self.frozen = True
            self.plant.qd[:] = 0.0
            log.info("fixture: the platform is caught at t=%.4f s, q=%s", self.t, np.round(self.plant.q, 5).tolist())
