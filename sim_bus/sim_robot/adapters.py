"""The emulated drives as the simulated robot runs them: lockstep hooks on sim_bus.devices' CiA 402 drive and
ODrive axis, their fault codes, and the drive-state questions the brakes and the fail-safe log ask."""

from __future__ import annotations

import can

from drivers.odrive import AXIS_STATES
from sim_bus.devices import Cia402Device, ODriveAxisDevice

ODRIVE_STATE_CMDS = (0x02, 0x07, 0x0B, 0x18)  # Estop, Set_Axis_State, Set_Controller_Mode, Clear_Errors
DEFAULT_CIA_FAULT = 0x2310  # CiA 402: continuous over-current
DEFAULT_ODRIVE_FAULT = 0x00000800  # any non-zero axis_error is a fault for the controller
ENABLED_STATES = ("OPERATION ENABLED", "CLOSED_LOOP_CONTROL")  # drive_state_name of an enabled drive


class SimCia402Device(Cia402Device):
    """Cia402Device whose SYNC can be split in two (lockstep): :meth:`on_frame` of a SYNC applies the latched
    RPDOs (the torque of this cycle) and the synchronous TPDOs are produced later by :meth:`sync_frames`,
    after the plant has advanced, so they carry the state at the start of the controller's next cycle."""

    defer_tpdo = False

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.sync_pending = False

    def _on_sync(self):
        if not self.defer_tpdo:
            return super()._on_sync()
        self._apply_latched()
        self.sync_pending = True
        return []

    def sync_frames(self) -> list[can.Message]:
        """The synchronous TPDOs of the last SYNC (deferred mode), from the present actual values."""
        if not self.sync_pending:
            return []
        self.sync_pending = False
        return self._sync_tpdos()

    @property
    def is_enabled(self) -> bool:
        return self.state == "OPERATION ENABLED" and self._get(0x6061) == 10

    def fault(self, code: int | None = None) -> list[can.Message]:
        return self.inject_fault(DEFAULT_CIA_FAULT if code is None else int(code))

    def describe(self) -> str:
        return (
            f"{self.state} nmt=0x{self.nmt:02X} brake={'on' if self.brake_engaged else 'off'} "
            f"heartbeats={self.heartbeats_seen} comm_errors={len(self.comm_errors)}"
        )


class SimODriveAxis(ODriveAxisDevice):
    """ODriveAxisDevice plus :meth:`status_frames` (heartbeat + encoder estimate at once, lockstep set-up)."""

    def status_frames(self) -> list[can.Message]:
        return [self._heartbeat(), self._encoder()]

    @property
    def is_enabled(self) -> bool:
        return self.axis_state == 8 and not self.axis_error and self.control_mode == 1

    def fault(self, code: int | None = None) -> list[can.Message]:
        return self.inject_error(DEFAULT_ODRIVE_FAULT if code is None else int(code))

    def describe(self) -> str:
        return f"axis_state={self.axis_state} axis_error=0x{self.axis_error:08X} control_mode={self.control_mode}"


def brake_wanted(dev) -> bool:
    """True when the winch's brake is commanded on: ``dev.brake_engaged`` where the device says it, else
    (CiA 402) any state but OPERATION ENABLED, (ODrive) any axis state but CLOSED_LOOP_CONTROL."""
    b = getattr(dev, "brake_engaged", None)
    if b is not None:
        return bool(b)
    st = getattr(dev, "state", None)
    if isinstance(st, str):
        return st != "OPERATION ENABLED"
    return getattr(dev, "axis_state", 1) != 8


def drive_state_name(dev) -> str:
    """The drive's state as the fail-safe log records it (CiA 402 state, or the ODrive axis state name)."""
    st = getattr(dev, "state", None)
    if isinstance(st, str):
        return st
    name = AXIS_STATES.get(int(getattr(dev, "axis_state", 0)), f"STATE {getattr(dev, 'axis_state', '?')}")
    err = getattr(dev, "axis_error", 0)
    return f"{name} axis_error=0x{err:08X}" if err else name
