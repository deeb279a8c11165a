"""``cdpr-rt tune``: search the gains on the offline simulation, write a rig file that extends the input and a
report of before and after.

    cdpr-rt tune --rig config/paper_planar4.toml --scenario nominal,noise --budget 30 --out out/tune \
        --write config/tuned_planar4.toml

``--fixed '{"tension": {"solver": "qp", "t_max": 120}}'`` holds rig-file tables fixed in every candidate and
writes them into the tuned file with the gains (docs/reproduction.md, "Tuned gains").

The arguments are declared in cdpr_rt/cli/__init__.py; ``tune_main(args)`` returns the exit code.
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 - after choosing the file backend

from cdpr_rt.config import load_rig
from cdpr_rt.errors import ConfigError
from cdpr_rt.sim.offline import SCENARIOS, run_scenario
from cdpr_rt.tune.search import Constraints, Horizon, gains_of, rig_file_text, tune
from cdpr_rt.tune.variants import rig_with


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def tune_main(args) -> int:
    try:
        rig = load_rig(args.rig)
    except ConfigError as exc:
        print(f"tune: {exc}", file=sys.stderr)
        return 2
    scen = tuple(s.strip() for s in args.scenario.split(",") if s.strip())
    bad = [s for s in scen if s not in SCENARIOS]
    if bad or not scen:
        print(f"tune: unknown scenario(s) {bad}; choose from {', '.join(SCENARIOS)}", file=sys.stderr)
        return 2
    w = _floats(args.window)
    if len(w) != 2 or not 0 <= w[0] < w[1] <= args.duration:
        print(f"tune: --window needs t0,t1 with 0 <= t0 < t1 <= --duration, got {args.window}", file=sys.stderr)
        return 2
    if args.budget < 0:
        print("tune: --budget must be >= 0", file=sys.stderr)
        return 2
    hz = Horizon(
        duration=args.duration,
        window=(w[0], w[1]),
        plant_dt=args.plant_dt or None,
        scenarios=scen,
        seeds=tuple(int(s) for s in _floats(args.seeds)) or (1,),
    )
    cons = Constraints(
        t_margin=args.t_margin,
        energy_factor=args.energy_factor,
        max_error=args.max_error,
        noise_t_margin=args.noise_t_margin,
        max_slack_noise=args.max_slack_noise,
    )
    start = None
    if args.start:
        s = json.loads(Path(args.start).read_text()) if Path(args.start).exists() else json.loads(args.start)
        start = {k: (np.asarray(v, float) if isinstance(v, list) else float(v)) for k, v in s.items()}
    fixed = None
    if args.fixed:
        fixed = json.loads(Path(args.fixed).read_text()) if Path(args.fixed).exists() else json.loads(args.fixed)
        if not isinstance(fixed, dict):
            print("tune: --fixed must be a JSON object of rig-file tables", file=sys.stderr)
            return 2
        try:
            rig_with(rig, fixed)
        except ConfigError as exc:
            print(f"tune: --fixed: {exc}", file=sys.stderr)
            return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    _say(
        f"tune: rig {rig.name}, scenarios {','.join(scen)} (noise seeds {list(hz.seeds)}), {hz.duration:g} s "
        f"runs, window {hz.window}, budget {args.budget}"
    )
    confirm = None
    if args.confirm_rig:
        try:
            confirm_rig = load_rig(args.confirm_rig)
        except ConfigError as exc:
            print(f"tune: --confirm-rig: {exc}", file=sys.stderr)
            return 2
        confirm = Confirm(
            Path(args.confirm_rig), confirm_rig, out / "confirm", args.confirm_duration, cons.t_margin, fixed
        )
    res = tune(
        rig,
        start=start,
        budget=args.budget,
        horizon=hz,
        constraints=cons,
        step=math.log(args.step),
        progress=_say,
        fixed=fixed,
        confirm=confirm,
    )
    best = res.best
    if confirm is not None:
        (out / "confirm.json").write_text(json.dumps(res.confirmed, indent=1, default=float))
        if not any(c["ok"] for c in res.confirmed):
            _say("tune: no candidate passed the lockstep confirm run on the simulated rig; no rig file written")
            return 1
        # the candidates in the order tune() handed them over: the best three feasible ones
        ranked = sorted((e for e in res.history if e.feasible), key=lambda e: e.value)[: len(res.confirmed)]
        k = min((i for i, c in enumerate(res.confirmed) if c["ok"]), key=lambda i: res.confirmed[i]["rms"])
        best = ranked[k]
        _say(f"tune: confirmed candidate {k + 1} ({1e3 * res.confirmed[k]['rms']:.2f} mm on {args.confirm_rig})")
    (out / "history.json").write_text(
        json.dumps(
            [
                {
                    "gains": e.gains,
                    "value": e.value,
                    "objective": e.objective,
                    "feasible": e.feasible,
                    "violations": e.violations,
                    "runs": e.runs,
                }
                for e in res.history
            ],
            indent=1,
            default=float,
        )
    )
    if not best.feasible:
        _say("tune: no candidate met the constraints; no rig file written")
        return 1
    name = args.name or f"{rig.name}_tuned"
    target = Path(args.write) if args.write else out / "tuned.toml"
    g = {k: (np.asarray(v, float) if isinstance(v, list) else v) for k, v in best.gains.items()}
    note = (
        f"Gains found by `cdpr-rt tune {command_line(args)}`\non the offline simulation "
        f"({hz.duration:g} s runs, error window {hz.window[0]:g}-{hz.window[1]:g} s, noise seeds "
        f"{list(hz.seeds)}): search objective {1e3 * best.objective:.2f} mm\nagainst "
        f'{1e3 * res.start.objective:.2f} mm for the input\'s gains (docs/reproduction.md, "Tuned gains").'
    )
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(rig_file_text(Path(args.rig), target, name, g, note, fixed))
    tuned = load_rig(target)  # the file must load and extend the input
    _say(f"tune: wrote {target}")
    final = rig.simulation["duration"] if args.final_duration is None else args.final_duration
    rows = {}
    logs = {}
    if final > 0:
        for label, r in (("input", rig), ("tuned", tuned)):
            for s in scen:
                _say(f"tune: report run {label} {s} ({final:g} s)")
                rr = run_scenario(r, s, final)
                rows[(label, s)] = rr["metrics"]
                logs[(label, s)] = rr["log"]
    (out / "report.md").write_text(report_text(args, rig, tuned, res, rows, final))
    if logs and not args.no_figures:
        report_figures(logs, out)
    _say(f"tune: wrote {out / 'report.md'}")
    return 0


class Confirm:
    """The second stage of the search: each of the best candidates runs on the simulated rig in lockstep
    (`cdpr-rt run --lockstep`, the sensor latency, noise, estimator, drives and fixture of the simulated robot),
    in a subprocess, from a rig file that extends ``rig_path`` with the candidate's gains and the search's
    ``fixed`` tables. A candidate passes with no fault and every measured tension at or above the confirm rig's
    t_min - ``t_margin``; the passing ones
    are ranked by their RMS error (over 10-30 s of trajectory, or the second half of a shorter run)."""

    def __init__(self, rig_path: Path, rig, folder: Path, duration: float, t_margin: float, fixed=None):
        self.rig_path, self.rig, self.folder = rig_path, rig, folder
        self.duration, self.t_margin, self.fixed = duration, t_margin, fixed

    def __call__(self, rigs: list) -> list[dict]:
        self.folder.mkdir(parents=True, exist_ok=True)
        out = []
        for k, cand in enumerate(rigs):
            g = gains_of(cand)
            path = self.folder / f"candidate_{k}.toml"
            note = "a candidate of cdpr-rt tune, confirmed in lockstep"
            path.write_text(rig_file_text(self.rig_path, path, f"{self.rig.name}_confirm_{k}", g, note, self.fixed))
            _say(f"tune: confirm {k + 1}/{len(rigs)}: lockstep run of {self.duration:g} s on {self.rig_path}")
            r = self.run(path, self.folder / f"run_{k}")
            t_floor = load_rig(path).tension["t_min"] - self.t_margin
            r["gains"] = {key: (v.tolist() if isinstance(v, np.ndarray) else v) for key, v in g.items()}
            r["ok"] = r.get("error") is None and not r["faults"] and r["tau_min"] is not None
            r["ok"] = r["ok"] and r["tau_min"] >= t_floor and r["rms"] is not None
            why = r.get("error") or (
                "; ".join(f["trigger"] for f in r["faults"]) or (f"tau_min {r['tau_min']} N < {t_floor:g} N")
            )
            _say(
                f"tune: confirm {k + 1}: "
                + (f"rms {1e3 * r['rms']:.2f} mm, tau_min {r['tau_min']:.1f} N" if r["ok"] else f"refused: {why}")
            )
            out.append(r)
        return out

    def run(self, rig_file: Path, out_dir: Path) -> dict:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        cmd = [sys.executable, "-m", "cdpr_rt.cli", "run", "--rig", str(rig_file), "--lockstep", "--quiet"]
        cmd += ["--duration", f"{self.duration:g}", "--json", "--out", str(out_dir), "--telemetry-port", str(port)]
        proc = subprocess.run(cmd, capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=3600)
        lines = proc.stdout.strip().splitlines()
        if proc.returncode != 0 or not lines:
            return {"error": f"cdpr-rt run exited {proc.returncode}: {proc.stderr.strip()[-300:]}", "faults": []}
        res = json.loads(lines[-1])
        rms = res.get("rms_e_10_30")
        if rms is None:
            series = np.load(out_dir / "series.npz")
            e = series["e_norm"][len(series["e_norm"]) // 2 :]
            rms = float(np.sqrt(np.mean(e * e))) if len(e) else None
        return {"rms": rms, "tau_min": res.get("tau_min"), "faults": res.get("faults") or [], "error": None}


def command_line(args) -> str:
    """The options of this run that differ from the defaults, as a command line."""
    parts = [f"--rig {args.rig}", f"--scenario {args.scenario}", f"--budget {args.budget}"]
    defaults = {
        "duration": 10.0,
        "window": "5,10",
        "seeds": "1,2",
        "plant_dt": 1e-3,
        "t_margin": 2.0,
        "noise_t_margin": None,
        "max_slack_noise": None,
        "energy_factor": 1.5,
        "max_error": 0.15,
        "step": 3.0,
        "start": None,
        "fixed": None,
        "confirm_rig": None,
        "confirm_duration": 12.0,
    }
    for k, d in defaults.items():
        v = getattr(args, k)
        if v != d:
            text = f"'{v}'" if k in ("start", "fixed") else str(v)
            parts.append(f"--{k.replace('_', '-')} {text}")
    return " ".join(parts)


def report_text(args, rig, tuned, res, rows, final) -> str:
    g0, g1 = gains_of(rig), gains_of(tuned)
    lines = [
        f"# Tuning report: {rig.name} -> {tuned.name}",
        "",
        f"Command: `cdpr-rt tune {command_line(args)} --out {args.out}"
        + (f" --write {args.write}" if args.write else "")
        + "`",
        "",
        "| gain | input | tuned |",
        "|---|---|---|",
    ]
    for k in ("kp", "kd", "alpha1", "sigma1", "gamma_theta", "epsilon", "ks"):
        a, b = g0[k], g1[k]
        fmt = (lambda v: ", ".join(f"{x:.4g}" for x in v)) if isinstance(a, np.ndarray) else (lambda v: f"{v:.4g}")
        lines.append(f"| {k} | {fmt(a)} | {fmt(b)} |")
    lines += [
        "",
        f"Search: {len(res.history)} evaluations; objective (mean RMS error over the search window) "
        f"{1e3 * res.start.objective:.2f} mm -> {1e3 * res.best.objective:.2f} mm.",
        "",
    ]
    if rows:
        lines += [
            f"Full runs ({final:g} s, the rig's plant step; error window 10-30 s clipped to the run):",
            "",
            "| gains | scenario | rms e (mm) | max e (mm) | tau min (N) | tau max (N) | energy (N^2 s) "
            "| slack samples | infeasible cycles | saturated cycles |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for (label, s), m in rows.items():
            rms, mx = m["rms_e_window"], m["max_e_window"]
            if rms is None:
                lines.append(f"| {label} | {s} | (run shorter than 10 s) |")
                continue
            lines.append(
                f"| {label} | {s} | {1e3 * rms:.2f} | {1e3 * mx:.2f} | {m['tau_min']:.1f} | "
                f"{m['tau_max']:.1f} | {m['energy']:.3g} | {m['slack_events']} | {m['infeasible_cycles']} | "
                f"{m['saturated_cycles']} |"
            )
        lines += ["", "![](error_norm.png) ![](tensions.png)", ""]
    return "\n".join(lines) + "\n"


def report_figures(logs: dict, out: Path) -> None:
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for (label, s), log in logs.items():
        ax.plot(log["t"], 1e3 * log["e_norm"], label=f"{label} {s}", lw=0.8)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("|e| (mm, rad)")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "error_norm.png", dpi=110)
    plt.close(fig)
    scen = sorted({s for _, s in logs})
    fig, axes = plt.subplots(len(scen), 2, figsize=(9, 3 * len(scen)), squeeze=False, sharey=True)
    for i, s in enumerate(scen):
        for j, label in enumerate(("input", "tuned")):
            log = logs.get((label, s))
            if log is None:
                continue
            axes[i][j].plot(log["t"], log["tau_meas"], lw=0.6)
            axes[i][j].set_title(f"{label} gains, {s}")
            axes[i][j].set_xlabel("t (s)")
        axes[i][0].set_ylabel("tension (N)")
    fig.tight_layout()
    fig.savefig(out / "tensions.png", dpi=110)
    plt.close(fig)
