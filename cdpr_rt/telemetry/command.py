"""Command channel: OFF unless the rig config says ``[telemetry] command_channel = true``.

When enabled, queryables ``cdpr/<rig>/cmd/start``, ``cdpr/<rig>/cmd/stop`` and ``cdpr/<rig>/cmd/trajectory``
accept a JSON payload (sent with ``session.get(key, payload=...)``), validate it, answer
``{"ok": true, "id": N, "message": ...}`` (reply) or ``{"ok": false, "error": ...}`` (reply_err), and put accepted
commands in a bounded queue that the runtime polls with :meth:`CommandChannel.poll` (never blocks).

When disabled nothing is declared on the network, so a request gets no reply at all and nothing can reach the
queue.

Payloads:
    start       {} or {"reason": str}
    stop        {} or {"reason": str}
    trajectory  {"poses": [{"t": float, "q": [float, ...]}, ...]}   t >= 0, strictly increasing, q finite,
                every q the same length (== dof when known); then the runtime's validator(t, q) -> (ok, message)
                checks workspace, tensions, speed and acceleration limits.
"""

from __future__ import annotations

import json
import math
import queue
import threading
from dataclasses import dataclass, field

import numpy as np

from cdpr_rt.control.trajectory import MAX_SAMPLES as _MAX_SAMPLES

from .schema import key, validate_rig_name

COMMANDS = ("start", "stop", "trajectory")
MAX_PAYLOAD = 4 << 20
MAX_POSES = 200_000
MAX_DURATION = _MAX_SAMPLES * 0.01 - 0.01  # s: what check_trajectory checks at dt = 0.01 within its cap


@dataclass
class Command:
    id: int
    kind: str  # "start" | "stop" | "trajectory"
    args: dict = field(default_factory=dict)
    t: np.ndarray | None = None  # trajectory: (N,) times
    q: np.ndarray | None = None  # trajectory: (N, dof) poses


def command_channel_enabled(rig_cfg) -> bool:
    """True only if ``[telemetry] command_channel`` is the boolean true."""
    if not isinstance(rig_cfg, dict):
        return False
    tel = rig_cfg.get("telemetry", {})
    if not isinstance(tel, dict):
        return False
    v = tel.get("command_channel", False)
    if not isinstance(v, bool):
        raise ValueError(f"[telemetry] command_channel must be true or false, got {v!r}")
    return v


class CommandChannel:
    """The runtime creates this (enabled or not) and polls it; the telemetry thread declares it on its session."""

    def __init__(self, enabled: bool = False, trajectory_validator=None, dof: int | None = None, maxsize: int = 16):
        self.enabled = bool(enabled)
        self.validator = trajectory_validator
        self.dof = dof
        self._queue: queue.Queue = queue.Queue(maxsize=maxsize)
        self._queryables = []
        self._lock = threading.Lock()
        self._next_id = 1
        self.accepted = 0
        self.rejected = 0  # well-formed but refused (validator, busy)
        self.malformed = 0  # not JSON / wrong structure

    # ---- runtime side --------------------------------------------------------------------------------------
    def poll(self) -> Command | None:
        try:
            return self._queue.get_nowait()
        except queue.Empty:
            return None

    def pending(self) -> int:
        return self._queue.qsize()

    def stats(self) -> dict:
        return {
            "enabled": self.enabled,
            "accepted": self.accepted,
            "rejected": self.rejected,
            "malformed": self.malformed,
            "pending": self.pending(),
        }

    # ---- network side --------------------------------------------------------------------------------------
    def declare(self, session, rig: str) -> None:
        """Declare the queryables on ``session`` (no-op when disabled)."""
        validate_rig_name(rig)
        if not self.enabled or self._queryables:
            return
        for kind in COMMANDS:
            self._queryables.append(
                session.declare_queryable(key(rig, f"cmd/{kind}"), lambda q, kind=kind: self._on_query(kind, q))
            )

    def undeclare(self) -> None:
        for q in self._queryables:
            try:
                q.undeclare()
            except Exception:  # noqa: BLE001 - session may already be closed
                pass
        self._queryables = []

    def _on_query(self, kind, query) -> None:
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            ok, body = self.handle(kind, payload)
        except Exception as exc:  # noqa: BLE001 - never raise into zenoh's thread
            self.malformed += 1
            ok, body = False, {"ok": False, "error": f"internal error: {type(exc).__name__}"}
        try:
            data = json.dumps(body)
            if ok:
                query.reply(query.key_expr, data, encoding="application/json")
            else:
                query.reply_err(data, encoding="application/json")
        except Exception:  # noqa: BLE001
            pass

    def handle(self, kind: str, payload: bytes) -> tuple[bool, dict]:
        """Validate one request and enqueue it; returns (ok, reply body). Transport-independent."""
        if not self.enabled:
            return False, {"ok": False, "error": "command channel disabled"}
        if kind not in COMMANDS:
            self.malformed += 1
            return False, {"ok": False, "error": f"unknown command {kind!r}"}
        err = None
        args: dict = {}
        cmd_t = cmd_q = None
        if len(payload) > MAX_PAYLOAD:
            err = f"payload too large ({len(payload)} bytes > {MAX_PAYLOAD})"
        else:
            try:
                obj = json.loads(payload) if payload.strip() else {}
            except (ValueError, UnicodeDecodeError) as exc:
                obj, err = None, f"payload is not JSON: {exc}"
            if err is None and not isinstance(obj, dict):
                err = "payload must be a JSON object"
            if err is None and kind in ("start", "stop"):
                extra = set(obj) - {"reason"}
                if extra:
                    err = f"unknown field(s) for {kind}: {sorted(extra)}"
                elif "reason" in obj and not isinstance(obj["reason"], str):
                    err = "reason must be a string"
                else:
                    args = dict(obj)
            elif err is None:
                cmd_t, cmd_q, err = self._parse_trajectory(obj)
        if err is not None:
            self.malformed += 1
            return False, {"ok": False, "error": err}
        if kind == "trajectory" and self.validator is not None:
            try:
                res = self.validator(cmd_t, cmd_q)
                vok, msg = bool(res[0]), str(res[1])
            except Exception as exc:  # noqa: BLE001
                vok, msg = False, f"validator failed: {type(exc).__name__}: {exc}"
            if not vok:
                self.rejected += 1
                return False, {"ok": False, "error": msg}
        with self._lock:
            cid = self._next_id
            cmd = Command(cid, kind, args, cmd_t, cmd_q)
            try:
                self._queue.put_nowait(cmd)
            except queue.Full:
                self.rejected += 1
                return False, {"ok": False, "error": "busy: command queue full"}
            self._next_id += 1
        self.accepted += 1
        msg = f"{kind} accepted" + (f" ({len(cmd_t)} poses)" if cmd_t is not None else "")
        return True, {"ok": True, "id": cid, "message": msg}

    def _parse_trajectory(self, obj):
        extra = set(obj) - {"poses"}
        if extra:
            return None, None, f"unknown field(s) for trajectory: {sorted(extra)}"
        poses = obj.get("poses")
        if not isinstance(poses, list) or not poses:
            return None, None, "trajectory needs a non-empty list 'poses'"
        if len(poses) > MAX_POSES:
            return None, None, f"too many poses ({len(poses)} > {MAX_POSES})"
        n = None
        ts, qs = [], []
        for i, p in enumerate(poses):
            if not isinstance(p, dict) or set(p) != {"t", "q"}:
                return None, None, f"pose {i}: must be an object with exactly 't' and 'q'"
            t, q = p["t"], p["q"]
            if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) or t < 0:
                return None, None, f"pose {i}: t must be a finite number >= 0"
            if t > MAX_DURATION:
                return (
                    None,
                    None,
                    (f"pose {i}: t={t} s is beyond the longest trajectory the validator checks ({MAX_DURATION:.0f} s)"),
                )
            if ts and t <= ts[-1]:
                return None, None, f"pose {i}: t={t} is not after the previous t={ts[-1]}"
            if (
                not isinstance(q, list)
                or not q
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in q)
            ):
                return None, None, f"pose {i}: q must be a non-empty list of finite numbers"
            if n is None:
                n = len(q)
                if self.dof is not None and n != self.dof:
                    return None, None, f"pose {i}: q has {n} values, the rig has dof={self.dof}"
            elif len(q) != n:
                return None, None, f"pose {i}: q has {len(q)} values, pose 0 has {n}"
            ts.append(float(t))
            qs.append(q)
        return np.asarray(ts, dtype=float), np.asarray(qs, dtype=float), None
