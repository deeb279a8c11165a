"""Injection into a running lockstep Runtime against the simulated robot (tests/test_hostile_input.py,
tests/test_fuzz_lockstep.py).

The loop's bus drain is wrapped: after the frames of its cycle have been read, the scenario's ``step(inj, tr)``
runs with the run time ``tr`` (s since the rig started running). From there it can

- ``inj.frame(bus, id, data)``: hand a frame to the controller's router as if it had just arrived (spoofed
  feedback: it reaches the controller only, after this cycle's real frames, so it is the reading the law sees);
- ``inj.wire(bus, id, data)``: put a frame on the virtual bus through a client of its own (it reaches every
  node, the simulated drives included: an NMT command, a controlword);
- ``inj.vision(packet)``: send a datagram to the controller's vision socket (read in this very cycle);
- ``inj.seq`` / ``inj.now``: the newest pose's sequence number and the loop's clock, for forged packets.

From the first injection on, every cycle also reads the simulated robot's true state over its control channel
(the plant's cable tensions and applied motor torques): ``Run`` reports their extremes while the injection
lasted and up to the safe state, and the longest time a true tension spent below a threshold.
"""
from __future__ import annotations

import contextlib
import math
import socket
import threading
from dataclasses import dataclass, field

import can
import numpy as np

from cdpr_rt.config import load_rig
from cdpr_rt.runtime.loop import Runtime
from cdpr_rt.safety.supervisor import State
from sim_bus.rig import simulated_rig
from sim_bus.sim_robot import SimRobotControl
from tests.conftest import CONFIG
from tests.faultkit import BRAKE_SETTLE

RIG = CONFIG / "sim_planar4.toml"
WALL_LIMIT = 120.0          # s: a run that has not ended by then is a hang
T_PERIOD = 0.001            # s, the rig's control period


@dataclass
class Run:
    result: dict | None
    error: BaseException | None
    t_inject: float | None             # loop time of the first injection
    t_fault: float | None
    t_end: float | None
    truth: list = field(default_factory=list)   # (loop time, [true tensions], [applied motor torques])
    sent: list = field(default_factory=list)    # (loop time, [torques the drivers encoded last cycle])
    logs: list = field(default_factory=list)
    robot_after: dict | None = None
    hung: bool = False
    last_command: np.ndarray | None = None
    brakes: bool = False                # the rig's winches have holding brakes ([actuator] brake)
    hold_time: float = 0.5
    ramp_time: float = 1.0

    def assert_safe_end(self):
        """After a fault: the hold ran for hold_time, then (with brakes) the drives were disabled from the held
        torque, never zero first, or (without) the torques ramped to zero over ramp_time."""
        seq = self.hold_time + (0.0 if self.brakes else self.ramp_time)
        assert self.t_end - self.t_fault >= seq - 2 * T_PERIOD, (self.t_end, self.t_fault, seq)
        if self.brakes:
            assert np.any(self.last_command != 0.0), self.last_command
        else:
            assert np.all(self.last_command == 0.0), self.last_command

    @property
    def trigger(self):
        f = (self.result or {}).get("faults") or []
        return f[0]["trigger"] if f else None

    @property
    def t_stop(self):
        """When the graceful stop began (the end of the trajectory), None if it never did."""
        for t, kind, text in (self.result or {}).get("events", []):
            if kind == "state" and "-> stopping" in text:
                return t
        return None

    def window(self, until: str = "safe"):
        """True tensions from the injection to: the fault ("fault"); the end of the fault's hold, or the start
        of the graceful stop when there was no fault ("safe": what the input and the safe command did, not the
        ramp down to zero torque that ends every run); the end of the run ("end")."""
        tf = self.t_fault if self.t_fault is not None else (self.t_stop or self.t_end)
        t1 = {"fault": tf, "end": self.t_end,
              "safe": self.t_fault + 0.5 if self.t_fault is not None else (self.t_stop or self.t_end)}[until]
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
        outcome = (f"fault {self.trigger}, safe stop" if self.trigger else "ignored and counted")
        tf = "-" if self.t_fault is None else f"{(self.t_fault - self.t_inject) * 1e3:.0f} ms"
        te = "-" if self.t_end is None or self.t_inject is None else f"{self.t_end - self.t_inject:.2f} s"
        return f"| {name} | {outcome} | {tf} | {te} | {lo:.1f} | {hi:.1f} |"


class Injector:
    def __init__(self, rt, sim, step):
        self.rt, self.sim, self.step = rt, sim, step
        self.t_running = None
        self.t_inject = None
        self.truth = []
        self.sent = []
        self.active = False
        self._ctl = SimRobotControl(sim.socket, timeout=5.0)
        self._wire = {}
        self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.now = 0.0
        self.errors = []
        orig = rt.router.drain

        def drain(t):
            n = orig(t)
            try:
                self._cycle(t)
            except Exception as exc:  # noqa: BLE001 - a harness error is reported by the test, not the loop's
                self.errors.append(exc)
            return n
        rt.router.drain = drain

    @property
    def seq(self) -> int:
        p = self.rt.mailbox.latest()
        return 0 if p is None else p.seq

    def latest_pose(self):
        p = self.rt.mailbox.latest()
        return None if p is None else list(p.pose[:self.rt.rig.dof])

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
            st = self._ctl.status()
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
            self._ctl.close()
        self._udp.close()


def run_injected(step, duration: float, *, mutate=None, tmp_path=None, commands=None) -> Run:
    """A lockstep run of ``duration`` s (run time) on the simulated default rig with ``step`` injecting.

    Arming is retried once if the drives' SDO set-up timed out before anything was injected (canopen's SDO
    timeout is wall-clock; on a loaded 2-core machine an answer can miss it): that is the machine, not the
    input under test."""
    run = _run_injected(step, duration, mutate=mutate, tmp_path=tmp_path, commands=commands)
    if run.error is not None and run.t_inject is None and "did not arm" in str(run.error):
        run = _run_injected(step, duration, mutate=mutate, tmp_path=None, commands=commands)
    return run


def _run_injected(step, duration: float, *, mutate=None, tmp_path=None, commands=None) -> Run:
    rig = load_rig(RIG)
    rig.raw.pop("telemetry", None)
    if mutate:
        mutate(rig)
    logs = []
    kw = {"log": logs.append}
    if commands is not None:
        kw["commands"] = commands(rig)
    with simulated_rig(RIG, rig, make_runtime=Runtime, lockstep=True, ideal=False, workdir=tmp_path, **kw) as (rt, sim):
        inj = Injector(rt, sim, step)
        box = {}

        def main():
            try:
                box["result"] = rt.run(duration)
            except BaseException as exc:  # noqa: BLE001 - reported to the test
                box["error"] = exc
        th = threading.Thread(target=main, name="hostile-loop", daemon=True)
        th.start()
        th.join(WALL_LIMIT)
        hung = th.is_alive()
        robot_after = None
        if not hung:
            with contextlib.suppress(Exception):
                robot_after = inj._ctl.status()
                if robot_after["brakes"]["enabled"] and not all(robot_after["brakes"]["locked"]):
                    # lockstep time stops with the loop: the robot runs on alone while its brakes close
                    inj._ctl.free_run(BRAKE_SETTLE)
                    robot_after = inj._ctl.status()
        inj.close()
        if inj.errors:
            raise inj.errors[0]
    # (leaving the context stops the robot: a hung lockstep loop then ends on its load-cell wait)
    if hung:
        th.join(60.0)
    res = box.get("result")
    f = (res or {}).get("faults") or []
    return Run(result=res, error=box.get("error"), t_inject=inj.t_inject,
               t_fault=f[0]["t"] if f else None, t_end=(res or {}).get("t_end"), truth=inj.truth, sent=inj.sent,
               logs=logs, robot_after=robot_after, hung=hung, last_command=getattr(rt, "last_command", None),
               brakes=getattr(rt, "brakes", False), hold_time=rt.safety.hold_time, ramp_time=rt.safety.ramp_time)
