"""The simulated robot's control channel, client side: a Unix datagram socket beside the hub's (fault hooks,
status, stop)."""

from __future__ import annotations

import json
import os
import socket
import time

CTL_SUFFIX = ".simctl"


def ctl_path(socket_path: str) -> str:
    """The control-channel socket of the sim robot serving hub ``socket_path`` (with ``bus_interface="rig"``:
    the path given as ``socket_path``, which then names only the control channel)."""
    return os.fspath(socket_path) + CTL_SUFFIX


class SimRobotControl:
    """Client of the control channel (a Unix datagram socket at ``socket_path + ".simctl"``)."""

    def __init__(self, socket_path, timeout: float = 2.0):
        self.path = ctl_path(socket_path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("")  # Linux autobind (abstract address) so the robot can reply
        self.sock.settimeout(timeout)

    def request(self, cmd: str, **args) -> dict:
        self.sock.sendto(json.dumps({"cmd": cmd, **args}).encode(), self.path)
        reply = json.loads(self.sock.recv(1 << 20).decode())
        if not reply.get("ok"):
            raise RuntimeError(f"sim robot refused {cmd}: {reply.get('error')}")
        return reply

    def status(self) -> dict:
        return self.request("status")["status"]

    def silence_loadcells(self, on: bool = True) -> dict:
        return self.request("silence_loadcells", on=on)

    def silence_drive(self, axis: int, on: bool = True) -> dict:
        return self.request("silence_drive", axis=axis, on=on)

    def stop_vision(self, on: bool = True) -> dict:
        return self.request("stop_vision", on=on)

    def drive_fault(self, axis: int, code: int | None = None) -> dict:
        return self.request("drive_fault", axis=axis, **({} if code is None else {"code": code}))

    def clear(self) -> dict:
        return self.request("clear")

    # ---- fault injection (FAULT_COMMANDS) ----
    def at(self, t: float, cmd: str, **args) -> dict:
        """Apply control command ``cmd`` (with ``args``) when sim time reaches ``t`` (lockstep: exactly)."""
        return self.request("at", t=t, do={"cmd": cmd, **args})

    def loadcell_error(self, axis: int | None = None, scale: float = 1.0, offset: float = 0.0) -> dict:
        return self.request("loadcell_error", axis=axis, scale=scale, offset=offset)

    def push(self, force, duration: float | None = None) -> dict:
        return self.request("push", force=list(force), duration=duration)

    def inject_frames(self, bus: str, arbitration_id: int, data=b"", count: int = 1, rounds: int = 1) -> dict:
        return self.request("inject_frames", bus=bus, id=arbitration_id, data=list(data), count=count, rounds=rounds)

    def fixture(self, on: bool = True) -> dict:
        """The start fixture holds on (never lets go) or catches the platform where it is; off: released by its
        rules again (sim_bus/sim_robot/fixture.py)."""
        return self.request("fixture", on=on)

    def hub(self, request: str, **args) -> dict:
        return self.request("hub", request=request, **args)

    def free_run(self, duration: float, timeout: float = 120.0) -> dict:
        """Lockstep: advance the robot's own sim time by ``duration`` without the controller (SimRobot.free_run);
        replies when done."""
        old = self.sock.gettimeout()
        self.sock.settimeout(timeout)
        try:
            return self.request("free_run", duration=duration)
        finally:
            self.sock.settimeout(old)

    def stop(self) -> dict:
        return self.request("stop")

    def wait_ready(self, timeout: float = 10.0) -> dict:
        """Poll ``status`` until the robot answers (after start-up)."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                return self.status()
            except (OSError, ValueError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.02)

    def close(self) -> None:
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
