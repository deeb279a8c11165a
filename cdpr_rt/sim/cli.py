"""`cdpr-rt simulate`: the offline closed-loop simulation (paper Section 4)."""
from __future__ import annotations

import sys


def register(sub):
    p = sub.add_parser("simulate", help="offline closed-loop simulation of the paper's scenarios",
                       description="Run the paper's Simulations 1-4 (or a subset) on a rig file and write "
                                   "metrics.json, series.npz and PNG figures to --out.")
    p.add_argument("--rig", required=True, help="rig file, e.g. config/paper_planar4.toml")
    p.add_argument("--scenario", default="nominal",
                   help="nominal, pid, nonadaptive, noise, all, or a comma-separated list (default nominal)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--duration", type=float, default=None, help="seconds (default: the rig's [simulation])")
    p.add_argument("--jobs", type=int, default=None, help="parallel processes (default: min(scenarios, cores))")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.set_defaults(func=_main)


def _main(args) -> int:
    from cdpr_rt.config import ConfigError
    from cdpr_rt.sim.offline import SCENARIOS, simulate

    names = list(SCENARIOS) if args.scenario == "all" else [s.strip() for s in args.scenario.split(",") if s.strip()]
    bad = [s for s in names if s not in SCENARIOS]
    if bad or not names:
        print(f"cdpr-rt simulate: unknown scenario {', '.join(bad) or '(none)'}; choose from "
              f"{', '.join(SCENARIOS)} or all", file=sys.stderr)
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
