"""The rig program: `Runtime` configures the buses, drives, load cells, vision and estimator from a rig
(configure), arms the drives (activate), runs the control cycle until the stop (run), and disables the drives
(deactivate). The cycle itself, phase by phase, is cdpr_rt/runtime/cycle.py; what it commands in each state is
the safe-action state machine, cdpr_rt/safety/safe_action.py.
"""

from __future__ import annotations

import math
import select
import socket
import sys
import time

import numpy as np

from cdpr_rt.config import ConfigError, Rig
from cdpr_rt.control.controller import Controller
from cdpr_rt.control.trajectory import SplineTrajectory, check_trajectory, make_trajectory, validate_trajectory
from cdpr_rt.errors import RigError
from cdpr_rt.estimation.estimator import PoseEstimator
from cdpr_rt.ipc.ring import LocalRing, make_sample_dtype
from cdpr_rt.runtime.cycle import Cycle, CycleStats
from cdpr_rt.runtime.preflight import Preflight, check_can, check_rig_trajectory
from cdpr_rt.runtime.record import DecimatingRecord
from cdpr_rt.safety.supervisor import SafetyConfig, State, Supervisor
from cdpr_rt.system.rtsched import freeze_heap, set_timer_slack
from drivers.backends import make_drives
from drivers.bus import SYNC_ID, FrameRouter, close_buses, open_buses
from drivers.frames import fd_buses, frame
from drivers.loadcell import LoadCells, loadcell_options
from drivers.vision import PoseMailbox, ZenohPoseReceiver

__all__ = ["Runtime"]

_wall = time.time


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
        a = self.a if self.n >= self.a.size else self.a[: self.n]
        return float(np.quantile(a, q))


class _Stamped:
    """Wraps the load-cell consumer to count frames and keep the time the newest one reached this process
    (wall clock, as python-can timestamps): the start of the sensor-to-command latency. With a SYNC-triggered
    amplifier it also counts the answers to SYNCs (``answers``: a SYNC is answered when ``per_sync`` frames
    *stamped after* it arrived, one per load-cell message (cells 1-4 and 5-8 of an 8-cable rig are two); a
    frame still queued from before the SYNC is a late answer to an earlier one, not this SYNC's) and measures
    their round trips to the last of those frames, which set how far ahead of the cycle the loop sends the next
    SYNC (``[can.loadcells] sync_lead = "auto"``)."""

    RTT_N = 256

    def __init__(self, inner, per_sync: int = 1):
        self.inner = inner
        self.stamp = 0.0
        self.frames = 0
        self.per_sync = per_sync  # frames that answer one SYNC: one per load-cell message
        self.sync_wall = 0.0  # when the last SYNC was sent (wall clock), 0: none outstanding
        self.sync_frames = 0  # frames stamped after that SYNC so far
        self.answers = 0  # SYNCs answered (per_sync frames stamped after the SYNC arrived)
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
            return {}  # the router then hands this consumer Messages (handle)
        return {b: {aid: wrap(h) for aid, h in table.items()} for b, table in inner().items()}

    def _stamp(self, ts: float) -> None:
        # the frame's receive time where the interface stamps it (socketcan: the kernel; sim_bus: the end of
        # the frame on the bus), else now; a stamp from another clock (off by > 1 s) is not used
        now = _wall()
        self.stamp = ts = ts if 0.0 < now - ts < 1.0 else now
        if self.sync_wall and ts >= self.sync_wall:
            self.sync_frames += 1
            if self.sync_frames >= self.per_sync:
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
        # "anything waiting?" first: poll(0) is cheaper than a receive that raises BlockingIOError, and most
        # cycles find nothing (a vision feed slower than the loop)
        self._poller = select.poll()
        self._poller.register(self.sock, select.POLLIN)

    def poll(self, now: float) -> int:
        ready = self._poller.poll
        if not ready(0):
            return 0
        recv, feed = self.sock.recv, self.mailbox.feed
        n = 0
        while True:  # (asked again after each packet: cheaper than the receive that finds none)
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


class Runtime:
    """The rig program. Lifecycle: configure() (buses, drives, sensors, checks), then run(duration), which
    activates (arms the drives), runs the cycle (cdpr_rt/runtime/cycle.py) until the stop and deactivates
    (disables the drives); request_stop() from a signal handler or the command channel; `heartbeat` advances
    per cycle."""

    # "auto" SYNC lead = this quantile of the measured round trips - the median "ready" time. A low quantile:
    # most answers then come just after the cycle is ready for them (a short wait), and where the round trip
    # grows with the lead (the stand-ins: an early SYNC meets the hub still busy with the drive SYNC) the lead
    # is drawn back to the short fixed point rather than settling at the long one
    LEAD_QUANTILE = 0.1

    def __init__(
        self,
        rig: Rig,
        *,
        lockstep: bool = False,
        bus_overrides: dict | None = None,
        vision_port: int | None = None,
        zenoh_session=None,
        log=None,
        status=None,
        record_every: int = 10,
        record_capacity: int = 16384,
        trajectory=None,
        commands=None,
        lockstep_timeout: float = 30.0,
        lockstep_miss_wait: float = 0.01,
        lockstep_stall=None,
        preflight: Preflight | None = None,
    ):
        self.rig = rig
        # the result of cdpr_rt.runtime.preflight.preflight(rig) when the caller ran it: configure() then does
        # not repeat its checks (without it, configure runs them itself)
        self.preflight = preflight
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
        rig = self.rig
        raw = rig.raw
        if "can" not in raw:
            raise ConfigError(
                f"{rig.source}: [can]: missing required table (buses, drives, load cells)", key="can", source=rig.source
            )
        vis = rig.section("vision")
        self.vision_transport = vis.string("transport", "udp", choices={"udp", "zenoh"})
        max_age = vis.number("max_age", 0.05, positive=True)
        vis_port = vis.integer("port", 0, min=0, max=65535)
        pose_std = vis.number("pose_std", 5e-4, positive=True)
        # the estimator's white-acceleration intensity (m/s^2): what it assumes the platform can do between
        # frames; a larger one passes more of the vision noise through to the velocity, which the PD term turns
        # into tension chatter (docs/protocols.md, "Vision feed")
        accel_std = vis.number("accel_std", 0.3, positive=True)
        # qdot for the control law: "encoders" (default: the least-squares qdot of the winch speeds every drive
        # reports every cycle, through J at the estimated pose; the vision feed still gives the pose) or "vision"
        # (the estimator's, from the pose feed). With "vision", the vision noise reaches r of eq. 17, the robust
        # term (28) multiplies it by delta_hat^2 / epsilon, which grows as delta_hat adapts, and the tension
        # chatter grows over a run; with encoders it stays at the load cells' own noise (docs/realtime.md,
        # "Velocity from the winch encoders").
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
        # the CAN tables, the bus budget and the rig's trajectory: checked by the preflight functions (the
        # command line runs them before any process starts and hands their result in: not checked twice)
        pre = self.preflight
        self.budget = pre.budgets if pre is not None else check_can(rig)
        if self._trajectory is not None:
            self.trajectory = self._trajectory
            dur = self.trajectory.duration if math.isfinite(self.trajectory.duration) else rig.simulation["duration"]
            rep = check_trajectory(rig, self.trajectory, duration=dur, dt=0.02)
        else:
            self.trajectory = make_trajectory(rig)
            rep = pre.trajectory if pre is not None and pre.trajectory is not None else check_rig_trajectory(rig)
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
        self.safety = SafetyConfig.from_section(
            rig.section("safety"),
            rig.tension["t_max"],
            winch_speed=4.0 * v_max / rp,
            tension_range=self.loadcells.range_max,
            max_angle=max_angle,
        )
        self.drives.max_omega = self.safety.max_winch_speed
        self._lc = _Stamped(self.loadcells, per_sync=max(1, sum(len(ids) for ids in self.loadcells.rx_ids().values())))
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
        self.loadcell_stale = 0  # cycles that found no load-cell frame newer than the previous cycle's
        self._sensor_sync = None
        fd = fd_buses(raw)  # buses with fd = true: the SYNCs sent there are CAN FD frames
        if self.lc_trigger == "sync" and self.sensor_bus not in self.drive_bus_names:
            self._sensor_sync = frame(SYNC_ID, b"", self.sensor_bus in fd)
        self.sensor_wait = self.safety.sensor_wait
        # SYNC phasing (real time): the SYNC for cycle k goes out `lead` seconds before its deadline, so that the
        # answer arrives about when the cycle is ready for it and the law runs on fresh tensions (a SYNC at the
        # cycle start waits the whole round trip inside the cycle, or, when that does not fit the sensor_wait,
        # runs on the previous answer). "auto": the LEAD_QUANTILE of the
        # measured round trips minus the median ready time (re-estimated every 64 cycles; 0 until 16 are
        # measured); a number: fixed; 0: at the cycle start.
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
            self._sync_msgs = [(b, frame(SYNC_ID, b"", b in fd)) for b in self.drive_bus_names]
        self.mailbox = PoseMailbox(
            max_age=max_age,
            clock=self.now,
            dof=rig.dof,
            max_future=max_future,
            bounds=self.pose_bounds,
            max_speed=vis_speed,
            step_tol=step_tol,
            restart_packets=restart_packets,
        )
        self.vision_poller = None
        self.zenoh_vision = None
        if self.vision_transport == "udp":
            port = self.vision_port if self.vision_port is not None else vis_port
            self.vision_poller = UdpVisionPoller(self.mailbox, port)
            self.vision_port = self.vision_poller.port
        else:
            if self.zenoh_session is None:
                raise RigError(f"{rig.source}: [vision] transport = 'zenoh' needs a Zenoh session (telemetry)")
            self.zenoh_vision = ZenohPoseReceiver(self.zenoh_session, rig.name, self.mailbox)
        self.estimator = PoseEstimator(
            rig.dof, pose_std=pose_std, accel_std=accel_std, bounds=self.pose_bounds, max_future=max_future
        )
        self.supervisor = Supervisor(self.safety, self.T)
        n_params = self.controller.outer.n_params
        self.ring = LocalRing(make_sample_dtype(rig.dof, rig.n, n_params), 8192)
        self.stats = CycleStats(200_000)
        dof, nc = rig.dof, rig.n
        self.record = DecimatingRecord(
            {
                "t": (),
                "q": (dof,),
                "q_des": (dof,),
                "e_norm": (),
                "tau_meas": (nc,),
                "tau_des": (nc,),
                "theta_hat": (n_params,),
                "delta_hat": (),
            },
            self.record_capacity,
            self.record_every,
        )
        if not self.lockstep:
            freeze_heap()  # start-up's objects out of the collector's way (a full collection is long)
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
        dur = (
            duration
            if duration is not None
            else (self.trajectory.duration if math.isfinite(self.trajectory.duration) else rig.simulation["duration"])
        )
        self.duration = float(dur)
        self.log(
            f"rig {rig.name}: {rig.dof}-DOF, {rig.n} cables, {'lockstep' if self.lockstep else 'real time'} "
            f"at {1 / self.T:.0f} Hz, buses {', '.join(self.buses)}"
        )
        self.activate()
        try:
            return self._cycles()
        finally:
            self._shutdown_io()

    def activate(self) -> None:
        """Arming: set up and enable the drives (RigError, the buses closed, if they do not answer)."""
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
        self.drives.armed = True  # from now on a drive's own state change is a fault (drivers/monitor.py)
        self.log("drives enabled; ramping to pretension")

    def _send_cycle(self, tau):
        fails = self.drives.send(self.buses, tau)
        for b, m in self._sync_msgs:
            try:
                self.buses[b].send(m, 0.0)  # never waits for room: the period is the loop's, not the bus'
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
            set_timer_slack(1)  # this thread's sleeps end on time (not SCHED_OTHER's default slack)
            freeze_heap(collect=False)  # what arming made, too (cheap: no collection)
        cycle = self.cycle = Cycle(self)
        cycle.run()
        self.last_command = cycle.d.tau_cmd.copy()  # what the loop last sent before disabling the drives
        self.t_end = self.now()
        # deactivate: every drive that can be reached (a drive whose heartbeat said it is not OPERATIONAL is
        # sent NMT start first: in STOPPED it ignores the disable), and a report of those that could not
        safe_stop = self.deactivate()
        result = cycle.result(safe_stop)
        self.series = self.record.series()
        return result

    def rejected_counts(self) -> dict:
        """Readings refused as implausible, per reason (each was treated as missing)."""
        v, d, lc, est = self.mailbox.counters, self.drives.counters, self.loadcells.counters, self.estimator
        return {
            "vision_future": v["future"],
            "vision_out_of_bounds": v["out_of_bounds"],
            "vision_jump": v["jump"],
            "vision_restart_pending": v["restart_pending"],
            "vision_late": v["late"],
            "estimator_implausible": est.implausible,
            "drive_speed": d.get("implausible", 0),
            "loadcell_saturated": lc["saturated"],
        }

    def deactivate(self) -> dict:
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
        return (
            n + dc.get("bad_dlc", 0) + dc.get("garbage", 0) + lcc.get("bad_dlc", 0) + self.mailbox.counters["malformed"]
        )

    def _send_sensor_sync(self) -> int:
        """Send the load-cell SYNC; returns the count of answered SYNCs at that moment (its answer raises it)."""
        lc = self._lc
        seen = lc.answers
        try:
            # stamped just before the send: an answer cannot complete on the bus before its SYNC was sent
            lc.sync_wall = _wall()
            lc.sync_frames = 0
            self.buses[self.sensor_bus].send(self._sensor_sync, 0.0)
        except Exception:  # noqa: BLE001 - counted; the load-cell timeout trips if it persists
            lc.sync_wall = 0.0  # no SYNC went out: no frame is its answer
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
        # receive, as wait_until spins its last stretch; sleeping in select would add its wake-up to every
        # answer's sensor-to-command time. The lockstep wait (seconds, for the robot's round) blocks.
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
