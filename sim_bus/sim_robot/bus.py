"""The simulated robot's buses: the interfaces it runs on, the SYNC test, and a socketcan bus that tells its own
echoes from other nodes' frames."""

from __future__ import annotations

import socket
import time

import can
from can.interfaces.socketcan import constants as socketcan_constants
from can.interfaces.socketcan.socketcan import dissect_can_frame

from drivers.bus import SYNC_ID

BUS_INTERFACES = ("sim_bus", "rig")
EPS = 1e-9  # tolerance of sim-time comparisons (s)


def is_sync(msg) -> bool:
    """A CANopen SYNC from another node (not an error frame of class 0x080, a remote frame or our own echo)."""
    return (
        msg.arbitration_id == SYNC_ID
        and msg.is_rx
        and not (msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame)
    )


class SocketcanEchoAware:
    """A python-can socketcan bus whose received frames tell our own echoes from other nodes' frames.

    python-can sets ``Message.is_rx = not MSG_DONTROUTE``, but the kernel sets MSG_DONTROUTE on every frame that
    originated on this host: on a vcan bus, where the controller is local too, every frame would look like our
    own echo.  The kernel flags the frames this very socket sent (``receive_own_messages``) with MSG_CONFIRM
    (Documentation/networking/can.rst, "RAW socket option CAN_RAW_RECV_OWN_MSGS"); we read the socket ourselves
    and set ``is_rx = not MSG_CONFIRM``.  ``send``, ``fileno`` (select) and ``shutdown`` are the bus' own."""

    def __init__(self, bus, channel):
        self.bus = bus
        self.sock = bus.socket
        self.channel = channel
        self._mtu = socketcan_constants.CANFD_MTU
        self._dissect = dissect_can_frame
        self._c = socketcan_constants

    def fileno(self) -> int:
        return self.bus.fileno()

    def send(self, msg, timeout=None) -> None:
        self.bus.send(msg, timeout)

    def shutdown(self) -> None:
        self.bus.shutdown()

    def recv(self, timeout=None):
        """Non-blocking only (the robot selects first): the next frame or None."""
        try:
            cf, _anc, flags, _addr = self.sock.recvmsg(self._mtu, 0, socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as exc:
            raise can.CanOperationError(f"Error receiving: {exc.strerror}", exc.errno) from exc
        can_id, dlc, fdflags, data = self._dissect(cf)
        c = self._c
        ext = bool(can_id & c.CAN_EFF_FLAG)
        return can.Message(
            timestamp=time.time(),
            channel=self.channel,
            arbitration_id=can_id & (0x1FFFFFFF if ext else 0x7FF),
            is_extended_id=ext,
            is_remote_frame=bool(can_id & c.CAN_RTR_FLAG),
            is_error_frame=bool(can_id & c.CAN_ERR_FLAG),
            is_fd=len(cf) == c.CANFD_MTU,
            bitrate_switch=bool(fdflags & c.CANFD_BRS),
            error_state_indicator=bool(fdflags & c.CANFD_ESI),
            is_rx=not flags & socket.MSG_CONFIRM,
            dlc=dlc,
            data=data,
        )
