"""The robot as a Foxglove 3D scene: ``foxglove.SceneUpdate`` and ``foxglove.FrameTransform`` messages (JSON).

One scene per recorded state sample at a decimated rate: the frame (planar: the outline through the anchors),
the anchors, one entity per cable (a line from its anchor to its attachment point on the end-effector, coloured
by the measured tension between ``t_min`` (blue) and ``t_max`` (red), grey without a finite measurement), the
end-effector (the outline through its attachment points) and the desired position. The FrameTransform is the
end-effector's pose (frame ``end_effector`` in ``world``). Planar rigs are drawn in the z = 0 plane.

The schemas below are the subset of Foxglove's message definitions these messages use, each field one plain type
(the enumerated ``LinePrimitive.type`` as an integer: 0 line strip, 1 line loop, 2 line list). Foxglove picks the
3D renderer by the schema name.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

WORLD = "world"
BODY = "end_effector"
LINE_STRIP, LINE_LOOP = 0, 1

_NUM = {"type": "number"}


def _o(title=None, **props):
    d = {"type": "object", "properties": props}
    return {"title": title, **d} if title else d


def _arr(items):
    return {"type": "array", "items": items}


TIME = _o("time", sec={"type": "integer"}, nsec={"type": "integer"})
VECTOR3 = _o("foxglove.Vector3", x=_NUM, y=_NUM, z=_NUM)
QUATERNION = _o("foxglove.Quaternion", x=_NUM, y=_NUM, z=_NUM, w=_NUM)
POSE = _o("foxglove.Pose", position=VECTOR3, orientation=QUATERNION)
COLOR = _o("foxglove.Color", r=_NUM, g=_NUM, b=_NUM, a=_NUM)
KEY_VALUE = _o("foxglove.KeyValuePair", key={"type": "string"}, value={"type": "string"})
LINE = _o(
    "foxglove.LinePrimitive",
    type={"type": "integer"},
    pose=POSE,
    thickness=_NUM,
    scale_invariant={"type": "boolean"},
    points=_arr(VECTOR3),
    color=COLOR,
)
SPHERE = _o("foxglove.SpherePrimitive", pose=POSE, size=VECTOR3, color=COLOR)
ENTITY = _o(
    "foxglove.SceneEntity",
    timestamp=TIME,
    frame_id={"type": "string"},
    id={"type": "string"},
    frame_locked={"type": "boolean"},
    metadata=_arr(KEY_VALUE),
    lines=_arr(LINE),
    spheres=_arr(SPHERE),
)
SCENE_UPDATE_SCHEMA = _o("foxglove.SceneUpdate", entities=_arr(ENTITY))
FRAME_TRANSFORM_SCHEMA = _o(
    "foxglove.FrameTransform",
    timestamp=TIME,
    parent_frame_id={"type": "string"},
    child_frame_id={"type": "string"},
    translation=VECTOR3,
    rotation=QUATERNION,
)

IDENTITY = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
GREY = {"r": 0.6, "g": 0.6, "b": 0.6, "a": 1.0}


def _v3(p) -> dict:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2]) if len(p) > 2 else 0.0}


def _finite_vec(v, n: int) -> bool:
    return (
        isinstance(v, list)
        and len(v) == n
        and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
    )


def tension_color(tau, t_min: float, t_max: float) -> dict:
    """Blue at ``t_min`` to red at ``t_max`` (clipped); grey when ``tau`` is not a finite number."""
    if tau is None or not math.isfinite(tau):
        return dict(GREY)
    u = min(1.0, max(0.0, (tau - t_min) / (t_max - t_min)))
    return {"r": u, "g": 0.2, "b": 1.0 - u, "a": 1.0}


def quaternion(geometry, q) -> dict:
    """The end-effector's orientation (x, y, z, w) from the pose ``q``."""
    if geometry.planar:
        h = 0.5 * float(q[2])
        return {"x": 0.0, "y": 0.0, "z": math.sin(h), "w": math.cos(h)}
    x, y, z, w = Rotation.from_matrix(geometry.rot(q)).as_quat()
    return {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}


class SceneBuilder:
    """SceneUpdate / FrameTransform messages of a rig (``cdpr_rt.model.kinematics.Geometry`` and its tension
    limits) from recorded state messages (dicts with ``q``, ``tau_meas``, ``q_des``)."""

    def __init__(self, geometry, t_min: float, t_max: float, hz: float = 20.0):
        if not (math.isfinite(t_min) and math.isfinite(t_max) and t_min < t_max):
            raise ValueError(f"tension limits t_min {t_min} < t_max {t_max} expected")
        if not (isinstance(hz, (int, float)) and math.isfinite(hz) and hz > 0):
            raise ValueError(f"scene rate must be a positive number of Hz, got {hz!r}")
        self.g = geometry
        self.t_min, self.t_max = float(t_min), float(t_max)
        self.period = 1.0 / hz
        self._next_t = -math.inf

    def due(self, t) -> bool:
        """True for the first sample of each scene period (by the loop's ``t``); advances the period."""
        if t is None or not math.isfinite(t) or t + 1e-9 < self._next_t:
            return False
        nt = self._next_t + self.period
        self._next_t = nt if nt > t else t + self.period
        return True

    def _pose(self, q):
        return np.asarray(q[:2] if self.g.planar else q[:3], dtype=float)

    def scene(self, d: dict, ns: int) -> dict | None:
        """The SceneUpdate of state message ``d`` at log time ``ns``; None without a finite pose."""
        q = d.get("q")
        if not _finite_vec(q, self.g.dof):
            return None
        stamp = {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}
        Bw, _ = self.g.attachments_world(q)
        tau = d.get("tau_meas")
        tau = tau if isinstance(tau, list) else []

        def entity(eid, lines=(), spheres=(), meta=()):
            return {
                "timestamp": stamp,
                "frame_id": WORLD,
                "id": eid,
                "frame_locked": False,
                "metadata": [{"key": k, "value": v} for k, v in meta],
                "lines": list(lines),
                "spheres": list(spheres),
            }

        def line(kind, pts, color, thickness):
            return {
                "type": kind,
                "pose": IDENTITY,
                "thickness": thickness,
                "scale_invariant": False,
                "points": [_v3(p) for p in pts],
                "color": color,
            }

        def sphere(p, size, color):
            return {
                "pose": {"position": _v3(p), "orientation": IDENTITY["orientation"]},
                "size": {"x": size, "y": size, "z": size},
                "color": color,
            }

        white = {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0}
        ents = []
        if self.g.planar:
            ents.append(entity("frame", lines=[line(LINE_LOOP, self.g.A, GREY, 0.01)]))
        ents.append(entity("anchors", spheres=[sphere(a, 0.04, white) for a in self.g.A]))
        for i in range(self.g.n):
            ti = tau[i] if i < len(tau) and _finite_vec(tau[i : i + 1], 1) else None
            ents.append(
                entity(
                    f"cable_{i}",
                    lines=[line(LINE_STRIP, [self.g.A[i], Bw[i]], tension_color(ti, self.t_min, self.t_max), 0.01)],
                    meta=[("tension", "nan" if ti is None else repr(float(ti)))],
                )
            )
        ents.append(entity(BODY, lines=[line(LINE_LOOP, Bw, white, 0.015)]))
        qd = d.get("q_des")
        if _finite_vec(qd, self.g.dof):
            ents.append(
                entity("desired", spheres=[sphere(self._pose(qd), 0.03, {"r": 0.1, "g": 0.9, "b": 0.1, "a": 1.0})])
            )
        return {"entities": ents}

    def transform(self, d: dict, ns: int) -> dict:
        """The FrameTransform world -> end_effector of state message ``d`` (call after :meth:`scene` is not None)."""
        q = d["q"]
        return {
            "timestamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000},
            "parent_frame_id": WORLD,
            "child_frame_id": BODY,
            "translation": _v3(self._pose(q)),
            "rotation": quaternion(self.g, q),
        }
