"""Fault runs in lockstep: the sim_bus hub and the simulated robot (child processes, stopped by PID), the real
Runtime on them (a thread of this process), a fault injected at a given simulated time, and everything a test
needs to check the safe sequence afterwards.

    run = run_fault(tmp_path, inject=[(1.0, "silence_loadcells", {})])
    run.result["faults"][0]["trigger"], run.states, run.samples, run.bus_tail, run.robot_final

Injections are control commands of the simulated robot (docs/sim_robot.md, "Fault injection"), scheduled with
its ``at`` command, so each applies at the start of the robot round of that simulated time: the same cycle in
every run, whatever the machine's speed. ``kill_robot_at`` SIGKILLs the robot process once the loop's
clock passes that time (not cycle-exact: a signal from outside). ``stall``: ``Runtime(lockstep_stall=...)``.

What is collected:
- ``result``: Runtime.run's dict; ``runtime``: the Runtime (its supervisor, safety config, last_command);
- ``samples``: every cycle's telemetry record (t, state, tau_m, ...) from the Runtime's ring;
- ``states``: the supervisor's state transitions, e.g. ["configured -> arming", "arming -> running", ...];
- ``bus_tail``: {node: (controlword, target torque raw)} of the last CiA 402 RPDO1 each drive was sent, and
  ``bus_frames``: {node: [(controlword, torque raw), ...]} all of them, from a listening client on every drive
  bus (what was on the bus, not what the loop meant to send);
- ``robot_final``: the simulated robot's status after the loop ended (drive states, applied torques), None
  when the robot was killed or could not answer.
"""
from __future__ import annotations

import contextlib
import signal
import struct
import threading
import time
from dataclasses import dataclass, field

import can
import numpy as np

from cdpr_rt.config import load_rig
from cdpr_rt.runtime.loop import Runtime
from sim_bus.rig import simulated_rig
from sim_bus.sim_robot import SimRobotControl
from tests.conftest import CONFIG, run_in_thread

RIG = CONFIG / "sim_planar4.toml"
RPDO1 = struct.Struct("<Hh")

# Safety limits for the lockstep fault runs: lockstep has no wall-clock stalls, so the CAN sensor limits are the
# library defaults' order (sim_planar4.toml raises them to 100 ms for real time on a shared machine), and the
# arming ramp and the safe sequence are shortened so that each case is a few simulated seconds.
LOCKSTEP_SAFETY = {
    "loadcell_timeout": 0.02, "drive_timeout": 0.02, "vision_timeout": 0.06, "overrun_limit": 10,
    "arm_ramp_time": 0.5, "hold_time": 0.2, "ramp_time": 0.3, "fault_action": "hold",
}
# lockstep timeouts (wall s): a round of a running robot takes ~1 ms; these only end the waits of a robot
# that does not answer (silenced load cells, bus-off, killed)
LOCKSTEP_TIMEOUT = 3.0
MISS_WAIT = 0.01


class BusTap:
    """A listening client on each drive bus of the hub: records every CiA 402 RPDO1 (0x200 + node)."""

    def __init__(self, socket_path, channels, nodes):
        self.nodes = set(nodes)
        self.frames: dict[int, list[tuple[int, int]]] = {n: [] for n in nodes}
        self._stop = threading.Event()
        self._buses = [can.Bus(interface="sim_bus", channel=ch, socket_path=socket_path) for ch in channels]
        self._threads = [threading.Thread(target=self._read, args=(b,), daemon=True, name=f"tap-{ch}")
                         for b, ch in zip(self._buses, channels)]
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
                    return          # stopped and drained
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


@dataclass
class FaultRun:
    result: dict
    runtime: object
    samples: np.ndarray
    states: list
    bus_frames: dict
    robot_final: dict | None
    inject_t: float | None
    extra: dict = field(default_factory=dict)

    @property
    def fault(self) -> dict:
        return self.result["faults"][0]

    @property
    def bus_tail(self) -> dict:
        return {n: f[-1] for n, f in self.bus_frames.items() if f}


def lockstep_rig(safety=None, actuator=None):
    """sim_planar4 (the controller's copy) with LOCKSTEP_SAFETY and the given overrides; no telemetry."""
    rig = load_rig(RIG)
    rig.raw.pop("telemetry", None)
    rig.raw.setdefault("safety", {}).update(LOCKSTEP_SAFETY)
    rig.raw["safety"].update(safety or {})
    for k, v in (actuator or {}).items():
        rig.raw["actuator"][k] = v
        rig.actuator[k] = v
    return rig


def run_fault(tmp_path, *, inject=(), duration: float = 4.0, safety=None, actuator=None, kill_robot_at=None,
              stall=None, ideal: bool = True, wall_limit: float = 240.0) -> FaultRun:
    """One lockstep run of ``duration`` simulated seconds (arming included) with the injections
    ``[(t, cmd, args), ...]`` (robot control commands, scheduled at simulated time t); see the module doc."""
    rig = lockstep_rig(safety, actuator)
    tap = None
    final = None
    with simulated_rig(RIG, rig, make_runtime=Runtime, lockstep=True, ideal=ideal, workdir=tmp_path,
                       lockstep_timeout=LOCKSTEP_TIMEOUT, lockstep_miss_wait=MISS_WAIT,
                       lockstep_stall=stall) as (rt, sim):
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
                time.sleep(0.2)          # the hub delivers the last frames to the tap's socket
                tap.close()              # (and the tap reads what is there before it stops)
    samples = rt.ring.pop_batch()
    states = [text for _, kind, text in rt.supervisor.events if kind == "state"]
    return FaultRun(box["result"], rt, samples, states, tap.frames, final,
                    inject[0][0] if inject else kill_robot_at)


#: sim s the robot runs alone after the loop's last round where its brakes are still closing: the brakes' delay and
#: rise (20 + 20 ms on the simulated rig), shorter than the drives' heartbeat timeout (0.1 s), so that what the
#: test reads is the loop's safe stop, not the drives' own reaction to its silence
BRAKE_SETTLE = 0.06


def _robot_final(sim, t_min=None, timeout: float = 30.0):
    """The robot's status once it has applied the loop's last frames: its clock at ``t_min`` (sim s) or later,
    if given, and its round count unchanged over three polls 0.1 s apart; where brakes are still closing, after
    BRAKE_SETTLE more of sim time on its own (a robot whose rounds stopped early,
    e.g. a drive bus bus-off, is returned as it is then). None if it does not answer."""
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
            brakes = last.get("brakes", {})
            if brakes.get("enabled") and not all(brakes.get("locked", ())):
                # the brakes close in sim time, which in lockstep stops with the loop's rounds: the robot runs on
                # alone for a moment, as it does once the controller has left the bus (this test's bus tap
                # is still on it)
                ctl.free_run(BRAKE_SETTLE)
                last = ctl.status()
                last["free_run_s"] = BRAKE_SETTLE
            return last
    except (OSError, ValueError, RuntimeError):
        return None
