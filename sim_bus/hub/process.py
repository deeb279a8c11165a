"""The hub as a child process: start_hub_process (returns once its socket answers) and stop_hub_process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from cdpr_rt.system.lifeline import child_env
from sim_bus.control import HubControl

from .channel import parse_bus_spec


def start_hub_process(
    socket_path,
    buses=(),
    mode: str = "realtime",
    timeout: float = 10.0,
    extra_args=(),
    python: str | None = None,
    argv=None,
    **popen_kwargs,
) -> subprocess.Popen:
    """Start ``python -m sim_bus.hub`` as a child process and return once its socket answers a ping.
    ``argv``: another command that serves a hub at ``socket_path`` (e.g. ``cdpr-rt sim-robot --host-hub``).

    On failure the child is stopped and RuntimeError raised (with its stderr). Stop it with stop_hub_process()."""
    if argv is not None:
        args = list(argv)
    else:
        args = [python or sys.executable, "-m", "sim_bus.hub", "--socket", os.fspath(socket_path), "--mode", mode]
        for spec in buses:
            name, rate, drate = parse_bus_spec(spec)
            args += ["--bus", f"{name}:{rate}" + (f":{drate}" if drate else "")]
        args += list(extra_args)
    popen_kwargs.setdefault("stdout", subprocess.DEVNULL)
    popen_kwargs.setdefault("stderr", subprocess.PIPE)
    popen_kwargs.setdefault("env", child_env())  # the hub ends when its starter dies (cdpr_rt.system.lifeline)
    proc = subprocess.Popen(args, **popen_kwargs)
    deadline = time.monotonic() + timeout
    try:
        while True:
            if proc.poll() is not None:
                err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
                raise RuntimeError(f"sim_bus hub exited with {proc.returncode}: {err.strip()}")
            if os.path.exists(socket_path):
                try:
                    with HubControl(socket_path, timeout=1.0) as ctl:
                        if ctl.ping().get("pid") == proc.pid:
                            return proc
                except OSError:
                    pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"sim_bus hub did not answer on {socket_path} within {timeout} s")
            time.sleep(0.01)
    except BaseException:
        stop_hub_process(proc)
        raise


def stop_hub_process(proc: subprocess.Popen, timeout: float = 5.0) -> int:
    """SIGTERM the hub started by start_hub_process, SIGKILL it if it does not exit; returns its exit code."""
    if proc.poll() is None:
        try:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout)
    for f in (proc.stdout, proc.stderr, proc.stdin):
        if f is not None:
            try:
                f.close()
            except OSError:
                pass
    return proc.returncode
