"""Device-state watch shared by the drive protocols (drivers/cia402.py, drivers/odrive.py).

Once the loop has armed the drives (``armed = True``), any change a drive reports on its own — leaving
OPERATION ENABLED / closed loop, an NMT state other than OPERATIONAL, an EMCY frame — is a fault the moment it
arrives: the first one is kept in ``device_fault`` as ``(trigger, text)`` (trigger ``drive_state``,
``nmt_state`` or ``emcy``) for the supervisor. Every such event, and those before arming (a boot-up heartbeat,
an EMCY), is also a line in ``notices`` (the loop logs them; at most ``MAX_NOTICES`` are kept, the rest counted
in ``notices_dropped``). A feedback frame whose shaft speed exceeds ``max_omega`` (rad/s at the pulley) is not
a reading: it is counted in ``counters["implausible"]`` and dropped, so the drive timeout acts if it persists.
"""

from __future__ import annotations

import math


class DeviceMonitor:
    MAX_NOTICES = 256

    def _init_monitor(self) -> None:
        self.armed = False
        self.device_fault: tuple[str, str] | None = None
        self.notices: list[str] = []
        self.notices_dropped = 0
        self.max_omega = math.inf
        self.nmt_started: list[int] = []
        self.counters["implausible"] = 0
        self.counters["device_events"] = 0

    def _node_name(self, i: int) -> str:
        a = self.axes[i]
        return f"drive of cable {i + 1} (node {a.node} on {a.bus})"

    def _notice(self, i: int, t: float, text: str) -> None:
        if len(self.notices) < self.MAX_NOTICES:
            self.notices.append(f"{self._node_name(i)}: {text}")
        else:
            self.notices_dropped += 1

    def _device_event(self, i: int, trigger: str, code: int, t: float, text: str) -> None:
        self.counters["device_events"] += 1
        if self.device_fault is None:
            self.device_fault = (trigger, f"{self._node_name(i)} {text}")
            self._notice(i, t, text)
