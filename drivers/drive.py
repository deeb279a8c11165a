"""The drive interface: :class:`DriveGroup`, the base every wire protocol's backend implements.

The backends (:mod:`drivers.cia402`, :mod:`drivers.odrive`) subclass it; :mod:`drivers.backends` maps the rig's
``[can.drives].protocol`` to one (``drivers.backends.make_drives(rig_cfg)``). This module imports no backend.

Conventions (docs/architecture.md):

* ``tau_m`` is the motor torque at the pulley shaft (after the gearbox), N m, positive pulls the cable.
  The drive sees ``winding_sign * tau_m / gear_ratio`` (motor side, the drive's own sign convention).
* ``omega`` is the pulley shaft speed, rad/s, positive when winding in: ``winding_sign * motor_speed / gear``.
  ``position`` is the pulley angle in rad with the same sign; the zero is wherever the drive's encoder is.

A :class:`DriveGroup` holds the n winches spread over one or more buses.  The hot path per cycle is

* receive: :meth:`DriveGroup.handle` for every frame (one dict lookup + one precompiled ``struct`` unpack);
  malformed input is counted in :attr:`DriveGroup.counters`, never raised;
* transmit: :meth:`DriveGroup.send` encodes with precompiled ``struct.Struct.pack_into`` into ``can.Message``
  objects built once, clamps to the drive limit and counts ``can.CanError`` on send as a fault.

Arming: :meth:`setup` then :meth:`enable` (blocking, before the loop), or :meth:`poll_enable` once per cycle
(non-blocking, inside the loop); :meth:`disable` and :meth:`quick_stop` to stop.

The controller's heartbeat: :meth:`DriveGroup.send_heartbeat` once per cycle, after the torque frames (it sends
when due, every ``[can] heartbeat_period``), for a protocol whose drives consume one (CiA 402: 0x1016, set up
by :meth:`setup`; :func:`watchdog_options` has the keys). What set-up could not do and the rig allows
(``[safety] drive_watchdog = "off"``) is in :attr:`DriveGroup.warnings`, which the loop logs at every start.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import can
import numpy as np

from cdpr_rt.errors import ConfigError, RigError
from drivers.bus import cyclic_senders
from drivers.frames import fd_buses


@dataclass(frozen=True)
class AxisConfig:
    index: int  # winch index 0..n-1
    bus: str  # [can.buses.NAME]
    node: int  # CANopen node id / ODrive node id
    sign: int  # winding_sign: +1 or -1
    gear_ratio: float  # motor turns per pulley turn
    pulley_radius: float  # m
    rated_torque: float  # motor side, N m (CiA 402 0x6076 in mN m)
    max_torque: float  # pulley side, N m (clamp)


def _per_winch(value, n: int, key: str, positive: bool = True) -> list[float]:
    dotted = key.replace("[", "").replace("]", "")
    vals = list(value) if isinstance(value, (list, tuple)) else [value] * n
    if len(vals) != n:
        raise ConfigError(f"{key} has {len(vals)} entries, the rig has {n} winches", key=dotted)
    out = []
    for v in vals:
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            raise ConfigError(f"{key} must be a number (or one per winch), got {v!r}", key=dotted)
        if positive and v <= 0:
            raise ConfigError(f"{key} must be > 0, got {v!r}", key=dotted)
        out.append(float(v))
    return out


def axis_configs(rig_cfg: Mapping) -> list[AxisConfig]:
    """Per-winch drive settings from ``[can.drives]`` and ``[actuator]`` (scalars or one value per winch)."""
    drives = rig_cfg.get("can", {}).get("drives")
    if not isinstance(drives, Mapping):
        raise ConfigError("[can.drives] is missing", key="can.drives")
    act = rig_cfg.get("actuator")
    if not isinstance(act, Mapping):
        raise ConfigError("[actuator] is missing", key="actuator")
    for key in ("buses", "nodes"):
        if not isinstance(drives.get(key), (list, tuple)) or not drives[key]:
            raise ConfigError(
                f"[can.drives].{key} must be a non-empty list, one entry per winch", key=f"can.drives.{key}"
            )
    n = len(drives["nodes"])
    anchors = rig_cfg.get("geometry", {}).get("anchors")
    if anchors is not None and len(anchors) != n:
        raise ConfigError(
            f"[can.drives].nodes has {n} entries but [geometry].anchors has {len(anchors)}", key="can.drives.nodes"
        )
    buses = list(drives["buses"])
    if len(buses) != n:
        raise ConfigError(
            f"[can.drives].buses has {len(buses)} entries, [can.drives].nodes has {n}", key="can.drives.buses"
        )
    known = rig_cfg.get("can", {}).get("buses", {})
    for b in buses:
        if not isinstance(b, str) or (known and b not in known):
            raise ConfigError(
                f"[can.drives].buses names {b!r}, which is not a [can.buses.NAME] table", key="can.drives.buses"
            )
    nodes = list(drives["nodes"])
    for nd in nodes:
        if not isinstance(nd, int) or isinstance(nd, bool) or not 0 <= nd <= 127:
            raise ConfigError(f"[can.drives].nodes entries must be integers 0..127, got {nd!r}", key="can.drives.nodes")
    seen = set()
    for b, nd in zip(buses, nodes):
        if (b, nd) in seen:
            raise ConfigError(f"[can.drives].nodes: node {nd} appears twice on bus {b!r}", key="can.drives.nodes")
        seen.add((b, nd))
    signs = drives.get("winding_sign", [1] * n)
    if not isinstance(signs, (list, tuple)) or len(signs) != n or any(s not in (1, -1) for s in signs):
        raise ConfigError(
            f"[can.drives].winding_sign must be a list of {n} values, each 1 or -1, got {signs!r}",
            key="can.drives.winding_sign",
        )
    for key in ("gear_ratio", "pulley_radius", "rated_torque", "max_torque"):
        if key not in act:
            raise ConfigError(f"[actuator].{key} is missing", key=f"actuator.{key}")
    gear = _per_winch(act["gear_ratio"], n, "[actuator].gear_ratio")
    rp = _per_winch(act["pulley_radius"], n, "[actuator].pulley_radius")
    rated = _per_winch(act["rated_torque"], n, "[actuator].rated_torque")
    tmax = _per_winch(act["max_torque"], n, "[actuator].max_torque")
    return [AxisConfig(i, buses[i], nodes[i], int(signs[i]), gear[i], rp[i], rated[i], tmax[i]) for i in range(n)]


def _number(table: Mapping, where: str, key: str, default: float, lo: float, hi: float) -> float:
    v = table.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
        raise ConfigError(f"[{where}] {key} must be a number in {lo:g}..{hi:g}, got {v!r}", key=f"{where}.{key}")
    return float(v)


def watchdog_options(rig_cfg: Mapping) -> dict:
    """The controller's heartbeat and the drive-side watchdog (docs/protocols.md, "Drive-side protection"):

    * ``[can] controller_node`` (int 1..127, default 127): the controller's CANopen node id; its heartbeat goes
      out with COB-ID 0x700 + node, the drives' consumer heartbeat entries (0x1016) watch that node;
    * ``[can] heartbeat_period`` (s, default 0.01): how often the control cycle sends it (rounded to whole
      control periods, at least one);
    * ``[safety] drive_watchdog`` ("required" | "off", default "required"): "required" refuses at arming a drive
      that cannot be given its protection; "off" runs without it (warned at every start);
    * ``[safety] drive_watchdog_timeout`` (s, default 0.1, at least 2 heartbeat periods): the drives' consumer
      heartbeat time and RPDO deadline."""
    can_cfg = rig_cfg.get("can", {}) or {}
    safety = rig_cfg.get("safety", {}) or {}
    if not isinstance(safety, Mapping):
        raise ConfigError("[safety] must be a table", key="safety")
    node = can_cfg.get("controller_node", 127)
    if not isinstance(node, int) or isinstance(node, bool) or not 1 <= node <= 127:
        raise ConfigError(
            f"[can] controller_node must be a CANopen node id, an integer in 1..127, got {node!r}",
            key="can.controller_node",
        )
    period = _number(can_cfg, "can", "heartbeat_period", 0.01, 1e-4, 65.535)
    mode = safety.get("drive_watchdog", "required")
    if mode not in ("required", "off"):
        raise ConfigError(
            f"[safety] drive_watchdog must be 'required' or 'off', got {mode!r}", key="safety.drive_watchdog"
        )
    timeout = _number(safety, "safety", "drive_watchdog_timeout", 0.1, 0.001, 65.535)
    if timeout < 2 * period:
        raise ConfigError(
            f"[safety] drive_watchdog_timeout ({timeout:g} s) must be at least two "
            f"[can] heartbeat_period ({period:g} s): one late heartbeat must not stop the drives",
            key="safety.drive_watchdog_timeout",
        )
    return {
        "controller_node": node,
        "heartbeat_period": period,
        "drive_watchdog": mode,
        "drive_watchdog_timeout": timeout,
    }


def control_rate(rig_cfg: Mapping) -> float:
    period = rig_cfg.get("control", {}).get("period", 0.001)
    if not isinstance(period, (int, float)) or isinstance(period, bool) or not period > 0:
        raise ConfigError(f"[control].period must be > 0 s, got {period!r}", key="control.period")
    return 1.0 / float(period)


class DriveGroup:
    """Base class: per-axis state arrays, counters, receive/transmit plumbing, blocking arming helpers.

    Public state (length n numpy arrays, index = winch): ``omega`` (rad/s, pulley), ``position`` (rad,
    pulley), ``torque_actual`` (N m, pulley, where the protocol reports it), ``status`` (raw statusword /
    ODrive axis_state), ``error`` (raw error code: last EMCY code / ODrive axis_error), ``enabled``, ``fault``,
    ``last_rx`` (time ``t`` passed to :meth:`handle` with the last feedback frame, -inf before any),
    ``tau_sent`` (the pulley torque actually encoded last cycle, after clamp and quantisation); ``watchdog``
    (:func:`watchdog_options`), ``heartbeat_every`` (loop cycles between two controller heartbeats), ``warnings``
    (lines for the log after :meth:`setup`).
    """

    protocol = "base"

    def __init__(self, rig_cfg: Mapping):
        self.axes = axis_configs(rig_cfg)
        self.n = n = len(self.axes)
        self.rate_hz = control_rate(rig_cfg)
        self.drives_cfg = dict(rig_cfg["can"]["drives"])
        self.bus_names = sorted({a.bus for a in self.axes})
        # buses with fd = true: every frame the group sends there is CAN FD with bit rate switching
        self.fd_buses = fd_buses(rig_cfg)
        self.omega = np.zeros(n)
        self.position = np.zeros(n)
        self.torque_actual = np.full(n, np.nan)
        self.status = np.zeros(n, dtype=np.int64)
        self.error = np.zeros(n, dtype=np.int64)
        self.enabled = np.zeros(n, dtype=bool)
        self.fault = np.zeros(n, dtype=bool)
        self.last_rx = np.full(n, -np.inf)
        self.tau_sent = np.zeros(n)
        # True until a status frame arrives after a state command (disable, quick stop, blocking enable):
        # poll_enable() never reports success from a status that predates the command
        self._stale = np.zeros(n, dtype=bool)
        self.counters = {
            "rx": 0,
            "unknown_id": 0,
            "bad_dlc": 0,
            "garbage": 0,
            "emcy": 0,
            "sent": 0,
            "send_fail": 0,
            "clamped": 0,
            "nan_cmd": 0,
            "heartbeat": 0,
        }
        # pulley-side clamp and motor-side scale per axis, as plain floats (fast in the per-axis loop)
        self._limit = [a.max_torque for a in self.axes]
        self._rx: dict[str, dict[int, tuple]] = {b: {} for b in self.bus_names}
        # seconds a command frame may wait for room in a full TX queue: 0 (the default) never waits, so a bus that
        # stopped draining (hub stalled, no ACK on a real bus) costs a counted send_fail, never the loop's period
        # (python-can's timeout=None means "wait" on some interfaces)
        self.send_timeout = float(self.drives_cfg.get("send_timeout", 0.0))
        self._send_plan = None  # (buses, frames, [(send(timeout), frames in it)]): DriveGroup.send
        # the controller's heartbeat (a protocol that has one fills _hb_frames): send_heartbeat, every
        # heartbeat_every cycles of the loop
        self.watchdog = watchdog_options(rig_cfg)
        self.heartbeat_every = max(1, round(self.watchdog["heartbeat_period"] * self.rate_hz))
        self._hb_frames: list[tuple[str, can.Message]] = []
        self._hb_plan = None  # (buses, [(send(timeout), frames in it)])
        self._hb_next = 0
        # what set-up could not do and the rig allowed ([safety] drive_watchdog = "off"): the loop logs each line
        # at every start
        self.warnings: list[str] = []

    # ---- receive -------------------------------------------------------------------------------------------
    def rx_ids(self) -> dict[str, list[int]]:
        """Arbitration ids this group consumes, per bus (for :class:`drivers.bus.FrameRouter`)."""
        return {b: sorted(t) for b, t in self._rx.items()}

    def handle(self, bus_name: str, msg: can.Message, t: float) -> bool:
        """Consume ``msg`` if it is ours (True), else count it as ``unknown_id`` (False). Never raises."""
        table = self._rx.get(bus_name)
        entry = table.get(msg.arbitration_id) if table is not None else None
        if entry is None or msg.is_error_frame or msg.is_extended_id:
            self.counters["unknown_id"] += 1
            return False
        if msg.is_remote_frame:  # a request for this id (e.g. someone polling); not feedback
            return True
        self.counters["rx"] += 1
        try:
            entry[0](entry[1], msg.data, t)
        except Exception:  # noqa: BLE001 - a decoder bug must not kill the loop; count it
            self.counters["garbage"] += 1
        return True

    def raw_handlers(self) -> dict[str, dict[int, callable]]:
        """``{bus: {id: fn(data, timestamp, t)}}`` for :class:`drivers.bus.FrameRouter`: :meth:`handle` for a
        plain frame (classic, standard id, data) that the bus delivers without a Message."""
        return {b: {aid: self._raw_handler(*entry) for aid, entry in table.items()} for b, table in self._rx.items()}

    def _raw_handler(self, decode, i):
        counters = self.counters

        def handle(data, ts, t):
            counters["rx"] += 1
            try:
                decode(i, data, t)
            except Exception:  # noqa: BLE001 - as in handle()
                counters["garbage"] += 1
            return True

        return handle

    def drain(self, buses: Mapping[str, can.BusABC], t: float | None = None, max_per_bus: int = 256) -> int:
        """Receive without blocking on this group's buses and handle every frame (set-up helper)."""
        t = time.monotonic() if t is None else t
        k = 0
        for b in self.bus_names:
            bus = buses[b]
            for _ in range(max_per_bus):
                msg = bus.recv(0)
                if msg is None:
                    break
                k += 1
                if not msg.is_error_frame:
                    self._handle_setup(b, msg, t)
        return k

    def _handle_setup(self, bus_name, msg, t):
        self.handle(bus_name, msg, t)

    # ---- transmit ------------------------------------------------------------------------------------------
    def _send(self, bus: can.BusABC, msg: can.Message) -> bool:
        try:
            bus.send(msg, self.send_timeout)
        except (can.CanError, OSError):
            self.counters["send_fail"] += 1
            return False
        self.counters["sent"] += 1
        return True

    def _clamp(self, v: float, i: int) -> float:
        lim = self._limit[i]
        if v != v:  # NaN: never forward it to a drive
            self.counters["nan_cmd"] += 1
            return 0.0
        if v > lim:
            self.counters["clamped"] += 1
            return lim
        if v < -lim:
            self.counters["clamped"] += 1
            return -lim
        return v

    def command_frames(self, tau_m: Sequence[float]) -> list[tuple[str, can.Message]]:
        """Encode one cycle's frames for ``tau_m`` (pulley side, N m) without sending them.

        Returns the group's reused Message objects: send or copy them before the next call."""
        raise NotImplementedError

    def send(self, buses: Mapping[str, can.BusABC], tau_m: Sequence[float]) -> int:
        """Encode and send one cycle's command frames; returns the number of frames that failed to send.

        Frames for one bus that come one after another go out in one call where the bus can batch them
        (sim_bus: one datagram, encoded once, :func:`drivers.bus.cyclic_senders`); elsewhere (socketcan) one
        ``send`` per frame."""
        frames = self.command_frames(tau_m)
        plan = self._send_plan
        if plan is None or plan[0] is not buses or plan[1] is not frames:
            plan = self._send_plan = (buses, frames, cyclic_senders(buses, frames))
        fails = 0
        timeout = self.send_timeout
        c = self.counters
        for send, k in plan[2]:
            try:
                send(timeout)
            except (can.CanError, OSError):
                c["send_fail"] += k
                fails += k
            else:
                c["sent"] += k
        return fails

    def heartbeat_frames(self) -> list[tuple[str, can.Message]]:
        """The controller's heartbeat frames, one per drive bus (empty for a protocol without one)."""
        return self._hb_frames

    def send_heartbeat(self, buses: Mapping[str, can.BusABC], k: int) -> int:
        """Send the controller's heartbeat if it is due at loop cycle ``k`` (every :attr:`heartbeat_every`
        cycles; a ``k`` that went back, a new run, sends at once). Called by the control cycle itself after its
        torque frames, so that a stalled or dead loop stops it. Returns the number of frames that failed."""
        if not self._hb_frames:
            return 0
        nxt = self._hb_next
        if nxt - self.heartbeat_every < k < nxt:
            return 0
        self._hb_next = k + self.heartbeat_every
        plan = self._hb_plan
        if plan is None or plan[0] is not buses:
            plan = self._hb_plan = (buses, cyclic_senders(buses, self._hb_frames))
        fails = 0
        c = self.counters
        for send, m in plan[1]:
            try:
                send(self.send_timeout)
            except (can.CanError, OSError):
                c["send_fail"] += m
                fails += m
            else:
                c["sent"] += m
                c["heartbeat"] += m
        return fails

    # ---- arming --------------------------------------------------------------------------------------------
    def setup(self, buses: Mapping[str, can.BusABC], timeout: float = 2.0) -> None:
        raise NotImplementedError

    def poll_enable(self, buses: Mapping[str, can.BusABC], t: float) -> bool:
        raise NotImplementedError

    def disable(self, buses: Mapping[str, can.BusABC]) -> None:
        raise NotImplementedError

    def quick_stop(self, buses: Mapping[str, can.BusABC]) -> None:
        raise NotImplementedError

    def axis_state_names(self) -> list[str]:
        raise NotImplementedError

    #: the states, as axis_state_names() gives them, in which a drive's power stage is on (its brake released)
    POWERED_STATES: frozenset = frozenset()

    def powered(self) -> list[bool]:
        """Per axis: its last feedback shows the power stage on (the torque applied, the brake released), or no
        feedback was ever heard. A stop is complete when none is."""
        return [s in self.POWERED_STATES or s.startswith("NO ") for s in self.axis_state_names()]

    def enable(self, buses: Mapping[str, can.BusABC], timeout: float = 2.0, period: float | None = None) -> None:
        """Blocking: run the enable state machine (zero torque commanded) until every axis is enabled.

        Raises :class:`RigError` listing each axis' state on timeout."""
        period = 1.0 / self.rate_hz if period is None else period
        zeros = np.zeros(self.n)
        self._stale[:] = True
        deadline = time.monotonic() + timeout
        while True:
            now = time.monotonic()
            self.drain(buses, now)
            if self.poll_enable(buses, now):
                return
            if now > deadline:
                states = ", ".join(
                    f"axis {a.index} (node {a.node} on {a.bus}): {s}"
                    for a, s in zip(self.axes, self.axis_state_names())
                )
                raise RigError(f"{self.protocol}: drives not enabled after {timeout:.3g} s: {states}")
            self.send(buses, zeros)
            time.sleep(period)

    def _wait_for(
        self, buses, timeout: float, what: str, ready, poke=None, period: float = 0.001, drain: bool = True
    ) -> None:
        """Blocking: until ``ready()`` (bool per axis) is all true; drains the buses unless a notifier does.

        Raises :class:`RigError` naming the axes still not ready."""
        deadline = time.monotonic() + timeout
        while True:
            now = time.monotonic()
            if drain:
                self.drain(buses, now)
            ok = ready()
            if np.all(ok):
                return
            if now > deadline:
                missing = [f"axis {a.index} (node {a.node} on {a.bus})" for a in self.axes if not ok[a.index]]
                raise RigError(f"{self.protocol}: no {what} within {timeout:.3g} s from " + ", ".join(missing))
            if poke is not None:
                poke()
            time.sleep(period)
