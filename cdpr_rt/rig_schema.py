"""The one schema of every rig file: every table and key any module reads, with its type, default and rule.

`validate(data, source, origins)` checks a rig dict (``extends`` already merged, cdpr_rt.config.read_rig_layers)
before anything starts and raises :class:`cdpr_rt.config.ConfigError` at the first problem, one line naming the
file, table and key::

    config/my_rig.toml: [tension] t_mni: unknown key; did you mean t_min?
    config/my_rig.toml: [can.drives] nodes: expected 4 values (one per cable), got 3
    config/my_rig.toml: [can.buses.drives_a] bitrate: expected an integer, got str 'fast'

It validates only: the dict is not changed (a consumer that tests whether a table is there still sees the file).
The defaults here are the ones the reading code uses (tests/test_config_schema.py compares them); `cdpr-rt check`
prints every key with its value and where it came from.

Adding a key is one line in ``KEYS`` (and the reading code, as today)::

    K("safety", "hold_time", NUM, 0.5, ge=0.0, doc="s of hold after a fault before the drives are disabled"),

- table: dotted table name; ``can.buses.*`` is every ``[can.buses.NAME]``. A new table is one line in ``TABLES``.
- type: NUM (finite number), INT (integer, 3.0 allowed), STRICT_INT (a TOML integer only), STR, BOOL, NUMS /
  INTS / STRS (lists), NUM_OR_NUMS / STR_OR_STRS (one value or a list), POINTS ([[x, y], ...]), SIGNS (list of 1
  or -1), ENDPOINTS (one or a list of Zenoh endpoints), CHANNEL (str or int), AUTO_OR_NUM ("auto" or a number).
- default: a value, REQUIRED, NONE (optional: absent has its own meaning, given in doc) or Derived(text, fn).
- gt / ge / lt / le: range (elementwise for lists); choices (with ``why`` for a custom message); ref: every value
  must name a table of that group (``ref="can.buses"``).
- length (lists): "n" (one per cable: the number of [geometry] anchors), "dof", "params" (the inertial
  parameters: 2 planar, 4 spatial), "inertia" (1 planar, 3 spatial), or a number.
- when=("protocol", "cia402"): the key belongs to one kind of its table (a key of another kind given in the same
  file as the kind is refused; one inherited through ``extends`` is unused, and ``check`` says so).
"""

from __future__ import annotations

import difflib
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from cdpr_rt.errors import ConfigError


class _Marker:
    def __init__(self, name):
        self.name = name

    def __repr__(self):
        return self.name


REQUIRED = _Marker("required")
NONE = _Marker("none")


@dataclass(frozen=True)
class Derived:
    """A default computed from other keys (``fn(data)``, data the merged rig dict); ``text`` says how."""

    text: str
    fn: Callable[[dict], Any]


# ---- types --------------------------------------------------------------------------------------------------
def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _desc(v) -> str:
    return f"{type(v).__name__} {v!r}"


@dataclass(frozen=True)
class _Type:
    name: str
    check: Callable[[Any], str | None]  # None if v fits, else the error text
    is_list: Callable[[Any], bool] = lambda v: False


def _num(v):
    if not _is_num(v):
        return f"expected a number, got {_desc(v)}"
    if not math.isfinite(v):
        return f"must be finite, got {v!r}"
    return None


def _int(v):
    if not _is_num(v) or not math.isfinite(v) or not float(v).is_integer():
        return f"expected an integer, got {_desc(v)}"
    return None


def _strict_int(v):
    if not isinstance(v, int) or isinstance(v, bool):
        return f"expected an integer, got {_desc(v)}"
    return None


def _str(v):
    return None if isinstance(v, str) else f"expected a string, got {_desc(v)}"


def _bool(v):
    return None if isinstance(v, bool) else f"expected true or false, got {v!r}"


def _list_of(elem, what):
    def check(v):
        if not isinstance(v, list) or any(elem(x) is not None for x in v):
            return f"expected a list of {what}, got {v!r}"
        return None

    return check


def _one_or_list(elem, what):
    def check(v):
        if isinstance(v, list):
            return _list_of(elem, what + "s")(v)
        e = elem(v)
        return None if e is None else f"expected a {what} or a list of {what}s, got {_desc(v)}"

    return check


def _points(v):
    if (
        not isinstance(v, list)
        or not v
        or not all(isinstance(r, list) and r and all(_num(x) is None for x in r) for r in v)
    ):
        return f"expected a list of points, e.g. [[x, y], ...], got {v!r}"
    return None


def _signs(v):
    if not isinstance(v, list) or any(isinstance(x, bool) or x not in (1, -1) for x in v):
        return f"expected a list of 1 or -1 (one per cable), got {v!r}"
    return None


_ENDPOINT_RE = re.compile(r"^(tcp|tls|quic|udp|unixsock-stream)/(\S+)$")


def _endpoint(v):
    if not isinstance(v, str) or not _ENDPOINT_RE.match(v):
        return f"expected an endpoint like 'tcp/127.0.0.1:7447', got {v!r}"
    if v.startswith(("tcp/", "tls/", "quic/", "udp/")):
        host, sep, port = v.split("/", 1)[1].split("#", 1)[0].rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            return f"bad endpoint {v!r}: needs host:port"
    return None


def _endpoints(v):
    if isinstance(v, list):
        for x in v:
            e = _endpoint(x)
            if e:
                return e
        return None
    return _endpoint(v)


def _channel(v):
    return (
        None
        if isinstance(v, str) or (isinstance(v, int) and not isinstance(v, bool))
        else f"expected a channel name or number, got {_desc(v)}"
    )


def _auto_or_num(v):
    return None if v == "auto" or _num(v) is None else f'expected "auto" or a number, got {_desc(v)}'


_LIST = lambda v: isinstance(v, list)  # noqa: E731

NUM = _Type("number", _num)
INT = _Type("integer", _int)
STRICT_INT = _Type("integer", _strict_int)
STR = _Type("string", _str)
BOOL = _Type("boolean", _bool)
NUMS = _Type("list of numbers", _list_of(_num, "numbers"), _LIST)
INTS = _Type("list of integers", _list_of(_int, "integers"), _LIST)
STRICT_INTS = _Type("list of integers", _list_of(_strict_int, "integers"), _LIST)
STRS = _Type("list of strings", _list_of(_str, "strings"), _LIST)
NUM_OR_NUMS = _Type("number or list of numbers", _one_or_list(_num, "number"), _LIST)
STR_OR_STRS = _Type("string or list of strings", _one_or_list(_str, "string"), _LIST)
POINTS = _Type("list of points", _points, _LIST)
SIGNS = _Type("list of 1 / -1", _signs, _LIST)
ENDPOINTS = _Type("endpoint or list of endpoints", _endpoints, _LIST)
CHANNEL = _Type("string or integer", _channel)
AUTO_OR_NUM = _Type('"auto" or number', _auto_or_num)


@dataclass(frozen=True)
class K:
    table: str
    key: str
    type: _Type
    default: Any = NONE
    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    choices: tuple | None = None
    why: str = ""  # the rule in words, for a choices error
    length: str | int | None = None
    when: tuple | None = None
    ref: str | None = None
    nonzero: bool = False
    doc: str = ""

    @property
    def rule(self) -> str:
        """The range, choices and length rule in words (for `cdpr-rt check` and docs)."""
        parts = []
        if self.choices is not None:
            parts.append(self.why or " | ".join(repr(c) if isinstance(c, str) else str(c) for c in self.choices))
        for op, v in ((">", self.gt), (">=", self.ge), ("<", self.lt), ("<=", self.le)):
            if v is not None:
                parts.append(f"{op} {v}")
        if self.nonzero:
            parts.append("!= 0")
        if self.length is not None:
            parts.append(
                {
                    "n": "one per cable",
                    "dof": "one per DOF",
                    "params": "one per inertial parameter",
                    "inertia": "1 planar / 3 spatial",
                }.get(self.length, f"{self.length} values")
                if isinstance(self.length, str)
                else f"{self.length} values"
            )
        if self.ref:
            parts.append(f"names a [{self.ref}.NAME]")
        if self.when:
            parts.append(f"with {self.when[0]} = {self.when[1]!r}")
        return ", ".join(parts)


def _get(data, dotted, default=None):
    cur = data
    for p in dotted.split("."):
        if not isinstance(cur, dict) or p not in cur:
            return default
        cur = cur[p]
    return cur


def _max_radius(data) -> float:
    r = _get(data, "actuator.pulley_radius", math.nan)
    return float(max(r)) if isinstance(r, list) else float(r)


def _d(dotted, fallback):
    """Derived default: the value of another key (``table.key``), or ``fallback`` where that is not set."""
    return lambda data: _get(data, dotted, fallback)


def _ones(data):
    anchors = _get(data, "geometry.anchors")
    return [1] * len(anchors) if isinstance(anchors, list) else None


#: every table: name -> (required, what it is). ``can.buses.*``: one table per bus.
TABLES: dict[str, tuple[bool, str]] = {
    "rig": (True, "name and number of degrees of freedom"),
    "geometry": (True, "cable anchors A_i (base frame) and attachments B_i (body frame)"),
    "dynamics": (True, "the controller's nominal rigid-body model"),
    "actuator": (True, "winch: pulley, gearbox, torque limits, friction and its compensation"),
    "tension": (True, "tension bounds and distribution solver"),
    "control": (True, "period and inner loop"),
    "control.outer": (True, "outer loop gains and adaptation (eqs. 17, 26-29)"),
    "control.rise": (False, "RISE inner loop (eqs. 60-63)"),
    "control.pid": (False, "PID inner loop (baseline)"),
    "trajectory": (True, "desired trajectory and its limits"),
    "simulation": (False, "offline simulation (cdpr-rt simulate)"),
    "plant": (False, "true plant of the simulations and the simulated robot (default: nominal)"),
    "sim_robot": (False, "the simulated robot's sensors (sim_bus/sim_robot/)"),
    "can": (False, "CAN: buses, drives, load cells (needed by cdpr-rt run)"),
    "can.buses": (False, "one [can.buses.NAME] per bus"),
    "can.buses.*": (False, "a bus: python-can configuration (other keys go to can.Bus unchanged)"),
    "can.drives": (False, "the drives, one per winch"),
    "can.loadcells": (False, "load-cell amplifier frames (DBC)"),
    "vision": (False, "vision pose feed and estimator"),
    "safety": (False, "supervisor limits and reactions"),
    "telemetry": (False, "Zenoh telemetry (started by cdpr-rt run and service when the table is there)"),
}

_N = "n"
CIA, ODR = ("protocol", "cia402"), ("protocol", "odrive")
CIRCLE, CSV = ("kind", "circle"), ("kind", "csv")

KEYS: list[K] = [
    K("rig", "name", STR, REQUIRED, doc="letters, digits, '_', '-' (a Zenoh key)"),
    K("rig", "dof", INT, REQUIRED, choices=(3, 6), why="3 (planar) or 6 (spatial)"),
    K("geometry", "anchors", POINTS, REQUIRED, doc="A_i, m, base frame; [x, y] planar, [x, y, z] spatial"),
    K("geometry", "attachments", POINTS, REQUIRED, length=_N, doc="B_i, m, body frame"),
    K("dynamics", "mass", NUM, REQUIRED, gt=0, doc="kg"),
    K("dynamics", "inertia", NUM_OR_NUMS, REQUIRED, gt=0, length="inertia", doc="kg m^2 (spatial: principal)"),
    K("dynamics", "gravity", NUM, 9.81, ge=0.0, doc="m/s^2"),
    K("dynamics", "viscous", NUM_OR_NUMS, 0.0, ge=0.0, length="dof", doc="platform viscous friction"),
    K("dynamics", "coulomb", NUM_OR_NUMS, 0.0, ge=0.0, length="dof", doc="platform Coulomb friction"),
    K("actuator", "pulley_radius", NUM, REQUIRED, gt=0, doc="r_p, m"),
    K("actuator", "gear_ratio", NUM, 1.0, gt=0, doc="motor turns per pulley turn"),
    K("actuator", "rated_torque", NUM, 1.0, gt=0, doc="N m, motor side (CiA 402 0x6076)"),
    K("actuator", "max_torque", NUM, 50.0, gt=0, doc="N m, pulley side: drive limit, clamped"),
    K("actuator", "friction_viscous", NUM_OR_NUMS, 1.0, ge=0.0, length=_N, doc="true gearbox friction (plant)"),
    K("actuator", "friction_coulomb", NUM_OR_NUMS, 1.0, ge=0.0, length=_N, doc="true gearbox friction (plant)"),
    K("actuator", "friction_tanh", NUM, 10.0, gt=0, doc="tanh slope of the Coulomb friction"),
    K("actuator", "comp_viscous", NUM_OR_NUMS, 0.5, ge=0.0, length=_N, doc="controller's estimate tau_g_hat"),
    K("actuator", "comp_coulomb", NUM_OR_NUMS, 0.5, ge=0.0, length=_N, doc="controller's estimate tau_g_hat"),
    K("actuator", "brake", BOOL, False, doc="winches with spring-applied holding brakes (engaged unless enabled)"),
    K("actuator", "brake_delay", NUM, 0.02, ge=0.0, le=1.0, doc="s from the drive leaving enabled to the lock"),
    K(
        "actuator",
        "brake_torque",
        NUM,
        Derived("2 x [actuator] max_torque", lambda d: 2.0 * _get(d, "actuator.max_torque", 50.0)),
        gt=0,
        doc="N m at the pulley shaft, holding torque",
    ),
    K("actuator", "brake_hold", BOOL, True, doc="the drive keeps its last torque until the brake has locked"),
    K("actuator", "brake_rise", NUM, 0.02, ge=0.0, le=1.0, doc="s, pulley deceleration when the brake locks"),
    K("tension", "t_min", NUM, REQUIRED, ge=0.0, doc="N"),
    K("tension", "t_max", NUM, REQUIRED, gt=0, doc="N"),
    K("tension", "solver", STR, "closed_form", choices=("closed_form", "qp")),
    K("tension", "max_step", NUM, 0.0, ge=0.0, doc="N per cycle, 0 = off"),
    K("tension", "fallback", STR, "last_feasible", choices=("last_feasible", "clamp")),
    K("control", "period", NUM, 0.001, gt=0, le=0.1, doc="s"),
    K("control", "inner", STR, "rise", choices=("rise", "pid")),
    K("control.outer", "kp", NUMS, REQUIRED, gt=0, length="dof"),
    K("control.outer", "kd", NUMS, REQUIRED, gt=0, length="dof"),
    K("control.outer", "alpha1", NUM, REQUIRED, gt=0),
    K("control.outer", "gamma_theta", NUMS, REQUIRED, ge=0.0, length="params"),
    K("control.outer", "gamma_delta", NUM, REQUIRED, ge=0.0),
    K("control.outer", "sigma1", NUM, 0.01, ge=0.0),
    K("control.outer", "sigma2", NUM, 0.01, ge=0.0),
    K("control.outer", "epsilon", NUM, REQUIRED, gt=0),
    K("control.outer", "theta_hat0", NUMS, REQUIRED, length="params"),
    K("control.outer", "delta_hat0", NUM, 0.5, ge=0.0),
    K("control.outer", "theta_min", NUMS, REQUIRED, length="params"),
    K("control.outer", "theta_max", NUMS, REQUIRED, length="params"),
    K("control.outer", "delta_max", NUM, 50.0, gt=0),
    K("control.outer", "projection_band", NUM, 0.05, gt=0, le=0.5),
    K("control.outer", "adapt", BOOL, True),
    K("control.rise", "ks", NUM, 5.0, gt=0),
    K("control.rise", "kr", NUM, 1.0, ge=0.0),
    K("control.rise", "alpha2", NUM, 3.0, gt=0),
    K("control.pid", "kp", NUM, 0.2, ge=0.0),
    K("control.pid", "ki", NUM, 150.0, ge=0.0),
    K("control.pid", "kd", NUM, 0.0, ge=0.0),
    K("control.pid", "d_filter_hz", NUM, 100.0, gt=0),
    K("control.pid", "i_limit", NUM, 200.0, gt=0),
    K("trajectory", "kind", STR, "circle", choices=("circle", "csv")),
    K("trajectory", "q0", NUMS, REQUIRED, length="dof", doc="initial pose (the fixture)"),
    K("trajectory", "max_speed", NUM, 1.0, gt=0, doc="m/s or rad/s, every coordinate"),
    K("trajectory", "max_accel", NUM, 5.0, gt=0, doc="m/s^2 or rad/s^2, every coordinate"),
    K("trajectory", "center", NUMS, REQUIRED, length="dof", when=CIRCLE),
    K("trajectory", "radius", NUM, REQUIRED, gt=0, when=CIRCLE, doc="m"),
    K("trajectory", "period", NUM, REQUIRED, gt=0, when=CIRCLE, doc="s per turn"),
    K("trajectory", "axes", INTS, [0, 1], ge=0, length=2, when=CIRCLE, doc="the two coordinates of the circle"),
    K("trajectory", "file", STR, REQUIRED, when=CSV, doc="CSV t,x,y,phi (relative to the rig file)"),
    K("simulation", "duration", NUM, 30.0, gt=0, doc="s"),
    K("simulation", "plant_dt", NUM, 2.5e-4, gt=0, doc="s, plant integration step"),
    K("simulation", "disturbance", NUM_OR_NUMS, 0.0, length="dof", doc="T_d amplitude, sin(f t)"),
    K("simulation", "disturbance_freq", NUM, 1.0, ge=0.0, doc="rad/s"),
    K("simulation", "noise_pose_var", NUM, 2e-3, ge=0.0),
    K("simulation", "noise_vel_var", NUM, 2e-4, ge=0.0),
    K("simulation", "noise_tension_var", NUM, 20.0, ge=0.0),
    K("simulation", "noise_ref_rate", NUM, 1000.0, gt=0, doc="Hz"),
    K("simulation", "nonadaptive_offset", NUM, 0.05),
    K("simulation", "seed", INT, 1),
    K("plant", "mass", NUM, Derived("[dynamics] mass", _d("dynamics.mass", None)), gt=0, doc="kg"),
    K(
        "plant",
        "inertia",
        NUM_OR_NUMS,
        Derived("[dynamics] inertia", _d("dynamics.inertia", None)),
        gt=0,
        length="inertia",
    ),
    K("plant", "anchor_error", NUM, 0.0, ge=0.0, doc="m, uniform per coordinate"),
    K(
        "plant",
        "friction_viscous",
        NUM_OR_NUMS,
        Derived("[actuator] friction_viscous", _d("actuator.friction_viscous", 1.0)),
        ge=0.0,
        length=_N,
    ),
    K(
        "plant",
        "friction_coulomb",
        NUM_OR_NUMS,
        Derived("[actuator] friction_coulomb", _d("actuator.friction_coulomb", 1.0)),
        ge=0.0,
        length=_N,
    ),
    K("plant", "loadcell_offset", NUM_OR_NUMS, 0.0, length=_N, doc="N"),
    K("plant", "seed", INT, 7),
    K("plant", "brake", BOOL, Derived("[actuator] brake", _d("actuator.brake", False)), doc="simulated truth"),
    K(
        "plant",
        "brake_delay",
        NUM,
        Derived("[actuator] brake_delay", _d("actuator.brake_delay", 0.02)),
        ge=0.0,
        le=1.0,
        doc="s",
    ),
    K(
        "plant",
        "brake_torque",
        NUM,
        Derived(
            "[actuator] brake_torque",
            lambda d: _get(d, "actuator.brake_torque", 2.0 * _get(d, "actuator.max_torque", 50.0)),
        ),
        gt=0,
        doc="N m",
    ),
    K("plant", "brake_hold", BOOL, Derived("[actuator] brake_hold", _d("actuator.brake_hold", True))),
    K(
        "plant",
        "brake_rise",
        NUM,
        Derived("[actuator] brake_rise", _d("actuator.brake_rise", 0.02)),
        ge=0.0,
        le=1.0,
        doc="s",
    ),
    K("plant", "cable_ea", NUM, 2.0e5, gt=0, doc="N, axial stiffness E*A of a locked cable"),
    K("plant", "cable_damping_ratio", NUM, 0.1, ge=0.0, le=2.0, doc="of the locked cable's spring-damper"),
    K("sim_robot", "ideal", BOOL, False, doc="no noise, no latency, no offsets"),
    K("sim_robot", "vision_rate", NUM, Derived("[vision] rate_hz", _d("vision.rate_hz", 200.0)), gt=0, doc="Hz"),
    K("sim_robot", "vision_latency", NUM, 0.0, ge=0.0, doc="s, capture to send"),
    K("sim_robot", "vision_noise", NUM, 0.0, ge=0.0, doc="m / rad, standard deviation"),
    K("sim_robot", "loadcell_noise", NUM, 0.0, ge=0.0, doc="N, standard deviation"),
    K(
        "sim_robot",
        "loadcell_offset",
        NUM_OR_NUMS,
        Derived("[plant] loadcell_offset", _d("plant.loadcell_offset", 0.0)),
        length=_N,
        doc="N",
    ),
    K("sim_robot", "seed", INT, Derived("[plant] seed + 1", lambda d: int(_get(d, "plant.seed", 7)) + 1)),
    K("sim_robot", "step_on_sync", BOOL, True, doc="real time: advance the plant on the drives' SYNC"),
    K(
        "sim_robot",
        "release_after",
        NUM,
        Derived("[safety] arm_ramp_time", _d("safety.arm_ramp_time", 1.0)),
        ge=0.0,
        doc="s after every drive is enabled: the arming step lets the fixture go (pretension reached)",
    ),
    K(
        "sim_robot",
        "release_tension",
        NUM,
        Derived("0.8 x [tension] t_min", lambda d: 0.8 * _get(d, "tension.t_min", 0.0)),
        ge=0.0,
        doc="N every cable must pull for the arming step to let the fixture go",
    ),
    K(
        "sim_robot",
        "free_run",
        NUM,
        5.0,
        ge=0.0,
        le=3600.0,
        doc="s of lockstep free run after the controller leaves (0: never)",
    ),
    K("sim_robot", "trace_dt", NUM, 0.002, gt=0, le=1.0, doc="s, sampling of the fail-safe log"),
    K("sim_robot", "odrive_firmware", STR, "0.6.9", doc="emulated ODrive firmware, MAJOR.MINOR.REVISION"),
    K("sim_robot", "odrive_watchdog", BOOL, False, doc="the emulated ODrives' saved axis watchdog setting"),
    K(
        "sim_robot",
        "odrive_watchdog_timeout",
        NUM,
        Derived("[safety] drive_watchdog_timeout", _d("safety.drive_watchdog_timeout", 0.1)),
        ge=0.0,
        doc="s",
    ),
    K(
        "sim_robot",
        "realtime_plant_dt",
        NUM,
        NONE,
        gt=0,
        le=0.01,
        doc="s, real-time plant step (none: [simulation] plant_dt)",
    ),
    K(
        "sim_robot",
        "winding_sign",
        SIGNS,
        Derived("[can.drives] winding_sign", lambda d: _get(d, "can.drives.winding_sign", _ones(d))),
        length=_N,
        doc="the true wiring",
    ),
    K("can", "controller_node", STRICT_INT, 127, ge=1, le=127, doc="the controller's CANopen node id"),
    K("can", "heartbeat_period", NUM, 0.01, gt=0, doc="s, the controller's heartbeat to the drives"),
    K(
        "can.buses.*",
        "interface",
        STR,
        NONE,
        doc="python-can interface: sim_bus, socketcan, virtual, ... (absent: python-can's configuration names it)",
    ),
    K(
        "can.buses.*",
        "context",
        STR,
        NONE,
        doc="python-can config context: section of can.conf / ~/.canrc, suffix of CAN_INTERFACE_... (absent: default)",
    ),
    K("can.buses.*", "channel", CHANNEL, NONE, doc="python-can channel (sim_bus: default the bus name)"),
    K(
        "can.buses.*",
        "bitrate",
        STRICT_INT,
        NONE,
        gt=0,
        doc="bit/s (the bus budget needs it; absent: python-can's configuration, e.g. CAN_BITRATE)",
    ),
    K(
        "can.buses.*",
        "data_bitrate",
        STRICT_INT,
        NONE,
        gt=0,
        doc="bit/s, CAN FD data phase (with fd = true; absent: python-can's configuration, else bitrate)",
    ),
    K("can.buses.*", "fd", BOOL, False),
    K("can.buses.*", "budget_limit", NUM, 0.7, gt=0, le=1.0, doc="largest worst-case load allowed"),
    K("can.buses.*", "receive_own_messages", BOOL, NONE, doc="python-can"),
    K("can.buses.*", "socket_path", STR, NONE, doc="sim_bus hub socket (cdpr-rt run sets it)"),
    K("can.drives", "protocol", STR, REQUIRED, choices=("cia402", "odrive")),
    K("can.drives", "buses", STRS, REQUIRED, length=_N, ref="can.buses", doc="the bus of each winch"),
    K("can.drives", "nodes", STRICT_INTS, REQUIRED, ge=0, le=127, length=_N, doc="node id of each winch"),
    K("can.drives", "winding_sign", SIGNS, Derived("1 per cable", _ones), length=_N),
    K("can.drives", "send_timeout", NUM, 0.0, ge=0.0, doc="s a command frame may wait for a full TX queue"),
    K("can.drives", "position_divider", STRICT_INT, 10, ge=0, le=240, when=CIA, doc="TPDO2 every N SYNCs, 0 off"),
    K("can.drives", "heartbeat_ms", STRICT_INT, 100, ge=0, le=65535, when=CIA, doc="drive heartbeat, 0 off"),
    K("can.drives", "vel_counts_per_rev_s", NUM, 1000.0, gt=0, when=CIA),
    K("can.drives", "pos_counts_per_rev", NUM, 65536.0, gt=0, when=CIA),
    K("can.drives", "heartbeat_ms", STRICT_INT, 100, ge=1, le=10000, when=ODR, doc="ODrive heartbeat period"),
    K("can.drives", "encoder_ms", STRICT_INT, 1, ge=1, le=10000, when=ODR, doc="encoder estimates period"),
    K("can.drives", "retry_s", NUM, 0.05, gt=0, when=ODR, doc="s between set-up retries"),
    K(
        "can.drives",
        "firmware",
        STR,
        "auto",
        choices=("auto", "0.5", "0.6"),
        when=ODR,
        doc="CANSimple frame layouts (auto: Get_Version)",
    ),
    K(
        "can.drives",
        "watchdog_endpoints",
        INTS,
        NONE,
        ge=1,
        le=65535,
        length=2,
        when=ODR,
        doc="endpoint ids of axis0.config.enable_watchdog and watchdog_timeout (flat_endpoints.json)",
    ),
    K("can.loadcells", "bus", STR, REQUIRED, ref="can.buses"),
    K("can.loadcells", "dbc", STR, "config/can/loadcells.dbc", doc="relative to the rig file"),
    K("can.loadcells", "message", STR_OR_STRS, "LoadCells", doc="DBC message name(s)"),
    K("can.loadcells", "offset", NUMS, REQUIRED, length=_N, doc="N at zero load"),
    K(
        "can.loadcells",
        "gain",
        NUMS,
        REQUIRED,
        length=_N,
        nonzero=True,
        doc="N per unit of the DBC signal (counts for the shipped DBC)",
    ),
    K("can.loadcells", "rate_hz", NUM, NONE, gt=0, doc="Hz (none: the DBC cycle time, else 1000)"),
    K("can.loadcells", "trigger", STR, "timer", choices=("timer", "sync")),
    K("can.loadcells", "sync_lead", AUTO_OR_NUM, "auto", ge=0.0, lt=1.0, doc="s before the cycle, or auto"),
    K("vision", "transport", STR, "udp", choices=("udp", "zenoh")),
    K("vision", "port", INT, 0, ge=0, le=65535, doc="UDP port on 127.0.0.1; 0: a free one"),
    K("vision", "max_age", NUM, 0.05, gt=0, doc="s"),
    K("vision", "pose_std", NUM, 5e-4, gt=0, doc="m / rad, estimator"),
    K("vision", "accel_std", NUM, 0.3, gt=0, doc="m/s^2, estimator"),
    K("vision", "velocity", STR, "encoders", choices=("encoders", "vision"), doc="qdot of the control law"),
    K("vision", "rate_hz", NUM, 200.0, gt=0, doc="Hz, the simulated robot's default vision rate"),
    K("vision", "max_future", NUM, 0.01, ge=0.0, doc="s a capture time may lie ahead of the loop's clock"),
    K(
        "vision",
        "max_speed",
        NUM,
        Derived("2 x [trajectory] max_speed", lambda d: 2.0 * _get(d, "trajectory.max_speed", 1.0)),
        gt=0,
        doc="m/s and rad/s, a pose step's limit",
    ),
    K("vision", "step_tol", NUM, 0.02, ge=0.0, doc="m and rad added to the allowed step"),
    K(
        "vision",
        "max_angle",
        NUM,
        math.pi / 2,
        gt=0,
        doc="rad, bound on each of the pose's angles (a frame beyond is refused); spatial: frames within 0.05 rad "
        "of theta = +-pi/2 are refused as singular",
    ),
    K("vision", "restart_packets", INT, 3, ge=1, le=1000, doc="consecutive packets that make a sender restart"),
    K("safety", "vision_timeout", NUM, 0.05, gt=0, doc="s"),
    K("safety", "loadcell_timeout", NUM, 0.01, gt=0, doc="s"),
    K("safety", "drive_timeout", NUM, 0.01, gt=0, doc="s"),
    K("safety", "tension_floor", NUM, 0.5, ge=0.0, doc="N"),
    K(
        "safety",
        "tension_ceiling",
        NUM,
        Derived(
            "1.3 x [tension] t_max, at most 0.95 x the load cells' range",
            lambda d: 1.3 * _get(d, "tension.t_max", math.nan),
        ),
        gt=0,
        doc="N; below the load cells' range (refused at configure otherwise)",
    ),
    K(
        "safety",
        "max_winch_speed",
        NUM,
        Derived(
            "4 x [trajectory] max_speed / [actuator] pulley_radius",
            lambda d: 4.0 * _get(d, "trajectory.max_speed", 1.0) / _max_radius(d),
        ),
        gt=0,
        doc="rad/s at the pulley: drive feedback beyond it is not a reading",
    ),
    K(
        "safety",
        "max_tilt",
        NUM,
        Derived(
            "0.8 x [vision] max_angle, at most 1.4",
            lambda d: min(0.8 * _get(d, "vision.max_angle", math.pi / 2), 1.4),
        ),
        gt=0,
        lt=round(math.pi / 2 - 0.05, 4),
        doc="rad, spatial: the platform's tilt from level (acos(cos phi cos theta)), the attitude fault beyond; "
        "below [vision] max_angle and the ZYX singularity at theta = +-pi/2",
    ),
    K(
        "safety",
        "max_yaw",
        NUM,
        Derived("0.8 x [vision] max_angle", lambda d: 0.8 * _get(d, "vision.max_angle", math.pi / 2)),
        gt=0,
        doc="rad about z (spatial |psi|, planar |phi|), the attitude fault beyond; below [vision] max_angle",
    ),
    K("safety", "tension_cycles", INT, 20, ge=1),
    K("safety", "saturation_time", NUM, 0.2, gt=0, doc="s"),
    K("safety", "max_error", NUM, 0.3, gt=0, doc="m/rad"),
    K("safety", "infeasible_cycles", INT, 50, ge=1),
    K("safety", "overrun_limit", INT, 10, ge=1, doc="deadline misses in a row"),
    K("safety", "bad_frame_limit", INT, 50, ge=0),
    K("safety", "bad_frame_window", NUM, 1.0, gt=0, doc="s"),
    K("safety", "fault_action", STR, "hold", choices=("hold", "zero")),
    K("safety", "hold_time", NUM, 0.5, ge=0.0, doc="s"),
    K("safety", "stop_hold_time", NUM, 0.3, ge=0.0, doc="s"),
    K("safety", "ramp_time", NUM, 1.0, gt=0, doc="s"),
    K("safety", "arm_ramp_time", NUM, 1.0, gt=0, doc="s"),
    K("safety", "sensor_wait", NUM, 0.8, ge=0.0, le=0.9, doc="fraction of the period"),
    K(
        "safety",
        "drive_watchdog",
        STR,
        "required",
        choices=("required", "off"),
        doc="the drives stop on a dead controller (heartbeat consumer / axis watchdog)",
    ),
    K("safety", "drive_watchdog_timeout", NUM, 0.1, gt=0, doc="s"),
    K("safety", "stall_time", NUM, 1.0, ge=0.0, doc="s a running robot may stay still while asked to move; 0 = off"),
    K("safety", "stall_motion", NUM, 0.002, gt=0, doc="m of cable (encoders) and m/rad of pose: less is still"),
    K("safety", "stall_path", NUM, 0.01, gt=0, doc="m/rad the desired pose moves in stall_time: asked to move"),
    K("safety", "stall_error", NUM, 0.05, gt=0, doc="m/rad of tracking error: asked to move"),
    K(
        "telemetry",
        "listen",
        ENDPOINTS,
        Derived(
            "tcp/127.0.0.1:7447; none with connect",
            lambda d: [] if _get(d, "telemetry.connect") else "tcp/127.0.0.1:7447",
        ),
        doc="Zenoh endpoint(s) to listen on",
    ),
    K("telemetry", "connect", ENDPOINTS, NONE, doc="Zenoh endpoint(s) to connect to"),
    K("telemetry", "mode", STR, "peer", choices=("peer", "client", "router")),
    K("telemetry", "state_hz", NUM, 100.0, ge=0.0, doc="Hz"),
    K("telemetry", "stats_hz", NUM, 10.0, gt=0, doc="Hz"),
    K("telemetry", "command_channel", BOOL, False, doc="start / stop / trajectory over Zenoh (service)"),
    K("telemetry", "ring_capacity", STRICT_INT, 4096, gt=0),
    K("telemetry", "process", BOOL, True, doc="publish from a child process (false: a thread)"),
    K("telemetry", "cpus", STRICT_INTS, NONE, ge=0, doc="the publisher's cores"),
]

#: python-can keys of a [can.buses.NAME] table that are not in KEYS: passed to can.Bus unchecked
CAN_BUS_PASSTHROUGH = (
    "can_filters",
    "local_loopback",
    "preserve_timestamps",
    "timing",
    "sjw",
    "tseg1",
    "tseg2",
    "nof_samples",
    "app_name",
    "serial",
    "poll_interval",
    "rx_fifo_size",
    "tx_fifo_size",
    "ignore_config",
    "state",
    "single_handle",
    "bustype",
)


# ---- validation ---------------------------------------------------------------------------------------------
def keys_of(table: str) -> list[K]:
    t = "can.buses.*" if table.startswith("can.buses.") else table
    return [k for k in KEYS if k.table == t]


def _subtables(table: str) -> list[str]:
    pre = table + "."
    return [t for t in TABLES if t.startswith(pre) and "." not in t[len(pre) :]]


def _suggest(name: str, options) -> str:
    best = difflib.get_close_matches(name, list(options), n=1, cutoff=0.6)
    return f"; did you mean {best[0]}?" if best else ""


class _Ctx:
    def __init__(self, data, source, origins, strict_kinds, files=()):
        self.data, self.source, self.origins, self.strict = data, source, origins or {}, strict_kinds
        self._rank = {f: i for i, f in enumerate(files)}
        rig = data.get("rig") if isinstance(data.get("rig"), dict) else {}
        dof = rig.get("dof")
        self.dof = int(dof) if _is_num(dof) and dof in (3, 6) else None
        anchors = _get(data, "geometry.anchors")
        self.n = len(anchors) if isinstance(anchors, list) and anchors else None
        self.lengths = {
            "n": self.n,
            "dof": self.dof,
            "params": None if self.dof is None else (2 if self.dof == 3 else 4),
            "inertia": None if self.dof is None else (1 if self.dof == 3 else 3),
        }

    def rank(self, file) -> int:
        """Place of a file in the extends chain (0: the base); files not in it rank last."""
        return self._rank.get(file, len(self._rank))

    def where(self, table, key=None) -> str:
        path = f"{table}.{key}" if key else table
        return self.origins.get(path) or self.origins.get(table) or self.source

    def error(self, table, key, msg):
        src = self.where(table, key)
        text = f"{src}: [{table}] {key}: {msg}" if key else f"{src}: [{table}]: {msg}"
        return ConfigError(text, key=f"{table}.{key}" if key else table, source=src)


def _active(ctx, table_data, k: K, table) -> bool:
    if k.when is None:
        return True
    sib = k.when[0]
    sk = next((x for x in keys_of(table) if x.key == sib), None)
    val = table_data.get(sib, sk.default if sk is not None else None)
    return val == k.when[1]


def _check_value(ctx, table, k: K, v):
    e = k.type.check(v)
    if e:
        raise ctx.error(table, k.key, e)
    vals = v if k.type.is_list(v) else [v]
    if k.length is not None and k.type.is_list(v):
        want = ctx.lengths.get(k.length) if isinstance(k.length, str) else k.length
        if want is not None and len(v) != want:
            if k.type is POINTS:
                raise ctx.error(table, k.key, f"{len(v)} points for {want} anchors")
            what = (
                {"n": " (one per cable)", "dof": " (one per DOF)", "params": " (one per inertial parameter)"}.get(
                    k.length, ""
                )
                if isinstance(k.length, str)
                else ""
            )
            noun = "numbers" if k.type in (NUMS, NUM_OR_NUMS) else "values"
            raise ctx.error(table, k.key, f"expected {want} {noun}{what}, got {len(v)}")
    if k.type is POINTS:
        cols = None if ctx.dof is None else (2 if ctx.dof == 3 else 3)
        if cols is not None and any(len(r) != cols for r in v):
            raise ctx.error(table, k.key, f"every point must have {cols} coordinates")
        return
    if k.choices is not None and v not in k.choices:
        if k.why:
            raise ctx.error(table, k.key, f"must be {k.why}, got {v!r}")
        raise ctx.error(table, k.key, f"must be one of {sorted(k.choices)}, got {v!r}")
    if k.ref is not None:
        known = _get(ctx.data, k.ref)
        if isinstance(known, dict):
            for x in vals:
                if x not in known:
                    raise ctx.error(table, k.key, f"{x!r} is not a [{k.ref}.NAME] table" + _suggest(str(x), known))
    nums = [x for x in vals if _is_num(x)]
    for op, bound, ok in (
        ("> ", k.gt, lambda x, b: x > b),
        (">= ", k.ge, lambda x, b: x >= b),
        ("< ", k.lt, lambda x, b: x < b),
        ("<= ", k.le, lambda x, b: x <= b),
    ):
        if bound is not None:
            for x in nums:
                if not ok(x, bound):
                    pre = "all values must be" if k.type.is_list(v) else "must be"
                    raise ctx.error(table, k.key, f"{pre} {op}{bound}, got {v!r}")
    if k.nonzero and any(x == 0 for x in nums):
        raise ctx.error(table, k.key, f"entries must be non-zero, got {v!r}")


def _check_table(ctx, table: str, td, resolved: list):
    if not isinstance(td, dict):
        raise ctx.error(table, None, f"must be a table, got {_desc(td)}")
    specs = keys_of(table)
    subs = _subtables(table)
    known = {k.key for k in specs} | {s.rsplit(".", 1)[1] for s in subs}
    wildcard = table.startswith("can.buses.")
    if table == "can.buses":
        if not td:
            raise ctx.error(table, None, "empty: define at least one [can.buses.NAME] table")
        for name, bus in td.items():
            _check_table(ctx, f"can.buses.{name}", bus, resolved)
        return
    for key in td:
        if key in known:
            continue
        if wildcard:
            # not ours: passed to can.Bus; but a near miss of one of ours is a misspelling
            close = difflib.get_close_matches(key, [k.key for k in specs], n=1, cutoff=0.8)
            if close and key not in CAN_BUS_PASSTHROUGH:
                raise ctx.error(
                    table,
                    key,
                    f"unknown key; did you mean {close[0]}? (keys that are not ours go to can.Bus unchecked)",
                )
            resolved.append((table, key, td[key], ctx.where(table, key), "passed to can.Bus", None))
            continue
        raise ctx.error(table, key, "unknown key" + _suggest(key, known))
    seen = set()
    for k in specs:
        if not _active(ctx, td, k, table):
            continue
        seen.add(k.key)
        if k.key in td:
            _check_value(ctx, table, k, td[k.key])
            resolved.append((table, k.key, td[k.key], ctx.where(table, k.key), "", k))
        elif k.default is REQUIRED:
            raise ctx.error(table, k.key, "missing required key")
        elif k.default is NONE:
            resolved.append((table, k.key, None, "default", k.doc, k))
        elif isinstance(k.default, Derived):
            resolved.append((table, k.key, k.default.fn(ctx.data), f"default ({k.default.text})", "", k))
        else:
            resolved.append((table, k.key, k.default, "default", "", k))
    # keys of another kind of this table (e.g. [trajectory] center with kind = "csv")
    for key in td:
        if key in seen or key not in {k.key for k in specs}:
            continue
        kinds = [k.when for k in specs if k.key == key and k.when]
        sib = kinds[0][0]
        if ctx.strict and ctx.rank(ctx.where(table, key)) >= ctx.rank(ctx.where(table, sib)):
            allowed = " or ".join(repr(w[1]) for w in kinds)
            raise ctx.error(table, key, f"used only with {sib} = {allowed}, not {td.get(sib)!r}")
        spec = next(k for k in specs if k.key == key)
        resolved.append((table, key, td[key], ctx.where(table, key), f"unused with {sib} = {td.get(sib)!r}", spec))
    for s in subs:
        name = s.rsplit(".", 1)[1]
        if name in td:
            _check_table(ctx, s, td[name], resolved)
        elif TABLES[s][0]:
            raise ctx.error(s, None, "missing required table")


def validate(
    data: dict, source: str = "<rig>", origins: dict | None = None, *, files=(), strict_kinds: bool = True
) -> list[tuple]:
    """Check a merged rig dict against the schema; raise ConfigError (file, table, key) at the first problem.

    ``origins``: dotted key or table -> the file that set it (cdpr_rt.config.key_origins); without it every
    error names ``source``. ``files``: the extends chain, base first. A key of another kind (``when``) is refused
    when ``strict_kinds`` and it was set in the file that chose the kind or a file extending it; one set in a
    file that the kind's file extends is unused. Returns every key as ``(table, key, value, origin, note, K)``
    (origin "default ..." for defaults; K None for a key passed to can.Bus)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: a rig file must be a TOML table")
    ctx = _Ctx(data, source, origins, strict_kinds, files)
    top = [t for t in TABLES if "." not in t]
    for key in data:
        if key not in top:
            v = data[key]
            what = "unknown table" if isinstance(v, dict) else "unknown key"
            src = ctx.where(key)
            raise ConfigError(f"{src}: [{key}]: {what}" + _suggest(key, top + ["extends"]), key=key, source=src)
    resolved: list = []
    for t in top:
        if t in data:
            _check_table(ctx, t, data[t], resolved)
        elif TABLES[t][0]:
            raise ctx.error(t, None, "missing required table")
    if isinstance(data.get("can"), dict):
        can = data["can"]
        for sub in ("buses", "drives", "loadcells"):
            if sub not in can:
                raise ctx.error("can", None, f"missing [can.{sub}] (buses, drives and load cells come together)")
    return resolved
