"""The systemd drop-in that orders the service after, and binds it to, the CAN devices a rig names.

config/systemd/cdpr-rt.service is one static unit for every rig; which network devices it needs (can0, can1, ...)
depends on the rig file. `cdpr-rt service --print-unit-dropin --rig FILE` prints a drop-in for
``/etc/systemd/system/cdpr-rt.service.d/can.conf`` with, for every socketcan channel of the rig,
``BindsTo=`` and ``After=`` its device unit ``sys-subsystem-net-devices-CHANNEL.device`` (udev tags every
network device for systemd): the service starts once the interfaces exist and is stopped when one disappears
(adapter unplugged, driver unloaded). docs/service.md shows the install.

The interface of a bus is python-can's resolved one (drivers.bus.python_can_config), so a bus that leaves
``interface`` / ``channel`` to can.rc or a config context counts as well. Buses on other interfaces (sim_bus,
virtual, a USB adapter's own driver) have no network device and are left out.
"""

from __future__ import annotations

from collections.abc import Mapping

from cdpr_rt.errors import ConfigError
from drivers.bus import python_can_config

_PLAIN = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789:_.")


def systemd_escape(name: str) -> str:
    """``systemd-escape NAME`` (a unit-name part, not a path): ``/`` becomes ``-``, every byte outside
    ``[A-Za-z0-9:_.]`` and a leading ``.`` become ``\\xNN``."""
    out = []
    for i, b in enumerate(name.encode()):
        c = chr(b)
        if c == "/":
            out.append("-")
        elif c in _PLAIN and not (i == 0 and c == "."):
            out.append(c)
        else:
            out.append(f"\\x{b:02x}")
    return "".join(out)


def device_unit(channel: str) -> str:
    """The systemd device unit of network interface ``channel`` (``can0`` -> sys-subsystem-net-devices-can0.device)."""
    return f"sys-subsystem-net-devices-{systemd_escape(channel)}.device"


def socketcan_channels(raw: Mapping) -> list[str]:
    """The network interfaces of the rig's socketcan buses, in table order, each once (ConfigError for a bus
    python-can cannot resolve, or a socketcan bus without a channel name)."""
    buses = (raw.get("can") or {}).get("buses") or {}
    out: list[str] = []
    for name, cfg in buses.items():
        resolved = python_can_config(name, cfg)
        if resolved.get("interface") != "socketcan":
            continue
        channel = resolved.get("channel")
        if not isinstance(channel, str) or not channel:
            raise ConfigError(
                f"[can.buses.{name}]: a socketcan bus needs a channel (the network interface, e.g. 'can0'), "
                f"got {channel!r}",
                key=f"can.buses.{name}.channel",
            )
        if channel not in out:
            out.append(channel)
    return out


def unit_dropin(raw: Mapping, source: str) -> str:
    """The drop-in text for the rig ``raw`` (read from ``source``): ``[Unit]`` with BindsTo= and After= the
    device unit of each socketcan channel; a comment only when the rig has none."""
    channels = socketcan_channels(raw)
    head = (
        f"# /etc/systemd/system/cdpr-rt.service.d/can.conf: the CAN devices of {source}\n"
        f"# (cdpr-rt service --print-unit-dropin --rig {source}; docs/service.md)\n"
    )
    if not channels:
        return head + "# this rig has no socketcan bus: no device to wait for\n"
    units = " ".join(device_unit(c) for c in channels)
    return head + f"[Unit]\nBindsTo={units}\nAfter={units}\n"
