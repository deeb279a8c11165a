"""`cdpr-rt run` (the controller on a rig), `cdpr-rt sim-rig` (the simulated rig alone) and `cdpr-rt sim-robot`
(the simulated robot alone).

Here the command line chooses the rig's hardware: a rig whose buses are all sim_bus gets the simulated rig
(sim_bus.rig.SimRig, started and stopped by the runner) unless --no-sim; --connect-sim attaches to one started
apart; otherwise the runner drives the real buses.
"""

from __future__ import annotations

import functools
import sys

from cdpr_rt.config import ConfigError, load_rig
from cdpr_rt.runtime.runner import run_main
from sim_bus.rig import AttachedSimRig, SimRig, sim_rig_main, uses_sim_bus
from sim_bus.sim_robot import run_from_args


def cmd_run(args) -> int:
    try:
        rig = load_rig(args.rig)
    except ConfigError as exc:
        print(f"cdpr-rt run: {exc}", file=sys.stderr)
        return 2
    connect = getattr(args, "connect_sim", None)
    simulated = (uses_sim_bus(rig) if args.sim is None else args.sim) and not connect
    standin = functools.partial(SimRig, args.rig, rig, ideal=args.ideal) if simulated else None
    attached = AttachedSimRig(connect) if connect else None
    return run_main(args, rig, standin=standin, attached=attached)


def cmd_sim_rig(args) -> int:
    return sim_rig_main(args)


def cmd_sim_robot(args) -> int:
    return run_from_args(args)
