"""Constrained search of the controller gains on the offline simulation.

The decision vector is the logarithm of seven gains (`PARAMS`): the outer loop's Kp and Kd (translation; the
rotation gains keep their ratio to them), alpha1, the leakage sigma1, the mass adaptation gain Gamma_1, the
robust term's epsilon, and the RISE gain ks of the inner loop. Every candidate is a rig
(`cdpr_rt.tune.variants.rig_with`) run through `cdpr_rt.sim.offline.run_scenario`: the nominal scenario and
the noise scenario (Sim 4) with several seeds, on a short horizon, the error taken over a window after the
start transient.

Objective: the mean over those runs of the RMS error over the window (m). Constraints a rig engineer sets
(`Constraints`), checked on every run: every true cable tension within [t_min - t_margin, t_max - t_margin], no
motor torque at the drive clamp (`saturated_cycles`), no infeasible tension distribution in the nominal run,
the energy (integral of tau^T tau) within `energy_factor` times the input gains' energy, the error inside the
window under `max_error` (a run that leaves it is stopped early), and, optionally, a looser tension margin and a
cap on slack cable samples for the noise runs. A violated constraint makes the
value 1 + the summed relative violations, above any feasible value, so that Nelder-Mead (scipy.optimize)
walks back into the feasible set.

``fixed`` (a nested dict in the rig file's layout, e.g. ``{"tension": {"solver": "qp", "t_max": 100.0}}``) is
merged into every candidate, not into the input's reference run, and is written into the tuned rig file with
the gains: the settings a search holds fixed while it moves the gains (tension solver and bounds, RISE kr and
alpha2, gamma_delta, ...). The tension constraints use the candidate's own [t_min, t_max].

`tune(...)` returns a `TuneResult`; `confirm`, a callable taking the best rigs, is the hook for a second
stage (the lockstep run on the simulated rig) that re-ranks the last candidates; `None` skips it.
"""

from __future__ import annotations

import math
import os.path
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from cdpr_rt.sim.offline import run_scenario
from cdpr_rt.tune.variants import merge, rig_with

# searched gains (log scale) and their bounds; "kp"/"kd" scale every axis (the rotation keeps its ratio)
PARAMS = ("kp", "kd", "alpha1", "sigma1", "gamma_m", "epsilon", "ks")
BOUNDS = {
    "kp": (0.5, 500.0),
    "kd": (0.5, 500.0),
    "alpha1": (0.05, 20.0),
    "sigma1": (1e-5, 0.1),
    "gamma_m": (0.01, 50.0),
    "epsilon": (1e-3, 10.0),
    "ks": (0.5, 50.0),
}


@dataclass
class Constraints:
    t_margin: float = 2.0  # N: true tensions within [t_min - t_margin, t_max - t_margin]
    energy_factor: float = 1.5  # energy <= factor x the start gains' energy (same run)
    max_saturated: int = 0  # controller cycles with a motor at the drive clamp, per run
    max_infeasible_nominal: int = 0
    max_error: float = 0.15  # m: a run whose error norm exceeds it in the window is stopped and fails
    noise_t_margin: float | None = None  # N below t_min allowed in the noise runs (None: t_margin)
    max_slack_noise: int | None = None  # slack samples (per cable and step) allowed per noise run; None: any


@dataclass
class Horizon:
    duration: float = 10.0  # s per run
    window: tuple[float, float] = (5.0, 10.0)
    plant_dt: float | None = 1e-3  # coarser plant step for the search (None: the rig's)
    scenarios: tuple[str, ...] = ("nominal", "noise")
    seeds: tuple[int, ...] = (1, 2)  # noise seeds


@dataclass
class Evaluation:
    gains: dict
    value: float
    objective: float
    feasible: bool
    violations: dict
    runs: dict  # label -> metrics
    wall_s: float


@dataclass
class TuneResult:
    start: Evaluation
    best: Evaluation
    history: list = field(default_factory=list)
    confirmed: object = None


def gains_of(rig) -> dict:
    oc, rise = rig.control["outer"], rig.control["rise"]
    return {
        "kp": np.asarray(oc["kp"], float).copy(),
        "kd": np.asarray(oc["kd"], float).copy(),
        "alpha1": float(oc["alpha1"]),
        "sigma1": float(oc["sigma1"]),
        "gamma_theta": np.asarray(oc["gamma_theta"], float).copy(),
        "epsilon": float(oc["epsilon"]),
        "ks": float(rise["ks"]),
    }


def to_vector(g: dict, ref: dict) -> np.ndarray:
    """log of each searched gain; kp, kd as the log of the translation gain (axis 0), gamma_m the mass
    entry of gamma_theta."""
    return np.array(
        [
            math.log(g["kp"][0]),
            math.log(g["kd"][0]),
            math.log(g["alpha1"]),
            math.log(g["sigma1"]),
            math.log(g["gamma_theta"][0]),
            math.log(g["epsilon"]),
            math.log(g["ks"]),
        ]
    )


def from_vector(x: np.ndarray, ref: dict) -> dict:
    """Gains from a log vector; the rotation gains keep the ratio they have in ``ref``; clipped to BOUNDS."""
    v = {k: float(np.clip(math.exp(xi), *BOUNDS[k])) for k, xi in zip(PARAMS, x)}
    kp = np.asarray(ref["kp"], float) * (v["kp"] / ref["kp"][0])
    kd = np.asarray(ref["kd"], float) * (v["kd"] / ref["kd"][0])
    gam = np.asarray(ref["gamma_theta"], float).copy()
    gam[0] = v["gamma_m"]
    return {
        "kp": kp,
        "kd": kd,
        "alpha1": v["alpha1"],
        "sigma1": v["sigma1"],
        "gamma_theta": gam,
        "epsilon": v["epsilon"],
        "ks": v["ks"],
    }


def gains_overrides(g: dict) -> dict:
    """The rig-file tables that carry the gains."""
    return {
        "control": {
            "outer": {
                "kp": [float(x) for x in g["kp"]],
                "kd": [float(x) for x in g["kd"]],
                "alpha1": float(g["alpha1"]),
                "sigma1": float(g["sigma1"]),
                "gamma_theta": [float(x) for x in g["gamma_theta"]],
                "epsilon": float(g["epsilon"]),
            },
            "rise": {"ks": float(g["ks"])},
        }
    }


def _run_set(rig, g: dict, hz: Horizon, cons: Constraints, early_stop: bool = True) -> dict:
    """Every run of one candidate: label -> metrics. ``early_stop``: stop a run whose error norm exceeds
    max_error inside the window (the reference gains run to the end, for their energy)."""
    runs = {}
    base = gains_overrides(g)
    if hz.plant_dt is not None:
        base = merge(base, {"simulation": {"plant_dt": hz.plant_dt}})

    def stop(t, en):
        return t >= hz.window[0] and not (en <= cons.max_error)  # also stops on NaN

    for scen in hz.scenarios:
        seeds = hz.seeds if scen == "noise" else (None,)
        for seed in seeds:
            over = base if seed is None else merge(base, {"simulation": {"seed": int(seed)}})
            variant = rig_with(rig, over)
            label = scen if seed is None else f"{scen}#{seed}"
            runs[label] = run_scenario(
                variant, scen, hz.duration, log_rate=10.0, window=hz.window, stop=stop if early_stop else None
            )["metrics"]
    return runs


def check(rig, runs: dict, cons: Constraints, energy_ref: dict | None) -> dict:
    """Relative violation of each constraint (empty: feasible)."""
    t_min, t_max = rig.tension["t_min"], rig.tension["t_max"]
    hi = t_max - cons.t_margin
    v = {}
    for label, m in runs.items():
        noisy = label.startswith("noise")
        margin = cons.noise_t_margin if noisy and cons.noise_t_margin is not None else cons.t_margin
        lo = t_min - margin
        if m["stopped_at"] is not None or m["rms_e_window"] is None or not math.isfinite(m["rms_e_window"]):
            v[f"{label}: error above max_error"] = 1.0
            continue
        if m["max_e_window"] > cons.max_error:
            v[f"{label}: error above max_error"] = (m["max_e_window"] - cons.max_error) / cons.max_error
        if m["tau_min"] < lo:
            v[f"{label}: tension below t_min - margin"] = (lo - m["tau_min"]) / max(t_min, 1.0)
        if noisy and cons.max_slack_noise is not None and m["slack_events"] > cons.max_slack_noise:
            v[f"{label}: slack samples"] = (m["slack_events"] - cons.max_slack_noise) / 1000.0 + 0.01
        if m["tau_max"] > hi:
            v[f"{label}: tension above t_max - margin"] = (m["tau_max"] - hi) / t_max
        if m["saturated_cycles"] > cons.max_saturated:
            v[f"{label}: motor saturated"] = m["saturated_cycles"] / max(1.0, m["duration"] * 1000.0) + 0.01
        if label == "nominal" and m["infeasible_cycles"] > cons.max_infeasible_nominal:
            v[f"{label}: infeasible tension distribution"] = m["infeasible_cycles"] / 1000.0 + 0.01
        if energy_ref is not None and label in energy_ref:
            lim = cons.energy_factor * energy_ref[label]
            if m["energy"] > lim:
                v[f"{label}: energy above factor"] = (m["energy"] - lim) / lim
    return v


def evaluate(
    rig, g: dict, hz: Horizon, cons: Constraints, energy_ref: dict | None = None, early_stop: bool = True
) -> Evaluation:
    t0 = time.monotonic()
    runs = _run_set(rig, g, hz, cons, early_stop)
    viol = check(rig, runs, cons, energy_ref)
    rms = [m["rms_e_window"] for m in runs.values() if m["rms_e_window"] is not None]
    objective = float(np.mean(rms)) if len(rms) == len(runs) else math.inf
    feasible = not viol and math.isfinite(objective)
    value = objective if feasible else 1.0 + sum(viol.values()) + (0.0 if math.isfinite(objective) else 1.0)
    return Evaluation(
        {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in g.items()},
        value,
        objective,
        feasible,
        viol,
        runs,
        time.monotonic() - t0,
    )


def tune(
    rig,
    *,
    start: dict | None = None,
    budget: int = 30,
    horizon: Horizon | None = None,
    constraints: Constraints | None = None,
    step: float = math.log(3.0),
    progress: Callable[[str], None] | None = None,
    confirm: Callable[[list], object] | None = None,
    fixed: dict | None = None,
) -> TuneResult:
    """Nelder-Mead on the log-gains from ``start`` (default: the rig's gains), at most ``budget`` candidate
    evaluations after the start's. ``step``: the initial simplex edge in log units (log 3: each gain x 3)."""
    hz = horizon or Horizon()
    cons = constraints or Constraints()
    say = progress or (lambda s: None)
    ref = gains_of(rig)
    g0 = {**ref, **(start or {})}  # the rotation gains and gamma_theta[1] keep their ratio to the start's
    base_eval = evaluate(rig, ref, hz, cons, None, early_stop=False)
    cand_rig = rig_with(rig, fixed) if fixed else rig  # every candidate runs on this one
    energy_ref = {k: m["energy"] for k, m in base_eval.runs.items()}
    say(
        f"tune: start gains (the rig's): objective {1e3 * base_eval.objective:.2f} mm, "
        f"{'feasible' if base_eval.feasible else 'violates ' + ', '.join(base_eval.violations)} "
        f"({base_eval.wall_s:.0f} s)"
    )
    history = [base_eval]
    start_eval = base_eval
    if start is not None:
        start_eval = evaluate(cand_rig, g0, hz, cons, energy_ref)
        history.append(start_eval)
        say(f"tune: start point: value {start_eval.value:.4g}")
    x0 = to_vector(g0, g0)
    if start is None and fixed:
        start_eval = evaluate(cand_rig, g0, hz, cons, energy_ref)
        history.append(start_eval)
        say(f"tune: start gains with the fixed settings: value {start_eval.value:.4g}")
    cache: dict[tuple, Evaluation] = {tuple(np.round(x0, 6)): start_eval}  # Nelder-Mead starts at x0
    # the input's own run is a candidate only when nothing is held fixed (its settings are the input's)
    best = start_eval
    if not fixed and not start_eval.feasible and base_eval.feasible:
        best = base_eval
    state = {"n": 0, "best": best}

    class _Budget(Exception):
        pass

    def f(x):
        key = tuple(np.round(x, 6))
        if key in cache:
            return cache[key].value
        if state["n"] >= budget:
            raise _Budget
        state["n"] += 1
        g = from_vector(x, g0)
        ev = evaluate(cand_rig, g, hz, cons, energy_ref)
        cache[key] = ev
        history.append(ev)
        b = state["best"]
        if ev.value < b.value:
            state["best"] = ev
        say(
            f"tune: [{state['n']:3d}/{budget}] kp {g['kp'][0]:.3g} kd {g['kd'][0]:.3g} alpha1 {g['alpha1']:.3g} "
            f"sigma1 {g['sigma1']:.3g} gamma_m {g['gamma_theta'][0]:.3g} eps {g['epsilon']:.3g} ks {g['ks']:.3g} -> "
            + (f"{1e3 * ev.objective:.2f} mm" if ev.feasible else f"infeasible ({', '.join(sorted(ev.violations))})")
            + f"  best {1e3 * state['best'].objective:.2f} mm ({ev.wall_s:.0f} s)"
        )
        return ev.value

    simplex = [x0] + [x0 + step * np.eye(len(x0))[i] * (-1.0 if PARAMS[i] == "sigma1" else 1.0) for i in range(len(x0))]
    try:
        minimize(
            f,
            x0,
            method="Nelder-Mead",
            options={
                "initial_simplex": np.array(simplex),
                "maxfev": budget + len(x0) + 1,
                "xatol": 1e-3,
                "fatol": 1e-6,
            },
        )
    except _Budget:
        pass
    result = TuneResult(start=base_eval, best=state["best"], history=history)
    if confirm is not None:
        ranked = sorted((e for e in history if e.feasible), key=lambda e: e.value)[:3]
        result.confirmed = confirm([rig_with(cand_rig, gains_overrides(_as_arrays(e.gains))) for e in ranked])
    return result


def _as_arrays(g: dict) -> dict:
    return {k: (np.asarray(v, float) if isinstance(v, list) else v) for k, v in g.items()}


def rig_file_text(input_path: Path, out_path: Path, name: str, g: dict, note: str, fixed: dict | None = None) -> str:
    """A rig file that extends ``input_path`` (written relative to ``out_path``'s folder) with the gains and
    the ``fixed`` settings of the search."""
    rel = Path(_relpath(input_path, out_path.parent))
    tables = merge({"rig": {"name": name}}, merge(fixed or {}, gains_overrides(g)))
    lines = [f"# {line}".rstrip() for line in note.splitlines()]
    lines += [f'extends = "{rel.as_posix()}"', ""]
    _emit_tables(tables, "", lines)
    return "\n".join(lines)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return f"{float(v):.6g}"


def _emit_tables(d: dict, prefix: str, lines: list) -> None:
    """TOML tables of a nested dict: a table's own keys under its header, then its sub-tables."""
    scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
    if scalars:
        lines.append(f"[{prefix}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in scalars.items()]
        lines.append("")
    for k, v in d.items():
        if isinstance(v, dict):
            _emit_tables(v, f"{prefix}.{k}" if prefix else k, lines)


def _relpath(target: Path, start: Path) -> str:
    return os.path.relpath(Path(target).resolve(), Path(start).resolve())
