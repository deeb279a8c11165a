"""Start-up shared by the benchmarks that run against the simulated rig: the repository on sys.path, the stand-in
launcher (hub + simulated robot + a configured Runtime), the telemetry publisher as `cdpr-rt run` starts it, CPU
pinning of the controller and of extra stand-in processes, free loopback ports and the `cdpr-rt` command line
as a child process.

A bench script runs as ``python bench/NAME.py``: its folder is sys.path[0], so ``import rigkit`` finds this module,
and importing it puts the repository root on sys.path before anything of cdpr_rt, drivers or sim_bus is imported.
The launcher is imported here and nowhere else in bench/: where it lives is one import line below.
"""

from __future__ import annotations

import os
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from cdpr_rt.runtime.runner import start_publisher  # noqa: E402
from cdpr_rt.telemetry.publisher import settings_from_rig  # noqa: E402
from sim_bus.rig import SimRig, simulated_rig  # noqa: E402

__all__ = [
    "ROOT",
    "DEFAULT_RIG",
    "SimRig",
    "simulated_rig",
    "start_telemetry",
    "pin_controller",
    "pin_standin",
    "cpu_plan",
    "free_port",
    "free_udp_port",
    "cli_command",
    "stop_process",
    "wait_line",
    "drain_lines",
]

DEFAULT_RIG = ROOT / "config" / "sim_planar4.toml"
#: (controller cores, stand-in cores), or (None, None) on a single core: SimRig's plan
cpu_plan = SimRig.cpu_plan


def free_port() -> int:
    """A free TCP port on loopback (for a Zenoh endpoint)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    """A free UDP port on loopback (for a vision feed)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_telemetry(rig, rt, port: int | None = None, cpus=None):
    """The telemetry publisher of a configured Runtime, as `cdpr-rt run` starts it from the rig's [telemetry]
    table (a child process, or a thread with ``process = false``); ``port``: listen on tcp/127.0.0.1:port
    instead of the rig file's endpoints. Returns the publisher (``.stop()`` it)."""
    st = settings_from_rig(rig.raw)
    sess = dict(st["session"])
    if port is not None:
        sess["listen"] = [f"tcp/127.0.0.1:{port}"]
    tele = start_publisher(rig, rt, sess, st["rates"] or None, process=st["process"], cpus=st["cpus"] or cpus)
    print(
        f"cdpr-rt: telemetry on {sess.get('listen')}" + (f" (process {tele.pid})" if st["process"] else " (thread)"),
        file=sys.stderr,
        flush=True,
    )
    return tele


def pin_controller() -> None:
    """This thread (and the threads it starts next) on the controller's cores of the CPU plan."""
    ctrl, _ = cpu_plan()
    if ctrl:
        try:
            os.sched_setaffinity(0, ctrl)
        except OSError:
            pass


def pin_standin(sim: SimRig, pid: int) -> None:
    """An extra process that plays hardware beside ``sim``'s stand-ins (an echo node, a hub of its own): their
    core and their scheduling class (SimRig.pin_standin)."""
    sim.pin_standin(pid)


def cli_command(*args) -> list[str]:
    """The `cdpr-rt` command line of this checkout with ``args``, for subprocess.Popen(..., cwd=ROOT)."""
    return [sys.executable, "-m", "cdpr_rt.cli", *map(str, args)]


def stop_process(proc, timeout: float = 10.0, first=signal.SIGTERM, kill_wait: float = 5.0) -> None:
    """Stop a child by its PID: ``first`` (SIGTERM), up to ``timeout`` s for it to exit, then SIGKILL."""
    if proc is None or proc.poll() is not None:
        return
    os.kill(proc.pid, first)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(kill_wait)


def wait_line(proc, pattern: str, timeout: float, keep: list) -> bool:
    """Read proc's stderr (a pipe) into ``keep`` until a line contains ``pattern``; False on exit or timeout."""
    deadline = time.monotonic() + timeout
    buf = b""
    while time.monotonic() < deadline:
        r, _, _ = select.select([proc.stderr], [], [], 0.2)
        if not r:
            if proc.poll() is not None:
                return False
            continue
        chunk = os.read(proc.stderr.fileno(), 65536)
        if not chunk:
            return False
        buf += chunk
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            text = line.decode(errors="replace")
            keep.append(text)
            if pattern in text:
                return True
    return False


def drain_lines(proc, keep: list) -> None:
    """What proc's stderr holds now, into ``keep``, without waiting."""
    while True:
        r, _, _ = select.select([proc.stderr], [], [], 0)
        if not r:
            return
        chunk = os.read(proc.stderr.fileno(), 65536)
        if not chunk:
            return
        keep.extend(chunk.decode(errors="replace").splitlines())
