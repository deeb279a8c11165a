"""Wire format between sim_bus clients and the hub (one SOCK_SEQPACKET datagram per message).

FRAME (both directions), little endian, 17-byte header followed by the payload bytes::

    offset size field
    0      u8   type = 0x01
    1      u8   flags: 0x01 extended id, 0x02 FD, 0x04 error frame, 0x08 remote (RTR), 0x10 BRS, 0x20 ESI,
                       0x40 echo of the receiver's own frame (hub -> client only; Message.is_rx = False)
    2      u16  channel id (assigned by the hub in the HELLO reply)
    4      u32  arbitration id (for error frames: the socketcan error class bits, e.g. 0x40 CAN_ERR_BUSOFF)
    8      f64  timestamp, seconds since the epoch (hub -> client: end of the frame on the bus clock)
    16     u8   dlc: number of data bytes (classic remote frames: requested length, no payload)
    17     ...  data, 0..8 bytes (classic) or one of 0..8,12,16,20,24,32,48,64 (FD)

FRAMES (0x02, client -> hub only): type byte, u8 count (1..MAX_BATCH), then ``count`` FRAME records back to back,
each a whole FRAME as above (its own 17-byte header, type 0x01); a record's payload is ``dlc`` bytes, none for a
remote frame. The hub queues them in order as if they had come as ``count`` datagrams: one system call on each
side instead of ``count`` for the frames a node sends together (a drive bus's RPDOs and SYNC each cycle).

HELLO (0x10, client -> hub) / HELLO_REPLY (0x11), CMD (0x20) / REPLY (0x21): type byte followed by a UTF-8 JSON
object. The first datagram of a connection must be a HELLO: ``{"role": "bus", "channel": NAME,
"receive_own_messages": bool, "bitrate": int|null, "data_bitrate": int|null, "fd": bool|null}`` or
``{"role": "control"}``.
"""

from __future__ import annotations

import json
import struct

from sim_bus.timing import FD_LENGTHS

PROTOCOL_VERSION = 1  # of the HELLO / CMD exchange, reported in every HELLO_REPLY and ping

T_FRAME = 0x01
T_FRAMES = 0x02
MAX_BATCH = 32
T_HELLO = 0x10
T_HELLO_REPLY = 0x11
T_CMD = 0x20
T_REPLY = 0x21

F_EXT = 0x01
F_FD = 0x02
F_ERR = 0x04
F_RTR = 0x08
F_BRS = 0x10
F_ESI = 0x20
F_ECHO = 0x40
F_KNOWN = 0x7F

HDR = struct.Struct("<BBHIdB")
HDR_SIZE = HDR.size  # 17
MAX_FRAME_SIZE = HDR_SIZE + 64
MAX_DATAGRAM = 65536

# socketcan error classes (linux/can/error.h), as python-can reports them in Message.arbitration_id
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200
# data[1] of CAN_ERR_CRTL
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40
# data[2] of CAN_ERR_PROT
CAN_ERR_PROT_BIT = 0x01
CAN_ERR_PROT_FORM = 0x02
CAN_ERR_PROT_STUFF = 0x04


def message_fields(msg) -> tuple[int, int, bytes]:
    """(flags, dlc, payload) of a python-can Message as a FRAME carries them: remote frames keep their requested
    dlc and no payload, every other frame's dlc is its payload length."""
    flags = F_EXT if msg.is_extended_id else 0
    if msg.is_error_frame:
        flags |= F_ERR
    data = bytes(msg.data) if msg.data else b""
    if msg.is_fd:
        flags |= F_FD | (F_BRS if msg.bitrate_switch else 0) | (F_ESI if msg.error_state_indicator else 0)
        n = len(data)
        if 8 < n < 64 and n not in FD_LENGTHS:
            # an FD data length code counts 12, 16, 20, 24, 32, 48 or 64 bytes past 8: a controller sends a
            # payload in between padded with zero bytes up to the next of them (as SocketCAN does)
            data += bytes(next(k for k in FD_LENGTHS if k > n) - n)
    elif msg.is_remote_frame:
        return flags | F_RTR, msg.dlc, b""
    return flags, len(data), data


def pack_json(kind: int, obj: dict) -> bytes:
    return bytes((kind,)) + json.dumps(obj, separators=(",", ":")).encode()


def unpack_json(datagram: bytes) -> dict:
    obj = json.loads(datagram[1:].decode())
    if not isinstance(obj, dict):
        raise ValueError("JSON payload is not an object")
    return obj
