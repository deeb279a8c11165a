"""The drive backends, by the name a rig gives in ``[can.drives].protocol``.

:mod:`drivers.drive` is the small interface every backend implements (:class:`~drivers.drive.DriveGroup`, as
python-can's ``BusABC``); this module is the registry that maps a protocol name to its backend, the way
python-can resolves ``interface = "socketcan"`` to a bus class. It is the only module that imports the backends,
so neither ``drive.py`` nor a backend imports another backend.

A backend module provides a :class:`~drivers.drive.DriveGroup` subclass (constructed from the rig's raw
config) and a ``frame_plan(rig_cfg)`` listing its cyclic frames for :mod:`drivers.budget`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import NamedTuple

from cdpr_rt.errors import ConfigError
from drivers import cia402, odrive
from drivers.drive import DriveGroup


class Backend(NamedTuple):
    drives: type[DriveGroup]  # built with the rig's raw config
    frame_plan: Callable[[Mapping], list]  # [(bus, name, can_id, dlc, rate_hz)] of its cyclic frames


#: ``[can.drives].protocol`` -> its backend
BACKENDS: dict[str, Backend] = {
    "cia402": Backend(cia402.Cia402Drives, cia402.frame_plan),
    "odrive": Backend(odrive.ODriveDrives, odrive.frame_plan),
}


def backend(rig_cfg: Mapping) -> Backend:
    """The backend the rig's ``[can.drives].protocol`` names; a :class:`ConfigError` for any other value."""
    proto = rig_cfg.get("can", {}).get("drives", {}).get("protocol")
    found = BACKENDS.get(proto) if isinstance(proto, str) else None
    if found is None:
        raise ConfigError(
            f"[can.drives].protocol must be 'cia402' or 'odrive', got {proto!r}", key="can.drives.protocol"
        )
    return found


def make_drives(rig_cfg: Mapping) -> DriveGroup:
    """The rig's drive group, by ``[can.drives].protocol``."""
    return backend(rig_cfg).drives(rig_cfg)


def drive_frame_plan(rig_cfg: Mapping) -> list[tuple[str, str, int, int, float]]:
    """The cyclic frames of the rig's drives: ``[(bus, name, can_id, dlc, rate_hz)]``."""
    return backend(rig_cfg).frame_plan(rig_cfg)
