"""One control cycle of the loop, as its phases, in the order they run:

  wait       real time: sleep to the absolute deadline t0 + k T (an overrun is counted and the loop skips to
             the next deadline, never running two cycles back to back); lockstep: block until the simulated
             robot's load-cell frame of this cycle has arrived, at most lockstep_timeout (a cycle whose frame does
             not come runs on without it: the supervisor then sees the silence on the simulated clock,
             docs/sim_robot.md "Faults in lockstep"). With a SYNC-triggered amplifier the SYNC goes out here
             when it was not sent ahead.
  drain      every bus without blocking (FrameRouter): load cells, drive feedback, error frames  (read)
  sense      the vision socket or mailbox, the estimator's update and prediction of q, qdot  (read)
  control    the part of the law that needs no tension (Controller.prepare: trajectory, outer loop, tension
             distribution); then, with a SYNC-triggered amplifier, the bounded wait for this cycle's answer
             (update)
  act        this cycle's torque by the safe-action state machine (cdpr_rt.safety.safe_action): the inner loop
             on the measured tensions (Controller.finish), the pretension ramp, a hold, a ramp or zero; then
             the send (torque frames + SYNC)  (write). Only the inner loop and the send lie between the
             load-cell frame and the torque frames (the sensor-to-command latency).
  supervise  the running figures (error, tension extremes, the figures' record), the end of the trajectory,
             the stall check (cdpr_rt.safety.stall) and the supervisor's checks; on a fault the safe command
             starts on the next cycle  (error)
  record     one telemetry sample into the preallocated ring (the telemetry thread publishes it), the cycle's
             statistics, the events
  sync_ahead real time, SYNC-triggered amplifier: the next cycle's SYNC, ahead of its deadline by the round trip
             less the time the cycle takes to be ready for the tensions

The cycle never lets an exception out: an unexpected exception is a fault ("exception") and the safe sequence
runs (:meth:`Cycle.on_exception`); every command passes the drivers' clamp to the drive limit.

The split follows Pinocchio's Model / Data: :class:`Cycle` holds what a run does not change (the runtime's
parts, the rig's constants), :class:`CycleData` the run's preallocated buffers and running figures.
"""

from __future__ import annotations

import math
import time
import traceback
from dataclasses import dataclass, field

import numpy as np

from cdpr_rt.control.inner import gearbox_friction
from cdpr_rt.safety import safe_action as sa_mod
from cdpr_rt.safety.safe_action import Mode, Phase, SafeAction
from cdpr_rt.safety.stall import StallCheck
from cdpr_rt.safety.supervisor import State
from cdpr_rt.system.rtsched import wait_until


class HoldTrajectory:
    """Constant pose (graceful stop and hold)."""

    def __init__(self, q):
        self.q = np.array(q, float)
        self.duration = math.inf

    def sample(self, t, q, qd, qdd):
        q[:] = self.q
        qd[:] = 0.0
        qdd[:] = 0.0


@dataclass
class CycleStats:
    capacity: int
    compute_us: np.ndarray = field(init=False)
    late_us: np.ndarray = field(init=False)
    s2c_us: np.ndarray = field(init=False)
    n: int = 0

    PHASES = ("lc_wait", "drain", "sensors_control", "send", "supervise")

    def __post_init__(self):
        # np.full writes every page now: np.zeros leaves them to be faulted in over the first capacity cycles
        self.compute_us = np.full(self.capacity, 0.0, np.float32)
        self.late_us = np.full(self.capacity, 0.0, np.float32)
        self.s2c_us = np.full(self.capacity, np.nan, np.float32)
        # per-cycle phase times (us), so that a p99 can be attributed to a phase
        self.phase = np.full((self.capacity, len(self.PHASES)), 0.0, np.float32)

    def add(self, compute, late, s2c, wait=0.0, drain=0.0, control=0.0, send=0.0, supervise=0.0):
        i = self.n % self.capacity
        self.compute_us[i] = compute
        self.late_us[i] = late
        self.s2c_us[i] = s2c
        ph = self.phase[i]
        ph[0] = wait
        ph[1] = drain
        ph[2] = control
        ph[3] = send
        ph[4] = supervise
        self.n += 1

    def phase_summary(self) -> dict:
        """{phase: {"median_us", "p99_us", "max_us"}} over the recorded cycles."""
        m = min(self.n, self.capacity)
        if m == 0:
            return {}
        pc = np.percentile(self.phase[:m], [50, 99, 100], axis=0)
        return {
            name: {
                "median_us": round(float(pc[0, j]), 1),
                "p99_us": round(float(pc[1, j]), 1),
                "max_us": round(float(pc[2, j]), 1),
            }
            for j, name in enumerate(self.PHASES)
        }

    def phase_means(self) -> dict:
        """Mean time per compute phase (us) over the recorded cycles (the load-cell wait is not compute)."""
        m = min(self.n, self.capacity)
        mean = self.phase[:m].mean(axis=0) if m else np.zeros(len(self.PHASES))
        return {name: round(float(mean[j]), 1) for j, name in enumerate(self.PHASES) if name != "lc_wait"}

    def recent_p99(self, n: int = 1000) -> float:
        """p99 of the last n cycles' compute time: cheap enough for a status line called from the loop."""
        m = min(self.n, self.capacity, n)
        if m == 0:
            return 0.0
        i = self.n % self.capacity
        a = self.compute_us[i - m : i] if i >= m else np.concatenate((self.compute_us[i - m :], self.compute_us[:i]))
        return float(np.percentile(a, 99))

    def summary(self) -> dict:
        m = min(self.n, self.capacity)
        if m == 0:
            return {}
        c, la, s = self.compute_us[:m], self.late_us[:m], self.s2c_us[:m]
        s = s[np.isfinite(s)]

        def pct(a, p):
            return round(float(np.percentile(a, p)), 1) if a.size else None

        return {
            "cycle_median_us": pct(c, 50),
            "cycle_p99_us": pct(c, 99),
            "cycle_max_us": pct(c, 100),
            "wake_late_median_us": pct(la, 50),
            "wake_late_p99_us": pct(la, 99),
            "wake_late_max_us": pct(la, 100),
            "sensor_to_cmd_median_us": pct(s, 50),
            "sensor_to_cmd_p99_us": pct(s, 99),
            "sensor_to_cmd_max_us": pct(s, 100),
        }


class CycleData:
    """The run's work buffers (allocated once) and running figures; the per-cycle scratch values the phases
    hand each other (times, the state the cycle started in, the measured tensions)."""

    __slots__ = (
        # buffers
        "q",
        "qdot",
        "e",
        "tau_cmd",
        "tau_hold",
        "tau_pre",
        # the run
        "run_t0",
        "t_first",
        "en",
        "e2_sum",
        "e2_n",
        "npos",
        "p2_sum",
        "tmin_seen",
        "tmax_seen",
        "misses",
        "overruns_total",
        "next_deadline",
        "lc_frames_seen",
        "last_status",
        "rounds",
        "lc_missing",
        "ev_seen",
        "sync_seen",
        "exc_logged",
        "notices_seen",
        "t_start_wall",
        # this cycle
        "t",
        "state",
        "tr",
        "tau_meas",
        "omega",
        "j_ready",
        "tl",
        "late_us",
        "wait_us",
        "overrun",
        "s2c",
        "c0",
        "c1",
        "c2",
        "c3",
        "cw",
        "cw_end",
    )

    def __init__(self, n: int, dof: int):
        self.q = np.zeros(dof)
        self.qdot = np.zeros(dof)
        self.e = np.zeros(dof)
        self.tau_cmd = np.zeros(n)
        self.tau_hold = np.zeros(n)  # the last command that passed every check of its cycle: what a fault holds
        self.tau_pre = None  # the pretension (N), once the first pose is known
        self.run_t0 = None
        self.t_first = None
        self.en = 0.0  # |e|, recomputed wherever e changes (a running cycle)
        self.e2_sum, self.e2_n = 0.0, 0
        self.npos = 2 if dof == 3 else 3  # the position part of e: x, y (planar) or x, y, z
        self.p2_sum = 0.0  # sum of |e_position|^2 over the 10-30 s window
        self.tmin_seen, self.tmax_seen = math.inf, -math.inf
        self.misses = 0
        self.overruns_total = 0
        self.next_deadline = 0.0
        self.lc_frames_seen = 0
        self.last_status = 0.0
        self.rounds = 1  # lockstep: robot rounds the last cycle's command was sent for (lockstep_stall)
        self.lc_missing = False  # lockstep: the last cycle's wait found no load-cell frame
        self.ev_seen = 0
        self.sync_seen = None  # answered-SYNC count when this cycle's SYNC was sent ahead (None: not sent)
        self.exc_logged = False
        self.notices_seen = 0
        self.t_start_wall = 0.0
        self.t = 0.0
        self.state = State.ARMING
        self.tr = 0.0
        self.tau_meas = None
        self.omega = None
        self.j_ready = False
        self.tl = None
        self.late_us = self.wait_us = 0.0
        self.overrun = False
        self.s2c = math.nan
        self.c0 = self.c1 = self.c2 = self.c3 = self.cw = self.cw_end = 0.0


# enum members as module constants: a member lookup on an Enum class costs more than the comparison
_ARMING, _RUNNING, _STOPPING, _STOPPED, _FAULT = State.ARMING, State.RUNNING, State.STOPPING, State.STOPPED, State.FAULT
_LAW, _HELD, _PRETENSION = Mode.LAW, Mode.HELD, Mode.PRETENSION
_HOLDING, _QUICK_STOP, _DISABLED = Phase.HOLDING, Phase.QUICK_STOP, Phase.DISABLED
_clock = time.perf_counter
_isfinite = math.isfinite


class Cycle:
    """The phases of one cycle of ``rt`` (a configured, armed :class:`cdpr_rt.runtime.loop.Runtime`)."""

    def __init__(self, rt):
        self.rt = rt
        rig = rt.rig
        self.T = rt.T
        self.lockstep = rt.lockstep
        self.sup = rt.supervisor
        self.ctrl = rt.controller
        self.lc, self.drives, self.router, self.est = rt.loadcells, rt.drives, rt.router, rt.estimator
        self.stamped = rt._lc
        self.safety = rt.safety
        self.rp = rig.actuator["pulley_radius"]
        self.cv, self.cc, self.ck = (
            rig.actuator["comp_viscous"],
            rig.actuator["comp_coulomb"],
            rig.actuator["friction_tanh"],
        )
        self.enc_velocity = rt.velocity_source == "encoders"
        self.geom = rig.geometry
        self.lc_per_round = self.stamped.per_sync  # frames of one load-cell sample: one per message
        self.safe = SafeAction.from_safety(rig.n, rt.safety, rt.brakes)
        self.stall = StallCheck.from_safety(rt.safety, self.rp)  # a robot that does not move (supervise)
        self.record_ = rt.record
        self.record_.reset()
        rs = self.record_.arrays
        self.rs = (
            rs["t"],
            rs["q"],
            rs["q_des"],
            rs["e_norm"],
            rs["tau_meas"],
            rs["tau_des"],
            rs["theta_hat"],
            rs["delta_hat"],
        )
        self.d = d = CycleData(rig.n, rig.dof)
        d.t_start_wall = time.monotonic()
        d.next_deadline = time.monotonic() + self.T
        d.lc_frames_seen = self.stamped.frames
        d.last_status = time.monotonic()

    # ---- wait ----------------------------------------------------------------------------------------------
    def wait(self) -> None:
        rt, d = self.rt, self.d
        d.late_us = 0.0
        d.wait_us = 0.0
        d.overrun = False
        if self.lockstep:
            # cycle 0 uses the t = 0 round's reply, received while enabling; a later cycle waits for the
            # load-cell frames of every one of its command's rounds (each round ends with one sample: a frame
            # per load-cell message), so that every cell is this round's
            if rt._k > 0:
                wait = rt.lockstep_miss_wait if d.lc_missing else rt.lockstep_timeout
                d.lc_missing = not rt._wait_loadcells(d.lc_frames_seen, wait, n=d.rounds * self.lc_per_round)
                if d.lc_missing:
                    rt.lockstep_misses += 1
            if d.rounds > 1:
                # a stalled cycle (lockstep_stall): the rounds it held its command for are missed cycles
                skipped = d.rounds - 1
                d.misses += skipped
                d.overrun = True
                rt._k += skipped
            d.rounds = 1
        else:
            T = self.T
            next_deadline = d.next_deadline
            now = wait_until(next_deadline)
            d.late_us = (now - next_deadline) * 1e6
            if now - next_deadline > T:
                skipped = int((now - next_deadline) // T)
                d.misses += skipped
                d.overrun = True
                next_deadline += skipped * T
                rt._k += skipped
            d.next_deadline = next_deadline + T
            if rt._sensor_sync is not None and d.sync_seen is None:
                # this cycle's SYNC normally went out `sync_lead` before the deadline at the end of the
                # previous cycle; with no lead (or on the first cycle) it goes now. Its answer is waited for
                # in the control phase, after the part of the cycle that needs no tensions.
                d.sync_seen = rt._send_sensor_sync()
        d.c0 = d.c1 = d.c2 = d.c3 = d.cw = d.cw_end = _clock()
        d.t = t = rt.now()
        if d.t_first is None:
            d.t_first = t

    # ---- read ----------------------------------------------------------------------------------------------
    def drain(self) -> None:
        d = self.d
        self.router.drain(d.t)
        d.c1 = _clock()

    def sense(self) -> None:
        rt, d, est = self.rt, self.d, self.est
        t = d.t
        if rt.vision_poller is not None:
            rt.vision_poller.poll(t)
        p = rt.mailbox.take()
        if p is not None:
            est.update(p.capture_time, p.pose, t)
        omega = d.omega = self.drives.omega
        d.j_ready = False  # ctrl.J holds J at this cycle's q
        if est.initialised:
            q = d.q
            _, qde = est.predict(t, q)
            if self.enc_velocity:
                # ldot = -r_p omega (omega > 0 winds the cable in), as a list: cheaper than a numpy call here
                rp = self.rp
                ldot = [-rp * w for w in omega.tolist()]
                # J at q into the controller's own array: its step() this cycle reuses it (J_ready)
                geom = self.geom
                geom.velocity_from_length_rates(q, ldot, J=geom.structure_matrix(q, out=self.ctrl.J), out=d.qdot)
                d.j_ready = True
            else:
                d.qdot[:] = qde

    # ---- update --------------------------------------------------------------------------------------------
    def control(self) -> None:
        rt, d, ctrl = self.rt, self.d, self.ctrl
        t = d.t
        d.state = state = self.sup.state
        if state is _RUNNING:
            if rt.commands is not None:
                cmd = rt.commands.poll()
                if cmd is not None and rt._handle_command(cmd, t, d.q):
                    # the trajectory starts now; the loops keep the state they built while holding
                    # (a reset would re-seed RISE's e_tau(0) and theta_hat mid-run: a torque step)
                    d.run_t0 = t
            d.tr = tr = t - d.run_t0
            ctrl.prepare(tr, d.q, d.qdot, self.T, J_ready=d.j_ready)
        elif state is _STOPPING and self.safe.phase is _HOLDING:
            ctrl.prepare(t - d.run_t0, d.q, d.qdot, self.T, J_ready=d.j_ready)
        # the load cells: this cycle's SYNC answer (real time), waited for only now, so that between that frame
        # and the torque frames lie just the inner loop and the send
        stamped = self.stamped
        d.cw = cw = _clock()
        sync_seen = d.sync_seen
        if sync_seen is not None:
            T = self.T
            # how far past its deadline this cycle is ready for the tensions: the SYNC lead aims the answer
            # at this point (sync_ahead)
            rt._ready.push(time.monotonic() - (d.next_deadline - T))
            budget = d.next_deadline - T + rt.wait_limit() - time.monotonic()
            if stamped.answers == sync_seen and (budget <= 0 or not rt._wait_loadcells(sync_seen, budget, True)):
                # (an answer that comes later is used by the next cycle: its sensor-to-command time shows the age)
                rt.sensor_wait_timeouts += 1
            d.sync_seen = None
            d.cw_end = cw_end = _clock()
            d.wait_us = (cw_end - cw) * 1e6
        if stamped.frames == d.lc_frames_seen and rt._k > 0:
            rt.loadcell_stale += 1
        d.lc_frames_seen = stamped.frames
        d.tau_meas = self.lc.tension

    # ---- write ---------------------------------------------------------------------------------------------
    def act(self) -> bool:
        """This cycle's torque into tau_cmd and, unless the run ends first, the send. True: the run ends now
        (the drives are disabled without sending this command)."""
        rt, d, sup, safe = self.rt, self.d, self.sup, self.safe
        t, state, tau_cmd = d.t, d.state, d.tau_cmd
        fast = rt._fast_stop
        if state is _FAULT:
            if self.fault_command(t):
                return True
        else:
            if state is _ARMING and d.tau_pre is None and self.est.initialised and not fast:
                # bumpless start: pretension = the tensions the controller will ask for at t = 0 (holding the
                # present pose when a command channel decides when to start)
                ctrl = self.ctrl
                if rt.commands is not None:
                    ctrl.trajectory = HoldTrajectory(d.q)
                ctrl.step(0.0, d.q, d.qdot, d.tau_meas, d.omega, self.T, J_ready=d.j_ready)
                d.tau_pre = ctrl.tau_d.copy()
                ctrl.reset()
                safe.pose_known(t)
            mode = safe.step(t, fast)
            if mode is _LAW:
                tau_cmd[:] = self.ctrl.finish(d.tau_meas, d.omega, self.T)
            elif mode is _HELD:
                np.multiply(safe.held, safe.scale, out=tau_cmd)
            elif mode is _PRETENSION:
                tau_cmd[:] = self.rp * safe.scale * d.tau_pre + gearbox_friction(d.omega, self.cv, self.cc, self.ck)
            else:
                tau_cmd[:] = 0.0
            if safe.transition is not None:
                if self._arm_or_stop(t, safe.transition):
                    return True
        # ---- send
        if not all(map(_isfinite, tau_cmd.tolist())):
            tau_cmd[:] = 0.0
            sup.trip("exception", "non-finite torque command", rt._k, t)
        d.c2 = _clock()
        rt._send_cycle(tau_cmd)
        if rt.lockstep_stall is not None and self.lockstep:
            stall = int(rt.lockstep_stall(rt._k))
            for _ in range(max(0, stall)):
                rt._send_cycle(tau_cmd)  # the drives hold it: one more period per round
            d.rounds = 1 + max(0, stall)
        d.c3 = _clock()
        stamp = self.stamped.stamp
        d.s2c = (time.time() - stamp) * 1e6 if stamp else math.nan
        return False

    def _arm_or_stop(self, t: float, tr: str) -> bool:
        """The loop's side of a safe-action transition outside a fault; True: the run ends now."""
        rt, d, sup, safe = self.rt, self.d, self.sup, self.safe
        if tr == sa_mod.PRETENSION_REACHED:
            self.ctrl.reset()
            d.run_t0 = t
            self.stall.reset(t)  # the stall check's first window counts from here
            if rt.commands is not None:
                rt.holding = True
            sup.transition(State.RUNNING, t, "pretension reached")
            rt.log(
                f"pretension reached (tensions {np.array2string(d.tau_meas, precision=1)} N); "
                f"running {rt.duration:.0f} s"
            )
        elif tr == sa_mod.ARM_TIMEOUT:
            sup.trip("vision_timeout", "no vision pose within 2 s of arming", rt._k, t)
        elif tr == sa_mod.HOLD_DONE:
            safe.hold_from(d.tau_cmd)
        elif tr == sa_mod.BRAKES_TAKE:  # disabled holding the pose: the brakes take the load
            safe.hold_from(d.tau_cmd)
            sup.transition(State.STOPPED, t, "held, the brakes take the load")
        elif tr == sa_mod.RAMPED_DOWN:
            sup.transition(State.STOPPED, t, "ramped down")
        elif tr == sa_mod.FAST_STOP:
            if d.state is _STOPPING:
                sup.transition(State.STOPPED, t, "fast stop: the rest of the hold and the ramp skipped")
            return True
        return False

    def fault_command(self, t: float) -> bool:
        """The fault state's command into tau_cmd (hold, then ramp down, or zero); True when it is done and the
        drives are to be disabled. Reads nothing the cycle measured, so it runs even when the rest of the cycle
        raises."""
        rt, d, safe, drives = self.rt, self.d, self.safe, self.drives
        if not safe.faulted:
            f = self.sup.fault
            rt.log(
                f"FAULT {f.trigger} at t = {f.t:.3f} s (cycle {f.cycle}): {f.reason}; "
                f"safe action: {self.safety.fault_action}"
            )
            safe.fault(t, d.tau_hold)
            if safe.phase is _QUICK_STOP:
                try:
                    drives.quick_stop(rt.buses)
                except Exception:  # noqa: BLE001
                    pass
        # a drive whose heartbeat says NMT STOPPED (or PRE-OPERATIONAL, boot-up) ignores the torque frames:
        # NMT start, so that the hold, the ramp and the disable reach it (once per such heartbeat)
        try:
            started = drives.start_stopped_nodes(rt.buses)
        except Exception:  # noqa: BLE001
            started = None
        if started:
            rt.log(
                "NMT start sent to the drive(s) of cable(s) "
                + ", ".join(str(i + 1) for i in started)
                + " (heartbeat not OPERATIONAL): the hold and the disable reach them"
            )
        # the drives run their own quick stop: zero torque (and SYNC) until none reports its power stage on
        powered = any(drives.powered()) if safe.phase is _QUICK_STOP else True
        mode = safe.step(t, rt._fast_stop, powered)
        if mode is _HELD:
            np.multiply(safe.held, safe.scale, out=d.tau_cmd)
        else:
            d.tau_cmd[:] = 0.0
        return safe.phase is _DISABLED

    # ---- error ---------------------------------------------------------------------------------------------
    def supervise(self) -> None:
        rt, d, sup, ctrl = self.rt, self.d, self.sup, self.ctrl
        t, state, tau_meas = d.t, d.state, d.tau_meas
        stall = None
        if state is _RUNNING:
            # what of a running cycle can wait until its torques are out
            tr = d.tr
            e = d.e
            np.subtract(d.q, ctrl.qd, out=e)
            el = e.tolist()
            d.en = en = math.hypot(*el)  # (e @ e: a numpy matmul call, more time)
            if rt._k % 10 == 0:  # the stall check samples every 10th cycle: a 1 s window needs no more
                stall = self.stall.update(t, d.q.tolist(), ctrl.qd.tolist(), d.omega.tolist(), en)
            if 10.0 <= tr <= 30.0:
                d.e2_sum += en * en
                d.e2_n += 1
                ep = math.hypot(*el[: d.npos])
                d.p2_sum += ep * ep
            d.tl = tl = tau_meas.tolist()  # list reductions: cheaper than numpy calls on 4 elements
            d.tmin_seen = min(d.tmin_seen, min(tl))
            d.tmax_seen = max(d.tmax_seen, max(tl))
            record = self.record_
            k = rt._k
            if k % record.every == 0:
                i = record.slot(k)  # preallocated rows: no allocation per sample
                rs_t, rs_q, rs_qd, rs_e, rs_tm, rs_td, rs_th, rs_dh = self.rs
                rs_t[i] = tr
                rs_q[i] = d.q
                rs_qd[i] = ctrl.qd
                rs_e[i] = en
                rs_tm[i] = tau_meas
                rs_td[i] = ctrl.tau_d
                rs_th[i] = ctrl.outer.theta_hat
                rs_dh[i] = ctrl.outer.delta_hat
            if (tr >= rt.duration and not rt.holding) or rt._stop_requested:
                why = rt._stop_reason or f"trajectory done ({rt.duration:.0f} s)"
                sup.transition(State.STOPPING, t, why)
                ctrl.trajectory = HoldTrajectory(ctrl.qd)
                self.safe.stop(t)
        sst = sup.state
        if sst is _RUNNING or sst is _ARMING or sst is _STOPPING:
            # (plain-list reductions of the 4-element arrays: each numpy call costs more than the check)
            router, drives = self.router, self.drives
            bus_off = None
            if True in router.bus_off.values():
                bus_off = next(b for b, v in router.bus_off.items() if v)
            dfault = None
            fl = drives.fault.tolist()
            if True in fl:
                i = fl.index(True)
                dfault = f"drive of cable {i + 1} reports a fault (status 0x{int(drives.status[i]):04X})"
            running = sst is _RUNNING
            ctrl_ok = not running or ctrl.tension is None or ctrl.tension.feasible
            if state is not _RUNNING:
                d.tl = tau_meas.tolist()  # (a cycle that began running made it after the send)
            tl = d.tl
            if len(drives.notices) != d.notices_seen:
                for line in drives.notices[d.notices_seen :]:
                    rt.log(line)
                d.notices_seen = len(drives.notices)
            t_first = d.t_first
            est = self.est
            checked = sup.check(
                cycle=rt._k,
                t=t,
                vision_age=est.age(t) if est.initialised else None,
                # a sensor never heard from counts from the first cycle
                loadcell_age=t - max(min(self.lc.last_rx.tolist()), t_first),
                drive_age=t - max(min(drives.last_rx.tolist()), t_first),
                tension_min=min(tl) if running else 1e9,
                tension_max=max(tl),
                n_saturated=ctrl.n_saturated if running else 0,
                error_norm=d.en if running else None,
                feasible=ctrl_ok,
                bus_off=bus_off,
                drive_fault=dfault,
                overrun=d.overrun,
                bad_frames=rt.bad_frame_count(),
                device_fault=drives.device_fault,
                pose=d.q if est.initialised else None,
                stall=stall,
            )
            if checked is None:
                d.tau_hold[:] = d.tau_cmd  # this command passed every check: a fault holds it

    def on_exception(self, exc: BaseException) -> bool:
        """A fault: logged with its traceback once, then the safe sequence (which reads no sensor, so it runs to
        its end even if every cycle raises). True: the run ends."""
        rt, d, sup = self.rt, self.d, self.sup
        t = d.t
        if not d.exc_logged:
            d.exc_logged = True
            rt.log(f"exception in cycle {rt._k}: {type(exc).__name__}: {exc}\n" + traceback.format_exc().rstrip())
        tb = traceback.format_exc(limit=3).strip().splitlines()[-1]
        sup.trip("exception", f"{type(exc).__name__}: {exc} ({tb})", rt._k, t)
        done = True
        try:
            if sup.state is _FAULT:
                done = self.fault_command(t)
                rt._send_cycle(d.tau_cmd)
        except Exception:  # noqa: BLE001 - the send itself fails: nothing more to do here
            done = True
        d.s2c = math.nan
        return done

    # ---- record --------------------------------------------------------------------------------------------
    def record(self) -> bool:
        """The telemetry sample, the statistics and the events of this cycle; True: the run is over (stopped)."""
        rt, d, sup, ctrl = self.rt, self.d, self.sup, self.ctrl
        c4 = _clock()
        c0, c1, c2, c3, wait_us = d.c0, d.c1, d.c2, d.c3, d.wait_us
        compute_us = (c4 - c0) * 1e6 - wait_us  # the load-cell wait is not compute
        if d.cw_end > c0:
            rt._post.push(c4 - d.cw_end)
        if d.overrun:
            d.overruns_total += 1
        t = d.t
        ring = rt.ring
        rec = ring.push()
        rec["t"] = t
        rec["cycle"] = rt._k
        rec["state"] = int(sup.state)
        rec["q"] = d.q
        rec["qdot"] = d.qdot
        rec["q_des"] = ctrl.qd
        rec["e"] = d.e
        rec["tau_des"] = ctrl.tau_d
        rec["tau_meas"] = self.lc.tension
        rec["tau_m"] = d.tau_cmd
        rec["omega"] = self.drives.omega
        rec["theta_hat"] = ctrl.outer.theta_hat
        rec["delta_hat"] = ctrl.outer.delta_hat
        rec["cycle_us"] = compute_us
        rec["wake_late_us"] = d.late_us
        rec["overruns"] = d.overruns_total
        rec["misses"] = d.misses
        rec["faults"] = 1 if sup.fault else 0
        ring.commit()
        if rt.events is not None and sup.events.total > d.ev_seen:
            for ev in sup.events.since(d.ev_seen):
                rt.events.push(ev[1], ev[2], t=ev[0])
            d.ev_seen = sup.events.total
        # the compute time is the one the telemetry record carries (up to c4, before the record is written)
        rt.stats.add(
            compute_us,
            d.late_us,
            d.s2c,
            wait_us,
            (c1 - c0) * 1e6,
            (c2 - c1) * 1e6 - wait_us,
            (c3 - c2) * 1e6,
            (c4 - c3) * 1e6,
        )
        rt.heartbeat += 1
        rt._k += 1
        if sup.state is _STOPPED:
            return True
        if rt.status_cb is not None and time.monotonic() - d.last_status > 1.0:
            d.last_status = time.monotonic()
            e = d.e
            rt.status_cb(rt, t - (d.run_t0 or t), float(np.sqrt(e @ e)), d.tau_meas)
        return False

    def sync_ahead(self) -> None:
        """The next cycle's load-cell SYNC, ahead of its deadline by the round trip less the time the cycle takes
        to be ready for the tensions (real time, SYNC-triggered amplifier)."""
        rt = self.rt
        if rt._sensor_sync is None or self.lockstep:
            return
        k = rt._k
        if rt.sync_lead_auto and k % 64 == 0:
            m = self.stamped.rtt.quantile(rt.LEAD_QUANTILE)
            if m is not None:
                rt.sync_lead = min(max(0.0, m - rt.ready_median()), 0.95 * self.T)
        if k % 64 == 0:
            rt._update_wait_limit()
        if rt.sync_lead > 0.0:
            ts = self.d.next_deadline - rt.sync_lead
            if time.monotonic() < ts:
                wait_until(ts)
            self.d.sync_seen = rt._send_sensor_sync()

    # ---- the run -------------------------------------------------------------------------------------------
    def run(self) -> None:
        """Cycles until the run ends (stopped, disabled after a fault, fast stop)."""
        while True:
            self.wait()
            try:
                self.drain()
                self.sense()
                self.control()
                if self.act():
                    break
                self.supervise()
            except Exception as exc:  # noqa: BLE001 - the loop never lets an exception out
                if self.on_exception(exc):
                    break
            if self.record():
                break
            self.sync_ahead()

    def result(self, safe_stop: dict) -> dict:
        """The run's figures, counters and events."""
        rt, d, sup = self.rt, self.d, self.sup
        lc, drives, est = self.lc, self.drives, self.est
        wall = time.monotonic() - d.t_start_wall
        cycles = rt.stats.n
        summ = rt.stats.summary()
        rtt_med, rtt_p10 = self.stamped.rtt_median(), self.stamped.rtt.quantile(0.1)
        sensor_sync = rt._sensor_sync is not None
        result = {
            "rms_e_10_30": math.sqrt(d.e2_sum / d.e2_n) if d.e2_n else None,
            "rms_pos_10_30": math.sqrt(d.p2_sum / d.e2_n) if d.e2_n else None,
            "tau_min": d.tmin_seen if math.isfinite(d.tmin_seen) else None,
            "tau_max": d.tmax_seen if math.isfinite(d.tmax_seen) else None,
            "cycles": cycles,
            "deadline_miss_ratio": d.misses / max(1, cycles + d.misses),
            "cycle_p99_us": summ.get("cycle_p99_us"),
            "bus_load": {},
            "faults": [sup.fault.as_dict()] if sup.fault else [],
            "state": sup.state.name.lower(),
            "run_t0": d.run_t0,
            "t_end": rt.t_end,
            "wall_s": round(wall, 2),
            "stats": summ,
            "phases": rt.stats.phase_summary(),
            "phase_mean_us": rt.stats.phase_means(),
            "sync_lead_us": round(rt.sync_lead * 1e6, 1) if sensor_sync else None,
            "loadcell_rtt_median_us": None if rtt_med is None else round(rtt_med * 1e6, 1),
            "loadcell_rtt_p10_us": None if rtt_p10 is None else round(rtt_p10 * 1e6, 1),
            "ready_median_us": round(rt.ready_median() * 1e6, 1) if rt._ready.n else None,
            "wait_limit_us": round(rt._wait_limit * 1e6, 1) if sensor_sync else None,
            "counters": {
                "sensor_wait_timeouts": rt.sensor_wait_timeouts,
                "loadcell_stale": rt.loadcell_stale,
                "lockstep_misses": rt.lockstep_misses,
                "overruns": d.overruns_total,
                "router": rt.router.counters,
                "drives": dict(drives.counters),
                "loadcells": dict(lc.counters),
                "vision": dict(rt.mailbox.counters),
                "estimator": {
                    "frames": est.frames,
                    "rejected": est.rejected,
                    "out_of_order": est.out_of_order,
                    "implausible": est.implausible,
                },
                "telemetry_ring": rt.ring.stats(),
            },
            "events": [(round(a, 4), b, c) for a, b, c in sup.events],
            "safe_stop": safe_stop,
            "events_dropped": sup.events.dropped,
            "record": self.record_.info(),
        }
        result["counters"]["rejected"] = rt.rejected_counts()
        return result
