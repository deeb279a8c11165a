"""The lockstep test rig: the sim_bus hub and the simulated robot (child processes, stopped by PID), the real
Runtime on them (a thread of this process), faults or hostile input injected, and what a test needs to check the
loop's answer afterwards: its result, its frames on the bus and the simulated robot's true state.

Two ways to disturb the run, one result type (:class:`LockstepRun`):

- ``run_fault(tmp_path, inject=[(1.0, "silence_loadcells", {})], ...)``: robot faults. Injections are control
  commands of the simulated robot (docs/sim_robot.md, "Fault injection"), scheduled with its ``at`` command, so
  each applies at the start of the robot round of that simulated time: the same cycle in every run, whatever the
  machine's speed. ``kill_robot_at`` SIGKILLs the robot process once the loop's clock passes that time (not
  cycle-exact: a signal from outside). ``stall``: ``Runtime(lockstep_stall=...)``. Safety limits are
  LOCKSTEP_SAFETY, the plant ideal; a listening client on every drive bus records the CiA 402 RPDO1 frames.
- ``run_injected(step, duration, ...)``: input injected into the loop itself. The loop's bus drain is wrapped:
  after the frames of its cycle have been read, ``step(inj, tr)`` runs with the run time ``tr`` (s since the rig
  started running). From there it can

  - ``inj.frame(bus, id, data)``: hand a frame to the controller's router as if it had just arrived (spoofed
    feedback: it reaches the controller only, after this cycle's real frames, so it is the reading the law sees);
  - ``inj.wire(bus, id, data)``: put a frame on the virtual bus through a client of its own (it reaches every
    node, the simulated drives included: an NMT command, a controlword);
  - ``inj.vision(packet)``: send a datagram to the controller's vision socket (read in this very cycle);
  - ``inj.seq`` / ``inj.now``: the newest pose's sequence number and the loop's clock, for forged packets.

  From the first injection on, every cycle also reads the simulated robot's true state over its control channel
  (the plant's cable tensions and applied motor torques). The rig file's own safety limits apply.

What a :class:`LockstepRun` holds:

- ``result``: Runtime.run's dict (``error``: the exception run() raised instead, ``hung``: it did not end);
  ``runtime``: the Runtime (its supervisor, safety config, last_command); ``logs``: the loop's log lines;
- ``t_inject``: loop time of the first injection; ``t_fault``, ``t_end``, ``trigger``, ``fault`` from the result;
- ``samples``: every cycle's telemetry record (t, state, tau_m, ...) from the Runtime's ring, and ``states``:
  the supervisor's state transitions, e.g. ["configured -> arming", "arming -> running", ...] (run_fault);
- ``bus_frames``: {node: [(controlword, torque raw), ...]} every CiA 402 RPDO1 seen on the drive buses (what was
  on the bus, not what the loop meant to send), ``bus_tail`` the last of each (run_fault);
- ``truth``: (loop time, [true tensions], [applied motor torques]) per cycle from the first injection on, and
  ``sent``: (loop time, [torques the drivers encoded last cycle]) (run_injected);
- ``robot_final``: the simulated robot's status after the loop ended (drive states, applied torques), its brakes
  closed; None when the robot was killed or could not answer.
"""

from __future__ import annotations

import contextlib
import math
import signal
import socket
import struct
import threading
import time
from dataclasses import dataclass, field

import can
import numpy as np

from cdpr_rt.config import load_rig
from cdpr_rt.runtime.loop import Runtime
from cdpr_rt.safety.supervisor import State
from sim_bus.rig import simulated_rig
from sim_bus.sim_robot import SimRobotControl
from tests.conftest import CONFIG, run_in_thread

RIG = CONFIG / "sim_planar4.toml"
RPDO1 = struct.Struct("<Hh")
T_PERIOD = 0.001  # s, the rig's control period

# Safety limits for the lockstep fault runs: lockstep has no wall-clock stalls, so the CAN sensor limits are the
# library defaults' order (sim_planar4.toml raises them to 100 ms for real time on a shared machine), and the
# arming ramp and the safe sequence are shortened so that each case is a few simulated seconds.
LOCKSTEP_SAFETY = {
    "loadcell_timeout": 0.02,
    "drive_timeout": 0.02,
    "vision_timeout": 0.06,
    "overrun_limit": 10,
    "arm_ramp_time": 0.5,
    "hold_time": 0.2,
    "ramp_time": 0.3,
    "fault_action": "hold",
}
# lockstep timeouts (wall s), far above a running robot's round: they only end the waits of a robot that does not
# answer (silenced load cells, bus-off, killed)
LOCKSTEP_TIMEOUT = 3.0
MISS_WAIT = 0.01
WALL_LIMIT = 120.0  # s: an injected run that has not ended by then is a hang

#: sim s the robot runs alone after the loop's last round where its brakes are still closing: the brakes' delay and
#: rise (20 + 20 ms on the simulated rig), shorter than the drives' heartbeat timeout (0.1 s), so that what the
#: test reads is the loop's safe stop, not the drives' own reaction to its silence
BRAKE_SETTLE = 0.06


# ---- the rig and the robot ----------------------------------------------------------------------------------


def lockstep_rig(safety=None, actuator=None, *, lockstep_safety: bool = True, mutate=None, path=RIG):
    """sim_planar4 (or the rig file ``path``; the controller's copy) without telemetry; with LOCKSTEP_SAFETY
    (``lockstep_safety``) and the given [safety] / [actuator] overrides; ``mutate(rig)`` last."""
    rig = load_rig(path)
    rig.raw.pop("telemetry", None)
    if lockstep_safety:
        rig.raw.setdefault("safety", {}).update(LOCKSTEP_SAFETY)
        rig.raw["safety"].update(safety or {})
    for k, v in (actuator or {}).items():
        rig.raw["actuator"][k] = v
        rig.actuator[k] = v
    if mutate:
        mutate(rig)
    return rig


def on_cycle(rt, fn):
    """Call ``fn(t)`` in every cycle of ``rt``'s loop, right after its bus drain (the frames of the cycle read).
    An exception of ``fn`` is kept in the returned list, not raised into the loop."""
    errors = []
    orig = rt.router.drain

    def drain(t):
        n = orig(t)
        try:
            fn(t)
        except Exception as exc:  # noqa: BLE001 - a harness error is reported by the test, not the loop's
            errors.append(exc)
        return n

    rt.router.drain = drain
    return errors


def _settle_brakes(ctl, status):
    """``status`` as it is, or, where the robot's brakes are still closing, its status after BRAKE_SETTLE of sim
    time on its own: the brakes close in sim time, which in lockstep stops with the loop's rounds, so the robot
    runs on alone for a moment, as it does once the controller has left the bus."""
    brakes = status.get("brakes", {})
    if brakes.get("enabled") and not all(brakes.get("locked", ())):
        ctl.free_run(BRAKE_SETTLE)
        status = ctl.status()
        status["free_run_s"] = BRAKE_SETTLE
    return status


def _robot_final(sim, t_min=None, timeout: float = 30.0):
    """The robot's status once it has applied the loop's last frames: its clock at ``t_min`` (sim s) or later,
    if given, and its round count unchanged over three polls 0.1 s apart; then its brakes settled
    (a robot whose rounds stopped early, e.g. a drive bus bus-off, is returned as it is then). None if it does
    not answer."""
    try:
        with SimRobotControl(sim.socket, timeout=5.0) as ctl:
            end = time.monotonic() + timeout
            last, same = ctl.status(), 0
            while time.monotonic() < end:
                time.sleep(0.1)
                st = ctl.status()
                same = same + 1 if st["counters"]["rounds"] == last["counters"]["rounds"] else 0
                last = st
                if same >= 3 and (t_min is None or st["t"] >= t_min - 1e-9 or same >= 20):
                    break
            return _settle_brakes(ctl, last)
    except (OSError, ValueError, RuntimeError):
        return None


class BusTap:
    """A listening client on each drive bus of the hub: records every CiA 402 RPDO1 (0x200 + node)."""

    def __init__(self, socket_path, channels, nodes):
        self.nodes = set(nodes)
        self.frames: dict[int, list[tuple[int, int]]] = {n: [] for n in nodes}
        self._stop = threading.Event()
        self._buses = [can.Bus(interface="sim_bus", channel=ch, socket_path=socket_path) for ch in channels]
        self._threads = [
            threading.Thread(target=self._read, args=(b,), daemon=True, name=f"tap-{ch}")
            for b, ch in zip(self._buses, channels)
        ]
        for th in self._threads:
            th.start()

    def _read(self, bus):
        while True:
            stopping = self._stop.is_set()
            try:
                msg = bus.recv(0.0 if stopping else 0.05)
            except Exception:  # noqa: BLE001 - the hub went away: nothing more to record
                return
            if msg is None:
                if stopping:
                    return  # stopped and drained
                continue
            if msg.is_error_frame or msg.is_remote_frame:
                continue
            node = msg.arbitration_id - 0x200
            if node in self.nodes and len(msg.data) == RPDO1.size:
                self.frames[node].append(RPDO1.unpack(bytes(msg.data)))

    def close(self):
        self._stop.set()
        for th in self._threads:
            th.join(2.0)
        for b in self._buses:
            with contextlib.suppress(Exception):
                b.shutdown()


# ---- the result ---------------------------------------------------------------------------------------------


@dataclass
class LockstepRun:
    result: dict | None
    runtime: object
    error: BaseException | None = None
    hung: bool = False
    t_inject: float | None = None  # loop time of the first injection (run_fault: its scheduled time)
    logs: list = field(default_factory=list)
    samples: np.ndarray | None = None
    states: list = field(default_factory=list)
    bus_frames: dict = field(default_factory=dict)
    truth: list = field(default_factory=list)  # (loop time, [true tensions], [applied motor torques])
    sent: list = field(default_factory=list)  # (loop time, [torques the drivers encoded last cycle])
    robot_final: dict | None = None

    # -- from the result and the runtime
    @property
    def fault(self) -> dict:
        return self.result["faults"][0]

    @property
    def trigger(self):
        f = (self.result or {}).get("faults") or []
        return f[0]["trigger"] if f else None

    @property
    def t_fault(self):
        f = (self.result or {}).get("faults") or []
        return f[0]["t"] if f else None

    @property
    def t_end(self):
        return (self.result or {}).get("t_end")

    @property
    def t_stop(self):
        """When the graceful stop began (the end of the trajectory), None if it never did."""
        for t, kind, text in (self.result or {}).get("events", []):
            if kind == "state" and "-> stopping" in text:
                return t
        return None

    @property
    def last_command(self):
        return getattr(self.runtime, "last_command", None)

    @property
    def brakes(self) -> bool:
        """The rig's winches have holding brakes ([actuator] brake)."""
        return getattr(self.runtime, "brakes", False)

    @property
    def hold_time(self) -> float:
        return self.runtime.safety.hold_time

    @property
    def ramp_time(self) -> float:
        return self.runtime.safety.ramp_time

    @property
    def bus_tail(self) -> dict:
        return {n: f[-1] for n, f in self.bus_frames.items() if f}

    # -- checks and figures
    def assert_safe_end(self):
        """After a fault: the hold ran for hold_time, then (with brakes) the drives were disabled from the held
        torque, never zero first, or (without) the torques ramped to zero over ramp_time."""
        seq = self.hold_time + (0.0 if self.brakes else self.ramp_time)
        assert self.t_end - self.t_fault >= seq - 2 * T_PERIOD, (self.t_end, self.t_fault, seq)
        if self.brakes:
            assert np.any(self.last_command != 0.0), self.last_command
        else:
            assert np.all(self.last_command == 0.0), self.last_command

    def window(self, until: str = "safe"):
        """True tensions from the injection to: the fault ("fault"); the end of the fault's hold, or the start
        of the graceful stop when there was no fault ("safe": what the input and the safe command did, not the
        ramp down to zero torque that ends every run); the end of the run ("end")."""
        tf = self.t_fault if self.t_fault is not None else (self.t_stop or self.t_end)
        t1 = {
            "fault": tf,
            "end": self.t_end,
            "safe": self.t_fault + 0.5 if self.t_fault is not None else (self.t_stop or self.t_end),
        }[until]
        rows = [r for r in self.truth if self.t_inject is not None and self.t_inject <= r[0] <= (t1 or math.inf)]
        return rows

    def tension_range(self, until: str = "safe"):
        rows = self.window(until)
        if not rows:
            return (math.nan, math.nan)
        a = np.array([r[1] for r in rows])
        return float(a.min()), float(a.max())

    def longest_below(self, threshold: float, until: str = "fault") -> float:
        """Longest stretch (s) with some true tension below ``threshold``."""
        best = run = 0.0
        prev = None
        for t, ten, _ in self.window(until):
            if min(ten) < threshold:
                run += (t - prev) if prev is not None else 0.0
                best = max(best, run)
            else:
                run = 0.0
            prev = t
        return best

    def max_abs_torque(self) -> float:
        vals = [abs(x) for _, _, tm in self.truth for x in tm] + [abs(x) for _, tq in self.sent for x in tq]
        return max(vals) if vals else 0.0

    def row(self, name: str, t_min: float) -> str:
        lo, hi = self.tension_range("safe")
        outcome = f"fault {self.trigger}, safe stop" if self.trigger else "ignored and counted"
        tf = "-" if self.t_fault is None else f"{(self.t_fault - self.t_inject) * 1e3:.0f} ms"
        te = "-" if self.t_end is None or self.t_inject is None else f"{self.t_end - self.t_inject:.2f} s"
        return f"| {name} | {outcome} | {tf} | {te} | {lo:.1f} | {hi:.1f} |"


# ---- robot faults -------------------------------------------------------------------------------------------


def run_fault(
    tmp_path,
    *,
    inject=(),
    duration: float = 4.0,
    safety=None,
    actuator=None,
    kill_robot_at=None,
    stall=None,
    ideal: bool = True,
    wall_limit: float = 240.0,
    path=RIG,
    mutate=None,
) -> LockstepRun:
    """One lockstep run of ``duration`` simulated seconds (arming included) with the injections
    ``[(t, cmd, args), ...]`` (robot control commands, scheduled at simulated time t) on sim_planar4 or the rig
    file ``path``; ``mutate(rig)`` changes the controller's copy of the rig last; see the module doc."""
    rig = lockstep_rig(safety, actuator, path=path, mutate=mutate)
    tap = None
    final = None
    with simulated_rig(
        path,
        rig,
        make_runtime=Runtime,
        lockstep=True,
        ideal=ideal,
        workdir=tmp_path,
        lockstep_timeout=LOCKSTEP_TIMEOUT,
        lockstep_miss_wait=MISS_WAIT,
        lockstep_stall=stall,
    ) as (rt, sim):
        try:
            axes = rt.drives.axes
            tap = BusTap(sim.socket, sorted({a.bus for a in axes}), [a.node for a in axes])
            with SimRobotControl(sim.socket, timeout=10.0) as ctl:
                ctl.wait_ready(30.0)
                for t, cmd, args in inject:
                    ctl.at(t, cmd, **args)
            th, box = run_in_thread(rt, duration)
            if kill_robot_at is not None:
                end = time.monotonic() + wall_limit
                while th.is_alive() and rt.now() < kill_robot_at and time.monotonic() < end:
                    time.sleep(0.002)
                sim.robot.send_signal(signal.SIGKILL)
                sim.robot.wait(10)
            th.join(wall_limit)
            assert not th.is_alive(), f"the loop did not end within {wall_limit} s of wall time"
            if "error" in box:
                raise box["error"]
            if kill_robot_at is None:
                # the disable frames after the last cycle are one robot round, and without brakes the
                # zero-torque frames before them one more
                final = _robot_final(sim, rt.t_end + (1 if rt.brakes else 2) * rt.T)
        finally:
            if tap is not None:
                time.sleep(0.2)  # the hub delivers the last frames to the tap's socket
                tap.close()  # (and the tap reads what is there before it stops)
    samples = rt.ring.pop_batch()
    states = [text for _, kind, text in rt.supervisor.events if kind == "state"]
    return LockstepRun(
        box["result"],
        rt,
        samples=samples,
        states=states,
        bus_frames=tap.frames,
        robot_final=final,
        t_inject=inject[0][0] if inject else kill_robot_at,
    )


# ---- input injected into the loop ---------------------------------------------------------------------------


class Injector:
    """The ``inj`` a scenario's ``step(inj, tr)`` is handed every running cycle (see the module doc)."""

    def __init__(self, rt, sim, step):
        self.rt, self.sim, self.step = rt, sim, step
        self.t_running = None
        self.t_inject = None
        self.truth = []
        self.sent = []
        self.active = False
        self.ctl = SimRobotControl(sim.socket, timeout=5.0)
        self._wire = {}
        self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.now = 0.0
        self.errors = on_cycle(rt, self._cycle)

    @property
    def seq(self) -> int:
        p = self.rt.mailbox.latest()
        return 0 if p is None else p.seq

    def latest_pose(self):
        p = self.rt.mailbox.latest()
        return None if p is None else list(p.pose[: self.rt.rig.dof])

    def _cycle(self, t):
        self.now = t
        sup = self.rt.supervisor
        if self.t_running is None and sup.state == State.RUNNING:
            self.t_running = t
        if self.t_running is None:
            return
        self.active = False
        self.step(self, t - self.t_running)
        if self.active and self.t_inject is None:
            self.t_inject = t
        if self.t_inject is not None:
            st = self.ctl.status()
            self.truth.append((t, st["tension"], st["tau_m"]))
            self.sent.append((t, self.rt.drives.tau_sent.tolist()))

    # ---- injections ------------------------------------------------------------------------------------------
    def frame(self, bus: str, can_id: int, data: bytes, **kw):
        self.active = True
        msg = can.Message(arbitration_id=can_id, data=bytes(data), is_extended_id=False, **kw)
        self.rt.router.dispatch(bus, msg, self.now)

    def wire(self, bus: str, can_id: int, data: bytes):
        self.active = True
        b = self._wire.get(bus)
        if b is None:
            b = self._wire[bus] = can.Bus(interface="sim_bus", channel=bus, socket_path=self.sim.socket)
        b.send(can.Message(arbitration_id=can_id, data=bytes(data), is_extended_id=False))

    def vision(self, packet: bytes):
        self.active = True
        self._udp.sendto(packet, ("127.0.0.1", self.rt.vision_port))

    def mark(self):
        """Count this cycle as an injection without sending anything (e.g. a command-channel request)."""
        self.active = True

    def close(self):
        for b in self._wire.values():
            with contextlib.suppress(Exception):
                b.shutdown()
        with contextlib.suppress(Exception):
            self.ctl.close()
        self._udp.close()


def run_injected(step, duration: float, *, mutate=None, tmp_path=None, commands=None) -> LockstepRun:
    """A lockstep run of ``duration`` s (run time) on the simulated default rig with ``step`` injecting.

    Arming is retried once if the drives' SDO set-up timed out before anything was injected (canopen's SDO
    timeout is wall-clock; on a loaded 2-core machine an answer can miss it): that is the machine, not the
    input under test."""
    run = _run_injected(step, duration, mutate=mutate, tmp_path=tmp_path, commands=commands)
    if run.error is not None and run.t_inject is None and "did not arm" in str(run.error):
        run = _run_injected(step, duration, mutate=mutate, tmp_path=None, commands=commands)
    return run


def _run_injected(step, duration: float, *, mutate=None, tmp_path=None, commands=None) -> LockstepRun:
    rig = lockstep_rig(lockstep_safety=False, mutate=mutate)
    logs = []
    kw = {"log": logs.append}
    if commands is not None:
        kw["commands"] = commands(rig)
    with simulated_rig(RIG, rig, make_runtime=Runtime, lockstep=True, ideal=False, workdir=tmp_path, **kw) as (rt, sim):
        inj = Injector(rt, sim, step)
        th, box = run_in_thread(rt, duration)
        th.join(WALL_LIMIT)
        hung = th.is_alive()
        robot_final = None
        if not hung:
            with contextlib.suppress(Exception):
                robot_final = _settle_brakes(inj.ctl, inj.ctl.status())
        inj.close()
        if inj.errors:
            raise inj.errors[0]
    # (leaving the context stops the robot: a hung lockstep loop then ends on its load-cell wait)
    if hung:
        th.join(60.0)
    return LockstepRun(
        box.get("result"),
        rt,
        error=box.get("error"),
        hung=hung,
        t_inject=inj.t_inject,
        logs=logs,
        truth=inj.truth,
        sent=inj.sent,
        robot_final=robot_final,
    )
