"""The hub's server: one select() loop, no threads. Every client connection is a socket; a bus client is bound to
one channel by its HELLO. Frames of each client wait in a FIFO (its TX queue); when the bus is idle the heads of
the FIFOs arbitrate (lowest identifier wins), the winner occupies the bus for its exact bit time and is then
delivered to every other client of the channel (and echoed to the sender if it asked for receive_own_messages).
In-process nodes (attach_node) run in the same loop on local buses."""

from __future__ import annotations

import os
import select
import socket
import sys
import threading
import time
import traceback
from collections import deque

from cdpr_rt.system.rtsched import freeze_heap_if_main, set_timer_slack
from sim_bus import timing
from sim_bus.wire import (
    F_BRS,
    F_ECHO,
    F_ERR,
    F_ESI,
    F_EXT,
    F_FD,
    F_KNOWN,
    F_RTR,
    HDR,
    HDR_SIZE,
    MAX_BATCH,
    MAX_DATAGRAM,
    MAX_FRAME_SIZE,
    PROTOCOL_VERSION,
    T_CMD,
    T_FRAME,
    T_FRAMES,
    T_HELLO,
    T_HELLO_REPLY,
    T_REPLY,
    message_fields,
    pack_json,
    unpack_json,
)

from .channel import Channel, Client, parse_bus_spec
from .commands import command
from .local import LocalBus, LocalFrame

_FD_LENGTHS = frozenset(timing.FD_LENGTHS)
_SEND_FLAGS = socket.MSG_DONTWAIT | getattr(socket, "MSG_NOSIGNAL", 0)
_READ_BATCH = 256  # datagrams read from one client per loop turn (fairness)


def _reduce_timer_slack(ns: int = 1000) -> None:
    """Linux wakes a sleeping select() up to 50 us late by default (timer slack); the hub sleeps until the end of
    each frame's bit time, so ask for 1 us. Best effort: ignored where prctl is unavailable."""
    set_timer_slack(ns)


class Hub:
    """The hub. ``buses``: iterable of 'NAME:BITRATE[:DATA_BITRATE]' strings or (name, bitrate[, data_bitrate]).

    mode: "realtime" (a frame is delivered when its transmission ends on a bus clock paced by the wall clock) or
    "instant" (delivered at once; bus time is still accounted, so loads > 1 mean "a real bus could not carry this").
    stuffing: "exact" | "worst" | "none". auto_create: a HELLO for an unknown channel creates it at the client's
    bitrate (or default_bitrate). tx_queue_len: frames a client may have waiting for the bus before the hub stops
    reading its socket (its send() then fails with "TX queue full" once the socket buffer is full too).
    rx_queue_len: datagrams kept for a client that does not read, beyond the kernel buffer, before frames are
    dropped for it (counted as rx_overflow).
    """

    def __init__(
        self,
        socket_path: str,
        buses=(),
        mode: str = "realtime",
        stuffing: str = "exact",
        default_bitrate: int = 500_000,
        auto_create: bool = True,
        tx_queue_len: int = 1024,
        rx_queue_len: int = 100_000,
        window: float = 1.0,
    ):
        if mode not in ("realtime", "instant"):
            raise ValueError(f"mode must be 'realtime' or 'instant', not {mode!r}")
        if stuffing not in ("exact", "worst", "none"):
            raise ValueError(f"stuffing must be 'exact', 'worst' or 'none', not {stuffing!r}")
        self.socket_path = os.fspath(socket_path)
        self.mode = mode
        self.instant = mode == "instant"
        self.stuffing = stuffing
        self.default_bitrate = int(default_bitrate)
        self.auto_create = auto_create
        self.tx_queue_len = max(1, int(tx_queue_len))
        self.rx_queue_len = int(rx_queue_len)
        self.window = float(window)
        self.channels: dict[str, Channel] = {}
        self._by_id: list[Channel] = []
        self.clients: dict[int, Client] = {}
        self.malformed = 0
        self._seq = 0
        self._epoch = time.time() - time.monotonic()
        self._rlist_dirty = True
        self._wset: set = set()
        self._stopping = False
        self._thread = None
        self._listener = None
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._closed = False
        self._running = False
        self._dead: list = []
        self._touched: set = set()
        # in-process nodes (attach_node): their buses are Client objects without a socket
        self._local_ready: set = set()  # local clients with frames in their inbox
        self._nodes: list = []
        self._node_fds: dict = {}  # fd -> callback() of a node's own file descriptors
        self.commands: dict = {}  # extra control commands: name -> callable(req, now) -> reply dict
        for spec in buses:
            name, rate, drate = parse_bus_spec(spec)
            self.add_channel(name, rate, drate)

    # ----------------------------------------------------------------- public
    def add_channel(self, name: str, bitrate: int, data_bitrate: int | None = None) -> Channel:
        ch = self.channels.get(name)
        if ch is not None:
            if ch.bitrate != bitrate or ch.data_bitrate != data_bitrate:
                raise ValueError(f"channel {name!r} exists with bitrate {ch.bitrate}/{ch.data_bitrate}")
            return ch
        if len(self._by_id) >= 0xFFFF:
            raise ValueError("too many channels")
        ch = Channel(self, len(self._by_id), name, int(bitrate), int(data_bitrate) if data_bitrate else None)
        self.channels[name] = ch
        self._by_id.append(ch)
        return ch

    def local_bus(self, channel: str, *, receive_own_messages: bool = False, name: str = "") -> LocalBus:
        """A bus client inside this process (for a node run by the hub's own loop, see attach_node): its frames
        take the same queue, arbitration and bit time as a socket client's, and the frames delivered to it wait
        in its inbox until the loop hands them to the node (``node.hub_frames``). Only from the hub's thread (or
        before it serves)."""
        ch = self.channels.get(channel)
        if ch is None:
            raise KeyError(f"no channel {channel!r} on this hub (known: {sorted(self.channels)})")
        c = Client(None)
        c.local = True
        c.inbox = deque()
        c.role = "bus"
        c.channel = ch
        c.own = bool(receive_own_messages)
        c.name = name or f"local:{channel}"
        ch.clients.append(c)
        return LocalBus(self, c)

    def attach_node(self, node) -> None:
        """Run ``node`` in the hub's loop, as a simulated device that shares no socket with the hub:

        - ``node.hub_frames(bus, frames)``: the frames delivered to one of its local buses since the last call,
          in order (``LocalFrame`` objects, the python-can Message attributes the devices read);
        - ``node.hub_poll(now) -> float | None``: called every loop turn with monotonic ``now``; does what is due
          and returns the monotonic time it next wants to run (the loop's select wakes up by then);
        - ``node.hub_fds() -> dict[fd, callback()]`` (optional): its own sockets, read when readable.
        A node's exception is printed and the node detached; the hub goes on serving."""
        self._nodes.append(node)
        fds = getattr(node, "hub_fds", None)
        if fds is not None:
            self._node_fds.update(fds())
        self._rlist_dirty = True

    def detach_node(self, node) -> None:
        if node in self._nodes:
            self._nodes.remove(node)
        fds = getattr(node, "hub_fds", None)
        if fds is not None:
            for fd in fds():
                self._node_fds.pop(fd, None)
        self._rlist_dirty = True

    def bind(self):
        """Create and listen on the socket (done by serve_forever/start if not called before)."""
        if self._listener is not None:
            return
        path = self.socket_path
        if len(path.encode()) > 107:
            raise ValueError(f"socket path too long for AF_UNIX ({len(path)} > 107): {path}")
        if os.path.exists(path):
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            try:
                probe.connect(path)
            except OSError:
                os.unlink(path)  # stale socket file of a dead hub
            else:
                raise RuntimeError(
                    f"socket {path} is in use (another sim_bus hub listens on it): choose another --socket"
                )
            finally:
                probe.close()
        s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        s.bind(path)
        s.listen(64)
        s.setblocking(False)
        self._listener = s

    def start(self) -> Hub:
        """Serve in a daemon thread of this process (for tests); returns self once the socket listens."""
        self.bind()
        self._thread = threading.Thread(target=self.serve_forever, name="sim_bus-hub", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0):
        """Ask the loop to end (thread-safe, signal-safe); joins the thread when started with start()."""
        self._stopping = True
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
            self._thread = None
        if not self._running:
            self._close_all()  # bound but never served

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # ----------------------------------------------------------------- loop
    def serve_forever(self):
        self._running = True
        self.bind()
        _reduce_timer_slack()  # per thread: affects only the thread running the loop
        freeze_heap_if_main()  # start-up's objects out of the collector's way (cdpr_rt.system.rtsched.freeze_heap)
        listener = self._listener
        lfd = listener.fileno()
        wake = self._wake_r
        clients = self.clients
        instant = self.instant
        rlist: list = []
        monotonic = time.monotonic
        active: set = set()  # channels with something to do
        try:
            while not self._stopping:
                if self._rlist_dirty:
                    rlist = [lfd, wake] + [fd for fd, c in clients.items() if not c.throttled] + list(self._node_fds)
                    self._rlist_dirty = False
                # next event
                timeout = None
                now = monotonic()
                nxt_all = None
                for ch in list(active):
                    nxt = ch.advance(now, instant)
                    if (
                        nxt is None
                        and ch.in_flight is None
                        and not ch.pending
                        and not ch.err_q
                        and not ch.delayed
                        and not (ch.bus_off and ch.recover_at is not None)
                    ):
                        active.discard(ch)
                    elif nxt is not None and (nxt_all is None or nxt < nxt_all):
                        nxt_all = nxt
                if self._nodes or self._local_ready:
                    nxt_node = self._run_nodes(now)
                    if self._touched:  # a node queued frames: they may go on the bus at once
                        active |= self._touched
                        self._touched.clear()
                        continue
                    if nxt_node is not None and (nxt_all is None or nxt_node < nxt_all):
                        nxt_all = nxt_node
                if self._rlist_dirty:
                    continue
                if nxt_all is not None:
                    timeout = nxt_all - monotonic()
                    if timeout < 0:
                        timeout = 0
                wl = list(self._wset) if self._wset else []
                try:
                    r, w, _ = select.select(rlist, wl, [], timeout)
                except InterruptedError:
                    continue
                now = monotonic()
                for fd in r:
                    if fd == lfd:
                        self._accept()
                    elif fd == wake:
                        try:
                            os.read(wake, 4096)
                        except OSError:
                            pass
                    elif fd in self._node_fds:
                        try:
                            self._node_fds[fd]()
                        except Exception as exc:  # noqa: BLE001 - a node's error must not end the hub
                            print(
                                f"sim_bus.hub: node input on fd {fd} failed: {type(exc).__name__}: {exc}",
                                file=sys.stderr,
                            )
                    else:
                        c = clients.get(fd)
                        if c is not None:
                            try:
                                ch = self._read_client(c, now)
                            except Exception as exc:  # never let one client's input bring the hub down
                                self._bad(c)
                                print(
                                    f"sim_bus.hub: dropping input of client {fd}: {type(exc).__name__}: {exc}",
                                    file=sys.stderr,
                                )
                                ch = c.channel
                            if ch is not None:
                                active.add(ch)
                for fd in w:
                    c = clients.get(fd)
                    if c is not None:
                        self._flush(c)
                if self._dead:
                    for c in self._dead:
                        self._drop_client(c)
                    self._dead.clear()
                for ch in self._touched:
                    active.add(ch)
                self._touched.clear()
        finally:
            self._running = False
            self._close_all()

    def _run_nodes(self, now: float):
        """Hand every local inbox to its handler, then poll the nodes; returns the earliest time a node wants."""
        while self._local_ready:
            ready = list(self._local_ready)
            self._local_ready.clear()
            for c in ready:
                q = c.inbox
                if not q:
                    continue
                if c.handler is None:  # no node takes this bus' frames: dropped (kept, they would pile up)
                    q.clear()
                    continue
                name = c.channel.name
                frames = [LocalFrame(fl, aid, dlc, data, ts, name) for fl, aid, dlc, data, ts in q]
                q.clear()
                try:
                    c.handler(frames)
                except Exception as exc:  # noqa: BLE001
                    self._node_failed(c.handler, exc)
        nxt_all = None
        for node in list(self._nodes):
            try:
                nxt = node.hub_poll(now)
            except Exception as exc:  # noqa: BLE001
                self._node_failed(node, exc)
                continue
            if nxt is not None and (nxt_all is None or nxt < nxt_all):
                nxt_all = nxt
        return nxt_all

    def _node_failed(self, who, exc):
        node = getattr(who, "__self__", who)
        print(
            f"sim_bus.hub: in-process node {type(node).__name__} failed and is detached: "
            f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}",
            file=sys.stderr,
        )
        self.detach_node(node)
        for ch in self.channels.values():
            for c in ch.clients:
                if c.local and getattr(c.handler, "__self__", c.handler) is node:
                    c.handler = None

    def _take_local(self, c: Client, msg, now: float) -> None:
        """Queue python-can message ``msg`` of local client c (LocalBus.send): the checks of _take_frame."""
        ch = c.channel
        flags, dlc, data = message_fields(msg)
        aid = msg.arbitration_id
        if flags & F_FD and not flags & F_ERR:
            if dlc not in _FD_LENGTHS:
                raise ValueError(f"CAN FD frame of {dlc} bytes (valid: {sorted(_FD_LENGTHS)})")
            if not ch.fd:
                ch.rejected += 1
                raise ValueError(f"sim_bus: channel {ch.name!r} is not CAN FD")
        elif dlc > 8:
            raise ValueError(f"classic CAN frame of {dlc} bytes")
        if not 0 <= aid <= (0x1FFFFFFF if flags & F_EXT else 0x7FF):
            raise ValueError(f"arbitration id 0x{aid:X} out of range")
        if not ch.bus_off and not flags & F_ERR and len(c.txq) >= self.tx_queue_len:
            raise BufferError("TX queue full")
        if self._enqueue(c, ch, flags, aid, dlc, data, now):
            self._touched.add(ch)

    def _drop_local(self, c: Client) -> None:
        ch = c.channel
        if ch is not None and c in ch.clients:
            ch.clients.remove(c)
        c.inbox.clear()
        c.handler = None
        self._local_ready.discard(c)

    def _close_all(self):
        if self._closed:
            return
        self._closed = True
        for c in list(self.clients.values()):
            try:
                c.sock.close()
            except OSError:
                pass
        self.clients.clear()
        if self._listener is not None:
            try:
                self._listener.close()
            except OSError:
                pass
            try:
                os.unlink(self.socket_path)
            except OSError:
                pass
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass

    def _accept(self):
        for _ in range(64):
            try:
                s, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            s.setblocking(False)
            c = Client(s)
            self.clients[c.fd] = c
            self._rlist_dirty = True

    def _drop_client(self, c: Client):
        if c.fd in self.clients and self.clients[c.fd] is c:
            del self.clients[c.fd]
        self._wset.discard(c.fd)
        ch = c.channel
        if ch is not None:
            if c in ch.clients:
                ch.clients.remove(c)
            # frames it already handed over stay in its TX queue and are still transmitted (as socketcan does
            # with frames in the qdisc of a closed socket)
        try:
            c.sock.close()
        except OSError:
            pass
        self._rlist_dirty = True

    def _kill(self, c: Client):
        if not c.dead:
            c.dead = True
            self._dead.append(c)

    def _send(self, c: Client, pkt: bytes, ch=None):
        if c.dead:
            return
        if c.outq:
            if len(c.outq) >= self.rx_queue_len:
                if ch is not None:
                    ch.rx_overflow += 1
                return
            c.outq.append(pkt)
            return
        try:
            c.sock.send(pkt, _SEND_FLAGS)
        except BlockingIOError:
            c.outq.append(pkt)
            self._wset.add(c.fd)
        except OSError:
            self._kill(c)

    def _flush(self, c: Client):
        q = c.outq
        sock = c.sock
        try:
            while q:
                sock.send(q[0], _SEND_FLAGS)
                q.popleft()
        except BlockingIOError:
            return
        except OSError:
            self._kill(c)
        self._wset.discard(c.fd)

    def _bad(self, c: Client):
        self.malformed += 1
        c.malformed += 1

    def _read_client(self, c: Client, now: float):
        sock = c.sock
        ch = c.channel
        touched = None
        for _ in range(_READ_BATCH):
            try:
                d = sock.recv(MAX_DATAGRAM if c.role != "bus" else 1024)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self._kill(c)
                break
            if not d:  # peer closed
                self._kill(c)
                break
            kind = d[0]
            if kind == T_FRAME and ch is not None:
                n = len(d)
                if n < HDR_SIZE or n > MAX_FRAME_SIZE:
                    self._bad(c)
                    continue
                r = self._take_frame(c, ch, d, 0, n, now)
                if r:
                    touched = ch
                    if r == 2:
                        break
            elif kind == T_FRAMES and ch is not None:
                # a batch: records back to back, each a whole FRAME; a malformed record ends the batch (counted)
                n = len(d)
                count = d[1] if n > 1 else 0
                off = 2
                throttled = False
                if not 1 <= count <= MAX_BATCH:
                    self._bad(c)
                    continue
                for _ in range(count):
                    if off + HDR_SIZE > n or d[off] != T_FRAME:
                        self._bad(c)
                        break
                    flags, dlc = d[off + 1], d[off + HDR_SIZE - 1]
                    ln = 0 if flags & F_RTR else dlc
                    end = off + HDR_SIZE + ln
                    if end > n or ln > 64:
                        self._bad(c)
                        break
                    r = self._take_frame(c, ch, d, off, end, now)
                    off = end
                    if r:
                        touched = ch
                        if r == 2:
                            throttled = True
                            break
                else:
                    if off != n:
                        self._bad(c)  # trailing bytes after the last record
                if throttled:
                    break
            elif kind == T_HELLO and c.role is None:
                self._hello(c, d, now)
                ch = c.channel
            elif kind == T_CMD and c.role == "control":
                try:
                    req = unpack_json(d)
                    reply = command(self, req, now)
                except Exception as exc:  # a bad command must never bring the hub down
                    if isinstance(exc, (ValueError, KeyError, TypeError)):
                        self._bad(c)
                    reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
                self._send(c, pack_json(T_REPLY, reply))
                if self._stopping:
                    break
            else:
                self._bad(c)
        return touched

    def _take_frame(self, c: Client, ch, d: bytes, off: int, end: int, now: float) -> int:
        """Validate the FRAME at d[off:end] from client c and queue it: 0 not queued (malformed: counted; or
        refused: bus-off, FD on a classic bus), 1 queued, 2 queued and the client's TX queue is now full."""
        _, flags, cid, aid, _ts, dlc = HDR.unpack_from(d, off)
        data = d[off + HDR_SIZE : end]
        ln = end - off - HDR_SIZE
        ok = cid == ch.cid and not (flags & ~F_KNOWN) and not (flags & F_ECHO)
        if ok:
            if flags & F_ERR:
                ok = aid <= 0x1FFFFFFF and ln <= 8 and dlc == ln
            elif flags & F_FD:
                ok = not (flags & F_RTR) and ln == dlc and ln in _FD_LENGTHS
                if ok and not ch.fd:
                    ch.rejected += 1  # FD frame on a classic bus: a real bus would see errors
                    return 0
            elif flags & F_RTR:
                ok = ln == 0 and dlc <= 8 and not (flags & (F_BRS | F_ESI))
            else:
                ok = ln == dlc and dlc <= 8 and not (flags & (F_BRS | F_ESI))
            if ok:
                ok = aid <= (0x1FFFFFFF if flags & F_EXT else 0x7FF)
        if not ok:
            self._bad(c)
            return 0
        if not self._enqueue(c, ch, flags, aid, dlc, data, now):
            return 0
        if not flags & F_ERR and len(c.txq) >= self.tx_queue_len:
            c.throttled = True
            self._rlist_dirty = True
            return 2
        return 1

    def _enqueue(self, c: Client, ch, flags: int, aid: int, dlc: int, data: bytes, now: float) -> bool:
        """Queue a validated frame of client c (socket or local): an error frame on the channel's error queue, any
        other frame on c's TX queue to arbitrate. False when the channel is bus-off (refused, counted)."""
        if ch.bus_off:
            ch.rejected += 1
            return False
        if flags & F_ERR:
            ch.err_q.append((now, aid, data, c))
            return True
        if not c.txq:
            ch.pending.append(c)
        c.txq.append(
            (now, timing.arbitration_key(aid, bool(flags & F_EXT), bool(flags & F_RTR)), flags, aid, dlc, data)
        )
        return True

    def _hello(self, c: Client, d: bytes, now: float):
        try:
            req = unpack_json(d)
            role = req.get("role", "bus")
            if role == "control":
                c.role = "control"
                self._send(c, pack_json(T_HELLO_REPLY, {"ok": True, "version": PROTOCOL_VERSION, "mode": self.mode}))
                return
            if role != "bus":
                raise ValueError(f"unknown role {role!r}")
            name = req["channel"]
            if not isinstance(name, str) or not name:
                raise ValueError("channel must be a non-empty string")
            bitrate = req.get("bitrate")
            data_bitrate = req.get("data_bitrate")
            fd = req.get("fd")
            ch = self.channels.get(name)
            if ch is None:
                if not self.auto_create:
                    raise KeyError(f"no channel {name!r} on this hub (known: {sorted(self.channels)})")
                if fd and not data_bitrate:
                    data_bitrate = bitrate or self.default_bitrate
                ch = self.add_channel(name, int(bitrate or self.default_bitrate), int(data_bitrate) if fd else None)
            else:
                if bitrate and int(bitrate) != ch.bitrate:
                    raise ValueError(f"channel {name!r} runs at {ch.bitrate} bit/s, client asked for {bitrate}")
                if fd and not ch.fd:
                    raise ValueError(f"channel {name!r} is not a CAN FD bus")
                if fd is False and ch.fd:
                    # a classic controller on an FD bus sees every FD frame as a form error: refused, as a
                    # bitrate mismatch is (fd not given: the client takes the channel as it is)
                    raise ValueError(f"channel {name!r} is a CAN FD bus, client asked for classic CAN (fd=False)")
                if fd and data_bitrate and int(data_bitrate) != ch.data_bitrate:
                    raise ValueError(
                        f"channel {name!r} data phase runs at {ch.data_bitrate} bit/s, client asked for {data_bitrate}"
                    )
        except Exception as exc:
            self._bad(c)
            self._send(c, pack_json(T_HELLO_REPLY, {"ok": False, "error": f"{type(exc).__name__}: {exc}"}))
            return
        c.role = "bus"
        c.channel = ch
        c.own = bool(req.get("receive_own_messages", False))
        c.name = str(req.get("name", ""))
        ch.clients.append(c)
        self._send(
            c,
            pack_json(
                T_HELLO_REPLY,
                {
                    "ok": True,
                    "version": PROTOCOL_VERSION,
                    "mode": self.mode,
                    "channel": name,
                    "channel_id": ch.cid,
                    "epoch": self._epoch,
                    "bitrate": ch.bitrate,
                    "data_bitrate": ch.data_bitrate,
                    "fd": ch.fd,
                    "state": "bus_off" if ch.bus_off else "active",
                },
            ),
        )
