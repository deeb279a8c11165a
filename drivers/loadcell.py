"""Load-cell amplifier frames -> cable tensions in newtons.

The frame layout comes from the DBC named by ``[can.loadcells].dbc`` (default ``config/can/loadcells.dbc``):
cantools reads it once, at construction, and we compile each message into a ``struct.Struct``; cantools is
never in the receive path (a test checks the struct decode against cantools' own decode of the DBC).

Every signal of the listed messages is one cell's raw count, cells numbered in message order and then by start
bit.  Signals must be byte-aligned little-endian 8/16/32-bit integers (the usual amplifier layout: four int16 in
one 8-byte frame).  Tension of cell i: ``gain[i] * raw + offset[i]`` (N).

Rig keys, ``[can.loadcells]``: ``bus``; ``dbc``; ``message`` (a name or a list of names, e.g.
``["LoadCells", "LoadCells2"]`` for 8 cables); ``offset`` and ``gain`` (one per cell); ``rate_hz`` (optional,
for the bus budget; default from the DBC's GenMsgCycleTime, else 1000).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from pathlib import Path

import can
import cantools
import numpy as np

from cdpr_rt.errors import ConfigError

REPO_ROOT = Path(__file__).resolve().parents[1]


def resolve_path(p: str) -> Path:
    path = Path(p)
    if not path.is_absolute() and not path.exists() and (REPO_ROOT / path).exists():
        path = REPO_ROOT / path
    return path


def compile_layout(dbc_path, messages) -> list[tuple[str, int, int, struct.Struct, list[str], float | None]]:
    """``[(message name, can_id, dlc, Struct, [signal names], cycle_time_ms)]`` compiled from the DBC."""
    path = resolve_path(str(dbc_path))
    try:
        db = cantools.database.load_file(str(path))
    except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
        raise ConfigError(f"[can.loadcells].dbc: cannot load {path}: {exc}", key="can.loadcells.dbc") from exc
    out = []
    for name in messages:
        try:
            m = db.get_message_by_name(name)
        except KeyError:
            raise ConfigError(
                f"[can.loadcells].message: {name!r} is not in {path} (it has {[x.name for x in db.messages]})",
                key="can.loadcells.message",
            ) from None
        if m.is_extended_frame:
            raise ConfigError(
                f"{path}: {name} uses an extended id; only 11-bit ids are supported", key="can.loadcells.message"
            )
        fmt, pos, names = "<", 0, []
        for s in sorted(m.signals, key=lambda s: s.start):
            if s.start % 8 or s.length not in (8, 16, 32) or s.byte_order != "little_endian" or s.is_float:
                raise ConfigError(
                    f"{path}: {name}.{s.name} must be a byte-aligned little-endian "
                    f"8/16/32-bit integer (start {s.start}, length {s.length})",
                    key="can.loadcells.message",
                )
            if s.start // 8 < pos:
                raise ConfigError(f"{path}: {name}.{s.name} overlaps the previous signal", key="can.loadcells.message")
            fmt += "x" * (s.start // 8 - pos)
            fmt += ("b" if s.is_signed else "B", "h" if s.is_signed else "H", None, "i" if s.is_signed else "I")[
                s.length // 8 - 1
            ]
            pos = s.start // 8 + s.length // 8
            names.append(s.name)
        fmt += "x" * (m.length - pos)
        out.append((name, m.frame_id, m.length, struct.Struct(fmt), names, m.cycle_time))
    return out


def loadcell_options(rig_cfg: Mapping) -> dict:
    lc = rig_cfg.get("can", {}).get("loadcells")
    if not isinstance(lc, Mapping):
        raise ConfigError("[can.loadcells] is missing", key="can.loadcells")
    if not isinstance(lc.get("bus"), str):
        raise ConfigError("[can.loadcells].bus must name a [can.buses.NAME] table", key="can.loadcells.bus")
    known = rig_cfg.get("can", {}).get("buses", {})
    if known and lc["bus"] not in known:
        raise ConfigError(
            f"[can.loadcells].bus names {lc['bus']!r}, which is not a [can.buses.NAME] table", key="can.loadcells.bus"
        )
    msgs = lc.get("message", "LoadCells")
    msgs = [msgs] if isinstance(msgs, str) else list(msgs)
    if not msgs or not all(isinstance(m, str) for m in msgs):
        raise ConfigError(
            f"[can.loadcells].message must be a message name or a list of names, got {msgs!r}",
            key="can.loadcells.message",
        )
    trigger = lc.get("trigger", "timer")
    if trigger not in ("timer", "sync"):
        raise ConfigError(
            f"[can.loadcells].trigger must be 'timer' (the amplifier's own clock) or 'sync' "
            f"(sample and send on the controller's SYNC), got {trigger!r}",
            key="can.loadcells.trigger",
        )
    lead = lc.get("sync_lead", "auto")
    if not (
        lead == "auto"
        or (isinstance(lead, (int, float)) and not isinstance(lead, bool) and math.isfinite(lead) and 0.0 <= lead < 1.0)
    ):
        raise ConfigError(
            f'[can.loadcells].sync_lead must be "auto" (send the SYNC so that its answer '
            f"arrives when the cycle needs it, from the measured round trip) or seconds "
            f"before the cycle in [0, 1), got {lead!r}",
            key="can.loadcells.sync_lead",
        )
    return {
        "bus": lc["bus"],
        "dbc": lc.get("dbc", "config/can/loadcells.dbc"),
        "messages": msgs,
        "offset": lc.get("offset"),
        "gain": lc.get("gain"),
        "rate_hz": lc.get("rate_hz"),
        "trigger": trigger,
        "sync_lead": lead,
    }


def frame_plan(rig_cfg: Mapping) -> list[tuple[str, str, int, int, float]]:
    """Load-cell frames for the bus budget: ``[(bus, name, can_id, dlc, rate_hz)]``."""
    opt = loadcell_options(rig_cfg)
    plan = []
    for name, cid, dlc, _, _, cycle in compile_layout(opt["dbc"], opt["messages"]):
        rate = opt["rate_hz"] or (1000.0 / cycle if cycle else 1000.0)
        plan.append((opt["bus"], name, cid, dlc, float(rate)))
    if opt["trigger"] == "sync":
        # the controller sends a SYNC on the load-cell bus every cycle; the amplifier answers it
        period = rig_cfg.get("control", {}).get("period", 0.001)
        plan.append((opt["bus"], "SYNC (load cells)", 0x080, 0, 1.0 / float(period)))
    return plan


class LoadCells:
    """Receive side: ``tension`` (N, per cell), ``raw``, ``last_rx`` (t of the cell's last valid reading, -inf
    before), ``counters`` (``rx``, ``unknown_id``, ``bad_dlc``, ``saturated``: a count at the end of its range).

    A saturated count (either end of the signal's integer range) is not a measurement: the cell keeps its last
    valid tension and ``last_rx``, so the load-cell timeout acts on a cell that stays saturated.
    ``range_max`` (N) is the highest tension every cell can measure (one count below saturation): a tension
    ceiling above it could never trip."""

    def __init__(self, rig_cfg: Mapping):
        opt = loadcell_options(rig_cfg)
        self.bus = opt["bus"]
        self.layout = compile_layout(opt["dbc"], opt["messages"])
        n = sum(len(names) for *_, names, _ in self.layout)
        self.n = n
        self.signal_names = [s for *_, names, _ in self.layout for s in names]
        offset, gain = opt["offset"], opt["gain"]
        for key, v in (("offset", offset), ("gain", gain)):
            if not isinstance(v, (list, tuple)) or len(v) != n:
                raise ConfigError(
                    f"[can.loadcells].{key} must be a list of {n} numbers "
                    f"(one per cell {self.signal_names}), got {v!r}",
                    key=f"can.loadcells.{key}",
                )
            if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
                raise ConfigError(
                    f"[can.loadcells].{key} entries must be finite numbers, got {v!r}", key=f"can.loadcells.{key}"
                )
        if any(g == 0 for g in gain):
            raise ConfigError("[can.loadcells].gain entries must be non-zero (N per count)", key="can.loadcells.gain")
        self.offset = [float(x) for x in offset]
        self.gain = [float(x) for x in gain]
        self.tension = np.zeros(n)
        self.raw = np.zeros(n, dtype=np.int64)
        self.last_rx = np.full(n, -np.inf)
        self.counters = {"rx": 0, "unknown_id": 0, "bad_dlc": 0, "saturated": 0}
        self._table = {}
        first = 0
        self.range_max = math.inf
        for _name, cid, dlc, st, names, _ in self.layout:
            k = len(names)
            sizes = {"b": 8, "B": 8, "h": 16, "H": 16, "i": 32, "I": 32}
            codes = [c for c in st.format if c in sizes]
            extremes = set()
            for j, c in enumerate(codes):
                bits = sizes[c]
                lo_raw, hi_raw = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if c.islower() else (0, (1 << bits) - 1)
                extremes |= {lo_raw, hi_raw} if c.islower() else {hi_raw}
                i = first + j
                top = max(self.gain[i] * (lo_raw + 1), self.gain[i] * (hi_raw - 1)) + self.offset[i]
                self.range_max = min(self.range_max, top)
            cells = list(range(first, first + k))
            self._table[cid] = (
                dlc,
                st.unpack_from,
                cells,
                [self.gain[i] for i in cells],
                [self.offset[i] for i in cells],
                frozenset(extremes),
            )
            first += k

    def rx_ids(self) -> dict[str, list[int]]:
        return {self.bus: sorted(self._table)}

    def handle(self, bus_name: str, msg: can.Message, t: float) -> bool:
        entry = self._table.get(msg.arbitration_id) if bus_name == self.bus else None
        if entry is None or msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            self.counters["unknown_id"] += 1
            return False
        return self._take(entry, msg.data, t)

    def raw_handlers(self) -> dict[str, dict[int, callable]]:
        """``{bus: {id: fn(data, timestamp, t)}}`` for :class:`drivers.bus.FrameRouter`: :meth:`handle` for a
        plain frame (classic, standard id, data) that the bus delivers without a Message."""
        take = self._take
        return {
            self.bus: {cid: (lambda data, ts, t, _e=entry: take(_e, data, t)) for cid, entry in self._table.items()}
        }

    def _take(self, entry, data, t: float) -> bool:
        dlc, unpack, cells, gains, offsets, extremes = entry
        if len(data) != dlc:
            self.counters["bad_dlc"] += 1
            return True
        self.counters["rx"] += 1
        tension, raw_arr, last = self.tension, self.raw, self.last_rx
        for j, raw in enumerate(unpack(data)):
            i = cells[j]
            if raw in extremes:
                self.counters["saturated"] += 1
                continue
            raw_arr[i] = raw
            tension[i] = gains[j] * raw + offsets[j]
            last[i] = t
        return True
