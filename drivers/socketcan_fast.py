"""The loop's receive and send on a python-can ``socketcan`` bus (the rig: can0, vcan0), without python-can's
per-frame wrapper.

python-can's ``SocketcanBus`` pays, for every frame: a ``select`` before each receive and each send (a system
call), a debug log call, the Message object, and on send ``build_can_frame``. The loop receives and sends
several frames a cycle, so that is a large part of a cycle on a rig PC (bench/loop.py measures the cycle). Here:

* :func:`raw_reader` gives the drain loop (drivers.bus.FrameRouter, which has already polled the socket) a
  ``recvmsg(MSG_DONTWAIT)`` per frame: ``(arbitration_id, data, timestamp)`` for a plain frame (classic, standard
  id, data, not our own echo) and, for every other frame, the Message python-can's ``capture_message`` makes of
  it (tests/test_vcan_vm.py compares the two field by field on vcan0);
* :func:`frame_sender` keeps each command frame's ``struct can_frame`` (``build_can_frame``, once) and refreshes
  only its payload before one ``send(MSG_DONTWAIT)``: a full TX queue raises ``can.CanOperationError`` as
  python-can's ``send(msg, 0)`` does ("Transmit buffer full"). A send with a timeout goes through python-can.

The timestamp is the kernel's receive time (SO_TIMESTAMPNS, which python-can enables on its socket).
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable

import can
from can.interfaces.socketcan import constants as C
from can.interfaces.socketcan import socketcan as _sc

_HDR = _sc.CAN_FRAME_HEADER_STRUCT  # "=IBB1xB": can_id, len, flags, len8_dlc
_TS = _sc.RECEIVED_TIMESTAMP_STRUCT  # "@ll": struct timespec
_ANC = _sc.RECEIVED_ANCILLARY_BUFFER_SIZE
_NOT_PLAIN = C.CAN_EFF_FLAG | C.CAN_RTR_FLAG | C.CAN_ERR_FLAG
CAN_MTU = 16  # sizeof(struct can_frame) (python-can names only CANFD_MTU)
_DONTWAIT = socket.MSG_DONTWAIT
_CONFIRM = getattr(socket, "MSG_CONFIRM", 0x800)  # set on a frame this socket sent itself (own echo)


def is_socketcan(bus) -> bool:
    """A python-can socketcan bus bound to one interface (the fast paths need its raw socket)."""
    return isinstance(bus, _sc.SocketcanBus) and getattr(bus, "socket", None) is not None and bool(bus.channel)


def _message(bus, cf: bytes, anc, msg_flags: int) -> can.Message:
    """What python-can's capture_message makes of a received frame (its own dissect_can_frame)."""
    can_id, dlc, flags, data = _sc.dissect_can_frame(cf)
    ts = _TS.unpack_from(anc[0][2]) if anc else None
    ext = bool(can_id & C.CAN_EFF_FLAG)
    return can.Message(
        timestamp=ts[0] + ts[1] * 1e-9 if ts else time.time(),
        channel=bus.channel,
        arbitration_id=can_id & (0x1FFFFFFF if ext else 0x7FF),
        is_extended_id=ext,
        is_remote_frame=bool(can_id & C.CAN_RTR_FLAG),
        is_error_frame=bool(can_id & C.CAN_ERR_FLAG),
        is_fd=len(cf) == C.CANFD_MTU,
        is_rx=not bool(msg_flags & socket.MSG_DONTROUTE),
        bitrate_switch=bool(flags & C.CANFD_BRS),
        error_state_indicator=bool(flags & C.CANFD_ESI),
        dlc=dlc,
        data=data,
    )


def raw_reader(bus) -> Callable:
    """``() -> None | (arbitration_id, data, timestamp) | can.Message`` for ``bus`` (see the module text)."""
    recvmsg = bus.socket.recvmsg
    unpack_hdr, unpack_ts = _HDR.unpack_from, _TS.unpack_from
    mtu, fd_mtu, anc_size = CAN_MTU, C.CANFD_MTU, _ANC

    def read():
        try:
            cf, anc, msg_flags, _ = recvmsg(fd_mtu, anc_size, _DONTWAIT)
        except BlockingIOError:
            return None
        except OSError as exc:
            raise can.CanOperationError(f"Error receiving: {exc.strerror}", exc.errno) from exc
        if len(cf) < 8:  # not a CAN frame (a raw socket never gives one; a closed socket does)
            raise can.CanOperationError(f"Error receiving: a {len(cf)}-byte read is no CAN frame")
        can_id, n, _, _ = unpack_hdr(cf)
        if len(cf) == mtu and not can_id & _NOT_PLAIN and n <= 8 and not msg_flags & _CONFIRM and anc:
            s, ns = unpack_ts(anc[0][2])
            return can_id, cf[8 : 8 + n], s + ns * 1e-9
        return _message(bus, cf, anc, msg_flags)

    return read


def frame_sender(bus, msg: can.Message) -> Callable:
    """``send(timeout)`` for one reused command Message on ``bus`` (see the module text)."""
    send = bus.socket.send
    frame = bytearray(_sc.build_can_frame(msg))
    n = len(msg.data)

    def send_frame(timeout):
        nonlocal frame, n
        if timeout:  # a send that may wait: python-can's own
            return bus.send(msg, timeout)
        d = msg.data
        if len(d) != n:  # the payload changed length: build the frame afresh
            frame, n = bytearray(_sc.build_can_frame(msg)), len(d)
        else:
            frame[8 : 8 + n] = d
        try:
            sent = send(frame, _DONTWAIT)
        except BlockingIOError:
            raise can.CanOperationError("Transmit buffer full") from None
        except OSError as exc:
            raise can.CanOperationError(f"Failed to transmit: {exc.strerror}", exc.errno) from exc
        if sent != len(frame):
            raise can.CanOperationError(f"Failed to transmit: {sent} of {len(frame)} bytes")

    return send_frame
