"""What the loop commands the motors each cycle, from arming to the disable: a pure state machine.

Named states and named transitions, in the manner of the CiA 402 drive state machine: the loop tells the machine
what happened (the pose is known, a stop was asked for, the supervisor latched a fault, a fast stop) and asks it,
once a cycle, what to command (:meth:`SafeAction.step`); the machine answers with a :class:`Mode` and a scale,
and says when the drives are to be disabled. No clock, no I/O: every time is the loop's ``t`` (s).

States (:class:`Phase`):
  ARMING      drives enabled; zero torque until the first pose, then the torques ramp to the pretension
              (scale 0 -> 1 over ``arm_ramp_time``)
  RUNNING     the control law
  HOLDING     graceful stop: the control law holds the pose for ``stop_hold_time``;
              fault (``fault_action = "hold"``): the last command that passed every check, open loop, for
              ``hold_time``
  RAMPING     the held torque ramps to zero over ``ramp_time`` (rigs without brakes)
  QUICK_STOP  fault with ``fault_action = "zero"``: zero torque while the drives run their own quick stop,
              until none reports its power stage on, at most ``ramp_time``
  DISABLED    the drives are to be disabled (with brakes: from the held torque, which the brakes take)

The sequence of every stop (docs/architecture.md, "How every stop ends"):
  graceful, brakes      HOLDING (law) -stop_hold_time-> DISABLED, the law's last torque sent
  graceful, no brakes   HOLDING (law) -stop_hold_time-> RAMPING -ramp_time-> DISABLED, zero sent
  fault hold, brakes    HOLDING (held) -hold_time-> DISABLED at the held torque
  fault hold, no brakes HOLDING (held) -hold_time-> RAMPING -ramp_time-> DISABLED
  fault zero            QUICK_STOP -(drives unpowered or ramp_time)-> DISABLED
  fast stop             ARMING / HOLDING / RAMPING / QUICK_STOP -> DISABLED at zero torque, at once
A fault may come in any state but DISABLED; a fast stop in RUNNING waits for the graceful stop it comes with.
"""

from __future__ import annotations

import enum

import numpy as np


class Phase(enum.IntEnum):
    ARMING = 0
    RUNNING = 1
    HOLDING = 2
    RAMPING = 3
    QUICK_STOP = 4
    DISABLED = 5


class Mode(enum.IntEnum):
    """What the motors get this cycle."""

    ZERO = 0  # zero torque
    PRETENSION = 1  # scale x the pretension (the loop adds its friction compensation)
    LAW = 2  # the control law's command
    HELD = 3  # scale x the held torque (1 while holding, 1 -> 0 while ramping)


# the members as module constants: a member lookup on an Enum class costs more than the rest of a step
_ARMING, _RUNNING, _HOLDING, _RAMPING, _QUICK_STOP, _DISABLED = Phase
_ZERO, _PRETENSION, _LAW, _HELD = Mode

# transitions (SafeAction.transition names the one the last call made; None: none)
POSE_KNOWN = "pose_known"  # ARMING: the first pose, the pretension ramp starts
PRETENSION_REACHED = "pretension_reached"  # ARMING -> RUNNING
ARM_TIMEOUT = "arm_timeout"  # ARMING: no pose within arm_timeout (the loop trips a fault)
STOP = "stop"  # RUNNING -> HOLDING (graceful)
HOLD_DONE = "hold_done"  # HOLDING -> RAMPING
BRAKES_TAKE = "brakes_take"  # HOLDING -> DISABLED (brakes)
RAMPED_DOWN = "ramped_down"  # RAMPING -> DISABLED
FAULT_HOLD = "fault_hold"  # any -> HOLDING (fault_action "hold")
FAULT_ZERO = "fault_zero"  # any -> QUICK_STOP (fault_action "zero")
UNPOWERED = "unpowered"  # QUICK_STOP -> DISABLED
FAST_STOP = "fast_stop"  # -> DISABLED at zero torque


class SafeAction:
    """The safe-action state machine of one run. ``held`` is the torque a hold keeps and a ramp scales (the
    only array: preallocated, one value per cable)."""

    __slots__ = (
        "hold_time",
        "stop_hold_time",
        "ramp_time",
        "arm_ramp_time",
        "zero_on_fault",
        "brakes",
        "arm_timeout",
        "held",
        "phase",
        "faulted",
        "pretensioned",
        "scale",
        "transition",
        "t0",
        "t_first",
        "end_now",
    )

    def __init__(
        self,
        n: int,
        *,
        hold_time: float,
        stop_hold_time: float,
        ramp_time: float,
        arm_ramp_time: float,
        fault_action: str = "hold",
        brakes: bool = False,
        arm_timeout: float = 2.0,
    ):
        if fault_action not in ("hold", "zero"):
            raise ValueError(f"fault_action must be 'hold' or 'zero', got {fault_action!r}")
        if not (ramp_time > 0 and arm_ramp_time > 0 and hold_time >= 0 and stop_hold_time >= 0):
            raise ValueError("ramp_time and arm_ramp_time must be > 0, hold_time and stop_hold_time >= 0")
        self.hold_time = float(hold_time)
        self.stop_hold_time = float(stop_hold_time)
        self.ramp_time = float(ramp_time)
        self.arm_ramp_time = float(arm_ramp_time)
        self.zero_on_fault = fault_action == "zero"
        self.brakes = bool(brakes)
        self.arm_timeout = float(arm_timeout)
        self.held = np.zeros(n)
        self.reset()

    @classmethod
    def from_safety(cls, n: int, safety, brakes: bool) -> SafeAction:
        """From a :class:`cdpr_rt.safety.supervisor.SafetyConfig`."""
        return cls(
            n,
            hold_time=safety.hold_time,
            stop_hold_time=safety.stop_hold_time,
            ramp_time=safety.ramp_time,
            arm_ramp_time=safety.arm_ramp_time,
            fault_action=safety.fault_action,
            brakes=brakes,
        )

    def reset(self) -> None:
        """ARMING, nothing held, no pose yet."""
        self.held[:] = 0.0
        self.phase = _ARMING
        self.faulted = False
        self.pretensioned = False
        self.scale = 0.0
        self.transition = None
        self.t0 = 0.0  # start of the present ramp or hold (s)
        self.t_first = None  # the first cycle's time (the arming timeout counts from it)
        self.end_now = False  # DISABLED before this cycle's command is sent

    # ---- transitions the loop makes ----------------------------------------------------------------------
    def pose_known(self, t: float) -> None:
        """ARMING: the pretension is known (the first pose came); its ramp starts at ``t``."""
        if self.phase is _ARMING and not self.pretensioned:
            self.pretensioned = True
            self.t0 = t
            self.transition = POSE_KNOWN

    def stop(self, t: float) -> None:
        """RUNNING -> HOLDING: a graceful stop (trajectory done, a signal, a stop command); the law holds."""
        if self.phase is _RUNNING:
            self.phase = _HOLDING
            self.t0 = t
            self.transition = STOP

    def fault(self, t: float, held) -> None:
        """Any state but DISABLED -> HOLDING at ``held`` (fault_action "hold") or QUICK_STOP ("zero"); once."""
        if self.faulted or self.phase is _DISABLED:
            return
        self.faulted = True
        self.t0 = t
        if self.zero_on_fault:
            self.held[:] = 0.0
            self.phase = _QUICK_STOP
            self.transition = FAULT_ZERO
        else:
            self.held[:] = held
            self.phase = _HOLDING
            self.transition = FAULT_HOLD

    def hold_from(self, tau) -> None:
        """The torque a graceful hold ends on (the law's last command): what the ramp scales."""
        self.held[:] = tau

    # ---- the question the loop asks each cycle ------------------------------------------------------------
    def step(self, t: float, fast: bool = False, powered: bool = True) -> Mode:
        """This cycle's command at time ``t``. ``fast``: a fast stop was asked for (a second SIGINT);
        ``powered``: some drive still reports its power stage on (read in QUICK_STOP only). Sets ``scale``,
        ``transition`` and, on the way to DISABLED, ``end_now`` (True: the drives are disabled before this
        cycle's command goes out; False: it is sent, then they are disabled)."""
        self.transition = None
        if self.t_first is None:
            self.t_first = t
        ph = self.phase
        if ph is _RUNNING:
            return _LAW
        if ph is _DISABLED:
            return _ZERO
        if fast:
            return self._end(FAST_STOP, _ZERO, True)
        if ph is _ARMING:
            if not self.pretensioned:
                if t - self.t_first > self.arm_timeout:
                    self.transition = ARM_TIMEOUT
                return _ZERO
            s = min(1.0, (t - self.t0) / self.arm_ramp_time)
            self.scale = s
            if s >= 1.0:
                self.phase = _RUNNING
                self.transition = PRETENSION_REACHED
            return _PRETENSION
        el = t - self.t0
        if self.faulted:
            if ph is _QUICK_STOP:
                if el >= self.ramp_time or not powered:
                    return self._end(UNPOWERED, _ZERO, True)
                return _ZERO
            if el < self.hold_time:
                self.scale = 1.0
                return _HELD
            if self.brakes:
                self.scale = 1.0
                return self._end(BRAKES_TAKE, _HELD, True)
            self.phase = _RAMPING
            s = max(0.0, 1.0 - (el - self.hold_time) / self.ramp_time)
            self.scale = s
            if s <= 0.0:
                return self._end(RAMPED_DOWN, _HELD, True)
            return _HELD
        # graceful stop
        if ph is _HOLDING:
            if el >= self.stop_hold_time:
                # the law's command of this cycle is the held torque (the loop calls hold_from)
                if self.brakes:
                    return self._end(BRAKES_TAKE, _LAW, False)
                self.phase = _RAMPING
                self.t0 = t
                self.transition = HOLD_DONE
            return _LAW
        s = max(0.0, 1.0 - el / self.ramp_time)
        self.scale = s
        if s <= 0.0:
            return self._end(RAMPED_DOWN, _HELD, False)
        return _HELD

    def _end(self, transition: str, mode: Mode, now: bool) -> Mode:
        self.phase = _DISABLED
        self.transition = transition
        self.end_now = now
        return mode

    @property
    def holds_pose(self) -> bool:
        """The control law runs this cycle (RUNNING, or the graceful hold)."""
        return self.phase is _RUNNING or (self.phase is _HOLDING and not self.faulted)
