"""`cdpr-rt service` end to end on the simulated rig: the real service adapter (cdpr_rt/runtime/systemd.py +
cdpr_rt/runtime/service.py) as a subprocess, in lockstep (`--lockstep`) with the sim_bus hub and the simulated
robot that the test starts, its sd_notify messages read from a Unix datagram socket the test binds.

Only the notifications, the exit codes and the robot's final state are asserted: no wall-clock timing (lockstep
makes the loop itself independent of the machine's speed). Every process started here is stopped by its PID,
also on failure.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from cdpr_rt.config import load_rig
from sim_bus.hub import start_hub_process, stop_hub_process
from sim_bus.sim_robot import SimRobotControl, rig_bus_specs
from tests.conftest import CONFIG, ROOT

pytestmark = pytest.mark.slow

BASE_RIG = CONFIG / "sim_planar4.toml"
WAIT = 300.0  # wall s: generous bounds for a loaded machine, never asserted as timing


def _free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class NotifyListener:
    """The $NOTIFY_SOCKET end: a bound AF_UNIX datagram socket; every message kept, in order."""

    def __init__(self, path):
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.2)
        self.messages: list[str] = []
        self._cv = threading.Condition()
        self._stop = False
        self._th = threading.Thread(target=self._read, daemon=True, name="notify")
        self._th.start()

    def _read(self):
        while not self._stop:
            try:
                d = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            with self._cv:
                self.messages.extend(d.decode(errors="replace").split("\n"))
                self._cv.notify_all()

    def wait_for(self, pred, timeout=WAIT, proc=None, start=0):
        """Until a message from index ``start`` on satisfies ``pred`` (False if ``proc`` exits or on timeout)."""
        end = time.monotonic() + timeout
        with self._cv:
            while not any(pred(m) for m in self.messages[start:]):
                if proc is not None and proc.poll() is not None:
                    return False
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(min(left, 0.5))
            return True

    def lines(self, prefix):
        with self._cv:
            return [m for m in self.messages if m.startswith(prefix)]

    def close(self):
        self._stop = True
        self._th.join(2.0)
        self.sock.close()


@contextlib.contextmanager
def service_on_simulated_rig(tmp_path):
    """Hub + simulated robot (lockstep) + `cdpr-rt service --lockstep` on them, NOTIFY_SOCKET and WATCHDOG_USEC
    set; yields (service Popen, NotifyListener, robot control socket path, service log path)."""
    vision_port = _free_port(socket.SOCK_DGRAM)
    rig_path = tmp_path / "rig.toml"
    # the simulated rig with a fixed vision port (the robot must know it), telemetry on a free loopback port and
    # the lockstep fault runs' shorter safe sequence
    rig_path.write_text(
        f'extends = "{BASE_RIG}"\n'
        f"[vision]\nport = {vision_port}\n"
        f'[telemetry]\nlisten = "tcp/127.0.0.1:{_free_port()}"\nprocess = false\n'
        "[safety]\narm_ramp_time = 0.5\nhold_time = 0.2\nramp_time = 0.3\nstop_hold_time = 0.1\n"
    )
    rig = load_rig(rig_path)
    sock = str(tmp_path / "hub.sock")
    procs = []
    listener = None
    logs = []
    try:
        hub = start_hub_process(sock, rig_bus_specs(rig), mode="instant")
        procs.append(hub)
        robot_log = open(tmp_path / "robot.log", "w")
        logs.append(robot_log)
        robot = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "cdpr_rt.cli",
                "sim-robot",
                "--rig",
                str(rig_path),
                "--socket",
                sock,
                "--mode",
                "lockstep",
                "--vision-port",
                str(vision_port),
                "--ideal",
            ],
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=robot_log,
            stderr=subprocess.STDOUT,
        )
        procs.append(robot)
        with SimRobotControl(sock, timeout=5.0) as ctl:
            ctl.wait_ready(60.0)
        listener = NotifyListener(tmp_path / "notify.sock")
        env = dict(os.environ, NOTIFY_SOCKET=listener.path, WATCHDOG_USEC="200000", CDPR_SIM_BUS_SOCKET=sock)
        env.pop("WATCHDOG_PID", None)
        svc_log_path = tmp_path / "service.log"
        svc_log = open(svc_log_path, "w")
        logs.append(svc_log)
        svc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "cdpr_rt.cli",
                "service",
                "--rig",
                str(rig_path),
                "--lockstep",
                "--stop-timeout",
                str(WAIT),
            ],
            cwd=ROOT,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=svc_log,
            stderr=subprocess.STDOUT,
        )
        procs.append(svc)
        yield svc, listener, sock, svc_log_path
    finally:
        for p in reversed(procs):
            if p.poll() is None and p is not procs[0]:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(10)
        if procs:
            stop_hub_process(procs[0])
        if listener is not None:
            listener.close()
        for f in logs:
            f.close()


def _wait_running(listener, svc, log_path):
    ok = listener.wait_for(lambda m: m == "STATUS=rig sim_planar4: running", proc=svc)
    assert ok, f"the service never reported running (rc {svc.poll()}): {log_path.read_text()[-3000:]}"


def _robot_final(sock):
    """The simulated robot's status once its rounds have stopped (the service's last frames applied)."""
    with SimRobotControl(sock, timeout=5.0) as ctl:
        last, same = ctl.status(), 0
        for _ in range(300):
            time.sleep(0.1)
            st = ctl.status()
            same = same + 1 if st["counters"]["rounds"] == last["counters"]["rounds"] else 0
            last = st
            if same >= 5:
                break
        return last


def test_service_notifies_ready_watchdog_stopping_and_stops_cleanly_on_sigterm(tmp_path):
    with service_on_simulated_rig(tmp_path) as (svc, nl, sock, log_path):
        assert nl.wait_for(lambda m: m == "READY=1", proc=svc), log_path.read_text()[-3000:]
        _wait_running(nl, svc, log_path)
        # WATCHDOG_USEC = 0.2 s: a ping every 0.1 s while the loop's heartbeat advances; two while running
        for _ in range(2):
            k = len(nl.messages)
            assert nl.wait_for(lambda m: m == "WATCHDOG=1", proc=svc, start=k), log_path.read_text()[-3000:]
        assert svc.poll() is None
        svc.send_signal(signal.SIGTERM)
        rc = svc.wait(WAIT)
        log = log_path.read_text()
        assert rc == 0, log[-3000:]
        msgs = list(nl.messages)
        # in order: configured and ready, running, then the stop
        i_ready = msgs.index("READY=1")
        i_run = msgs.index("STATUS=rig sim_planar4: running")
        i_stopping = msgs.index("STOPPING=1")
        assert i_ready < i_run < i_stopping, msgs
        assert msgs[i_run:i_stopping].count("WATCHDOG=1") >= 2, msgs
        statuses = [m for m in msgs if m.startswith("STATUS=")]
        assert "STATUS=rig sim_planar4: stopping" in statuses, statuses
        assert "STATUS=rig sim_planar4: fault" not in statuses, statuses
        assert statuses[-1] == "STATUS=rig sim_planar4: exited (0)", statuses
        # the graceful stop reached the drives: all disabled, no torque applied
        st = _robot_final(sock)
        assert all(not d.startswith("OPERATION ENABLED") for d in st["drives"]), st["drives"]
        assert all(v == 0.0 for v in st["tau_m"]), st["tau_m"]
        assert st["released_at"] is not None  # it did run: the robot left its fixture


def test_service_exits_3_on_a_supervisor_fault(tmp_path):
    with service_on_simulated_rig(tmp_path) as (svc, nl, sock, log_path):
        _wait_running(nl, svc, log_path)
        with SimRobotControl(sock, timeout=5.0) as ctl:
            ctl.drive_fault(axis=2)  # CiA 402 FAULT + EMCY on cable 3's drive
        rc = svc.wait(WAIT)
        log = log_path.read_text()
        assert rc == 3, log[-3000:]
        assert "FAULT drive_fault" in log, log[-3000:]
        msgs = list(nl.messages)
        assert "READY=1" in msgs and "STOPPING=1" in msgs, msgs
        statuses = [m for m in msgs if m.startswith("STATUS=")]
        assert "STATUS=rig sim_planar4: fault" in statuses, statuses
        assert statuses[-1] == "STATUS=rig sim_planar4: exited (3)", statuses
        st = _robot_final(sock)
        assert st["drives"][2].startswith("FAULT"), st["drives"]
        assert all(not d.startswith("OPERATION ENABLED") for d in st["drives"]), st["drives"]
        assert all(v == 0.0 for v in st["tau_m"]), st["tau_m"]
