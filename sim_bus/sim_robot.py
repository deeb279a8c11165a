"""The simulated robot: a process that stands in for the rig hardware on the sim_bus virtual CAN bus.

It integrates the true plant (:class:`cdpr_rt.sim.plant.Plant`, the rig's ``[plant]`` parameters) and speaks
the rig's own protocols: one emulated drive per winch (CiA 402 or ODrive CANSimple, ``[can.drives]`` nodes,
buses and winding signs), one load-cell amplifier (``[can.loadcells]``), and a vision feed (UDP datagrams to
127.0.0.1 or Zenoh).  Two modes:

* ``lockstep``: driven by the controller's SYNC frames, one period ``[control].period`` per round,
  deterministic;
* ``realtime``: paced by its own 1 kHz monotonic clock.

The exact handshake, the control channel (fault hooks) and the status file are described in
docs/sim_robot.md.  Entry points: :func:`run_sim_robot`, :func:`main` / :func:`add_arguments` (the CLI
``cdpr-rt sim-robot``), :class:`SimRobotControl` (control-channel client for tests).
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import select
import signal
import socket
import struct
import sys
import threading
import time
from collections import deque

import can
import numpy as np

from cdpr_rt.config import ConfigError, load_rig
from cdpr_rt.system.lifeline import die_with_parent
from cdpr_rt.sim.plant import Plant
from drivers.bus import SYNC_ID
from drivers.vision import encode_pose
from sim_bus.control import HubControl
from sim_bus.devices import _FMT, Cia402Device, LoadCellAmp, ODriveAxisDevice, _msg

log = logging.getLogger("sim_robot")

CTL_SUFFIX = ".simctl"
ODRIVE_STATE_CMDS = (0x02, 0x07, 0x0B, 0x18)   # Estop, Set_Axis_State, Set_Controller_Mode, Clear_Errors
DEFAULT_CIA_FAULT = 0x2310                      # CiA 402: continuous over-current
DEFAULT_ODRIVE_FAULT = 0x00000800               # any non-zero axis_error is a fault for the controller
EPS = 1e-9


BUS_INTERFACES = ("sim_bus", "rig")


def ctl_path(socket_path: str) -> str:
    """The control-channel socket of the sim robot serving hub ``socket_path`` (with ``bus_interface="rig"``:
    the path given as ``socket_path``, which then names only the control channel)."""
    return os.fspath(socket_path) + CTL_SUFFIX


def _is_sync(msg) -> bool:
    """A CANopen SYNC from another node (not an error frame of class 0x080, a remote frame or our own echo)."""
    return (msg.arbitration_id == SYNC_ID and msg.is_rx
            and not (msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame))


class _SocketcanEchoAware:
    """A python-can socketcan bus whose received frames tell our own echoes from other nodes' frames.

    python-can sets ``Message.is_rx = not MSG_DONTROUTE``, but the kernel sets MSG_DONTROUTE on every frame that
    originated on this host: on a vcan bus, where the controller is local too, every frame would look like our
    own echo.  The kernel flags the frames this very socket sent (``receive_own_messages``) with MSG_CONFIRM
    (Documentation/networking/can.rst, "RAW socket option CAN_RAW_RECV_OWN_MSGS"); we read the socket ourselves
    and set ``is_rx = not MSG_CONFIRM``.  ``send``, ``fileno`` (select) and ``shutdown`` are the bus' own."""

    def __init__(self, bus, channel):
        from can.interfaces.socketcan import constants
        from can.interfaces.socketcan.socketcan import dissect_can_frame
        self.bus = bus
        self.sock = bus.socket
        self.channel = channel
        self._mtu = constants.CANFD_MTU
        self._dissect = dissect_can_frame
        self._c = constants

    def fileno(self) -> int:
        return self.bus.fileno()

    def send(self, msg, timeout=None) -> None:
        self.bus.send(msg, timeout)

    def shutdown(self) -> None:
        self.bus.shutdown()

    def recv(self, timeout=None):
        """Non-blocking only (the robot selects first): the next frame or None."""
        try:
            cf, _anc, flags, _addr = self.sock.recvmsg(self._mtu, 0, socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as exc:
            raise can.CanOperationError(f"Error receiving: {exc.strerror}", exc.errno) from exc
        can_id, dlc, fdflags, data = self._dissect(cf)
        c = self._c
        ext = bool(can_id & c.CAN_EFF_FLAG)
        return can.Message(timestamp=time.time(), channel=self.channel,
                           arbitration_id=can_id & (0x1FFFFFFF if ext else 0x7FF), is_extended_id=ext,
                           is_remote_frame=bool(can_id & c.CAN_RTR_FLAG), is_error_frame=bool(can_id & c.CAN_ERR_FLAG),
                           is_fd=len(cf) == c.CANFD_MTU, bitrate_switch=bool(fdflags & c.CANFD_BRS),
                           error_state_indicator=bool(fdflags & c.CANFD_ESI),
                           is_rx=not flags & socket.MSG_CONFIRM, dlc=dlc, data=data)


# =============================================================================================================
# devices with the lockstep hooks
# =============================================================================================================

class SimCia402Device(Cia402Device):
    """Cia402Device whose SYNC can be split in two (lockstep): :meth:`on_frame` of a SYNC applies the latched
    RPDOs (the torque of this cycle) and the synchronous TPDOs are produced later by :meth:`sync_frames`,
    after the plant has advanced, so they carry the state at the start of the controller's next cycle."""

    defer_tpdo = False

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.sync_pending = False

    def _on_sync(self):
        if not self.defer_tpdo:
            return super()._on_sync()
        self._apply_latched()
        self.sync_pending = True
        return []

    def sync_frames(self) -> list[can.Message]:
        """The synchronous TPDOs of the last SYNC (deferred mode), from the present actual values."""
        if not self.sync_pending:
            return []
        self.sync_pending = False
        return self._sync_tpdos()

    @property
    def is_enabled(self) -> bool:
        return self.state == "OPERATION ENABLED" and self._get(0x6061) == 10

    def fault(self, code: int | None = None) -> list[can.Message]:
        return self.inject_fault(DEFAULT_CIA_FAULT if code is None else int(code))

    def describe(self) -> str:
        return (f"{self.state} nmt=0x{self.nmt:02X} brake={'on' if self.brake_engaged else 'off'} "
                f"heartbeats={self.heartbeats_seen} comm_errors={len(self.comm_errors)}")


class SimODriveAxis(ODriveAxisDevice):
    """ODriveAxisDevice plus :meth:`status_frames` (heartbeat + encoder estimate at once, lockstep set-up)."""

    def status_frames(self) -> list[can.Message]:
        return [self._heartbeat(), self._encoder()]

    @property
    def is_enabled(self) -> bool:
        return self.axis_state == 8 and not self.axis_error and self.control_mode == 1

    def fault(self, code: int | None = None) -> list[can.Message]:
        return self.inject_error(DEFAULT_ODRIVE_FAULT if code is None else int(code))

    def describe(self) -> str:
        return f"axis_state={self.axis_state} axis_error=0x{self.axis_error:08X} control_mode={self.control_mode}"


# =============================================================================================================
# fast planar plant step (same equations as Plant.advance, scalar floats)
# =============================================================================================================

class _PlanarStepper:
    """RK4 of :meth:`cdpr_rt.sim.plant.Plant.advance` for the planar plant in plain floats (numpy call overhead
    dominates 3 x 4 arrays): identical equations, checked against Plant.advance by a test. The stages are
    unrolled into scalars and the final measurement (Plant.measure) is done here too: on a slow machine the
    list-based version cost 240 us per 1 ms step, enough to push the stand-in core into RT throttling."""

    def __init__(self, plant):
        g = plant.geometry
        self.n = len(g.A)
        self.locks = self._no_locks = [None] * self.n
        fv = [float(v) for v in np.broadcast_to(plant.fv, (self.n,))]
        fc = [float(v) for v in np.broadcast_to(plant.fc, (self.n,))]
        self.pts = [(float(a[0]), float(a[1]), float(b[0]), float(b[1]), fv[i], fc[i])
                    for i, (a, b) in enumerate(zip(g.A, g.B))]
        self.rp = float(plant.rp)
        self.fk = float(plant.fk)
        b = plant.body
        self.inv_m = (1.0 / b.mass, 1.0 / b.mass, 1.0 / float(b.inertia[0]))
        self.G = (0.0, b.mass * b.gravity, 0.0)
        self.bv = tuple(float(v) for v in b.viscous)
        self.bc = tuple(float(v) for v in b.coulomb)
        self.beps = float(b.coulomb_eps)
        self.dist = tuple(float(v) for v in np.broadcast_to(plant.dist_amp, (3,)))
        self.dist_w = float(plant.dist_w)

    def deriv(self, t, x, y, phi, vx, vy, vphi, tau_m):
        """(ax, ay, aphi) at the state; tau_m a list of pulley torques."""
        c, s_ = math.cos(phi), math.sin(phi)
        fx = fy = mz = 0.0
        rp, fk = self.rp, self.fk
        tanh, sqrt = math.tanh, math.sqrt
        locks = self.locks
        i = 0
        for ax, ay, bx0, by0, fv, fc in self.pts:
            bx = bx0 * c - by0 * s_
            by = bx0 * s_ + by0 * c
            sx = bx + x - ax
            sy = by + y - ay
            ln = sqrt(sx * sx + sy * sy)
            inv = 1.0 / ln
            ux, uy = sx * inv, sy * inv
            j2 = by * ux - bx * uy
            omega = (-ux * vx - uy * vy + j2 * vphi) / rp          # -ldot / rp, ldot = -J^T qd
            lk = locks[i]
            if lk is None:
                tau = (tau_m[i] - (fv * omega + fc * tanh(fk * omega))) / rp
            else:                                                  # braked winch: the cable's own stretch
                tau = locked_tension(lk, ln, -rp * omega, t)
            i += 1
            if tau > 0.0:
                fx -= ux * tau
                fy -= uy * tau
                mz += j2 * tau
        sd = math.sin(self.dist_w * t)
        d, G, bv, bc, eps, im = self.dist, self.G, self.bv, self.bc, self.beps, self.inv_m
        return ((fx - sd * d[0] - G[0] - bv[0] * vx - bc[0] * tanh(vx / eps)) * im[0],
                (fy - sd * d[1] - G[1] - bv[1] * vy - bc[1] * tanh(vy / eps)) * im[1],
                (mz - sd * d[2] - G[2] - bv[2] * vphi - bc[2] * tanh(vphi / eps)) * im[2])

    def advance(self, plant, tau_m, duration: float) -> None:
        locks = self.locks = getattr(plant, "locks", self._no_locks)
        braked = any(lk is not None for lk in locks)
        tm = [float(v) for v in tau_m]
        plant.tau_m = np.array(tm)
        steps = max(1, int(round(duration / plant.dt)))
        h = duration / steps
        h2, h6 = h / 2, h / 6
        x, y, p = (float(v) for v in plant.q)
        vx, vy, vp = (float(v) for v in plant.qd)
        t = plant.t
        f = self.deriv
        for _ in range(steps):
            a1x, a1y, a1p = f(t, x, y, p, vx, vy, vp, tm)
            v2x, v2y, v2p = vx + h2 * a1x, vy + h2 * a1y, vp + h2 * a1p
            a2x, a2y, a2p = f(t + h2, x + h2 * vx, y + h2 * vy, p + h2 * vp, v2x, v2y, v2p, tm)
            v3x, v3y, v3p = vx + h2 * a2x, vy + h2 * a2y, vp + h2 * a2p
            a3x, a3y, a3p = f(t + h2, x + h2 * v2x, y + h2 * v2y, p + h2 * v2p, v3x, v3y, v3p, tm)
            v4x, v4y, v4p = vx + h * a3x, vy + h * a3y, vp + h * a3p
            a4x, a4y, a4p = f(t + h, x + h * v3x, y + h * v3y, p + h * v3p, v4x, v4y, v4p, tm)
            x += h6 * (vx + 2 * v2x + 2 * v3x + v4x)
            y += h6 * (vy + 2 * v2y + 2 * v3y + v4y)
            p += h6 * (vp + 2 * v2p + 2 * v3p + v4p)
            vx += h6 * (a1x + 2 * a2x + 2 * a3x + a4x)
            vy += h6 * (a1y + 2 * a2y + 2 * a3y + a4y)
            vp += h6 * (a1p + 2 * a2p + 2 * a3p + a4p)
            t += h
            if braked:
                plant.slip((x, y, p), t)
        plant.q, plant.qd, plant.t = np.array((x, y, p)), np.array((vx, vy, vp)), t
        self.measure(plant, tm)

    def measure(self, plant, tm) -> None:
        """Plant.measure (tension and shaft speed at the present state) in floats."""
        x, y, p = plant.q.tolist()
        vx, vy, vp = plant.qd.tolist()
        c, s_ = math.cos(p), math.sin(p)
        rp, fk = self.rp, self.fk
        locks = getattr(plant, "locks", self._no_locks)
        tau_out, om_out, lengths = [], [], []
        slack = 0
        for i, (ax, ay, bx0, by0, fv, fc) in enumerate(self.pts):
            bx = bx0 * c - by0 * s_
            by = bx0 * s_ + by0 * c
            sx = bx + x - ax
            sy = by + y - ay
            ln = math.sqrt(sx * sx + sy * sy)
            lengths.append(ln)
            inv = 1.0 / ln
            ux, uy = sx * inv, sy * inv
            omega = (-ux * vx - uy * vy + (by * ux - bx * uy) * vp) / rp
            lk = locks[i]
            if lk is None:
                tau = (tm[i] - (fv * omega + fc * math.tanh(fk * omega))) / rp
            else:
                tau = locked_tension(lk, ln, -rp * omega, plant.t)
            if tau < 0.0:
                slack += 1
                tau = 0.0
            tau_out.append(tau)
            om_out.append(omega)
        plant.slack_events += slack
        plant.tau = np.array(tau_out)
        plant.omega = np.array(om_out)
        self.lengths = lengths          # cable lengths at plant.q (the drives' position feedback)
        self.lengths_q = (x, y, p)

    def wrench_error(self, plant, tm) -> float:
        """||J tau - G|| at rest (qd = 0) on the fixture with pulley torques tm (SimRobot.wrench_error); J from
        the plant's own geometry (Geometry.structure_matrix, its scalar planar path)."""
        j0, j1, j2 = plant.geometry.structure_matrix(plant.q).tolist()
        rp = self.rp
        fx = fy = mz = 0.0
        for i, t in enumerate(tm):
            tau = t / rp                           # omega = 0: no gearbox friction
            if tau > 0.0:
                fx += j0[i] * tau
                fy += j1[i] * tau
                mz += j2[i] * tau
        G = self.G
        return math.sqrt((fx - G[0]) ** 2 + (fy - G[1]) ** 2 + (mz - G[2]) ** 2)


# =============================================================================================================
# fault injection (control-channel commands beyond the sensor silences; docs/sim_robot.md, "Fault injection")
# =============================================================================================================

FAULT_COMMANDS = ("at", "loadcell_error", "push", "inject_frames", "hub")


class _FaultInjection:
    """The simulated robot's fault-injection commands: a faulty load-cell channel (offset / scale), an external
    push on the platform, frames from a babbling node, hub faults (bus-off, error frames) issued by the robot, and
    ``at``: any control command applied at a given sim time (deterministic in lockstep). The robot calls
    :meth:`_init_faults` once, :meth:`_fault_tick` at the start of every plant advance (before the step, at
    sim time ``self.t``), :meth:`_loadcell_error` on each load-cell sample and :meth:`_fault_command` for the
    commands of FAULT_COMMANDS; ``clear`` calls :meth:`_clear_faults`."""

    def _init_faults(self) -> None:
        self.lc_scale = np.ones(len(self.drives))
        self.lc_extra = np.zeros(len(self.drives))
        self._schedule: list[tuple[float, dict]] = []      # (sim time, command), in time order
        self._push_until: float | None = None
        self._push_force: list[float] | None = None
        self._saved_stepper = None
        self._babble: list[list] = []                     # [bus, frames, rounds left]

    def _fault_state(self) -> dict:
        return {"loadcell_scale": self.lc_scale.tolist(), "loadcell_extra_offset": self.lc_extra.tolist(),
                "push": self._push_force, "push_until": self._push_until, "scheduled": len(self._schedule),
                "babbling": [b[0] for b in self._babble]}

    def _clear_faults(self) -> None:
        self.lc_scale[:] = 1.0
        self.lc_extra[:] = 0.0
        self._babble = []
        self._set_push(None)

    def _fault_command(self, cmd: str, req: dict) -> None:
        if cmd == "at":
            t = float(req["t"])
            do = req.get("do")
            if not isinstance(do, dict) or do.get("cmd") in (None, "at", "status"):
                raise ValueError("'at' needs 'do': a control command object other than at / status")
            self._schedule.append((t, do))
            self._schedule.sort(key=lambda e: e[0])
        elif cmd == "loadcell_error":
            axes = range(len(self.drives)) if req.get("axis") is None else [self._axis(req)]
            for i in axes:
                self.lc_scale[i] = float(req.get("scale", 1.0))
                self.lc_extra[i] = float(req.get("offset", 0.0))
        elif cmd == "push":
            force = [float(v) for v in req["force"]]
            if not all(map(math.isfinite, force)):
                raise ValueError(f"push: force must be finite, got {force}")
            if len(force) != self.plant.dof:
                raise ValueError(f"push: force needs {self.plant.dof} components (N / N m), got {len(force)}")
            dur = req.get("duration")
            self._set_push(force, None if dur is None else self.t + float(dur))
        elif cmd == "inject_frames":
            bus = req["bus"]
            if bus not in self.buses:
                raise ValueError(f"inject_frames: no bus {bus!r} (buses: {sorted(self.buses)})")
            data = bytes(int(b) & 0xFF for b in req.get("data", ()))
            if len(data) > 8:
                raise ValueError(f"inject_frames: a classic frame carries at most 8 bytes, got {len(data)}")
            frames = [_msg(int(req["id"]) & 0x7FF, data) for _ in range(int(req.get("count", 1)))]
            self._babble.append([bus, frames, int(req.get("rounds", 1))])
        elif cmd == "hub":
            if self.bus_interface != "sim_bus":
                raise ValueError("hub: only for a robot on a sim_bus hub in its own process")
            args = {k: v for k, v in req.items() if k not in ("cmd", "request")}
            with HubControl(self.socket_path) as hc:
                hc.request(str(req["request"]), **args)

    def _set_push(self, force, until=None) -> None:
        """An external wrench (N, N m) on the platform, added to the plant's disturbance: the numpy plant
        (Plant.advance) integrates while it acts, then the scalar stepper again."""
        p = self.plant
        if force is None:
            if "disturbance" in vars(p):
                del p.disturbance
            if self._saved_stepper is not None:
                self.stepper, self._saved_stepper = self._saved_stepper, None
            self._push_force = self._push_until = None
            return
        base = type(p).disturbance.__get__(p)
        f = np.asarray(force, float)
        p.disturbance = lambda t: base(t) - f          # the plant applies -disturbance: +f pushes
        if self.stepper is not None:
            self._saved_stepper, self.stepper = self.stepper, None
        self._push_force, self._push_until = list(map(float, force)), until

    def _fault_tick(self) -> None:
        t = self.t
        while self._schedule and self._schedule[0][0] <= t + EPS:
            _, do = self._schedule.pop(0)
            log.info("scheduled at t=%.4f: %s", t, do)
            self.command(do)
        if self._push_until is not None and t >= self._push_until - EPS:
            self._set_push(None)
        for b in self._babble:
            self._queue(b[0], list(b[1]))
            b[2] -= 1
        self._babble = [b for b in self._babble if b[2] > 0]

    def _loadcell_error(self, meas: np.ndarray) -> np.ndarray:
        return meas * self.lc_scale + self.lc_extra


# =============================================================================================================
# holding brakes
# =============================================================================================================

def brake_options(rig) -> dict:
    """The winches' holding brakes: ``[actuator] brake`` (bool), ``brake_delay`` (s, engage delay),
    ``brake_torque`` (N m at the pulley shaft, the holding torque), ``brake_hold`` (the drive keeps its last torque
    until its brake has engaged), each overridden by the same key in ``[plant]``
    (the simulated robot's truth); ``[plant] cable_ea`` (N, the cable's axial stiffness E*A) and
    ``cable_damping_ratio`` give the locked cable's spring-damper."""
    from cdpr_rt.config import Section
    act = Section(rig.raw.get("actuator", {}) or {}, "actuator", rig.source)
    pl = Section(rig.raw.get("plant", {}) or {}, "plant", rig.source)
    enabled = act.boolean("brake", False)
    delay = act.number("brake_delay", 0.02, min=0.0, max=1.0)
    torque = act.number("brake_torque", 2.0 * float(rig.actuator["max_torque"]), positive=True)
    return {
        "enabled": pl.boolean("brake", enabled),
        "delay": pl.number("brake_delay", delay, min=0.0, max=1.0),
        "torque": pl.number("brake_torque", torque, positive=True),
        "cable_ea": pl.number("cable_ea", 2.0e5, positive=True),
        "damping_ratio": pl.number("cable_damping_ratio", 0.1, min=0.0, max=2.0),
        "hold": pl.boolean("brake_hold", act.boolean("brake_hold", True)),
        "rise": pl.number("brake_rise", act.number("brake_rise", 0.02, min=0.0, max=1.0), min=0.0, max=1.0),
    }


def brake_wanted(dev) -> bool:
    """True when the winch's brake is commanded on: ``dev.brake_engaged`` where the device says it, else
    (CiA 402) any state but OPERATION ENABLED, (ODrive) any axis state but CLOSED_LOOP_CONTROL."""
    b = getattr(dev, "brake_engaged", None)
    if b is not None:
        return bool(b)
    st = getattr(dev, "state", None)
    if isinstance(st, str):
        return st != "OPERATION ENABLED"
    return getattr(dev, "axis_state", 1) != 8


def drive_state_name(dev) -> str:
    """The drive's state as the fail-safe log records it (CiA 402 state, or the ODrive axis state name)."""
    st = getattr(dev, "state", None)
    if isinstance(st, str):
        return st
    from drivers.odrive import AXIS_STATES
    name = AXIS_STATES.get(int(getattr(dev, "axis_state", 0)), f"STATE {getattr(dev, 'axis_state', '?')}")
    err = getattr(dev, "axis_error", 0)
    return f"{name} axis_error=0x{err:08X}" if err else name


def _rest_shift(lk, t: float) -> tuple[float, float]:
    """(rest-length shift, its rate) of a locked cable at time t: the pulley, paying out at ``v0`` when its brake
    engaged at ``t0``, decelerates linearly to standstill over the brake's rise time."""
    v0, t0, rise = lk[4], lk[5], lk[6]
    if v0 == 0.0:
        return 0.0, 0.0
    s = t - t0
    if s <= 0.0:
        return 0.0, v0
    if s >= rise:
        return 0.5 * v0 * rise, 0.0
    return v0 * (s - 0.5 * s * s / rise), v0 * (1.0 - s / rise)


def locked_tension(lk, ln: float, ldot: float, t: float) -> float:
    """Tension of a braked cable (may be negative: slack, clamped by the caller) of length ln, payout speed
    ldot, at time t; lk = (k, c, l_rest0, hold, v0, t0, rise) (BrakedPlant.lock)."""
    sh, rate = _rest_shift(lk, t)
    tau = lk[0] * (ln - lk[2] - sh) + lk[1] * (ldot - rate)
    return lk[3] if tau > lk[3] else tau


class BrakedPlant(Plant):
    """:class:`~cdpr_rt.sim.plant.Plant` whose winches can be locked by their holding brakes.

    A free winch follows eq. 13 (tension from the motor torque through the gearbox). A locked one does not turn:
    the cable from its pulley to the end-effector is then an elastic member of rest length ``l_r``, tension
    ``k (l - l_r) + c ldot`` (``k = EA / l`` at locking, ``c = 2 zeta sqrt(k m / n)``), zero when slack and at most
    the holding tension ``brake_torque / r_p``: beyond it the brake slips and the cable pays out (``l_r`` follows,
    :meth:`slip`, once per integration step). Locking keeps the tension continuous: ``l_r = l - tau / k`` with
    ``tau`` the tension at that instant (the cable's elastic stretch is there already).

    Why a spring-damper and not a hard constraint: it handles any mix of locked and driven cables with the same
    RK4, and its modes stay far inside RK4's stability region at the plant's steps: the stiffest translation
    mode is about sqrt(2 k / m) (two cables per direction of the square frame), 224 rad/s with EA = 2e5 N, l ~ 0.8
    m, m = 8 kg, i.e. omega h = 0.22 at the real-time 1 ms step and 0.06 at lockstep's 0.25 ms (RK4 is stable
    to |lambda h| ~ 2.8 on the imaginary axis, accurate to a few 1e-4 per period at 0.22); the damping adds
    2 zeta omega ~ 45 /s. The sag it gives under the robot's weight is m g / (2 k) ~ 0.2 mm."""

    def __init__(self, rig, brakes: dict | None = None, **kw):
        super().__init__(rig, **kw)
        self.brakes = brakes or brake_options(rig)
        self.hold_tension = float(self.brakes["torque"]) / float(self.rp)
        self.locks: list = [None] * self.n          # per cable None or (k, c, l_rest0, hold, v0, t0, rise)
        self.any_locked = False
        self._t_eval = 0.0                          # the time cable_state is evaluated at (RK4 stage, measure)

    def lock(self, i: int) -> None:
        """Engage winch i's brake at the present state: from now on the pulley decelerates from its present
        payout speed to standstill over ``brake_rise`` (the brake's torque rising, the pulley slipping meanwhile),
        then holds."""
        ln = float(self.geometry.lengths(self.q)[i])
        k = float(self.brakes["cable_ea"]) / ln
        c = 2.0 * float(self.brakes["damping_ratio"]) * math.sqrt(k * self.body.mass / self.n)
        tau = min(max(float(self.tau[i]), 0.0), self.hold_tension)
        v0 = -float(self.rp) * float(self.omega[i])            # payout speed, ldot = -r_p omega
        rise = float(self.brakes["rise"])
        self.locks[i] = (k, c, ln - tau / k, self.hold_tension, v0 if rise > 0 else 0.0, float(self.t), rise)
        self.any_locked = True

    def unlock(self, i: int) -> None:
        self.locks[i] = None
        self.any_locked = any(lk is not None for lk in self.locks)

    def slip(self, q=None, t=None) -> None:
        """A brake loaded beyond its holding torque slips: the rest length follows so that the spring's tension
        is the holding tension."""
        lengths = self.geometry.lengths(np.asarray(self.q if q is None else q, float))
        t = self.t if t is None else t
        for i, lk in enumerate(self.locks):
            if lk is not None:
                k, th = lk[0], lk[3]
                sh = _rest_shift(lk, t)[0]
                if k * (lengths[i] - lk[2] - sh) > th:
                    self.locks[i] = (k, lk[1], float(lengths[i]) - th / k - sh, th, lk[4], lk[5], lk[6])

    def cable_state(self, q, qd, tau_m):
        J, tau, omega, raw = super().cable_state(q, qd, tau_m)
        if not self.any_locked:
            return J, tau, omega, raw
        lengths = self.geometry.lengths(q)
        raw = raw.copy()
        t = self._t_eval
        for i, lk in enumerate(self.locks):
            if lk is not None:
                raw[i] = locked_tension(lk, float(lengths[i]), -float(self.rp) * float(omega[i]), t)
        return J, np.maximum(raw, 0.0), omega, raw

    def _deriv(self, t, q, qd, tau_m):
        self._t_eval = t
        return super()._deriv(t, q, qd, tau_m)

    def measure(self):
        self._t_eval = self.t
        return super().measure()

    def advance(self, tau_m, duration: float):
        if not self.any_locked:
            return super().advance(tau_m, duration)
        steps = max(1, int(round(duration / self.dt)))
        for _ in range(steps):
            super().advance(tau_m, duration / steps)
            self.slip()


# =============================================================================================================
# the simulated robot
# =============================================================================================================

def _sim_cfg(rig) -> dict:
    sr = rig.raw.get("sim_robot", {}) or {}
    if not isinstance(sr, dict):
        raise ValueError(f"{rig.source}: [sim_robot] must be a table")
    return sr


class SimRobot(_FaultInjection):
    """One simulated robot on the hub at ``socket_path``; :meth:`run` serves it until stopped.

    ``bus_interface="sim_bus"`` (default): every bus on the sim_bus hub at ``socket_path``.  ``"rig"``: the rig's
    own ``[can.buses.NAME]`` python-can configuration as given (e.g. socketcan vcan0..2 in the VM); then
    ``socket_path`` (optional) only names the control channel, ``socket_path + ".simctl"``; None: no control
    channel.  Construct, then ``open()``, ``run(...)``, ``close()`` (or use :func:`run_sim_robot`)."""

    def __init__(self, rig, *, socket_path=None, mode: str = "lockstep", vision_port: int | None = None,
                 zenoh_connect=None, ideal: bool | None = None, barrier_timeout: float = 0.05,
                 fast_plant: bool = True, bus_interface: str = "sim_bus", hub=None, trace=None):
        from cdpr_rt.config import load_rig
        from cdpr_rt.model.dynamics import gravity
        from drivers.drive import axis_configs

        if not hasattr(rig, "raw"):
            rig = load_rig(rig)
        if mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode must be 'lockstep' or 'realtime', got {mode!r}")
        self.rig = rig
        self.raw = rig.raw
        self.mode = mode
        self.lockstep = mode == "lockstep"
        if bus_interface not in BUS_INTERFACES + ("local",):
            raise ValueError(f"bus_interface must be one of {BUS_INTERFACES + ('local',)}, got {bus_interface!r}")
        if bus_interface == "sim_bus" and socket_path is None:
            raise ValueError("bus_interface='sim_bus' needs the hub's socket_path")
        if bus_interface == "local" and (hub is None or self.lockstep):
            raise ValueError("bus_interface='local' (inside the hub's process) needs the hub and real-time mode")
        self._hub = hub if bus_interface == "local" else None
        self.bus_interface = bus_interface
        self.socket_path = None if socket_path is None else os.fspath(socket_path)
        self.T = float(rig.control["period"])
        self.barrier_timeout = float(barrier_timeout)
        sr = _sim_cfg(rig)
        self.ideal = bool(sr.get("ideal", False)) if ideal is None else bool(ideal)
        self.vision_rate = float(sr.get("vision_rate", self.raw.get("vision", {}).get("rate_hz", 200.0)))
        self.vision_latency = 0.0 if self.ideal else float(sr.get("vision_latency", 0.0))
        self.vision_noise = 0.0 if self.ideal else float(sr.get("vision_noise", 0.0))
        self.loadcell_noise = 0.0 if self.ideal else float(sr.get("loadcell_noise", 0.0))
        off = sr.get("loadcell_offset", list(rig.plant.get("loadcell_offset", np.zeros(rig.n))))
        off = np.broadcast_to(np.asarray(off, float), (rig.n,)).copy()
        self.loadcell_offset = np.zeros(rig.n) if self.ideal else off
        self.rng = np.random.default_rng(int(sr.get("seed", int(rig.plant.get("seed", 7)) + 1)))
        # real time: advance the plant when a SYNC reaches the drives (as a synchronous CiA 402 drive samples
        # and applies on SYNC), so that the robot's compute follows the controller's send and leaves it free to
        # answer the next cycle's load-cell SYNC at once; its own 1 kHz timer advances the plant only while no
        # SYNC has come for 1.5 periods (controller silent or gone)
        self.step_on_sync = bool(sr.get("step_on_sync", True))
        self._last_sync_step = -math.inf
        self._epoch = time.time() - time.monotonic()   # frame stamps (wall clock) -> monotonic

        # plant, frozen on the fixture at q0 until released; winches with holding brakes
        self.brakes = brake_options(rig)
        self.plant = BrakedPlant(rig, self.brakes)
        # real time may integrate with a longer step than the offline simulation's plant_dt (lockstep keeps
        # plant_dt, so that it matches the offline run): the RK4 step is most of the robot's compute per cycle
        rt_dt = sr.get("realtime_plant_dt")
        if rt_dt is not None:
            if isinstance(rt_dt, bool) or not isinstance(rt_dt, (int, float)) or not 0 < rt_dt <= 0.01:
                raise ValueError(f"{rig.source}: [sim_robot].realtime_plant_dt must be a step in (0, 0.01] s, "
                                 f"got {rt_dt!r}")
            if not self.lockstep:
                self.plant.dt = float(rt_dt)
        self.q0 = self.plant.q.copy()
        self.G = gravity(self.plant.body, self.plant.q)
        self.stepper = _PlanarStepper(self.plant) if (fast_plant and rig.dof == 3) else None
        self.frozen = True
        self.released_at: float | None = None
        self.l0 = self.plant.geometry.lengths(self.q0)

        # drives
        self.axes = axis_configs(self.raw)
        dcfg = self.raw["can"]["drives"]
        self.protocol = dcfg["protocol"]
        signs = sr.get("winding_sign", [a.sign for a in self.axes])   # the true wiring (default: as configured)
        self.drives = []
        if self.protocol == "cia402":
            from drivers.cia402 import cia402_options
            opt = cia402_options(dcfg)
            for a in self.axes:
                d = SimCia402Device(a.node, gear_ratio=a.gear_ratio, winding_sign=int(signs[a.index]),
                                    rated_torque=a.rated_torque, vel_counts_per_rev_s=opt["vel_counts_per_rev_s"],
                                    pos_counts_per_rev=opt["pos_counts_per_rev"])
                d.defer_tpdo = self.lockstep
                self.drives.append(d)
        elif self.protocol == "odrive":
            from drivers.odrive import odrive_options
            from drivers.odrive import watchdog_policy
            opt = odrive_options(dcfg)
            fw = str(sr.get("odrive_firmware", "0.6.9"))
            try:
                fw_t = tuple(int(v) for v in fw.split("."))
                if len(fw_t) != 3:
                    raise ValueError
            except ValueError:
                raise ValueError(f"{rig.source}: [sim_robot].odrive_firmware must be 'MAJOR.MINOR.REVISION', "
                                 f"got {fw!r}") from None
            wd = sr.get("odrive_watchdog", False)      # as shipped: off
            wdt = sr.get("odrive_watchdog_timeout", watchdog_policy(self.raw)[1])
            if not isinstance(wd, bool) or isinstance(wdt, bool) or not isinstance(wdt, (int, float)) or wdt < 0:
                raise ValueError(f"{rig.source}: [sim_robot].odrive_watchdog must be true/false and "
                                 f"odrive_watchdog_timeout a duration >= 0 s")
            for a in self.axes:
                self.drives.append(SimODriveAxis(a.node, gear_ratio=a.gear_ratio, winding_sign=int(signs[a.index]),
                                                 encoder_ms=opt["encoder_ms"], heartbeat_ms=opt["heartbeat_ms"],
                                                 torque_limit=a.max_torque / a.gear_ratio, firmware=fw_t,
                                                 enable_watchdog=wd, watchdog_timeout=float(wdt),
                                                 endpoints=opt["watchdog_endpoints"]))
        else:
            raise ValueError(f"[can.drives].protocol must be 'cia402' or 'odrive', got {self.protocol!r}")
        self.drive_bus = [a.bus for a in self.axes]
        self.drive_buses = sorted(set(self.drive_bus))
        self.devs_on: dict[str, list[int]] = {}
        for a in self.axes:
            self.devs_on.setdefault(a.bus, []).append(a.index)
        # the per-cycle command frame of each drive (RPDO1 / Set_Input_Torque): a SYNC round with at least one of
        # them is a controller cycle; a bare SYNC round (drivers' set-up pokes) gets drive feedback only
        self.cmd_ids = {b: set() for b in self.drive_buses}
        for a in self.axes:
            self.cmd_ids[a.bus].add(0x200 + a.node if self.protocol == "cia402" else (a.node << 5) | 0x0E)
        self._cmd_seen = False

        # load cells
        from drivers.loadcell import loadcell_options, resolve_path
        lo = loadcell_options(self.raw)
        self.lc_bus = lo["bus"]
        self.lc_trigger = lo.get("trigger", "timer")   # "sync": realtime, the amplifier answers each SYNC
        rate = lo["rate_hz"] or 1000.0
        self.amp = LoadCellAmp(str(resolve_path(str(lo["dbc"]))), lo["messages"], lo["offset"], lo["gain"],
                               rate_hz=float(rate))

        # vision
        self.vision_port = vision_port
        self.zenoh_connect = list(zenoh_connect) if zenoh_connect else None
        vis = self.raw.get("vision", {}) or {}
        if self.vision_port is None and not self.zenoh_connect and vis.get("transport", "udp") == "udp" \
                and isinstance(vis.get("port"), int) and vis["port"] > 0:
            self.vision_port = vis["port"]
        self._zenoh_wanted = bool(self.zenoh_connect) and not self.vision_port
        self._vis_j0 = math.floor(-self.vision_latency * self.vision_rate + EPS)
        self._vis_next_j = self._vis_j0
        self._vis_pending: deque = deque()

        # brakes and the fail-safe log: per winch the sim time its drive started asking for the brake (None: it
        # does not), the drives' last logged states, the log (drive state changes, brake engagements), trace
        self._brake_since: list = [None] * len(self.drives)
        self._held_torque: list = [0.0] * len(self.drives)
        self._drive_states: list = [None] * len(self.drives)
        self.events: deque = deque(maxlen=2000)
        self.trace_path = None if trace is None else os.fspath(trace)
        self._trace = None
        tdt = sr.get("trace_dt", 0.002)
        if isinstance(tdt, bool) or not isinstance(tdt, (int, float)) or not 0 < tdt <= 1:
            raise ValueError(f"{rig.source}: [sim_robot].trace_dt must be in (0, 1] s, got {tdt!r}")
        self.trace_dt = float(tdt)
        self._trace_next = 0.0
        fr = sr.get("free_run", 5.0)
        if isinstance(fr, bool) or not isinstance(fr, (int, float)) or not 0 <= fr <= 3600:
            raise ValueError(f"{rig.source}: [sim_robot].free_run must be a duration in [0, 3600] s, got {fr!r}")
        self.free_run_after_disconnect = float(fr)
        self.free_runs = 0
        self._gone_handled = False      # the free run after the controller left has been done

        # fault hooks
        self.silent_loadcells = False
        self.silent_drive = [False] * len(self.drives)
        self.vision_stopped = False
        self._queued: dict[str, list[can.Message]] = {}
        self._init_faults()

        # run state
        self.t = 0.0              # sim time (lockstep: k*T from the t=0 round; realtime: monotonic - t0)
        self.t0_mono = 0.0        # realtime: monotonic time of t = 0
        self.started = False      # lockstep: the t=0 round has happened
        self.stop_flag = False
        self.buses: dict[str, can.BusABC] = {}
        self.counters = {"rounds": 0, "bare_rounds": 0, "setup_rounds": 0, "run_rounds": 0, "frames_rx": 0, "frames_tx": 0,
                         "echo_rx": 0, "error_frames": 0, "send_fail": 0, "vision_sent": 0, "vision_fail": 0,
                         "loadcell_frames": 0, "barrier_timeouts": 0, "ctl_commands": 0, "overruns": 0, "sync_coalesced": 0,
                         "plant_steps": 0, "sync_steps": 0, "free_run_rounds": 0, "free_run_frames": 0}
        self.min_tension = math.inf
        self.max_tension = -math.inf
        self.cost = {"n": 0, "sum_us": 0.0, "max_us": 0.0}
        self._outstanding = {b: 0 for b in self.drive_buses}
        self._ctl = None
        self._udp = None
        self._zenoh = None
        self._pub = None

    # ---- set-up ----------------------------------------------------------------------------------------------
    def open(self) -> "SimRobot":
        from drivers.bus import bus_kwargs
        try:
            for name, cfg in self.raw["can"]["buses"].items():
                if self._hub is not None:
                    self._epoch = self._hub._epoch
                    bus = self._hub.local_bus(cfg.get("channel", name), name=f"sim_robot:{name}")
                    bus.handler = (lambda frames, _n=name: self._on_batch(_n, frames))
                    self.buses[name] = bus
                    continue
                kw = bus_kwargs(name, cfg)
                if self.bus_interface == "sim_bus":
                    kw["interface"] = "sim_bus"
                    kw["socket_path"] = self.socket_path
                    kw.setdefault("channel", name)
                # lockstep: our own drive frames come back once delivered (the barrier before the load cells);
                # on socketcan the kernel's local loopback echoes a frame to its sender in the same pass that
                # queues it on every other socket of the interface
                kw["receive_own_messages"] = self.lockstep and name in self.drive_buses
                bus = can.Bus(**kw)
                if kw["interface"] == "socketcan":
                    bus = _SocketcanEchoAware(bus, kw.get("channel"))
                elif isinstance(getattr(bus, "hub_epoch", None), float):
                    self._epoch = bus.hub_epoch       # the hub's own offset of its frame stamps
                self.buses[name] = bus
            if self.trace_path is not None and self._trace is None:
                self.open_trace(self.trace_path)
            for b in set(self.drive_buses) | {self.lc_bus}:
                if b not in self.buses:
                    raise ValueError(f"bus {b!r} used by a drive or the load cells is not a [can.buses] table")
            if self.socket_path is not None:
                cp = ctl_path(self.socket_path)
                if os.path.exists(cp):
                    os.unlink(cp)
                self._ctl = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                self._ctl.bind(cp)
                self._ctl.setblocking(False)
            else:
                log.info("no socket path: the control channel is off")
            if self.vision_port:
                from drivers.vision import UdpPoseSender
                self._udp = UdpPoseSender(int(self.vision_port))
            elif self._zenoh_wanted:
                import zenoh

                from drivers.vision import zenoh_config, zenoh_key
                self._zenoh = zenoh.open(zenoh_config(connect=self.zenoh_connect or []))
                self._pub = self._zenoh.declare_publisher(zenoh_key(self.rig.name))
            else:
                log.warning("no vision port or zenoh endpoint given: the vision feed is off")
        except BaseException:
            self.close()
            raise
        # power-on: CiA 402 drives boot into pre-operational and say so
        for i, d in enumerate(self.drives):
            if isinstance(d, SimCia402Device):
                self._send(self.drive_bus[i], d.boot(), count_echo=False, axis=i)
        log.info("sim robot %s: %s, %d %s drives on %s, load cells on %s, buses %s, vision %s, ideal=%s",
                 self.rig.name, self.mode, len(self.drives), self.protocol, self.drive_buses, self.lc_bus,
                 {"sim_bus": "sim_bus hub", "local": "inside the sim_bus hub"}.get(self.bus_interface, "of the rig"),
                 f"udp:{self.vision_port}" if self._udp else ("zenoh" if self._pub else "off"), self.ideal)
        return self

    def close(self) -> None:
        if self._trace is not None:
            try:
                self._trace.close()
            except OSError:
                pass
            self._trace = None
        for bus in self.buses.values():
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001
                pass
        self.buses = {}
        if self._ctl is not None:
            self._ctl.close()
            self._ctl = None
            try:
                os.unlink(ctl_path(self.socket_path))
            except (OSError, TypeError):
                pass
        if self._udp is not None:
            self._udp.close()
            self._udp = None
        if self._pub is not None:
            try:
                self._pub.undeclare()
            except Exception:  # noqa: BLE001
                pass
            self._pub = None
        if self._zenoh is not None:
            try:
                self._zenoh.close()
            except Exception:  # noqa: BLE001
                pass
            self._zenoh = None

    # ---- sending ---------------------------------------------------------------------------------------------
    def _send(self, bus_name: str, msgs, count_echo: bool = True, axis: int | None = None) -> None:
        if not msgs:
            return
        if axis is not None and self.silent_drive[axis]:
            return
        bus = self.buses[bus_name]
        batch = getattr(bus, "send_batch", None) if len(msgs) > 1 else None
        if batch is not None:
            try:
                batch(msgs, 0.1)
            except (can.CanError, OSError):
                self.counters["send_fail"] += len(msgs)
                return
            self.counters["frames_tx"] += len(msgs)
            if count_echo and self.lockstep and bus_name in self._outstanding:
                self._outstanding[bus_name] += len(msgs)
            return
        for m in msgs:
            try:
                bus.send(m, 0.1)
            except (can.CanError, OSError):
                self.counters["send_fail"] += 1
                continue
            self.counters["frames_tx"] += 1
            if count_echo and self.lockstep and bus_name in self._outstanding:
                self._outstanding[bus_name] += 1

    def _queue(self, bus_name: str, msgs) -> None:
        if self.lockstep:
            self._queued.setdefault(bus_name, []).extend(msgs)
        else:
            self._send(bus_name, msgs)

    # ---- physics ---------------------------------------------------------------------------------------------
    def all_enabled(self) -> bool:
        return all(d.is_enabled for d in self.drives)

    def applied_torque(self) -> np.ndarray:
        """The pulley torques the winches apply now: the drives' own, except that a drive whose brake is closing
        (asked for, not yet engaged) keeps the torque it applied last while enabled, with ``[actuator]
        brake_hold = true`` (the brake control of servo drives: the power stage stays on for the brake's closing
        time, so the load is never free)."""
        out = [d.torque for d in self.drives]
        if self.brakes["enabled"] and self.brakes["hold"]:
            held, locks = self._held_torque, self.plant.locks
            for i, d in enumerate(self.drives):
                if not brake_wanted(d):
                    held[i] = out[i]
                elif locks[i] is None:
                    out[i] = held[i]
        return np.array(out)

    def wrench_error(self, tau_m) -> tuple[float, float]:
        """(||J tau - G||, ||G||) with the tensions tau_m gives at rest on the fixture."""
        J, tau, _, _ = self.plant.cable_state(self.plant.q, np.zeros(self.plant.dof), tau_m)
        return float(np.linalg.norm(J @ tau - self.G)), float(np.linalg.norm(self.G))

    def _advance(self, duration: float) -> None:
        """Apply the drives' present torques for ``duration`` (plant frozen on the fixture until released)."""
        self._fault_tick()
        tau_m = self.applied_torque()
        p = self.plant
        t_end = self.t + duration
        if self.frozen and self.all_enabled():
            if self.stepper is not None:
                err, gn = self.stepper.wrench_error(p, tau_m.tolist()), float(np.linalg.norm(self.G))
            else:
                err, gn = self.wrench_error(tau_m)
            if err <= 0.1 * gn:
                self.frozen = False
                self.released_at = self.t
                log.info("released from the fixture at t=%.4f s (||J tau - G|| = %.3g N, ||G|| = %.3g N)",
                         self.t, err, gn)
        self._log_drive_states()
        if self.frozen:
            p.tau_m = tau_m
            p.t = t_end
            if self.stepper is not None:
                self.stepper.measure(p, tau_m.tolist())
            else:
                p.measure()
        else:
            t = self.t
            while True:
                # a brake that engages inside the step splits it there
                p.t = t
                nb = self._update_brakes(t)
                tau_m = self.applied_torque()
                seg = nb if nb is not None and t + EPS < nb < t_end - EPS else t_end
                p.t = t
                if self.stepper is not None:
                    self.stepper.advance(p, tau_m, seg - t)
                else:
                    p.advance(tau_m, seg - t)
                t = seg
                if seg >= t_end - EPS:
                    break
            self.counters["plant_steps"] += 1
            tmin, tmax = float(p.tau.min()), float(p.tau.max())
            if tmin < self.min_tension:
                self.min_tension = tmin
            if tmax > self.max_tension:
                self.max_tension = tmax
        self.t = t_end
        if self._trace is not None and t_end >= self._trace_next - EPS:
            self._trace_sample()

    # ---- brakes and the fail-safe log -------------------------------------------------------------------------
    def _update_brakes(self, t: float) -> float | None:
        """Brakes at sim time t: a winch whose drive asks for its brake (:func:`brake_wanted`) locks
        ``brake_delay`` after it started asking, a winch whose drive is enabled again is released at once.
        Returns the next engagement time still ahead, or None."""
        if not self.brakes["enabled"]:
            return None
        nxt = None
        p = self.plant
        delay = self.brakes["delay"]
        for i, d in enumerate(self.drives):
            if brake_wanted(d):
                since = self._brake_since[i]
                if since is None:
                    since = self._brake_since[i] = t
                if p.locks[i] is None:
                    due = since + delay
                    if due <= t + EPS:
                        p.lock(i)
                        self._event(t, i, brake="engaged")
                    elif nxt is None or due < nxt:
                        nxt = due
            else:
                self._brake_since[i] = None
                if p.locks[i] is not None:
                    p.unlock(i)
                    self._event(t, i, brake="released")
        return nxt

    def _event(self, t: float, axis: int, **what) -> None:
        ev = {"t": round(t, 6), "axis": axis, **what}
        self.events.append(ev)
        if self._trace is not None:
            self._trace.write(json.dumps({"ev": ev}) + "\n")

    def _log_drive_states(self) -> None:
        for i, d in enumerate(self.drives):
            st = drive_state_name(d)
            if st != self._drive_states[i]:
                self._drive_states[i] = st
                self._event(self.t, i, state=st)

    def _trace_sample(self) -> None:
        p = self.plant
        self._trace.write(json.dumps({"t": round(self.t, 6), "q": [round(v, 7) for v in p.q.tolist()],
                                      "tension": [round(v, 3) for v in p.tau.tolist()],
                                      "locked": [lk is not None for lk in p.locks]}) + "\n")
        self._trace_next = self.t + self.trace_dt

    def open_trace(self, path) -> None:
        """Write the fail-safe log to ``path`` (JSON lines): ``{"ev": {t, axis, state | brake}}`` on every drive
        state change and brake engagement/release, ``{t, q, tension, locked}`` every ``[sim_robot] trace_dt`` of
        sim time (default 2 ms) once the robot has left the fixture."""
        self.trace_path = os.fspath(path)
        self._trace = open(self.trace_path, "w", buffering=1 << 16)

    def _update_feedback(self) -> None:
        p = self.plant
        st = self.stepper
        if st is not None and getattr(st, "lengths_q", None) == tuple(p.q.tolist()):
            lengths = st.lengths                                  # computed by the step's measurement
        else:
            lengths = p.geometry.lengths(p.q).tolist()
        rp, l0 = p.rp, self.l0
        om = p.omega.tolist()
        for i, d in enumerate(self.drives):
            d.set_feedback(om[i], -(lengths[i] - float(l0[i])) / rp)   # winding in shortens the cable

    # ---- sensors ---------------------------------------------------------------------------------------------
    def _vision_step(self, t: float, clock_offset: float) -> None:
        """Take the captures due by sim time t, send those whose latency has passed (capture time on the
        sender's clock = t_c + clock_offset)."""
        rate = self.vision_rate
        if rate <= 0:
            return
        while self._vis_next_j / rate <= t + EPS:
            j = self._vis_next_j
            self._vis_next_j += 1
            pose = self.plant.q.copy()
            if self.vision_noise > 0:
                pose = pose + self.rng.normal(0.0, self.vision_noise, size=pose.shape)
            self._vis_pending.append((j / rate, j - self._vis_j0, pose))
        lat = self.vision_latency
        while self._vis_pending and self._vis_pending[0][0] + lat <= t + EPS:
            tc, seq, pose = self._vis_pending.popleft()
            if self.vision_stopped or (self._udp is None and self._pub is None):
                continue
            pkt = encode_pose(seq, tc + clock_offset, pose, self.rig.dof)
            try:
                if self._udp is not None:
                    self._udp.send(pkt)
                else:
                    self._pub.put(pkt)
                self.counters["vision_sent"] += 1
            except Exception:  # noqa: BLE001 - a closed receiver must not kill the robot
                self.counters["vision_fail"] += 1

    def _loadcell_frames(self) -> list[can.Message]:
        meas = self._loadcell_error(self.plant.tau) + self.loadcell_offset
        if self.loadcell_noise > 0:
            meas = meas + self.rng.normal(0.0, self.loadcell_noise, size=meas.shape)
        self.amp.set_tension(meas)
        return self.amp.frames()

    # ---- receiving -------------------------------------------------------------------------------------------
    def _on_frame(self, bus_name: str, msg: can.Message) -> bool:
        """Handle one received frame; True if it was a SYNC on a drive bus (lockstep: the bus' round is in)."""
        if not msg.is_rx:
            self.counters["echo_rx"] += 1
            if bus_name in self._outstanding and self._outstanding[bus_name] > 0:
                self._outstanding[bus_name] -= 1
            return False
        self.counters["frames_rx"] += 1
        if msg.is_error_frame:
            self.counters["error_frames"] += 1
            return False
        if (bus_name == self.lc_bus and msg.arbitration_id == SYNC_ID and not msg.data and not self.lockstep
                and self.lc_trigger == "sync"):
            # a SYNC-triggered amplifier: sample now (the plant state of the last step) and send
            if not self.silent_loadcells:
                frames = self._loadcell_frames()
                self._send(self.lc_bus, frames)
                self.counters["loadcell_frames"] += len(frames)
            if bus_name not in self.drive_buses:
                return False
        idx = self.devs_on.get(bus_name)
        if not idx:
            return False
        is_sync = _is_sync(msg)   # (echoes and error frames have returned above)
        if is_sync and self.step_on_sync and not self.lockstep:
            self._step_to_sync(msg)
        if not is_sync and msg.arbitration_id in self.cmd_ids.get(bus_name, ()) and not msg.is_remote_frame:
            self._cmd_seen = True
            self._gone_handled = False
        out = []            # every drive's answer on this bus, sent together (one datagram on sim_bus)
        for i in idx:
            d = self.drives[i]
            if is_sync and not isinstance(d, SimCia402Device):
                continue   # the sim-only SYNC of ODrive rigs is not an ODrive frame
            replies = d.on_frame(msg)
            if (self.lockstep and isinstance(d, SimODriveAxis) and not msg.is_remote_frame
                    and msg.arbitration_id >> 5 == d.node and msg.arbitration_id & 0x1F in ODRIVE_STATE_CMDS):
                replies = list(replies) + d.status_frames()   # set-up/arming answered at once (no SYNC needed)
            if replies and not self.silent_drive[i]:
                out.extend(replies)
        self._send(bus_name, out)
        return is_sync

    # ---- control channel -------------------------------------------------------------------------------------
    def _on_ctl(self) -> None:
        while True:
            try:
                data, addr = self._ctl.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            self.counters["ctl_commands"] += 1
            try:
                req = json.loads(data.decode())
                reply = self.command(req)
            except Exception as exc:  # noqa: BLE001
                reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
            if addr:
                try:
                    self._ctl.sendto(json.dumps(reply).encode(), addr)
                except OSError:
                    pass

    def _axis(self, req) -> int:
        i = int(req["axis"])
        if not 0 <= i < len(self.drives):
            raise ValueError(f"axis must be 0..{len(self.drives) - 1}, got {i}")
        return i

    def command(self, req: dict) -> dict:
        cmd = req.get("cmd")
        on = bool(req.get("on", True))
        if cmd == "status":
            if self._trace is not None:
                self._trace.flush()           # the fail-safe log is complete up to now for whoever reads it
            return {"ok": True, "status": self.status()}
        if cmd == "silence_loadcells":
            self.silent_loadcells = on
        elif cmd == "silence_drive":
            self.silent_drive[self._axis(req)] = on
        elif cmd == "stop_vision":
            self.vision_stopped = on
        elif cmd == "drive_fault":
            i = self._axis(req)
            frames = self.drives[i].fault(req.get("code"))
            if not self.silent_drive[i]:
                self._queue(self.drive_bus[i], frames)
        elif cmd == "clear":
            self.silent_loadcells = False
            self.vision_stopped = False
            self.silent_drive = [False] * len(self.drives)
            self._clear_faults()
        elif cmd in FAULT_COMMANDS:
            self._fault_command(cmd, req)
        elif cmd == "stop":
            self.stop_flag = True
        elif cmd == "free_run":
            res = self.free_run(req.get("duration", self.free_run_after_disconnect or 2.0))
            if self._trace is not None:
                self._trace.flush()
            log.info("control: %s", req)
            return {"ok": True, **res}
        elif cmd == "trace":
            self.open_trace(str(req["path"]))
        else:
            raise ValueError(f"unknown command {cmd!r}")
        log.info("control: %s", req)
        return {"ok": True, "t": self.t}

    # ---- status ----------------------------------------------------------------------------------------------
    def status(self) -> dict:
        p = self.plant
        c = self.cost
        return {
            "rig": self.rig.name, "mode": self.mode, "ideal": self.ideal, "protocol": self.protocol,
            "counters": dict(self.counters),
            "t": self.t, "plant_time": p.t, "started": self.started, "frozen": self.frozen,
            "released_at": self.released_at,
            "q": p.q.tolist(), "qd": p.qd.tolist(), "tension": p.tau.tolist(), "tau_m": p.tau_m.tolist(),
            "omega": p.omega.tolist(),
            "min_tension": None if math.isinf(self.min_tension) else self.min_tension,
            "max_tension": None if math.isinf(self.max_tension) else self.max_tension,
            "slack_events": int(p.slack_events),
            "drives": [d.describe() for d in self.drives],
            "drive_states": [drive_state_name(d) for d in self.drives],
            "brakes": {"enabled": self.brakes["enabled"], "locked": [lk is not None for lk in p.locks]},
            "events": list(self.events)[-50:], "free_runs": self.free_runs,
            "faults": {"silent_loadcells": self.silent_loadcells, "silent_drive": list(self.silent_drive),
                       "vision_stopped": self.vision_stopped, **self._fault_state()},
            "cycle_cost_us": {"mean": c["sum_us"] / c["n"] if c["n"] else None, "max": c["max_us"], "n": c["n"]},
        }

    def write_status(self, path) -> None:
        tmp = f"{path}.tmp"
        with open(tmp, "w") as f:
            json.dump(self.status(), f, indent=1)
        os.replace(tmp, path)

    # ---- lockstep --------------------------------------------------------------------------------------------
    def _reply(self) -> None:
        """One reply round at sim time self.t: drive feedback, queued event frames, vision, barrier, load cells."""
        self._update_feedback()
        t = self.t
        for b in self.drive_buses:
            out = list(self._queued.pop(b, ()))
            if out:
                self._send(b, out)
            for i in self.devs_on[b]:
                d = self.drives[i]
                frames = d.sync_frames() if isinstance(d, SimCia402Device) else []
                frames += d.tick(t)
                self._send(b, frames, axis=i)
        for b, out in list(self._queued.items()):
            self._send(b, out)
        self._queued.clear()
        self._vision_step(t, 0.0)
        w1 = time.perf_counter()
        self._barrier()
        self._barrier_s += time.perf_counter() - w1
        if not self.silent_loadcells:
            frames = self._loadcell_frames()
            self._send(self.lc_bus, frames, count_echo=False)
            self.counters["loadcell_frames"] += len(frames)

    def _barrier(self) -> None:
        """Wait until the hub has delivered our drive frames of this round (their echoes are back)."""
        if not any(self._outstanding.values()):
            return
        deadline = time.monotonic() + self.barrier_timeout
        while any(self._outstanding.values()):
            left = deadline - time.monotonic()
            if left <= 0:
                self.counters["barrier_timeouts"] += 1
                for b in self._outstanding:
                    self._outstanding[b] = 0
                return
            fds = [self.buses[b] for b, n in self._outstanding.items() if n > 0]
            try:
                r, _, _ = select.select(fds, [], [], left)
            except InterruptedError:
                continue
            for bus in r:
                name = self._name_of[id(bus)]
                while self._outstanding[name] > 0:
                    msg = bus.recv(0)
                    if msg is None:
                        break
                    if msg.is_rx:   # a controller frame during our reply (unusual): keep it for the round logic
                        self._early.setdefault(name, deque()).append(msg)
                    else:
                        self._on_frame(name, msg)

    def _round(self) -> None:
        """Every drive bus has delivered its SYNC: one lockstep round."""
        c0 = time.perf_counter()
        self._barrier_s = 0.0
        self.counters["rounds"] += 1
        cycle, self._cmd_seen = self._cmd_seen, False
        if not cycle:
            # bare SYNC round (no command frame): drive feedback only, no time, no vision, no load cells
            self.counters["bare_rounds"] += 1
            self._update_feedback()
            for b in self.drive_buses:
                for i in self.devs_on[b]:
                    d = self.drives[i]
                    if isinstance(d, SimCia402Device):
                        self._send(b, d.sync_frames(), axis=i)
            return
        if self.started:
            self.counters["run_rounds"] += 1
            self._advance(self.T)
        else:
            self.counters["setup_rounds"] += 1
            if self.all_enabled():
                self.started = True
                log.info("all drives enabled: t = 0 round (setup rounds before it: %d)",
                         self.counters["setup_rounds"] - 1)
            # while not started: plant frozen, time stays 0; keep the tensions in step with the torques
            p = self.plant
            p.tau_m = self.applied_torque()
            p.measure()
        self._reply()
        self._account_cost(c0, self._barrier_s)   # our work, not the wait for the hub

    # ---- free run (lockstep without a controller) -------------------------------------------------------------
    def controller_gone(self) -> bool:
        """Lockstep on a sim_bus hub: True when no client but this robot is left on any drive bus (the hub's
        per-channel client count); False when it cannot tell (another bus interface, the hub unreachable)."""
        if self.bus_interface != "sim_bus" or self.socket_path is None:
            return False
        from .control import HubControl
        try:
            with HubControl(self.socket_path, timeout=1.0) as hc:
                chans = hc.request("stats")["channels"]
        except (OSError, RuntimeError, KeyError):
            return False
        names = {b: self.raw["can"]["buses"][b].get("channel", b) for b in self.drive_buses}
        return all(int(chans.get(ch, {}).get("clients", 0)) <= 1 for ch in names.values())

    def free_run(self, duration: float) -> dict:
        """Lockstep: advance sim time by ``duration`` (whole periods) as if the controller's SYNCs kept coming
        with no new command: per period every CiA 402 drive gets a SYNC (its latched RPDO, i.e. the last
        command, stays applied), the plant, the brakes and the fail-safe log advance, and every drive's clock
        ticks (ODrive watchdog, heartbeat consumers). The drives' answers are counted, not sent: nobody is there
        to read them, and a stopped controller's socket would only fill up. For a controller that died (run
        after its hub clients left, ``[sim_robot] free_run``) or froze (the control command ``free_run``), so
        that the drive-side timeouts, which count sim time, can fire."""
        if not self.lockstep:
            raise ValueError("free_run is for lockstep: in real time the simulated robot's clock runs anyway")
        if isinstance(duration, bool) or not isinstance(duration, (int, float)) or not 0 < duration <= 3600:
            raise ValueError(f"free_run duration must be in (0, 3600] s, got {duration!r}")
        n = int(round(duration / self.T))
        sync = can.Message(arbitration_id=SYNC_ID, is_extended_id=False, data=b"", is_rx=True,
                           timestamp=time.time())
        frames = 0
        t0 = self.t
        for _ in range(n):
            for d in self.drives:
                if isinstance(d, SimCia402Device):
                    frames += len(d.on_frame(sync))
            self._advance(self.T)
            self._update_feedback()
            for d in self.drives:
                out = d.sync_frames() if isinstance(d, SimCia402Device) else []
                frames += len(out) + len(d.tick(self.t))
        self._log_drive_states()
        self._event(t0, -1, free_run=float(duration))
        self.free_runs += 1
        self.counters["free_run_rounds"] += n
        self.counters["free_run_frames"] += frames
        log.info("free run: t %.4f -> %.4f s, drives %s", t0, self.t, [drive_state_name(d) for d in self.drives])
        return {"t0": t0, "t": self.t, "rounds": n, "drives": [drive_state_name(d) for d in self.drives]}

    def _run_lockstep(self, duration, stop_event, status_file) -> None:
        synced = {b: False for b in self.drive_buses}
        self._name_of = {id(bus): name for name, bus in self.buses.items()}
        self._early: dict[str, deque] = {}
        all_buses = list(self.buses.items())
        ctl = [] if self._ctl is None else [self._ctl]
        next_status = time.monotonic() + 1.0
        idle_since, next_probe = None, 0.0
        while not self.stop_flag and not (stop_event is not None and stop_event.is_set()):
            if duration is not None and self.t >= duration - EPS:
                log.info("duration %.3f s of sim time reached", duration)
                break
            # frames kept from a barrier wait first
            for name, q in list(self._early.items()):
                while q and not synced.get(name, False):
                    if self._on_frame(name, q.popleft()) and name in synced:
                        synced[name] = True
            if synced and all(synced.values()):
                self._round()
                for b in synced:
                    synced[b] = False
                continue
            fds = ctl + [bus for name, bus in all_buses if not synced.get(name, False)]
            try:
                r, _, _ = select.select(fds, [], [], 0.05)
            except InterruptedError:
                continue
            if any(obj is not self._ctl for obj in r):      # control commands do not count: a frame does
                idle_since = None
            elif self.started and self.free_run_after_disconnect > 0 and not self._gone_handled:
                now = time.monotonic()
                idle_since = now if idle_since is None else idle_since
                if now - idle_since >= 0.25 and now >= next_probe:
                    next_probe = now + 0.25
                    if self.controller_gone():
                        # drives still enabled: their own timeouts must get the time to fire; all disabled (a
                        # controller that stopped properly): only the brakes' time to lock
                        dur = self.free_run_after_disconnect
                        if all(brake_wanted(d) for d in self.drives):
                            dur = min(dur, self.brakes["delay"] + self.brakes["rise"] + 10 * self.T)
                        log.warning("the controller has left the drive buses at t=%.4f s: free run of %.3f s",
                                    self.t, dur)
                        self._gone_handled = True
                        self.free_run(dur)
                        for b in synced:
                            synced[b] = False
            for obj in r:
                if obj is self._ctl:
                    self._on_ctl()
                    continue
                name = self._name_of[id(obj)]
                for _ in range(256):
                    if synced.get(name, False):
                        break   # frames after this bus' SYNC belong to the next round: leave them queued
                    msg = obj.recv(0)
                    if msg is None:
                        break
                    if self._on_frame(name, msg) and name in synced:
                        synced[name] = True
            if status_file and time.monotonic() >= next_status:
                self.write_status(status_file)
                next_status = time.monotonic() + 1.0

    # ---- realtime --------------------------------------------------------------------------------------------
    def _sync_time(self, msg) -> float:
        """The monotonic time a SYNC ended on the bus (its receive stamp; sim_bus and socketcan stamp frames on
        the wall clock), kept between the last SYNC step and now: a stamp from a clock that was stepped or
        slewed meanwhile must not move the plant backwards or ahead of the wall clock."""
        now = time.monotonic()
        ts = getattr(msg, "timestamp", None)
        if not ts:
            return now
        t = ts - self._epoch
        if t > now or t < self._last_sync_step or t < now - 0.25:
            return now
        return t

    def _step_to_sync(self, msg) -> None:
        """Real time, on a drive SYNC: advance the plant to the SYNC's time with the torques applied until then
        (the drives then apply the torques latched for this SYNC and report the state at this instant, as a
        synchronous drive samples and applies on SYNC). The second bus's SYNC of the same cycle, < T/2 later,
        reuses the step."""
        at = self._sync_time(msg)
        if at - self._last_sync_step < 0.5 * self.T:
            return
        self._last_sync_step = at
        c0 = time.perf_counter()
        t_target = at - self.t0_mono
        if t_target > self.t + EPS:
            self._advance(t_target - self.t)
            self._update_feedback()
            self.counters["sync_steps"] += 1
        self._account_cost(c0)

    def _catch_up_sync(self, bus_name: str, msg) -> None:
        """A SYNC the robot reached late, with a newer one of the same bus waiting behind it: what the drives
        do with it physically (the plant advanced to its time, the torques latched for it applied), without the
        answers (TPDOs, load-cell frames) that would all be stale by now. So the torques of a late stretch reach
        the plant at the times a drive would have applied them. Skipping these SYNCs altogether (session 4)
        integrated the whole stretch with the torque from before it: a delay of the actuation by the stretch,
        which the closed loop does not tolerate beyond ~3 ms (docs/sim_robot.md)."""
        idx = self.devs_on.get(bus_name)
        if not idx or not self.step_on_sync or self.lockstep:
            return
        self._step_to_sync(msg)
        for i in idx:
            d = self.drives[i]
            if isinstance(d, SimCia402Device) and not self.silent_drive[i]:
                d._apply_latched()

    def _account_cost(self, c0: float, excluded_s: float = 0.0) -> None:
        """Add one round's compute, from perf_counter() value c0 to now less ``excluded_s`` of waiting, to the
        cycle-cost statistics."""
        us = (time.perf_counter() - c0 - excluded_s) * 1e6
        c = self.cost
        c["n"] += 1
        c["sum_us"] += us
        c["max_us"] = max(c["max_us"], us)

    def _on_batch(self, bus_name: str, batch: list) -> None:
        """Real time: the frames one bus had waiting, in order. When the robot fell behind (several SYNCs of
        the same bus waiting), only the newest SYNC is acted on: the RPDOs before the older ones are latched and
        overwritten as on the drive, but the older SYNCs' plant steps, TPDOs and load-cell answers, all stale
        by now, are skipped and counted (``sync_coalesced``). A stand-in that queued them would answer later
        and later, until the controller's sensor timeouts trip (seen on a machine 5x slower than usual)."""
        if len(batch) > 1:
            syncs = [j for j, msg in enumerate(batch) if _is_sync(msg)]
            if len(syncs) > 1:
                self.counters["sync_coalesced"] += len(syncs) - 1
                skip = set(syncs[:-1])
                for j, msg in enumerate(batch):
                    if j in skip:
                        self.counters["frames_rx"] += 1
                        self._catch_up_sync(bus_name, msg)
                        continue
                    self._on_frame(bus_name, msg)
                return
        for msg in batch:
            self._on_frame(bus_name, msg)

    def _rt_begin(self, duration=None, status_file=None) -> None:
        """Real time starts now (t = 0 at this monotonic instant)."""
        self.t0_mono = time.monotonic()
        self._rt_k = 0
        self._rt_next = self.t0_mono
        self._rt_next_status = self.t0_mono + 1.0
        self._rt_next_lc = self.t0_mono
        self._rt_duration = duration
        self._rt_status_file = status_file

    def _rt_poll(self, now: float) -> float | None:
        """Real time: run the 1 kHz round if it is due at monotonic ``now``; returns when the next one is due, or
        None once the run is over (duration reached or a stop command)."""
        if self.stop_flag:
            return None
        if now < self._rt_next:
            return self._rt_next
        c0 = time.perf_counter()
        T = self.T
        t0 = self.t0_mono
        # plant step(s) to this deadline; missed deadlines are integrated in one go (plant time = wall)
        m = int((now - self._rt_next) // T)
        if m:
            self.counters["overruns"] += 1
        self._rt_k += m
        t_target = self._rt_k * T
        if now - self._last_sync_step > 1.5 * T and t_target > self.t + EPS:
            self._advance(t_target - self.t)
            self._update_feedback()
        t_wall = now - t0
        for i, d in enumerate(self.drives):
            self._send(self.drive_bus[i], d.tick(t_wall), axis=i)
        self._vision_step(self.t, t0)
        if self.lc_trigger != "sync" and now >= self._rt_next_lc:
            if not self.silent_loadcells:
                frames = self._loadcell_frames()
                self._send(self.lc_bus, frames)
                self.counters["loadcell_frames"] += len(frames)
            self._rt_next_lc += self.amp.period
            if self._rt_next_lc < now:
                self._rt_next_lc = now + self.amp.period
        self.counters["rounds"] += 1
        self._account_cost(c0)
        self._rt_k += 1
        self._rt_next = t0 + self._rt_k * T
        duration = self._rt_duration
        if duration is not None and self.t >= duration - EPS:
            log.info("duration %.3f s reached", duration)
            self.stop_flag = True
            return None
        if self._rt_status_file and now >= self._rt_next_status:
            self.write_status(self._rt_status_file)
            self._rt_next_status = now + 1.0
        return self._rt_next

    def _run_realtime(self, duration, stop_event, status_file) -> None:
        self._name_of = {id(bus): name for name, bus in self.buses.items()}
        from drivers.bus import fast_recv
        self._fast_recv = {id(bus): fast_recv(bus) for bus in self.buses.values()}
        self._rt_begin(duration, status_file)
        while not (stop_event is not None and stop_event.is_set()):
            nxt = self._rt_poll(time.monotonic())
            if nxt is None:
                break
            timeout = max(0.0, nxt - time.monotonic())
            try:
                r, _, _ = select.select(([] if self._ctl is None else [self._ctl]) + list(self.buses.values()),
                                        [], [], timeout)
            except InterruptedError:
                continue
            for obj in r:
                if obj is self._ctl:
                    self._on_ctl()
                    continue
                name = self._name_of[id(obj)]
                recv = self._fast_recv[id(obj)]
                batch = []
                for _ in range(256):
                    msg = recv()
                    if msg is None:
                        break
                    batch.append(msg)
                self._on_batch(name, batch)

    # ---- inside the hub's process (bus_interface="local", sim_bus.hub.Hub.attach_node) -------------------------
    def hub_poll(self, now: float) -> float | None:
        nxt = self._rt_poll(now)
        if nxt is None and self._hub is not None:
            self._hub.detach_node(self)
            self._hub.stop()       # the robot is the rig: when it ends, its hub ends with it
        return nxt

    def hub_fds(self) -> dict:
        return {} if self._ctl is None else {self._ctl.fileno(): self._on_ctl}

    def run(self, duration: float | None = None, stop_event: threading.Event | None = None,
            status_file=None) -> dict:
        from cdpr_rt.system.rtsched import freeze_heap_if_main
        freeze_heap_if_main()
        try:
            if self.lockstep:
                self._run_lockstep(duration, stop_event, status_file)
            else:
                self._run_realtime(duration, stop_event, status_file)
        finally:
            st = self._finish(status_file)
        return st

    def _finish(self, status_file) -> dict:
        """End of a run: the final status, written to ``status_file`` (if any) and summarised in the log."""
        st = self.status()
        if status_file:
            try:
                self.write_status(status_file)
            except OSError as exc:
                log.error("cannot write the status file %s: %s", status_file, exc)
        log.info("stopped: %d rounds (%d run), t=%.4f s, released_at=%s, q=%s, cycle cost mean %.0f us",
                 st["counters"]["rounds"], st["counters"]["run_rounds"], st["t"], st["released_at"],
                 np.round(st["q"], 5).tolist(), st["cycle_cost_us"]["mean"] or 0.0)
        return st


def run_sim_robot(rig_path_or_rig, *, socket_path=None, mode: str = "lockstep", vision_port: int | None = None,
                  zenoh_connect=None, ideal: bool | None = None, duration: float | None = None,
                  status_file=None, stop_event: threading.Event | None = None, ready_event=None,
                  barrier_timeout: float = 0.05, bus_interface: str = "sim_bus", trace=None) -> dict:
    """Run the simulated robot until ``stop_event`` is set, a ``stop`` control command, or ``duration`` seconds
    of sim time; returns the final status dict (also written to ``status_file``).  ``ready_event`` (optional)
    is set once the buses and the control channel are open.  ``bus_interface``: see :class:`SimRobot`."""
    robot = SimRobot(rig_path_or_rig, socket_path=socket_path, mode=mode, vision_port=vision_port,
                     zenoh_connect=zenoh_connect, ideal=ideal, barrier_timeout=barrier_timeout,
                     bus_interface=bus_interface, trace=trace)
    robot.open()
    try:
        if ready_event is not None:
            ready_event.set()
        return robot.run(duration, stop_event, status_file)
    finally:
        robot.close()


def rig_bus_specs(rig) -> list[str]:
    """The hub's channel specs for the rig's [can.buses] ('NAME:BITRATE[:DATA_BITRATE]')."""
    specs = []
    for name, b in rig.raw["can"]["buses"].items():
        spec = f"{b.get('channel', name)}:{int(b.get('bitrate', 1_000_000))}"
        if b.get("fd"):
            spec += f":{int(b.get('data_bitrate', 5_000_000))}"
        specs.append(spec)
    return specs


def run_hosted(rig_path_or_rig, *, socket_path, vision_port: int | None = None, zenoh_connect=None,
               ideal: bool | None = None, duration: float | None = None, status_file=None, hub_kwargs=None,
               on_serving=None, trace=None) -> dict:
    """The sim_bus hub and the simulated robot in one process and one loop (real time only): the robot is a node
    of the hub's loop (Hub.attach_node) on local buses, so a frame between them costs no socket, no wake-up of
    a second process and no python-can message. The controller and every other client reach the hub at
    ``socket_path`` as before; the robot's control channel is ``socket_path + ".simctl"`` as before.

    With ``vision_port`` (or a Zenoh endpoint) the robot starts at once; without, the hub serves and the robot
    waits for the hub control command ``robot_start`` (``vision_port``: the controller's UDP port, known only
    once it has opened it), so that real time (t = 0, the drives' boot-up, the vision feed) starts when the
    controller is ready for it. The hub command ``robot_status`` returns the robot's status. Ends on SIGTERM /
    SIGINT (Hub.stop), a ``stop`` command to the robot, or ``duration``; returns the robot's final status."""
    from cdpr_rt.config import load_rig

    from .hub import Hub
    rig = rig_path_or_rig if hasattr(rig_path_or_rig, "raw") else load_rig(rig_path_or_rig)
    hub = Hub(socket_path, rig_bus_specs(rig), mode="realtime", auto_create=False, **(hub_kwargs or {}))
    robot = SimRobot(rig, socket_path=socket_path, mode="realtime", vision_port=vision_port,
                     zenoh_connect=zenoh_connect, ideal=ideal, bus_interface="local", hub=hub, trace=trace)
    state = {"started": False}

    def start(req=None, now=None):
        if state["started"]:
            raise ValueError("the simulated robot is already running")
        if req is not None and req.get("vision_port") is not None:
            vp = req["vision_port"]
            if isinstance(vp, bool) or not isinstance(vp, int) or not 0 < vp < 65536:
                raise ValueError(f"vision_port must be a UDP port number, got {vp!r}")
            robot.vision_port = vp
        robot.open()
        robot._rt_begin(duration, status_file)
        if status_file:
            robot.write_status(status_file)
        hub.attach_node(robot)
        state["started"] = True
        from cdpr_rt.system.rtsched import freeze_heap_if_main
        freeze_heap_if_main(collect=False)   # the robot's set-up objects, too (no collection: in the hub's loop)
        return {"ok": True}

    hub.commands["robot_start"] = start
    hub.commands["robot_status"] = lambda req, now: {"ok": True, "started": state["started"],
                                                      "status": robot.status()}
    try:
        hub.bind()
        if robot.vision_port or robot._zenoh_wanted:
            start()
        else:
            log.info("sim_bus hub at %s (channels %s) with the simulated robot inside; the robot starts on the hub "
                     "command robot_start", socket_path, ", ".join(sorted(hub.channels)))
        if on_serving is not None:
            on_serving(hub)
        hub.serve_forever()
    finally:
        st = robot._finish(status_file) if state["started"] else robot.status()
        robot.close()
        hub.stop()
    return st


# =============================================================================================================
# the fail-safe log, read back (bench/failsafe.py, tests/test_failsafe_lockstep.py)
# =============================================================================================================

ENABLED_STATES = ("OPERATION ENABLED", "CLOSED_LOOP_CONTROL")


def read_trace(path):
    """(events, samples) of a simulated robot's fail-safe log (SimRobot.open_trace); a line cut short by a kill
    is skipped."""
    events, samples = [], []
    with open(path) as f:
        for line in f:
            try:
                d = json.loads(line)
            except ValueError:          # a line cut by a kill
                continue
            (events.append(d["ev"]) if "ev" in d else samples.append(d))
    return events, samples


def failsafe_figures(events, samples, t_ev, window=2.0, n=4):
    """stop_ms (event -> last drive leaving its enabled state, None if one never did or none was enabled at the
    event), excursion_mm and min_tension over [t_ev, t_ev + window], the drives' last states, and
    ``enabled_at_event`` (how many drives were enabled at the event: fewer than n means the controller had
    stopped or faulted before it, and the case says nothing about the event)."""
    enabled = ENABLED_STATES
    state = [None] * n
    left = [None] * n
    at_event = None
    for e in events:
        if "state" in e and e["axis"] >= 0:
            if at_event is None and e["t"] > t_ev + 1e-9:
                at_event = sum(s in enabled for s in state)
            i = e["axis"]
            state[i] = e["state"]
            if e["state"] in enabled:
                left[i] = None
            elif left[i] is None and e["t"] >= t_ev - 1e-9:
                left[i] = e["t"]
    if at_event is None:
        at_event = sum(s in enabled for s in state)
    win = [s for s in samples if t_ev - 1e-9 <= s["t"] <= t_ev + window + 1e-9]
    if not win:
        return {"stop_ms": None, "excursion_mm": None, "min_tension": None, "drives_after": state, "samples": 0,
                "enabled_at_event": at_event}
    q0 = np.array(win[0]["q"][:2])
    exc = max(float(np.linalg.norm(np.array(s["q"][:2]) - q0)) for s in win)
    stop = None if any(s in enabled or s is None for s in state) or any(x is None for x in left) else \
        round((max(left) - t_ev) * 1000.0, 1)
    return {"stop_ms": stop, "excursion_mm": round(exc * 1000.0, 3),
            "min_tension": round(min(min(s["tension"]) for s in win), 3), "drives_after": state,
            "samples": len(win), "t_end": win[-1]["t"], "enabled_at_event": at_event}


# =============================================================================================================
# control-channel client
# =============================================================================================================

class SimRobotControl:
    """Client of the control channel (a Unix datagram socket at ``socket_path + ".simctl"``)."""

    def __init__(self, socket_path, timeout: float = 2.0):
        self.path = ctl_path(socket_path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("")           # Linux autobind (abstract address) so the robot can reply
        self.sock.settimeout(timeout)

    def request(self, cmd: str, **args) -> dict:
        self.sock.sendto(json.dumps({"cmd": cmd, **args}).encode(), self.path)
        reply = json.loads(self.sock.recv(1 << 20).decode())
        if not reply.get("ok"):
            raise RuntimeError(f"sim robot refused {cmd}: {reply.get('error')}")
        return reply

    def status(self) -> dict:
        return self.request("status")["status"]

    def silence_loadcells(self, on: bool = True) -> dict:
        return self.request("silence_loadcells", on=on)

    def silence_drive(self, axis: int, on: bool = True) -> dict:
        return self.request("silence_drive", axis=axis, on=on)

    def stop_vision(self, on: bool = True) -> dict:
        return self.request("stop_vision", on=on)

    def drive_fault(self, axis: int, code: int | None = None) -> dict:
        return self.request("drive_fault", axis=axis, **({} if code is None else {"code": code}))

    def clear(self) -> dict:
        return self.request("clear")

    # ---- fault injection (FAULT_COMMANDS) ----
    def at(self, t: float, cmd: str, **args) -> dict:
        """Apply control command ``cmd`` (with ``args``) when sim time reaches ``t`` (lockstep: exactly)."""
        return self.request("at", t=t, do={"cmd": cmd, **args})

    def loadcell_error(self, axis: int | None = None, scale: float = 1.0, offset: float = 0.0) -> dict:
        return self.request("loadcell_error", axis=axis, scale=scale, offset=offset)

    def push(self, force, duration: float | None = None) -> dict:
        return self.request("push", force=list(force), duration=duration)

    def inject_frames(self, bus: str, arbitration_id: int, data=b"", count: int = 1, rounds: int = 1) -> dict:
        return self.request("inject_frames", bus=bus, id=arbitration_id, data=list(data), count=count,
                            rounds=rounds)

    def hub(self, request: str, **args) -> dict:
        return self.request("hub", request=request, **args)

    def free_run(self, duration: float, timeout: float = 120.0) -> dict:
        """Lockstep: advance the robot's own sim time by ``duration`` without the controller (SimRobot.free_run);
        replies when done."""
        old = self.sock.gettimeout()
        self.sock.settimeout(timeout)
        try:
            return self.request("free_run", duration=duration)
        finally:
            self.sock.settimeout(old)

    def stop(self) -> dict:
        return self.request("stop")

    def wait_ready(self, timeout: float = 10.0) -> dict:
        """Poll ``status`` until the robot answers (after start-up)."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                return self.status()
            except (OSError, ValueError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.02)

    def close(self) -> None:
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# =============================================================================================================
# CLI
# =============================================================================================================

def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--rig", default="config/sim_planar4.toml", help="rig file (TOML)")
    parser.add_argument("--socket", default=None,
                        help="sim_bus hub socket path (required with --bus-config sim_bus); the control channel is "
                             "SOCKET.simctl")
    parser.add_argument("--bus-config", choices=BUS_INTERFACES, default="sim_bus",
                        help="sim_bus: every bus on the hub at --socket (default); rig: the rig's own [can.buses] "
                             "python-can config (e.g. socketcan vcan0..2); --socket then only names the control "
                             "channel (optional)")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument("--vision-port", type=int, default=None, help="UDP port of the controller's vision receiver")
    parser.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
                        help="publish vision over Zenoh, connecting to ENDPOINT (e.g. tcp/127.0.0.1:7447)")
    parser.add_argument("--ideal", action="store_true", default=None, help="no noise, no latency, no offsets")
    parser.add_argument("--duration", type=float, default=None, help="stop after this much sim time (s)")
    parser.add_argument("--status-file", default=None, help="JSON status, written every second and on exit")
    parser.add_argument("--barrier-timeout", type=float, default=0.05,
                        help="lockstep: max wait for our drive frames' echoes before the load cells (s)")
    parser.add_argument("--host-hub", action="store_true",
                        help="real time: be the sim_bus hub at --socket too, with the robot inside the hub's loop "
                             "(no sockets between them; the rig's buses are the hub's channels). Without "
                             "--vision-port the robot starts on the hub command robot_start")
    parser.add_argument("--trace", default=None, metavar="FILE",
                        help="fail-safe log (JSON lines): drive state changes, brake engagements, and the pose and "
                             "true tensions every [sim_robot] trace_dt of sim time (docs/sim_robot.md)")
    parser.add_argument("--log-level", default="INFO")
    parser.add_argument("--error-file", default=None, help=argparse.SUPPRESS)   # cdpr-rt run: start-up error here
    return parser


def _refuse(args, exc) -> int:
    """An error as one line (config, socket in use, bus), exit code 2: during start-up (no status file written
    yet) to --error-file when the parent gave one (the parent prints it), else to stderr."""
    msg = str(exc).split("\n")[0] or type(exc).__name__
    path = getattr(args, "error_file", None)
    status = getattr(args, "status_file", None)
    if path and not (status and os.path.exists(status)):
        try:
            with open(path, "w") as f:
                f.write(msg + "\n")
            return 2
        except OSError:
            pass
    print(f"cdpr-rt sim-robot: {msg}", file=sys.stderr, flush=True)
    return 2


def run_from_args(args) -> int:
    die_with_parent()       # started with lifeline.child_env() (cdpr-rt run): end with the process that started us
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO), stream=sys.stderr,
                        format="%(asctime)s sim_robot %(levelname)s: %(message)s")
    stop = threading.Event()

    def _term(signum, frame):
        stop.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _term)
        signal.signal(signal.SIGINT, _term)
    bus_config = getattr(args, "bus_config", "sim_bus")
    if args.mode == "realtime":
        from cdpr_rt.system.rtsched import set_timer_slack
        set_timer_slack(1)     # the 1 kHz rounds start on time, not up to 50 us late
    if bus_config == "sim_bus" and not args.socket:
        return _refuse(args, "--socket is required with --bus-config sim_bus")
    try:
        rig = load_rig(args.rig)        # a bad rig: one line naming the key, before any socket is opened
    except ConfigError as exc:
        return _refuse(args, exc)
    if getattr(args, "host_hub", False):
        if args.mode != "realtime" or bus_config != "sim_bus":
            return _refuse(args, "--host-hub needs --mode realtime and the sim_bus buses")
        box = {}

        def _term_hub(signum, frame):
            stop.set()
            if "hub" in box:
                box["hub"].stop()

        def _serving(hub):
            box["hub"] = hub
            if stop.is_set():
                hub.stop()

        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, _term_hub)
            signal.signal(signal.SIGINT, _term_hub)
        try:
            run_hosted(rig, socket_path=args.socket, vision_port=args.vision_port,
                       zenoh_connect=args.zenoh_connect, ideal=args.ideal, duration=args.duration,
                       status_file=args.status_file, on_serving=_serving, trace=getattr(args, "trace", None))
        except (OSError, ValueError, RuntimeError, can.CanError) as exc:
            return _refuse(args, exc)
        return 0
    try:
        run_sim_robot(rig, socket_path=args.socket, mode=args.mode, vision_port=args.vision_port,
                      zenoh_connect=args.zenoh_connect, ideal=args.ideal, duration=args.duration,
                      status_file=args.status_file, stop_event=stop, barrier_timeout=args.barrier_timeout,
                      bus_interface=bus_config, trace=getattr(args, "trace", None))
    except (OSError, ValueError, can.CanError) as exc:
        return _refuse(args, exc)
    return 0


def main(argv=None) -> int:
    parser = add_arguments(argparse.ArgumentParser(prog="python -m sim_bus.sim_robot",
                                                   description="simulated CDPR on the sim_bus virtual CAN bus"))
    return run_from_args(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
