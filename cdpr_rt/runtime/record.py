"""The loop's record of a run for its figures (``Runtime.series``): fixed capacity, allocated once.

A :class:`DecimatingRecord` takes a sample on every cycle ``k`` with ``k % every == 0`` (``every`` starts at
the loop's ``record_every``, 10 cycles = 10 ms at 1 kHz). When its ``capacity`` samples are taken it keeps the
ones on cycles that are multiples of ``2 every`` (every other one), and samples every ``2 every`` cycles from
then on: it always covers the whole run, at a step that doubles each time it fills. With the default 16384
samples a 30 s run keeps its 10 ms step (3000 samples); a 10 h run ends with a step of 2.56 s (7000-14000
samples). Its memory is fixed from the start: about 200 bytes a sample (planar rig), 3.2 MB, written once when
allocated so that the pages are resident from the start (RSS does not creep up as the record fills).
"""

from __future__ import annotations

import numpy as np


class DecimatingRecord:
    """Preallocated per-cycle samples ``{name: shape}`` (float64) plus the cycle number of each sample."""

    def __init__(self, fields: dict[str, tuple], capacity: int = 16384, every: int = 10):
        if capacity < 2:
            raise ValueError(f"record capacity must be >= 2 samples, got {capacity}")
        if every < 1:
            raise ValueError(f"record step must be >= 1 cycle, got {every}")
        self.capacity = int(capacity)
        self.every0 = int(every)
        # np.full writes every page now (np.zeros would leave them to be faulted in as the record fills)
        self.arrays = {k: np.full((self.capacity, *shape), np.nan) for k, shape in fields.items()}
        self.cycle = np.full(self.capacity, -1, np.int64)
        self.reset()

    def reset(self) -> None:
        self.n = 0
        self.every = self.every0
        self.decimations = 0
        self._last = None
        self._regular = True  # every sample exactly `every` cycles after the one before (no skipped cycle)

    def due(self, k: int) -> bool:
        return k % self.every == 0

    def slot(self, k: int) -> int:
        """The row for cycle ``k``'s sample (making room first when the record is full); the caller writes
        every field of that row."""
        if self.n >= self.capacity:
            self._decimate()
        if self._last is not None and k != self._last + self.every:
            self._regular = False
        self._last = k
        i = self.n
        self.cycle[i] = k
        self.n = i + 1
        return i

    def _decimate(self) -> None:
        # keep the samples on multiples of 2 every. Evenly spaced samples: every other one, a strided copy;
        # after a real-time overrun skipped some cycles, the kept ones are chosen by cycle number. Repeated in
        # the unlikely case that nothing went.
        while self.n >= self.capacity:
            self.every *= 2
            self.decimations += 1
            n = self.n
            if self._regular:
                s = 0 if self.cycle[0] % self.every == 0 else 1
                m = (n - s + 1) // 2
                for a in self.arrays.values():
                    a[:m] = a[s:n:2]
                self.cycle[:m] = self.cycle[s:n:2]
            else:
                keep = np.flatnonzero(self.cycle[:n] % self.every == 0)
                m = keep.size
                for a in self.arrays.values():
                    a[:m] = a[keep]
                self.cycle[:m] = self.cycle[keep]
                self._regular = bool(m < 2 or np.all(np.diff(self.cycle[:m]) == self.every))
            self.n = m
            # the next sample is due one (new) step after the last one kept
            self._last = int(self.cycle[m - 1]) if m else None

    def series(self) -> dict[str, np.ndarray]:
        """Copies of the samples taken, in order: ``{name: (n, *shape)}``."""
        return {k: a[: self.n].copy() for k, a in self.arrays.items()}

    def info(self) -> dict:
        return {
            "samples": self.n,
            "capacity": self.capacity,
            "every_cycles": self.every,
            "decimations": self.decimations,
        }
