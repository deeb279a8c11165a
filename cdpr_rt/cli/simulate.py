"""`cdpr-rt simulate`: the offline closed-loop simulation (paper Section 4)."""

from __future__ import annotations

import sys

from cdpr_rt.config import ConfigError
from cdpr_rt.sim.offline import SCENARIOS, simulate


def cmd_simulate(args) -> int:
    names = list(SCENARIOS) if args.scenario == "all" else [s.strip() for s in args.scenario.split(",") if s.strip()]
    bad = [s for s in names if s not in SCENARIOS]
    if bad or not names:
        print(
            f"cdpr-rt simulate: unknown scenario {', '.join(bad) or '(none)'}; choose from "
            f"{', '.join(SCENARIOS)} or all",
            file=sys.stderr,
        )
        return 2
    if args.duration is not None and not (0 < args.duration <= 3600):
        print("cdpr-rt simulate: --duration must be in (0, 3600] seconds", file=sys.stderr)
        return 2
    try:
        simulate(args.rig, names, args.out, duration=args.duration, jobs=args.jobs, figures=not args.no_figures)
    except ConfigError as exc:
        print(f"cdpr-rt simulate: {exc}", file=sys.stderr)
        return 2
    return 0
