"""python-can interface ``sim_bus``: a client of the sim_bus hub (entry point ``can.interface`` -> SimBus).

    bus = can.Bus(interface="sim_bus", channel="drives", socket_path="/tmp/hub.sock")

``socket_path`` defaults to the environment variable CDPR_SIM_BUS_SOCKET. ``bitrate`` / ``fd`` / ``data_bitrate``
are checked against the hub's channel (a mismatch is refused, as nodes at a different bitrate cannot talk) or used
to create it when the hub auto-creates channels.
"""

from __future__ import annotations

import select
import socket
import time

import can
from can import BusState, CanInitializationError, CanOperationError, CanProtocol, Message

from .control import HubControl, default_socket_path
from .wire import (
    CAN_ERR_BUSOFF,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_ACTIVE,
    CAN_ERR_CRTL_RX_PASSIVE,
    CAN_ERR_CRTL_TX_PASSIVE,
    CAN_ERR_RESTARTED,
    F_BRS,
    F_ECHO,
    F_ERR,
    F_ESI,
    F_EXT,
    F_FD,
    F_RTR,
    HDR,
    HDR_SIZE,
    MAX_BATCH,
    MAX_DATAGRAM,
    T_FRAME,
    T_FRAMES,
    T_HELLO,
    T_HELLO_REPLY,
    message_fields,
    pack_json,
    unpack_json,
)

__all__ = ["SimBus", "CyclicBatch"]


def _boolish(v) -> bool | None:
    """Config values may arrive as strings (can.rc / ini files): "false", "0", "no" are False."""
    if v is None or isinstance(v, bool):
        return v
    if isinstance(v, str):
        return v.strip().lower() not in ("", "0", "false", "no", "off")
    return bool(v)


_DONTWAIT = socket.MSG_DONTWAIT
_SEND_FLAGS = socket.MSG_DONTWAIT | getattr(socket, "MSG_NOSIGNAL", 0)
_pack = HDR.pack
_BATCH_BYTES = 1024  # the hub reads a bus client's datagrams with recv(1024)
_unpack = HDR.unpack_from
_new_message = Message.__new__


def _datagrams(recs):
    """FRAME records grouped into datagrams in order: ``(indices of the records, datagram)``, at most MAX_BATCH
    records and _BATCH_BYTES bytes (with the 2-byte FRAMES header) each; a group of one is a plain FRAME."""
    i = 0
    while i < len(recs):
        chunk, size = [], 2
        while i < len(recs) and len(chunk) < MAX_BATCH and size + len(recs[i]) <= _BATCH_BYTES:
            size += len(recs[i])
            chunk.append(i)
            i += 1
        if len(chunk) == 1:
            yield chunk, recs[chunk[0]]
        else:
            yield chunk, bytes((T_FRAMES, len(chunk))) + b"".join(recs[j] for j in chunk)


def received_message(ts: float, aid: int, flags: int, dlc: int, datagram: bytes, channel) -> Message:
    """The python-can Message of a FRAME datagram, as ``Message(timestamp=ts, ..., data=payload)`` makes it, with
    every slot set directly, which is cheaper than the keyword call in the loop's drain.
    (tests/test_sim_bus.py checks the result slot by slot against the constructor, so a python-can release
    that adds a slot fails there, not in the field.)"""
    m = _new_message(Message)
    m.timestamp = ts
    m.arbitration_id = aid
    m.is_extended_id = (flags & F_EXT) != 0
    rtr = (flags & F_RTR) != 0
    m.is_remote_frame = rtr
    m.is_error_frame = (flags & F_ERR) != 0
    m.channel = channel
    m.is_fd = (flags & F_FD) != 0
    m.is_rx = not (flags & F_ECHO)
    m.bitrate_switch = (flags & F_BRS) != 0
    m.error_state_indicator = (flags & F_ESI) != 0
    m.data = bytearray() if rtr else bytearray(datagram[HDR_SIZE:])
    m.dlc = dlc
    return m


class SimBus(can.BusABC):
    """A node on one channel of a sim_bus hub.

    :param channel: the hub channel (bus) name.
    :param socket_path: hub socket; default ``$CDPR_SIM_BUS_SOCKET``.
    :param receive_own_messages: also receive the frames this node sent (``is_rx=False``), after their bus time.
    :param bitrate, fd, data_bitrate: checked against the hub channel (or used to create it).
    :param connect_timeout: seconds to wait for the hub's HELLO reply.
    :param send_timeout: how long ``send(msg, timeout=None)`` waits for room in the TX queue before raising
        CanOperationError (a None timeout never blocks forever).
    Other keyword arguments (from rig/config files) are accepted and ignored.
    """

    def __init__(
        self,
        channel=None,
        can_filters=None,
        socket_path=None,
        receive_own_messages: bool = False,
        bitrate: int | None = None,
        fd: bool | None = None,
        data_bitrate: int | None = None,
        connect_timeout: float = 2.0,
        send_timeout: float = 1.0,
        **kwargs,
    ):
        if channel is None or channel == "":
            raise CanInitializationError("sim_bus: a channel name is required")
        self.channel = str(channel)
        try:
            self.socket_path = default_socket_path(socket_path)
        except ValueError as exc:
            raise CanInitializationError(f"sim_bus: {exc}") from None
        self.receive_own_messages = bool(_boolish(receive_own_messages))
        fd = _boolish(fd)
        self._send_timeout = float(send_timeout)
        self._ctl = None
        self._closed = False
        self._state = BusState.ACTIVE
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            sock.settimeout(connect_timeout)
            sock.connect(self.socket_path)
            sock.send(
                pack_json(
                    T_HELLO,
                    {
                        "role": "bus",
                        "channel": self.channel,
                        "receive_own_messages": self.receive_own_messages,
                        "bitrate": int(bitrate) if bitrate else None,
                        "fd": fd,
                        "data_bitrate": int(data_bitrate) if data_bitrate else None,
                    },
                )
            )
            deadline = time.monotonic() + connect_timeout
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError("no HELLO reply from the hub")
                sock.settimeout(left)
                d = sock.recv(MAX_DATAGRAM)
                if not d:
                    raise ConnectionResetError("hub closed the connection")
                if d[0] == T_HELLO_REPLY:
                    break
            reply = unpack_json(d)
            if not reply.get("ok"):
                raise CanInitializationError(f"sim_bus hub refused channel {self.channel!r}: {reply.get('error')}")
            sock.settimeout(None)  # blocking socket; every call below passes MSG_DONTWAIT or waits in select
        except CanInitializationError:
            sock.close()
            raise
        except OSError as exc:
            sock.close()
            raise CanInitializationError(f"sim_bus: cannot reach the hub at {self.socket_path}: {exc}") from exc
        self._sock = sock
        self._fd = sock.fileno()
        self._read = self._reader(plain=False)
        self._cid = reply["channel_id"]
        self.bitrate = reply["bitrate"]
        self.data_bitrate = reply.get("data_bitrate")
        self.fd = bool(reply.get("fd"))
        self.hub_mode = reply.get("mode")
        # the hub stamps frames with its monotonic clock + this offset (wall clock at its start)
        self.hub_epoch = reply.get("epoch")
        if reply.get("state") == "bus_off":
            self._state = BusState.ERROR
        self._can_protocol = CanProtocol.CAN_FD if self.fd else CanProtocol.CAN_20
        self.channel_info = f"sim_bus channel {self.channel!r} at {self.socket_path}"
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    # ----------------------------------------------------------------- send
    def _record(self, msg: Message) -> bytes:
        """One FRAME datagram (wire.py) for ``msg``."""
        if msg.is_fd and not self.fd:
            raise CanOperationError(f"sim_bus: channel {self.channel!r} is not CAN FD")
        flags, dlc, data = message_fields(msg)
        return _pack(T_FRAME, flags, self._cid, msg.arbitration_id, msg.timestamp or 0.0, dlc) + data

    def _check_sendable(self) -> None:
        if self._closed:
            raise CanOperationError("sim_bus: bus is shut down")
        if self._state is BusState.ERROR and self.state is BusState.ERROR:  # re-asks the hub: recovered yet?
            raise CanOperationError(f"sim_bus: channel {self.channel!r} is bus-off")

    def send(self, msg: Message, timeout: float | None = None) -> None:
        self._check_sendable()
        self._send_pkt(self._record(msg), timeout)

    def send_batch(self, msgs, timeout: float | None = None) -> None:
        """Send several frames in order with one datagram (wire.py FRAMES; split where it would exceed the hub's
        read size): the hub queues them exactly as if they had been sent one by one. Not python-can API: the
        drivers use it where a bus has it (a drive bus's RPDOs and SYNC each cycle)."""
        self._check_sendable()
        for _, pkt in _datagrams([self._record(m) for m in msgs]):
            self._send_pkt(pkt, timeout)

    def cyclic_batch(self, msgs) -> CyclicBatch:
        """A batch of frames sent together every cycle (a drive bus's RPDOs and SYNC), encoded once: each
        ``send()`` copies the messages' present data into the prepared datagram and sends it with one system
        call. The messages are the caller's reused ones: their identifiers and flags must stay as they were
        (a changed data length re-encodes the batch). Not python-can API, like :meth:`send_batch`."""
        return CyclicBatch(self, list(msgs))

    def _send_pkt(self, pkt: bytes, timeout: float | None) -> None:
        sock = self._sock
        try:
            sock.send(pkt, _SEND_FLAGS)
            return
        except BlockingIOError:
            pass
        except OSError as exc:
            raise CanOperationError(f"sim_bus: hub connection lost: {exc}") from exc
        wait = self._send_timeout if timeout is None else max(0.0, timeout)
        deadline = time.monotonic() + wait
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise CanOperationError(f"sim_bus: TX queue full on channel {self.channel!r}")
            try:
                select.select([], [sock], [], left)
                sock.send(pkt, _SEND_FLAGS)
                return
            except BlockingIOError:
                continue
            except InterruptedError:
                continue
            except (OSError, ValueError) as exc:
                raise CanOperationError(f"sim_bus: hub connection lost: {exc}") from exc

    # ----------------------------------------------------------------- receive
    def _recv_internal(self, timeout):
        read = self._read
        deadline = None
        while True:
            msg = read()
            if msg is not None:
                return msg, False
            if timeout == 0.0:
                return None, False  # the loop's drain: nothing waiting
            if timeout is not None:
                if deadline is None:
                    deadline = time.monotonic() + timeout
                left = deadline - time.monotonic()
                if left <= 0:
                    return None, False
            else:
                left = None
            try:
                select.select([self._sock], [], [], left)
            except (OSError, ValueError) as exc:
                raise CanOperationError(f"sim_bus: {exc}") from exc

    def raw_reader(self):
        """A non-blocking reader for a drain loop (drivers.bus.FrameRouter): ``() -> None`` when nothing is
        waiting, ``(arbitration_id, data, timestamp)`` for a plain frame (classic, standard id, data, received
        from another node), and the python-can Message of any other frame (error, remote, extended, FD, echo).
        A plain frame is most of a rig's traffic; going without its Message object and python-can's receive
        wrapper saves ~1/3 of its cost. Raises CanOperationError where ``recv`` would (bus shut down, the hub
        gone)."""
        return self._reader(plain=True)

    def _reader(self, plain: bool):
        """The one receive of this bus: ``() -> None | Message`` (``plain`` False: recv's) or with plain frames
        as tuples (``plain`` True: :meth:`raw_reader`)."""
        recv = self._sock.recv
        channel, unpack, plain_max = self.channel, _unpack, HDR_SIZE + 8 if plain else -1

        def read():
            while True:
                if self._closed:  # (its descriptor number may belong to another file by now)
                    raise CanOperationError("sim_bus: bus is shut down")
                try:
                    d = recv(1024, _DONTWAIT)
                except BlockingIOError:
                    return None
                except OSError as exc:
                    raise CanOperationError(f"sim_bus: hub connection lost: {exc}") from exc
                if not d:
                    raise CanOperationError("sim_bus: the hub closed the connection")
                if d[0] != T_FRAME or len(d) < HDR_SIZE:
                    continue
                _, flags, _, aid, ts, dlc = unpack(d)
                if flags == 0 and len(d) <= plain_max:
                    return aid, d[HDR_SIZE:], ts
                if flags & F_ERR:
                    self._track_error(aid, d[HDR_SIZE:])
                return received_message(ts, aid, flags, dlc, d, channel)

        return read

    def _track_error(self, eclass: int, data: bytes):
        if eclass & CAN_ERR_BUSOFF:
            self._state = BusState.ERROR
        elif eclass & CAN_ERR_RESTARTED:
            self._state = BusState.ACTIVE
        elif eclass & CAN_ERR_CRTL and len(data) > 1:
            if data[1] & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
                self._state = BusState.PASSIVE
            elif data[1] & CAN_ERR_CRTL_ACTIVE:
                self._state = BusState.ACTIVE

    # ----------------------------------------------------------------- state, fd, shutdown
    @property
    def state(self) -> BusState:
        """ERROR while the channel is bus-off. Asks the hub (a control round trip); if the hub cannot be asked,
        the state learned from received error frames (bus-off 0x40, restarted 0x100, controller passive)."""
        if not self._closed:
            try:
                if self._ctl is None:
                    self._ctl = HubControl(self.socket_path, timeout=0.5)
                hub_state = self._ctl.channel_state(self.channel)
            except Exception:
                if self._ctl is not None:
                    try:
                        self._ctl.close()
                    except OSError:
                        pass
                    self._ctl = None
            else:
                if hub_state == "bus_off":
                    self._state = BusState.ERROR
                elif self._state is BusState.ERROR:
                    self._state = BusState.ACTIVE
        return self._state

    @state.setter
    def state(self, new_state: BusState) -> None:
        raise NotImplementedError("sim_bus: the bus state is set by the hub (HubControl.bus_off/recover)")

    def fileno(self) -> int:
        return self._fd

    def flush_tx_buffer(self) -> None:
        pass  # frames handed to the hub are on their way; nothing is buffered in this process

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        super().shutdown()
        try:
            self._sock.close()
        except OSError:
            pass
        if self._ctl is not None:
            try:
                self._ctl.close()
            except OSError:
                pass
            self._ctl = None


class CyclicBatch:
    """:meth:`SimBus.cyclic_batch`: the datagram(s) of a fixed list of Messages, with the offset and length of each
    message's payload in them; ``send(timeout)`` refreshes the payloads and sends. Only the data changes from
    one cycle to the next, so the per-frame encoding (message_fields, the header pack, the join) is done once;
    what is sent is byte for byte what :meth:`SimBus.send_batch` sends for the same messages (tested)."""

    def __init__(self, bus: SimBus, msgs: list):
        self.bus = bus
        self.msgs = msgs
        self._encode()

    def _encode(self) -> None:
        bus = self.bus
        recs = [bus._record(m) for m in self.msgs]
        self.pkts = []  # [bytearray datagram]
        # per message: (message, its datagram, payload start, end, its data length); the record's payload may be
        # longer than the message's data (an FD length padded up, wire.message_fields): the padding stays zero
        self._plan = []
        for chunk, pkt in _datagrams(recs):
            pkt = bytearray(pkt)
            off = 0 if len(chunk) == 1 else 2
            for j in chunk:
                n = len(self.msgs[j].data)
                self._plan.append((self.msgs[j], pkt, off + HDR_SIZE, off + HDR_SIZE + n, n))
                off += len(recs[j])
            self.pkts.append(pkt)

    def send(self, timeout: float | None = None) -> None:
        bus = self.bus
        bus._check_sendable()
        for m, pkt, a, b, n in self._plan:
            d = m.data
            if len(d) != n:
                self._encode()  # a payload changed length: encode afresh (not the cyclic case)
                return self.send(timeout)
            pkt[a:b] = d
        for pkt in self.pkts:
            bus._send_pkt(pkt, timeout)
