"""The hub's in-process bus: a node run by the hub's own loop (Hub.attach_node) sends and receives through a
LocalBus, with the queue, arbitration and bit time of a socket client, and receives LocalFrame objects."""

from __future__ import annotations

import time

from sim_bus.wire import F_BRS, F_ECHO, F_ERR, F_ESI, F_EXT, F_FD, F_RTR

from .channel import Client


class LocalFrame:
    """A frame delivered to an in-process node: the attributes of python-can's Message that the emulated
    devices read (cheaper to build than a Message, and a simulated rig receives thousands a second)."""

    __slots__ = (
        "arbitration_id",
        "data",
        "dlc",
        "timestamp",
        "channel",
        "is_extended_id",
        "is_remote_frame",
        "is_error_frame",
        "is_fd",
        "bitrate_switch",
        "error_state_indicator",
        "is_rx",
    )

    def __init__(self, flags, aid, dlc, data, ts, channel):
        self.arbitration_id = aid
        self.data = data
        self.dlc = dlc
        self.timestamp = ts
        self.channel = channel
        self.is_extended_id = bool(flags & F_EXT)
        self.is_remote_frame = bool(flags & F_RTR)
        self.is_error_frame = bool(flags & F_ERR)
        self.is_fd = bool(flags & F_FD)
        self.bitrate_switch = bool(flags & F_BRS)
        self.error_state_indicator = bool(flags & F_ESI)
        self.is_rx = not (flags & F_ECHO)

    def __repr__(self):
        return (
            f"LocalFrame(channel={self.channel!r}, id=0x{self.arbitration_id:X}, dlc={self.dlc}, "
            f"data={bytes(self.data).hex()}, t={self.timestamp:.6f}, rx={self.is_rx})"
        )


class LocalBus:
    """A bus of an in-process node (Hub.local_bus): ``send``/``send_batch`` queue python-can messages on the
    channel as a socket client's frames are queued; received frames go to ``handler`` (set by the node), called
    from the hub's loop. Frames the hub refuses (bus-off, CAN FD on a classic bus) are counted by the channel,
    as for socket clients; a malformed message raises can.CanError, as python-can buses do."""

    def __init__(self, hub, client: Client):
        self.hub = hub
        self._c = client
        self.channel_info = f"sim_bus local {client.channel.name}"
        self.channel = client.channel.name

    @property
    def handler(self):
        return self._c.handler

    @handler.setter
    def handler(self, fn):
        self._c.handler = fn

    def send(self, msg, timeout=None) -> None:
        self.send_batch((msg,), timeout)

    def send_batch(self, msgs, timeout=None) -> None:
        # python-can is imported here, not at the top: the hub's command line (python -m sim_bus.hub) serves
        # socket clients only and starts without it; the in-process nodes that send through a LocalBus have it
        # loaded already, so this is a lookup in sys.modules
        import can

        if self._c.channel is None or self._c not in self._c.channel.clients:
            raise can.CanOperationError("sim_bus: local bus is shut down")
        now = time.monotonic()
        take = self.hub._take_local
        for m in msgs:
            try:
                take(self._c, m, now)
            except (ValueError, BufferError) as exc:
                raise can.CanOperationError(f"sim_bus: {exc}") from exc

    def shutdown(self) -> None:
        self.hub._drop_local(self._c)
