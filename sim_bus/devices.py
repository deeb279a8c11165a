"""Device-side emulation for the simulated robot: CiA 402 drive, ODrive axis, load-cell amplifier.

Pure frame-in / frames-out classes, no threads, no clock: a sim process (or a test) drives them in lockstep:

* ``dev.on_frame(msg) -> list[can.Message]``  a frame seen on the bus, and the replies it causes;
* ``dev.tick(t) -> list[can.Message]``        periodic frames due at time ``t`` (s);
* the plant reads ``dev.torque`` (applied torque at the pulley, N m, positive pulls) and writes the shaft
  state with ``dev.set_feedback(omega, angle)`` (pulley rad/s and rad, positive winding in).

Written independently of ``drivers/`` (from the same wire documentation, docs/protocols.md), so the round-trip
tests between the two catch an error in either.  The gear ratio and winding sign given to a device are the
plant's true ones, which is what makes a sign mistake in the controller's config visible.
"""
from __future__ import annotations

import math
import struct
from collections import deque
from typing import Iterable, Sequence

import can


def _msg(can_id: int, data: bytes | bytearray = b"", remote: bool = False, dlc: int | None = None) -> can.Message:
    if remote:
        return can.Message(arbitration_id=can_id, is_extended_id=False, is_remote_frame=True,
                           dlc=dlc if dlc is not None else 0)
    return can.Message(arbitration_id=can_id, is_extended_id=False, data=bytes(data))


# =============================================================================================================
# CiA 402 drive (CiA 301 NMT/SDO/PDO subset + 402 state machine, cyclic synchronous torque)
# =============================================================================================================

# statusword values per state (bit 9 "remote" always set, bit 4 "voltage enabled" when powered)
SW = {
    "NOT READY TO SWITCH ON": 0x0200,
    "SWITCH ON DISABLED": 0x0240,
    "READY TO SWITCH ON": 0x0231,
    "SWITCHED ON": 0x0233,
    "OPERATION ENABLED": 0x0237,
    "QUICK STOP ACTIVE": 0x0217,
    "FAULT REACTION ACTIVE": 0x021F,
    "FAULT": 0x0218,
}

NMT_BOOT, NMT_STOPPED, NMT_OPERATIONAL, NMT_PREOP = 0x00, 0x04, 0x05, 0x7F

ABORT_NO_OBJECT = 0x06020000
ABORT_NO_SUBINDEX = 0x06090011
ABORT_READ_ONLY = 0x06010002
ABORT_LENGTH = 0x06070010
ABORT_MAPPING = 0x06040041        # object cannot be mapped to the PDO
ABORT_STATE = 0x08000022          # data cannot be transferred because of the present device state
ABORT_VALUE_RANGE = 0x06090030
ABORT_COMMAND = 0x05040001        # client/server command specifier not valid (e.g. segmented transfers)

# object types: struct format for the value
_FMT = {"u8": "<B", "i8": "<b", "u16": "<H", "i16": "<h", "u32": "<I", "i32": "<i"}


class Cia402Device:
    """An emulated CiA 402 servo drive at ``node``.

    Parameters: ``gear_ratio`` and ``winding_sign`` of the winch it drives (plant truth),
    ``vel_counts_per_rev_s`` / ``pos_counts_per_rev`` its velocity and position units, ``rated_torque`` the
    motor's rated torque in N m as shipped (0x6076 is writable, the controller sets it).

    Behaviour: boots into PRE-OPERATIONAL (:meth:`boot` returns the boot-up frame); NMT start/stop/pre-op/reset;
    expedited SDO upload/download of its object dictionary with CiA 301 abort codes; PDO mapping changes only
    while the PDO is disabled (COB-ID bit 31) and in PRE-OPERATIONAL; RPDOs (synchronous) are latched and
    applied at the next SYNC; every SYNC it emits its synchronous TPDOs (type n = every n-th SYNC); the 402
    state machine follows the controlword; torque is applied only in OPERATION ENABLED with mode 10.
    :meth:`inject_fault` goes to FAULT and emits an EMCY.
    """

    SDO_LOG_MAX = 1024

    def __init__(self, node: int, gear_ratio: float = 1.0, winding_sign: int = 1, rated_torque: float = 1.0,
                 vel_counts_per_rev_s: float = 1000.0, pos_counts_per_rev: float = 65536.0):
        self.node = node
        self.gear_ratio = float(gear_ratio)
        self.winding_sign = int(winding_sign)
        self.vel_counts = float(vel_counts_per_rev_s)
        self.pos_counts = float(pos_counts_per_rev)
        self.nmt = NMT_BOOT
        self.state = "SWITCH ON DISABLED"
        self.omega = 0.0   # pulley rad/s (plant)
        self.angle = 0.0   # pulley rad (plant)
        self.sync_count = 0
        self.rpdo_count = 0
        # ("w"/"r", index, sub, value): the last SDO_LOG_MAX transfers (a master polling SDOs for hours is
        # still bounded)
        self.sdo_log: deque[tuple[str, int, int, int]] = deque(maxlen=self.SDO_LOG_MAX)
        self._rated0 = rated_torque
        self._last_hb = -math.inf
        self._reset_od()

    # ---- object dictionary ---------------------------------------------------------------------------------
    def _reset_od(self) -> None:
        n = self.node
        od: dict[tuple[int, int], list] = {}   # (index, sub) -> [type, value, writable]

        def add(index, sub, typ, value, rw=True):
            od[(index, sub)] = [typ, value, rw]
        add(0x1000, 0, "u32", 0x00020192, False)              # device type: 402 drive
        add(0x1001, 0, "u8", 0, False)                        # error register
        add(0x1017, 0, "u16", 0)                              # producer heartbeat time, ms
        for k in range(4):                                    # RPDO1..4 / TPDO1..4, CiA 301 defaults
            add(0x1400 + k, 0, "u8", 2, False)
            add(0x1400 + k, 1, "u32", (0x200 + 0x100 * k + n) | (0 if k == 0 else 0x80000000))
            add(0x1400 + k, 2, "u8", 0xFF)
            add(0x1600 + k, 0, "u8", 0)
            add(0x1800 + k, 0, "u8", 5, False)
            add(0x1800 + k, 1, "u32", (0x180 + 0x100 * k + n) | (0 if k == 0 else 0x80000000))
            add(0x1800 + k, 2, "u8", 0xFF)
            add(0x1A00 + k, 0, "u8", 0)
            for s in range(1, 9):
                add(0x1600 + k, s, "u32", 0)
                add(0x1A00 + k, s, "u32", 0)
        add(0x1600, 0, "u8", 1)
        add(0x1600, 1, "u32", 0x60400010)                     # default RPDO1: controlword only
        add(0x1A00, 0, "u8", 1)
        add(0x1A00, 1, "u32", 0x60410010)                     # default TPDO1: statusword only
        add(0x603F, 0, "u16", 0, False)                       # error code
        add(0x6040, 0, "u16", 0)                              # controlword
        add(0x6041, 0, "u16", SW[self.state], False)          # statusword
        add(0x605A, 0, "i16", 2)                              # quick stop option code
        add(0x6060, 0, "i8", 0)                               # modes of operation
        add(0x6061, 0, "i8", 0, False)                        # modes of operation display
        add(0x6064, 0, "i32", 0, False)                       # position actual value
        add(0x606C, 0, "i32", 0, False)                       # velocity actual value
        add(0x6071, 0, "i16", 0)                              # target torque, 0.1 % rated
        add(0x6072, 0, "u16", 3000)                           # max torque, 0.1 % rated
        add(0x6076, 0, "u32", round(self._rated0 * 1000))     # motor rated torque, mN m
        add(0x6077, 0, "i16", 0, False)                       # torque actual value
        self.od = od
        # the entries the SYNC path reads and writes every cycle (SDO writes and _set change entry[1] in place,
        # so these stay the object dictionary's own until the next reset)
        self._e_mode_disp, self._e_target, self._e_max_tq, self._e_rated = (
            od[(0x6061, 0)], od[(0x6071, 0)], od[(0x6072, 0)], od[(0x6076, 0)])
        self._e_vel, self._e_pos, self._e_tq, self._e_sw = (
            od[(0x606C, 0)], od[(0x6064, 0)], od[(0x6077, 0)], od[(0x6041, 0)])
        self._latched: dict[int, bytes] = {}
        self._pdo_cache: dict[int, tuple] = {}   # mapping index -> (struct.Struct, [(index, sub)]); see _compiled

    def _get(self, index: int, sub: int = 0) -> int:
        return self.od[(index, sub)][1]

    def _set(self, index: int, sub: int, value: int) -> None:
        self.od[(index, sub)][1] = value

    # ---- physical quantities -------------------------------------------------------------------------------
    @property
    def rated_torque(self) -> float:
        """Motor rated torque (N m) from 0x6076."""
        return self._e_rated[1] / 1000.0

    @property
    def motor_torque(self) -> float:
        """Torque the drive applies now, motor side, in its own sign convention (N m)."""
        if self.state != "OPERATION ENABLED" or self._e_mode_disp[1] != 10:
            return 0.0
        raw = self._e_target[1]
        lim = self._e_max_tq[1]
        raw = max(-lim, min(lim, raw))
        return raw * (self._e_rated[1] / 1000.0) / 1000.0

    @property
    def torque(self) -> float:
        """Applied torque at the pulley (N m, positive pulls)."""
        return self.winding_sign * self.motor_torque * self.gear_ratio

    def set_feedback(self, omega: float, angle: float | None = None) -> None:
        """Shaft state from the plant: pulley speed (rad/s) and angle (rad), positive winding in."""
        self.omega = float(omega)
        if angle is not None:
            self.angle = float(angle)

    def _update_actuals(self) -> None:
        motor_rev_s = self.winding_sign * self.omega * self.gear_ratio / (2 * math.pi)
        motor_rev = self.winding_sign * self.angle * self.gear_ratio / (2 * math.pi)
        self._e_vel[1] = _wrap32(round(motor_rev_s * self.vel_counts))
        self._e_pos[1] = _wrap32(round(motor_rev * self.pos_counts))
        rated = self._e_rated[1] / 1000.0
        self._e_tq[1] = round(self.motor_torque / rated * 1000) if rated else 0
        self._e_sw[1] = SW[self.state]

    # ---- frames --------------------------------------------------------------------------------------------
    def boot(self) -> list[can.Message]:
        """Power-on: object dictionary to defaults, PRE-OPERATIONAL, boot-up message."""
        self._reset_od()
        self.state = "SWITCH ON DISABLED"
        self.nmt = NMT_PREOP
        return [_msg(0x700 + self.node, b"\x00")]

    def inject_fault(self, code: int = 0x2310) -> list[can.Message]:
        """Enter FAULT (e.g. 0x2310 continuous over-current) and emit the EMCY frame."""
        self.state = "FAULT"
        self._set(0x603F, 0, code)
        self._set(0x1001, 0, 0x01)
        self._update_actuals()
        return [_msg(0x080 + self.node, struct.pack("<HB5x", code, 0x01))]

    def on_frame(self, msg: can.Message) -> list[can.Message]:
        if msg.is_error_frame or msg.is_extended_id:
            return []
        cid = msg.arbitration_id
        if cid == 0x000:
            return self._on_nmt(bytes(msg.data))
        if cid == 0x080 and self.nmt == NMT_OPERATIONAL:
            return self._on_sync()
        if cid == 0x600 + self.node and self.nmt in (NMT_PREOP, NMT_OPERATIONAL):
            return self._on_sdo(bytes(msg.data))
        if self.nmt == NMT_OPERATIONAL and not msg.is_remote_frame:
            for k in range(4):
                cob = self._get(0x1400 + k, 1)
                if not cob & 0x80000000 and cid == cob & 0x7FF:
                    self._latched[k] = bytes(msg.data)
                    self.rpdo_count += 1
                    if self._get(0x1400 + k, 2) >= 0xFE:   # asynchronous RPDO: apply now
                        self._apply_rpdo(k)
                    break
        return []

    def tick(self, t: float) -> list[can.Message]:
        """Heartbeat (0x700+node) when due by 0x1017."""
        period = self._get(0x1017) / 1000.0
        if period <= 0 or self.nmt == NMT_BOOT:
            return []
        if t - self._last_hb >= period - 1e-9:
            self._last_hb = t
            return [_msg(0x700 + self.node, bytes([self.nmt]))]
        return []

    # ---- NMT -----------------------------------------------------------------------------------------------
    def _on_nmt(self, data: bytes) -> list[can.Message]:
        if len(data) != 2 or data[1] not in (0, self.node):
            return []
        cmd = data[0]
        if cmd == 0x01:
            self.nmt = NMT_OPERATIONAL
        elif cmd == 0x02:
            self.nmt = NMT_STOPPED
        elif cmd == 0x80:
            self.nmt = NMT_PREOP
        elif cmd in (0x81, 0x82):
            return self.boot()
        return []

    # ---- SDO (expedited only; all objects here are <= 4 bytes) ---------------------------------------------
    def _abort(self, index: int, sub: int, code: int) -> list[can.Message]:
        return [_msg(0x580 + self.node, struct.pack("<BHBI", 0x80, index, sub, code))]

    def _on_sdo(self, data: bytes) -> list[can.Message]:
        if len(data) != 8:
            return []
        ccs = data[0] >> 5
        index, sub = struct.unpack_from("<HB", data, 1)
        if ccs == 4:   # abort from the client
            return []
        entry = self.od.get((index, sub))
        if entry is None:
            code = ABORT_NO_SUBINDEX if any(i == index for i, _ in self.od) else ABORT_NO_OBJECT
            return self._abort(index, sub, code)
        typ, value, rw = entry
        fmt = _FMT[typ]
        size = struct.calcsize(fmt)
        if ccs == 2:   # initiate upload
            self.sdo_log.append(("r", index, sub, value))
            if index == 0x6041:
                self._update_actuals()
                value = entry[1]
            payload = struct.pack(fmt, value).ljust(4, b"\x00")
            return [_msg(0x580 + self.node, struct.pack("<BHB", 0x43 | ((4 - size) << 2), index, sub) + payload)]
        if ccs == 1:   # initiate download
            if not data[0] & 0x02:                     # not expedited: we do not do segmented transfers
                return self._abort(index, sub, ABORT_COMMAND)
            n = 4 - ((data[0] >> 2) & 0x3) if data[0] & 0x01 else 4
            if not rw:
                return self._abort(index, sub, ABORT_READ_ONLY)
            if n != size:
                return self._abort(index, sub, ABORT_LENGTH)
            new = struct.unpack(fmt, data[4:4 + n])[0]
            code = self._check_write(index, sub, new)
            if code:
                return self._abort(index, sub, code)
            entry[1] = new
            if 0x1400 <= index < 0x1C00:
                self._pdo_cache.clear()   # a PDO's COB-ID, type or mapping changed: recompile on the next use
            self.sdo_log.append(("w", index, sub, new))
            if index == 0x6060:
                self._set(0x6061, 0, new)   # mode switch is immediate here
            if index == 0x6040:
                self._controlword(new)
            return [_msg(0x580 + self.node, struct.pack("<BHB4x", 0x60, index, sub))]
        return self._abort(index, sub, ABORT_COMMAND)

    def _check_write(self, index: int, sub: int, value: int) -> int:
        if 0x1600 <= index <= 0x1603 or 0x1A00 <= index <= 0x1A03:
            comm = index - 0x1600 + 0x1400 if index < 0x1A00 else index - 0x1A00 + 0x1800
            if not self._get(comm, 1) & 0x80000000 or self.nmt != NMT_PREOP:
                return ABORT_STATE
            if sub == 0:
                if value > 8:
                    return ABORT_VALUE_RANGE
                bits = 0
                for s in range(1, value + 1):
                    e = self._get(index, s)
                    obj = self.od.get((e >> 16, (e >> 8) & 0xFF))
                    if obj is None or struct.calcsize(_FMT[obj[0]]) * 8 != (e & 0xFF):
                        return ABORT_MAPPING
                    bits += e & 0xFF
                if bits > 64:
                    return ABORT_MAPPING
        if (0x1400 <= index <= 0x1403 or 0x1800 <= index <= 0x1803) and sub == 1:
            if not value & 0x80000000 and value & 0x7FF != self._get(index, 1) & 0x7FF \
                    and not self._get(index, 1) & 0x80000000:
                return ABORT_VALUE_RANGE   # change the COB-ID only while disabled
        if index == 0x6060 and value not in (0, 10):
            return ABORT_VALUE_RANGE       # this drive does cyclic synchronous torque only
        return 0

    # ---- PDO -----------------------------------------------------------------------------------------------
    def _mapping(self, mapidx: int) -> list[tuple[int, int, str]]:
        out = []
        for s in range(1, self._get(mapidx, 0) + 1):
            e = self._get(mapidx, s)
            index, sub = e >> 16, (e >> 8) & 0xFF
            out.append((index, sub, self.od[(index, sub)][0]))
        return out

    def _compiled(self, mapidx: int) -> tuple:
        """(struct.Struct of the mapped objects, [(index, sub)]) of PDO mapping ``mapidx``, cached until an SDO
        write to a PDO object (0x1400-0x1BFF) changes it: the SYNC path of every drive uses it every cycle."""
        c = self._pdo_cache.get(mapidx)
        if c is None:
            mapping = self._mapping(mapidx)
            c = (struct.Struct("<" + "".join(_FMT[t][1] for _, _, t in mapping)), [(i, s) for i, s, _ in mapping])
            self._pdo_cache[mapidx] = c
        return c

    def _apply_rpdo(self, k: int) -> None:
        data = self._latched.pop(k, None)
        if data is None:
            return
        st, keys = self._compiled(0x1600 + k)
        if st.size != len(data):
            return   # a wrong-length RPDO is ignored (CiA 301 would emit EMCY 0x8210)
        od = self.od
        for key, v in zip(keys, st.unpack(data)):
            od[key][1] = v
            if key[0] == 0x6040:
                self._controlword(v)

    def _on_sync(self) -> list[can.Message]:
        self._apply_latched()
        return self._sync_tpdos()

    def _apply_latched(self) -> None:
        """SYNC, first half: count it and apply the RPDOs latched for it (synchronous transmission types)."""
        self.sync_count += 1
        for k in list(self._latched):
            if self._get(0x1400 + k, 2) <= 0xF0:
                self._apply_rpdo(k)

    def _sync_tpdos(self) -> list[can.Message]:
        """SYNC, second half: the synchronous TPDOs due at this SYNC count, from the present actual values."""
        self._update_actuals()
        out = []
        od = self.od
        for k in range(4):
            cob = od[(0x1800 + k, 1)][1]
            ttype = od[(0x1800 + k, 2)][1]
            if cob & 0x80000000 or not 1 <= ttype <= 240 or self.sync_count % ttype:
                continue
            st, keys = self._compiled(0x1A00 + k)
            out.append(_msg(cob & 0x7FF, st.pack(*[od[key][1] for key in keys])))
        return out

    # ---- 402 state machine ---------------------------------------------------------------------------------
    def _controlword(self, cw: int) -> None:
        st = self.state
        prev = getattr(self, "_prev_cw", 0)
        self._prev_cw = cw
        if st == "FAULT":
            if cw & 0x80 and not prev & 0x80:                      # rising edge of fault reset
                self.state = "SWITCH ON DISABLED"
                self._set(0x603F, 0, 0)
                self._set(0x1001, 0, 0)
            return
        if cw & 0x80:
            return
        if cw & 0x02 == 0:                                           # disable voltage
            self.state = "SWITCH ON DISABLED"
        elif cw & 0x06 == 0x02:                                      # quick stop (bit 2 low)
            self.state = "QUICK STOP ACTIVE" if st == "OPERATION ENABLED" else "SWITCH ON DISABLED"
            if st == "QUICK STOP ACTIVE":
                self.state = st
        elif cw & 0x07 == 0x06:                                      # shutdown
            if st in ("SWITCH ON DISABLED", "SWITCHED ON", "OPERATION ENABLED", "READY TO SWITCH ON"):
                self.state = "READY TO SWITCH ON"
        elif cw & 0x0F == 0x07:                                      # switch on / disable operation
            if st in ("READY TO SWITCH ON", "OPERATION ENABLED", "SWITCHED ON"):
                self.state = "SWITCHED ON"
        elif cw & 0x0F == 0x0F:                                      # enable operation
            if st in ("SWITCHED ON", "QUICK STOP ACTIVE", "OPERATION ENABLED"):
                self.state = "OPERATION ENABLED"
        self._set(0x6041, 0, SW[self.state])


def _wrap32(v: int) -> int:
    return (v + 2 ** 31) % 2 ** 32 - 2 ** 31


# =============================================================================================================
# ODrive axis (CANSimple)
# =============================================================================================================

class ODriveAxisDevice:
    """An emulated ODrive axis at ``node`` (CANSimple, ``can_id = node << 5 | cmd``).

    Accepts Set_Axis_State (1 idle, 8 closed loop: refused with an error latched when the axis has an error),
    Set_Controller_Mode, Set_Input_Torque (applied in closed loop with torque control), Clear_Errors, Estop
    (disarm + ``estop_error`` latched), RTR requests for Heartbeat / Get_Error / Get_Encoder_Estimates.
    :meth:`tick` emits Get_Encoder_Estimates every ``encoder_ms`` and Heartbeat every ``heartbeat_ms``.
    """

    ERROR_INVALID_STATE = 0x00000001
    ESTOP_ERROR = 0x00004000    # firmware 0.5 AXIS_ERROR_ESTOP_REQUESTED (0.6 numbers differ; both are non-zero)

    def __init__(self, node: int, gear_ratio: float = 1.0, winding_sign: int = 1, encoder_ms: int = 1,
                 heartbeat_ms: int = 100, torque_limit: float = math.inf):
        self.node = node
        self.gear_ratio = float(gear_ratio)
        self.winding_sign = int(winding_sign)
        self.encoder_ms = encoder_ms
        self.heartbeat_ms = heartbeat_ms
        self.torque_limit = torque_limit
        self.axis_state = 1
        self.axis_error = 0
        self.disarm_reason = 0
        self.control_mode = 3      # position control, as shipped
        self.input_mode = 1
        self.input_torque = 0.0    # motor side, N m
        self.omega = 0.0
        self.angle = 0.0
        self.torque_frames = 0
        self._last_enc = -math.inf
        self._last_hb = -math.inf

    def _id(self, cmd: int) -> int:
        return (self.node << 5) | cmd

    @property
    def motor_torque(self) -> float:
        if self.axis_state != 8 or self.axis_error or self.control_mode != 1:
            return 0.0
        return max(-self.torque_limit, min(self.torque_limit, self.input_torque))

    @property
    def torque(self) -> float:
        """Applied torque at the pulley (N m, positive pulls)."""
        return self.winding_sign * self.motor_torque * self.gear_ratio

    def set_feedback(self, omega: float, angle: float | None = None) -> None:
        self.omega = float(omega)
        if angle is not None:
            self.angle = float(angle)

    def inject_error(self, bits: int) -> list[can.Message]:
        """Latch an axis error (disarms) and report it in a heartbeat at once."""
        self.axis_error |= bits
        self.disarm_reason = bits
        self.axis_state = 1
        return [self._heartbeat()]

    def _heartbeat(self) -> can.Message:
        return _msg(self._id(0x01), struct.pack("<IBBBx", self.axis_error, self.axis_state, 0, 0))

    def _encoder(self) -> can.Message:
        pos = self.winding_sign * self.angle * self.gear_ratio / (2 * math.pi)
        vel = self.winding_sign * self.omega * self.gear_ratio / (2 * math.pi)
        return _msg(self._id(0x09), struct.pack("<ff", pos, vel))

    def on_frame(self, msg: can.Message) -> list[can.Message]:
        if msg.is_error_frame or msg.is_extended_id or msg.arbitration_id >> 5 != self.node:
            return []
        cmd = msg.arbitration_id & 0x1F
        data = bytes(msg.data)
        if msg.is_remote_frame:
            if cmd == 0x01:
                return [self._heartbeat()]
            if cmd == 0x03:
                return [_msg(self._id(0x03), struct.pack("<II", self.axis_error, self.disarm_reason))]
            if cmd == 0x09:
                return [self._encoder()]
            return []
        if cmd == 0x0E and len(data) >= 4:
            self.input_torque = struct.unpack_from("<f", data)[0]
            self.torque_frames += 1
        elif cmd == 0x07 and len(data) >= 4:
            req = struct.unpack_from("<I", data)[0]
            if req == 8:
                if self.axis_error:
                    self.axis_error |= self.ERROR_INVALID_STATE
                else:
                    self.axis_state = 8
            elif req == 1:
                self.axis_state = 1
        elif cmd == 0x0B and len(data) >= 8:
            self.control_mode, self.input_mode = struct.unpack_from("<II", data)
        elif cmd == 0x18:
            self.axis_error = 0
            self.disarm_reason = 0
        elif cmd == 0x02:
            return self.inject_error(self.ESTOP_ERROR)
        return []

    def tick(self, t: float) -> list[can.Message]:
        out = []
        if self.encoder_ms and t - self._last_enc >= self.encoder_ms / 1000.0 - 1e-9:
            self._last_enc = t
            out.append(self._encoder())
        if self.heartbeat_ms and t - self._last_hb >= self.heartbeat_ms / 1000.0 - 1e-9:
            self._last_hb = t
            out.append(self._heartbeat())
        return out


# =============================================================================================================
# Load-cell amplifier
# =============================================================================================================

class LoadCellAmp:
    """An emulated load-cell amplifier: tensions (N) -> raw counts -> the DBC's frames.

    ``raw = round((tension - offset) / gain)`` per cell, saturated to the signal's range: the inverse of the
    controller's ``tension = gain * raw + offset``.  The frame layout is read from the DBC with cantools once,
    at construction; frames are packed with a precompiled ``struct``.  Noise is the caller's business (add it to
    the tensions).  ``rate_hz`` sets the :meth:`tick` period.
    """

    def __init__(self, dbc_path: str, messages: Sequence[str], offset: Sequence[float], gain: Sequence[float],
                 rate_hz: float = 1000.0):
        import cantools   # construction only
        db = cantools.database.load_file(str(dbc_path))
        self.layout = []   # (can_id, dlc, Struct, [(cell index, lo, hi)])
        self._order = []
        cell = 0
        for name in messages:
            m = db.get_message_by_name(name)
            sigs = sorted(m.signals, key=lambda s: s.start)
            fmt, pos, cells = "<", 0, []
            for s in sigs:
                if s.start % 8 or s.length not in (8, 16, 32) or s.byte_order != "little_endian":
                    raise ValueError(f"{dbc_path}: {name}.{s.name} is not a byte-aligned little-endian integer")
                fmt += "x" * (s.start // 8 - pos)
                fmt += {8: "b", 16: "h", 32: "i"}[s.length] if s.is_signed else {8: "B", 16: "H", 32: "I"}[s.length]
                pos = s.start // 8 + s.length // 8
                lo, hi = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed else (0, (1 << s.length) - 1)
                cells.append((cell, lo, hi))
                cell += 1
            fmt += "x" * (m.length - pos)
            self.layout.append((m.frame_id, m.length, struct.Struct(fmt), cells))
        self.n = cell
        if len(offset) != self.n or len(gain) != self.n:
            raise ValueError(f"LoadCellAmp: {self.n} cells in the DBC messages, {len(offset)} offsets, {len(gain)} gains")
        self.offset = [float(v) for v in offset]
        self.gain = [float(v) for v in gain]
        self.tension = [0.0] * self.n
        self.period = 1.0 / rate_hz
        self._last = -math.inf
        self.saturated = 0

    def set_tension(self, tension: Iterable[float]) -> None:
        self.tension = [float(v) for v in tension]

    def frames(self) -> list[can.Message]:
        out = []
        for can_id, dlc, st, cells in self.layout:
            vals = []
            for i, lo, hi in cells:
                raw = round((self.tension[i] - self.offset[i]) / self.gain[i])
                if raw < lo or raw > hi:
                    self.saturated += 1
                    raw = lo if raw < lo else hi
                vals.append(raw)
            out.append(_msg(can_id, st.pack(*vals)))
        return out

    def on_frame(self, msg: can.Message) -> list[can.Message]:
        return []

    def tick(self, t: float) -> list[can.Message]:
        if t - self._last >= self.period - 1e-9:
            self._last = t
            return self.frames()
        return []
