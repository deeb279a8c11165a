"""ODrive CANSimple, controller side.

``can_id = node << 5 | cmd`` (11-bit ids, node 0..63).  Frames used (full table in docs/protocols.md):

=====================  ====  ===  ==========================================================  =================
message                cmd   DLC  layout (little endian)                                      rate / direction
=====================  ====  ===  ==========================================================  =================
Heartbeat              0x01  8    axis_error u32, axis_state u8, procedure_result u8,         device, ``heartbeat_ms``
                                  trajectory_done u8, reserved u8
Estop                  0x02  0    -                                                           controller, quick stop
Get_Error              0x03  8    active_errors u32, disarm_reason u32                        device, on request
Set_Axis_State         0x07  8    requested_state u32 (1 idle, 8 closed loop), 4 x pad        controller, arming
Get_Encoder_Estimates  0x09  8    pos_estimate f32 (rev), vel_estimate f32 (rev/s)            device, ``encoder_ms`` (1 ms)
Set_Controller_Mode    0x0B  8    control_mode u32 (1 torque), input_mode u32 (1 passthrough) controller, set-up
Set_Input_Torque       0x0E  8    input_torque f32 (N m, motor side), 4 x pad                 controller, every cycle
Clear_Errors           0x18  1    identify u8 (0)                                             controller, arming
=====================  ====  ===  ==========================================================  =================

Positions and speeds are motor turns and turns/s; torque is the motor torque ODrive computes from its
``torque_constant``.  The encoder-estimate period is a device setting (``axis.config.can.encoder_msg_rate_ms =
1`` in firmware 0.6, ``encoder_rate_ms`` in 0.5) made once with odrivetool; the heartbeat period likewise.
The error bits differ between firmware versions: any non-zero ``axis_error`` is a fault, reported raw.
"""
from __future__ import annotations

import math
import struct
from typing import Mapping, Sequence

import can
import numpy as np

from drivers.drive import DriveConfigError, DriveGroup, axis_configs, control_rate
from drivers.monitor import DeviceMonitor

CMD_HEARTBEAT = 0x01
CMD_ESTOP = 0x02
CMD_GET_ERROR = 0x03
CMD_SET_AXIS_STATE = 0x07
CMD_GET_ENCODER_ESTIMATES = 0x09
CMD_SET_CONTROLLER_MODE = 0x0B
CMD_SET_INPUT_TORQUE = 0x0E
CMD_CLEAR_ERRORS = 0x18

AXIS_STATE_IDLE = 1
AXIS_STATE_CLOSED_LOOP = 8
CONTROL_MODE_TORQUE = 1
INPUT_MODE_PASSTHROUGH = 1

AXIS_STATES = {0: "UNDEFINED", 1: "IDLE", 2: "STARTUP_SEQUENCE", 3: "FULL_CALIBRATION_SEQUENCE",
               4: "MOTOR_CALIBRATION", 6: "ENCODER_INDEX_SEARCH", 7: "ENCODER_OFFSET_CALIBRATION",
               8: "CLOSED_LOOP_CONTROL", 9: "LOCKIN_SPIN", 10: "ENCODER_DIR_FIND", 11: "HOMING",
               12: "ENCODER_HALL_POLARITY_CALIBRATION", 13: "ENCODER_HALL_PHASE_CALIBRATION"}

HEARTBEAT = struct.Struct("<IBBBx")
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
            raise DriveConfigError(f"[can.drives].{key} must be an integer number of ms in 1..10000, got {v!r}")
        out[key] = v
    r = drives_cfg.get("retry_s", 0.05)
    if not isinstance(r, (int, float)) or isinstance(r, bool) or not r > 0:
        raise DriveConfigError(f"[can.drives].retry_s must be > 0, got {r!r}")
    out["retry_s"] = float(r)
    return out


def _check_nodes(axes) -> None:
    for a in axes:
        if a.node > 63:
            raise DriveConfigError(f"[can.drives].nodes: ODrive node ids are 0..63 (6 bits), got {a.node}")


def frame_plan(rig_cfg: Mapping) -> list[tuple[str, str, int, int, float]]:
    """Cyclic frames of an ODrive rig for the bus budget: ``[(bus, name, can_id, dlc, rate_hz)]``."""
    axes = axis_configs(rig_cfg)
    _check_nodes(axes)
    f = control_rate(rig_cfg)
    opt = odrive_options(rig_cfg["can"]["drives"])
    plan = []
    for a in axes:
        plan.append((a.bus, f"Set_Input_Torque axis{a.index}", can_id(a.node, CMD_SET_INPUT_TORQUE), 8, f))
        plan.append((a.bus, f"Get_Encoder_Estimates axis{a.index}", can_id(a.node, CMD_GET_ENCODER_ESTIMATES), 8,
                     1000.0 / opt["encoder_ms"]))
        plan.append((a.bus, f"Heartbeat axis{a.index}", can_id(a.node, CMD_HEARTBEAT), 8,
                     1000.0 / opt["heartbeat_ms"]))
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
            msg = can.Message(arbitration_id=can_id(a.node, CMD_SET_INPUT_TORQUE), is_extended_id=False,
                              data=bytearray(TORQUE.size))
            self._tx.append((a.bus, msg, k))
            self._k_vel.append(a.sign * 2 * math.pi / a.gear_ratio)
            self._k_pos.append(a.sign * 2 * math.pi / a.gear_ratio)
            r = self._rx[a.bus]
            r[can_id(a.node, CMD_HEARTBEAT)] = (self._on_heartbeat, a.index)
            r[can_id(a.node, CMD_GET_ENCODER_ESTIMATES)] = (self._on_encoder, a.index)
            r[can_id(a.node, CMD_GET_ERROR)] = (self._on_error, a.index)
        self._frames = [(b, m) for b, m, _ in self._tx]
        self._pack = TORQUE.pack_into
        self._last_request = [-math.inf] * self.n
        self._cleared = [False] * self.n

    # ---- receive -------------------------------------------------------------------------------------------
    def _on_heartbeat(self, i: int, data, t: float) -> None:
        if len(data) < 5:  # 0.5 and 0.6 firmware both send 8; the fields we read are in the first 5
            self.counters["bad_dlc"] += 1
            return
        if len(data) >= 8:
            err, state, proc, _traj = HEARTBEAT.unpack_from(data)
        else:
            err, state = struct.unpack_from("<IB", data)
            proc = 0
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
            self._device_event(i, "drive_state", state, t, f"left CLOSED_LOOP_CONTROL: "
                                                           f"{AXIS_STATES.get(state, f'state {state}')}")
        elif state != prev:
            self._notice(i, t, f"heartbeat: axis state {AXIS_STATES.get(state, f'state {state}')}"
                               + (f", axis_error 0x{err:08X}" if err else ""))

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
        msg = can.Message(arbitration_id=can_id(a.node, cmd), is_extended_id=False, data=data)
        return self._send(buses[a.bus], msg)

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
        estimate from each; raises :class:`~drivers.drive.DriveError` naming the silent axes."""
        for a in self.axes:
            self._cmd(buses, a, CMD_SET_CONTROLLER_MODE,
                      CONTROLLER_MODE.pack(CONTROL_MODE_TORQUE, INPUT_MODE_PASSTHROUGH))
        self.last_rx[:] = -math.inf
        self.last_heartbeat[:] = -math.inf
        self._wait_for(buses, timeout, "encoder estimates (0x09) and heartbeat (0x01)",
                       lambda: np.isfinite(self.last_rx) & np.isfinite(self.last_heartbeat))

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
        return [f"{self._node_name(i)}: {s}" for i, s in enumerate(self.axis_state_names())
                if int(self.status[i]) == AXIS_STATE_CLOSED_LOOP or s == "NO HEARTBEAT"]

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
