"""CiA 402 drives in cyclic synchronous torque mode (mode 10), controller side.

Frames per axis (node N, pre-defined connection set; full table in docs/protocols.md):

=========  ==========  ===  ==========================================================  ======================
frame      COB-ID      DLC  layout (little endian)                                      rate
=========  ==========  ===  ==========================================================  ======================
RPDO1      0x200+N     4    controlword 0x6040 u16, target torque 0x6071 i16 (0.1 %)    every cycle, before SYNC
SYNC       0x080       0    -                                                           every cycle, per bus
TPDO1      0x180+N     6    statusword 0x6041 u16, velocity actual 0x606C i32           every SYNC (type 1)
TPDO2      0x280+N     6    position actual 0x6064 i32, torque actual 0x6077 i16        each position_divider-th SYNC
EMCY       0x080+N     8    error code u16, error register u8, 5 bytes vendor           on event
heartbeat  0x700+N     1    NMT state u8                                                ``heartbeat_ms``
ctrl hb    0x700+C     1    NMT state u8 = 0x05, C = [can] controller_node              [can] heartbeat_period
=========  ==========  ===  ==========================================================  ======================

Units: target/actual torque in 0.1 % of the motor rated torque 0x6076 (mN m, written from
``[actuator].rated_torque``); velocity actual in ``1/vel_counts_per_rev_s`` motor revolutions per second
(``[can.drives].vel_counts_per_rev_s``, default 1000, i.e. 0.001 rev/s; set it to the drive's velocity
factor, e.g. the encoder counts per revolution when the drive reports inc/s); position actual in
``1/pos_counts_per_rev`` motor revolutions (default 65536).

Set-up (blocking, before the loop) uses the ``canopen`` package's SDO client and NMT; the 402 state tables
(statusword masks, transitions) are canopen's ``State402``.  The cyclic path is our own precompiled frames, sent
by the control cycle itself: canopen's SYNC producer is a thread of its own, whose timing jitters with the
interpreter's scheduling.

Drive-side protection (docs/protocols.md, "Drive-side protection"): set-up makes every drive consume the
controller's heartbeat (0x1016) and stop on its loss (0x6007 = 2 disable voltage: straight to SWITCH ON DISABLED,
where the holding brake engages while the drive's brake control holds the torque for the brake's closing
time), with the RPDO deadline 0x1400:5 where the drive has it; each value is read back.
``[safety] drive_watchdog = "required"`` refuses a drive that cannot be given it.
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Mapping, Sequence

import can
import canopen
import numpy as np
from canopen.profiles.p402 import State402
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from cdpr_rt.errors import ConfigError, RigError
from drivers.bus import SYNC_ID
from drivers.drive import DriveGroup, axis_configs, control_rate, watchdog_options
from drivers.frames import frame
from drivers.monitor import DeviceMonitor

MODE_CST = 10

# object dictionary entries we map or write
OD_CONTROLWORD = 0x6040
OD_STATUSWORD = 0x6041
OD_MODES = 0x6060
OD_MODES_DISPLAY = 0x6061
OD_POSITION_ACTUAL = 0x6064
OD_VELOCITY_ACTUAL = 0x606C
OD_TARGET_TORQUE = 0x6071
OD_MAX_TORQUE = 0x6072
OD_RATED_TORQUE = 0x6076
OD_TORQUE_ACTUAL = 0x6077
OD_HEARTBEAT_TIME = 0x1017
OD_DEVICE_TYPE = 0x1000
OD_CYCLE_PERIOD = 0x1006
OD_CONSUMER_HEARTBEAT = 0x1016
OD_ERROR_BEHAVIOUR = 0x1029
OD_ABORT_CONNECTION = 0x6007
OD_QUICK_STOP_OPTION = 0x605A
OD_INTERPOLATION_PERIOD = 0x60C2

DEVICE_PROFILE_402 = 0x0192  # 0x1000 low 16 bits of a CiA 402 drive
NMT_OPERATIONAL = 0x05
#: the reaction every drive gets to the loss of the controller's heartbeat or of its RPDO (docs/protocols.md):
#: 0x6007 = 2 (disable voltage: SWITCH ON DISABLED at once, holding brake on; the torque of the moment is kept for
#: the brake's closing time, never ramped to zero first), 0x605A = 2 (the controller's own quick stop: ramp, then
#: SWITCH ON DISABLED), 0x1029:1 = 0 (communication error: to NMT pre-operational, no PDOs until set up again)
ABORT_OPTION = 2
QUICK_STOP_OPTION = 2
ERROR_BEHAVIOUR = 0
# SDO abort codes meaning "this drive does not have that object"
SDO_NO_OBJECT = 0x06020000
SDO_NO_SUBINDEX = 0x06090011
# PDO COB-ID bits (CiA 301): 31 not valid, 30 no RTR, 29 29-bit id
COB_INVALID = 0x80000000
COB_NO_RTR = 0x40000000
COB_EXTENDED = 0x20000000

RPDO1 = struct.Struct("<Hh")  # controlword, target torque (0.1 % rated)
TPDO1 = struct.Struct("<Hi")  # statusword, velocity actual
TPDO2 = struct.Struct("<ih")  # position actual, torque actual (0.1 % rated)
EMCY = struct.Struct("<HB5s")  # error code, error register, vendor bytes
_unpack_tpdo1 = TPDO1.unpack_from

# PDO mapping entries: (index << 16) | (subindex << 8) | bit length
RPDO1_MAP = (0x60400010, 0x60710010)
TPDO1_MAP = (0x60410010, 0x606C0020)
TPDO2_MAP = (0x60640020, 0x60770010)

NMT_STATES = {0x00: "BOOTUP", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}

_SW_STATES = list(State402.SW_MASK.items())


def state_name(statusword: int) -> str:
    """CiA 402 state of a statusword (canopen's masks)."""
    for name, (mask, value) in _SW_STATES:
        if statusword & mask == value:
            return name
    return "UNKNOWN"


def _opt_int(cfg: Mapping, key: str, default: int, lo: int, hi: int) -> int:
    v = cfg.get(key, default)
    if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
        raise ConfigError(f"[can.drives].{key} must be an integer in {lo}..{hi}, got {v!r}", key=f"can.drives.{key}")
    return v


def _opt_pos(cfg: Mapping, key: str, default: float) -> float:
    v = cfg.get(key, default)
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not (v > 0 and math.isfinite(v)):
        raise ConfigError(f"[can.drives].{key} must be a positive number, got {v!r}", key=f"can.drives.{key}")
    return float(v)


def cia402_options(drives_cfg: Mapping) -> dict:
    return {
        "position_divider": _opt_int(drives_cfg, "position_divider", 10, 0, 240),
        "heartbeat_ms": _opt_int(drives_cfg, "heartbeat_ms", 100, 0, 65535),
        "vel_counts_per_rev_s": _opt_pos(drives_cfg, "vel_counts_per_rev_s", 1000.0),
        "pos_counts_per_rev": _opt_pos(drives_cfg, "pos_counts_per_rev", 65536.0),
    }


def _check_nodes(axes) -> None:
    for a in axes:
        if not 1 <= a.node <= 127:
            raise ConfigError(f"[can.drives].nodes: CANopen node ids are 1..127, got {a.node}", key="can.drives.nodes")


def frame_plan(rig_cfg: Mapping) -> list[tuple[str, str, int, int, float]]:
    """Cyclic frames of a CiA 402 rig for the bus budget: ``[(bus, name, can_id, dlc, rate_hz)]``.

    SDO and EMCY traffic is sporadic and left out."""
    axes = axis_configs(rig_cfg)
    _check_nodes(axes)
    f = control_rate(rig_cfg)
    opt = cia402_options(rig_cfg["can"]["drives"])
    wd = watchdog_options(rig_cfg)
    hb_rate = f / max(1, round(wd["heartbeat_period"] * f))  # as DriveGroup.send_heartbeat sends it
    plan = []
    for bus in sorted({a.bus for a in axes}):
        plan.append((bus, "SYNC", SYNC_ID, 0, f))
        plan.append((bus, "controller heartbeat", 0x700 + wd["controller_node"], 1, hb_rate))
    for a in axes:
        n = a.node
        plan.append((a.bus, f"RPDO1 axis{a.index}", 0x200 + n, RPDO1.size, f))
        plan.append((a.bus, f"TPDO1 axis{a.index}", 0x180 + n, TPDO1.size, f))
        if opt["position_divider"]:
            plan.append((a.bus, f"TPDO2 axis{a.index}", 0x280 + n, TPDO2.size, f / opt["position_divider"]))
        if opt["heartbeat_ms"]:
            plan.append((a.bus, f"heartbeat axis{a.index}", 0x700 + n, 1, 1000.0 / opt["heartbeat_ms"]))
    return plan


class _FdNetwork(canopen.Network):
    """The set-up's CANopen network on a bus with fd = true: its frames (NMT, SDO) are CAN FD with bit rate
    switching, as every other frame the controller sends there (remote frames stay classic: FD has none)."""

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        if remote:
            return super().send_message(can_id, data, remote)
        if not self.bus:
            raise RuntimeError("Not connected to CAN bus")
        msg = can.Message(
            is_extended_id=can_id > 0x7FF, arbitration_id=can_id, data=data, is_fd=True, bitrate_switch=True
        )
        with self.send_lock:
            self.bus.send(msg)
        self.check()


class _SetupListener(can.Listener):
    """During the blocking set-up: feed canopen (SDO responses) and our own decoders from one notifier."""

    def __init__(self, drives: Cia402Drives, bus_name: str, network: canopen.Network):
        self.drives, self.bus_name, self.network = drives, bus_name, network

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            return
        self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)
        self.drives._handle_setup(self.bus_name, msg, time.monotonic())


class Cia402Drives(DeviceMonitor, DriveGroup):
    """CiA 402 cyclic synchronous torque over RPDO1/TPDO1/TPDO2 + SYNC (see module docstring)."""

    protocol = "cia402"

    def __init__(self, rig_cfg: Mapping):
        super().__init__(rig_cfg)
        _check_nodes(self.axes)
        self.opt = cia402_options(self.drives_cfg)
        vel_scale = 2 * math.pi / self.opt["vel_counts_per_rev_s"]
        pos_scale = 2 * math.pi / self.opt["pos_counts_per_rev"]
        self.nmt_state = ["UNKNOWN"] * self.n
        self.last_emcy: list[tuple[int, int, bytes, float] | None] = [None] * self.n
        self._init_monitor()
        self._cw = [0] * self.n
        self._tx = []  # per axis: (bus_name, Message, k = raw units per pulley N m)
        self._k_vel = []  # pulley rad/s per velocity count
        self._k_pos = []
        self._k_tq = []  # pulley N m per 0.1 % unit
        for a in self.axes:
            k = a.sign * 1000.0 / (a.gear_ratio * a.rated_torque)
            msg = frame(0x200 + a.node, bytearray(RPDO1.size), a.bus in self.fd_buses)
            self._tx.append((a.bus, msg, k))
            self._k_vel.append(a.sign * vel_scale / a.gear_ratio)
            self._k_pos.append(a.sign * pos_scale / a.gear_ratio)
            self._k_tq.append(1.0 / k)
            r = self._rx[a.bus]
            r[0x180 + a.node] = (self._on_tpdo1, a.index)
            r[0x280 + a.node] = (self._on_tpdo2, a.index)
            r[0x080 + a.node] = (self._on_emcy, a.index)
            r[0x700 + a.node] = (self._on_heartbeat, a.index)
        # clamp raw to the int16 range as well as to max_torque
        for a in self.axes:
            raw_max = abs(a.max_torque * self._tx[a.index][2])
            if raw_max > 32767:
                self._limit[a.index] = 32767 / abs(self._tx[a.index][2])
        self._sync = {b: frame(SYNC_ID, b"", b in self.fd_buses) for b in self.bus_names}
        # per bus: its RPDOs, then its SYNC (the drives apply the RPDOs on it); grouped so that a bus with
        # send_batch (sim_bus) takes them in one call (DriveGroup.send)
        self._frames = []
        for bus in self.bus_names:
            self._frames += [(b, m) for b, m, _ in self._tx if b == bus]
            self._frames.append((bus, self._sync[bus]))
        self._pack = RPDO1.pack_into
        self._networks: dict[str, canopen.Network] = {}
        # the controller's heartbeat, one frame per drive bus (DriveGroup.send_heartbeat)
        ctrl = self.watchdog["controller_node"]
        for a in self.axes:
            if a.node == ctrl:
                raise ConfigError(
                    f"[can] controller_node = {ctrl} is also the node of the drive of cable "
                    f"{a.index + 1} ([can.drives].nodes)",
                    key="can.controller_node",
                )
        self._hb_frames = [
            (b, frame(0x700 + ctrl, bytes([NMT_OPERATIONAL]), b in self.fd_buses)) for b in self.bus_names
        ]
        # per axis after set-up: {(index, sub): value read back} of the protection objects the drive has
        self.protection: list[dict[tuple[int, int], int]] = [{} for _ in range(self.n)]

    # ---- receive -------------------------------------------------------------------------------------------
    def _on_tpdo1(self, i: int, data, t: float) -> None:
        if len(data) != 6:
            self.counters["bad_dlc"] += 1
            return
        sw, vel = _unpack_tpdo1(data)
        w = vel * self._k_vel[i]
        lim = self.max_omega
        if not -lim <= w <= lim:
            # beyond what the winch can turn: not a reading (the drive timeout acts if it persists)
            self.counters["implausible"] += 1
            return
        self.status[i] = sw
        self.omega[i] = w
        en = (sw & 0x6F) == 0x27
        self.enabled[i] = en
        self.fault[i] = sw & 0x08 != 0
        self.last_rx[i] = t
        self._stale[i] = False
        if self.nmt_state[i] == "START SENT":
            self.nmt_state[i] = "OPERATIONAL"  # (PDOs flow only in OPERATIONAL)
        if not en and self.armed:
            self._device_event(
                i, "drive_state", sw, t, f"left OPERATION ENABLED: {state_name(sw)} (statusword 0x{sw:04X})"
            )

    def _on_tpdo2(self, i: int, data, t: float) -> None:
        if len(data) != 6:
            self.counters["bad_dlc"] += 1
            return
        pos, tq = TPDO2.unpack_from(data)
        self.position[i] = pos * self._k_pos[i]
        self.torque_actual[i] = tq * self._k_tq[i]

    def _on_emcy(self, i: int, data, t: float) -> None:
        if len(data) != 8:
            self.counters["bad_dlc"] += 1
            return
        code, reg, vendor = EMCY.unpack_from(data)
        self.counters["emcy"] += 1
        self.error[i] = code
        self.last_emcy[i] = (code, reg, bytes(vendor), t)
        text = f"EMCY error code 0x{code:04X}, error register 0x{reg:02X}"
        if self.armed and code != 0:  # (code 0: "error reset or no error")
            self._device_event(i, "emcy", code, t, text)
        else:
            self._notice(i, t, text)

    def _on_heartbeat(self, i: int, data, t: float) -> None:
        if len(data) != 1:
            self.counters["bad_dlc"] += 1
            return
        raw = data[0] & 0x7F
        name = NMT_STATES.get(raw, f"0x{data[0]:02X}")
        prev, self.nmt_state[i] = self.nmt_state[i], name
        if raw != 0x05 and self.armed:
            self._device_event(i, "nmt_state", raw, t, f"heartbeat says NMT {name}")
        elif name != prev:
            self._notice(i, t, f"heartbeat: NMT {prev} -> {name}")

    # ---- transmit (hot path) -------------------------------------------------------------------------------
    def command_frames(self, tau_m: Sequence[float]) -> list[tuple[str, can.Message]]:
        vals = tau_m.tolist() if hasattr(tau_m, "tolist") else list(tau_m)
        pack, cw, clamp = self._pack, self._cw, self._clamp
        # per axis in plain floats (the enabled flags as one list); tau_sent written once, not per axis
        sent = []
        for i, (en, (_, msg, k)) in enumerate(zip(self.enabled.tolist(), self._tx)):
            raw = round(clamp(vals[i], i) * k) if en else 0
            pack(msg.data, 0, cw[i], raw)
            sent.append(raw / k)
        self.tau_sent[:] = sent
        return self._frames

    # ---- arming --------------------------------------------------------------------------------------------
    POWERED_STATES = frozenset({"OPERATION ENABLED", "QUICK STOP ACTIVE"})

    def axis_state_names(self) -> list[str]:
        return [
            state_name(int(sw)) if math.isfinite(self.last_rx[i]) else "NO FEEDBACK" for i, sw in enumerate(self.status)
        ]

    def _handle_setup(self, bus_name, msg, t):
        if msg.arbitration_id in self._rx.get(bus_name, ()):
            self.handle(bus_name, msg, t)

    def _sdo_plan(self, a, cob_flags: Mapping[int, int] | None = None) -> list[tuple[int, int, str, int, str]]:
        """(index, subindex, struct format, value, what) written to each drive, in order.

        ``cob_flags``: per PDO communication index (0x1400, 0x1800, 0x1801), the COB-ID flag bit 30 (no RTR) as
        the drive reported it (read first by :meth:`setup`, which refuses bit 29, a 29-bit id); it is kept in
        every COB-ID written, and bit 31 (not valid) is set and cleared around the mapping."""
        n, opt = a.node, self.opt
        flags = cob_flags or {}
        max_pm = min(65535, max(1, round(a.max_torque / (a.gear_ratio * a.rated_torque) * 1000)))
        plan = [
            (OD_MODES, 0, "<b", MODE_CST, "modes of operation = 10 (cyclic synchronous torque)"),
            (OD_RATED_TORQUE, 0, "<I", round(a.rated_torque * 1000), "motor rated torque (mN m)"),
            (OD_MAX_TORQUE, 0, "<H", max_pm, "max torque (0.1 % of rated)"),
            (OD_HEARTBEAT_TIME, 0, "<H", opt["heartbeat_ms"], "producer heartbeat time (ms)"),
        ]

        def pdo(comm, mapidx, cob, ttype, entries, enabled=True):
            cob |= flags.get(comm, 0)
            out = [
                (comm, 1, "<I", COB_INVALID | cob, f"0x{comm:04X} disable"),
                (comm, 2, "<B", ttype, f"0x{comm:04X} transmission type"),
                (mapidx, 0, "<B", 0, f"0x{mapidx:04X} clear mapping"),
            ]
            out += [(mapidx, k + 1, "<I", e, f"0x{mapidx:04X} entry {k + 1}") for k, e in enumerate(entries)]
            out.append((mapidx, 0, "<B", len(entries), f"0x{mapidx:04X} number of entries"))
            if enabled:
                out.append((comm, 1, "<I", cob, f"0x{comm:04X} enable COB-ID"))
            return out

        plan += pdo(0x1400, 0x1600, 0x200 + n, 1, RPDO1_MAP)
        plan += pdo(0x1800, 0x1A00, 0x180 + n, 1, TPDO1_MAP)
        div = opt["position_divider"]
        plan += pdo(0x1801, 0x1A01, 0x280 + n, max(div, 1), TPDO2_MAP, enabled=div > 0)
        return plan

    def _protection_plan(self) -> list[tuple[int, int, str, int, str, bool]]:
        """(index, subindex, struct format, value, what, required) of the drive-side protection, written after
        the PDO set-up and read back (docs/protocols.md, "Drive-side protection"). ``required``: a drive without
        it (or that keeps another value) cannot be protected against a dead controller."""
        wd = self.watchdog
        ms = round(wd["drive_watchdog_timeout"] * 1000)
        ctrl = wd["controller_node"]
        period_us = round(1e6 / self.rate_hz)
        # 0x60C2 interpolation time period = value * 10^index s: the largest index that gives an exact u8 value
        # (1 ms: 1, -3), else the smallest index whose rounded value fits
        for exp in range(0, -7, -1):
            if period_us % 10 ** (6 + exp) == 0 and 1 <= period_us // 10 ** (6 + exp) <= 255:
                ip_value = period_us // 10 ** (6 + exp)
                break
        else:
            exp = next(e for e in range(-6, 1) if round(period_us / 10 ** (6 + e)) <= 255)
            ip_value = max(1, round(period_us / 10 ** (6 + exp)))
        return [
            (
                OD_CONSUMER_HEARTBEAT,
                1,
                "<I",
                (ctrl << 16) | ms,
                f"consumer heartbeat time = node {ctrl}, {ms} ms",
                True,
            ),
            (
                OD_ABORT_CONNECTION,
                0,
                "<h",
                ABORT_OPTION,
                f"abort connection option code = {ABORT_OPTION} (disable voltage)",
                True,
            ),
            (
                OD_QUICK_STOP_OPTION,
                0,
                "<h",
                QUICK_STOP_OPTION,
                f"quick stop option code = {QUICK_STOP_OPTION} (quick-stop ramp, then SWITCH ON DISABLED)",
                True,
            ),
            (
                OD_ERROR_BEHAVIOUR,
                1,
                "<B",
                ERROR_BEHAVIOUR,
                f"error behaviour, communication error = {ERROR_BEHAVIOUR} (to pre-operational)",
                True,
            ),
            (0x1400, 5, "<H", ms, f"RPDO1 event timer (deadline) = {ms} ms", False),
            (OD_CYCLE_PERIOD, 0, "<I", period_us, f"communication cycle period = {period_us} us", False),
            (OD_INTERPOLATION_PERIOD, 1, "<B", ip_value, f"interpolation time period value = {ip_value}", False),
            (OD_INTERPOLATION_PERIOD, 2, "<b", exp, f"interpolation time index = {exp}", False),
        ]

    def setup(self, buses: Mapping[str, can.BusABC], timeout: float = 2.0) -> None:
        """Blocking: NMT pre-operational; per drive: device type 0x1000 checked (a CiA 402 drive), the PDO
        COB-IDs read, SDO configuration (mode 10, rated/max torque, heartbeat, PDO mapping), the drive-side
        protection written and read back (:meth:`_protection_plan`), read-back of the mode; NMT start, then SYNC
        until every axis has sent TPDO1.

        Raises :class:`RigError` naming the axis and object on an SDO abort or a silent drive, and, with
        ``[safety] drive_watchdog = "required"``, naming the drive, object and setting when a drive cannot be
        given its protection. With "off" that becomes a line in :attr:`warnings`."""
        notifiers = []
        self.warnings = []
        try:
            for b in self.bus_names:
                net = (_FdNetwork if b in self.fd_buses else canopen.Network)(buses[b])
                self._networks[b] = net
                notifiers.append(can.Notifier(buses[b], [_SetupListener(self, b, net)], timeout=0.01))
            nodes = {}
            for a in self.axes:
                node = canopen.RemoteNode(a.node, canopen.ObjectDictionary())
                # each SDO answer may take a third of the set-up timeout (canopen's default, 0.3 s, failed the
                # set-up of the real-time simulated rig on a loaded machine), at most 1 s
                node.sdo.RESPONSE_TIMEOUT = min(1.0, max(0.3, timeout / 3))
                self._networks[a.bus].add_node(node)
                nodes[a.index] = node
                node.nmt.send_command(0x80)  # enter pre-operational: PDO mapping may be changed
            time.sleep(0.005)
            for a in self.axes:
                node = nodes[a.index]
                where = f"axis {a.index} (node {a.node} on {a.bus})"
                dtype = self._upload(node, where, OD_DEVICE_TYPE, 0, "<I", "device type")
                if dtype & 0xFFFF != DEVICE_PROFILE_402:
                    raise RigError(
                        f"cia402: {where} reports device type 0x{dtype:08X} in 0x1000, not a CiA 402 "
                        f"drive (low 16 bits 0x{DEVICE_PROFILE_402:04X})"
                    )
                flags = {}
                for comm in (0x1400, 0x1800, 0x1801):
                    cob = self._upload(node, where, comm, 1, "<I", f"0x{comm:04X} COB-ID")
                    if cob & COB_EXTENDED:
                        raise RigError(
                            f"cia402: {where} reports 0x{comm:04X}:1 = 0x{cob:08X}: a 29-bit COB-ID; "
                            f"this driver uses the 11-bit pre-defined connection set"
                        )
                    flags[comm] = cob & COB_NO_RTR
                for index, sub, fmt, value, what in self._sdo_plan(a, flags):
                    self._download(node, where, index, sub, fmt, value, what)
                self._protect(node, a)
                mode = self._upload(node, where, OD_MODES_DISPLAY, 0, "<b", "modes of operation display")
                if mode != MODE_CST:
                    raise RigError(f"cia402: {where} reports mode {mode} in 0x6061, expected {MODE_CST}")
            for a in self.axes:
                nodes[a.index].nmt.send_command(0x01)  # start: operational, PDOs active
            self.last_rx[:] = -math.inf

            def poke():
                for b in self.bus_names:
                    self._send(buses[b], self._sync[b])

            self._wait_for(
                buses,
                timeout,
                "TPDO1 (statusword + velocity) after NMT start",
                lambda: np.isfinite(self.last_rx),
                poke=poke,
                period=1.0 / self.rate_hz,
                drain=False,
            )
        finally:
            for nt in notifiers:
                nt.stop(0.5)
            for net in self._networks.values():
                for node_id in list(net.keys()):
                    del net[node_id]
            self._networks.clear()
        if self.watchdog["drive_watchdog"] == "off":
            self.warnings.insert(
                0,
                '[safety] drive_watchdog = "off": a drive that cannot be given its protection '
                "is not refused; such a drive keeps applying its last torque if this "
                "controller dies",
            )

    @staticmethod
    def _download(node, where, index, sub, fmt, value, what) -> None:
        try:
            node.sdo.download(index, sub, struct.pack(fmt, value))
        except SdoAbortedError as exc:
            raise RigError(f"cia402: {where} refused 0x{index:04X}:{sub} ({what}): {exc}") from exc
        except SdoCommunicationError as exc:
            raise RigError(f"cia402: {where} did not answer SDO 0x{index:04X}:{sub} ({what}): {exc}") from exc

    @staticmethod
    def _upload(node, where, index, sub, fmt, what) -> int:
        try:
            data = node.sdo.upload(index, sub)
        except SdoAbortedError as exc:
            raise RigError(f"cia402: {where}: reading {what} 0x{index:04X}:{sub} failed: {exc}") from exc
        except SdoCommunicationError as exc:
            raise RigError(f"cia402: {where} did not answer SDO 0x{index:04X}:{sub} ({what}): {exc}") from exc
        size = struct.calcsize(fmt)
        if len(data) < size:
            raise RigError(
                f"cia402: {where}: {what} 0x{index:04X}:{sub} came back with {len(data)} bytes, expected {size}"
            )
        return struct.unpack(fmt, data[:size])[0]

    def _protect(self, node, a) -> None:
        """Write and read back the drive-side protection of axis ``a`` (:meth:`_protection_plan`)."""
        where = f"axis {a.index} (node {a.node} on {a.bus})"
        who = f"cia402: drive of cable {a.index + 1}, {where}"
        required = self.watchdog["drive_watchdog"] == "required"
        got = self.protection[a.index] = {}
        for index, sub, fmt, value, what, needed in self._protection_plan():
            obj = f"0x{index:04X}:{sub}"
            problem = None
            try:
                node.sdo.download(index, sub, struct.pack(fmt, value))
                back = node.sdo.upload(index, sub)
            except SdoAbortedError as exc:
                if exc.code in (SDO_NO_OBJECT, SDO_NO_SUBINDEX):
                    if not needed:
                        continue  # "where the drive has them"
                    problem = f"has no {obj}"
                else:
                    problem = f"refused {obj}: {exc}"
            except SdoCommunicationError as exc:
                raise RigError(f"cia402: {where} did not answer SDO {obj} ({what}): {exc}") from exc
            else:
                size = struct.calcsize(fmt)
                v = struct.unpack(fmt, back[:size])[0] if len(back) >= size else None
                if v == value:
                    got[(index, sub)] = v
                    continue
                problem = f"reads back {obj} = {v!r} after writing {value}"
            if not needed:
                self.warnings.append(f"{who} {problem} ({what}); running without it")
                continue
            msg = (
                f"{who} {problem} ({what}): it cannot be given its drive-side protection against a dead "
                f'controller; [safety] drive_watchdog = "off" runs without it'
            )
            if required:
                raise RigError(msg)
            self.warnings.append(msg)

    def poll_enable(self, buses: Mapping[str, can.BusABC], t: float) -> bool:
        """One non-blocking step of the 402 state machine towards OPERATION ENABLED for every axis.

        Only chooses the controlword; it goes out in the next :meth:`send` (RPDO1, applied at SYNC).
        A FAULT is reset with a rising edge of bit 7 (alternating 0x00/0x80).  Returns True when all axes
        report OPERATION ENABLED."""
        ok = True
        for i in range(self.n):
            if self._stale[i]:  # no statusword since the last state command: wait for one
                ok = False
                continue
            if not math.isfinite(self.last_rx[i]):
                self._cw[i] = State402.CW_DISABLE_VOLTAGE
                ok = False
                continue
            st = state_name(int(self.status[i]))
            if st == "OPERATION ENABLED":
                self._cw[i] = State402.CW_OPERATION_ENABLED
                continue
            ok = False
            if st == "FAULT":
                self._cw[i] = 0x00 if self._cw[i] & 0x80 else State402.CW_SWITCH_ON_DISABLED
                continue
            nxt = State402.next_state_indirect(st)
            self._cw[i] = State402.TRANSITIONTABLE.get((st, nxt), 0x00)
        return ok

    def _send_cw(self, buses, cw: int) -> None:
        self.armed = False  # the state changes that follow are ours
        self.start_stopped_nodes(buses)
        for i in range(self.n):
            self._cw[i] = cw
        self.enabled[:] = False  # torque 0 from now on, whatever the statusword said
        self._stale[:] = True
        self.send(buses, np.zeros(self.n))

    def start_stopped_nodes(self, buses: Mapping[str, can.BusABC]) -> list[int]:
        """NMT start (CiA 301: 0x000 [0x01, node]) to every axis whose last heartbeat said anything but
        OPERATIONAL: a drive in NMT STOPPED ignores PDOs, so a hold, ramp or disable would never reach it.
        Returns the axes it was sent to (``nmt_started``, for the report of the safe stop)."""
        out = []
        for a in self.axes:
            if self.nmt_state[a.index] in ("UNKNOWN", "OPERATIONAL", "START SENT"):
                continue
            msg = frame(0x000, bytes([0x01, a.node]), a.bus in self.fd_buses)
            self._send(buses[a.bus], msg)
            self.nmt_state[a.index] = "START SENT"
            out.append(a.index)
            if a.index not in self.nmt_started:
                self.nmt_started.append(a.index)
        return out

    def unreachable(self) -> list[str]:
        """Axes whose last feedback does not show them out of OPERATION ENABLED, or whose heartbeat says they
        are not OPERATIONAL (PDOs ignored): each as a line naming the drive and what it last said."""
        out = []
        for i in range(self.n):
            sw = int(self.status[i])
            st = state_name(sw) if math.isfinite(self.last_rx[i]) else "NO FEEDBACK"
            if st in ("OPERATION ENABLED", "NO FEEDBACK") or self.nmt_state[i] not in ("OPERATIONAL", "UNKNOWN"):
                out.append(f"{self._node_name(i)}: {st}, NMT {self.nmt_state[i]}")
        return out

    def disable(self, buses: Mapping[str, can.BusABC]) -> None:
        """Controlword "shutdown" (0x06): power stage off, drive goes to READY TO SWITCH ON."""
        self._send_cw(buses, State402.CW_SHUTDOWN)

    def quick_stop(self, buses: Mapping[str, can.BusABC]) -> None:
        """Controlword "quick stop" (0x02): the drive runs its quick-stop reaction (0x605A)."""
        self._send_cw(buses, State402.CW_QUICK_STOP)
