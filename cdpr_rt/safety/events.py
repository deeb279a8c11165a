"""A bounded log of events ``(t, kind, text)``: state changes and faults, for telemetry and logs.

It keeps the last ``maxlen`` events and counts every event taken (``total``) and those no longer kept
(``dropped``), so a run that trips often keeps a fixed memory and still says how many there were.
"""

from __future__ import annotations

import collections


class EventLog:
    """The last ``maxlen`` events ``(t, kind, text)``; ``total`` counts every event appended, ``dropped``
    those no longer kept."""

    def __init__(self, maxlen: int = 256):
        self._q = collections.deque(maxlen=maxlen)
        self.maxlen = maxlen
        self.total = 0

    def append(self, ev) -> None:
        self._q.append(ev)
        self.total += 1

    @property
    def dropped(self) -> int:
        return self.total - len(self._q)

    def since(self, total_seen: int) -> list:
        """The events appended after the first ``total_seen`` that are still kept, oldest first."""
        new = min(self.total - total_seen, len(self._q))
        if new <= 0:
            return []
        return list(self._q)[-new:]

    def __iter__(self):
        return iter(self._q)

    def __len__(self):
        return len(self._q)

    def __getitem__(self, i):
        return list(self._q)[i]
