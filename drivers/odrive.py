"""ODrive CANSimple, controller side.

``can_id = node << 5 | cmd`` (11-bit ids, node 0..63).  Frames used (full table in docs/protocols.md):

=====================  ====  ===  ==========================================================  =================
message                cmd   DLC  layout (little endian)                                      rate / direction
=====================  ====  ===  ==========================================================  =================
Get_Version (0.6)      0x00  8    protocol u8, hw major/minor/variant u8, fw major/minor/     device, on RTR
                                  revision u8, unreleased u8
Heartbeat (0.6)        0x01  8    axis_error u32, axis_state u8, procedure_result u8,         device, ``heartbeat_ms``
                                  trajectory_done u8, reserved u8
Heartbeat (0.5)        0x01  8    axis_error u32, axis_state u8, motor_error_flag u8,         device, ``heartbeat_ms``
                                  encoder_error_flag u8, controller_error_flag (bit 0) and
                                  trajectory_done (bit 7) u8
Estop                  0x02  0    -                                                           controller, quick stop
Get_Error (0.6)        0x03  8    active_errors u32, disarm_reason u32                        device, on request
Get_Motor_Error (0.5)  0x03  8    motor_error u64                                             device, on request
RxSdo (0.6)            0x04  8    opcode u8 (0 read, 1 write), endpoint_id u16, reserved u8,  controller, set-up
                                  value (4 bytes)
TxSdo (0.6)            0x05  8    reserved u8, endpoint_id u16, reserved u8, value (4 bytes)  device, read reply
Set_Axis_State         0x07  8    requested_state u32 (1 idle, 8 closed loop), 4 x pad        controller, arming
Get_Encoder_Estimates  0x09  8    pos_estimate f32 (rev), vel_estimate f32 (rev/s)            device, encoder_ms (1 ms)
Set_Controller_Mode    0x0B  8    control_mode u32 (1 torque), input_mode u32 (1 passthrough) controller, set-up
Set_Input_Torque       0x0E  8    input_torque f32 (N m, motor side), 4 x pad                 controller, every cycle
Clear_Errors           0x18  1    identify u8 (0)                                             controller, arming
=====================  ====  ===  ==========================================================  =================

Positions and speeds are motor turns and turns/s; torque is the motor torque ODrive computes from its
``torque_constant``.  The encoder-estimate period is a device setting (``axis.config.can.encoder_msg_rate_ms =
1`` in firmware 0.6, ``encoder_rate_ms`` in 0.5) made once with odrivetool; the heartbeat period likewise.
The error bits differ between firmware versions: any non-zero ``axis_error`` is a fault, reported raw.

Firmware and watchdog (set-up, :meth:`ODriveDrives.setup`): every axis is asked for Get_Version (RTR); one that
answers runs 0.6 (the heartbeat and Get_Error are decoded in 0.6 layout), one that does not runs 0.5 (0.5 layout;
``[can.drives] firmware = "0.5"|"0.6"`` fixes it instead of asking). The axis watchdog is the drive-side line of
defence against a dead or frozen controller (fed by every Set_Input_Torque; on expiry the axis goes IDLE with
WATCHDOG_TIMER_EXPIRED). ``[safety] drive_watchdog = "required"`` (default): on 0.6 the driver reads
``axis0.config.enable_watchdog`` and ``axis0.config.watchdog_timeout`` through RxSdo/TxSdo (endpoint ids of the
firmware's flat_endpoints.json, ``[can.drives] watchdog_endpoints = [enable_id, timeout_id]``) and refuses an axis
whose watchdog is off or whose timeout does not fit the loop (more than 2 periods, at most ``[safety]
drive_watchdog_timeout``, default 0.1 s); on 0.5 (no parameter access over CAN) or without the endpoint ids it
refuses, naming the odrivetool settings. ``"off"`` skips the check with a warning at every start.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections.abc import Mapping, Sequence

import can
import numpy as np

from cdpr_rt.errors import ConfigError, RigError
from drivers.drive import DriveGroup, axis_configs, control_rate
from drivers.frames import frame
from drivers.monitor import DeviceMonitor

log = logging.getLogger("drivers.odrive")

CMD_GET_VERSION = 0x00
CMD_HEARTBEAT = 0x01
CMD_ESTOP = 0x02
CMD_GET_ERROR = 0x03
CMD_RX_SDO = 0x04
CMD_TX_SDO = 0x05
CMD_SET_AXIS_STATE = 0x07
CMD_GET_ENCODER_ESTIMATES = 0x09
CMD_SET_CONTROLLER_MODE = 0x0B
CMD_SET_INPUT_TORQUE = 0x0E
CMD_CLEAR_ERRORS = 0x18

AXIS_STATE_IDLE = 1
AXIS_STATE_CLOSED_LOOP = 8
CONTROL_MODE_TORQUE = 1
INPUT_MODE_PASSTHROUGH = 1

AXIS_STATES = {
    0: "UNDEFINED",
    1: "IDLE",
    2: "STARTUP_SEQUENCE",
    3: "FULL_CALIBRATION_SEQUENCE",
    4: "MOTOR_CALIBRATION",
    6: "ENCODER_INDEX_SEARCH",
    7: "ENCODER_OFFSET_CALIBRATION",
    8: "CLOSED_LOOP_CONTROL",
    9: "LOCKIN_SPIN",
    10: "ENCODER_DIR_FIND",
    11: "HOMING",
    12: "ENCODER_HALL_POLARITY_CALIBRATION",
    13: "ENCODER_HALL_PHASE_CALIBRATION",
}

HEARTBEAT = struct.Struct("<IBBBx")  # 0.6
HEARTBEAT_05 = struct.Struct("<IBBBB")  # 0.5: axis_error, axis_state, motor/encoder/controller flags
VERSION = struct.Struct("<8B")
SDO = struct.Struct("<BHB4s")  # RxSdo: opcode, endpoint, reserved, value; TxSdo: reserved, ...
SDO_READ, SDO_WRITE = 0, 1
GET_MOTOR_ERROR_05 = struct.Struct("<Q")
AXIS_ERROR_WATCHDOG_TIMER_EXPIRED = 0x00000800  # 0.5 and 0.6
ODRIVETOOL_WATCHDOG = (
    "odrv0.axis0.config.enable_watchdog = True; odrv0.axis0.config.watchdog_timeout = {t:g}; odrv0.save_configuration()"
)
ENCODER = struct.Struct("<ff")
GET_ERROR = struct.Struct("<II")
TORQUE = struct.Struct("<f4x")
AXIS_STATE = struct.Struct("<I4x")
CONTROLLER_MODE = struct.Struct("<II")


def can_id(node: int, cmd: int) -> int:
    return (node << 5) | cmd


def odrive_options(drives_cfg: Mapping) -> dict:
    out = {}
    for key, default in (("encoder_ms", 1), ("heartbeat_ms", 100)):
        v = drives_cfg.get(key, default)
        if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= 10000:
            raise ConfigError(
                f"[can.drives].{key} must be an integer number of ms in 1..10000, got {v!r}", key=f"can.drives.{key}"
            )
        out[key] = v
    r = drives_cfg.get("retry_s", 0.05)
    if not isinstance(r, (int, float)) or isinstance(r, bool) or not r > 0:
        raise ConfigError(f"[can.drives].retry_s must be > 0, got {r!r}", key="can.drives.retry_s")
    out["retry_s"] = float(r)
    fw = drives_cfg.get("firmware", "auto")
    if fw not in ("auto", "0.5", "0.6"):
        raise ConfigError(
            f"[can.drives].firmware must be 'auto', '0.5' or '0.6', got {fw!r}", key="can.drives.firmware"
        )
    out["firmware"] = fw
    ep = drives_cfg.get("watchdog_endpoints")
    if ep is not None and (
        not isinstance(ep, list)
        or len(ep) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) and 0 < v < 0x10000 for v in ep)
    ):
        raise ConfigError(
            f"[can.drives].watchdog_endpoints must be [enable_watchdog id, watchdog_timeout id] "
            f"(endpoint ids 1..65535 of the firmware's flat_endpoints.json), got {ep!r}",
            key="can.drives.watchdog_endpoints",
        )
    out["watchdog_endpoints"] = None if ep is None else (int(ep[0]), int(ep[1]))
    return out


def watchdog_policy(rig_cfg: Mapping) -> tuple[str, float]:
    """``[safety] drive_watchdog`` ("required" | "off", default required) and ``drive_watchdog_timeout`` (s, the
    longest acceptable drive watchdog timeout, default 0.1)."""
    sec = rig_cfg.get("safety", {}) or {}
    pol = sec.get("drive_watchdog", "required")
    if pol not in ("required", "off"):
        raise ConfigError(
            f"[safety].drive_watchdog must be 'required' or 'off', got {pol!r}", key="safety.drive_watchdog"
        )
    t = sec.get("drive_watchdog_timeout", 0.1)
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not 0 < t <= 10:
        raise ConfigError(
            f"[safety].drive_watchdog_timeout must be in (0, 10] s, got {t!r}", key="safety.drive_watchdog_timeout"
        )
    return pol, float(t)


def _check_nodes(axes) -> None:
    for a in axes:
        if a.node > 63:
            raise ConfigError(
                f"[can.drives].nodes: ODrive node ids are 0..63 (6 bits), got {a.node}", key="can.drives.nodes"
            )


def frame_plan(rig_cfg: Mapping) -> list[tuple[str, str, int, int, float]]:
    """Cyclic frames of an ODrive rig for the bus budget: ``[(bus, name, can_id, dlc, rate_hz)]``."""
    axes = axis_configs(rig_cfg)
    _check_nodes(axes)
    f = control_rate(rig_cfg)
    opt = odrive_options(rig_cfg["can"]["drives"])
    plan = []
    for a in axes:
        plan.append((a.bus, f"Set_Input_Torque axis{a.index}", can_id(a.node, CMD_SET_INPUT_TORQUE), 8, f))
        plan.append(
            (
                a.bus,
                f"Get_Encoder_Estimates axis{a.index}",
                can_id(a.node, CMD_GET_ENCODER_ESTIMATES),
                8,
                1000.0 / opt["encoder_ms"],
            )
        )
        plan.append((a.bus, f"Heartbeat axis{a.index}", can_id(a.node, CMD_HEARTBEAT), 8, 1000.0 / opt["heartbeat_ms"]))
    return plan


class ODriveDrives(DeviceMonitor, DriveGroup):
    """ODrive axes in torque control (passthrough) over CANSimple."""

    protocol = "odrive"

    def __init__(self, rig_cfg: Mapping):
        super().__init__(rig_cfg)
        _check_nodes(self.axes)
        self.opt = odrive_options(self.drives_cfg)
        self.procedure_result = np.zeros(self.n, dtype=np.int64)
        self.disarm_reason = np.zeros(self.n, dtype=np.int64)
        self.last_heartbeat = np.full(self.n, -np.inf)
        self._init_monitor()
        self._tx = []
        self._k_vel = []
        self._k_pos = []
        for a in self.axes:
            k = a.sign / a.gear_ratio  # motor N m per pulley N m
            msg = frame(can_id(a.node, CMD_SET_INPUT_TORQUE), bytearray(TORQUE.size), a.bus in self.fd_buses)
            self._tx.append((a.bus, msg, k))
            self._k_vel.append(a.sign * 2 * math.pi / a.gear_ratio)
            self._k_pos.append(a.sign * 2 * math.pi / a.gear_ratio)
            r = self._rx[a.bus]
            r[can_id(a.node, CMD_HEARTBEAT)] = (self._on_heartbeat, a.index)
            r[can_id(a.node, CMD_GET_ENCODER_ESTIMATES)] = (self._on_encoder, a.index)
            r[can_id(a.node, CMD_GET_ERROR)] = (self._on_error, a.index)
            r[can_id(a.node, CMD_GET_VERSION)] = (self._on_version, a.index)
            r[can_id(a.node, CMD_TX_SDO)] = (self._on_tx_sdo, a.index)
        self.watchdog, self.watchdog_timeout = watchdog_policy(rig_cfg)
        self.firmware: list = [None] * self.n  # (major, minor, revision) per axis, once known
        self._fw05 = [self.opt["firmware"] == "0.5"] * self.n
        self._sdo: list[dict] = [{} for _ in range(self.n)]  # endpoint id -> raw 4 value bytes
        self.trajectory_done = np.zeros(self.n, dtype=bool)
        self._frames = [(b, m) for b, m, _ in self._tx]
        self._pack = TORQUE.pack_into
        self._last_request = [-math.inf] * self.n
        self._cleared = [False] * self.n

    # ---- receive -------------------------------------------------------------------------------------------
    def _on_version(self, i: int, data, t: float) -> None:
        if len(data) != 8:
            self.counters["bad_dlc"] += 1
            return
        v = VERSION.unpack_from(data)
        self.firmware[i] = (v[4], v[5], v[6])
        self._fw05[i] = (v[4], v[5]) < (0, 6)

    def _on_tx_sdo(self, i: int, data, t: float) -> None:
        if len(data) != 8:
            self.counters["bad_dlc"] += 1
            return
        _r, ep, _r2, value = SDO.unpack_from(data)
        self._sdo[i][ep] = value

    def _on_heartbeat(self, i: int, data, t: float) -> None:
        if len(data) < 5:  # 0.5 and 0.6 firmware both send 8; the fields we read are in the first 5
            self.counters["bad_dlc"] += 1
            return
        if len(data) < 8:
            err, state = struct.unpack_from("<IB", data)
            proc, traj = 0, 0
        elif self._fw05[i]:
            err, state, _motor, _enc, flags = HEARTBEAT_05.unpack_from(data)
            proc, traj = 0, flags >> 7
        else:
            err, state, proc, traj = HEARTBEAT.unpack_from(data)
        self.trajectory_done[i] = bool(traj)
        prev = int(self.status[i]) if math.isfinite(self.last_heartbeat[i]) else None
        self.error[i] = err
        self.status[i] = state
        self.procedure_result[i] = proc
        self.fault[i] = err != 0
        en = state == AXIS_STATE_CLOSED_LOOP and err == 0
        self.enabled[i] = en
        self.last_heartbeat[i] = t
        self._stale[i] = False
        if state != AXIS_STATE_CLOSED_LOOP and self.armed:
            self._device_event(
                i, "drive_state", state, t, f"left CLOSED_LOOP_CONTROL: {AXIS_STATES.get(state, f'state {state}')}"
            )
        elif state != prev:
            self._notice(
                i,
                t,
                f"heartbeat: axis state {AXIS_STATES.get(state, f'state {state}')}"
                + (f", axis_error 0x{err:08X}" if err else ""),
            )

    def _on_encoder(self, i: int, data, t: float) -> None:
        if len(data) != 8:
            self.counters["bad_dlc"] += 1
            return
        pos, vel = ENCODER.unpack_from(data)
        if not (math.isfinite(pos) and math.isfinite(vel)):
            self.counters["garbage"] += 1
            return
        if not abs(vel * self._k_vel[i]) <= self.max_omega:
            self.counters["implausible"] += 1
            return
        self.position[i] = pos * self._k_pos[i]
        self.omega[i] = vel * self._k_vel[i]
        self.last_rx[i] = t

    def _on_error(self, i: int, data, t: float) -> None:
        if len(data) != 8:
            self.counters["bad_dlc"] += 1
            return
        if self._fw05[i]:  # 0.5: Get_Motor_Error, the motor's error bits (u64)
            motor = GET_MOTOR_ERROR_05.unpack_from(data)[0]
            self.disarm_reason[i] = motor
            self.fault[i] = self.fault[i] or motor != 0
            return
        active, reason = GET_ERROR.unpack_from(data)
        self.error[i] = active
        self.disarm_reason[i] = reason
        self.fault[i] = active != 0

    # ---- transmit (hot path) -------------------------------------------------------------------------------
    def command_frames(self, tau_m: Sequence[float]) -> list[tuple[str, can.Message]]:
        vals = tau_m.tolist() if hasattr(tau_m, "tolist") else list(tau_m)
        pack, enabled, clamp, sent = self._pack, self.enabled, self._clamp, self.tau_sent
        for i, (_, msg, k) in enumerate(self._tx):
            v = clamp(vals[i], i) if enabled[i] else 0.0
            pack(msg.data, 0, v * k)
            sent[i] = v  # float32 rounding (~1e-7 relative) aside
        return self._frames

    # ---- arming --------------------------------------------------------------------------------------------
    def _cmd(self, buses, a, cmd: int, data: bytes) -> bool:
        msg = frame(can_id(a.node, cmd), data, a.bus in self.fd_buses)
        return self._send(buses[a.bus], msg)

    def powered(self) -> list[bool]:
        """Per axis: the last heartbeat says CLOSED_LOOP_CONTROL, or none was heard."""
        return [
            not math.isfinite(self.last_heartbeat[i]) or int(self.status[i]) == AXIS_STATE_CLOSED_LOOP
            for i in range(self.n)
        ]

    def axis_state_names(self) -> list[str]:
        out = []
        for i in range(self.n):
            if not math.isfinite(self.last_heartbeat[i]):
                out.append("NO HEARTBEAT")
                continue
            s = AXIS_STATES.get(int(self.status[i]), f"STATE {int(self.status[i])}")
            if self.error[i]:
                s += f" axis_error=0x{int(self.error[i]):08X}"
            out.append(s)
        return out

    def setup(self, buses: Mapping[str, can.BusABC], timeout: float = 2.0) -> None:
        """Blocking: torque control + passthrough on every axis, then wait for a heartbeat and an encoder
        estimate from each; raises :class:`~cdpr_rt.errors.RigError` naming the silent axes."""
        for a in self.axes:
            self._cmd(
                buses, a, CMD_SET_CONTROLLER_MODE, CONTROLLER_MODE.pack(CONTROL_MODE_TORQUE, INPUT_MODE_PASSTHROUGH)
            )
        self.last_rx[:] = -math.inf
        self.last_heartbeat[:] = -math.inf
        self._identify(buses, timeout)
        self._wait_for(
            buses,
            timeout,
            "encoder estimates (0x09) and heartbeat (0x01)",
            lambda: np.isfinite(self.last_rx) & np.isfinite(self.last_heartbeat),
        )
        self.check_watchdog(buses, timeout)

    def _identify(self, buses, timeout: float) -> None:
        """Get_Version (RTR) on every axis; an axis that answers runs 0.6+, one silent for ``timeout`` is taken
        for 0.5 (``[can.drives] firmware`` other than "auto": no question asked)."""
        fw = self.opt["firmware"]
        if fw != "auto":
            self._fw05 = [fw == "0.5"] * self.n
            return
        self.firmware = [None] * self.n
        last = [-math.inf]

        def ask():  # again every 0.1 s: a request can be lost on a busy bus
            now = time.monotonic()
            if now - last[0] < 0.1:
                return
            last[0] = now
            for a in self.axes:
                if self.firmware[a.index] is None:
                    self._send(  # a remote frame: classic on an FD bus too (CAN FD has none)
                        buses[a.bus],
                        can.Message(
                            arbitration_id=can_id(a.node, CMD_GET_VERSION),
                            is_extended_id=False,
                            is_remote_frame=True,
                            dlc=8,
                        ),
                    )

        try:
            self._wait_for(
                buses, timeout, "Get_Version (0x00)", lambda: np.array([f is not None for f in self.firmware]), poke=ask
            )
        except RigError:
            pass
        for i, f in enumerate(self.firmware):
            self._fw05[i] = f is None or f[:2] < (0, 6)

    def _sdo_read(self, buses, a, endpoint: int) -> None:
        self._sdo[a.index].pop(endpoint, None)
        self._cmd(buses, a, CMD_RX_SDO, SDO.pack(SDO_READ, endpoint, 0, b"\0\0\0\0"))

    def check_watchdog(self, buses, timeout: float = 1.0) -> None:
        """``[safety] drive_watchdog = "required"``: every axis' watchdog on, with a timeout that fits the loop
        (more than 2 control periods, at most ``drive_watchdog_timeout``), read over RxSdo/TxSdo; raises
        :class:`~cdpr_rt.errors.RigError` naming the axis and the odrivetool settings otherwise. ``"off"``:
        a warning."""
        lim = self.watchdog_timeout
        fix = ODRIVETOOL_WATCHDOG.format(t=lim)
        if self.watchdog == "off":
            log.warning(
                '[safety] drive_watchdog = "off": the ODrive axis watchdogs are not checked; a dead or '
                "frozen controller leaves the axes running its last torque unless each has (%s)",
                fix,
            )
            return
        period = 1.0 / self.rate_hz
        ep = self.opt["watchdog_endpoints"]
        old = [f"axis {a.index} (node {a.node})" for a in self.axes if self._fw05[a.index]]
        if old:
            raise RigError(
                f"odrive: cannot check the axis watchdog of {', '.join(old)}: firmware 0.5 has no "
                f"parameter access over CAN. Set it with odrivetool ({fix}) and say so with "
                f'[safety] drive_watchdog = "off", or update to firmware 0.6'
            )
        if ep is None:
            raise RigError(
                f"odrive: [can.drives].watchdog_endpoints is not set: the endpoint ids of "
                f"axis0.config.enable_watchdog and axis0.config.watchdog_timeout in the firmware's "
                f"flat_endpoints.json are needed to check the axis watchdog over CAN (odrivetool: "
                f'{fix}); [safety] drive_watchdog = "off" skips the check'
            )
        for a in self.axes:
            self._sdo_read(buses, a, ep[0])
            self._sdo_read(buses, a, ep[1])
        self._wait_for(
            buses,
            timeout,
            "TxSdo answer to the watchdog reads (RxSdo 0x04)",
            lambda: np.array([ep[0] in d and ep[1] in d for d in self._sdo]),
        )
        bad = []
        for a in self.axes:
            d = self._sdo[a.index]
            on = d[ep[0]][0] != 0
            wt = struct.unpack("<f", d[ep[1]])[0]
            if not on:
                bad.append(f"axis {a.index} (node {a.node}): watchdog off")
            elif not (math.isfinite(wt) and 2 * period < wt <= lim * (1 + 1e-6)):  # float32 on the wire
                bad.append(
                    f"axis {a.index} (node {a.node}): watchdog_timeout {wt:g} s, needs > {2 * period:g} s "
                    f"(2 control periods) and <= {lim:g} s ([safety] drive_watchdog_timeout)"
                )
        if bad:
            raise RigError("odrive: axis watchdog not fit for the loop: " + "; ".join(bad) + f". odrivetool: {fix}")

    def poll_enable(self, buses: Mapping[str, can.BusABC], t: float) -> bool:
        """Non-blocking: per axis not yet in CLOSED_LOOP_CONTROL, send Clear_Errors once if it has an error,
        and Set_Axis_State(8) at most every ``retry_s``.  Returns True when every axis is in closed loop
        without error."""
        ok = True
        retry = self.opt["retry_s"]
        for a in self.axes:
            i = a.index
            if self.enabled[i] and not self._stale[i]:
                self._cleared[i] = False
                continue
            ok = False
            if t - self._last_request[i] < retry:
                continue
            self._last_request[i] = t
            if self.error[i] and not self._cleared[i]:
                self._cmd(buses, a, CMD_CLEAR_ERRORS, b"\x00")
                self._cleared[i] = True
            self._cmd(buses, a, CMD_SET_AXIS_STATE, AXIS_STATE.pack(AXIS_STATE_CLOSED_LOOP))
        return ok

    def start_stopped_nodes(self, buses: Mapping[str, can.BusABC]) -> list[int]:
        """(CANSimple has no NMT: nothing to start.)"""
        return []

    def unreachable(self) -> list[str]:
        """Axes whose last heartbeat still says CLOSED_LOOP_CONTROL, each as a line."""
        return [
            f"{self._node_name(i)}: {s}"
            for i, s in enumerate(self.axis_state_names())
            if int(self.status[i]) == AXIS_STATE_CLOSED_LOOP or s == "NO HEARTBEAT"
        ]

    def disable(self, buses: Mapping[str, can.BusABC]) -> None:
        """Torque 0, then Set_Axis_State(IDLE) on every axis."""
        self.armed = False
        self.enabled[:] = False
        self._stale[:] = True
        self.send(buses, np.zeros(self.n))
        for a in self.axes:
            self._cmd(buses, a, CMD_SET_AXIS_STATE, AXIS_STATE.pack(AXIS_STATE_IDLE))
        self._last_request = [-math.inf] * self.n

    def quick_stop(self, buses: Mapping[str, can.BusABC]) -> None:
        """Estop (0x02) on every axis: the ODrive disarms at once and latches an ESTOP error."""
        self.armed = False
        self.enabled[:] = False
        self._stale[:] = True
        for a in self.axes:
            self._cmd(buses, a, CMD_ESTOP, b"")
        self._last_request = [-math.inf] * self.n
