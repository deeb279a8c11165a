"""Preallocated single-producer single-consumer ring of fixed-layout telemetry records.

:class:`Ring` is the protocol every ring implements: :class:`LocalRing` here (both ends in one process, the
telemetry thread) and :class:`cdpr_rt.ipc.shm_ring.ShmRing` (in shared memory, the telemetry process).

The control loop (producer) copies one sample per cycle into the ring; the telemetry thread (consumer) drains it
in batches. The producer never blocks and never allocates: every slot and its record view are created up front.

Usage from the loop (zero-copy)::

    rec = ring.push()          # view of the next free slot (or of a scratch slot when the ring is full)
    rec["t"] = t; rec["q"][:] = q; ...
    ring.commit()              # makes the record visible to the consumer (or counts it as dropped)

or, with one call that copies from keyword arguments / another record: ``ring.push_from(t=t, q=q, ...)``.

Concurrency model of :class:`LocalRing`: exactly one producer thread and one consumer thread, relying on the GIL
for atomic integer stores. ``_head`` (count of committed records) is written only by the producer, ``_tail``
(count of consumed records) only by the consumer; each side reads the other's counter. A record is written
completely before ``_head`` is advanced, so the consumer never sees a half-written record.

When the ring is full the *newest* sample is dropped (and counted in ``dropped``): overwriting the oldest would
require the producer to move the consumer's index while the consumer may be copying that slot. Drops are visible
downstream as gaps in the ``cycle`` field.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

RECORD_VERSION = 1


def make_sample_dtype(dof: int, n_cables: int, n_params: int) -> np.dtype:
    """Fixed layout of one telemetry sample (little-endian, packed).

    Fields: t (s, f8), cycle (u8), state (u1, supervisor state code), q, qdot, q_des, e (dof f8), tau_des,
    tau_meas, tau_m, omega (n_cables f8), theta_hat (n_params f8), delta_hat (f8), cycle_us, wake_late_us (f4),
    overruns, misses, faults (u4 counters).
    """
    for name, v in (("dof", dof), ("n_cables", n_cables), ("n_params", n_params)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 0:
            raise ValueError(f"{name} must be a non-negative integer, got {v!r}")
    if dof < 1 or n_cables < 1:
        raise ValueError("dof and n_cables must be >= 1")

    def vec(name, n):
        # a zero-length subarray is legal in numpy; keep the field so every rig has the same names
        return (name, "<f8", (int(n),))

    return np.dtype(
        [
            ("t", "<f8"),
            ("cycle", "<u8"),
            ("state", "u1"),
            vec("q", dof),
            vec("qdot", dof),
            vec("q_des", dof),
            vec("e", dof),
            vec("tau_des", n_cables),
            vec("tau_meas", n_cables),
            vec("tau_m", n_cables),
            vec("omega", n_cables),
            vec("theta_hat", n_params),
            ("delta_hat", "<f8"),
            ("cycle_us", "<f4"),
            ("wake_late_us", "<f4"),
            ("overruns", "<u4"),
            ("misses", "<u4"),
            ("faults", "<u4"),
        ]
    )


def copy_batch(buf: np.ndarray, capacity: int, head: int, tail: int, max_n, out):
    """Copy records tail..head (at most max_n, at most len(out)) out of the ring buffer `buf`, oldest first.
    Returns (view of the copied records, count); shared by LocalRing and ShmRing (the caller stores the new tail)."""
    n = head - tail
    if max_n is not None:
        n = min(n, int(max_n))
    if out is not None:
        n = min(n, len(out))
    else:
        out = np.empty(max(n, 0), dtype=buf.dtype)
    if n <= 0:
        return out[:0], 0
    i0 = tail % capacity
    first = min(n, capacity - i0)
    out[:first] = buf[i0 : i0 + first]
    if n > first:
        out[first:n] = buf[: n - first]
    return out[:n], n


@runtime_checkable
class Ring(Protocol):
    """A single-producer single-consumer ring of ``capacity`` records of ``dtype`` (see the module docstring).

    Producer: :meth:`push` then :meth:`commit`, or :meth:`push_from`; never blocks, never allocates, drops the
    newest record when full. Consumer: :meth:`pop_batch`. Counters: ``pushed``, ``dropped``, ``consumed``,
    ``len()``, :meth:`stats`."""

    dtype: np.dtype
    capacity: int

    def push(self): ...

    def commit(self) -> bool: ...

    def push_from(self, record=None, **fields) -> bool: ...

    def pop_batch(self, max_n: int | None = None, out: np.ndarray | None = None) -> np.ndarray: ...

    def __len__(self) -> int: ...

    @property
    def pushed(self) -> int: ...

    @property
    def dropped(self) -> int: ...

    @property
    def consumed(self) -> int: ...

    def stats(self) -> dict: ...


class LocalRing:
    """The :class:`Ring` with both ends in one process (GIL-atomic counters); see the module docstring."""

    def __init__(self, dtype: np.dtype, capacity: int):
        capacity = int(capacity)
        if capacity < 2:
            raise ValueError(f"capacity must be >= 2, got {capacity}")
        self.dtype = np.dtype(dtype)
        self.capacity = capacity
        # slot `capacity` is the scratch slot handed out when the ring is full
        self._buf = np.zeros(capacity + 1, dtype=self.dtype)
        self._views = [self._buf[i] for i in range(capacity + 1)]  # np.void views, created once
        self._head = 0  # committed records (producer-owned)
        self._tail = 0  # consumed records (consumer-owned)
        self._pending = -1  # slot index claimed by push() and not yet committed (producer-owned)
        self.pushed = 0  # commits attempted (producer-owned)
        self.dropped = 0  # commits that found the ring full (producer-owned)
        self._fields = self.dtype.names

    # ---- producer side -------------------------------------------------------------------------------------
    def push(self):
        """Claim the next slot and return a writable record view; call :meth:`commit` once it is filled.

        If the ring is full the view is a scratch slot and the record will be counted as dropped at commit.
        Calling push() twice without commit() reuses the same claim.
        """
        h = self._head
        if h - self._tail >= self.capacity:
            self._pending = self.capacity  # scratch
        else:
            self._pending = h % self.capacity
        return self._views[self._pending]

    def commit(self) -> bool:
        """Publish the record claimed by :meth:`push`. Returns False if it was dropped (ring full)."""
        p = self._pending
        if p < 0:
            raise RuntimeError("commit() without push()")
        self._pending = -1
        self.pushed += 1
        if p == self.capacity:
            self.dropped += 1
            return False
        self._head += 1  # single store: makes the whole record visible to the consumer
        return True

    def push_from(self, record=None, **fields) -> bool:
        """Copy a record (np.void / 0-d or 1-element structured array of the same dtype) and/or keyword fields
        into the next slot and commit. Fields not given keep the slot's previous contents unless ``record``
        is given. Returns False if the sample was dropped."""
        rec = self.push()
        try:
            if record is not None:
                self._buf[self._pending] = record
            for k, v in fields.items():
                rec[k] = v
        except Exception:
            self._pending = -1  # do not publish a half-written record
            raise
        return self.commit()

    # ---- consumer side -------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._head - self._tail

    @property
    def consumed(self) -> int:
        return self._tail

    def pop_batch(self, max_n: int | None = None, out: np.ndarray | None = None) -> np.ndarray:
        """Remove up to ``max_n`` records (oldest first) and return them as a structured array.

        With ``out`` (a preallocated array of the ring's dtype) the records are copied into it and a view
        ``out[:n]`` is returned, so the consumer does not allocate either.
        """
        h = self._head  # read once: records below h are complete
        t = self._tail
        batch, n = copy_batch(self._buf, self.capacity, h, t, max_n, out)
        self._tail = t + n  # single store: frees the slots for the producer
        return batch

    def stats(self) -> dict:
        return {
            "capacity": self.capacity,
            "pushed": self.pushed,
            "dropped": self.dropped,
            "queued": len(self),
            "consumed": self._tail,
        }
