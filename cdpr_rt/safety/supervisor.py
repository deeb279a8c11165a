"""Safety supervisor: lifecycle states and the fault triggers.

States: configured -> arming (drives enabled, ramp to pretension) -> running -> stopping -> stopped; any fault ->
fault (motor torques to a safe hold or zero, per [safety] fault_action, then the drives are disabled; the loop's
sequence per stop: cdpr_rt/safety/safe_action.py and docs/architecture.md, "How every stop ends").

Triggers, each checked every cycle from plain numbers the loop hands in (pure: no clock, no I/O):
  vision_timeout     no valid vision frame for this long (s)
  loadcell_timeout   no load-cell frame for this long (s)
  drive_timeout      no feedback from some drive for this long (s)
  tension_low/high   a measured tension below tension_floor or above tension_ceiling for tension_cycles cycles
  saturation         a motor clamped at the drive limit for saturation_time (s)
  stall              running, asked to move (the desired pose moved stall_path, or ||e|| >= stall_error) while the
                     winch encoders and the pose stayed within stall_motion for stall_time (s): a held platform
                     or blocked winches (the verdict of cdpr_rt/safety/stall.py, handed in)
  tracking_error     ||e|| above max_error (m/rad, SI norm)
  attitude           the estimated pose's orientation beyond its limits: spatial, the platform tilted more than
                     max_tilt from level (the angle between its z axis and the base's, acos(cos phi cos theta)
                     for R = Rz(psi) Ry(theta) Rx(phi)) or turned more than max_yaw about z (|psi|); planar,
                     |phi| above max_yaw. Both below [vision] max_angle (refused otherwise: a pose beyond
                     max_angle is refused by the vision checks and would end in vision_timeout, not here), and
                     max_tilt below the ZYX singularity at theta = +-pi/2 (|theta| <= tilt; the estimator refuses
                     frames within SINGULAR_MARGIN of it)
  workspace          the tension solver found the wrench infeasible (pose outside the wrench-closure workspace or
                     tensions beyond bounds) for infeasible_cycles cycles in a row
  bus_off            a CAN bus reported bus-off (error frame)
  drive_fault        a drive reported a fault (statusword / heartbeat error)
  drive_state        an armed drive left OPERATION ENABLED (CiA 402) / closed loop (ODrive) on its own, fault bit
                     or not: the first statusword / heartbeat that says so
  nmt_state          an armed drive's heartbeat says an NMT state other than OPERATIONAL (boot-up included):
                     a drive in NMT STOPPED ignores the torque frames
  emcy               an armed drive sent an EMCY frame (error code != 0)
  exception          an exception inside a cycle (logged with its traceback), or a non-finite command
  overruns           overrun_limit deadline misses in a row
  bad_frames         more than bad_frame_limit malformed, wrong-DLC or unknown-identifier frames (and malformed
                     vision packets) within bad_frame_window seconds; fewer are counted, dropped and tolerated
  watchdog           the loop's heartbeat stopped (checked by the service)
Readings are checked before any of this (docs/architecture.md, "Input checks"): an implausible reading is
counted and treated as missing, so the timeouts above act on a sensor that only sends implausible ones.
The fault is latched with its reason and the cycle it was detected on; detection happens on the first cycle at
which the limit is exceeded, so the bound from the condition to the safe command is limit + one period.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from cdpr_rt.estimation.estimator import SINGULAR_MARGIN
from cdpr_rt.safety.events import EventLog

#: the default max_tilt is 0.8 x [vision] max_angle, at most this (rad): below pi/2 - SINGULAR_MARGIN
TILT_CAP = 1.4


class State(enum.IntEnum):
    CONFIGURED = 0
    ARMING = 1
    RUNNING = 2
    STOPPING = 3
    STOPPED = 4
    FAULT = 5


@dataclass
class SafetyConfig:
    vision_timeout: float = 0.05
    loadcell_timeout: float = 0.01
    drive_timeout: float = 0.01
    tension_floor: float = 0.5
    tension_ceiling: float = 400.0
    tension_cycles: int = 20
    saturation_time: float = 0.2
    max_error: float = 0.3
    infeasible_cycles: int = 50
    overrun_limit: int = 10
    bad_frame_limit: int = 50
    bad_frame_window: float = 1.0
    fault_action: str = "hold"  # "hold": keep the last pretension open loop, then disable; "zero": 0 torque
    hold_time: float = 0.5  # s of hold before the drives are disabled after a fault
    stop_hold_time: float = 0.3  # graceful stop: hold, then ramp down over ramp_time, then disable
    ramp_time: float = 1.0
    arm_ramp_time: float = 1.0  # ramp to pretension
    sensor_wait: float = 0.8  # SYNC-triggered load cells: wait at most this fraction of the period
    # past the deadline for the answer (and never into the next SYNC: Runtime.wait_limit)
    max_winch_speed: float = 50.0  # rad/s at the pulley: a drive's feedback beyond it is not a reading
    max_tilt: float = 0.8 * math.pi / 2  # rad from level (spatial)
    max_yaw: float = 0.8 * math.pi / 2  # rad about z: |psi| (spatial), |phi| (planar)
    # a running robot that stays still while asked to move (cdpr_rt/safety/stall.py); stall_time 0: off
    stall_time: float = 1.0
    stall_motion: float = 0.002  # m of cable and m/rad of pose: less over stall_time is still
    stall_path: float = 0.01  # m/rad the desired pose moves in stall_time: asked to move
    stall_error: float = 0.05  # m/rad of tracking error: asked to move

    @classmethod
    def from_section(
        cls,
        sec,
        t_max: float,
        *,
        winch_speed: float | None = None,
        tension_range: float | None = None,
        max_angle: float = math.pi / 2,
    ) -> SafetyConfig:
        """``winch_speed``: the default of max_winch_speed (the rig's: from its trajectory limits);
        ``tension_range``: the highest tension the load cells measure. The default tension_ceiling is
        1.3 t_max, but never above 0.95 of that range (a ceiling the load cells cannot report never trips); a
        tension_ceiling given above the range is refused. ``max_angle``: the rig's [vision] max_angle; the
        defaults of max_tilt (at most TILT_CAP) and max_yaw are 0.8 of it, and a limit at or above it is
        refused (the vision checks refuse such a pose first: the limit could never trip)."""
        d = cls()
        tilt = sec.number("max_tilt", min(0.8 * max_angle, TILT_CAP), positive=True)
        yaw = sec.number("max_yaw", 0.8 * max_angle, positive=True)
        for key, v in (("max_tilt", tilt), ("max_yaw", yaw)):
            if sec.has(key) and v >= max_angle:
                raise sec._err(
                    key,
                    f"{v} rad is not below [vision] max_angle ({max_angle:.4g} rad): the vision checks refuse "
                    f"such a pose first, so it could never trip",
                )
        if tilt >= math.pi / 2 - SINGULAR_MARGIN:
            raise sec._err(
                "max_tilt",
                f"{tilt} rad is not below pi/2 - {SINGULAR_MARGIN} rad: the ZYX Euler angles are singular at "
                f"theta = +-pi/2",
            )
        ceiling = 1.3 * t_max
        if tension_range is not None and math.isfinite(tension_range):
            ceiling = min(ceiling, 0.95 * tension_range)
        if tension_range is not None and sec.has("tension_ceiling") and math.isfinite(tension_range):
            v = sec.number("tension_ceiling", ceiling, positive=True)
            if v >= tension_range:
                raise sec._err(
                    "tension_ceiling",
                    f"{v} N is not below the load cells' range ({tension_range:.2f} N): it could never trip",
                )
        return cls(
            vision_timeout=sec.number("vision_timeout", d.vision_timeout, positive=True),
            loadcell_timeout=sec.number("loadcell_timeout", d.loadcell_timeout, positive=True),
            drive_timeout=sec.number("drive_timeout", d.drive_timeout, positive=True),
            tension_floor=sec.number("tension_floor", d.tension_floor, min=0.0),
            tension_ceiling=sec.number("tension_ceiling", ceiling, positive=True),
            tension_cycles=sec.integer("tension_cycles", d.tension_cycles, min=1),
            saturation_time=sec.number("saturation_time", d.saturation_time, positive=True),
            max_error=sec.number("max_error", d.max_error, positive=True),
            infeasible_cycles=sec.integer("infeasible_cycles", d.infeasible_cycles, min=1),
            overrun_limit=sec.integer("overrun_limit", d.overrun_limit, min=1),
            bad_frame_limit=sec.integer("bad_frame_limit", d.bad_frame_limit, min=0),
            bad_frame_window=sec.number("bad_frame_window", d.bad_frame_window, positive=True),
            fault_action=sec.string("fault_action", d.fault_action, choices={"hold", "zero"}),
            hold_time=sec.number("hold_time", d.hold_time, min=0.0),
            stop_hold_time=sec.number("stop_hold_time", d.stop_hold_time, min=0.0),
            ramp_time=sec.number("ramp_time", d.ramp_time, positive=True),
            arm_ramp_time=sec.number("arm_ramp_time", d.arm_ramp_time, positive=True),
            sensor_wait=sec.number("sensor_wait", d.sensor_wait, min=0.0, max=0.9),
            max_winch_speed=sec.number("max_winch_speed", winch_speed or d.max_winch_speed, positive=True),
            max_tilt=tilt,
            max_yaw=yaw,
            stall_time=sec.number("stall_time", d.stall_time, min=0.0),
            stall_motion=sec.number("stall_motion", d.stall_motion, positive=True),
            stall_path=sec.number("stall_path", d.stall_path, positive=True),
            stall_error=sec.number("stall_error", d.stall_error, positive=True),
        )


@dataclass
class Fault:
    trigger: str
    reason: str
    cycle: int
    t: float

    def as_dict(self):
        return {"trigger": self.trigger, "reason": self.reason, "cycle": self.cycle, "t": round(self.t, 6)}


class Supervisor:
    EVENTS_MAX = 256  # events kept (state changes and faults: a handful a run); older ones are counted

    def __init__(self, cfg: SafetyConfig, period: float):
        self.cfg = cfg
        self.T = period
        self._cos_tilt = math.cos(cfg.max_tilt)  # tilt > max_tilt <=> cos(phi) cos(theta) < this
        self.reset()

    def reset(self):
        self.state = State.CONFIGURED
        self.fault: Fault | None = None
        # (t, kind, text), for telemetry / logs: the last EVENTS_MAX, with .total and .dropped counts
        self.events = EventLog(self.EVENTS_MAX)
        self._low = 0
        self._high = 0
        self._infeasible = 0
        self._sat_cycles = 0
        self._overruns_row = 0
        self._bad_base = None
        self._bad_t0 = 0.0
        self._bucket = 0.0
        self.counts: dict[str, int] = {}

    def transition(self, state: State, t: float, why: str = ""):
        if state != self.state:
            self.events.append(
                (t, "state", f"{self.state.name.lower()} -> {state.name.lower()}" + (f": {why}" if why else ""))
            )
            self.state = state

    def trip(self, trigger: str, reason: str, cycle: int, t: float) -> Fault:
        if self.fault is None:
            self.fault = Fault(trigger, reason, cycle, t)
            self.events.append((t, "fault", f"{trigger}: {reason}"))
            self.counts[trigger] = self.counts.get(trigger, 0) + 1
            self.transition(State.FAULT, t, trigger)
        return self.fault

    def attitude_fault(self, pose) -> str | None:
        """Why the orientation of ``pose`` is beyond the limits (None: within them)."""
        c = self.cfg
        if len(pose) == 6:
            phi, theta, psi = pose[3], pose[4], pose[5]
            if math.cos(phi) * math.cos(theta) < self._cos_tilt:
                tilt = math.acos(max(-1.0, min(1.0, math.cos(phi) * math.cos(theta))))
                near = (
                    f"; pitch within {math.pi / 2 - abs(theta):.3f} rad of the ZYX singularity at +-pi/2"
                    if abs(theta) > 0.9 * math.pi / 2
                    else ""
                )
                return (
                    f"platform tilted {tilt:.3f} rad ({math.degrees(tilt):.1f} deg) from level (roll {phi:.3f}, "
                    f"pitch {theta:.3f} rad), limit max_tilt {c.max_tilt:.3f} rad "
                    f"({math.degrees(c.max_tilt):.1f} deg){near}"
                )
            yaw, name = psi, "yaw psi"
        elif len(pose) == 3:
            yaw, name = pose[2], "phi"
        else:
            return None
        if abs(yaw) > c.max_yaw:
            return (
                f"platform turned {yaw:.3f} rad ({math.degrees(yaw):.1f} deg) about z ({name}), limit max_yaw "
                f"{c.max_yaw:.3f} rad ({math.degrees(c.max_yaw):.1f} deg)"
            )
        return None

    def check(
        self,
        *,
        cycle: int,
        t: float,
        vision_age: float | None,
        loadcell_age: float,
        drive_age: float,
        tension_min: float,
        tension_max: float,
        n_saturated: int,
        error_norm: float | None,
        feasible: bool,
        bus_off: str | None,
        drive_fault: str | None,
        overrun: bool,
        bad_frames: int = 0,
        device_fault: tuple[str, str] | None = None,
        pose=None,
        stall: str | None = None,
    ) -> Fault | None:
        """Evaluate every trigger for this cycle; returns the (latched) fault or None. ``pose``: the estimated
        pose (3 or 6 numbers; None before the first one) for the attitude limits. ``stall``: the reason
        :class:`cdpr_rt.safety.stall.StallCheck` gave this cycle, if any."""
        if self.fault is not None:
            return self.fault
        c = self.cfg
        self._overruns_row = self._overruns_row + 1 if overrun else 0
        if bus_off:
            return self.trip("bus_off", f"bus {bus_off} is bus-off", cycle, t)
        if drive_fault:
            return self.trip("drive_fault", drive_fault, cycle, t)
        if device_fault is not None:
            return self.trip(device_fault[0], device_fault[1], cycle, t)
        if loadcell_age > c.loadcell_timeout:
            return self.trip(
                "loadcell_timeout",
                f"no load-cell frame for {loadcell_age * 1e3:.1f} ms (limit {c.loadcell_timeout * 1e3:.1f} ms)",
                cycle,
                t,
            )
        if drive_age > c.drive_timeout:
            return self.trip(
                "drive_timeout",
                f"no drive feedback for {drive_age * 1e3:.1f} ms (limit {c.drive_timeout * 1e3:.1f} ms)",
                cycle,
                t,
            )
        if vision_age is not None and vision_age > c.vision_timeout:
            return self.trip(
                "vision_timeout",
                f"no vision frame for {vision_age * 1e3:.1f} ms (limit {c.vision_timeout * 1e3:.1f} ms)",
                cycle,
                t,
            )
        self._low = self._low + 1 if tension_min < c.tension_floor else 0
        self._high = self._high + 1 if tension_max > c.tension_ceiling else 0
        if self._low >= c.tension_cycles:
            return self.trip(
                "tension_low",
                f"a cable tension {tension_min:.1f} N below {c.tension_floor} N for {self._low} cycles (slack cable)",
                cycle,
                t,
            )
        if self._high >= c.tension_cycles:
            return self.trip(
                "tension_high",
                f"a cable tension {tension_max:.1f} N above {c.tension_ceiling} N for {self._high} cycles",
                cycle,
                t,
            )
        self._sat_cycles = self._sat_cycles + 1 if n_saturated else 0
        if self._sat_cycles * self.T >= c.saturation_time:
            return self.trip(
                "saturation",
                f"{n_saturated} motor(s) at the torque limit for {self._sat_cycles * self.T:.3f} s",
                cycle,
                t,
            )
        if stall is not None:
            return self.trip("stall", stall, cycle, t)
        if error_norm is not None and error_norm > c.max_error:
            return self.trip("tracking_error", f"tracking error {error_norm:.3f} above {c.max_error}", cycle, t)
        if pose is not None:
            why = self.attitude_fault(pose)
            if why is not None:
                return self.trip("attitude", why, cycle, t)
        self._infeasible = 0 if feasible else self._infeasible + 1
        if self._infeasible >= c.infeasible_cycles:
            return self.trip(
                "workspace",
                f"wrench infeasible for {self._infeasible} cycles: pose outside the "
                f"wrench-closure workspace or tensions beyond bounds",
                cycle,
                t,
            )
        # leaky bucket: each bad frame adds one, the bucket drains at limit / window per second, so bursts of up
        # to `limit` and a sustained rate below limit / window are tolerated (counted), more trips
        if self._bad_base is None:
            self._bad_base, self._bad_t0, self._bucket = bad_frames, t, 0.0
        new = bad_frames - self._bad_base
        self._bucket = max(0.0, self._bucket + new - (t - self._bad_t0) * c.bad_frame_limit / c.bad_frame_window)
        self._bad_base, self._bad_t0 = bad_frames, t
        if self._bucket > c.bad_frame_limit:
            return self.trip(
                "bad_frames",
                f"malformed / wrong-DLC / unknown-id frames above {c.bad_frame_limit} "
                f"per {c.bad_frame_window} s ({bad_frames} dropped in all)",
                cycle,
                t,
            )
        if self._overruns_row >= c.overrun_limit:
            return self.trip("overruns", f"{self._overruns_row} deadline misses in a row", cycle, t)
        return None
