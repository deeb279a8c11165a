"""The sim_bus hub: several named virtual CAN buses (channels) behind one Unix SOCK_SEQPACKET socket.

Run it as ``python -m sim_bus.hub --socket PATH [--bus NAME:BITRATE[:DATA_BITRATE] ...] [--mode realtime|instant]``,
in-process with ``Hub(...).start()`` / ``.stop()`` (a thread, for tests), or as a child process with
``start_hub_process()`` / ``stop_hub_process()``. See docs/sim_bus.md for the timing model and the faults.

One select() loop, no threads: every client connection is a socket; a bus client is bound to one channel by its
HELLO. Frames of each client wait in a FIFO (its TX queue); when the bus is idle the heads of the FIFOs arbitrate
(lowest identifier wins), the winner occupies the bus for its exact bit time and is then delivered to every other
client of the channel (and echoed to the sender if it asked for receive_own_messages).
"""
from __future__ import annotations

import argparse
import errno
import heapq
import json
import os
import random
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque

from cdpr_rt.system.lifeline import child_env, die_with_parent

from . import timing
from .wire import (
    CAN_ERR_BUSOFF, CAN_ERR_PROT, CAN_ERR_PROT_STUFF, CAN_ERR_RESTARTED, F_BRS, F_ECHO, F_ERR, F_ESI, F_EXT, F_FD,
    F_KNOWN, F_RTR, HDR, HDR_SIZE, MAX_BATCH, MAX_DATAGRAM, MAX_FRAME_SIZE, T_CMD, T_FRAME, T_FRAMES, T_HELLO,
    T_HELLO_REPLY, T_REPLY,
    message_fields, pack_json, unpack_json,
)

__all__ = ["Hub", "LocalBus", "LocalFrame", "start_hub_process", "stop_hub_process", "parse_bus_spec", "main"]

PROTOCOL_VERSION = 1
_FD_LENGTHS = frozenset(timing.FD_LENGTHS)
_MSG_DONTWAIT = socket.MSG_DONTWAIT
_NOSIG = getattr(socket, "MSG_NOSIGNAL", 0)
_SEND_FLAGS = _MSG_DONTWAIT | _NOSIG
_READ_BATCH = 256  # datagrams read from one client per loop turn (fairness)


def parse_bus_spec(spec) -> tuple[str, int, int | None]:
    """'NAME:BITRATE[:DATA_BITRATE]' or (name, bitrate[, data_bitrate]) -> (name, bitrate, data_bitrate|None)."""
    if isinstance(spec, str):
        parts = spec.split(":")
        if len(parts) not in (2, 3) or not parts[0]:
            raise ValueError(f"bus spec {spec!r}: expected NAME:BITRATE[:DATA_BITRATE]")
        name, rate = parts[0], int(float(parts[1]))
        drate = int(float(parts[2])) if len(parts) == 3 else None
    else:
        name, rate, *rest = spec
        rate = int(rate)
        drate = int(rest[0]) if rest and rest[0] else None
    if rate <= 0 or (drate is not None and drate <= 0):
        raise ValueError(f"bus {name!r}: bitrates must be positive")
    return str(name), rate, drate


class _Client:
    __slots__ = ("sock", "fd", "role", "channel", "own", "txq", "outq", "malformed", "throttled", "dead", "name",
                 "local", "inbox", "handler")

    def __init__(self, sock: socket.socket | None):
        self.sock = sock
        self.fd = sock.fileno() if sock is not None else -1
        self.local = False        # an in-process node's bus (Hub.local_bus): frames go to inbox, not a socket
        self.inbox = None
        self.handler = None       # local: callable(list[LocalFrame]) the loop hands the inbox to
        self.role = None          # None until HELLO, then "bus" or "control"
        self.channel = None
        self.own = False
        self.txq = deque()        # frames waiting for the bus: (t_submit, key, flags, arb_id, dlc, data)
        self.outq = deque()       # datagrams the kernel could not take yet
        self.malformed = 0
        self.throttled = False
        self.dead = False
        self.name = ""


class _Channel:
    def __init__(self, hub: "Hub", cid: int, name: str, bitrate: int, data_bitrate: int | None):
        self.hub = hub
        self.cid = cid
        self.name = name
        self.bitrate = bitrate
        self.data_bitrate = data_bitrate
        self.fd = data_bitrate is not None
        self.clients: list[_Client] = []
        self.pending: list[_Client] = []   # clients with a non-empty txq
        self.in_flight = None              # (end, kind, payload, sender, dur, bits)
        self.busy_until = 0.0
        self.err_q: deque = deque()        # (t_submit, error_class, data, sender|None)
        self.delayed: list = []            # heap of (due, seq, flags, arb_id, dlc, data, sender)
        self.held = False
        self.bus_off = False
        self.recover_at = None
        self.clear_faults()
        self.reset_stats(time.monotonic())

    # ----------------------------------------------------------------- faults / stats
    def clear_faults(self):
        self.drop_next = 0
        self.drop_next_id = None
        self.drop_p = 0.0
        self.drop_p_id = None
        self.rng = random.Random(0)
        self.delay_s = 0.0
        self.delay_left = None   # None = every matching frame until cleared
        self.delay_id = None

    def reset_stats(self, now: float):
        self.t_reset = now
        self.frames = 0
        self.bits = 0
        self.busy = 0.0
        self.dropped = 0
        self.delayed_n = 0
        self.error_frames = 0
        self.rejected = 0
        self.rx_overflow = 0
        self.nbuckets = 10
        self.bucket_w = self.hub.window / self.nbuckets
        self.bucket_busy = [0.0] * self.nbuckets
        self.bucket_idx = [-1] * self.nbuckets

    def _account(self, end: float, dur: float, bits: int):
        self.busy += dur
        self.bits += bits
        idx = int(end / self.bucket_w)
        slot = idx % self.nbuckets
        if self.bucket_idx[slot] != idx:
            self.bucket_idx[slot] = idx
            self.bucket_busy[slot] = 0.0
        self.bucket_busy[slot] += dur

    def stats(self, now: float) -> dict:
        elapsed = now - self.t_reset
        cur = int(now / self.bucket_w)
        first = cur - self.nbuckets + 1
        wbusy = sum(b for b, i in zip(self.bucket_busy, self.bucket_idx) if first <= i <= cur)
        wspan = min(now - first * self.bucket_w, elapsed)
        return {
            "bitrate": self.bitrate, "data_bitrate": self.data_bitrate, "fd": self.fd,
            "frames": self.frames, "bits": self.bits, "busy_s": self.busy, "elapsed_s": elapsed,
            "load": self.busy / elapsed if elapsed > 0 else 0.0,
            "load_window": wbusy / wspan if wspan > 0 else 0.0, "window_s": self.hub.window,
            "dropped": self.dropped, "delayed": self.delayed_n, "error_frames": self.error_frames,
            "rejected": self.rejected, "rx_overflow": self.rx_overflow,
            "pending": sum(len(c.txq) for c in self.pending) + len(self.err_q),
            "in_flight": self.in_flight is not None, "waiting_delayed": len(self.delayed),
            "clients": len(self.clients), "held": self.held, "bus_off": self.bus_off,
            "state": "bus_off" if self.bus_off else "active",
        }

    # ----------------------------------------------------------------- the bus
    def advance(self, now: float, instant: bool):
        """Run the bus up to ``now``. Returns the monotonic time of the next event, or None."""
        while True:
            inf = self.in_flight
            if inf is not None:
                if inf[0] > now and not instant:
                    break
                self.in_flight = None
                self._complete(inf)
                continue
            if self.bus_off:
                if self.recover_at is not None and now >= self.recover_at:
                    self.recover(now)
                    continue
                break
            if self.held:
                break
            if self.err_q:
                t_sub, eclass, edata, sender = self.err_q.popleft()
                start = self.busy_until if self.busy_until > t_sub else t_sub
                dur = timing.ERROR_FRAME_BITS / self.bitrate
                end = start + dur
                self.busy_until = end
                self._account(end, dur, timing.ERROR_FRAME_BITS)
                self.in_flight = (end, 1, (eclass, edata), sender)
                continue
            pend = self.pending
            if not pend:
                break
            busy = self.busy_until
            if len(pend) == 1:
                c = pend[0]
                head = c.txq[0]
                start = busy if busy > head[0] else head[0]
            else:
                earliest = min(cl.txq[0][0] for cl in pend)
                start = busy if busy > earliest else earliest
                c = None
                bkey = None
                for cl in pend:
                    h = cl.txq[0]
                    if h[0] <= start and (bkey is None or h[1] < bkey):
                        c, bkey = cl, h[1]
            fr = c.txq.popleft()
            if not c.txq:
                pend.remove(c)
            if c.throttled and len(c.txq) < self.hub.tx_queue_len:
                c.throttled = False
                self.hub._rlist_dirty = True
            _, _, flags, aid, dlc, data = fr
            if flags & F_FD:
                nom, fast = timing.fd_frame_bits(aid, bool(flags & F_EXT), data, bool(flags & F_BRS),
                                                 bool(flags & F_ESI), self.hub.stuffing)
                dur = nom / self.bitrate + (fast / self.data_bitrate if fast else 0.0)
                bits = nom + fast
            else:
                bits = timing.frame_bits(aid, bool(flags & F_EXT), dlc, data, bool(flags & F_RTR),
                                         self.hub.stuffing)
                dur = bits / self.bitrate
            end = start + dur
            self.busy_until = end
            self.frames += 1
            self._account(end, dur, bits)
            self.in_flight = (end, 0, fr, c)
        nxt = None
        if self.in_flight is not None:
            nxt = self.in_flight[0]
        if self.delayed:
            d = self.delayed[0][0]
            while d <= now:
                _, _, flags, aid, dlc, data, sender = heapq.heappop(self.delayed)
                self._deliver(flags, aid, dlc, data, d, sender)
                if not self.delayed:
                    break
                d = self.delayed[0][0]
            if self.delayed and (nxt is None or d < nxt):
                nxt = d
        if self.bus_off and self.recover_at is not None and (nxt is None or self.recover_at < nxt):
            nxt = self.recover_at
        return nxt

    def _complete(self, inf):
        end, kind, payload, sender = inf
        if kind == 1:
            eclass, edata = payload
            self.error_frames += 1
            self._deliver(F_ERR, eclass, len(edata), edata, end, sender)
            return
        _, _, flags, aid, dlc, data = payload
        # drop faults
        if self.drop_next and (self.drop_next_id is None or self.drop_next_id == aid):
            self.drop_next -= 1
            self.dropped += 1
            return
        if self.drop_p and (self.drop_p_id is None or self.drop_p_id == aid) and self.rng.random() < self.drop_p:
            self.dropped += 1
            return
        if self.delay_s and (self.delay_id is None or self.delay_id == aid):
            delay = self.delay_s
            if self.delay_left is not None:
                self.delay_left -= 1
                if self.delay_left <= 0:
                    self.delay_s = 0.0
            self.delayed_n += 1
            self.hub._seq += 1
            heapq.heappush(self.delayed, (end + delay, self.hub._seq, flags, aid, dlc, data, sender))
            return
        self._deliver(flags, aid, dlc, data, end, sender)

    def _deliver(self, flags, aid, dlc, data, t_mono, sender):
        ts = t_mono + self.hub._epoch
        pkt = None
        send = self.hub._send
        for cl in self.clients:
            if cl.local:
                if cl is not sender or cl.own:
                    if len(cl.inbox) >= self.hub.rx_queue_len:
                        self.rx_overflow += 1      # a node that does not take its frames: bounded, as a socket's
                        continue
                    cl.inbox.append((flags if cl is not sender else flags | F_ECHO, aid, dlc, data, ts))
                    self.hub._local_ready.add(cl)
                continue
            if cl is sender:
                if cl.own:
                    send(cl, HDR.pack(T_FRAME, flags | F_ECHO, self.cid, aid, ts, dlc) + data, self)
            else:
                if pkt is None:
                    pkt = HDR.pack(T_FRAME, flags, self.cid, aid, ts, dlc) + data
                send(cl, pkt, self)

    def broadcast_error(self, eclass: int, data: bytes, now: float):
        """Error frame delivered at once to every client (bus-off / restart notifications)."""
        self.error_frames += 1
        self._deliver(F_ERR, eclass, len(data), data, now, None)

    def go_bus_off(self, now: float, recover_after: float | None):
        if self.bus_off:
            self.recover_at = now + recover_after if recover_after is not None else None
            return
        self.bus_off = True
        self.recover_at = now + recover_after if recover_after is not None else None
        # frames on the wire and in the TX queues are lost
        lost = sum(len(c.txq) for c in self.pending) + (1 if self.in_flight is not None else 0)
        self.rejected += lost
        for c in self.pending:
            c.txq.clear()
            if c.throttled:
                c.throttled = False
                self.hub._rlist_dirty = True
        self.pending.clear()
        self.in_flight = None
        self.err_q.clear()
        self.busy_until = max(self.busy_until, now)
        self.broadcast_error(CAN_ERR_BUSOFF, bytes(8), now)

    def recover(self, now: float):
        if not self.bus_off:
            return
        self.bus_off = False
        self.recover_at = None
        self.busy_until = max(self.busy_until, now)
        self.broadcast_error(CAN_ERR_RESTARTED, bytes(8), now)


class LocalFrame:
    """A frame delivered to an in-process node: the attributes of python-can's Message that the emulated
    devices read (a Message costs ~1 us to build, and a simulated rig receives thousands a second)."""
    __slots__ = ("arbitration_id", "data", "dlc", "timestamp", "channel", "is_extended_id", "is_remote_frame",
                 "is_error_frame", "is_fd", "bitrate_switch", "error_state_indicator", "is_rx")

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
        return (f"LocalFrame(channel={self.channel!r}, id=0x{self.arbitration_id:X}, dlc={self.dlc}, "
                f"data={bytes(self.data).hex()}, t={self.timestamp:.6f}, rx={self.is_rx})")


class LocalBus:
    """A bus of an in-process node (Hub.local_bus): ``send``/``send_batch`` queue python-can messages on the
    channel as a socket client's frames are queued; received frames go to ``handler`` (set by the node), called
    from the hub's loop. Frames the hub refuses (bus-off, CAN FD on a classic bus) are counted by the channel,
    as for socket clients; a malformed message raises can.CanError, as python-can buses do."""

    def __init__(self, hub: "Hub", client: _Client):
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

    def __init__(self, socket_path: str, buses=(), mode: str = "realtime", stuffing: str = "exact",
                 default_bitrate: int = 500_000, auto_create: bool = True, tx_queue_len: int = 1024,
                 rx_queue_len: int = 100_000, window: float = 1.0):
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
        self.channels: dict[str, _Channel] = {}
        self._by_id: list[_Channel] = []
        self.clients: dict[int, _Client] = {}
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
        # in-process nodes (attach_node): their buses are _Client objects without a socket
        self._local_ready: set = set()      # local clients with frames in their inbox
        self._nodes: list = []
        self._node_fds: dict = {}           # fd -> callback() of a node's own file descriptors
        self.commands: dict = {}            # extra control commands: name -> callable(req, now) -> reply dict
        for spec in buses:
            name, rate, drate = parse_bus_spec(spec)
            self.add_channel(name, rate, drate)

    # ----------------------------------------------------------------- public
    def add_channel(self, name: str, bitrate: int, data_bitrate: int | None = None) -> _Channel:
        ch = self.channels.get(name)
        if ch is not None:
            if ch.bitrate != bitrate or ch.data_bitrate != data_bitrate:
                raise ValueError(f"channel {name!r} exists with bitrate {ch.bitrate}/{ch.data_bitrate}")
            return ch
        if len(self._by_id) >= 0xFFFF:
            raise ValueError("too many channels")
        ch = _Channel(self, len(self._by_id), name, int(bitrate), int(data_bitrate) if data_bitrate else None)
        self.channels[name] = ch
        self._by_id.append(ch)
        return ch

    def local_bus(self, channel: str, *, receive_own_messages: bool = False, name: str = "") -> "LocalBus":
        """A bus client inside this process (for a node run by the hub's own loop, see attach_node): its frames
        take the same queue, arbitration and bit time as a socket client's, and the frames delivered to it wait
        in its inbox until the loop hands them to the node (``node.hub_frames``). Only from the hub's thread (or
        before it serves)."""
        ch = self.channels.get(channel)
        if ch is None:
            raise KeyError(f"no channel {channel!r} on this hub (known: {sorted(self.channels)})")
        c = _Client(None)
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
                raise RuntimeError(f"socket {path} is in use (another sim_bus hub listens on it): choose another "
                                   f"--socket")
            finally:
                probe.close()
        s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        s.bind(path)
        s.listen(64)
        s.setblocking(False)
        self._listener = s

    def start(self) -> "Hub":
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
        from cdpr_rt.system.rtsched import freeze_heap_if_main
        freeze_heap_if_main()  # start-up's objects out of the collector's way (cdpr_rt.system.rtsched.freeze_heap)
        listener = self._listener
        lfd = listener.fileno()
        wake = self._wake_r
        clients = self.clients
        instant = self.instant
        rlist: list = []
        monotonic = time.monotonic
        active: set = set()   # channels with something to do
        try:
            while not self._stopping:
                if self._rlist_dirty:
                    rlist = [lfd, wake] + [fd for fd, c in clients.items() if not c.throttled] + \
                        list(self._node_fds)
                    self._rlist_dirty = False
                # next event
                timeout = None
                now = monotonic()
                nxt_all = None
                for ch in list(active):
                    nxt = ch.advance(now, instant)
                    if nxt is None and ch.in_flight is None and not ch.pending and not ch.err_q and \
                            not ch.delayed and not (ch.bus_off and ch.recover_at is not None):
                        active.discard(ch)
                    elif nxt is not None and (nxt_all is None or nxt < nxt_all):
                        nxt_all = nxt
                if self._nodes or self._local_ready:
                    nxt_node = self._run_nodes(now)
                    if self._touched:           # a node queued frames: they may go on the bus at once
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
                            print(f"sim_bus.hub: node input on fd {fd} failed: {type(exc).__name__}: {exc}",
                                  file=sys.stderr)
                    else:
                        c = clients.get(fd)
                        if c is not None:
                            try:
                                ch = self._read_client(c, now)
                            except Exception as exc:  # never let one client's input bring the hub down
                                self._bad(c)
                                print(f"sim_bus.hub: dropping input of client {fd}: {type(exc).__name__}: {exc}",
                                      file=sys.stderr)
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
                if c.handler is None:      # no node takes this bus' frames: dropped (kept, they would pile up)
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
        import traceback
        node = getattr(who, "__self__", who)
        print(f"sim_bus.hub: in-process node {type(node).__name__} failed and is detached: "
              f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}", file=sys.stderr)
        self.detach_node(node)
        for ch in self.channels.values():
            for c in ch.clients:
                if c.local and getattr(c.handler, "__self__", c.handler) is node:
                    c.handler = None

    def _take_local(self, c: _Client, msg, now: float) -> None:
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

    def _drop_local(self, c: _Client) -> None:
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
            c = _Client(s)
            self.clients[c.fd] = c
            self._rlist_dirty = True

    def _drop_client(self, c: _Client):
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

    def _kill(self, c: _Client):
        if not c.dead:
            c.dead = True
            self._dead.append(c)

    def _send(self, c: _Client, pkt: bytes, ch=None):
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

    def _flush(self, c: _Client):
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

    def _bad(self, c: _Client):
        self.malformed += 1
        c.malformed += 1

    def _read_client(self, c: _Client, now: float):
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
                        self._bad(c)       # trailing bytes after the last record
                if throttled:
                    break
            elif kind == T_HELLO and c.role is None:
                self._hello(c, d, now)
                ch = c.channel
            elif kind == T_CMD and c.role == "control":
                try:
                    req = unpack_json(d)
                    reply = self._command(req, now)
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

    def _take_frame(self, c: _Client, ch, d: bytes, off: int, end: int, now: float) -> int:
        """Validate the FRAME at d[off:end] from client c and queue it: 0 not queued (malformed: counted; or
        refused: bus-off, FD on a classic bus), 1 queued, 2 queued and the client's TX queue is now full."""
        _, flags, cid, aid, _ts, dlc = HDR.unpack_from(d, off)
        data = d[off + HDR_SIZE:end]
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

    def _enqueue(self, c: _Client, ch, flags: int, aid: int, dlc: int, data: bytes, now: float) -> bool:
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
        c.txq.append((now, timing.arbitration_key(aid, bool(flags & F_EXT), bool(flags & F_RTR)),
                      flags, aid, dlc, data))
        return True

    def _hello(self, c: _Client, d: bytes, now: float):
        try:
            req = unpack_json(d)
            role = req.get("role", "bus")
            if role == "control":
                c.role = "control"
                self._send(c, pack_json(T_HELLO_REPLY, {"ok": True, "version": PROTOCOL_VERSION,
                                                        "mode": self.mode}))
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
                ch = self.add_channel(name, int(bitrate or self.default_bitrate),
                                      int(data_bitrate) if fd else None)
            else:
                if bitrate and int(bitrate) != ch.bitrate:
                    raise ValueError(f"channel {name!r} runs at {ch.bitrate} bit/s, client asked for {bitrate}")
                if fd and not ch.fd:
                    raise ValueError(f"channel {name!r} is not a CAN FD bus")
                if fd and data_bitrate and int(data_bitrate) != ch.data_bitrate:
                    raise ValueError(f"channel {name!r} data phase runs at {ch.data_bitrate} bit/s, "
                                     f"client asked for {data_bitrate}")
        except Exception as exc:
            self._bad(c)
            self._send(c, pack_json(T_HELLO_REPLY, {"ok": False, "error": f"{type(exc).__name__}: {exc}"}))
            return
        c.role = "bus"
        c.channel = ch
        c.own = bool(req.get("receive_own_messages", False))
        c.name = str(req.get("name", ""))
        ch.clients.append(c)
        self._send(c, pack_json(T_HELLO_REPLY, {
            "ok": True, "version": PROTOCOL_VERSION, "mode": self.mode, "channel": name, "channel_id": ch.cid,
            "epoch": self._epoch,
            "bitrate": ch.bitrate, "data_bitrate": ch.data_bitrate, "fd": ch.fd,
            "state": "bus_off" if ch.bus_off else "active"}))

    # ----------------------------------------------------------------- control commands
    def _chan(self, req: dict) -> _Channel:
        name = req.get("channel")
        ch = self.channels.get(name)
        if ch is None:
            raise KeyError(f"no channel {name!r}")
        return ch

    def _command(self, req: dict, now: float) -> dict:
        cmd = req.get("cmd")
        if cmd == "ping":
            return {"ok": True, "version": PROTOCOL_VERSION, "mode": self.mode, "stuffing": self.stuffing,
                    "channels": sorted(self.channels), "pid": os.getpid()}
        if cmd == "stats":
            name = req.get("channel")
            chans = [self._chan(req)] if name is not None else list(self.channels.values())
            return {"ok": True, "malformed": self.malformed, "clients": len(self.clients), "mode": self.mode,
                    "channels": {ch.name: ch.stats(now) for ch in chans}}
        if cmd == "reset_stats":
            name = req.get("channel")
            chans = [self._chan(req)] if name is not None else list(self.channels.values())
            for ch in chans:
                ch.reset_stats(now)
            if name is None and req.get("malformed", True):
                self.malformed = 0
            return {"ok": True}
        if cmd == "add_bus":
            self.add_channel(str(req["name"]), int(req["bitrate"]),
                             int(req["data_bitrate"]) if req.get("data_bitrate") else None)
            return {"ok": True}
        if cmd == "shutdown":
            self._stopping = True
            return {"ok": True}
        extra = self.commands.get(cmd)
        if extra is not None:
            return extra(req, now)
        ch = self._chan(req)
        self._touched.add(ch)
        if cmd == "channel_state":
            return {"ok": True, "state": "bus_off" if ch.bus_off else "active"}
        if cmd == "drop":
            aid = req.get("arbitration_id")
            count, p = req.get("count"), req.get("probability")
            if count is None and p is None:
                raise ValueError("drop needs count or probability")
            if count is not None:
                ch.drop_next = int(count)
                ch.drop_next_id = None if aid is None else int(aid)
            if p is not None:
                if not 0.0 <= float(p) <= 1.0:
                    raise ValueError("probability must be in [0, 1]")
                ch.drop_p = float(p)
                ch.drop_p_id = None if aid is None else int(aid)
                ch.rng = random.Random(req.get("seed", 0))
            return {"ok": True}
        if cmd == "delay":
            ms = float(req["ms"])
            if ms < 0:
                raise ValueError("delay must be >= 0 ms")
            ch.delay_s = ms / 1000.0
            count = req.get("count")
            ch.delay_left = None if count is None else int(count)
            aid = req.get("arbitration_id")
            ch.delay_id = None if aid is None else int(aid)
            return {"ok": True}
        if cmd == "error":
            count = int(req.get("count", 1))
            eclass = int(req.get("error_class", CAN_ERR_PROT))
            data = bytes(req.get("data", [0, 0, CAN_ERR_PROT_STUFF, 0, 0, 0, 0, 0]))
            if not 0 <= eclass <= 0x1FFFFFFF or len(data) > 8:
                raise ValueError("error_class must fit 29 bits and data at most 8 bytes")
            if ch.bus_off:
                raise ValueError(f"channel {ch.name!r} is bus-off")
            for _ in range(count):
                ch.err_q.append((now, eclass, data, None))
            return {"ok": True}
        if cmd == "bus_off":
            rec = req.get("recover_after_ms")
            ch.go_bus_off(now, None if rec is None else float(rec) / 1000.0)
            return {"ok": True}
        if cmd == "recover":
            ch.recover(now)
            return {"ok": True}
        if cmd == "hold":
            ch.held = True
            return {"ok": True}
        if cmd == "release":
            if ch.held:
                ch.held = False
                # the bus was blocked until now: everything queued meanwhile contends at this instant
                ch.busy_until = max(ch.busy_until, now)
            return {"ok": True}
        if cmd == "clear_faults":
            ch.clear_faults()
            return {"ok": True}
        raise ValueError(f"unknown command {cmd!r}")


# --------------------------------------------------------------------- process helpers
def start_hub_process(socket_path, buses=(), mode: str = "realtime", timeout: float = 10.0,
                      extra_args=(), python: str | None = None, argv=None, **popen_kwargs) -> subprocess.Popen:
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
    popen_kwargs.setdefault("env", child_env())      # the hub ends when its starter dies (cdpr_rt.system.lifeline)
    proc = subprocess.Popen(args, **popen_kwargs)
    deadline = time.monotonic() + timeout
    try:
        from .control import HubControl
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


def _reduce_timer_slack(ns: int = 1000) -> None:
    """Linux wakes a sleeping select() up to 50 us late by default (timer slack); the hub sleeps until the end of
    each frame's bit time, so ask for 1 us. Best effort: ignored where prctl is unavailable."""
    from cdpr_rt.system.rtsched import set_timer_slack
    set_timer_slack(ns)


def main(argv=None) -> int:
    die_with_parent()       # started with lifeline.child_env(): end with the process that started us
    p = argparse.ArgumentParser(prog="python -m sim_bus.hub", description="sim_bus virtual CAN hub")
    p.add_argument("--socket", required=True, help="Unix socket path")
    p.add_argument("--bus", action="append", default=[], metavar="NAME:BITRATE[:DATA_BITRATE]",
                   help="declare a channel (repeatable); a data bitrate makes it a CAN FD bus")
    p.add_argument("--mode", choices=("realtime", "instant"), default="realtime")
    p.add_argument("--stuffing", choices=("exact", "worst", "none"), default="exact")
    p.add_argument("--default-bitrate", type=int, default=500_000)
    p.add_argument("--no-auto-create", action="store_true", help="refuse clients of undeclared channels")
    p.add_argument("--tx-queue-len", type=int, default=1024)
    p.add_argument("--window", type=float, default=1.0, help="bus-load window in seconds")
    a = p.parse_args(argv)
    try:
        hub = Hub(a.socket, a.bus, mode=a.mode, stuffing=a.stuffing, default_bitrate=a.default_bitrate,
                  auto_create=not a.no_auto_create, tx_queue_len=a.tx_queue_len, window=a.window)
        hub.bind()
    except (ValueError, RuntimeError, OSError) as exc:     # one line, exit 2 (a parent relays it)
        print(f"sim_bus hub: {exc}", file=sys.stderr)
        return 2

    def _term(signum, frame):
        hub.stop()

    signal.signal(signal.SIGTERM, _term)
    signal.signal(signal.SIGINT, _term)
    hub.serve_forever()
    return 0


if __name__ == "__main__":
    sys.exit(main())
