"""The fail-safe chain in simulated time: holding brakes in the simulated winches, the simulated robot's free run
when the controller is gone, and the controller killed or frozen in a lockstep run (docs/sim_robot.md, "Brakes"
and "Free run")."""

from __future__ import annotations

import copy
import os
import re
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cdpr_rt.config import load_rig, parse_rig
from cdpr_rt.model.dynamics import gravity
from cdpr_rt.sim.plant import PlanarStepper
from sim_bus.sim_robot import BrakedPlant, SimRobot, SimRobotControl, brake_options, failsafe_figures, read_trace
from tests.conftest import free_port

ROOT = Path(__file__).resolve().parent.parent
RIG = ROOT / "config" / "sim_planar4.toml"
ODRIVE_RIG = ROOT / "config" / "sim_planar4_odrive.toml"


class _Drive:
    """A duck-typed drive for the plant-level tests: the applied pulley torque and the brake request."""

    def __init__(self, torque=0.0):
        self.torque = float(torque)
        self.brake_engaged = False
        self.state = "OPERATION ENABLED"
        self.is_enabled = True


def _rig(**plant):
    rig = load_rig(RIG)
    raw = copy.deepcopy(rig.raw)
    raw.setdefault("plant", {}).update(plant)
    raw["actuator"]["brake"] = True
    return parse_rig(raw, str(RIG), RIG.parent)


def _robot(rig, fast=True):
    r = SimRobot(rig, bus_interface="rig", fast_plant=fast)
    r.drives = [_Drive() for _ in range(rig.n)]
    return r


def _balancing_torques(plant, q, t_min=20.0):
    """Pulley torques whose tensions hold the plant at rest at q (J tau = G), every tension >= t_min."""
    J = plant.geometry.structure_matrix(q)
    G = gravity(plant.body, q)
    tau0 = np.linalg.lstsq(J, G, rcond=None)[0]
    null = np.linalg.svd(J)[2][-1]
    null = null if null.sum() > 0 else -null
    alpha = max(0.0, float(np.max((t_min - tau0) / null)))
    tau = tau0 + alpha * null
    assert np.all(tau >= t_min - 1e-9) and np.linalg.norm(J @ tau - G) < 1e-9
    return tau * plant.rp  # at rest: no gearbox friction


def _run(robot, seconds, dt=0.001, on_step=None):
    qs = []
    for _ in range(int(round(seconds / dt))):
        robot._advance(dt)
        qs.append(robot.plant.q.copy())
        if on_step is not None:
            on_step(robot)
    return np.array(qs)


@pytest.mark.parametrize("fast", [True, False], ids=["stepper", "numpy"])
def test_all_brakes_engaged_hold_the_robot(fast):
    rig = _rig(brake_delay=0.0)
    robot = _robot(rig, fast)
    p = robot.plant
    p.tau_m = _balancing_torques(p, p.q)
    p.measure()
    q0 = p.q.copy()
    for d in robot.drives:
        d.brake_engaged, d.torque = True, 0.0
    robot.frozen = False  # released: only the locked cables hold it
    qs = _run(robot, 2.0)
    exc = np.max(np.linalg.norm(qs[:, :2] - q0[:2], axis=1))
    assert all(lk is not None for lk in p.locks)
    assert exc < 1e-3, f"end-effector moved {exc * 1e3:.3f} mm with every brake engaged"
    assert abs(qs[-1, 2] - q0[2]) < 1e-3
    assert np.linalg.norm(p.qd[:2]) < 1e-3
    assert p.tau.min() > 0.0  # held by every cable, none slack


def test_without_brakes_the_disabled_robot_falls():
    rig = _rig(brake=False)
    robot = _robot(rig)
    for d in robot.drives:
        d.brake_engaged, d.torque = True, 0.0
    robot.frozen = False
    qs = _run(robot, 0.5)
    assert rig.trajectory["q0"][1] - qs[-1, 1] > 0.020  # unbraked, gearbox friction only: > 20 mm in 0.5 s


@pytest.mark.parametrize("delay,hold", [(0.01, True), (0.05, True), (0.02, False), (0.05, False)])
def test_drives_disabled_mid_motion_come_to_rest_held(delay, hold):
    """Moving at the circle's speed (52 mm/s) under torques that balance gravity, then every drive disabled
    (torque 0, brake asked): the brakes lock after their delay, the robot stops within 20 mm and stays.
    ``hold``: the drives keep their torque while the brakes close (brake_hold); without, the cables are free
    for the delay: the robot drops, the pretension is lost and the robot, held by the upper cables, swings."""
    rig = _rig(brake_delay=delay, brake_hold=hold)
    robot = _robot(rig)
    p = robot.plant
    tm = _balancing_torques(p, p.q)

    def drive(r):  # hold gravity, cancel the gearbox friction: coast at ~52 mm/s
        fr = p.fv * p.omega + p.fc * np.tanh(p.fk * p.omega)
        for d, t, f in zip(r.drives, tm, fr):
            d.torque = float(t + f)

    p.qd = np.array([0.052, 0.0, 0.0])
    p.measure()
    drive(robot)
    robot.frozen = False
    _run(robot, 0.2, on_step=drive)  # moving, cables pulled
    q_ev = p.q.copy()
    v_ev = np.linalg.norm(p.qd[:2])
    assert v_ev > 0.03
    for d in robot.drives:
        d.torque, d.brake_engaged, d.state = 0.0, True, "SWITCH ON DISABLED"
    t_ev = robot.t
    qs = _run(robot, 2.0)
    exc = np.max(np.linalg.norm(qs[:, :2] - q_ev[:2], axis=1))
    assert exc < 0.020, f"excursion {exc * 1e3:.1f} mm"
    if hold:
        # at rest: < 1 mm/s; the slow rocking mode of the locked robot (rotation with translation, in which the
        # cable lengths change only at second order, held by the pretension alone) decays over seconds
        assert np.linalg.norm(p.qd[:2]) < 1e-3 and abs(p.qd[2]) < 0.01, f"not at rest 2 s after the stop: {p.qd}"
        assert np.linalg.norm(qs[-1, :2] - qs[-200, :2]) < 1e-4  # still over the last 0.2 s
        assert p.tau.min() > 1.0  # pretension kept: no slack cable
    assert all(lk is not None for lk in p.locks)
    engaged = [e["t"] for e in robot.events if e.get("brake") == "engaged"]
    assert len(engaged) == rig.n and all(abs(t - (t_ev + delay)) < 1e-6 for t in engaged)


def test_brake_slips_beyond_its_holding_torque():
    """A brake holds up to brake_torque / r_p: a weak brake lets the robot sink until the cables carry its
    weight at that tension, never beyond it."""
    rig = _rig(brake_delay=0.0, brake_torque=0.8)  # 20 N per cable at r_p = 0.04
    robot = _robot(rig)
    p = robot.plant
    p.tau_m = _balancing_torques(p, p.q, t_min=5.0)
    p.measure()
    for d in robot.drives:
        d.brake_engaged, d.torque = True, 0.0
    robot.frozen = False
    y0 = p.q[1]
    tmax = []
    _run(robot, 1.0, on_step=lambda r: tmax.append(r.plant.tau.max()))
    assert max(tmax) <= 0.8 / p.rp + 1e-6
    assert y0 - p.q[1] > 0.005  # it slipped: the two upper cables cannot carry 78 N at 20 N each


def test_braked_stepper_matches_braked_plant():
    """The scalar stepper and the numpy plant integrate the same braked dynamics (two cables locked, two
    driven)."""
    rig = _rig()
    a, b = BrakedPlant(rig), BrakedPlant(rig)
    st = PlanarStepper(a)
    tm = _balancing_torques(a, a.q)
    for p in (a, b):
        p.qd = np.array([0.03, -0.02, 0.05])
        p.tau_m = tm
        p.measure()
        p.lock(1)
        p.lock(3)
    for _ in range(300):
        st.advance(a, tm, 0.001)
        b.advance(tm, 0.001)
    assert np.allclose(a.q, b.q, atol=1e-9) and np.allclose(a.qd, b.qd, atol=1e-7)
    assert np.allclose(a.tau, b.tau, atol=1e-5)
    assert a.locks == b.locks


def test_brake_options_defaults_and_overrides():
    rig = load_rig(RIG)
    o = brake_options(rig)
    assert o["enabled"] is True and 0.01 <= o["delay"] <= 0.05 and o["torque"] > 0
    r2 = _rig(brake=False, brake_delay=0.03)
    o2 = brake_options(r2)
    assert o2["enabled"] is False and o2["delay"] == 0.03
    raw = copy.deepcopy(rig.raw)
    raw["actuator"]["brake_delay"] = "soon"
    with pytest.raises(ValueError, match="brake_delay"):
        brake_options(parse_rig(raw, str(RIG), RIG.parent))


# =============================================================================================================
# children of `cdpr-rt run` end with it
# =============================================================================================================


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state not in ("Z", "X")


def _read_until(proc, pattern, lines, timeout=120.0):
    """stderr lines of proc until one contains pattern (or it exits / timeout); returns that line or None."""
    deadline = time.monotonic() + timeout
    buf = b""
    while time.monotonic() < deadline:
        r, _, _ = select.select([proc.stderr], [], [], 0.5)
        if not r:
            if proc.poll() is not None:
                return None
            continue
        chunk = os.read(proc.stderr.fileno(), 65536)
        if not chunk:
            return None
        buf += chunk
        while b"\n" in buf or b"\r" in buf:
            cut = min(i for i in (buf.find(b"\n"), buf.find(b"\r")) if i >= 0)
            line, buf = buf[:cut].decode(errors="replace"), buf[cut + 1 :]
            lines.append(line)
            if pattern in line:
                return line
    return None


def _kill_all(pids):
    for pid in pids:
        if _alive(pid):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def test_children_end_when_run_is_killed():
    """SIGKILL of `cdpr-rt run --lockstep` (hub, simulated robot and telemetry process as children): every child
    is gone within a generous bound (PR_SET_PDEATHSIG + the getppid watch; the telemetry child's pipe)."""
    cmd = [
        sys.executable,
        "-m",
        "cdpr_rt.cli",
        "run",
        "--lockstep",
        "--rig",
        str(RIG),
        "--duration",
        "30",
        "--quiet",
        "--telemetry-port",
        str(free_port()),
    ]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    pids, lines = [], []
    try:
        up = _read_until(proc, "simulated robot up", lines)
        assert up is not None, "\n".join(lines[-30:])
        pids = [int(x) for x in re.search(r"children: ([\d ]+)", up).group(1).split()]
        tel = _read_until(proc, "telemetry on", lines, timeout=60.0)
        if tel is not None and "(process " in tel:
            pids.append(int(re.search(r"\(process (\d+)\)", tel).group(1)))
        assert len(pids) >= 2 and all(_alive(p) for p in pids)
        proc.kill()
        proc.wait(10)
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and any(_alive(p) for p in pids):
            time.sleep(0.1)
        left = [p for p in pids if _alive(p)]
        assert not left, f"children still alive 20 s after the SIGKILL of their parent: {left}"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        _kill_all(pids)
        proc.stderr.close()


# =============================================================================================================
# the controller killed or frozen in lockstep: the drives must stop it, the brakes hold the robot
# =============================================================================================================


class LockstepRig:
    """`cdpr-rt sim-rig --lockstep` and `cdpr-rt run --lockstep --connect-sim` on it, as subprocesses."""

    def __init__(self, rig_path, tmp):
        self.rig_path = str(rig_path)
        self.dir = Path(tmp)
        self.sock = str(self.dir / "hub.sock")
        self.trace = str(self.dir / "trace.jsonl")
        self.vport = _free_udp_port()
        self.rig_proc = self.ctl_proc = None
        self.rig_err = open(self.dir / "sim_rig.log", "wb")
        self.ctl_err = open(self.dir / "controller.log", "wb")

    def start(self, duration=30.0):
        self.rig_proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "cdpr_rt.cli",
                "sim-rig",
                "--rig",
                self.rig_path,
                "--socket",
                self.sock,
                "--lockstep",
                "--vision-port",
                str(self.vport),
                "--trace",
                self.trace,
            ],
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=self.rig_err,
        )
        self.ctl = SimRobotControl(self.sock, timeout=5.0)
        self._wait(lambda: os.path.exists(self.sock + ".simctl"), 120, "the simulated rig's control channel")
        self.ctl.wait_ready(60)
        self.ctl_proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "cdpr_rt.cli",
                "run",
                "--rig",
                self.rig_path,
                "--lockstep",
                "--connect-sim",
                self.sock,
                "--vision-port",
                str(self.vport),
                "--duration",
                str(duration),
                "--quiet",
                "--telemetry-port",
                str(free_port()),
            ],
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=self.ctl_err,
        )
        return self

    def _wait(self, cond, timeout, what):
        deadline = time.monotonic() + timeout
        while not cond():
            for p, name in ((self.rig_proc, "sim-rig"), (self.ctl_proc, "controller")):
                if p is not None and p.poll() is not None and name == "sim-rig":
                    raise AssertionError(f"{name} exited with {p.returncode}: " + self.logs())
            if time.monotonic() > deadline:
                raise AssertionError(f"no {what} within {timeout} s: " + self.logs())
            time.sleep(0.05)

    def logs(self) -> str:
        out = []
        for name in ("sim_rig.log", "controller.log"):
            try:
                out.append(f"--- {name}\n" + (self.dir / name).read_text(errors="replace")[-3000:])
            except OSError:
                pass
        return "\n".join(out)

    def wait_sim_time(self, t, timeout=300):
        self._wait(lambda: self.ctl.status()["t"] >= t, timeout, f"sim time {t} s")

    def close(self):
        for p in (self.ctl_proc, self.rig_proc):
            if p is not None and p.poll() is None:
                if p is self.ctl_proc:
                    p.kill()
                    try:
                        os.kill(p.pid, signal.SIGCONT)
                    except ProcessLookupError:
                        pass
                else:
                    p.terminate()
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
        if getattr(self, "ctl", None) is not None:
            self.ctl.close()
        self.rig_err.close()
        self.ctl_err.close()


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


T_EVENT = 8.0  # s of sim time: released at ~1 s, pretension ramp 1 s, the circle from ~2.3 s, tracking by ~6 s


def _check_held(r, t_ev, case):
    st = r.ctl.status()
    events, samples = read_trace(r.trace)
    fig = failsafe_figures(events, samples, t_ev)
    assert fig["enabled_at_event"] == 4, f"{case}: the controller had stopped before the event: {fig}"
    assert fig["samples"] > 900, f"{case}: the fail-safe log covers too little after the event: {fig}"
    assert fig["t_end"] >= t_ev + 2.0 - 0.003, fig
    assert all(s not in ("OPERATION ENABLED", "CLOSED_LOOP_CONTROL") for s in st["drive_states"]), (
        f"{case}: drives still enabled after the free run: {st['drive_states']} ({fig})"
    )
    assert all(st["brakes"]["locked"]), f"{case}: brakes {st['brakes']}"
    assert fig["excursion_mm"] < 20.0, f"{case}: the end-effector moved {fig['excursion_mm']} mm ({fig})"
    # The brakes close on a platform still moving at the circle's speed: the locked cables ring, and a cable
    # near t_min can touch 0 N for a few ms at some moments of the circle (docs/protocols.md, "Drive-side
    # protection": 0-12 ms measured). Held means the dip is that short and the pretension is back afterwards.
    t_min = load_rig(r.rig_path).tension["t_min"]
    assert fig["slack_ms"] <= 20.0, f"{case}: a cable stayed slack for {fig['slack_ms']} ms ({fig})"
    assert fig["end_min_tension"] > 0.5 * t_min, f"{case}: the pretension was not kept ({fig})"
    return fig


def _kill_case(rig_path, tmp):
    r = LockstepRig(rig_path, tmp).start()
    try:
        r.wait_sim_time(T_EVENT)
        r.ctl_proc.kill()
        r.ctl_proc.wait(20)
        # the robot notices the controller's hub clients are gone and free-runs [sim_robot] free_run = 5 s from
        # where its time stood (the event)
        r._wait(lambda: r.ctl.status()["free_runs"] >= 1, 120, "free run after the controller's death")
        st = r.ctl.status()
        t_ev = [e for e in st["events"] if "free_run" in e][0]["t"]
        assert T_EVENT <= t_ev < T_EVENT + 0.1 and st["t"] == pytest.approx(t_ev + 5.0, abs=1e-6)
        return _check_held(r, t_ev, "controller killed")
    finally:
        r.close()


def _freeze_case(rig_path, tmp):
    r = LockstepRig(rig_path, tmp).start()
    try:
        r.wait_sim_time(T_EVENT)
        os.kill(r.ctl_proc.pid, signal.SIGSTOP)
        time.sleep(0.5)  # a cycle in flight settles
        t_ev = r.ctl.status()["t"]
        res = r.ctl.free_run(3.0)
        assert res["t"] == pytest.approx(t_ev + 3.0, abs=1e-6)
        return _check_held(r, t_ev, "controller frozen")
    finally:
        r.close()


def test_odrive_controller_killed_watchdog_stops_brakes_hold(tmp_path):
    fig = _kill_case(ODRIVE_RIG, tmp_path)
    assert fig["stop_ms"] is not None and 100.0 <= fig["stop_ms"] <= 110.0  # the axes' 100 ms watchdog


def test_odrive_controller_frozen_watchdog_stops_brakes_hold(tmp_path):
    fig = _freeze_case(ODRIVE_RIG, tmp_path)
    assert fig["stop_ms"] is not None and 100.0 <= fig["stop_ms"] <= 110.0


def test_cia402_controller_killed_drives_stop_brakes_hold(tmp_path):
    _kill_case(RIG, tmp_path)


def test_cia402_controller_frozen_drives_stop_brakes_hold(tmp_path):
    _freeze_case(RIG, tmp_path)
