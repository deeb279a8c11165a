"""The timed control loop (design.md section 2) with the arming sequence and the safety supervisor.

One cycle, period T:
  1. wait: real time — sleep to the absolute deadline t0 + k T (monotonic); an overrun is counted and the
     loop skips to the next deadline, never running two cycles back to back. Lockstep — block until the
     simulated robot's load-cell frame of this cycle has arrived (sim_robot protocol, docs/sim_robot.md), at
     most lockstep_timeout; a cycle whose frame does not come runs on without it (the supervisor then sees the
     silence on the simulated clock, docs/sim_robot.md "Faults in lockstep").
  2. drain every bus without blocking (FrameRouter): load cells, drive feedback, error frames;
  3. drain the vision socket (our own non-blocking UDP socket, or the Zenoh callback's mailbox) and fuse the
     newest pose in the estimator, predict q, qdot to this cycle's time;
  4.-5. the part of the law that needs no tension (Controller.prepare: trajectory, outer loop, tension
     distribution); then, with a SYNC-triggered amplifier in real time, wait (bounded) for the answer to this
     cycle's SYNC, sent ahead at the end of the previous cycle;
  6. the inner loop on the measured tensions (Controller.finish) and clamp, by lifecycle state: only this and
     the send lie between the load-cell frame and the torque frames (the sensor-to-command latency);
  7. send torque frames (+ SYNC);
  8. supervisor checks; on a fault the safe command starts on the next cycle;
  9. copy one telemetry sample into the preallocated ring (the telemetry thread publishes it).
The loop never lets an exception out of a cycle: an unexpected exception is a fault ("exception") and the
safe sequence runs; every command passes the drivers' clamp to the drive limit.
"""
from __future__ import annotations

import json
import math
import os
import select
import socket
import sys
import time
import traceback
from dataclasses import dataclass, field

import numpy as np

from cdpr_rt.config import ConfigError, Rig
from cdpr_rt.errors import RigError
from cdpr_rt.control.controller import Controller
from cdpr_rt.control.inner import gearbox_friction
from cdpr_rt.control.trajectory import check_trajectory, make_trajectory
from cdpr_rt.system.rtsched import freeze_heap, set_timer_slack, wait_until
from cdpr_rt.estimation.estimator import PoseEstimator
from cdpr_rt.runtime.record import DecimatingRecord
from cdpr_rt.ipc.ring import Ring, make_sample_dtype
from cdpr_rt.safety.supervisor import SafetyConfig, State, Supervisor
from drivers.bus import SYNC_ID

_wall = time.time


class HoldTrajectory:
    """Constant pose (graceful stop and hold)."""

    def __init__(self, q):
        self.q = np.array(q, float)
        self.duration = math.inf

    def sample(self, t, q, qd, qdd):
        q[:] = self.q
        qd[:] = 0.0
        qdd[:] = 0.0


class _Window:
    """The last ``size`` values of a per-cycle figure and their quantiles: what the loop tunes itself from
    (the SYNC round trips, when a cycle is ready for the tensions, the rest of a cycle after the wait)."""

    def __init__(self, size: int = 256, min_n: int = 16):
        self.a = np.full(size, np.nan)
        self.n = 0
        self.min_n = min_n

    def push(self, x: float) -> None:
        self.a[self.n % self.a.size] = x
        self.n += 1

    def quantile(self, q: float) -> float | None:
        """Quantile q of the values kept (s), None before ``min_n`` of them."""
        if self.n < self.min_n:
            return None
        a = self.a if self.n >= self.a.size else self.a[:self.n]
        return float(np.quantile(a, q))


class _Stamped:
    """Wraps the load-cell consumer to count frames and keep the time the newest one reached this process
    (wall clock, as python-can timestamps): the start of the sensor-to-command latency. With a SYNC-triggered
    amplifier it also counts the answers to SYNCs (``answers``: the first frame *stamped after* each SYNC; a
    frame still queued from before the SYNC is a late answer to an earlier one, not this SYNC's) and measures
    their round trips, which set how far ahead of the cycle the loop sends the next SYNC
    (``[can.loadcells] sync_lead = "auto"``)."""

    RTT_N = 256

    def __init__(self, inner):
        self.inner = inner
        self.stamp = 0.0
        self.frames = 0
        self.sync_wall = 0.0        # when the last SYNC was sent (wall clock), 0: none outstanding
        self.answers = 0            # SYNCs answered (a frame stamped after the SYNC arrived)
        self.rtt = _Window(self.RTT_N)

    def rx_ids(self):
        return self.inner.rx_ids()

    def handle(self, bus_name, msg, t):
        ok = self.inner.handle(bus_name, msg, t)
        if ok:
            self._stamp(msg.timestamp)
        return ok

    def raw_handlers(self):
        """The inner consumer's raw handlers (drivers.bus.FrameRouter), each followed by the stamping."""
        stamp = self._stamp

        def wrap(h):
            def handle(data, ts, t):
                ok = h(data, ts, t)
                if ok:
                    stamp(ts)
                return ok
            return handle
        inner = getattr(self.inner, "raw_handlers", None)
        if inner is None:
            return {}          # the router then hands this consumer Messages (handle)
        return {b: {aid: wrap(h) for aid, h in table.items()} for b, table in inner().items()}

    def _stamp(self, ts: float) -> None:
        # the frame's receive time where the interface stamps it (socketcan: the kernel; sim_bus: the end of
        # the frame on the bus), else now; a stamp from another clock (off by > 1 s) is not used
        now = _wall()
        self.stamp = ts = ts if 0.0 < now - ts < 1.0 else now
        if self.sync_wall and ts >= self.sync_wall:
            rtt = ts - self.sync_wall
            if rtt < 0.1:
                self.rtt.push(rtt)
            self.sync_wall = 0.0
            self.answers += 1
        self.frames += 1

    def rtt_median(self) -> float | None:
        """Median of the last RTT_N round trips (s), None before 16 of them."""
        return self.rtt.quantile(0.5)


class UdpVisionPoller:
    """Our own non-blocking UDP socket on 127.0.0.1: drained by the loop each cycle into the mailbox."""

    def __init__(self, mailbox, port: int = 0, host: str = "127.0.0.1"):
        self.mailbox = mailbox
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        # "anything waiting?" first: poll(0) costs ~1/2 of a receive that raises BlockingIOError, and 4 cycles
        # in 5 find nothing (a 200 Hz feed at 1 kHz)
        self._poller = select.poll()
        self._poller.register(self.sock, select.POLLIN)

    def poll(self, now: float) -> int:
        ready = self._poller.poll
        if not ready(0):
            return 0
        recv, feed = self.sock.recv, self.mailbox.feed
        n = 0
        while True:              # (asked again after each packet: cheaper than the receive that finds none)
            try:
                d = recv(2048)
            except (BlockingIOError, InterruptedError):
                return n
            except OSError:
                return n
            feed(d, now)
            n += 1
            if not ready(0):
                return n

    def close(self):
        self.sock.close()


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
        # (6.4 MB of RSS growing for 200 s)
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
        return {name: {"median_us": round(float(pc[0, j]), 1), "p99_us": round(float(pc[1, j]), 1),
                       "max_us": round(float(pc[2, j]), 1)} for j, name in enumerate(self.PHASES)}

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
        a = self.compute_us[i - m:i] if i >= m else np.concatenate((self.compute_us[i - m:], self.compute_us[:i]))
        return float(np.percentile(a, 99))

    def summary(self) -> dict:
        m = min(self.n, self.capacity)
        if m == 0:
            return {}
        c, la, s = self.compute_us[:m], self.late_us[:m], self.s2c_us[:m]
        s = s[np.isfinite(s)]

        def pct(a, p):
            return round(float(np.percentile(a, p)), 1) if a.size else None
        return {"cycle_median_us": pct(c, 50), "cycle_p99_us": pct(c, 99), "cycle_max_us": pct(c, 100),
                "wake_late_median_us": pct(la, 50), "wake_late_p99_us": pct(la, 99), "wake_late_max_us": pct(la, 100),
                "sensor_to_cmd_median_us": pct(s, 50), "sensor_to_cmd_p99_us": pct(s, 99),
                "sensor_to_cmd_max_us": pct(s, 100)}


def validate_trajectory(rig: Rig, t, q):
    """(ok, message) for time-stamped poses, checked like the rig's trajectory; pure (no buses), so the telemetry
    process can run it for the command channel."""
    from cdpr_rt.control.trajectory import MAX_SAMPLES, SplineTrajectory, TrajectoryError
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


class Runtime:
    """The rig program: configure(), arm+run via run(duration), request_stop(); `heartbeat` advances per cycle."""

    # "auto" SYNC lead = this quantile of the measured round trips - the median "ready" time. A low quantile:
    # most answers then come just after the cycle is ready for them (a short wait), and where the round trip
    # grows with the lead (the stand-ins: an early SYNC meets the hub still busy with the drive SYNC) the lead
    # is drawn back to the short fixed point instead of settling at the long one (docs/realtime.md, session 6)
    LEAD_QUANTILE = 0.1

    def __init__(self, rig: Rig, *, lockstep: bool = False, bus_overrides: dict | None = None,
                 vision_port: int | None = None, zenoh_session=None, log=None, status=None,
                 record_every: int = 10, record_capacity: int = 16384, trajectory=None, commands=None,
                 lockstep_timeout: float = 30.0, lockstep_miss_wait: float = 0.01, lockstep_stall=None):
        self.rig = rig
        self.lockstep = lockstep
        # lockstep: how long (wall s) a cycle waits for the simulated robot's load-cell frame of its round; a
        # cycle that waited in vain runs on without it (counted: lockstep_misses), so the supervisor sees the
        # silence on the simulated clock, as a real-time loop would; while frames stay missing the next cycles
        # wait only lockstep_miss_wait each (docs/sim_robot.md, "Faults in lockstep")
        if not (lockstep_timeout > 0 and lockstep_miss_wait > 0):
            raise ValueError("lockstep_timeout and lockstep_miss_wait must be > 0")
        self.lockstep_timeout = float(lockstep_timeout)
        self.lockstep_miss_wait = float(lockstep_miss_wait)
        # lockstep: ``lockstep_stall(cycle) -> s`` makes that cycle overrun by s periods, deterministically (the
        # lockstep stand-in for a slow real-time cycle): its command goes out for s + 1 rounds, the robot
        # advances s + 1 periods under it, and the loop skips s cycles, counted as an overrun (tests only)
        self.lockstep_stall = lockstep_stall
        self.lockstep_misses = 0
        self.T = rig.control["period"]
        self.bus_overrides = bus_overrides or {}
        self.vision_port = vision_port
        self.zenoh_session = zenoh_session
        self.log = log or (lambda msg: print(f"cdpr-rt: {msg}", file=sys.stderr, flush=True))
        self.status_cb = status
        # the figures' record (Runtime.series): a sample every record_every running cycles, at most
        # record_capacity of them, the step doubling each time it fills (cdpr_rt/runtime/record.py)
        self.record_every = record_every
        self.record_capacity = record_capacity
        self.record = None
        self.series = {}
        self._trajectory = trajectory
        # command channel (telemetry.command.CommandChannel), off unless the rig enables it: with it on, the
        # robot holds its pose after arming until a "start" command, and "trajectory" uploads replace the next run
        self.commands = commands if commands is not None and getattr(commands, "enabled", False) else None
        self.pending_trajectory = None
        self.holding = False
        self.heartbeat = 0
        self.events = None  # an EventQueue (telemetry) the loop pushes state changes and faults to
        self.state = State.CONFIGURED
        self._stop_requested = False
        self._stop_reason = ""
        self._fast_stop = False
        self.buses = {}
        self.configured = False

    # ---- configure -----------------------------------------------------------------------------------------
    def configure(self):
        from drivers.budget import BudgetError, check_budget, compute_budget
        from drivers.bus import FrameRouter, open_buses
        from drivers.drive import make_drives
        from drivers.loadcell import LoadCells
        from drivers.vision import PoseMailbox

        rig = self.rig
        raw = rig.raw
        if "can" not in raw:
            raise ConfigError(f"{rig.source}: [can]: missing required table (buses, drives, load cells)")
        vis = rig.section("vision")
        self.vision_transport = vis.string("transport", "udp", choices={"udp", "zenoh"})
        max_age = vis.number("max_age", 0.05, positive=True)
        vis_port = vis.integer("port", 0, min=0, max=65535)
        pose_std = vis.number("pose_std", 5e-4, positive=True)
        # the estimator's white-acceleration intensity (m/s^2): what it assumes the platform can do between frames.
        # 2.0 passed a 0.2 mm vision noise through as 4 cm/s of velocity noise (the trajectory itself is 5 cm/s),
        # which the PD term turned into +-20 N of tension chatter and, in real time, slack cables; 0.3 gives
        # 1 cm/s (docs/protocols.md, "Vision feed")
        accel_std = vis.number("accel_std", 0.3, positive=True)
        # qdot for the control law: "encoders" (default: the least-squares qdot of the winch speeds every drive
        # reports every cycle, through J at the estimated pose; the vision feed still gives the pose) or "vision"
        # (the estimator's, from the pose feed). With "vision", 0.2 mm of vision noise reaches r of eq. 17 as
        # ~1 cm/s, the robust term (28) multiplies it by delta_hat^2 / epsilon, which grows as delta_hat adapts,
        # and the tensions chatter by 5 -> 13 N (lockstep) / 6 -> 18 N (real time) over 30 s; with encoders
        # 0.8 N, the load cells' own noise (docs/realtime.md, "Velocity from the winch encoders").
        self.velocity_source = vis.string("velocity", "encoders", choices={"vision", "encoders"})
        # plausibility of a pose (docs/architecture.md, "Input checks"): captured at most max_future ahead of
        # the loop's clock; inside the anchors' box and within max_angle; a step from the last accepted pose of
        # at most max_speed dt + step_tol; a sender restart (seq back, time forward) only after
        # restart_packets consecutive packets of the new sequence
        max_future = vis.number("max_future", 0.01, min=0.0)
        vis_speed = vis.number("max_speed", 2.0 * rig.trajectory["max_speed"], positive=True)
        step_tol = vis.number("step_tol", 0.02, min=0.0)
        restart_packets = vis.integer("restart_packets", 3, min=1, max=1000)
        max_angle = vis.number("max_angle", math.pi / 2, positive=True)
        anchors = np.asarray(rig.raw["geometry"]["anchors"], float)
        npos = anchors.shape[1]
        lo = list(anchors.min(axis=0)) + [-max_angle] * (rig.dof - npos)
        hi = list(anchors.max(axis=0)) + [max_angle] * (rig.dof - npos)
        self.pose_bounds = (lo, hi)
        try:
            self.budget = compute_budget(raw)
            check_budget(raw, self.budget)
        except BudgetError as exc:
            raise RigError(f"{rig.source}: CAN bus budget exceeded:\n{exc}") from None
        self.trajectory = self._trajectory or make_trajectory(rig)
        dur = self.trajectory.duration if math.isfinite(self.trajectory.duration) else rig.simulation["duration"]
        rep = check_trajectory(rig, self.trajectory, duration=dur, dt=0.02)
        if not rep.ok:
            raise RigError(f"{rig.source}: {rep}")
        self.controller = Controller(rig, trajectory=self.trajectory)
        self.drives = make_drives(raw)
        self.loadcells = LoadCells(raw)
        # plausibility limits from the rig (docs/architecture.md, "Input checks"): the winches turn at most
        # 4x the speed the trajectory limit asks of a cable; the load cells' range caps the tension ceiling
        v_max = rig.trajectory["max_speed"]
        rp = float(np.max(np.atleast_1d(rig.actuator["pulley_radius"])))
        # winches with holding brakes ([actuator] brake): every stop ends disabled from a held torque, and the
        # brakes take the load (docs/protocols.md, "Drive-side protection"); without, the torques ramp to zero
        self.brakes = rig.section("actuator").boolean("brake", False)
        self.safety = SafetyConfig.from_section(rig.section("safety"), rig.tension["t_max"],
                                                winch_speed=4.0 * v_max / rp,
                                                tension_range=self.loadcells.range_max)
        self.drives.max_omega = self.safety.max_winch_speed
        self._lc = _Stamped(self.loadcells)
        can_cfg = {"buses": {}}
        for name, cfg in raw["can"]["buses"].items():
            c = dict(cfg)
            c.update(self.bus_overrides.get(name, self.bus_overrides.get("*", {})))
            can_cfg["buses"][name] = c
        self.buses = open_buses(can_cfg)
        self.router = FrameRouter(self.buses, [self.drives, self._lc])
        self._router_counters = list(self.router.counters.values())
        self.drive_bus_names = sorted(set(raw["can"]["drives"]["buses"]))
        self.sensor_bus = raw["can"]["loadcells"]["bus"]
        # a SYNC-triggered load-cell amplifier: in real time the cycle starts with a SYNC on its bus and waits
        # (at most sensor_wait of the period) for the tensions, so they are fresh when the law runs
        self.lc_trigger = raw["can"]["loadcells"].get("trigger", "timer")
        self.loadcell_stale = 0        # cycles that found no load-cell frame newer than the previous cycle's
        self._sensor_sync = None
        if self.lc_trigger == "sync" and self.sensor_bus not in self.drive_bus_names:
            import can
            self._sensor_sync = can.Message(arbitration_id=SYNC_ID, is_extended_id=False, data=b"")
        self.sensor_wait = self.safety.sensor_wait
        # SYNC phasing (real time): the SYNC for cycle k goes out `lead` seconds before its deadline, so that the
        # answer arrives about when the cycle is ready for it and the law runs on tensions ~100 us old instead
        # of ~1 ms (sending it at the cycle start meant waiting the whole round trip inside the cycle, or, when
        # it did not fit the sensor_wait, running on the previous answer). "auto": the LEAD_QUANTILE of the
        # measured round trips minus the median ready time (re-estimated every 64 cycles; 0 until 16 are
        # measured); a number: fixed; 0: at the cycle start.
        from drivers.loadcell import loadcell_options
        lead = loadcell_options(raw)["sync_lead"]
        self.sync_lead_auto = lead == "auto"
        self.sync_lead = 0.0 if self.sync_lead_auto else min(float(lead), 0.95 * self.T)
        self.sensor_wait_timeouts = 0  # cycles that ran on the previous tensions (the SYNC answer came late)
        # per cycle: seconds from the deadline to the point where the cycle waits for the load-cell answer
        # (wake-up lateness + drain + estimation + the tension-independent part of the law); "auto" lead =
        # round-trip quantile - median of this, so that the answer arrives when the cycle is ready for it
        self._ready = _Window()
        # per cycle: seconds from the end of that wait to the end of the cycle (inner loop, send, supervisor):
        # the wait stops in time for the cycle to end before the next cycle's SYNC is due (wait_limit)
        self._post = _Window()
        self._wait_limit = self.sensor_wait * self.T
        self._sync_msgs = []
        if self.lockstep and raw["can"]["drives"]["protocol"] != "cia402":
            import can
            self._sync_msgs = [(b, can.Message(arbitration_id=SYNC_ID, is_extended_id=False, data=b""))
                               for b in self.drive_bus_names]
        self.mailbox = PoseMailbox(max_age=max_age, clock=self.now, dof=rig.dof, max_future=max_future,
                                   bounds=self.pose_bounds, max_speed=vis_speed, step_tol=step_tol,
                                   restart_packets=restart_packets)
        self.vision_poller = None
        self.zenoh_vision = None
        if self.vision_transport == "udp":
            port = self.vision_port if self.vision_port is not None else vis_port
            self.vision_poller = UdpVisionPoller(self.mailbox, port)
            self.vision_port = self.vision_poller.port
        else:
            if self.zenoh_session is None:
                raise RigError(f"{rig.source}: [vision] transport = 'zenoh' needs a Zenoh session (telemetry)")
            from drivers.vision import ZenohPoseReceiver
            self.zenoh_vision = ZenohPoseReceiver(self.zenoh_session, rig.name, self.mailbox)
        self.estimator = PoseEstimator(rig.dof, pose_std=pose_std, accel_std=accel_std, bounds=self.pose_bounds,
                                       max_future=max_future)
        self.supervisor = Supervisor(self.safety, self.T)
        n_params = self.controller.outer.n_params
        self.ring = Ring(make_sample_dtype(rig.dof, rig.n, n_params), 8192)
        self.stats = CycleStats(200_000)
        dof, nc = rig.dof, rig.n
        self.record = DecimatingRecord({"t": (), "q": (dof,), "q_des": (dof,), "e_norm": (), "tau_meas": (nc,),
                                        "tau_des": (nc,), "theta_hat": (n_params,), "delta_hat": ()},
                                       self.record_capacity, self.record_every)
        # accumulated seconds per phase: drain buses, sensors+control, send, supervisor+telemetry
        if not self.lockstep:
            freeze_heap()          # start-up's objects out of the collector's way (a full collection: 19 ms)
        self.configured = True
        self.state = State.CONFIGURED
        return self

    # ---- clocks --------------------------------------------------------------------------------------------
    def now(self) -> float:
        if self.lockstep:
            return self._k * self.T
        return time.monotonic()

    def validate_trajectory(self, t, q):
        """Command-channel validator: (ok, message) for time-stamped poses, checked like the rig's trajectory."""
        return validate_trajectory(self.rig, t, q)

    def _handle_command(self, cmd, t, q):
        from cdpr_rt.control.trajectory import SplineTrajectory
        ctrl = self.controller
        if cmd.kind == "stop":
            self.request_stop(cmd.args.get("reason") or "stop command")
        elif cmd.kind == "trajectory":
            self.pending_trajectory = SplineTrajectory(cmd.t, cmd.q)
            self.log(f"trajectory of {len(cmd.t)} poses, {cmd.t[-1]:.1f} s accepted (command {cmd.id})")
        elif cmd.kind == "start" and self.holding and self.supervisor.state == State.RUNNING:
            traj = self.pending_trajectory or self.trajectory
            self.pending_trajectory = None
            ctrl.trajectory = traj
            self.duration = traj.duration if math.isfinite(traj.duration) else self.duration
            self.holding = False
            self.log(f"start command {cmd.id}: running {self.duration:.1f} s")
            return True
        return False

    def request_stop(self, reason: str = "stop requested", fast: bool = False):
        """Graceful stop (hold, ramp down, disable); ``fast``: skip what is left of the hold and the ramp, but
        still disable the drives (a second Ctrl-C)."""
        self._stop_requested = True
        if not self._stop_reason or not fast:
            self._stop_reason = reason
        if fast:
            self._fast_stop = True

    # ---- main ------------------------------------------------------------------------------------------------
    def run(self, duration: float | None = None) -> dict:
        """Arm, run the trajectory for `duration` s (default: trajectory length or the rig's duration), stop."""
        if not self.configured:
            self.configure()
        rig = self.rig
        self._k = 0
        dur = duration if duration is not None else (
            self.trajectory.duration if math.isfinite(self.trajectory.duration) else rig.simulation["duration"])
        self.duration = float(dur)
        self.log(f"rig {rig.name}: {rig.dof}-DOF, {rig.n} cables, {'lockstep' if self.lockstep else 'real time'} "
                 f"at {1 / self.T:.0f} Hz, buses {', '.join(self.buses)}")
        self.supervisor.transition(State.ARMING, 0.0, "enable drives")
        self.state = State.ARMING
        try:
            self.drives.setup(self.buses, timeout=self._setup_timeout())
            for w in getattr(self.drives, "warnings", ()):
                self.log(f"WARNING: {w}")
            if self.lockstep:
                self._enable_lockstep()
            else:
                self.drives.enable(self.buses, timeout=self._setup_timeout())
        except Exception as exc:  # noqa: BLE001 - drives not answering is a clear start-up error
            self._shutdown_io()
            raise RigError(f"drives did not arm: {exc}") from None
        self.drives.armed = True      # from now on a drive's own state change is a fault (drivers/monitor.py)
        self.log("drives enabled; ramping to pretension")
        try:
            return self._cycles()
        finally:
            self._shutdown_io()

    def _send_cycle(self, tau):
        fails = self.drives.send(self.buses, tau)
        for b, m in self._sync_msgs:
            try:
                self.buses[b].send(m, 0.0)   # never waits for room: the period is the loop's, not the bus'
            except Exception:  # noqa: BLE001 - counted like a failed drive frame
                fails += 1
        # the controller's CANopen heartbeat, from the cycle itself (after its torque frames), every
        # [can] heartbeat_period: the drives stop on their own when it stops (docs/protocols.md)
        fails += self.drives.send_heartbeat(self.buses, self._k)
        return fails

    def _enable_lockstep(self, max_rounds: int = 200):
        """docs/sim_robot.md: zero torques + SYNC per pass, each answered by the simulated robot at t = 0; the
        pass that enables the last drive is the t = 0 round, whose reply the first control cycle uses."""
        zeros = np.zeros(self.rig.n)
        for _ in range(max_rounds):
            self.router.drain(0.0)
            if self.drives.poll_enable(self.buses, 0.0):
                if self.vision_poller is not None:
                    self.vision_poller.poll(0.0)
                return
            seen = self._lc.frames
            self._send_cycle(zeros)
            if not self._wait_loadcells(seen, 30.0):
                raise RigError("lockstep: no load-cell frame while enabling the drives")
            self.router.drain(0.0)
            if self.vision_poller is not None:
                self.vision_poller.poll(0.0)
        raise RigError(f"drives not enabled after {max_rounds} lockstep rounds: {self.drives.axis_state_names()}")

    def _setup_timeout(self):
        return 30.0 if self.lockstep else 3.0

    def _cycles(self) -> dict:
        if not self.lockstep:
            set_timer_slack(1)   # this thread's sleeps end on time (SCHED_OTHER's default slack is 50 us)
            freeze_heap(collect=False)   # what arming made, too (cheap: no collection)
        rig, T = self.rig, self.T
        n, dof = rig.n, rig.dof
        sup = self.supervisor
        ctrl = self.controller
        rp = rig.actuator["pulley_radius"]
        cv, cc, ck = rig.actuator["comp_viscous"], rig.actuator["comp_coulomb"], rig.actuator["friction_tanh"]
        lc, drives, router, est = self.loadcells, self.drives, self.router, self.estimator
        enc_velocity = self.velocity_source == "encoders"
        geom = rig.geometry
        tau_cmd = np.zeros(n)
        tau_hold = np.zeros(n)     # the last command that passed every check of its cycle: what a fault holds
        tau_pre = None
        phase_t0 = 0.0
        run_t0 = None
        q = np.zeros(dof)
        qdot = np.zeros(dof)
        e = np.zeros(dof)
        record = self.record
        record.reset()
        rs = record.arrays
        rs_t, rs_q, rs_qd, rs_e = rs["t"], rs["q"], rs["q_des"], rs["e_norm"]
        rs_tm, rs_td, rs_th, rs_dh = rs["tau_meas"], rs["tau_des"], rs["theta_hat"], rs["delta_hat"]
        tmin_seen, tmax_seen = math.inf, -math.inf
        en = 0.0               # |e|, recomputed wherever e changes (the RUNNING branch)
        e2_sum, e2_n = 0.0, 0
        misses = 0
        overruns_total = 0
        state = State.ARMING
        t_start_wall = time.monotonic()
        next_deadline = time.monotonic() + T
        lc_frames_seen = self._lc.frames
        last_status = time.monotonic()
        stop_phase = None      # None | "hold" | "ramp"
        fault_reported = False
        ramp_from = np.zeros(n)
        rounds = 1             # lockstep: robot rounds the last cycle's command was sent for (lockstep_stall)
        lc_missing = False     # lockstep: the last cycle's wait found no load-cell frame
        lc_per_round = max(1, len(next(iter(lc.rx_ids().values()), ())))
        clock = time.perf_counter
        ev_seen = 0
        t_first = None
        sync_seen = None       # answered-SYNC count when this cycle's SYNC was sent ahead (None: not yet sent)
        exc_logged = False
        notices_seen = 0
        safety = self.safety

        def safe_command(t) -> bool:
            """The fault state's command into tau_cmd (hold, then ramp down, or zero); True when it is done
            and the drives are to be disabled. Reads nothing the cycle measured, so it runs even when the rest
            of the cycle raises."""
            nonlocal fault_reported, phase_t0
            if not fault_reported:
                fault_reported = True
                f = sup.fault
                self.log(f"FAULT {f.trigger} at t = {f.t:.3f} s (cycle {f.cycle}): {f.reason}; "
                         f"safe action: {safety.fault_action}")
                phase_t0 = t
                ramp_from[:] = tau_hold
                if safety.fault_action == "zero":
                    ramp_from[:] = 0.0
                    try:
                        drives.quick_stop(self.buses)
                    except Exception:  # noqa: BLE001
                        pass
            # a drive whose heartbeat says NMT STOPPED (or PRE-OPERATIONAL, boot-up) ignores the torque frames:
            # NMT start, so that the hold, the ramp and the disable reach it (once per such heartbeat)
            try:
                started = drives.start_stopped_nodes(self.buses)
            except Exception:  # noqa: BLE001
                started = None
            if started:
                self.log("NMT start sent to the drive(s) of cable(s) " + ", ".join(str(i + 1) for i in started)
                         + " (heartbeat not OPERATIONAL): the hold and the disable reach them")
            if self._fast_stop:
                tau_cmd[:] = 0.0
                return True
            el = t - phase_t0
            if safety.fault_action == "zero":
                # the drives run their own quick stop: zero torque (and SYNC) until none reports its power
                # stage on any more, at most ramp_time
                tau_cmd[:] = 0.0
                return el >= safety.ramp_time or not any(drives.powered())
            if el < safety.hold_time:
                tau_cmd[:] = ramp_from
                return False
            if self.brakes:
                # the winches' brakes take the load: disabled while the held torque is still applied (the
                # drives' brake control keeps it for the brake's closing time), never ramped to slack first
                tau_cmd[:] = ramp_from
                return True
            s = max(0.0, 1.0 - (el - safety.hold_time) / safety.ramp_time)
            tau_cmd[:] = s * ramp_from
            return s <= 0.0

        while True:
            # ---- 1. wait --------------------------------------------------------------------------------------
            late_us = 0.0
            wait_us = 0.0
            overrun = False
            if self.lockstep:
                # cycle 0 uses the t = 0 round's reply, received while enabling; a later cycle waits for the
                # load-cell frame of the last of its command's rounds (each round ends with one sample)
                if self._k > 0:
                    wait = self.lockstep_miss_wait if lc_missing else self.lockstep_timeout
                    lc_missing = not self._wait_loadcells(lc_frames_seen, wait, n=(rounds - 1) * lc_per_round + 1)
                    if lc_missing:
                        self.lockstep_misses += 1
                if rounds > 1:
                    # a stalled cycle (lockstep_stall): the rounds it held its command for are missed cycles
                    skipped = rounds - 1
                    misses += skipped
                    overrun = True
                    self._k += skipped
                rounds = 1
            else:
                now = wait_until(next_deadline)
                late_us = (now - next_deadline) * 1e6
                if now - next_deadline > T:
                    skipped = int((now - next_deadline) // T)
                    misses += skipped
                    overrun = True
                    next_deadline += skipped * T
                    self._k += skipped
                next_deadline += T
                if self._sensor_sync is not None and sync_seen is None:
                    # this cycle's SYNC normally went out `sync_lead` before the deadline at the end of the
                    # previous cycle; with no lead (or on the first cycle) it goes now. Its answer is waited for
                    # below, after the part of the cycle that needs no tensions.
                    sync_seen = self._send_sensor_sync()
            c0 = clock()
            c1 = c2 = c3 = cw = cw_end = c0
            t = self.now()
            if t_first is None:
                t_first = t
            try:
                # ---- 2.-3. sensors -------------------------------------------------------------------------
                router.drain(t)
                c1 = clock()
                if self.vision_poller is not None:
                    self.vision_poller.poll(t)
                p = self.mailbox.take()
                if p is not None:
                    est.update(p.capture_time, p.pose, t)
                omega = drives.omega
                j_ready = False        # ctrl.J holds J at this cycle's q
                if est.initialised:
                    _, qde = est.predict(t, q)
                    if enc_velocity:
                        # ldot = -r_p omega (omega > 0 winds the cable in), as a list: a numpy call costs more
                        ldot = [-rp * w for w in omega.tolist()]
                        # J at q into the controller's own array: its step() this cycle reuses it (J_ready)
                        geom.velocity_from_length_rates(q, ldot, J=geom.structure_matrix(q, out=ctrl.J), out=qdot)
                        j_ready = True
                    else:
                        qdot[:] = qde
                # ---- 4.-5. the part of the law that needs no tension: trajectory, outer loop, distribution --
                state = sup.state
                if state == State.RUNNING:
                    if self.commands is not None:
                        cmd = self.commands.poll()
                        if cmd is not None and self._handle_command(cmd, t, q):
                            # the trajectory starts now; the loops keep the state they built while holding
                            # (a reset would re-seed RISE's e_tau(0) and theta_hat mid-run: a torque step)
                            run_t0 = t
                    tr = t - run_t0
                    ctrl.prepare(tr, q, qdot, T, J_ready=j_ready)
                elif state == State.STOPPING and stop_phase == "hold":
                    ctrl.prepare(t - run_t0, q, qdot, T, J_ready=j_ready)
                # ---- the load cells: this cycle's SYNC answer (real time), waited for only now, so that
                # between that frame and the torque frames lie just the inner loop and the send -------------
                cw = clock()
                if sync_seen is not None:
                    # how far past its deadline this cycle is ready for the tensions: the SYNC lead aims the
                    # answer at this point (step 10)
                    self._ready.push(time.monotonic() - (next_deadline - T))
                    budget = next_deadline - T + self.wait_limit() - time.monotonic()
                    if self._lc.answers == sync_seen and (budget <= 0 or
                                                          not self._wait_loadcells(sync_seen, budget, True)):
                        # (an answer that comes later is used by the next cycle: its sensor-to-command time
                        # shows the age)
                        self.sensor_wait_timeouts += 1
                    sync_seen = None
                    cw_end = clock()
                    wait_us = (cw_end - cw) * 1e6
                if self._lc.frames == lc_frames_seen and self._k > 0:
                    self.loadcell_stale += 1
                lc_frames_seen = self._lc.frames
                tau_meas = lc.tension
                # ---- 6. command by state -------------------------------------------------------------------
                if state == State.ARMING and self._fast_stop:
                    tau_cmd[:] = 0.0
                    break
                if state == State.ARMING:
                    if tau_pre is None and est.initialised:
                        # bumpless start: pretension = the tensions the controller will ask for at t = 0
                        # (holding the present pose when a command channel decides when to start)
                        if self.commands is not None:
                            ctrl.trajectory = HoldTrajectory(q)
                        ctrl.step(0.0, q, qdot, tau_meas, omega, T, J_ready=j_ready)
                        tau_pre = ctrl.tau_d.copy()
                        ctrl.reset()
                        phase_t0 = t
                    if tau_pre is not None:
                        s = min(1.0, (t - phase_t0) / self.safety.arm_ramp_time)
                        tau_cmd[:] = rp * s * tau_pre + gearbox_friction(omega, cv, cc, ck)
                        if s >= 1.0:
                            ctrl.reset()
                            run_t0 = t
                            if self.commands is not None:
                                self.holding = True
                            sup.transition(State.RUNNING, t, "pretension reached")
                            self.log(f"pretension reached (tensions {np.array2string(tau_meas, precision=1)} N); "
                                     f"running {self.duration:.0f} s")
                    else:
                        tau_cmd[:] = 0.0
                        if t - t_first > 2.0:
                            sup.trip("vision_timeout", "no vision pose within 2 s of arming", self._k, t)
                elif state == State.RUNNING:
                    tm = ctrl.finish(tau_meas, omega, T)
                    tau_cmd[:] = tm
                    # (the error, the records and the end of the trajectory are looked at after the send)
                elif state == State.STOPPING:
                    if self._fast_stop:
                        tau_cmd[:] = 0.0
                        sup.transition(State.STOPPED, t, "fast stop: the rest of the hold and the ramp skipped")
                        break
                    if stop_phase == "hold":
                        tm = ctrl.finish(tau_meas, omega, T)
                        tau_cmd[:] = tm
                        if t - phase_t0 >= self.safety.stop_hold_time:
                            ramp_from[:] = tm
                            stop_phase, phase_t0 = "ramp", t
                            if self.brakes:      # disabled holding the pose: the brakes take the load
                                sup.transition(State.STOPPED, t, "held, the brakes take the load")
                    else:
                        s = max(0.0, 1.0 - (t - phase_t0) / self.safety.ramp_time)
                        tau_cmd[:] = s * ramp_from
                        if s <= 0.0:
                            sup.transition(State.STOPPED, t, "ramped down")
                elif state == State.FAULT:
                    if safe_command(t):
                        break
                # ---- 7. send ---------------------------------------------------------------------------------
                if not all(map(math.isfinite, tau_cmd.tolist())):
                    tau_cmd[:] = 0.0
                    sup.trip("exception", "non-finite torque command", self._k, t)
                c2 = clock()
                self._send_cycle(tau_cmd)
                if self.lockstep_stall is not None and self.lockstep:
                    stall = int(self.lockstep_stall(self._k))
                    for _ in range(max(0, stall)):
                        self._send_cycle(tau_cmd)     # the drives hold it: one more period per round
                    rounds = 1 + max(0, stall)
                c3 = clock()
                sent_wall = time.time()
                s2c = (sent_wall - self._lc.stamp) * 1e6 if self._lc.stamp else math.nan
                if state == State.RUNNING:
                    # ---- what of a running cycle can wait until its torques are out --------------------------
                    np.subtract(q, ctrl.qd, out=e)
                    en = math.hypot(*e.tolist())       # (e @ e: a numpy matmul call, ~2x the time)
                    if 10.0 <= tr <= 30.0:
                        e2_sum += en * en
                        e2_n += 1
                    tl = tau_meas.tolist()     # list reductions: ~1 us against ~4 us per numpy call here
                    tmin_seen = min(tmin_seen, min(tl))
                    tmax_seen = max(tmax_seen, max(tl))
                    if self._k % record.every == 0:
                        i = record.slot(self._k)          # preallocated rows: no allocation per sample
                        rs_t[i] = tr
                        rs_q[i] = q
                        rs_qd[i] = ctrl.qd
                        rs_e[i] = en
                        rs_tm[i] = tau_meas
                        rs_td[i] = ctrl.tau_d
                        rs_th[i] = ctrl.outer.theta_hat
                        rs_dh[i] = ctrl.outer.delta_hat
                    if (tr >= self.duration and not self.holding) or self._stop_requested:
                        why = self._stop_reason or f"trajectory done ({self.duration:.0f} s)"
                        sup.transition(State.STOPPING, t, why)
                        ctrl.trajectory = HoldTrajectory(ctrl.qd)
                        stop_phase, phase_t0 = "hold", t
                # ---- 8. supervisor ---------------------------------------------------------------------------
                sst = sup.state
                if sst in (State.RUNNING, State.ARMING, State.STOPPING):
                    # (plain-list reductions of the 4-element arrays: each numpy call costs more than the check)
                    bus_off = None
                    if True in router.bus_off.values():
                        bus_off = next(b for b, v in router.bus_off.items() if v)
                    dfault = None
                    fl = drives.fault.tolist()
                    if True in fl:
                        i = fl.index(True)
                        dfault = f"drive of cable {i + 1} reports a fault (status 0x{int(drives.status[i]):04X})"
                    running = sst == State.RUNNING
                    ctrl_ok = not running or ctrl.tension is None or ctrl.tension.feasible
                    if state != State.RUNNING:
                        tl = tau_meas.tolist()     # (a cycle that began running made it after the send)
                    if len(drives.notices) != notices_seen:
                        for line in drives.notices[notices_seen:]:
                            self.log(line)
                        notices_seen = len(drives.notices)
                    checked = sup.check(cycle=self._k, t=t,
                              vision_age=est.age(t) if est.initialised else None,
                              # a sensor never heard from counts from the first cycle
                              loadcell_age=t - max(min(lc.last_rx.tolist()), t_first),
                              drive_age=t - max(min(drives.last_rx.tolist()), t_first),
                              tension_min=min(tl) if running else 1e9,
                              tension_max=max(tl),
                              n_saturated=ctrl.n_saturated if running else 0,
                              error_norm=en if running else None,
                              feasible=ctrl_ok, bus_off=bus_off, drive_fault=dfault, overrun=overrun,
                              bad_frames=self.bad_frame_count(), device_fault=drives.device_fault)
                    if checked is None:
                        tau_hold[:] = tau_cmd      # this command passed every check: a fault holds it
            except Exception as exc:  # noqa: BLE001 - the loop never lets an exception out
                # a fault: logged with its traceback once, then the safe sequence (which reads no sensor, so
                # it runs to its end even if every cycle raises)
                if not exc_logged:
                    exc_logged = True
                    self.log(f"exception in cycle {self._k}: {type(exc).__name__}: {exc}\n"
                             + traceback.format_exc().rstrip())
                tb = traceback.format_exc(limit=3).strip().splitlines()[-1]
                sup.trip("exception", f"{type(exc).__name__}: {exc} ({tb})", self._k, t)
                done = True
                try:
                    if sup.state == State.FAULT:
                        done = safe_command(t)
                        self._send_cycle(tau_cmd)
                except Exception:  # noqa: BLE001 - the send itself fails: nothing more to do here
                    done = True
                s2c = math.nan
                if done:
                    break
            c4 = clock()
            compute_us = (c4 - c0) * 1e6 - wait_us     # the load-cell wait is not compute
            if cw_end > c0:
                self._post.push(c4 - cw_end)
            if overrun:
                overruns_total += 1
            # ---- 9. telemetry sample -----------------------------------------------------------------------
            rec = self.ring.push()
            rec["t"] = t
            rec["cycle"] = self._k
            rec["state"] = int(sup.state)
            rec["q"] = q
            rec["qdot"] = qdot
            rec["q_des"] = ctrl.qd
            rec["e"] = e
            rec["tau_des"] = ctrl.tau_d
            rec["tau_meas"] = lc.tension
            rec["tau_m"] = tau_cmd
            rec["omega"] = drives.omega
            rec["theta_hat"] = ctrl.outer.theta_hat
            rec["delta_hat"] = ctrl.outer.delta_hat
            rec["cycle_us"] = compute_us
            rec["wake_late_us"] = late_us
            rec["overruns"] = overruns_total
            rec["misses"] = misses
            rec["faults"] = 1 if sup.fault else 0
            self.ring.commit()
            if self.events is not None and sup.events.total > ev_seen:
                for ev in sup.events.since(ev_seen):
                    self.events.push(ev[1], ev[2], t=ev[0])
                ev_seen = sup.events.total
            # the compute time is the one the telemetry record carries (up to c4, before the record is written)
            self.stats.add(compute_us, late_us, s2c, wait_us, (c1 - c0) * 1e6, (c2 - c1) * 1e6 - wait_us,
                           (c3 - c2) * 1e6, (c4 - c3) * 1e6)
            self.heartbeat += 1
            self._k += 1
            if sup.state == State.STOPPED:
                break
            if self.status_cb is not None and time.monotonic() - last_status > 1.0:
                last_status = time.monotonic()
                self.status_cb(self, t - (run_t0 or t), float(np.sqrt(e @ e)), tau_meas)
            if self._sensor_sync is not None and not self.lockstep:
                # ---- 10. the next cycle's load-cell SYNC, ahead of its deadline by the round trip less the ---
                # ---- time the cycle takes to be ready for the tensions --------------------------------------
                if self.sync_lead_auto and self._k % 64 == 0:
                    m = self._lc.rtt.quantile(self.LEAD_QUANTILE)
                    if m is not None:
                        self.sync_lead = min(max(0.0, m - self.ready_median()), 0.95 * T)
                if self._k % 64 == 0:
                    self._update_wait_limit()
                if self.sync_lead > 0.0:
                    ts = next_deadline - self.sync_lead
                    if time.monotonic() < ts:
                        wait_until(ts)
                    sync_seen = self._send_sensor_sync()
        self.last_command = tau_cmd.copy()   # what the loop last sent before disabling the drives
        self.t_end = self.now()
        # drives off: every drive that can be reached (a drive whose heartbeat said it is not OPERATIONAL is
        # sent NMT start first: in STOPPED it ignores the disable), and a report of those that could not
        safe_stop = self._disable_all()
        wall = time.monotonic() - t_start_wall
        cycles = self.stats.n
        summ = self.stats.summary()
        rtt_med, rtt_p10 = self._lc.rtt_median(), self._lc.rtt.quantile(0.1)
        result = {
            "rms_e_10_30": math.sqrt(e2_sum / e2_n) if e2_n else None,
            "tau_min": tmin_seen if math.isfinite(tmin_seen) else None,
            "tau_max": tmax_seen if math.isfinite(tmax_seen) else None,
            "cycles": cycles,
            "deadline_miss_ratio": misses / max(1, cycles + misses),
            "cycle_p99_us": summ.get("cycle_p99_us"),
            "bus_load": {},
            "faults": [sup.fault.as_dict()] if sup.fault else [],
            "state": sup.state.name.lower(),
            "run_t0": run_t0,
            "t_end": self.t_end,
            "wall_s": round(wall, 2),
            "stats": summ,
            "phases": self.stats.phase_summary(),
            "phase_mean_us": self.stats.phase_means(),
            "sync_lead_us": round(self.sync_lead * 1e6, 1) if self._sensor_sync is not None else None,
            "loadcell_rtt_median_us": None if rtt_med is None else round(rtt_med * 1e6, 1),
            "loadcell_rtt_p10_us": None if rtt_p10 is None else round(rtt_p10 * 1e6, 1),
            "ready_median_us": round(self.ready_median() * 1e6, 1) if self._ready.n else None,
            "wait_limit_us": round(self._wait_limit * 1e6, 1) if self._sensor_sync is not None else None,
            "counters": {"sensor_wait_timeouts": self.sensor_wait_timeouts, "loadcell_stale": self.loadcell_stale,
                         "lockstep_misses": self.lockstep_misses, "overruns": overruns_total,
                         "router": self.router.counters, "drives": dict(drives.counters),
                         "loadcells": dict(lc.counters), "vision": dict(self.mailbox.counters),
                         "estimator": {"frames": est.frames, "rejected": est.rejected,
                                       "out_of_order": est.out_of_order, "implausible": est.implausible},
                         "telemetry_ring": self.ring.stats()},
            "events": [(round(a, 4), b, c) for a, b, c in sup.events],
            "safe_stop": safe_stop,
            "events_dropped": sup.events.dropped,
            "record": record.info(),
        }
        result["counters"]["rejected"] = self.rejected_counts()
        self.series = record.series()
        return result

    def rejected_counts(self) -> dict:
        """Readings refused as implausible, per reason (each was treated as missing)."""
        v, d, lc, est = self.mailbox.counters, self.drives.counters, self.loadcells.counters, self.estimator
        return {"vision_future": v["future"], "vision_out_of_bounds": v["out_of_bounds"], "vision_jump": v["jump"],
                "vision_restart_pending": v["restart_pending"], "vision_late": v["late"],
                "estimator_implausible": est.implausible, "drive_speed": d.get("implausible", 0),
                "loadcell_saturated": lc["saturated"]}

    def _disable_all(self) -> dict:
        """Zero torque and the disable to every drive. Where a drive's state was in doubt (a device-state fault,
        a drive sent NMT start), up to three more rounds of zero-torque frames are sent and the drives' answers
        read, and every drive still enabled, or silent, is named in the log and the result."""
        drives = self.drives
        out = {"nmt_started": [], "unconfirmed": []}
        try:
            if not self.brakes:
                # (with brakes the drives are disabled from the held torque: their brake control keeps it
                # while the brakes close; a zero-torque frame first would let the cables go slack)
                drives.send(self.buses, np.zeros(self.rig.n))
            drives.disable(self.buses)
        except Exception as exc:  # noqa: BLE001
            self.log(f"safe stop: the disable could not be sent: {type(exc).__name__}: {exc}")
            out["unconfirmed"] = ["all drives: the disable could not be sent"]
            return out
        started = list(getattr(drives, "nmt_started", []))
        out["nmt_started"] = [i + 1 for i in started]
        if not started and getattr(drives, "device_fault", None) is None:
            return out
        left = drives.unreachable()
        for _ in range(3):
            if not left:
                break
            try:
                seen = self._lc.frames
                self._send_cycle(np.zeros(self.rig.n))
                if self.lockstep:
                    self._wait_loadcells(seen, 2.0)
                else:
                    time.sleep(3 * self.T)
                self.router.drain(self.now())
            except Exception:  # noqa: BLE001
                break
            left = drives.unreachable()
        out["unconfirmed"] = left
        if left:
            self.log("safe stop: not confirmed disabled: " + "; ".join(left))
        else:
            self.log("safe stop: every drive confirmed out of OPERATION ENABLED")
        return out

    def wait_limit(self) -> float:
        """How long past its deadline a cycle waits at most for its SYNC answer (s): `[safety] sensor_wait` T,
        but never so long that the rest of the cycle (1.5 x its median, measured) would end after the next
        cycle's SYNC is due (T - sync_lead): a wait that runs into it delays that SYNC and so the next answer.
        Re-estimated with the lead, every 64 cycles."""
        return self._wait_limit

    def _update_wait_limit(self):
        T = self.T
        lim = self.sensor_wait * T
        post = self._post.quantile(0.5)
        if post is not None:
            lim = min(lim, T - self.sync_lead - 1.5 * post)
        self._wait_limit = max(0.0, lim)

    def ready_median(self) -> float:
        """Median over the last 256 cycles of how long after its deadline a cycle was ready for the load-cell
        answer (s); 0 before 16 cycles (the SYNC then aims at the deadline itself)."""
        m = self._ready.quantile(0.5)
        return 0.0 if m is None else m

    def bad_frame_count(self) -> int:
        """Frames dropped as malformed, wrong-DLC or unknown, on every bus, plus malformed vision packets."""
        n = 0
        for c in self._router_counters:
            n += c["unclaimed"]
        dc, lcc = self.drives.counters, self.loadcells.counters
        return (n + dc.get("bad_dlc", 0) + dc.get("garbage", 0) + lcc.get("bad_dlc", 0)
                + self.mailbox.counters["malformed"])

    def _send_sensor_sync(self) -> int:
        """Send the load-cell SYNC; returns the count of answered SYNCs at that moment (its answer raises it)."""
        lc = self._lc
        seen = lc.answers
        try:
            # stamped just before the send: an answer cannot complete on the bus before its SYNC was sent
            lc.sync_wall = _wall()
            self.buses[self.sensor_bus].send(self._sensor_sync, 0.0)
        except Exception:  # noqa: BLE001 - counted; the load-cell timeout trips if it persists
            lc.sync_wall = 0.0          # no SYNC went out: no frame is its answer
            self.router.counters[self.sensor_bus]["recv_fail"] += 1
        return seen

    def _wait_loadcells(self, seen: int, timeout: float, answers: bool = False, n: int = 1) -> bool:
        """Block (at most `timeout`) until ``n`` new load-cell frames arrived on the sensor bus (the start of a
        lockstep cycle: `seen` is a frame count) or, with ``answers``, until the SYNC of a SYNC-triggered
        amplifier is answered (`seen` is the answer count when it was sent)."""
        bus = self.buses[self.sensor_bus]
        deadline = time.monotonic() + timeout
        lc = self._lc
        # waiting for a SYNC answer (at most sensor_wait T, on the loop's own core): spin on a non-blocking
        # receive, as wait_until spins its last 50 us; sleeping in select added its wake-up to every answer's
        # sensor-to-command time. The lockstep wait (seconds, for the robot's round) blocks.
        router, name = self.router, self.sensor_bus
        target = seen + (1 if answers else n)
        while (lc.answers if answers else lc.frames) < target:
            rem = deadline - time.monotonic()
            if rem <= 0:
                return False
            if answers:
                router.receive(name, self.now())
                continue
            try:
                msg = bus.recv(min(rem, 0.5))
            except Exception:  # noqa: BLE001
                return False
            if msg is not None:
                router.dispatch(name, msg, self.now())
        return True

    def _shutdown_io(self):
        from drivers.bus import close_buses
        try:
            close_buses(self.buses)
        except Exception:  # noqa: BLE001
            pass
        if getattr(self, "vision_poller", None) is not None:
            self.vision_poller.close()
        if getattr(self, "zenoh_vision", None) is not None:
            try:
                self.zenoh_vision.close()
            except Exception:  # noqa: BLE001
                pass
