"""Rig configuration: TOML files under config/, validated with errors that name the key.

`load_rig(path)` reads the file and the files it ``extends``, checks the merged dict against the one schema of
every rig key (cdpr_rt/rig_schema.py: unknown keys with the nearest valid one, types, lengths per cable, ranges)
and returns a `Rig` holding the raw dict and the typed pieces the pure layers need. Sections that belong to the
I/O layers ([can], [vision], [safety], [telemetry]) are kept as dicts and read by their owners through the same
`ConfigError` and `Section` helpers, so every message reads like
``config/sim_planar4.toml: [control.outer] kp: expected 3 numbers, got 2``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cdpr_rt import rig_schema
from cdpr_rt.errors import ConfigError
from cdpr_rt.model.dynamics import RigidBody
from cdpr_rt.model.kinematics import Geometry

_MISSING = object()


class Section:
    """Typed access to one table of the rig file, with the key path in every error."""

    def __init__(self, data: dict, path: str, source: str = "<rig>"):
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: [{path}] must be a table, got {type(data).__name__}")
        self.data, self.path, self.source = data, path, source
        self._used: set[str] = set()

    def _err(self, key: str, msg: str) -> ConfigError:
        if not self.path:
            return ConfigError(f"{self.source}: [{key}]: {msg}", key=key, source=self.source)
        return ConfigError(f"{self.source}: [{self.path}] {key}: {msg}", key=f"{self.path}.{key}", source=self.source)

    def has(self, key: str) -> bool:
        return key in self.data

    def _get(self, key, default):
        self._used.add(key)
        if key in self.data:
            return self.data[key]
        if default is _MISSING:
            raise self._err(key, "missing required key")
        return default

    def sub(self, key: str, default=_MISSING) -> Section:
        v = self._get(key, {} if default is _MISSING else default)
        if key not in self.data and default is _MISSING:
            raise self._err(key, "missing required table")
        return Section(v, f"{self.path}.{key}" if self.path else key, self.source)

    def number(self, key, default=_MISSING, *, min=None, max=None, positive=False, integer=False) -> float:
        v = self._get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self._err(key, f"expected a number, got {type(v).__name__} {v!r}")
        if integer and not float(v).is_integer():
            raise self._err(key, f"expected an integer, got {v!r}")
        if not math.isfinite(v):
            raise self._err(key, f"must be finite, got {v!r}")
        if positive and v <= 0:
            raise self._err(key, f"must be > 0, got {v!r}")
        if min is not None and v < min:
            raise self._err(key, f"must be >= {min}, got {v!r}")
        if max is not None and v > max:
            raise self._err(key, f"must be <= {max}, got {v!r}")
        return int(v) if integer else float(v)

    def integer(self, key, default=_MISSING, **kw) -> int:
        return int(self.number(key, default, integer=True, **kw))

    def string(self, key, default=_MISSING, *, choices=None) -> str:
        v = self._get(key, default)
        if not isinstance(v, str):
            raise self._err(key, f"expected a string, got {type(v).__name__} {v!r}")
        if choices is not None and v not in choices:
            raise self._err(key, f"must be one of {sorted(choices)}, got {v!r}")
        return v

    def boolean(self, key, default=_MISSING) -> bool:
        v = self._get(key, default)
        if not isinstance(v, bool):
            raise self._err(key, f"expected true or false, got {v!r}")
        return v

    def vector(self, key, length=None, default=_MISSING, *, positive=False, nonneg=False) -> np.ndarray:
        v = self._get(key, default)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and length is not None and default is not _MISSING:
            v = [v] * length  # a scalar default broadcast
        if not isinstance(v, (list, tuple)) or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in v
        ):
            raise self._err(key, f"expected a list of numbers, got {v!r}")
        if length is not None and len(v) != length:
            raise self._err(key, f"expected {length} numbers, got {len(v)}")
        a = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(a)):
            raise self._err(key, "all values must be finite")
        if positive and np.any(a <= 0):
            raise self._err(key, f"all values must be > 0, got {v!r}")
        if nonneg and np.any(a < 0):
            raise self._err(key, f"all values must be >= 0, got {v!r}")
        return a

    def matrix(self, key, cols_options=(2, 3)) -> np.ndarray:
        v = self._get(key, _MISSING)
        if not isinstance(v, list) or not v or not all(isinstance(r, list) for r in v):
            raise self._err(key, f"expected a list of points, e.g. [[x, y], ...], got {v!r}")
        lens = {len(r) for r in v}
        if len(lens) != 1 or next(iter(lens)) not in cols_options:
            raise self._err(key, f"every point must have {' or '.join(map(str, cols_options))} coordinates")
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise self._err(key, "coordinates must be numbers") from None
        if not np.all(np.isfinite(a)):
            raise self._err(key, "coordinates must be finite")
        return a

    def raw(self, key, default=_MISSING):
        return self._get(key, default)


@dataclass
class Rig:
    source: str
    raw: dict
    name: str
    dof: int
    geometry: Geometry
    body: RigidBody  # the controller's nominal model
    actuator: dict
    tension: dict
    control: dict
    trajectory: dict
    simulation: dict
    plant: dict  # true plant parameters for simulation (defaults: nominal)

    @property
    def n(self) -> int:
        return self.geometry.n

    def section(self, name: str) -> Section:
        return Section(self.raw.get(name, {}), name, self.source)


def _actuator(s: Section, n: int) -> dict:
    a = {
        "pulley_radius": s.number("pulley_radius", positive=True),
        "gear_ratio": s.number("gear_ratio", 1.0, positive=True),
        "rated_torque": s.number("rated_torque", 1.0, positive=True),
        "max_torque": s.number("max_torque", 50.0, positive=True),
        "friction_viscous": s.vector("friction_viscous", n, 1.0, nonneg=True),
        "friction_coulomb": s.vector("friction_coulomb", n, 1.0, nonneg=True),
        "friction_tanh": s.number("friction_tanh", 10.0, positive=True),
        "comp_viscous": s.vector("comp_viscous", n, 0.5, nonneg=True),
        "comp_coulomb": s.vector("comp_coulomb", n, 0.5, nonneg=True),
    }
    return a


def _control(s: Section, dof: int, n_params: int, n: int) -> dict:
    o = s.sub("outer")
    c = {
        "period": s.number("period", 0.001, positive=True, max=0.1),
        "inner": s.string("inner", "rise", choices={"rise", "pid"}),
        "outer": {
            "kp": o.vector("kp", dof, positive=True),
            "kd": o.vector("kd", dof, positive=True),
            "alpha1": o.number("alpha1", positive=True),
            "gamma_theta": o.vector("gamma_theta", n_params, nonneg=True),
            "gamma_delta": o.number("gamma_delta", min=0.0),
            "sigma1": o.number("sigma1", 0.01, min=0.0),
            "sigma2": o.number("sigma2", 0.01, min=0.0),
            "epsilon": o.number("epsilon", positive=True),
            "theta_hat0": o.vector("theta_hat0", n_params),
            "delta_hat0": o.number("delta_hat0", 0.5, min=0.0),
            "theta_min": o.vector("theta_min", n_params),
            "theta_max": o.vector("theta_max", n_params),
            "delta_max": o.number("delta_max", 50.0, positive=True),
            "projection_band": o.number("projection_band", 0.05, positive=True, max=0.5),
            "adapt": o.boolean("adapt", True),
        },
    }
    oc = c["outer"]
    for i in range(n_params):
        if not oc["theta_min"][i] < oc["theta_max"][i]:
            raise ConfigError(f"{s.source}: [control.outer] theta_min/theta_max: element {i} needs min < max")
        if not oc["theta_min"][i] <= oc["theta_hat0"][i] <= oc["theta_max"][i]:
            raise ConfigError(
                f"{s.source}: [control.outer] theta_hat0: element {i} ({oc['theta_hat0'][i]}) "
                f"outside [theta_min, theta_max]"
            )
    r = s.sub("rise", {})
    c["rise"] = {
        "ks": r.number("ks", 5.0, positive=True),
        "kr": r.number("kr", 1.0, min=0.0),
        "alpha2": r.number("alpha2", 3.0, positive=True),
    }
    p = s.sub("pid", {})
    c["pid"] = {
        "kp": p.number("kp", 0.2, min=0.0),
        "ki": p.number("ki", 150.0, min=0.0),
        "kd": p.number("kd", 0.0, min=0.0),
        "d_filter_hz": p.number("d_filter_hz", 100.0, positive=True),
        "i_limit": p.number("i_limit", 200.0, positive=True),
    }
    return c


def _tension(s: Section) -> dict:
    t = {
        "t_min": s.number("t_min", min=0.0),
        "t_max": s.number("t_max", positive=True),
        "solver": s.string("solver", "closed_form", choices={"closed_form", "qp"}),
        "max_step": s.number("max_step", 0.0, min=0.0),
        "fallback": s.string("fallback", "last_feasible", choices={"last_feasible", "clamp"}),
    }
    if t["t_min"] >= t["t_max"]:
        raise ConfigError(f"{s.source}: [tension] t_min ({t['t_min']}) must be below t_max ({t['t_max']})")
    return t


def _trajectory(s: Section, dof: int, source_dir: Path) -> dict:
    kind = s.string("kind", "circle", choices={"circle", "csv"})
    t = {
        "kind": kind,
        "q0": s.vector("q0", dof),
        "max_speed": s.number("max_speed", 1.0, positive=True),
        "max_accel": s.number("max_accel", 5.0, positive=True),
    }
    if kind == "circle":
        t["center"] = s.vector("center", dof)
        t["radius"] = s.number("radius", positive=True)
        t["period"] = s.number("period", positive=True)
        t["axes"] = [int(a) for a in s.vector("axes", 2, [0, 1])]
        if any(a < 0 or a >= dof for a in t["axes"]) or t["axes"][0] == t["axes"][1]:
            raise ConfigError(f"{s.source}: [trajectory] axes: two different coordinate indices below {dof}")
    else:
        p = Path(s.string("file"))
        t["file"] = str(p if p.is_absolute() else (source_dir / p))
    return t


def _simulation(s: Section, dof: int, n: int) -> dict:
    return {
        "duration": s.number("duration", 30.0, positive=True),
        "plant_dt": s.number("plant_dt", 2.5e-4, positive=True),
        "disturbance": s.vector("disturbance", dof, 0.0),
        "disturbance_freq": s.number("disturbance_freq", 1.0, min=0.0),
        "noise_pose_var": s.number("noise_pose_var", 2e-3, min=0.0),
        "noise_vel_var": s.number("noise_vel_var", 2e-4, min=0.0),
        "noise_tension_var": s.number("noise_tension_var", 20.0, min=0.0),
        "noise_ref_rate": s.number("noise_ref_rate", 1000.0, positive=True),
        "nonadaptive_offset": s.number("nonadaptive_offset", 0.05),
        "seed": s.integer("seed", 1),
    }


def _plant(s: Section, rig_body: RigidBody, actuator: dict, geometry: Geometry) -> dict:
    """True plant parameters (the sim's 'real robot'); default equal to the nominal model."""
    n = geometry.n
    p = {
        "mass": s.number("mass", rig_body.mass, positive=True),
        "inertia": s.vector("inertia", rig_body.inertia.size, list(rig_body.inertia), positive=True),
        "anchor_error": s.number("anchor_error", 0.0, min=0.0),
        "friction_viscous": s.vector("friction_viscous", n, list(actuator["friction_viscous"]), nonneg=True),
        "friction_coulomb": s.vector("friction_coulomb", n, list(actuator["friction_coulomb"]), nonneg=True),
        "loadcell_offset": s.vector("loadcell_offset", n, 0.0),
        "seed": s.integer("seed", 7),
    }
    return p


def parse_rig(
    data: dict,
    source: str = "<rig>",
    source_dir: Path | None = None,
    *,
    validate: bool = False,
    origins: dict | None = None,
    files=(),
) -> Rig:
    """The typed rig from a merged rig dict. ``validate``: check it against the schema first (load_rig does, with
    ``origins``, the file of every key, and ``files``, the extends chain); without, only what the typed pieces
    read is checked."""
    if validate:
        rig_schema.validate(data, source, origins, files=files, strict_kinds=origins is not None)
    root = Section(data, "", source)
    source_dir = source_dir or Path(".")
    rig = root.sub("rig")
    name = rig.string("name")
    if not name.replace("_", "").replace("-", "").isalnum():
        raise ConfigError(f"{source}: [rig] name: only letters, digits, '_' and '-' (it is a Zenoh key), got {name!r}")
    dof = rig.integer("dof")
    if dof not in (3, 6):
        raise ConfigError(f"{source}: [rig] dof: must be 3 (planar) or 6 (spatial), got {dof}")
    g = root.sub("geometry")
    cols = 2 if dof == 3 else 3
    A = g.matrix("anchors", (cols,))
    B = g.matrix("attachments", (cols,))
    if A.shape != B.shape:
        raise ConfigError(f"{source}: [geometry] attachments: {len(B)} points for {len(A)} anchors")
    if len(A) <= dof:
        raise ConfigError(f"{source}: [geometry] anchors: a fully constrained robot needs more than {dof} cables")
    geometry = Geometry(A, B)
    d = root.sub("dynamics")
    inertia = (
        d.vector("inertia", 1 if dof == 3 else 3, positive=True)
        if isinstance(d.raw("inertia"), list)
        else np.array([d.number("inertia", positive=True)])
    )
    body = RigidBody(
        dof,
        d.number("mass", positive=True),
        inertia,
        d.number("gravity", 9.81, min=0.0),
        d.vector("viscous", dof, 0.0, nonneg=True),
        d.vector("coulomb", dof, 0.0, nonneg=True),
    )
    actuator = _actuator(root.sub("actuator"), geometry.n)
    tension = _tension(root.sub("tension"))
    control = _control(root.sub("control"), dof, body.n_params, geometry.n)
    trajectory = _trajectory(root.sub("trajectory"), dof, source_dir)
    simulation = _simulation(root.sub("simulation", {}), dof, geometry.n)
    plant = _plant(root.sub("plant", {}), body, actuator, geometry)
    return Rig(source, data, name, dof, geometry, body, actuator, tension, control, trajectory, simulation, plant)


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _resolve_relative_files(data: dict, here: Path) -> None:
    """File names in a rig file ([can.loadcells] dbc, [trajectory] file) are relative to that rig file."""
    for table, key in (("can.loadcells", "dbc"), ("trajectory", "file")):
        sec = config_get(data, table)
        if isinstance(sec, dict) and isinstance(sec.get(key), str) and not Path(sec[key]).is_absolute():
            cand = here / sec[key]
            if cand.exists():
                sec[key] = str(cand.resolve())


def read_rig_dict(path, _seen=()) -> dict:
    """The rig file as a dict, with `extends = "other.toml"` (relative to this file) merged underneath."""
    return merge_layers(read_rig_layers(path, _seen))


def read_rig_layers(path, _seen=(), _name=None) -> list[tuple[str, dict]]:
    """The extends chain of a rig file, base first: ``[(file, dict), ...]`` (each dict as read, files it names
    resolved relative to it, ``extends`` removed). The top file is named as given, the others relative to the
    current directory where they are under it."""
    path = Path(path)
    name = _name if _name is not None else str(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{name}: cannot read rig file: {exc.strerror}", source=name) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{name}: not valid TOML: {exc}", source=name) from None
    _resolve_relative_files(data, path.parent)
    base = data.pop("extends", None)
    if base is None:
        return [(name, data)]
    if not isinstance(base, str):
        raise ConfigError(f"{name}: extends: expected a file name, got {base!r}", key="extends", source=name)
    bpath = (path.parent / base).resolve()
    if bpath in _seen or bpath == path.resolve():
        raise ConfigError(f"{name}: extends: {base} includes itself", key="extends", source=name)
    try:
        bname = str(bpath.relative_to(Path.cwd()))
    except ValueError:
        bname = str(bpath)
    return read_rig_layers(bpath, _seen + (path.resolve(),), bname) + [(name, data)]


def merge_layers(layers) -> dict:
    data: dict = {}
    for _, d in layers:
        data = _merge(data, d)
    return data


def key_origins(layers) -> dict[str, str]:
    """Dotted key or table -> the file of the extends chain that set it last (tables: the last file that has
    them)."""
    out: dict[str, str] = {}

    def walk(d, prefix, name):
        for k, v in d.items():
            path = f"{prefix}.{k}" if prefix else k
            out[path] = name
            if isinstance(v, dict):
                walk(v, path, name)

    for name, d in layers:
        walk(d, "", name)
    return out


def load_rig(path) -> Rig:
    """Read, merge, check against the schema (every error names the file of the extends chain that set the
    key) and parse a rig file."""
    path = Path(path)
    layers = read_rig_layers(path)
    return parse_rig(
        merge_layers(layers),
        str(path),
        path.parent,
        validate=True,
        origins=key_origins(layers),
        files=[name for name, _ in layers],
    )


def config_get(data: dict, dotted: str, default: Any = None) -> Any:
    cur = data
    for part in dotted.split("."):
        if not isinstance(cur, dict) or part not in cur:
            return default
        cur = cur[part]
    return cur
