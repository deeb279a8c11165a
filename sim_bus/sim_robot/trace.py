"""The simulated robot's fail-safe log read back: its events and samples, and the figures of a stop
(bench/failsafe.py, tests/test_failsafe_lockstep.py)."""

from __future__ import annotations

import json

import numpy as np

from .adapters import ENABLED_STATES


def read_trace(path):
    """(events, samples) of a simulated robot's fail-safe log (SimRobot.open_trace); a line cut short by a kill
    is skipped."""
    events, samples = [], []
    with open(path) as f:
        for line in f:
            try:
                d = json.loads(line)
            except ValueError:  # a line cut by a kill
                continue
            (events.append(d["ev"]) if "ev" in d else samples.append(d))
    return events, samples


def failsafe_figures(events, samples, t_ev, window=2.0, n=4):
    """stop_ms (event -> last drive leaving its enabled state, None if one never did or none was enabled at the
    event), excursion_mm and min_tension over [t_ev, t_ev + window], slack_ms (how long some cable was slack,
    at 0 N, in that window: samples at 0 N times the samples' spacing), end_min_tension (the lowest tension over
    the window's last 0.5 s), the drives' last states, and ``enabled_at_event`` (how many drives were enabled at
    the event: fewer than n means the controller had stopped or faulted before it, and the case says nothing
    about the event)."""
    enabled = ENABLED_STATES
    state = [None] * n
    left = [None] * n
    at_event = None
    for e in events:
        if "state" in e and e["axis"] >= 0:
            if at_event is None and e["t"] > t_ev + 1e-9:
                at_event = sum(s in enabled for s in state)
            i = e["axis"]
            state[i] = e["state"]
            if e["state"] in enabled:
                left[i] = None
            elif left[i] is None and e["t"] >= t_ev - 1e-9:
                left[i] = e["t"]
    if at_event is None:
        at_event = sum(s in enabled for s in state)
    win = [s for s in samples if t_ev - 1e-9 <= s["t"] <= t_ev + window + 1e-9]
    if not win:
        return {
            "stop_ms": None,
            "excursion_mm": None,
            "min_tension": None,
            "slack_ms": None,
            "end_min_tension": None,
            "drives_after": state,
            "samples": 0,
            "enabled_at_event": at_event,
        }
    q0 = np.array(win[0]["q"][:2])
    exc = max(float(np.linalg.norm(np.array(s["q"][:2]) - q0)) for s in win)
    stop = (
        None
        if any(s in enabled or s is None for s in state) or any(x is None for x in left)
        else round((max(left) - t_ev) * 1000.0, 1)
    )
    lowest = np.array([min(s["tension"]) for s in win])
    ts = np.array([s["t"] for s in win])
    spacing = float(np.median(np.diff(ts))) if len(ts) > 1 else 0.0
    return {
        "stop_ms": stop,
        "excursion_mm": round(exc * 1000.0, 3),
        "min_tension": round(float(lowest.min()), 3),
        "slack_ms": round(float(np.count_nonzero(lowest <= 0.0)) * spacing * 1000.0, 1),
        "end_min_tension": round(float(lowest[ts >= ts[-1] - 0.5].min()), 3),
        "drives_after": state,
        "samples": len(win),
        "t_end": win[-1]["t"],
        "enabled_at_event": at_event,
    }
