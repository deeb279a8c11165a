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
from collections.abc import Iterable, Sequence

import can
import cantools


def classic_frame(
    can_id: int, data: bytes | bytearray = b"", remote: bool = False, dlc: int | None = None
) -> can.Message:
    """A classic 11-bit frame (a remote frame of ``dlc`` with ``remote``)."""
    if remote:
        return can.Message(
            arbitration_id=can_id, is_extended_id=False, is_remote_frame=True, dlc=dlc if dlc is not None else 0
        )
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
ABORT_MAPPING = 0x06040041  # object cannot be mapped to the PDO
ABORT_STATE = 0x08000022  # data cannot be transferred because of the present device state
ABORT_VALUE_RANGE = 0x06090030
ABORT_COMMAND = 0x05040001  # client/server command specifier not valid (e.g. segmented transfers)

EMCY_HEARTBEAT = 0x8130  # life guard error or heartbeat error (CiA 301)
EMCY_RPDO_TIMEOUT = 0x8250  # RPDO timeout (deadline of the event timer 0x1400:5)
ERR_REG_GENERIC, ERR_REG_COMM = 0x01, 0x10  # error register 0x1001 bits

# the states in which the power stage is on (the drive controls the motor: the holding brake is released); in every
# other state the brake is engaged (CiA 402 drives switch their brake output with the power stage)
POWERED = ("OPERATION ENABLED", "QUICK STOP ACTIVE")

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

    Protection against a dead controller, all timed on the device's own clock, the ``t`` of :meth:`tick` (the
    simulated robot's time; lockstep-deterministic):

    * 0x1016:1 consumer heartbeat time ``(producer node << 16) | ms``: monitoring starts with the first heartbeat
      of that node; a heartbeat older than the time at a tick is a communication error (EMCY 0x8130);
    * 0x1400+k:5 RPDO event timer (ms) = deadline: monitoring starts with the first RPDO; none for that long is a
      communication error (EMCY 0x8250);
    * a communication error applies 0x6007 (abort connection option: 0 none, 1 fault, 2 disable voltage, 3 quick
      stop) and 0x1029:1 (0 to pre-operational if operational, 1 no change, 2 stopped); the monitor then waits
      for the next heartbeat / RPDO;
    * quick stop (0x6007 = 3 or controlword) follows 0x605A: 0 power stage off at once (SWITCH ON DISABLED);
      1/5 slow-down ramp (the torque to zero at the torque slope 0x6087, per mille of rated per s); 2/6 (3, 4,
      7, 8 likewise) quick-stop ramp (the torque to zero over ``quick_stop_time``); then 1-4 go to SWITCH ON
      DISABLED, 5-8 stay in QUICK STOP ACTIVE (power stage on, zero torque: in torque mode nothing holds a load
      there) and may be re-enabled with "enable operation";
    * a tick that comes more than half a timeout after the previous one (this device was itself descheduled)
      judges no timeout: the frames queued for it meanwhile are handed to it before the next tick judges.

    :attr:`brake_engaged` (the power stage off: every state but OPERATION ENABLED and QUICK STOP ACTIVE) and
    :attr:`torque_enabled` (following the target torque: OPERATION ENABLED in mode 10) are what the plant reads.
    """

    SDO_LOG_MAX = 1024

    def __init__(
        self,
        node: int,
        gear_ratio: float = 1.0,
        winding_sign: int = 1,
        rated_torque: float = 1.0,
        vel_counts_per_rev_s: float = 1000.0,
        pos_counts_per_rev: float = 65536.0,
        quick_stop_time: float = 0.01,
    ):
        self.node = node
        self.gear_ratio = float(gear_ratio)
        self.winding_sign = int(winding_sign)
        self.vel_counts = float(vel_counts_per_rev_s)
        self.pos_counts = float(pos_counts_per_rev)
        self.nmt = NMT_BOOT
        self.state = "SWITCH ON DISABLED"
        self.omega = 0.0  # pulley rad/s (plant)
        self.angle = 0.0  # pulley rad (plant)
        self.sync_count = 0
        self.rpdo_count = 0
        # ("w"/"r", index, sub, value): the last SDO_LOG_MAX transfers (a master polling SDOs for hours is
        # still bounded)
        self.sdo_log: deque[tuple[str, int, int, int]] = deque(maxlen=self.SDO_LOG_MAX)
        self._rated0 = rated_torque
        self._last_hb = -math.inf
        self.quick_stop_time = float(quick_stop_time)
        self._now = 0.0  # the device's clock: t of the last tick
        self._last_tick = None
        # (t, EMCY code, reaction) of every communication error (heartbeat / RPDO deadline) this device reacted to
        self.comm_errors: list[tuple[float, int, str]] = []
        self.heartbeats_seen = 0
        self._reset_od()

    # ---- object dictionary ---------------------------------------------------------------------------------
    def _reset_od(self) -> None:
        n = self.node
        od: dict[tuple[int, int], list] = {}  # (index, sub) -> [type, value, writable]

        def add(index, sub, typ, value, rw=True):
            od[(index, sub)] = [typ, value, rw]

        add(0x1000, 0, "u32", 0x00020192, False)  # device type: 402 drive
        add(0x1001, 0, "u8", 0, False)  # error register
        add(0x1006, 0, "u32", 0)  # communication cycle period, us (stored)
        add(0x1016, 0, "u8", 1, False)  # consumer heartbeat time: one entry
        add(0x1016, 1, "u32", 0)  # (producer node << 16) | ms; 0 = off
        add(0x1017, 0, "u16", 0)  # producer heartbeat time, ms
        add(0x1029, 0, "u8", 1, False)  # error behaviour
        add(0x1029, 1, "u8", 0)  # communication error: 0 pre-op, 1 none, 2 stopped
        for k in range(4):  # RPDO1..4 / TPDO1..4, CiA 301 defaults
            add(0x1400 + k, 0, "u8", 5, False)
            add(0x1400 + k, 1, "u32", (0x200 + 0x100 * k + n) | (0 if k == 0 else 0x80000000))
            add(0x1400 + k, 2, "u8", 0xFF)
            add(0x1400 + k, 5, "u16", 0)  # event timer = RPDO deadline, ms; 0 = off
            add(0x1600 + k, 0, "u8", 0)
            add(0x1800 + k, 0, "u8", 5, False)
            # bit 30: no RTR on this PDO (as many drives report it; the controller keeps the bit)
            add(0x1800 + k, 1, "u32", (0x180 + 0x100 * k + n) | 0x40000000 | (0 if k == 0 else 0x80000000))
            add(0x1800 + k, 2, "u8", 0xFF)
            add(0x1A00 + k, 0, "u8", 0)
            for s in range(1, 9):
                add(0x1600 + k, s, "u32", 0)
                add(0x1A00 + k, s, "u32", 0)
        add(0x1600, 0, "u8", 1)
        add(0x1600, 1, "u32", 0x60400010)  # default RPDO1: controlword only
        add(0x1A00, 0, "u8", 1)
        add(0x1A00, 1, "u32", 0x60410010)  # default TPDO1: statusword only
        add(0x603F, 0, "u16", 0, False)  # error code
        add(0x6040, 0, "u16", 0)  # controlword
        add(0x6041, 0, "u16", SW[self.state], False)  # statusword
        add(0x6007, 0, "i16", 1)  # abort connection option code (402 default: fault)
        add(0x605A, 0, "i16", 2)  # quick stop option code
        add(0x6060, 0, "i8", 0)  # modes of operation
        add(0x6061, 0, "i8", 0, False)  # modes of operation display
        add(0x6064, 0, "i32", 0, False)  # position actual value
        add(0x606C, 0, "i32", 0, False)  # velocity actual value
        add(0x6071, 0, "i16", 0)  # target torque, 0.1 % rated
        add(0x6072, 0, "u16", 3000)  # max torque, 0.1 % rated
        add(0x6076, 0, "u32", round(self._rated0 * 1000))  # motor rated torque, mN m
        add(0x6077, 0, "i16", 0, False)  # torque actual value
        add(0x6087, 0, "u32", 10000)  # torque slope, per mille of rated per s
        add(0x60C2, 0, "u8", 2, False)  # interpolation time period (stored)
        add(0x60C2, 1, "u8", 1)  # value
        add(0x60C2, 2, "i8", -3)  # index: value * 10^index s
        self.od = od
        # the entries the SYNC path reads and writes every cycle (SDO writes and _set change entry[1] in place,
        # so these stay the object dictionary's own until the next reset)
        self._e_mode_disp, self._e_target, self._e_max_tq, self._e_rated = (
            od[(0x6061, 0)],
            od[(0x6071, 0)],
            od[(0x6072, 0)],
            od[(0x6076, 0)],
        )
        self._e_vel, self._e_pos, self._e_tq, self._e_sw = (
            od[(0x606C, 0)],
            od[(0x6064, 0)],
            od[(0x6077, 0)],
            od[(0x6041, 0)],
        )
        self._e_hb_producer = od[(0x1017, 0)]  # and these every tick
        self._e_rpdo_timer = [od[(0x1400 + k, 5)] for k in range(4)]
        self._latched: dict[int, bytes] = {}
        # mapping index -> (struct.Struct, [(index, sub)]) (_compiled); "rx", "tx": the RPDO and TPDO plans
        self._pdo_cache: dict = {}
        # heartbeat consumer (0x1016:1): the producer's COB-ID (-1: off), timeout (s), time of the last heartbeat
        # on the device's clock (None: not monitoring)
        self._hbc_cob, self._hbc_time, self._hbc_last = -1, 0.0, None
        self._hbc_seen = False  # a heartbeat came since the last tick
        self._rpdo_last: dict[int, float] = {}  # RPDO k -> time of its last frame (deadline monitoring)
        self._rpdo_seen: set[int] = set()  # RPDOs that came since the last tick
        self._qs = None  # quick-stop ramp in progress: (raw torque at entry, t0, ramp s)

    def _get(self, index: int, sub: int = 0) -> int:
        return self.od[(index, sub)][1]

    def _set(self, index: int, sub: int, value: int) -> None:
        self.od[(index, sub)][1] = value

    # ---- physical quantities -------------------------------------------------------------------------------
    @property
    def rated_torque(self) -> float:
        """Motor rated torque (N m) from 0x6076."""
        return self._e_rated[1] / 1000.0

    def _raw_torque(self) -> float:
        """Applied torque now in 0.1 % of rated (the clamped target; the ramp in a quick stop)."""
        st = self.state
        if st == "OPERATION ENABLED":
            if self._e_mode_disp[1] != 10:
                return 0.0
            lim = self._e_max_tq[1]
            return max(-lim, min(lim, self._e_target[1]))
        if st == "QUICK STOP ACTIVE" and self._qs is not None:
            raw0, t0, ramp = self._qs
            if ramp <= 0.0:
                return 0.0
            return raw0 * max(0.0, 1.0 - (self._now - t0) / ramp)
        return 0.0

    @property
    def motor_torque(self) -> float:
        """Torque the drive applies now, motor side, in its own sign convention (N m)."""
        raw = self._raw_torque()
        return raw * (self._e_rated[1] / 1000.0) / 1000.0 if raw else 0.0

    @property
    def brake_engaged(self) -> bool:
        """The holding brake holds: the power stage is off (every state but OPERATION ENABLED and QUICK STOP
        ACTIVE)."""
        return self.state not in POWERED

    @property
    def torque_enabled(self) -> bool:
        """The drive follows the target torque (OPERATION ENABLED in cyclic synchronous torque, mode 10)."""
        return self.state == "OPERATION ENABLED" and self._e_mode_disp[1] == 10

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
        return [classic_frame(0x700 + self.node, b"\x00")]

    def inject_fault(self, code: int = 0x2310) -> list[can.Message]:
        """Enter FAULT (e.g. 0x2310 continuous over-current) and emit the EMCY frame."""
        self.state = "FAULT"
        self._set(0x603F, 0, code)
        self._set(0x1001, 0, 0x01)
        self._update_actuals()
        return [classic_frame(0x080 + self.node, struct.pack("<HB5x", code, 0x01))]

    def on_frame(self, msg: can.Message) -> list[can.Message]:
        if msg.is_error_frame or msg.is_extended_id:
            return []
        cid = msg.arbitration_id
        if cid == 0x000:
            return self._on_nmt(bytes(msg.data))
        if cid == self._hbc_cob:
            if not msg.is_remote_frame and len(msg.data) >= 1:
                self._hbc_seen = True  # stamped by the next tick, on the device's clock
                self.heartbeats_seen += 1
            return []
        if cid == 0x080 and self.nmt == NMT_OPERATIONAL:
            return self._on_sync()
        if cid == 0x600 + self.node and self.nmt in (NMT_PREOP, NMT_OPERATIONAL):
            return self._on_sdo(bytes(msg.data))
        if self.nmt == NMT_OPERATIONAL and not msg.is_remote_frame:
            k = self._rpdo_plan().get(cid)
            if k is not None:
                self._latched[k] = bytes(msg.data)
                self.rpdo_count += 1
                self._rpdo_seen.add(k)  # stamped by the next tick
                if self._get(0x1400 + k, 2) >= 0xFE:  # asynchronous RPDO: apply now
                    self._apply_rpdo(k)
        return []

    def _rpdo_plan(self) -> dict[int, int]:
        """{11-bit COB-ID: RPDO k} of the valid RPDOs (the lowest k where two share an id), cached like
        :meth:`_compiled` until an SDO write to a PDO object."""
        plan = self._pdo_cache.get("rx")
        if plan is None:
            plan = {}
            for k in range(4):
                cob = self._get(0x1400 + k, 1)
                if not cob & 0x80000000:
                    plan.setdefault(cob & 0x7FF, k)
            self._pdo_cache["rx"] = plan
        return plan

    def tick(self, t: float) -> list[can.Message]:
        """One step of the device's clock to ``t`` (s): the end of a quick-stop ramp, the heartbeat consumer and
        RPDO deadlines (their EMCY and reaction), and the heartbeat (0x700+node) when due by 0x1017."""
        last = self._last_tick
        self._last_tick = self._now = t
        out = None
        if self._qs is not None and self.state == "QUICK STOP ACTIVE" and t - self._qs[1] >= self._qs[2] - 1e-12:
            self._quick_stop_done()
        # frames that came since the last tick count from this tick (monitoring starts with the first one)
        if self._hbc_seen:
            self._hbc_seen = False
            if self._hbc_cob >= 0:
                self._hbc_last = t
        rpdo_last = self._rpdo_last
        if self._rpdo_seen:
            for k in self._rpdo_seen:
                rpdo_last[k] = t
            self._rpdo_seen.clear()
        # a tick more than half a timeout after the previous one follows a stall of this device: frames queued
        # for it meanwhile are not handed to it yet, so it judges no timeout now (the next tick does)
        gap = math.inf if last is None else t - last
        hb = self._hbc_last
        if hb is not None and t - hb > self._hbc_time and gap <= 0.5 * self._hbc_time:
            self._hbc_last = None  # monitoring again from the next heartbeat
            out = self._comm_error(EMCY_HEARTBEAT)
        if rpdo_last:
            timers = self._e_rpdo_timer
            for k, last_rx in rpdo_last.items():
                dl = timers[k][1] * 1e-3
                if dl > 0.0 and t - last_rx > dl and gap <= 0.5 * dl:
                    del rpdo_last[k]
                    out = (out or []) + self._comm_error(EMCY_RPDO_TIMEOUT)
                    break  # (one per tick; the dict changed)
        ms = self._e_hb_producer[1]
        if ms > 0 and self.nmt != NMT_BOOT and t - self._last_hb >= ms * 1e-3 - 1e-9:
            self._last_hb = t
            out = (out or []) + [classic_frame(0x700 + self.node, bytes([self.nmt]))]
        return out or []

    # ---- communication errors (heartbeat consumer, RPDO deadline) ------------------------------------------
    def _comm_error(self, code: int) -> list[can.Message]:
        """A communication error: EMCY ``code``, the 0x6007 reaction, then the 0x1029:1 NMT behaviour."""
        reg = self._get(0x1001) | ERR_REG_GENERIC | ERR_REG_COMM
        self._set(0x1001, 0, reg)
        out = [] if self.nmt == NMT_STOPPED else [classic_frame(0x080 + self.node, struct.pack("<HB5x", code, reg))]
        option = self._get(0x6007)
        reaction = {0: "none", 1: "fault", 2: "disable voltage", 3: "quick stop"}.get(option, "none")
        if self.state in ("FAULT", "FAULT REACTION ACTIVE"):
            pass  # already off: FAULT is left only by a fault reset
        elif option == 1:
            self.state = "FAULT"
            self._qs = None
            self._set(0x603F, 0, code)
        elif option == 2:
            self.state = "SWITCH ON DISABLED"
            self._qs = None
        elif option == 3:
            self._quick_stop()
        self._set(0x6041, 0, SW[self.state])
        behaviour = self._get(0x1029, 1)
        if behaviour == 0 and self.nmt == NMT_OPERATIONAL:
            self._set_nmt(NMT_PREOP)
        elif behaviour == 2:
            self._set_nmt(NMT_STOPPED)
        self.comm_errors.append((self._now, code, reaction))
        return out

    def _set_nmt(self, state: int) -> None:
        self.nmt = state
        if state != NMT_OPERATIONAL:
            self._rpdo_last.clear()  # no PDOs outside operational: the deadlines restart with the next RPDO
            self._rpdo_seen.clear()
            self._latched.clear()

    # ---- quick stop (0x605A) -------------------------------------------------------------------------------
    def _quick_stop(self) -> None:
        """Quick stop from the present state: from OPERATION ENABLED the 0x605A reaction, from any other state
        with the power stage on (or about to be) SWITCH ON DISABLED."""
        st = self.state
        if st == "QUICK STOP ACTIVE" or st in ("FAULT", "FAULT REACTION ACTIVE"):
            return
        if st != "OPERATION ENABLED":
            self.state = "SWITCH ON DISABLED"
            return
        option = self._get(0x605A)
        if option == 0:  # disable drive function: power stage off at once
            self.state = "SWITCH ON DISABLED"
            return
        raw0 = self._raw_torque()
        if option in (1, 5):  # slow-down ramp at the torque slope 0x6087
            slope = self._get(0x6087)
            ramp = abs(raw0) / slope if slope > 0 else 0.0
        else:  # quick-stop ramp (2, 6; current/voltage limit 3, 4, 7, 8)
            ramp = self.quick_stop_time
        self._qs = (raw0, self._now, ramp)
        self.state = "QUICK STOP ACTIVE"
        if ramp <= 0.0:
            self._quick_stop_done()

    def _quick_stop_done(self) -> None:
        """End of the quick-stop ramp: options 1-4 switch the power stage off (SWITCH ON DISABLED, the brake
        engages), 5-8 stay in QUICK STOP ACTIVE at zero torque."""
        self._qs = None  # (zero torque from here on: _raw_torque)
        if self._get(0x605A) <= 4:
            self.state = "SWITCH ON DISABLED"
        self._set(0x6041, 0, SW[self.state])

    # ---- NMT -----------------------------------------------------------------------------------------------
    def _on_nmt(self, data: bytes) -> list[can.Message]:
        if len(data) != 2 or data[1] not in (0, self.node):
            return []
        cmd = data[0]
        if cmd == 0x01:
            self._set_nmt(NMT_OPERATIONAL)
        elif cmd == 0x02:
            self._set_nmt(NMT_STOPPED)
        elif cmd == 0x80:
            self._set_nmt(NMT_PREOP)
        elif cmd in (0x81, 0x82):
            return self.boot()
        return []

    # ---- SDO (expedited only; all objects here are <= 4 bytes) ---------------------------------------------
    def _abort(self, index: int, sub: int, code: int) -> list[can.Message]:
        return [classic_frame(0x580 + self.node, struct.pack("<BHBI", 0x80, index, sub, code))]

    def _on_sdo(self, data: bytes) -> list[can.Message]:
        if len(data) != 8:
            return []
        ccs = data[0] >> 5
        index, sub = struct.unpack_from("<HB", data, 1)
        if ccs == 4:  # abort from the client
            return []
        entry = self.od.get((index, sub))
        if entry is None:
            code = ABORT_NO_SUBINDEX if any(i == index for i, _ in self.od) else ABORT_NO_OBJECT
            return self._abort(index, sub, code)
        typ, value, rw = entry
        fmt = _FMT[typ]
        size = struct.calcsize(fmt)
        if ccs == 2:  # initiate upload
            self.sdo_log.append(("r", index, sub, value))
            if index == 0x6041:
                self._update_actuals()
                value = entry[1]
            payload = struct.pack(fmt, value).ljust(4, b"\x00")
            return [
                classic_frame(0x580 + self.node, struct.pack("<BHB", 0x43 | ((4 - size) << 2), index, sub) + payload)
            ]
        if ccs == 1:  # initiate download
            if not data[0] & 0x02:  # not expedited: we do not do segmented transfers
                return self._abort(index, sub, ABORT_COMMAND)
            n = 4 - ((data[0] >> 2) & 0x3) if data[0] & 0x01 else 4
            if not rw:
                return self._abort(index, sub, ABORT_READ_ONLY)
            if n != size:
                return self._abort(index, sub, ABORT_LENGTH)
            new = struct.unpack(fmt, data[4 : 4 + n])[0]
            code = self._check_write(index, sub, new)
            if code:
                return self._abort(index, sub, code)
            entry[1] = new
            if 0x1400 <= index < 0x1C00:
                self._pdo_cache.clear()  # a PDO's COB-ID, type or mapping changed: recompile on the next use
            self.sdo_log.append(("w", index, sub, new))
            if index == 0x6060:
                self._set(0x6061, 0, new)  # mode switch is immediate here
            if index == 0x6040:
                self._controlword(new)
            if index == 0x1016:
                self._consumer_config()
            if 0x1400 <= index <= 0x1403 and sub == 5:
                self._rpdo_last.pop(index - 0x1400, None)  # the deadline restarts with the next RPDO
                self._rpdo_seen.discard(index - 0x1400)
            return [classic_frame(0x580 + self.node, struct.pack("<BHB4x", 0x60, index, sub))]
        return self._abort(index, sub, ABORT_COMMAND)

    def _consumer_config(self) -> None:
        """0x1016:1 written: watch that producer (monitoring starts with its first heartbeat), or nothing."""
        v = self._get(0x1016, 1)
        node, ms = (v >> 16) & 0x7F, v & 0xFFFF
        self._hbc_cob, self._hbc_time = (0x700 + node, ms / 1000.0) if node and ms else (-1, 0.0)
        self._hbc_last = None
        self._hbc_seen = False

    def _check_write(self, index: int, sub: int, value: int) -> int:
        if index == 0x6007 and not 0 <= value <= 3:
            return ABORT_VALUE_RANGE
        if index == 0x605A and not 0 <= value <= 8:
            return ABORT_VALUE_RANGE
        if index == 0x1029 and not 0 <= value <= 2:
            return ABORT_VALUE_RANGE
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
            if (
                not value & 0x80000000
                and value & 0x7FF != self._get(index, 1) & 0x7FF
                and not self._get(index, 1) & 0x80000000
            ):
                return ABORT_VALUE_RANGE  # change the COB-ID only while disabled
        if index == 0x6060 and value not in (0, 10):
            return ABORT_VALUE_RANGE  # this drive does cyclic synchronous torque only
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
            return  # a wrong-length RPDO is ignored (CiA 301 would emit EMCY 0x8210)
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
        plan = self._pdo_cache.get("tx")
        if plan is None:
            # (COB-ID, transmission type, Struct, the mapped entries) of the valid synchronous TPDOs; the entries
            # are the object dictionary's own lists, whose values change in place
            plan = []
            od = self.od
            for k in range(4):
                cob = od[(0x1800 + k, 1)][1]
                ttype = od[(0x1800 + k, 2)][1]
                if cob & 0x80000000 or not 1 <= ttype <= 240:
                    continue
                st, keys = self._compiled(0x1A00 + k)
                plan.append((cob & 0x7FF, ttype, st.pack, [od[key] for key in keys]))
            self._pdo_cache["tx"] = plan
        n = self.sync_count
        return [classic_frame(cob, pack(*[e[1] for e in ent])) for cob, ttype, pack, ent in plan if not n % ttype]

    # ---- 402 state machine ---------------------------------------------------------------------------------
    def _controlword(self, cw: int) -> None:
        st = self.state
        prev = getattr(self, "_prev_cw", 0)
        self._prev_cw = cw
        if st == "FAULT":
            if cw & 0x80 and not prev & 0x80:  # rising edge of fault reset
                self.state = "SWITCH ON DISABLED"
                self._set(0x603F, 0, 0)
                self._set(0x1001, 0, 0)
            return
        if cw & 0x80:
            return
        if cw & 0x02 == 0:  # disable voltage
            self.state = "SWITCH ON DISABLED"
            self._qs = None
        elif cw & 0x06 == 0x02:  # quick stop (bit 2 low)
            self._quick_stop()
        elif st == "QUICK STOP ACTIVE":
            # only "enable operation" leaves it, and only with 0x605A = 5..8 (the drive stays in quick stop)
            if cw & 0x0F == 0x0F and self._get(0x605A) >= 5:
                self.state = "OPERATION ENABLED"
                self._qs = None
        elif cw & 0x07 == 0x06:  # shutdown
            if st in ("SWITCH ON DISABLED", "SWITCHED ON", "OPERATION ENABLED", "READY TO SWITCH ON"):
                self.state = "READY TO SWITCH ON"
        elif cw & 0x0F == 0x07:  # switch on / disable operation
            if st in ("READY TO SWITCH ON", "OPERATION ENABLED", "SWITCHED ON"):
                self.state = "SWITCHED ON"
        elif cw & 0x0F == 0x0F:  # enable operation
            if st in ("SWITCHED ON", "OPERATION ENABLED"):
                self.state = "OPERATION ENABLED"
        self._set(0x6041, 0, SW[self.state])


def _wrap32(v: int) -> int:
    return (v + 2**31) % 2**32 - 2**31


# =============================================================================================================
# ODrive axis (CANSimple)
# =============================================================================================================


class ODriveAxisDevice:
    """An emulated ODrive axis at ``node`` (CANSimple, ``can_id = node << 5 | cmd``), firmware ``firmware``
    ((major, minor, revision); 0.6 and 0.5 frame layouts, drivers/odrive.py).

    Accepts Set_Axis_State (1 idle, 8 closed loop: refused with an error latched when the axis has an error),
    Set_Controller_Mode, Set_Input_Torque (applied in closed loop with torque control), Clear_Errors, Estop
    (disarm + ``estop_error`` latched), RTR requests for Heartbeat / Get_Error / Get_Encoder_Estimates, and on
    0.6 Get_Version (RTR) and RxSdo reads/writes of the watchdog endpoints ``endpoints = (enable_watchdog id,
    watchdog_timeout id)`` (answered by TxSdo; other endpoints are ignored, as the firmware ignores ids it does
    not know).
    :meth:`tick` emits Get_Encoder_Estimates every ``encoder_ms`` and Heartbeat every ``heartbeat_ms``, and runs
    the axis watchdog: with ``enable_watchdog``, an axis in closed loop that has had no input frame
    (Set_Input_Torque/Vel/Pos) for ``watchdog_timeout`` s of the tick clock goes IDLE with
    WATCHDOG_TIMER_EXPIRED (a heartbeat says so at once). ``brake_engaged``: the mechanical brake output (0.6
    ``mechanical_brake``), engaged unless the axis is in closed loop.
    """

    ERROR_INVALID_STATE = 0x00000001
    ERROR_WATCHDOG_TIMER_EXPIRED = 0x00000800  # 0.5 and 0.6
    ESTOP_ERROR = 0x00004000  # firmware 0.5 AXIS_ERROR_ESTOP_REQUESTED (0.6 numbers differ; both are non-zero)
    INPUT_CMDS = (0x0C, 0x0D, 0x0E)  # Set_Input_Pos, Set_Input_Vel, Set_Input_Torque

    def __init__(
        self,
        node: int,
        gear_ratio: float = 1.0,
        winding_sign: int = 1,
        encoder_ms: int = 1,
        heartbeat_ms: int = 100,
        torque_limit: float = math.inf,
        firmware=(0, 6, 9),
        enable_watchdog: bool = False,
        watchdog_timeout: float = 0.0,
        endpoints=None,
    ):
        self.node = node
        self.gear_ratio = float(gear_ratio)
        self.winding_sign = int(winding_sign)
        self.encoder_ms = encoder_ms
        self.heartbeat_ms = heartbeat_ms
        self.torque_limit = torque_limit
        self.firmware = tuple(int(v) for v in firmware)
        self.fw05 = self.firmware[:2] < (0, 6)
        self.enable_watchdog = bool(enable_watchdog)
        self.watchdog_timeout = float(watchdog_timeout)
        self.endpoints = None if endpoints is None else (int(endpoints[0]), int(endpoints[1]))
        self.axis_state = 1
        self.axis_error = 0
        self.disarm_reason = 0
        self.control_mode = 3  # position control, as shipped
        self.input_mode = 1
        self.input_torque = 0.0  # motor side, N m
        self.omega = 0.0
        self.angle = 0.0
        self.torque_frames = 0
        self.now = 0.0  # the tick clock (s)
        self._fed = 0.0  # tick-clock time of the last watchdog feed
        self._last_enc = -math.inf
        self._last_hb = -math.inf

    def _id(self, cmd: int) -> int:
        return (self.node << 5) | cmd

    @property
    def brake_engaged(self) -> bool:
        return self.axis_state != 8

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
        if self.fw05:
            return classic_frame(self._id(0x01), struct.pack("<IBBBB", self.axis_error, self.axis_state, 0, 0, 0))
        return classic_frame(self._id(0x01), struct.pack("<IBBBx", self.axis_error, self.axis_state, 0, 0))

    def _encoder(self) -> can.Message:
        pos = self.winding_sign * self.angle * self.gear_ratio / (2 * math.pi)
        vel = self.winding_sign * self.omega * self.gear_ratio / (2 * math.pi)
        return classic_frame(self._id(0x09), struct.pack("<ff", pos, vel))

    def _on_sdo(self, data: bytes) -> list[can.Message]:
        if self.fw05 or self.endpoints is None or len(data) < 8:
            return []
        op, ep, _r, value = struct.unpack_from("<BHB4s", data)
        if ep not in self.endpoints:
            return []
        if op == 1:  # write
            if ep == self.endpoints[0]:
                self.enable_watchdog = value[0] != 0
            else:
                self.watchdog_timeout = struct.unpack("<f", value)[0]
            return []
        if op != 0:
            return []
        if ep == self.endpoints[0]:
            out = bytes([1 if self.enable_watchdog else 0, 0, 0, 0])
        else:
            out = struct.pack("<f", self.watchdog_timeout)
        return [classic_frame(self._id(0x05), struct.pack("<BHB4s", 0, ep, 0, out))]

    def on_frame(self, msg: can.Message) -> list[can.Message]:
        if msg.is_error_frame or msg.is_extended_id or msg.arbitration_id >> 5 != self.node:
            return []
        cmd = msg.arbitration_id & 0x1F
        data = bytes(msg.data)
        if msg.is_remote_frame:
            if cmd == 0x00 and not self.fw05:
                return [classic_frame(self._id(0x00), bytes([2, 3, 6, 0, *self.firmware[:3], 0]))]
            if cmd == 0x01:
                return [self._heartbeat()]
            if cmd == 0x03:
                if self.fw05:
                    return [classic_frame(self._id(0x03), struct.pack("<Q", 0))]
                return [classic_frame(self._id(0x03), struct.pack("<II", self.axis_error, self.disarm_reason))]
            if cmd == 0x09:
                return [self._encoder()]
            return []
        if cmd in self.INPUT_CMDS:
            self._fed = self.now
        if cmd == 0x0E and len(data) >= 4:
            self.input_torque = struct.unpack_from("<f", data)[0]
            self.torque_frames += 1
        elif cmd == 0x07 and len(data) >= 4:
            req = struct.unpack_from("<I", data)[0]
            if req == 8:
                if self.axis_error:
                    self.axis_error |= self.ERROR_INVALID_STATE
                else:
                    if self.axis_state != 8:
                        self._fed = self.now  # the watchdog starts counting in closed loop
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
        elif cmd == 0x04:
            return self._on_sdo(data)
        return []

    def tick(self, t: float) -> list[can.Message]:
        self.now = t
        out = []
        if (
            self.enable_watchdog
            and self.axis_state == 8
            and self.watchdog_timeout > 0
            and t - self._fed > self.watchdog_timeout + 1e-9
        ):
            out.extend(self.inject_error(self.ERROR_WATCHDOG_TIMER_EXPIRED))
            self._last_hb = t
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

    Per cell, the inverse of the controller's ``tension = gain * (scale * raw + dbc_offset) + offset``:
    ``raw = round(((tension - offset) / gain - dbc_offset) / scale)``, saturated to the signal's range, with
    ``scale`` (factor), ``dbc_offset``, length, signedness and byte order from the DBC's signal.  The frame layout
    is read from the DBC with cantools once, at construction; frames are packed with a precompiled ``struct``
    (one byte order per message; multiplexed, float, value-table and non-byte-aligned signals are refused with a
    ``ValueError``).  Noise is the caller's business (add it to the tensions).  ``rate_hz`` sets the
    :meth:`tick` period.
    """

    def __init__(
        self,
        dbc_path: str,
        messages: Sequence[str],
        offset: Sequence[float],
        gain: Sequence[float],
        rate_hz: float = 1000.0,
    ):
        db = cantools.database.load_file(str(dbc_path))
        self.layout = []  # (can_id, dlc, Struct, [(cell index, lo, hi, scale, dbc_offset)])
        cell = 0
        for name in messages:
            m = db.get_message_by_name(name)
            orders = {s.byte_order for s in m.signals}
            if len(orders) > 1:
                raise ValueError(f"{dbc_path}: {name} mixes little- and big-endian signals")
            big = orders == {"big_endian"}
            fmt, pos, cells = ">" if big else "<", 0, []
            for s in sorted(m.signals, key=lambda s: s.start // 8):
                if (
                    s.start % 8 != (7 if big else 0)
                    or s.length not in (8, 16, 32)
                    or s.is_float
                    or s.choices
                    or s.is_multiplexer
                    or s.multiplexer_ids
                    or not s.scale
                ):
                    raise ValueError(f"{dbc_path}: {name}.{s.name} is not a byte-aligned, plain, scaled integer")
                fmt += "x" * (s.start // 8 - pos)
                fmt += {8: "b", 16: "h", 32: "i"}[s.length] if s.is_signed else {8: "B", 16: "H", 32: "I"}[s.length]
                pos = s.start // 8 + s.length // 8
                lo, hi = (
                    (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed else (0, (1 << s.length) - 1)
                )
                cells.append((cell, lo, hi, float(s.scale), float(s.offset)))
                cell += 1
            fmt += "x" * (m.length - pos)
            self.layout.append((m.frame_id, m.length, struct.Struct(fmt), cells))
        self.n = cell
        if len(offset) != self.n or len(gain) != self.n:
            raise ValueError(
                f"LoadCellAmp: {self.n} cells in the DBC messages, {len(offset)} offsets, {len(gain)} gains"
            )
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
        for can_id, _dlc, st, cells in self.layout:
            vals = []
            for i, lo, hi, scale, dbc_offset in cells:
                raw = round(((self.tension[i] - self.offset[i]) / self.gain[i] - dbc_offset) / scale)
                if raw < lo or raw > hi:
                    self.saturated += 1
                    raw = lo if raw < lo else hi
                vals.append(raw)
            out.append(classic_frame(can_id, st.pack(*vals)))
        return out

    def on_frame(self, msg: can.Message) -> list[can.Message]:
        return []

    def tick(self, t: float) -> list[can.Message]:
        if t - self._last >= self.period - 1e-9:
            self._last = t
            return self.frames()
        return []
