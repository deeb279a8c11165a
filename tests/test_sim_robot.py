"""sim_bus.sim_robot: the simulated robot, driven by a minimal controller made of the real drivers.

A hub process (instant mode) serves the rig's buses; the sim robot runs in a thread of the test (so the test can
read its true plant state) or, for the CLI test, as a subprocess.  The controller side is drivers.drive
(setup + lockstep enable), drivers.loadcell.LoadCells, drivers.vision.PoseMailbox on a UDP socket, following the
lockstep handshake of docs/sim_robot.md.  No timing assertions: every check is on numbers.
"""

from __future__ import annotations

import copy
import json
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time

import can
import numpy as np
import pytest

from cdpr_rt.config import load_rig, parse_rig
from cdpr_rt.control.tension import make_solver
from cdpr_rt.sim.plant import PlanarStepper, Plant
from drivers.backends import make_drives
from drivers.bus import FrameRouter, close_buses, open_buses
from drivers.cia402 import RPDO1, RPDO1_MAP, TPDO1_MAP
from drivers.loadcell import LoadCells
from drivers.vision import PoseMailbox
from sim_bus.control import HubControl, HubError
from sim_bus.hub import start_hub_process, stop_hub_process
from sim_bus.sim_robot import SimRobot, SimRobotControl, run_hosted

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RIG = os.path.join(ROOT, "config", "sim_planar4.toml")
BUSES = ["drives_a:1000000", "drives_b:1000000", "sensors:1000000"]
WAIT = 10.0  # s, bound on any single wait: only reached when something is broken (a hang), never a timing check


@pytest.fixture(scope="module")
def rig():
    return load_rig(RIG)


@pytest.fixture
def hub():
    d = tempfile.mkdtemp(prefix="simrob")
    path = os.path.join(d, "hub.sock")
    proc = start_hub_process(path, BUSES, mode="instant")
    try:
        yield path
    finally:
        stop_hub_process(proc)
        for f in os.listdir(d):
            try:
                os.unlink(os.path.join(d, f))
            except OSError:
                pass
        os.rmdir(d)


class MiniController:
    """The controller side of the lockstep handshake, built from the real drivers."""

    def __init__(self, raw: dict, socket_path: str):
        self.raw = copy.deepcopy(raw)
        for cfg in self.raw["can"]["buses"].values():
            cfg["interface"] = "sim_bus"
            cfg["socket_path"] = socket_path
        self.T = float(self.raw["control"]["period"])
        self.buses = open_buses(self.raw["can"])
        self.drives = make_drives(self.raw)
        self.lc = LoadCells(self.raw)
        self.router = FrameRouter(self.buses, [self.drives, self.lc])
        self.t = 0.0
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", 0))
        self.udp.setblocking(False)
        self.vision_port = self.udp.getsockname()[1]
        self.mailbox = PoseMailbox(max_age=0.05, dof=3, clock=lambda: self.t)
        self.poses = []
        self.drive_buses = sorted({a.bus for a in self.drives.axes})
        self._sync = can.Message(arbitration_id=0x080, is_extended_id=False, data=b"")

    def close(self):
        close_buses(self.buses)
        self.udp.close()

    def drain_vision(self):
        while True:
            try:
                buf = self.udp.recv(2048)
            except BlockingIOError:
                return
            if self.mailbox.feed(buf, now=self.t):
                self.poses.append(self.mailbox.latest())

    def wait_loadcells(self, timeout=WAIT) -> bool:
        """Wait for the round's load-cell frame (the last frame of a round), then drain everything."""
        n0 = self.lc.counters["rx"]
        deadline = time.monotonic() + timeout
        while True:
            self.router.drain(self.t)
            if self.lc.counters["rx"] > n0:
                self.router.drain(self.t)  # frames that were delivered before it, on other sockets
                self.drain_vision()
                return True
            left = deadline - time.monotonic()
            if left <= 0:
                self.router.drain(self.t)
                self.drain_vision()
                return False
            select.select([self.buses[self.lc.bus]], [], [], left)

    def send_round(self, tau):
        self.drives.send(self.buses, tau)  # CiA 402: RPDO1s + SYNC per drive bus
        if self.drives.protocol == "odrive":  # sim-only SYNC for ODrive rigs
            for b in self.drive_buses:
                self.buses[b].send(self._sync)

    def setup_and_enable(self, max_rounds=50):
        """drivers' set-up, then the lockstep enable: poll_enable / send zero torques + SYNC / wait for the
        load cells, until every drive reports enabled.  Afterwards the controller is at t = 0."""
        self.drives.setup(self.buses, timeout=WAIT)
        zeros = np.zeros(self.drives.n)
        for _ in range(max_rounds):
            self.router.drain(self.t)
            if self.drives.poll_enable(self.buses, self.t):
                self.drain_vision()
                return
            self.send_round(zeros)
            assert self.wait_loadcells(), "no load-cell frame during enable"
        raise AssertionError(f"drives not enabled: {self.drives.axis_state_names()}")

    def cycle(self, tau, timeout=WAIT) -> bool:
        """One controller cycle at self.t: send torques + SYNC, wait for the next round, t += T."""
        self.send_round(tau)
        ok = self.wait_loadcells(timeout)
        self.t += self.T
        return ok


class SimThread:
    def __init__(self, rig, socket_path, **kw):
        self.robot = SimRobot(rig, socket_path=socket_path, **kw)
        self.stop = threading.Event()
        self.result = None
        self.error = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        try:
            self.result = self.robot.run(stop_event=self.stop)
        except BaseException as exc:  # noqa: BLE001
            self.error = exc

    def __enter__(self):
        self.robot.open()
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(5.0)
        self.robot.close()
        if self.error is not None and exc[0] is None:
            raise self.error


def static_torques(rig, plant) -> np.ndarray:
    """r_p * a tension distribution of the TRUE gravity wrench at q0 (so the robot should stay put)."""
    J = plant.geometry.structure_matrix(plant.q)
    G = np.array([0.0, plant.body.mass * plant.body.gravity, 0.0])
    solver = make_solver("closed_form", 3, rig.n, rig.tension["t_min"], rig.tension["t_max"])
    res = solver.solve(J, G)
    assert res.feasible
    return rig.actuator["pulley_radius"] * res.tau


# -------------------------------------------------------------------------------------------------------------


def test_planar_stepper_matches_plant_advance(rig):
    a, b = Plant(rig), Plant(rig)
    a.qd[:] = [0.05, -0.02, 0.1]
    b.qd[:] = a.qd
    st = PlanarStepper(b)
    rng = np.random.default_rng(3)
    for k in range(30):
        tau = 0.04 * (30 + 20 * rng.random(4))
        tau[k % 4] = -0.1 if k % 7 == 0 else tau[k % 4]  # a slack cable now and then
        a.advance(tau, 0.001)
        st.advance(b, tau, 0.001)
    assert np.allclose(a.q, b.q, atol=1e-12, rtol=0) and np.allclose(a.qd, b.qd, atol=1e-10, rtol=0)
    assert np.allclose(a.tau, b.tau, atol=1e-9) and np.allclose(a.omega, b.omega, atol=1e-10)
    assert a.t == pytest.approx(b.t)
    # the step's by-products: cable lengths for the drives' position feedback, and the fixture's release test
    assert np.allclose(st.lengths, b.geometry.lengths(b.q), atol=1e-14, rtol=0)
    J = b.geometry.structure_matrix(b.q)
    G = np.array([0.0, b.body.mass * b.body.gravity, 0.0])
    tau_m = np.array([0.9, -0.2, 1.3, 1.1])  # one slack cable: no push
    expect = np.linalg.norm(J @ np.maximum(tau_m / b.rp, 0.0) - G)
    assert st.wrench_error(b, tau_m.tolist()) == pytest.approx(expect, rel=1e-12)


def test_planar_stepper_equals_plant_over_seconds_of_random_torques(rig):
    """PlanarStepper (the fast kernel) against Plant (the reference) over 2 s of periods with random torques:
    a PD wrench towards a 5 cm circle plus a random wrench, distributed by the closed-form tension solver from the
    reference's state, each torque then scaled by a random factor in [0.8, 1.2], one cable now and then pushed
    slack; both plants get the same torques. The two integrate the same equations with the same RK4 steps, so
    they differ only by the order of floating-point operations (numpy products against scalar sums): a few ulp
    per evaluation, and the loop is stable, so the differences do not grow exponentially. Summed without any
    cancellation over the n = 8000 RK4 steps they stay below n * eps * scale: 8000 * 2.2e-16 * 1 m = 2e-12 m
    for the pose, * 1 m/s for the velocity, * the largest tension of the run for the tensions. The bounds are
    these; any difference of equations (a friction term, a stage time, the slack rule) is orders
    above them."""
    a, b = Plant(rig), Plant(rig)
    st = PlanarStepper(b)
    q0 = a.q.copy()
    solver = make_solver("closed_form", 3, rig.n, rig.tension["t_min"], rig.tension["t_max"])
    G = np.array([0.0, a.body.mass * a.body.gravity, 0.0])
    kp, kd = np.array([2000.0, 2000.0, 50.0]), np.array([150.0, 150.0, 5.0])
    rng = np.random.default_rng(11)
    T = rig.control["period"]
    n = int(round(2.0 / T))
    dq = dqd = dtau = domega = tmax = 0.0
    for k in range(n):
        w = 2 * np.pi * 0.5 * k * T
        ref = q0 + np.array([0.05 * np.sin(w), 0.05 * (1 - np.cos(w)), 0.0])
        wrench = G + kp * (ref - a.q) - kd * a.qd + rng.normal(0.0, [5.0, 5.0, 0.5])
        res = solver.solve(a.geometry.structure_matrix(a.q), wrench)
        assert res.feasible, k
        tau_m = a.rp * res.tau * (1.0 + 0.2 * rng.uniform(-1.0, 1.0, rig.n))
        if k % 97 == 0:
            tau_m[k % rig.n] = -0.1  # a slack cable now and then
        a.advance(tau_m, T)
        st.advance(b, tau_m, T)
        dq = max(dq, float(np.abs(a.q - b.q).max()))
        dqd = max(dqd, float(np.abs(a.qd - b.qd).max()))
        dtau = max(dtau, float(np.abs(a.tau - b.tau).max()))
        domega = max(domega, float(np.abs(a.omega - b.omega).max()))
        tmax = max(tmax, float(a.tau.max()))
    steps = n * int(round(T / a.dt))
    eps = np.finfo(float).eps
    assert steps == 8000 and a.t == b.t
    assert dq <= steps * eps * 1.0 and dqd <= steps * eps * 1.0, (dq, dqd)
    assert dtau <= steps * eps * tmax and domega <= steps * eps * 1.0 / a.rp, (dtau, domega)
    assert a.slack_events == b.slack_events > 0
    # the run moved the platform (a test of a robot at rest would prove little): centimetres, cm/s
    assert np.linalg.norm(a.q[:2] - q0[:2]) > 0.01 or np.abs(a.qd[:2]).max() > 0.01


def test_lockstep_ideal_pretension_hold(rig, hub):
    ctl = MiniController(rig.raw, hub)
    try:
        with SimThread(rig, hub, mode="lockstep", vision_port=ctl.vision_port, ideal=True) as sim:
            robot = sim.robot
            ctl.setup_and_enable()
            assert robot.started and robot.t == 0.0 and robot.frozen
            assert list(ctl.drives.enabled) == [True] * 4
            q0 = robot.q0.copy()
            tau_s = static_torques(rig, robot.plant)
            # cycle 0's sensors (the t = 0 round): a pose at q0 captured at t = 0, tensions of zero torque
            assert ctl.poses and ctl.poses[-1].capture_time == 0.0
            assert np.allclose(ctl.poses[-1].pose[:3], q0, atol=1e-12)
            # 1) under-tensioned: stays on the fixture, exactly at q0; load cells read tau_m / r_p
            for _ in range(20):
                assert ctl.cycle(0.3 * tau_s)
            assert robot.frozen and np.array_equal(robot.plant.q, q0) and robot.t == pytest.approx(20 * ctl.T)
            assert np.allclose(ctl.lc.tension, ctl.drives.tau_sent / robot.plant.rp, atol=0.006)
            # 2) the static distribution: released at once, then it stays near q0
            hist = {}
            rel_k = None
            for k in range(20, 220):
                assert ctl.cycle(tau_s)
                if rel_k is None and not robot.frozen:
                    rel_k = k
                kk = round(robot.t / ctl.T)
                hist[kk] = (robot.plant.q.copy(), robot.plant.tau.copy(), robot.plant.omega.copy())
                # feedback of the round = the plant state at the controller's new time
                assert kk == round(ctl.t / ctl.T)
                assert np.allclose(ctl.lc.tension, robot.plant.tau, atol=0.0051)  # gain/2 quantisation
                assert np.allclose(ctl.drives.omega, robot.plant.omega, atol=2 * np.pi * 0.001 / 10 / 2 + 1e-12)
            assert rel_k == 20 and robot.released_at == pytest.approx(20 * ctl.T)
            q_end = robot.plant.q.copy()
            assert np.max(np.abs(q_end[:2] - q0[:2])) < 1e-3 and abs(q_end[2] - q0[2]) < 1e-2
            # consistent with physics: an independent Plant with the torques the drives applied
            ref = Plant(rig)
            ref.t = robot.released_at
            for _ in range(200):
                ref.advance(ctl.drives.tau_sent, ctl.T)
            assert np.allclose(ref.q, q_end, atol=1e-10) and np.allclose(ref.qd, robot.plant.qd, atol=1e-8)
            # tensions near the commanded ones (friction of the tiny shaft speeds aside)
            assert np.allclose(ctl.lc.tension, tau_s / robot.plant.rp, atol=0.5)
            # ideal vision: every 5 ms (200 Hz), no latency, pose == plant pose at capture time
            caps = [p.capture_time for p in ctl.poses]
            assert np.allclose(np.diff(caps), 0.005)
            assert caps[-1] == pytest.approx(0.22)
            for p in ctl.poses:
                kk = round(p.capture_time / ctl.T)
                if kk in hist:
                    assert np.allclose(p.pose[:3], hist[kk][0], atol=1e-12)
            st = SimRobotControl(hub).status()
            assert st["counters"]["run_rounds"] == 220 and st["released_at"] == pytest.approx(0.02)
            assert st["counters"]["barrier_timeouts"] == 0 and st["counters"]["send_fail"] == 0
            assert st["min_tension"] > 5.0 - 0.25 and st["max_tension"] < 300.0
            assert np.allclose(st["q"], q_end)
    finally:
        ctl.close()
    assert sim.result is not None and sim.result["counters"]["run_rounds"] == 220


def test_lockstep_noise_offset_latency(rig, hub):
    sr = rig.raw["sim_robot"]
    ctl = MiniController(rig.raw, hub)
    try:
        with SimThread(rig, hub, mode="lockstep", vision_port=ctl.vision_port) as sim:
            robot = sim.robot
            ctl.setup_and_enable()
            tau_s = static_torques(rig, robot.plant)
            err = []
            for _k in range(300):
                assert ctl.cycle(tau_s)
                err.append(ctl.lc.tension - robot.plant.tau)
                if ctl.poses:  # latency: the newest pose was captured on the 5 ms grid at least 4 ms ago
                    age = ctl.t - ctl.poses[-1].capture_time
                    assert sr["vision_latency"] - 1e-9 <= age <= sr["vision_latency"] + 0.005 + 1e-9
            err = np.array(err)
            assert np.allclose(err.mean(axis=0), sr["loadcell_offset"], atol=0.15)  # 0.5 N / sqrt(300)
            assert np.all(np.abs(err.std(axis=0) - sr["loadcell_noise"]) < 0.15)
            caps = np.array([p.capture_time for p in ctl.poses])
            assert np.allclose(np.diff(caps), 0.005) and caps[0] == pytest.approx(-0.005)
            assert caps[-1] == pytest.approx(0.295)
    finally:
        ctl.close()


def test_lockstep_fault_hooks(rig, hub):
    ctl = MiniController(rig.raw, hub)
    try:
        with SimThread(rig, hub, mode="lockstep", vision_port=ctl.vision_port, ideal=True) as sim:
            robot = sim.robot
            simctl = SimRobotControl(hub)
            ctl.setup_and_enable()
            tau_s = static_torques(rig, robot.plant)
            for _ in range(10):
                assert ctl.cycle(tau_s)
            # silence the load cells: the round's drive feedback arrives, the load-cell frame does not
            simctl.silence_loadcells()
            rx0 = ctl.lc.counters["rx"]
            last = ctl.drives.last_rx.copy()
            assert not ctl.cycle(tau_s, timeout=0.3)
            assert ctl.lc.counters["rx"] == rx0 and np.all(ctl.drives.last_rx > last)
            simctl.silence_loadcells(False)
            assert ctl.cycle(tau_s)
            # silence drive 1: its TPDO1 stops, the others go on
            simctl.silence_drive(1)
            last = ctl.drives.last_rx.copy()
            for _ in range(3):
                assert ctl.cycle(tau_s)
            assert ctl.drives.last_rx[1] == last[1] and np.all(ctl.drives.last_rx[[0, 2, 3]] > last[[0, 2, 3]])
            simctl.silence_drive(1, False)
            assert ctl.cycle(tau_s) and ctl.drives.last_rx[1] > last[1]
            # stop vision: no new poses
            simctl.stop_vision()
            n = len(ctl.poses)
            for _ in range(12):
                assert ctl.cycle(tau_s)
            assert len(ctl.poses) == n
            simctl.stop_vision(False)
            for _ in range(6):
                assert ctl.cycle(tau_s)
            assert len(ctl.poses) > n
            # drive fault on axis 2: EMCY + FAULT statusword in the next round; torque 0 at the drive
            simctl.drive_fault(2)
            emcy0 = ctl.drives.counters["emcy"]
            assert ctl.cycle(tau_s)
            assert ctl.drives.counters["emcy"] == emcy0 + 1 and ctl.drives.error[2] == 0x2310
            assert ctl.drives.fault[2] and not ctl.drives.enabled[2]
            assert robot.drives[2].torque == 0.0
            assert list(ctl.drives.fault[[0, 1, 3]]) == [False] * 3
            # the controller resets it through the protocol, lockstep
            for _ in range(10):
                if ctl.drives.poll_enable(ctl.buses, ctl.t):
                    break
                assert ctl.cycle(tau_s)
            assert ctl.drives.enabled.all() and not ctl.drives.fault.any()
            st = simctl.status()
            assert st["counters"]["ctl_commands"] >= 8
            simctl.close()
    finally:
        ctl.close()


def test_lockstep_odrive(rig, hub):
    raw = copy.deepcopy(rig.raw)
    raw["can"]["drives"]["protocol"] = "odrive"
    raw["safety"]["drive_watchdog"] = "off"  # no watchdog endpoints here (tests/test_odrive_watchdog.py)
    raw["can"]["drives"]["nodes"] = [1, 2, 1, 2]
    orig = parse_rig(raw, "odrive-test", os.path.dirname(RIG))
    ctl = MiniController(raw, hub)
    try:
        with SimThread(orig, hub, mode="lockstep", vision_port=ctl.vision_port, ideal=True) as sim:
            robot = sim.robot
            ctl.setup_and_enable()
            assert robot.started and robot.t == 0.0
            tau_s = static_torques(orig, robot.plant)
            for _ in range(50):
                assert ctl.cycle(tau_s)
                assert np.allclose(ctl.drives.omega, robot.plant.omega, rtol=1e-6, atol=1e-7)  # float32
            assert not robot.frozen and robot.released_at == 0.0
            assert np.allclose([d.torque for d in robot.drives], tau_s, rtol=1e-6)
            ctl_ = SimRobotControl(hub)
            ctl_.drive_fault(0)
            assert ctl.cycle(tau_s)
            assert ctl.drives.fault[0] and ctl.drives.error[0] == 0x800 and not ctl.drives.enabled[0]
            ctl_.close()
    finally:
        ctl.close()


def _exercise_realtime_robot(ctl, simctl) -> dict:
    """A real-time robot through the real drivers: blocking set-up + enable, then 60 torque commands and
    load-cell SYNCs, each answered before the next (a count, not a rate: a loaded machine only slows it down);
    the frozen plant reports tau_m / r_p on every cell, vision poses arrive on the monotonic clock. Returns the
    robot's status."""
    simctl.wait_ready(120.0)  # start-up (imports) on a loaded machine: bounds a hang only
    ctl.drives.setup(ctl.buses, timeout=WAIT)
    ctl.drives.enable(ctl.buses, timeout=WAIT)
    assert ctl.drives.enabled.all()
    ctl.t = time.monotonic()
    n0 = ctl.lc.counters["rx"]
    sync = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
    for _ in range(60):
        ctl.drives.send(ctl.buses, np.full(4, 0.2))
        ctl.buses["sensors"].send(sync)  # the rig's amplifier is SYNC-triggered ([can.loadcells] trigger)
        ctl.t = time.monotonic()
        assert ctl.wait_loadcells(), "a load-cell SYNC was not answered"
        time.sleep(0.002)
    assert ctl.lc.counters["rx"] - n0 >= 60
    assert np.allclose(ctl.lc.tension, 0.2 / 0.04, atol=0.006)  # frozen: tau_m / r_p
    assert ctl.poses and abs(ctl.poses[-1].capture_time - time.monotonic()) < 1.0
    st = simctl.status()
    assert st["frozen"] and st["counters"]["rounds"] > 50
    return st


def test_realtime_subprocess_cli_sigterm(rig, hub, tmp_path):
    """The CLI entry as a process, realtime mode: blocking set-up + enable, feedback, load cells at 1 kHz,
    vision on the monotonic clock; SIGTERM writes the status file and exits 0."""
    ctl = MiniController(rig.raw, hub)
    status = tmp_path / "status.json"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sim_bus.sim_robot",
            "--rig",
            RIG,
            "--socket",
            hub,
            "--mode",
            "realtime",
            "--vision-port",
            str(ctl.vision_port),
            "--ideal",
            "--status-file",
            str(status),
            "--duration",
            "30",
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        with SimRobotControl(hub) as simctl:
            _exercise_realtime_robot(ctl, simctl)
    finally:
        ctl.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            rc = proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            rc = proc.wait(5)
        err = proc.stderr.read().decode()
        proc.stderr.close()
    assert rc == 0, err
    st = json.loads(status.read_text())
    assert st["mode"] == "realtime" and st["frozen"] and st["counters"]["loadcell_frames"] > 50
    assert "stopped" in err


# ---- real-time frame handling without a hub (stub buses) -----------------------------------------------------


class _StubBus:
    def __init__(self):
        self.sent = []

    def send(self, msg, timeout=None):
        self.sent.append(msg)


def _enabled_realtime_robot(rig):
    """A realtime SimRobot on stub buses whose four drives are mapped and enabled by SDO, as the drivers set them
    up (CiA 301 expedited downloads through the device's own object dictionary)."""
    r = SimRobot(rig, socket_path="/nonexistent/hub.sock", mode="realtime")
    r.buses = {b: _StubBus() for b in ("drives_a", "drives_b", "sensors")}

    def sdo(d, index, sub, fmt, value):
        n = struct.calcsize(fmt)
        data = struct.pack("<BHB", 0x23 | ((4 - n) << 2), index, sub) + struct.pack(fmt, value).ljust(4, b"\0")
        rep = d.on_frame(can.Message(arbitration_id=0x600 + d.node, is_extended_id=False, data=data))
        assert rep and rep[0].data[0] == 0x60, f"SDO 0x{index:04X}.{sub} refused: {bytes(rep[0].data).hex()}"

    for d in r.drives:
        d.on_frame(can.Message(arbitration_id=0, is_extended_id=False, data=bytes([0x80, d.node])))  # pre-op
        for comm, mapidx, cob, entries in (
            (0x1400, 0x1600, 0x200 + d.node, RPDO1_MAP),
            (0x1800, 0x1A00, 0x180 + d.node, TPDO1_MAP),
        ):
            sdo(d, comm, 1, "<I", 0x80000000 | cob)
            sdo(d, comm, 2, "<B", 1)
            sdo(d, mapidx, 0, "<B", 0)
            for k, e in enumerate(entries):
                sdo(d, mapidx, k + 1, "<I", e)
            sdo(d, mapidx, 0, "<B", len(entries))
            sdo(d, comm, 1, "<I", cob)
        sdo(d, 0x6060, 0, "<b", 10)
        d.on_frame(can.Message(arbitration_id=0, is_extended_id=False, data=bytes([0x01, d.node])))  # start
        for cw in (0x06, 0x07, 0x0F):
            d._controlword(cw)
        assert d.is_enabled
    r.frozen = False
    r.t0_mono = time.monotonic()
    return r


def _rpdo(node, raw_torque):
    return can.Message(arbitration_id=0x200 + node, is_extended_id=False, data=RPDO1.pack(0x0F, raw_torque))


SYNC = can.Message(arbitration_id=0x080, is_extended_id=False, data=b"")


def test_a_robot_that_fell_behind_acts_on_the_newest_sync_only(rig):
    """Three cycles waiting on drives_a (RPDOs + SYNC each, the SYNCs stamped at one instant): one plant step,
    one TPDO per drive, the newest torques applied, two SYNCs counted as coalesced; one cycle alone is one
    plant step as usual. (Unstamped SYNCs would each take the time the robot reaches them, so on a slow machine the
    older ones could step the plant too; SYNCs stamped 1 ms apart are the next test.)"""
    r = _enabled_realtime_robot(rig)
    bus = r.buses["drives_a"]
    nodes = [r.drives[i].node for i in r.devs_on["drives_a"]]
    time.sleep(0.002)  # the SYNCs come after the robot's t = 0
    stamp = time.time()
    batch = []
    for raw in (100, 200, 300):
        batch += [_rpdo(n, raw) for n in nodes] + [
            can.Message(arbitration_id=0x080, is_extended_id=False, data=b"", timestamp=stamp)
        ]
    steps0 = r.counters["sync_steps"]
    r._last_sync_step = -1.0
    time.sleep(0.002)
    r._on_batch("drives_a", batch)
    assert r.counters["sync_coalesced"] == 2
    assert r.counters["sync_steps"] == steps0 + 1
    tpdo1 = [m for m in bus.sent if m.arbitration_id in {0x180 + n for n in nodes}]
    assert sorted(m.arbitration_id for m in tpdo1) == sorted(0x180 + n for n in nodes)  # one each
    for i in r.devs_on["drives_a"]:
        assert r.drives[i]._get(0x6071) == 300  # the newest command
    bus.sent.clear()
    r._last_sync_step = -1.0
    time.sleep(0.002)
    r._on_batch("drives_a", [_rpdo(n, 50) for n in nodes] + [SYNC])
    assert r.counters["sync_coalesced"] == 2 and len(bus.sent) == len(nodes)
    assert all(r.drives[i]._get(0x6071) == 50 for i in r.devs_on["drives_a"])
    # the load-cell bus: two SYNCs waiting get one answer; an error frame of class 0x080 (bus error) among them
    # is no SYNC: it is counted as an error frame, not skipped
    lc0, err0 = r.counters["loadcell_frames"], r.counters["error_frames"]
    busy = can.Message(arbitration_id=0x080, is_error_frame=True, data=bytes(8))
    r._on_batch("sensors", [SYNC, busy, SYNC])
    assert r.counters["loadcell_frames"] == lc0 + 1 and r.counters["sync_coalesced"] == 3
    assert r.counters["error_frames"] == err0 + 1


def test_late_syncs_reach_the_plant_at_their_own_times_with_their_own_torques(rig):
    """Three stamped cycles waiting on drives_a (SYNCs 3, 2 and 1 ms ago): the plant is advanced to each SYNC's
    time with the torque applied until then (the one from before the stretch, then the first and second
    command), the newest torque is applied at the last SYNC, and only the last SYNC is answered. Integrating the
    stretch in one step with the old torque would delay the actuation by the stretch."""
    r = _enabled_realtime_robot(rig)
    bus = r.buses["drives_a"]
    idx = r.devs_on["drives_a"]
    nodes = [r.drives[i].node for i in idx]
    steps = []
    advance = r._advance

    def spy(duration):
        steps.append((r.t, duration, r.applied_torque()[idx].copy()))
        advance(duration)

    r._advance = spy
    r._last_sync_step = -1.0
    r.t = time.monotonic() - r.t0_mono - 0.010  # the plant's last step was 10 ms ago
    wall0 = time.time()
    batch = []
    for raw, ago in ((100, 0.003), (200, 0.002), (300, 0.001)):
        batch += [_rpdo(n, raw) for n in nodes] + [
            can.Message(arbitration_id=0x080, is_extended_id=False, data=b"", timestamp=wall0 - ago)
        ]
    r._on_batch("drives_a", batch)
    assert r.counters["sync_coalesced"] == 2 and r.counters["sync_steps"] == 3
    assert len(steps) == 3
    ends = [t + d for t, d, _ in steps]
    t_sync = [wall0 - ago - r._epoch - r.t0_mono for ago in (0.003, 0.002, 0.001)]
    assert np.allclose(ends, t_sync, atol=2e-4)  # each step ends at its SYNC (stamp -> monotonic)
    assert np.allclose(np.diff(ends), 0.001, atol=1e-6)
    tau_final = r.applied_torque()[idx]
    assert np.all(np.abs(tau_final) > 0)
    assert np.allclose(steps[0][2], 0.0)  # before the stretch: no torque yet
    assert np.allclose(steps[1][2], tau_final / 3) and np.allclose(steps[2][2], 2 * tau_final / 3)
    tpdo1 = [m for m in bus.sent if m.arbitration_id in {0x180 + n for n in nodes}]
    assert sorted(m.arbitration_id for m in tpdo1) == sorted(0x180 + n for n in nodes)  # answered once
    # a stamp from the future or older than the last step is not trusted: the wall clock is used
    assert r._sync_time(can.Message(arbitration_id=0x80, timestamp=time.time() + 5.0)) <= time.monotonic()
    assert r._sync_time(can.Message(arbitration_id=0x80, timestamp=1.0)) >= r._last_sync_step


def test_pdo_mapping_cache_follows_sdo_writes(rig):
    """The compiled TPDO1 layout is rebuilt after the mapping is changed by SDO: statusword only -> 2 bytes."""
    r = _enabled_realtime_robot(rig)
    d = r.drives[0]
    assert len(d._sync_tpdos()[0].data) == 6  # statusword + velocity actual
    d.nmt = 0x7F  # mapping writes need pre-operational
    for index, sub, fmt, v in (
        (0x1800, 1, "<I", 0x80000000 | (0x180 + d.node)),
        (0x1A00, 0, "<B", 0),
        (0x1A00, 0, "<B", 1),
        (0x1800, 1, "<I", 0x180 + d.node),
    ):
        n = struct.calcsize(fmt)
        data = struct.pack("<BHB", 0x23 | ((4 - n) << 2), index, sub) + struct.pack(fmt, v).ljust(4, b"\0")
        rep = d.on_frame(can.Message(arbitration_id=0x600 + d.node, is_extended_id=False, data=data))
        assert rep[0].data[0] == 0x60
    out = d._sync_tpdos()
    assert len(out[0].data) == 2 and struct.unpack("<H", out[0].data)[0] == d._get(0x6041)


def test_realtime_plant_dt_is_used_in_real_time_only_and_checked(rig):
    rt = SimRobot(rig, socket_path="/nonexistent/hub.sock", mode="realtime")
    ls = SimRobot(rig, socket_path="/nonexistent/hub.sock", mode="lockstep")
    assert rt.plant.dt == rig.raw["sim_robot"]["realtime_plant_dt"] == 0.001
    assert ls.plant.dt == rig.simulation["plant_dt"] == 0.00025
    bad = copy.deepcopy(rig)
    bad.raw["sim_robot"]["realtime_plant_dt"] = 0.5
    with pytest.raises(ValueError, match=r"\[sim_robot\].realtime_plant_dt"):
        SimRobot(bad, socket_path="/nonexistent/hub.sock", mode="realtime")


# ---- the robot inside the hub's process (cdpr-rt sim-robot --host-hub, the real-time default of SimRig) -------


def test_robot_inside_the_hub_process_serves_the_same_protocols(rig, tmp_path):
    """`sim-robot --host-hub`: one process is the hub and the robot. It serves the hub's protocol at once and
    starts the robot on the hub command robot_start (with the controller's vision port); then the same set-up,
    enable, feedback and load cells as the robot in its own process; its control channel works; a stop command
    ends the process (exit 0) with the status file written."""
    path = str(tmp_path / "hub.sock")
    status = tmp_path / "status.json"
    argv = [
        sys.executable,
        "-m",
        "cdpr_rt.cli",
        "sim-robot",
        "--rig",
        RIG,
        "--socket",
        path,
        "--mode",
        "realtime",
        "--host-hub",
        "--ideal",
        "--status-file",
        str(status),
    ]
    proc = start_hub_process(path, argv=argv, timeout=60.0, cwd=ROOT)
    ctl = None
    try:
        with HubControl(path) as hc:
            assert hc.ping()["pid"] == proc.pid
            assert sorted(hc.ping()["channels"]) == ["drives_a", "drives_b", "sensors"]
            st = hc.request("robot_status")
            assert st["started"] is False and st["status"]["counters"]["rounds"] == 0
            with pytest.raises(HubError, match="vision_port"):
                hc.request("robot_start", vision_port="abc")
            ctl = MiniController(rig.raw, path)
            hc.request("robot_start", vision_port=ctl.vision_port)
            with pytest.raises(HubError, match="already running"):
                hc.request("robot_start", vision_port=ctl.vision_port)
        with SimRobotControl(path) as simctl:
            st = _exercise_realtime_robot(ctl, simctl)
            assert st["counters"]["frames_rx"] > 100
            simctl.stop()
        assert proc.wait(10) == 0
    finally:
        if ctl is not None:
            ctl.close()
        stop_hub_process(proc)
    st = json.loads(status.read_text())
    assert st["mode"] == "realtime" and st["frozen"] and st["counters"]["loadcell_frames"] > 50
    assert not os.path.exists(path)  # the hub removed its socket on the way out


def test_host_hub_needs_real_time(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "cdpr_rt.cli",
            "sim-robot",
            "--rig",
            RIG,
            "--socket",
            str(tmp_path / "h.sock"),
            "--mode",
            "lockstep",
            "--host-hub",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "--host-hub needs --mode realtime" in r.stderr


def test_odrive_robot_inside_a_hub_thread(rig, tmp_path):
    """run_hosted (hub + robot, one loop) with the ODrive CANSimple drives, in a thread of the test: set-up,
    enable, torques and load cells through the real drivers, then a stop command ends the loop."""
    raw = copy.deepcopy(rig.raw)
    raw["can"]["drives"]["protocol"] = "odrive"
    raw["safety"]["drive_watchdog"] = "off"  # no watchdog endpoints here (tests/test_odrive_watchdog.py)
    raw["can"]["drives"]["nodes"] = [1, 2, 1, 2]
    orig = parse_rig(raw, "odrive-test", os.path.dirname(RIG))
    path = str(tmp_path / "hub.sock")
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    port = udp.getsockname()[1]
    udp.close()
    served, box = threading.Event(), {}

    def serve():
        try:
            box["status"] = run_hosted(
                orig,
                socket_path=path,
                vision_port=port,
                ideal=True,
                on_serving=lambda h: (box.__setitem__("hub", h), served.set()),
            )
        except BaseException as exc:  # noqa: BLE001 - reported to the test
            box["error"] = exc
            served.set()

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    ctl = None
    try:
        assert served.wait(30) and "error" not in box, box.get("error")
        ctl = MiniController(raw, path)
        ctl.udp.close()  # the robot sends its poses to `port` (chosen above)
        ctl.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        ctl.udp.bind(("127.0.0.1", port))
        ctl.udp.setblocking(False)
        with SimRobotControl(path) as simctl:
            st = _exercise_realtime_robot(ctl, simctl)
            assert st["protocol"] == "odrive"
            simctl.stop()
        th.join(10)
        assert not th.is_alive() and "error" not in box, box.get("error")
        assert box["status"]["counters"]["frames_rx"] > 100
    finally:
        if ctl is not None:
            ctl.close()
        if th.is_alive() and "hub" in box:
            box["hub"].stop()
            th.join(10)
