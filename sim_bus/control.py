"""HubControl: fault commands and bus-load statistics of a running sim_bus hub."""

from __future__ import annotations

import os
import select
import socket
import time

from cdpr_rt.errors import HubError

from .wire import MAX_DATAGRAM, T_CMD, T_HELLO, T_HELLO_REPLY, T_REPLY, pack_json, unpack_json

__all__ = ["HubControl", "HubError", "default_socket_path", "ENV_SOCKET"]

ENV_SOCKET = "CDPR_SIM_BUS_SOCKET"


def default_socket_path(socket_path=None) -> str:
    path = socket_path or os.environ.get(ENV_SOCKET)
    if not path:
        raise ValueError(f"no sim_bus socket: pass socket_path or set {ENV_SOCKET}")
    return os.fspath(path)


class HubControl:
    """A control connection. Every method is one request/reply round trip; OSError (ConnectionError, TimeoutError)
    when the hub is gone or does not answer within ``timeout`` seconds, HubError when it refuses the command.

    Per-channel statistics (``stats()``): frames (transmitted on the bus, dropped ones included), bits, busy_s,
    elapsed_s (since the last reset), load (= busy_s / elapsed_s), load_window (over the last window_s), dropped,
    delayed, error_frames, rejected (sent while bus-off, or FD on a classic bus), rx_overflow, pending, clients,
    held, bus_off, state, bitrate, data_bitrate, fd.
    """

    def __init__(self, socket_path=None, timeout: float = 2.0):
        self.socket_path = default_socket_path(socket_path)
        self.timeout = timeout
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self._sock.settimeout(timeout)
            self._sock.connect(self.socket_path)
            self._sock.send(pack_json(T_HELLO, {"role": "control"}))
            reply = self._read(T_HELLO_REPLY)
            if not reply.get("ok"):
                raise HubError(reply.get("error", "hello refused"))
            self.mode = reply.get("mode")
        except BaseException:
            self._sock.close()
            raise

    def _read(self, kind: int) -> dict:
        deadline = time.monotonic() + self.timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("sim_bus hub did not reply")
            r, _, _ = select.select([self._sock], [], [], left)
            if not r:
                continue
            d = self._sock.recv(MAX_DATAGRAM)
            if not d:
                raise ConnectionResetError("sim_bus hub closed the connection")
            if d[0] == kind:
                return unpack_json(d)

    def request(self, cmd: str, **args) -> dict:
        """Send one command and return the hub's reply; HubError if it says ok=false."""
        args = {k: v for k, v in args.items() if v is not None}
        args["cmd"] = cmd
        self._sock.send(pack_json(T_CMD, args))
        reply = self._read(T_REPLY)
        if not reply.get("ok"):
            raise HubError(reply.get("error", "command failed"))
        return reply

    # ----------------------------------------------------------------- commands
    def ping(self) -> dict:
        return self.request("ping")

    def stats(self, channel: str | None = None) -> dict:
        """Statistics of one channel (a dict) or, without a channel, {name: dict} of all channels."""
        rep = self.request("stats", channel=channel)
        if channel is not None:
            return rep["channels"][channel]
        return rep["channels"]

    def hub_stats(self) -> dict:
        """The whole stats reply: {"malformed": n, "clients": n, "mode": ..., "channels": {...}}."""
        return self.request("stats")

    def malformed(self) -> int:
        """Datagrams the hub counted as malformed and dropped."""
        return self.request("stats")["malformed"]

    def reset_stats(self, channel: str | None = None) -> None:
        self.request("reset_stats", channel=channel)

    def add_bus(self, name: str, bitrate: int, data_bitrate: int | None = None) -> None:
        self.request("add_bus", name=name, bitrate=bitrate, data_bitrate=data_bitrate)

    def drop(
        self,
        channel: str,
        count: int | None = None,
        probability: float | None = None,
        arbitration_id: int | None = None,
        seed: int | None = None,
    ) -> None:
        """Drop the next ``count`` frames and/or each frame with ``probability`` (seeded RNG), optionally only
        frames of ``arbitration_id``. Dropped frames still use their bus time; nobody receives them."""
        self.request(
            "drop", channel=channel, count=count, probability=probability, arbitration_id=arbitration_id, seed=seed
        )

    def delay(self, channel: str, ms: float, count: int | None = None, arbitration_id: int | None = None) -> None:
        """Deliver frames ``ms`` milliseconds after the end of their transmission (the next ``count``, or all
        until clear_faults), optionally only frames of ``arbitration_id``. Later frames overtake them."""
        self.request("delay", channel=channel, ms=ms, count=count, arbitration_id=arbitration_id)

    def inject_error(
        self, channel: str, count: int = 1, error_class: int | None = None, data: bytes | list | None = None
    ) -> None:
        """Put ``count`` error frames on the bus (default class CAN_ERR_PROT, stuff error)."""
        self.request(
            "error", channel=channel, count=count, error_class=error_class, data=None if data is None else list(data)
        )

    def bus_off(self, channel: str, recover_after_ms: float | None = None) -> None:
        """The channel goes bus-off: frames in flight and queued are lost, clients get an error frame with
        CAN_ERR_BUSOFF (0x40), frames sent meanwhile are rejected. Recovery with recover() or after the time."""
        self.request("bus_off", channel=channel, recover_after_ms=recover_after_ms)

    def recover(self, channel: str) -> None:
        """Leave bus-off; clients get an error frame with CAN_ERR_RESTARTED (0x100)."""
        self.request("recover", channel=channel)

    def hold(self, channel: str) -> None:
        """Stop starting transmissions (frames queue up); release() lets them arbitrate."""
        self.request("hold", channel=channel)

    def release(self, channel: str) -> None:
        self.request("release", channel=channel)

    def clear_faults(self, channel: str) -> None:
        """Cancel drop and delay faults (frames already delayed are still delivered)."""
        self.request("clear_faults", channel=channel)

    def channel_state(self, channel: str) -> str:
        """ "active" or "bus_off"."""
        return self.request("channel_state", channel=channel)["state"]

    def shutdown_hub(self) -> None:
        """Ask the hub to exit."""
        self.request("shutdown")

    def wait_pending(self, channel: str, n: int, timeout: float = 5.0) -> bool:
        """Poll until at least ``n`` frames wait for the bus on ``channel`` (use with hold()); False on timeout."""
        deadline = time.monotonic() + timeout
        while True:
            if self.stats(channel)["pending"] >= n:
                return True
            if time.monotonic() > deadline:
                return False
            time.sleep(0.002)

    def close(self) -> None:
        self._sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
