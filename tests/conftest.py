import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

CONFIG = ROOT / "config"


@pytest.fixture(scope="session")
def planar_rig():
    from cdpr_rt.config import load_rig

    return load_rig(CONFIG / "paper_planar4.toml")


@pytest.fixture(scope="session")
def spatial_rig():
    from cdpr_rt.config import load_rig

    return load_rig(CONFIG / "spatial8.toml")


@pytest.fixture
def realtime_machine():
    """Real-time HIL tests need a machine that can run the hub, the simulated robot and the controller in real
    time at 1 kHz. Measured right before the test (this machine's speed changes minute to minute): where a
    fixed workload is more than REALTIME_SLOWDOWN_LIMIT x slower than on the machines the rig was tuned on, the
    test is skipped with the figures (CDPR_REALTIME_REQUIRED=1 fails it instead): on a much slower machine every
    real-time run ends in a sensor timeout within seconds. The lockstep HIL tests, which cover the same paths
    without wall-clock timing, run everywhere. A real-time test that runs asserts nothing another process
    can break (no time, rate, latency, miss ratio, or "no fault"): a machine that becomes loaded during it makes
    it slower, not red."""
    from cdpr_rt.system.rtsched import realtime_capable

    ok, msg = realtime_capable()
    if not ok:
        why = f"machine too slow for the real-time simulated rig: {msg}"
        if os.environ.get("CDPR_REALTIME_REQUIRED", "") not in ("", "0"):
            pytest.fail(f"CDPR_REALTIME_REQUIRED: {why}", pytrace=False)
        pytest.skip(why)
    return msg


def free_port() -> int:
    """A free TCP port on loopback (a Zenoh endpoint of a test's own)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_in_thread(rt, duration, sim=None):
    """rt.run(duration) on its own thread: (thread, box), box["result"] or box["error"] once it ends. With ``sim``
    (a SimRig) the thread is pinned to the controller's cores as `cdpr-rt run` pins its loop: unpinned, the
    scheduler may put it on the core of the SCHED_FIFO hub and robot, which keep it waiting long enough to trip
    `overruns` (late cycles in a row) while arming."""
    box = {}

    def main():
        try:
            if sim is not None:
                sim.pin_controller()  # this thread only
            box["result"] = rt.run(duration)
        except BaseException as exc:  # noqa: BLE001 - reported to the test
            box["error"] = exc

    th = threading.Thread(target=main, name="test-loop", daemon=True)
    th.start()
    return th, box


class CliProc:
    """A `cdpr-rt` CLI subprocess (monitor, record, ...) for the telemetry tests, output to files (a pipe nobody
    reads would block the child); stopped by PID with kill()."""

    def __init__(self, args, tmpdir, n):
        self.out_path = tmpdir / f"cli{n}.out"
        self.err_path = tmpdir / f"cli{n}.err"
        self._out = open(self.out_path, "w")
        self._err = open(self.err_path, "w")
        self.p = subprocess.Popen(
            [sys.executable, "-m", "cdpr_rt.cli", *map(str, args)],
            cwd=ROOT,
            stdout=self._out,
            stderr=self._err,
            stdin=subprocess.DEVNULL,
            text=True,
        )
        self.pid = self.p.pid

    @property
    def returncode(self):
        return self.p.returncode

    def poll(self):
        return self.p.poll()

    def wait_subscribed(self, timeout=60.0):
        """Until the CLI says it has subscribed (its stderr line, printed after the schema reply came back over
        the same link: the rig has seen the subscriptions by then)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self._err.flush()
            if "cdpr-rt: subscribed to" in self.err_path.read_text():
                return
            if self.p.poll() is not None:
                raise AssertionError(
                    f"exited {self.p.returncode} before subscribing: {self.err_path.read_text()[-2000:]}"
                )
            time.sleep(0.02)
        raise AssertionError(f"not subscribed after {timeout} s: {self.err_path.read_text()[-2000:]}")

    def interrupt(self):
        """SIGINT (Ctrl-C): monitor and record stop cleanly and print their summary."""
        if self.p.poll() is None:
            os.kill(self.pid, signal.SIGINT)

    def communicate(self, timeout):
        self.p.wait(timeout)
        self._close()
        return self.out_path.read_text(), self.err_path.read_text()

    def _close(self):
        for f in (self._out, self._err):
            if not f.closed:
                f.close()

    def kill(self):
        if self.p.poll() is None:
            os.kill(self.pid, signal.SIGKILL)
            self.p.wait(10)
        self._close()
