"""The telemetry ring in shared memory, so the publisher can run in another process (no GIL shared with the loop).

:class:`ShmRing` implements :class:`cdpr_rt.ipc.ring.Ring`: ``push()`` / ``commit()`` / ``push_from()`` for
the producer (the control loop), ``pop_batch(max_n, out)`` for the consumer (the telemetry process), ``pushed``,
``dropped``, ``len()``, ``stats()``. The creator (``ShmRing(dtype, capacity)``) owns the block and unlinks it in
:meth:`ShmRing.unlink`; the other process attaches with ``ShmRing.attach(name, dtype, capacity)``.

Layout of the one block (``multiprocessing.shared_memory``)::

    offset   0: u64 head      committed records          written by the producer only
    offset   8: u64 dropped   commits that found it full  written by the producer only
    offset  64: u64 tail      consumed records            written by the consumer only (own cache line)
    offset 128: records[capacity + 1]                     slot ``capacity`` is the producer's scratch slot

``pushed`` is ``head + dropped`` (every commit advances exactly one of them), so a commit is one 8-byte store.

Memory ordering. Each counter has a single writer and is an aligned 8-byte word, stored and loaded through a
``memoryview`` cast to ``'Q'`` (CPython packs it with a fixed-size ``memcpy``, a single 64-bit ``mov``/``str``
on x86-64 and aarch64), so the other side never sees a torn value. The producer writes the whole record, then
stores ``head``; the consumer loads ``head``, then copies the records below it, then stores ``tail``. On x86-64
(TSO) stores are not reordered with older stores and loads are not reordered with older loads, so a consumer that
sees the new ``head`` sees the complete record, and the producer that sees the new ``tail`` cannot have its later
slot writes overtake the consumer's earlier reads (loads are not reordered with later stores). On weakly ordered
CPUs (aarch64, POWER) nothing here issues a release/acquire fence: in principle a consumer could see ``head``
before the record's bytes. In practice the hundreds of instructions the interpreter executes between the two
stores make it very unlikely, but it is not guaranteed: on such a machine either accept an (exceedingly rare)
stale record in telemetry - never in the control path - or use the in-process thread publisher.

The producer keeps its own copies of head / dropped / the last tail it read as Python ints: ``push()`` reads the
shared ``tail`` only when its cached copy says the ring is full, so the common path is a few attribute operations
and one shared store per commit; nothing is allocated (the record views are made once).
"""

from __future__ import annotations

import json
import time
from multiprocessing import shared_memory

import numpy as np

from cdpr_rt.ipc.ring import copy_batch

_HEAD, _DROPPED, _TAIL = 0, 1, 8  # word indexes (8-byte words)
_HDR = 128  # bytes before the records


class _Shm(shared_memory.SharedMemory):
    def __del__(self):  # the loop may still hold a record view when the block is garbage-collected
        try:
            self.close()
        except (OSError, BufferError):
            pass


class ShmRing:
    """SPSC ring of ``capacity`` records of ``dtype`` in a shared-memory block; see the module docstring."""

    def __init__(self, dtype: np.dtype, capacity: int, *, name: str | None = None, _create: bool = True):
        capacity = int(capacity)
        if capacity < 2:
            raise ValueError(f"capacity must be >= 2, got {capacity}")
        self.dtype = np.dtype(dtype)
        self.capacity = capacity
        size = _HDR + self.dtype.itemsize * (capacity + 1)
        if _create:
            self._shm = _Shm(name=name, create=True, size=size)
        else:
            self._shm = _Shm(name=name, create=False)
            if self._shm.size < size:
                self._shm.close()
                raise ValueError(f"shared memory {name!r} is {self._shm.size} bytes, need {size}")
        self.name = self._shm.name
        self.owner = _create
        self._mv = self._shm.buf[:_HDR].cast("Q")
        if _create:
            for i in range(len(self._mv)):
                self._mv[i] = 0
        self._buf = np.ndarray((capacity + 1,), dtype=self.dtype, buffer=self._shm.buf, offset=_HDR)
        if _create:
            self._buf[...] = np.zeros((), self.dtype)
        self._views = [self._buf[i] for i in range(capacity + 1)]  # np.void views, created once
        # producer-local copies (only meaningful in the producer's process)
        self._head = self._mv[_HEAD]
        self._drop = self._mv[_DROPPED]
        self._tail_seen = self._mv[_TAIL]
        self._pending = -1
        self._final = None  # counters snapshot once closed

    @classmethod
    def attach(cls, name: str, dtype, capacity: int) -> ShmRing:
        """Open an existing ring (the other process); :meth:`close` it, the creator unlinks it."""
        return cls(dtype, capacity, name=name, _create=False)

    def spec(self) -> dict:
        """What the other process needs to attach: ``ShmRing.attach(**ring.spec())``."""
        return {"name": self.name, "dtype": self.dtype, "capacity": self.capacity}

    # ---- producer side -------------------------------------------------------------------------------------
    def push(self):
        """Claim the next slot and return a writable record view; call :meth:`commit` once it is filled.
        If the ring is full the view is a scratch slot and the record will be counted as dropped at commit."""
        h = self._head
        if h - self._tail_seen >= self.capacity:
            self._tail_seen = self._mv[_TAIL]  # refresh only when the cached tail says full
            if h - self._tail_seen >= self.capacity:
                self._pending = self.capacity
                return self._views[self.capacity]
        self._pending = h % self.capacity
        return self._views[self._pending]

    def commit(self) -> bool:
        """Publish the record claimed by :meth:`push`. Returns False if it was dropped (ring full)."""
        p = self._pending
        if p < 0:
            raise RuntimeError("commit() without push()")
        self._pending = -1
        if p == self.capacity:
            self._drop += 1
            self._mv[_DROPPED] = self._drop
            return False
        self._head += 1
        self._mv[_HEAD] = self._head  # single aligned 8-byte store, after the record (module docstring)
        return True

    def push_from(self, record=None, **fields) -> bool:
        rec = self.push()
        try:
            if record is not None:
                self._buf[self._pending] = record
            for k, v in fields.items():
                rec[k] = v
        except Exception:
            self._pending = -1
            raise
        return self.commit()

    # ---- counters (either side) ----------------------------------------------------------------------------
    def _word(self, i):
        if self._final is not None:
            return self._final[i]
        return self._mv[i]

    @property
    def pushed(self) -> int:
        return self._word(_HEAD) + self._word(_DROPPED)

    @property
    def dropped(self) -> int:
        return self._word(_DROPPED)

    @property
    def consumed(self) -> int:
        return self._word(_TAIL)

    def __len__(self) -> int:
        return self._word(_HEAD) - self._word(_TAIL)

    def stats(self) -> dict:
        return {
            "capacity": self.capacity,
            "pushed": self.pushed,
            "dropped": self.dropped,
            "queued": len(self),
            "consumed": self.consumed,
            "shared_memory": self.name,
        }

    # ---- consumer side -------------------------------------------------------------------------------------
    def pop_batch(self, max_n: int | None = None, out: np.ndarray | None = None) -> np.ndarray:
        """Remove up to ``max_n`` records (oldest first); with ``out`` they are copied into it (no allocation)."""
        h = self._mv[_HEAD]  # load once: records below h are complete
        t = self._mv[_TAIL]
        batch, n = copy_batch(self._buf, self.capacity, h, t, max_n, out)
        self._mv[_TAIL] = t + n  # after the copy: frees the slots for the producer
        return batch

    # ---- lifetime ------------------------------------------------------------------------------------------
    def close(self) -> None:
        """Detach (counters stay readable from a snapshot). Idempotent."""
        if self._final is not None:
            return
        self._final = {i: self._mv[i] for i in (_HEAD, _DROPPED, _TAIL)}
        self._views = []
        self._buf = None
        self._mv.release()
        try:
            self._shm.close()
        except BufferError:  # a record view is still referenced (e.g. by a traceback): freed with it
            pass

    def unlink(self) -> None:
        """Close and remove the block's name (creator only). Idempotent."""
        self.close()
        if self.owner:
            self.owner = False
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass


# ---- events ------------------------------------------------------------------------------------------------
EVENT_BYTES = 1016
EVENT_DTYPE = np.dtype([("json", f"S{EVENT_BYTES}")])


class ShmEventQueue:
    """The loop's event mailbox across processes, with :class:`~cdpr_rt.telemetry.publisher.EventQueue`'s API.

    The loop calls ``push(kind, message, **fields)`` (never blocks: a full ring drops the *newest* event and
    counts it); the telemetry process calls ``pop_all()``. Each event is one fixed-size record holding its JSON
    (``[wall_time, kind, message, fields]``, at most 1016 bytes; a longer message is truncated).
    """

    def __init__(self, maxlen: int = 256, *, ring: ShmRing | None = None):
        self.ring = ring if ring is not None else ShmRing(EVENT_DTYPE, maxlen)
        self.maxlen = self.ring.capacity

    @classmethod
    def attach(cls, name: str, maxlen: int) -> ShmEventQueue:
        return cls(ring=ShmRing.attach(name, EVENT_DTYPE, maxlen))

    def push(self, kind: str, message: str = "", **fields) -> None:
        data = json.dumps([time.time(), str(kind), str(message), fields], default=str).encode()
        if len(data) > EVENT_BYTES:  # rare: keep the kind and the start of the message
            msg, cut = str(message), 800
            while True:
                data = json.dumps([time.time(), str(kind)[:100], msg[:cut] + "...", {"truncated": True}]).encode()
                if len(data) <= EVENT_BYTES:
                    break
                cut //= 2
        rec = self.ring.push()
        rec["json"] = data
        self.ring.commit()

    append = push

    def pop_all(self):
        out = []
        for rec in self.ring.pop_batch():
            try:
                t, kind, message, fields = json.loads(bytes(rec["json"]))
                out.append((t, kind, message, fields if isinstance(fields, dict) else {}))
            except (ValueError, TypeError):
                out.append((time.time(), "malformed_event", "", {}))
        return out

    @property
    def name(self) -> str:
        return self.ring.name

    @property
    def pushed(self) -> int:
        return self.ring.pushed

    @property
    def popped(self) -> int:
        return self.ring.consumed

    @property
    def dropped(self) -> int:
        return self.ring.dropped

    def close(self):
        self.ring.close()

    def unlink(self):
        self.ring.unlink()
