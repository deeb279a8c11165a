"""The check of `cdpr-rt check --rig FILE` (cdpr_rt.cli.check): the resolved rig, every key with its value and
where it came from (a file of the extends chain, or the default), the CAN bus budget and the trajectory check.
Starts nothing, opens nothing."""

from __future__ import annotations

import json
import math
from pathlib import Path

from cdpr_rt import rig_schema
from cdpr_rt.config import ConfigError, key_origins, merge_layers, parse_rig, read_rig_layers
from cdpr_rt.runtime.preflight import check_can, check_rig_trajectory, telemetry_listen


def _fmt(v) -> str:
    if v is None:
        return "(not set)"
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return json.dumps(v)


def check_rig(path) -> dict:
    """The check as a dict: ``ok``, ``error`` (one line or None), ``files`` (base first), ``keys``
    (table, key, value, source, note, type, rule), ``budget`` (per bus) and ``trajectory``."""
    out = {"rig": str(path), "ok": False, "error": None, "files": [], "keys": [], "budget": None, "trajectory": None}
    try:
        layers = read_rig_layers(path)
        out["files"] = [name for name, _ in layers]
        data = merge_layers(layers)
        resolved = rig_schema.validate(data, str(path), key_origins(layers), files=out["files"])
        out["keys"] = [
            {
                "table": t,
                "key": k,
                "value": v,
                "source": src,
                "note": note,
                "type": spec.type.name if spec else "",
                "rule": spec.rule if spec else "",
            }
            for t, k, v, src, note, spec in resolved
        ]
        rig = parse_rig(data, str(path), Path(path).parent)
        if isinstance(rig.raw.get("can"), dict):
            budgets = check_can(rig)
            out["budget"] = {
                b.bus: {
                    "load": round(b.load, 4),
                    "limit": b.limit,
                    "bitrate": b.bitrate,
                    "fd": b.fd,
                    "ok": b.ok,
                    "table": b.table(),
                    "frames": [
                        {"name": f[0], "id": f[1], "dlc": f[2], "rate_hz": f[3], "bits": f[4], "share": round(f[5], 5)}
                        for f in b.frames
                    ],
                }
                for b in budgets.values()
            }
        if rig.raw.get("telemetry") is not None:
            telemetry_listen(rig)
        rep = check_rig_trajectory(rig)
        out["trajectory"] = {
            "ok": rep.ok,
            "samples": rep.samples,
            "text": str(rep),
            "first_bad": rep.first_bad,
            "t_bad": rep.t_bad,
            "reason": rep.reason,
            "tau_min": None if math.isnan(rep.tau_min) else rep.tau_min,
            "tau_max": None if math.isnan(rep.tau_max) else rep.tau_max,
        }
        if not rep.ok:
            raise ConfigError(f"{path}: {rep}", key="trajectory", source=str(path))
        out["ok"] = True
    except ConfigError as exc:
        out["error"] = str(exc)
    return out


def render(res: dict) -> str:
    lines = [f"rig {res['rig']}" + (f" (extends {' <- '.join(res['files'][:-1])})" if len(res["files"]) > 1 else "")]
    table = None
    width = max([len(f"{r['key']} = {_fmt(r['value'])}") for r in res["keys"]] + [20])
    width = min(width, 60)
    for r in res["keys"]:
        if r["table"] != table:
            table = r["table"]
            lines.append(f"[{table}]")
        kv = f"{r['key']} = {_fmt(r['value'])}"
        note = f"  ({r['note']})" if r["note"] else ""
        lines.append(f"  {kv:<{width}}  {r['source']}{note}")
    if res["budget"] is not None:
        lines.append("bus budget (worst-case bit stuffing):")
        lines += ["  " + ln for b in res["budget"].values() for ln in b["table"].splitlines()]
    elif res["keys"]:
        lines.append("bus budget: no [can] table (an offline rig for cdpr-rt simulate; cdpr-rt run needs [can])")
    if res["trajectory"] is not None:
        lines.append(res["trajectory"]["text"])
    lines.append("check: ok" if res["ok"] else f"check: refused: {res['error']}")
    return "\n".join(lines)
