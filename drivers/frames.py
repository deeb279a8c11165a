"""Frames a driver sends, classic or CAN FD as the bus they go on: ``[can.buses.NAME] fd = true`` makes every frame
the controller sends on that bus an FD frame with bit rate switching (``is_fd``, ``bitrate_switch``); the layout
of each frame (identifier, data bytes) is the same on both (docs/protocols.md)."""

from __future__ import annotations

from collections.abc import Mapping

import can


def fd_buses(rig_cfg: Mapping) -> frozenset[str]:
    """Names of the rig's ``[can.buses.NAME]`` tables with ``fd = true``."""
    buses = rig_cfg.get("can", {}).get("buses", {})
    return frozenset(name for name, cfg in buses.items() if cfg.get("fd") is True)


def frame(arbitration_id: int, data: bytes | bytearray = b"", fd: bool = False) -> can.Message:
    """A standard-id data frame; with ``fd`` a CAN FD frame with bit rate switching."""
    if fd:
        return can.Message(
            arbitration_id=arbitration_id, is_extended_id=False, data=data, is_fd=True, bitrate_switch=True
        )
    return can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=data)
