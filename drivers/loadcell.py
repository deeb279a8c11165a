"""Load-cell amplifier frames -> cable tensions in newtons.

The frame layout comes from the DBC named by ``[can.loadcells].dbc`` (default ``config/can/loadcells.dbc``):
cantools reads it once, at construction, and we compile each message into a ``struct.Struct``; cantools is
never in the receive path (a test checks the struct decode against cantools' own decode of the DBC).

Every signal of the listed messages is one cell, cells numbered in message order and then by byte position.
Each signal is read as the DBC defines it: its length (8, 16 or 32 bits), signedness, byte order (one per
message), factor and offset; :func:`compile_layout` refuses at load, naming the message and the signal, what the
struct decoder cannot honour (multiplexing, floats, value tables, fields off byte boundaries, mixed byte orders).
The signal's value, in the DBC's unit, is ``scale * raw + dbc_offset``; the rig's calibration maps it to
newtons: tension of cell i ``gain[i] * value + offset[i]`` (N).  The DBC's unit is not interpreted: a DBC in
counts (the shipped one) needs gain in N per count, a DBC in N gain 1 and offset 0; ``LoadCells.units`` lists
the DBC's units.  The receive path folds both into one multiply-add per cell on the raw integer.

Rig keys, ``[can.loadcells]``: ``bus``; ``dbc``; ``message`` (a name or a list of names, e.g.
``["LoadCells", "LoadCells2"]`` for 8 cables); ``offset`` and ``gain`` (one per cell); ``rate_hz`` (optional,
for the bus budget; default from the DBC's GenMsgCycleTime, else 1000).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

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


class MessageLayout(NamedTuple):
    """One DBC message compiled for the receive path: ``struct`` unpacks every signal's raw integer, in
    ``signals`` order; the signal's value in its DBC unit is ``raw * scale[j] + offset[j]``."""

    name: str
    can_id: int
    dlc: int
    struct: struct.Struct
    signals: list[str]
    cycle_time: float | None
    scale: list[float]
    offset: list[float]
    raw_range: list[tuple[int, int]]
    units: list[str]


_CODES = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h", (32, False): "I", (32, True): "i"}


def _refuse(path, msg_name: str, sig_name: str, why: str) -> ConfigError:
    return ConfigError(f"{path}: message {msg_name}, signal {sig_name}: {why}", key="can.loadcells.dbc")


def compile_layout(dbc_path, messages) -> list[MessageLayout]:
    """Each listed DBC message compiled into a :class:`MessageLayout`.

    Honoured from the DBC: each signal's start bit, length, signedness, byte order (``@1`` little-endian,
    ``@0`` big-endian), factor and offset.  Refused with a :class:`ConfigError` naming the message and the
    signal: a multiplexer or multiplexed signal, a float signal, a signal with a value table (choices), a length
    other than 8/16/32 bits, a field not on byte boundaries, little- and big-endian signals in one message,
    overlapping signals, and a factor that is zero or not finite.  A message with an extended id is refused too.
    """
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
        order, pos, fields = None, 0, []
        for s in m.signals:
            if s.is_multiplexer or s.multiplexer_ids:
                why = "is the multiplexer switch" if s.is_multiplexer else f"is multiplexed (ids {s.multiplexer_ids})"
                raise _refuse(path, name, s.name, f"{why}; the load-cell decoder reads every signal of every frame")
            if s.is_float:
                raise _refuse(path, name, s.name, "is an IEEE float; the load-cell decoder reads integer signals")
            if s.choices:
                raise _refuse(path, name, s.name, "has a value table (choices); a load-cell signal is a number")
            if s.length not in (8, 16, 32):
                raise _refuse(path, name, s.name, f"is {s.length} bits; the decoder reads 8, 16 or 32-bit fields")
            big = s.byte_order == "big_endian"
            if s.start % 8 != (7 if big else 0):
                raise _refuse(
                    path,
                    name,
                    s.name,
                    f"starts at bit {s.start}, not on a byte boundary (a {s.byte_order} field starts at bit "
                    f"{'8k+7' if big else '8k'})",
                )
            if order is not None and s.byte_order != order[1]:
                raise _refuse(
                    path, name, s.name, f"is {s.byte_order} where {order[0]} is {order[1]}: one byte order per message"
                )
            order = order or (s.name, s.byte_order)
            scale, offset = float(s.scale), float(s.offset)
            if scale == 0 or not math.isfinite(scale) or not math.isfinite(offset):
                why = f"factor {s.scale}, offset {s.offset}: need a finite non-zero factor, a finite offset"
                raise _refuse(path, name, s.name, why)
            fields.append((s.start // 8, s))
        fmt = ">" if order and order[1] == "big_endian" else "<"
        names, scales, offsets, ranges, units = [], [], [], [], []
        for byte, s in sorted(fields, key=lambda f: f[0]):
            if byte < pos:
                raise _refuse(path, name, s.name, "overlaps the previous signal")
            fmt += "x" * (byte - pos) + _CODES[s.length, s.is_signed]
            pos = byte + s.length // 8
            names.append(s.name)
            scales.append(float(s.scale))
            offsets.append(float(s.offset))
            bits = s.length
            ranges.append((-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if s.is_signed else (0, (1 << bits) - 1))
            units.append(s.unit or "")
        if pos > m.length:
            raise _refuse(path, name, names[-1], f"ends at byte {pos}, past the message's {m.length} bytes")
        fmt += "x" * (m.length - pos)
        out.append(
            MessageLayout(
                name, m.frame_id, m.length, struct.Struct(fmt), names, m.cycle_time, scales, offsets, ranges, units
            )
        )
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
    for name, cid, dlc, _, _, cycle, *_ in compile_layout(opt["dbc"], opt["messages"]):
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
        n = sum(len(lay.signals) for lay in self.layout)
        self.n = n
        self.signal_names = [s for lay in self.layout for s in lay.signals]
        self.units = [u for lay in self.layout for u in lay.units]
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
            raise ConfigError(
                "[can.loadcells].gain entries must be non-zero (N per unit of the DBC signal)", key="can.loadcells.gain"
            )
        self.offset = [float(x) for x in offset]
        self.gain = [float(x) for x in gain]
        self.tension = np.zeros(n)
        self.raw = np.zeros(n, dtype=np.int64)
        self.last_rx = np.full(n, -np.inf)
        self.counters = {"rx": 0, "unknown_id": 0, "bad_dlc": 0, "saturated": 0}
        self._table = {}
        first = 0
        self.range_max = math.inf
        for lay in self.layout:
            k = len(lay.signals)
            cells = list(range(first, first + k))
            # tension = gain * (scale * raw + dbc_offset) + offset, folded into one multiply-add per cell
            gains = [self.gain[i] * sc for i, sc in zip(cells, lay.scale)]
            offsets = [self.gain[i] * off + self.offset[i] for i, off in zip(cells, lay.offset)]
            extremes = []  # per cell: the counts that mean over-range (both ends if signed, the top if unsigned)
            for (lo_raw, hi_raw), g, o in zip(lay.raw_range, gains, offsets):
                extremes.append(frozenset((lo_raw, hi_raw) if lo_raw < 0 else (hi_raw,)))
                self.range_max = min(self.range_max, max(g * (lo_raw + 1), g * (hi_raw - 1)) + o)
            self._table[lay.can_id] = (lay.dlc, lay.struct.unpack_from, tuple(zip(cells, gains, offsets, extremes)))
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
        dlc, unpack, cells = entry
        if len(data) != dlc:
            self.counters["bad_dlc"] += 1
            return True
        self.counters["rx"] += 1
        tension, raw_arr, last = self.tension, self.raw, self.last_rx
        for raw, (i, gain, offset, extremes) in zip(unpack(data), cells):
            if raw in extremes:
                self.counters["saturated"] += 1
                continue
            raw_arr[i] = raw
            tension[i] = gain * raw + offset
            last[i] = t
        return True
