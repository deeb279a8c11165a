"""Fault injection of the simulated robot: the control-channel commands beyond the sensor silences
(docs/sim_robot.md, "Fault injection")."""

from __future__ import annotations

import logging
import math

import numpy as np

from sim_bus.control import HubControl
from sim_bus.devices import classic_frame

from .bus import EPS

log = logging.getLogger("sim_robot")

FAULT_COMMANDS = ("at", "loadcell_error", "push", "inject_frames", "hub", "fixture")


class FaultInjection:
    """The simulated robot's fault-injection commands: a faulty load-cell channel (offset / scale), an external
    push on the platform, frames from a babbling node, hub faults (bus-off, error frames) issued by the robot, a
    fixture that holds on or catches the platform (fixture.py), and
    ``at``: any control command applied at a given sim time (deterministic in lockstep). The robot calls
    :meth:`_init_faults` once, :meth:`_fault_tick` at the start of every plant advance (before the step, at
    sim time ``self.t``), :meth:`_loadcell_error` on each load-cell sample and :meth:`_fault_command` for the
    commands of FAULT_COMMANDS; ``clear`` calls :meth:`_clear_faults`."""

    def _init_faults(self) -> None:
        self.lc_scale = np.ones(len(self.drives))
        self.lc_extra = np.zeros(len(self.drives))
        self._schedule: list[tuple[float, dict]] = []  # (sim time, command), in time order
        self._push_until: float | None = None
        self._push_force: list[float] | None = None
        self._saved_stepper = None
        self._babble: list[list] = []  # [bus, frames, rounds left]

    def _fault_state(self) -> dict:
        return {
            "loadcell_scale": self.lc_scale.tolist(),
            "loadcell_extra_offset": self.lc_extra.tolist(),
            "push": self._push_force,
            "push_until": self._push_until,
            "scheduled": len(self._schedule),
            "babbling": [b[0] for b in self._babble],
            "fixture": self.fixture_jammed,
        }

    def _clear_faults(self) -> None:
        self.lc_scale[:] = 1.0
        self.lc_extra[:] = 0.0
        self._babble = []
        self._set_push(None)
        self.fixture_hold(False)

    def _fault_command(self, cmd: str, req: dict) -> None:
        if cmd == "at":
            t = float(req["t"])
            do = req.get("do")
            if not isinstance(do, dict) or do.get("cmd") in (None, "at", "status"):
                raise ValueError("'at' needs 'do': a control command object other than at / status")
            self._schedule.append((t, do))
            self._schedule.sort(key=lambda e: e[0])
        elif cmd == "loadcell_error":
            axes = range(len(self.drives)) if req.get("axis") is None else [self._axis(req)]
            for i in axes:
                self.lc_scale[i] = float(req.get("scale", 1.0))
                self.lc_extra[i] = float(req.get("offset", 0.0))
        elif cmd == "push":
            force = [float(v) for v in req["force"]]
            if not all(map(math.isfinite, force)):
                raise ValueError(f"push: force must be finite, got {force}")
            if len(force) != self.plant.dof:
                raise ValueError(f"push: force needs {self.plant.dof} components (N / N m), got {len(force)}")
            dur = req.get("duration")
            self._set_push(force, None if dur is None else self.t + float(dur))
        elif cmd == "inject_frames":
            bus = req["bus"]
            if bus not in self.buses:
                raise ValueError(f"inject_frames: no bus {bus!r} (buses: {sorted(self.buses)})")
            data = bytes(int(b) & 0xFF for b in req.get("data", ()))
            if len(data) > 8:
                raise ValueError(f"inject_frames: a classic frame carries at most 8 bytes, got {len(data)}")
            frames = [classic_frame(int(req["id"]) & 0x7FF, data) for _ in range(int(req.get("count", 1)))]
            self._babble.append([bus, frames, int(req.get("rounds", 1))])
        elif cmd == "fixture":
            self.fixture_hold(bool(req.get("on", True)))
        elif cmd == "hub":
            if self.bus_interface != "sim_bus":
                raise ValueError("hub: only for a robot on a sim_bus hub in its own process")
            args = {k: v for k, v in req.items() if k not in ("cmd", "request")}
            with HubControl(self.socket_path) as hc:
                hc.request(str(req["request"]), **args)

    def _set_push(self, force, until=None) -> None:
        """An external wrench (N, N m) on the platform, added to the plant's disturbance: the numpy plant
        (Plant.advance) integrates while it acts, then the scalar stepper again."""
        p = self.plant
        if force is None:
            if "disturbance" in vars(p):
                del p.disturbance
            if self._saved_stepper is not None:
                self.stepper, self._saved_stepper = self._saved_stepper, None
            self._push_force = self._push_until = None
            return
        base = type(p).disturbance.__get__(p)
        f = np.asarray(force, float)
        p.disturbance = lambda t: base(t) - f  # the plant applies -disturbance: +f pushes
        if self.stepper is not None:
            self._saved_stepper, self.stepper = self.stepper, None
        self._push_force, self._push_until = list(map(float, force)), until

    def _fault_tick(self) -> None:
        t = self.t
        while self._schedule and self._schedule[0][0] <= t + EPS:
            _, do = self._schedule.pop(0)
            log.info("scheduled at t=%.4f: %s", t, do)
            self.command(do)
        if self._push_until is not None and t >= self._push_until - EPS:
            self._set_push(None)
        for b in self._babble:
            self._queue(b[0], list(b[1]))
            b[2] -= 1
        self._babble = [b for b in self._babble if b[2] > 0]

    def _loadcell_error(self, meas: np.ndarray) -> np.ndarray:
        return meas * self.lc_scale + self.lc_extra
