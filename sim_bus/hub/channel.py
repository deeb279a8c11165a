"""Bus timing of the hub: one virtual CAN bus (Channel: arbitration, exact bit time, delivery, faults,
load statistics), the hub's view of a client (Client), and the bus specs 'NAME:BITRATE[:DATA_BITRATE]'."""

from __future__ import annotations

import heapq
import random
import socket
import time
from collections import deque

from sim_bus import timing
from sim_bus.wire import (
    CAN_ERR_BUSOFF,
    CAN_ERR_RESTARTED,
    F_BRS,
    F_ECHO,
    F_ERR,
    F_ESI,
    F_EXT,
    F_FD,
    F_RTR,
    HDR,
    T_FRAME,
)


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


class Client:
    __slots__ = (
        "sock",
        "fd",
        "role",
        "channel",
        "own",
        "txq",
        "outq",
        "malformed",
        "throttled",
        "dead",
        "name",
        "local",
        "inbox",
        "handler",
    )

    def __init__(self, sock: socket.socket | None):
        self.sock = sock
        self.fd = sock.fileno() if sock is not None else -1
        self.local = False  # an in-process node's bus (Hub.local_bus): frames go to inbox, not a socket
        self.inbox = None
        self.handler = None  # local: callable(list[LocalFrame]) the loop hands the inbox to
        self.role = None  # None until HELLO, then "bus" or "control"
        self.channel = None
        self.own = False
        self.txq = deque()  # frames waiting for the bus: (t_submit, key, flags, arb_id, dlc, data)
        self.outq = deque()  # datagrams the kernel could not take yet
        self.malformed = 0
        self.throttled = False
        self.dead = False
        self.name = ""


class Channel:
    def __init__(self, hub, cid: int, name: str, bitrate: int, data_bitrate: int | None):
        self.hub = hub
        self.cid = cid
        self.name = name
        self.bitrate = bitrate
        self.data_bitrate = data_bitrate
        self.fd = data_bitrate is not None
        self.clients: list[Client] = []
        self.pending: list[Client] = []  # clients with a non-empty txq
        self.in_flight = None  # (end, kind, payload, sender, dur, bits)
        self.busy_until = 0.0
        self.err_q: deque = deque()  # (t_submit, error_class, data, sender|None)
        self.delayed: list = []  # heap of (due, seq, flags, arb_id, dlc, data, sender)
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
        self.delay_left = None  # None = every matching frame until cleared
        self.delay_id = None

    def reset_stats(self, now: float):
        self.t_reset = now
        self.frames = 0
        self.fd_frames = 0  # of which CAN FD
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
            "bitrate": self.bitrate,
            "data_bitrate": self.data_bitrate,
            "fd": self.fd,
            "frames": self.frames,
            "fd_frames": self.fd_frames,
            "bits": self.bits,
            "busy_s": self.busy,
            "elapsed_s": elapsed,
            "load": self.busy / elapsed if elapsed > 0 else 0.0,
            "load_window": wbusy / wspan if wspan > 0 else 0.0,
            "window_s": self.hub.window,
            "dropped": self.dropped,
            "delayed": self.delayed_n,
            "error_frames": self.error_frames,
            "rejected": self.rejected,
            "rx_overflow": self.rx_overflow,
            "pending": sum(len(c.txq) for c in self.pending) + len(self.err_q),
            "in_flight": self.in_flight is not None,
            "waiting_delayed": len(self.delayed),
            "clients": len(self.clients),
            "held": self.held,
            "bus_off": self.bus_off,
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
                nom, fast = timing.fd_frame_bits(
                    aid, bool(flags & F_EXT), data, bool(flags & F_BRS), bool(flags & F_ESI), self.hub.stuffing
                )
                dur = nom / self.bitrate + (fast / self.data_bitrate if fast else 0.0)
                bits = nom + fast
                self.fd_frames += 1
            else:
                bits = timing.frame_bits(aid, bool(flags & F_EXT), dlc, data, bool(flags & F_RTR), self.hub.stuffing)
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
                        self.rx_overflow += 1  # a node that does not take its frames: bounded, as a socket's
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
