"""CAN bus budget: what every cyclic frame of the rig costs on its bus, worst case, and a refusal above a limit.

Bit counts (standard 11-bit identifier), with worst-case bit stuffing:

* classic CAN: ``47 + 8*DLC`` bits of frame (SOF..EOF + 3 bits intermission) plus at most
  ``floor((34 + 8*DLC - 1) / 4)`` stuff bits over the 34 + 8*DLC stuffed bits: 55 / 95 / 135 bits for DLC 0/4/8.
  (29-bit identifiers: ``67 + 8*DLC`` plus ``floor((54 + 8*DLC - 1) / 4)``.)
* CAN FD (``fd = true`` on the bus): the arbitration phase (SOF, id, RRS, IDE, FDF, res, BRS = 17 bits, up to
  4 stuff bits) and the tail (CRC delimiter, ACK, ACK delimiter, EOF, intermission = 13 bits) at ``bitrate``;
  ESI, DLC, data with worst-case dynamic stuffing, stuff count (4) and CRC (17 bits up to 16 bytes, else 21) with
  its fixed stuff bits (6 or 7) at ``data_bitrate`` (default: ``bitrate``).  Data lengths round up to the FD
  sizes 0-8, 12, 16, 20, 24, 32, 48, 64.  ``bits`` is then the equivalent at the nominal bitrate.

A bus table without ``bitrate`` (or, with ``fd = true``, without ``data_bitrate``) takes it from python-can's
configuration for that bus (can.rc, ``CAN_BITRATE``, a config context: drivers.bus.python_can_config).

load = sum over frames of ``rate_hz * time_per_frame``.  Sporadic traffic (SDO, EMCY, NMT) is not counted:
it happens during set-up or once on a fault, and the limit's margin is for it and for retransmissions.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from cdpr_rt.errors import ConfigError
from drivers import backends, loadcell
from drivers.bus import python_can_config

FD_SIZES = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
DEFAULT_LIMIT = 0.7


def classic_bits(dlc: int, extended: bool = False) -> int:
    """Worst-case length in bits of a classic CAN data frame, intermission included."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN DLC must be 0..8, got {dlc}")
    if extended:
        return 67 + 8 * dlc + (54 + 8 * dlc - 1) // 4
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


def fd_length(n: int) -> int:
    for s in FD_SIZES:
        if s >= n:
            return s
    raise ValueError(f"CAN FD frames carry at most 64 bytes, got {n}")


def fd_bits(nbytes: int, bitrate: float, data_bitrate: float | None = None) -> tuple[int, int, float]:
    """CAN FD frame, standard id: ``(nominal-phase bits, data-phase bits, equivalent nominal bits)``."""
    n = fd_length(nbytes)
    data_bitrate = data_bitrate or bitrate
    arb = 17 + 4
    tail = 13
    dyn = 5 + 8 * n  # ESI + DLC + data, dynamically stuffed (continues from arbitration)
    dyn_stuff = (17 + dyn - 1) // 4 - 4
    crc = 17 if n <= 16 else 21
    fixed = 6 if crc == 17 else 7
    data = dyn + dyn_stuff + 4 + crc + fixed
    nominal = arb + tail
    return nominal, data, nominal + data * bitrate / data_bitrate


@dataclass
class BusBudget:
    bus: str
    bitrate: int
    fd: bool
    limit: float
    load: float = 0.0
    frames: list[tuple[str, int, int, float, float, float]] = field(default_factory=list)
    # frames: (name, can_id, dlc, rate_hz, bits, share of the bus)

    @property
    def ok(self) -> bool:
        return self.load <= self.limit

    def table(self) -> str:
        lines = [
            f"bus {self.bus!r}: {self.load * 100:.1f} % of {self.bitrate / 1e6:g} Mbit/s"
            f"{' FD' if self.fd else ''} (limit {self.limit * 100:.0f} %)"
        ]
        for name, cid, dlc, rate, bits, share in sorted(self.frames, key=lambda f: -f[5]):
            lines.append(
                f"  {name:<32} id 0x{cid:03X} DLC {dlc:>2} {rate:>8.1f} Hz x {bits:6.1f} bits = {share * 100:5.2f} %"
            )
        return "\n".join(lines)


def frame_plan(rig_cfg: Mapping) -> list[tuple[str, str, int, int, float]]:
    """Every cyclic frame of the rig: ``[(bus, name, can_id, dlc, rate_hz)]`` (drives, SYNC, load cells)."""
    can_cfg = rig_cfg.get("can", {})
    plan = []
    if can_cfg.get("drives") is not None:
        plan += backends.drive_frame_plan(rig_cfg)
    if can_cfg.get("loadcells") is not None:
        plan += loadcell.frame_plan(rig_cfg)
    return plan


def _bitrates(name: str, cfg: Mapping) -> tuple[object, object, str]:
    """``(bitrate, data_bitrate, where)`` of a bus: the table's, else python-can's configuration's (``where``
    says so in a message); ``data_bitrate`` only for ``fd = true``."""
    fd = isinstance(cfg, Mapping) and cfg.get("fd", False) is True
    if isinstance(cfg, Mapping) and "bitrate" in cfg and (not fd or "data_bitrate" in cfg):
        return cfg["bitrate"], cfg.get("data_bitrate") if fd else None, ""
    resolved = python_can_config(name, cfg)
    bitrate = cfg.get("bitrate", resolved.get("bitrate"))
    data_bitrate = cfg.get("data_bitrate", resolved.get("data_bitrate")) if fd else None
    if data_bitrate is not None and (not isinstance(data_bitrate, int) or data_bitrate <= 0):
        raise ConfigError(
            f"[can.buses.{name}].data_bitrate from python-can's configuration must be a positive integer (bit/s), "
            f"got {data_bitrate!r}",
            key=f"can.buses.{name}.data_bitrate",
        )
    if "bitrate" in cfg:
        where = ""
    elif bitrate is None:
        where = " (neither the table nor python-can's configuration sets it)"
    else:
        where = " (from python-can's configuration)"
    return bitrate, data_bitrate, where


def compute_budget(rig_cfg: Mapping) -> dict[str, BusBudget]:
    """Worst-case load of every ``[can.buses.NAME]`` from the rig's frame plan."""
    buses = rig_cfg.get("can", {}).get("buses")
    if not isinstance(buses, Mapping) or not buses:
        raise ConfigError("[can.buses] is missing or empty", key="can.buses")
    out: dict[str, BusBudget] = {}
    data_bitrates: dict[str, int | None] = {}
    for name, cfg in buses.items():
        bitrate, data_bitrate, where = _bitrates(name, cfg)
        if not isinstance(bitrate, int) or isinstance(bitrate, bool) or bitrate <= 0:
            raise ConfigError(
                f"[can.buses.{name}].bitrate must be a positive integer (bit/s) for the bus budget, got "
                f"{bitrate!r}{where}",
                key=f"can.buses.{name}.bitrate",
            )
        data_bitrates[name] = data_bitrate
        fd = bool(cfg.get("fd", False))
        limit = cfg.get("budget_limit", DEFAULT_LIMIT)
        if not isinstance(limit, (int, float)) or isinstance(limit, bool) or not 0 < limit <= 1:
            raise ConfigError(
                f"[can.buses.{name}].budget_limit must be a fraction in (0, 1], got {limit!r}",
                key=f"can.buses.{name}.budget_limit",
            )
        out[name] = BusBudget(name, bitrate, fd, float(limit))
    for bus, fname, cid, dlc, rate in frame_plan(rig_cfg):
        if bus not in out:
            raise ConfigError(
                f"frame {fname} is planned on bus {bus!r}, which is not a [can.buses.NAME] table", key="can.buses"
            )
        b = out[bus]
        if b.fd:
            bits = fd_bits(dlc, b.bitrate, data_bitrates[bus])[2]
        else:
            bits = float(classic_bits(dlc, cid > 0x7FF))
        share = rate * bits / b.bitrate
        b.frames.append((fname, cid, dlc, float(rate), bits, share))
        b.load += share
    return out


def frames_per_s(budgets: Mapping[str, BusBudget]) -> float:
    """CAN frames per second over every bus of ``budgets``: what a stand-in that handles each frame sees."""
    return sum(rate for b in budgets.values() for _, _, _, rate, _, _ in b.frames)


def id_conflicts(rig_cfg: Mapping) -> list[str]:
    """Frames sharing an identifier on one bus, and frames inside an ODrive node's 32-id command space."""
    problems = []
    seen: dict[tuple[str, int], str] = {}
    plan = frame_plan(rig_cfg)
    for bus, fname, cid, _, _ in plan:
        if (bus, cid) in seen and not (fname == "SYNC" and seen[(bus, cid)] == "SYNC"):
            problems.append(f"bus {bus!r}: id 0x{cid:03X} used by {seen[(bus, cid)]} and {fname}")
        seen.setdefault((bus, cid), fname)
    drives = rig_cfg.get("can", {}).get("drives", {})
    if drives.get("protocol") == "odrive":
        nodes = {(b, n) for b, n in zip(drives.get("buses", []), drives.get("nodes", []))}
        for bus, fname, cid, _, _ in plan:
            if (bus, cid >> 5) in nodes and fname.split()[0] not in (
                "Set_Input_Torque",
                "Get_Encoder_Estimates",
                "Heartbeat",
            ):
                problems.append(
                    f"bus {bus!r}: {fname} id 0x{cid:03X} is command 0x{cid & 31:02X} of ODrive node {cid >> 5}"
                )
    return problems


def check_budget(rig_cfg: Mapping, budgets: Mapping[str, BusBudget] | None = None) -> dict[str, BusBudget]:
    """:func:`compute_budget`, then raise :class:`ConfigError` if any bus exceeds its ``budget_limit`` or two
    frames collide; the message has the per-frame table of every offending bus."""
    budgets = compute_budget(rig_cfg) if budgets is None else budgets
    over = [b for b in budgets.values() if not b.ok]
    conflicts = id_conflicts(rig_cfg)
    if over or conflicts:
        parts = []
        if over:
            parts.append(
                "CAN bus load over budget (worst-case stuffing). Move frames to another bus, lower "
                "rates (e.g. [can.drives].position_divider), pack frames, or use CAN FD:"
            )
            parts += [b.table() for b in over]
        if conflicts:
            parts.append("CAN id conflicts:")
            parts += ["  " + c for c in conflicts]
        raise ConfigError("\n".join(parts), key=f"can.buses.{over[0].bus}" if over else "can.buses")
    return budgets


def report(budgets: Mapping[str, BusBudget]) -> str:
    return "\n".join(b.table() for b in budgets.values())
