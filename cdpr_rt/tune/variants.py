"""A rig with some keys replaced, parsed and validated exactly like a rig file that `extends` it."""

from __future__ import annotations

import copy
from pathlib import Path

from cdpr_rt.config import Rig, parse_rig


def merge(base: dict, over: dict) -> dict:
    """Nested merge of ``over`` into a deep copy of ``base`` (tables merge, other values replace)."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def rig_with(rig: Rig, overrides: dict, name: str | None = None) -> Rig:
    """``rig`` with ``overrides`` (a nested dict in the rig file's layout, e.g. ``{"control": {"outer":
    {"sigma1": 0.001}}}``) merged over its raw dict, checked against the schema (a bad key or value raises
    ConfigError naming it)."""
    data = merge(rig.raw, overrides)
    if name is not None:
        data = merge(data, {"rig": {"name": name}})
    return parse_rig(data, rig.source, Path(rig.source).parent, validate=True)


def no_disturbance(dof: int) -> dict:
    return {"simulation": {"disturbance": [0.0] * dof}}


def no_leakage() -> dict:
    return {"control": {"outer": {"sigma1": 0.0}}}


def noise_only(kind: str) -> dict:
    """Keep one of the Sim 4 noises ("pose", "vel", "tension"), zero the other two."""
    keys = {"pose": "noise_pose_var", "vel": "noise_vel_var", "tension": "noise_tension_var"}
    if kind not in keys:
        raise ValueError(f"noise kind must be one of {sorted(keys)}, got {kind!r}")
    return {"simulation": {v: 0.0 for k, v in keys.items() if k != kind}}
