"""The simulated robot: set-up from the rig file, its buses, the plant advanced with the drives' torques, the
brakes and the fail-safe log, the sensors (drive feedback, load cells, vision), frame handling, the control
channel's commands and the status. Lockstep and real-time pacing are mixins (lockstep.py, realtime.py), fault
injection another (faults.py)."""

from __future__ import annotations

import json
import logging
import math
import os
import socket
import threading
import time
from collections import deque

import can
import numpy as np
import zenoh

from cdpr_rt.config import load_rig
from cdpr_rt.model.dynamics import gravity
from cdpr_rt.sim.plant import PlanarStepper, SpatialStepper
from cdpr_rt.system.rtsched import freeze_heap_if_main
from drivers.bus import SYNC_ID, bus_kwargs, python_can_config
from drivers.cia402 import cia402_options
from drivers.drive import axis_configs
from drivers.frames import fd_buses
from drivers.loadcell import loadcell_options, resolve_path
from drivers.odrive import odrive_options, watchdog_policy
from drivers.vision import UdpPoseSender, encode_pose, zenoh_config, zenoh_key
from sim_bus.devices import LoadCellAmp

from .adapters import ODRIVE_STATE_CMDS, SimCia402Device, SimODriveAxis, brake_wanted, drive_state_name
from .brakes import BrakedPlant, brake_options
from .bus import BUS_INTERFACES, EPS, SocketcanEchoAware, is_sync
from .control_channel import ctl_path
from .faults import FAULT_COMMANDS, FaultInjection
from .fixture import Fixture
from .lockstep import LockstepPacing
from .realtime import RealtimePacing

log = logging.getLogger("sim_robot")


def _sim_cfg(rig) -> dict:
    sr = rig.raw.get("sim_robot", {}) or {}
    if not isinstance(sr, dict):
        raise ValueError(f"{rig.source}: [sim_robot] must be a table")
    return sr


class SimRobot(Fixture, FaultInjection, LockstepPacing, RealtimePacing):
    """One simulated robot on the hub at ``socket_path``; :meth:`run` serves it until stopped.

    ``bus_interface="sim_bus"`` (default): every bus on the sim_bus hub at ``socket_path``.  ``"rig"``: the rig's
    own ``[can.buses.NAME]`` python-can configuration as given (e.g. socketcan vcan0..2 in the VM); then
    ``socket_path`` (optional) only names the control channel, ``socket_path + ".simctl"``; None: no control
    channel.  Construct, then ``open()``, ``run(...)``, ``close()`` (or use :func:`run_sim_robot`)."""

    def __init__(
        self,
        rig,
        *,
        socket_path=None,
        mode: str = "lockstep",
        vision_port: int | None = None,
        zenoh_connect=None,
        ideal: bool | None = None,
        barrier_timeout: float = 0.05,
        fast_plant: bool = True,
        bus_interface: str = "sim_bus",
        hub=None,
        trace=None,
    ):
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
        self._epoch = time.time() - time.monotonic()  # frame stamps (wall clock) -> monotonic

        # plant, frozen on the fixture at q0 until released; winches with holding brakes
        self.brakes = brake_options(rig)
        self.plant = BrakedPlant(rig, self.brakes)
        # real time may integrate with a longer step than the offline simulation's plant_dt (lockstep keeps
        # plant_dt, so that it matches the offline run): the RK4 step is most of the robot's compute per cycle
        rt_dt = sr.get("realtime_plant_dt")
        if rt_dt is not None:
            if isinstance(rt_dt, bool) or not isinstance(rt_dt, (int, float)) or not 0 < rt_dt <= 0.01:
                raise ValueError(
                    f"{rig.source}: [sim_robot].realtime_plant_dt must be a step in (0, 0.01] s, got {rt_dt!r}"
                )
            if not self.lockstep:
                self.plant.dt = float(rt_dt)
        self.q0 = self.plant.q.copy()
        self.G = gravity(self.plant.body, self.plant.q)
        # the plant's fast kernel (cdpr_rt/sim/plant.py; tied to Plant by tests), or the reference itself
        self.stepper = (PlanarStepper if rig.dof == 3 else SpatialStepper)(self.plant) if fast_plant else None
        self.frozen = True
        self.released_at: float | None = None
        self._init_fixture(rig)  # the release rules (fixture.py)
        self.l0 = self.plant.geometry.lengths(self.q0)

        # drives
        self.axes = axis_configs(self.raw)
        dcfg = self.raw["can"]["drives"]
        self.protocol = dcfg["protocol"]
        signs = sr.get("winding_sign", [a.sign for a in self.axes])  # the true wiring (default: as configured)
        self.drives = []
        if self.protocol == "cia402":
            opt = cia402_options(dcfg)
            for a in self.axes:
                d = SimCia402Device(
                    a.node,
                    gear_ratio=a.gear_ratio,
                    winding_sign=int(signs[a.index]),
                    rated_torque=a.rated_torque,
                    vel_counts_per_rev_s=opt["vel_counts_per_rev_s"],
                    pos_counts_per_rev=opt["pos_counts_per_rev"],
                )
                d.defer_tpdo = self.lockstep
                self.drives.append(d)
        elif self.protocol == "odrive":
            opt = odrive_options(dcfg)
            fw = str(sr.get("odrive_firmware", "0.6.9"))
            try:
                fw_t = tuple(int(v) for v in fw.split("."))
                if len(fw_t) != 3:
                    raise ValueError
            except ValueError:
                raise ValueError(
                    f"{rig.source}: [sim_robot].odrive_firmware must be 'MAJOR.MINOR.REVISION', got {fw!r}"
                ) from None
            wd = sr.get("odrive_watchdog", False)  # as shipped: off
            wdt = sr.get("odrive_watchdog_timeout", watchdog_policy(self.raw)[1])
            if not isinstance(wd, bool) or isinstance(wdt, bool) or not isinstance(wdt, (int, float)) or wdt < 0:
                raise ValueError(
                    f"{rig.source}: [sim_robot].odrive_watchdog must be true/false and "
                    f"odrive_watchdog_timeout a duration >= 0 s"
                )
            for a in self.axes:
                self.drives.append(
                    SimODriveAxis(
                        a.node,
                        gear_ratio=a.gear_ratio,
                        winding_sign=int(signs[a.index]),
                        encoder_ms=opt["encoder_ms"],
                        heartbeat_ms=opt["heartbeat_ms"],
                        torque_limit=a.max_torque / a.gear_ratio,
                        firmware=fw_t,
                        enable_watchdog=wd,
                        watchdog_timeout=float(wdt),
                        endpoints=opt["watchdog_endpoints"],
                    )
                )
        else:
            raise ValueError(f"[can.drives].protocol must be 'cia402' or 'odrive', got {self.protocol!r}")
        self.drive_bus = [a.bus for a in self.axes]
        self.drive_buses = sorted(set(self.drive_bus))
        # buses with fd = true: the devices' frames go out there as CAN FD with bit rate switching (_send)
        self.fd_buses = fd_buses(self.raw)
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
        lo = loadcell_options(self.raw)
        self.lc_bus = lo["bus"]
        self.lc_trigger = lo.get("trigger", "timer")  # "sync": realtime, the amplifier answers each SYNC
        rate = lo["rate_hz"] or 1000.0
        self.amp = LoadCellAmp(
            str(resolve_path(str(lo["dbc"]))), lo["messages"], lo["offset"], lo["gain"], rate_hz=float(rate)
        )

        # vision
        self.vision_port = vision_port
        self.zenoh_connect = list(zenoh_connect) if zenoh_connect else None
        vis = self.raw.get("vision", {}) or {}
        if (
            self.vision_port is None
            and not self.zenoh_connect
            and vis.get("transport", "udp") == "udp"
            and isinstance(vis.get("port"), int)
            and vis["port"] > 0
        ):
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
        self._gone_handled = False  # the free run after the controller left has been done

        # fault hooks
        self.silent_loadcells = False
        self.silent_drive = [False] * len(self.drives)
        self.vision_stopped = False
        self._queued: dict[str, list[can.Message]] = {}
        self._init_faults()

        # run state
        self.t = 0.0  # sim time (lockstep: k*T from the t=0 round; realtime: monotonic - t0)
        self.t0_mono = 0.0  # realtime: monotonic time of t = 0
        self.started = False  # lockstep: the t=0 round has happened
        self.stop_flag = False
        self.buses: dict[str, can.BusABC] = {}
        self.counters = {
            "rounds": 0,
            "bare_rounds": 0,
            "setup_rounds": 0,
            "run_rounds": 0,
            "frames_rx": 0,
            "frames_tx": 0,
            "echo_rx": 0,
            "error_frames": 0,
            "send_fail": 0,
            "vision_sent": 0,
            "vision_fail": 0,
            "loadcell_frames": 0,
            "barrier_timeouts": 0,
            "ctl_commands": 0,
            "overruns": 0,
            "sync_coalesced": 0,
            "plant_steps": 0,
            "sync_steps": 0,
            "free_run_rounds": 0,
            "free_run_frames": 0,
        }
        self.min_tension = math.inf
        self.max_tension = -math.inf
        self.cost = {"n": 0, "sum_us": 0.0, "max_us": 0.0}
        self._outstanding = {b: 0 for b in self.drive_buses}
        self._ctl = None
        self._udp = None
        self._zenoh = None
        self._pub = None

    # ---- set-up ----------------------------------------------------------------------------------------------
    def open(self) -> SimRobot:
        try:
            for name, cfg in self.raw["can"]["buses"].items():
                if self._hub is not None:
                    self._epoch = self._hub._epoch
                    bus = self._hub.local_bus(cfg.get("channel", name), name=f"sim_robot:{name}")
                    bus.handler = lambda frames, _n=name: self._on_batch(_n, frames)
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
                if (kw.get("interface") or python_can_config(name, cfg)["interface"]) == "socketcan":
                    bus = SocketcanEchoAware(bus, kw.get("channel"))
                elif isinstance(getattr(bus, "hub_epoch", None), float):
                    self._epoch = bus.hub_epoch  # the hub's own offset of its frame stamps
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
                self._udp = UdpPoseSender(int(self.vision_port))
            elif self._zenoh_wanted:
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
        log.info(
            "sim robot %s: %s, %d %s drives on %s, load cells on %s, buses %s, vision %s, ideal=%s",
            self.rig.name,
            self.mode,
            len(self.drives),
            self.protocol,
            self.drive_buses,
            self.lc_bus,
            {"sim_bus": "sim_bus hub", "local": "inside the sim_bus hub"}.get(self.bus_interface, "of the rig"),
            f"udp:{self.vision_port}" if self._udp else ("zenoh" if self._pub else "off"),
            self.ideal,
        )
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
        if bus_name in self.fd_buses:
            for m in msgs:
                if not m.is_remote_frame:  # CAN FD has no remote frames: a classic one is valid on an FD bus
                    m.is_fd = m.bitrate_switch = True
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
        """Apply the drives' present torques for ``duration`` (plant frozen on the fixture until released:
        fixture.py)."""
        self._fault_tick()
        p = self.plant
        if self.frozen:
            # brakes work on the fixture too: a disabled drive's closing brake takes the load from its held
            # torque (applied_torque) once it engages, as on the moving plant below
            p.t = self.t
            self._update_brakes(self.t)
        tau_m = self.applied_torque()
        t_end = self.t + duration
        if self.frozen:
            self._release_check(tau_m)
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
        self._trace.write(
            json.dumps(
                {
                    "t": round(self.t, 6),
                    "q": [round(v, 7) for v in p.q.tolist()],
                    "tension": [round(v, 3) for v in p.tau.tolist()],
                    "locked": [lk is not None for lk in p.locks],
                }
            )
            + "\n"
        )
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
            lengths = st.lengths  # computed by the step's measurement
        else:
            lengths = p.geometry.lengths(p.q).tolist()
        rp, l0 = p.rp, self.l0
        om = p.omega.tolist()
        for i, d in enumerate(self.drives):
            d.set_feedback(om[i], -(lengths[i] - float(l0[i])) / rp)  # winding in shortens the cable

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
        if (
            bus_name == self.lc_bus
            and msg.arbitration_id == SYNC_ID
            and not msg.data
            and not self.lockstep
            and self.lc_trigger == "sync"
        ):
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
        sync = is_sync(msg)  # (echoes and error frames have returned above)
        if sync and self.step_on_sync and not self.lockstep:
            self._step_to_sync(msg)
        if not sync and msg.arbitration_id in self.cmd_ids.get(bus_name, ()) and not msg.is_remote_frame:
            self._cmd_seen = True
            self._gone_handled = False
        out = []  # every drive's answer on this bus, sent together (one datagram on sim_bus)
        for i in idx:
            d = self.drives[i]
            if sync and not isinstance(d, SimCia402Device):
                continue  # the sim-only SYNC of ODrive rigs is not an ODrive frame
            replies = d.on_frame(msg)
            if (
                self.lockstep
                and isinstance(d, SimODriveAxis)
                and not msg.is_remote_frame
                and msg.arbitration_id >> 5 == d.node
                and msg.arbitration_id & 0x1F in ODRIVE_STATE_CMDS
            ):
                replies = list(replies) + d.status_frames()  # set-up/arming answered at once (no SYNC needed)
            if replies and not self.silent_drive[i]:
                out.extend(replies)
        self._send(bus_name, out)
        return sync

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
                self._trace.flush()  # the fail-safe log is complete up to now for whoever reads it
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
            "rig": self.rig.name,
            "mode": self.mode,
            "ideal": self.ideal,
            "protocol": self.protocol,
            "counters": dict(self.counters),
            "t": self.t,
            "plant_time": p.t,
            "started": self.started,
            "frozen": self.frozen,
            "released_at": self.released_at,
            "released_by": self.released_by,
            "q": p.q.tolist(),
            "qd": p.qd.tolist(),
            "tension": p.tau.tolist(),
            "tau_m": p.tau_m.tolist(),
            "omega": p.omega.tolist(),
            "min_tension": None if math.isinf(self.min_tension) else self.min_tension,
            "max_tension": None if math.isinf(self.max_tension) else self.max_tension,
            "slack_events": int(p.slack_events),
            "drives": [d.describe() for d in self.drives],
            "drive_states": [drive_state_name(d) for d in self.drives],
            "brakes": {"enabled": self.brakes["enabled"], "locked": [lk is not None for lk in p.locks]},
            "events": list(self.events)[-50:],
            "free_runs": self.free_runs,
            "faults": {
                "silent_loadcells": self.silent_loadcells,
                "silent_drive": list(self.silent_drive),
                "vision_stopped": self.vision_stopped,
                **self._fault_state(),
            },
            "cycle_cost_us": {"mean": c["sum_us"] / c["n"] if c["n"] else None, "max": c["max_us"], "n": c["n"]},
        }

    def write_status(self, path) -> None:
        tmp = f"{path}.tmp"
        with open(tmp, "w") as f:
            json.dump(self.status(), f, indent=1)
        os.replace(tmp, path)

    def _account_cost(self, c0: float, excluded_s: float = 0.0) -> None:
        """Add one round's compute, from perf_counter() value c0 to now less ``excluded_s`` of waiting, to the
        cycle-cost statistics."""
        us = (time.perf_counter() - c0 - excluded_s) * 1e6
        c = self.cost
        c["n"] += 1
        c["sum_us"] += us
        c["max_us"] = max(c["max_us"], us)

    # ---- running ---------------------------------------------------------------------------------------------
    def run(self, duration: float | None = None, stop_event: threading.Event | None = None, status_file=None) -> dict:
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
        log.info(
            "stopped: %d rounds (%d run), t=%.4f s, released_at=%s, q=%s, cycle cost mean %.0f us",
            st["counters"]["rounds"],
            st["counters"]["run_rounds"],
            st["t"],
            st["released_at"],
            np.round(st["q"], 5).tolist(),
            st["cycle_cost_us"]["mean"] or 0.0,
        )
        return st
