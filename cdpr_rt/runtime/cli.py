"""`cdpr-rt run` (the rig program, with the simulated rig when its buses are sim_bus), `cdpr-rt check` (the
resolved rig, its bus budget and trajectory check, starting nothing) and `cdpr-rt sim-robot`."""
from __future__ import annotations

import argparse


def register(sub):
    p = sub.add_parser("run", help="run the 1 kHz controller on a rig (starts the simulated rig for sim_bus rigs)",
                       description="Arm the drives, ramp to pretension, track the rig's trajectory, stop; "
                                   "prints a live status line and a summary.")
    p.add_argument("--rig", default="config/sim_planar4.toml", help="rig file (default config/sim_planar4.toml)")
    p.add_argument("--duration", type=float, default=None, help="seconds of trajectory (default: the rig's, 30)")
    p.add_argument("--json", action="store_true", help="end with one JSON line of results")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", action="store_true",
                      help="the simulated robot advances one period per controller cycle (deterministic)")
    mode.add_argument("--realtime", action="store_true",
                      help="the simulated rig in real time even on a machine measured too slow for it (by "
                           "default such a machine runs it in lockstep, with a warning)")
    p.add_argument("--ideal", action="store_true", help="simulated sensors without noise, latency or offsets")
    sim = p.add_mutually_exclusive_group()
    sim.add_argument("--sim", dest="sim", action="store_true", default=None,
                     help="start the virtual bus and simulated robot (default when every bus is sim_bus)")
    sim.add_argument("--no-sim", dest="sim", action="store_false", help="never start the simulated rig")
    p.add_argument("--out", default=None, help="directory for result.json, series.npz and figures")
    p.add_argument("--telemetry-port", type=_port, default=None,
                   help="publish telemetry on tcp/127.0.0.1:PORT (default: the rig's [telemetry])")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.add_argument("--connect-sim", default=None, metavar="SOCKET",
                   help="use the simulated rig already serving at SOCKET (cdpr-rt sim-rig) instead of starting one: "
                        "it outlives this process")
    p.add_argument("--vision-port", type=_port, default=None,
                   help="the controller's UDP vision port (default: [vision] port, 0 = any free one); with "
                        "--connect-sim --lockstep the one given to cdpr-rt sim-rig")
    p.add_argument("--inject-freeze", action="store_true",
                   help="TEST AID (bench/failsafe.py): SIGUSR2 then blocks the loop inside its cycle for good, as "
                        "a hung controller; never on a rig")
    p.set_defaults(func=_run)

    c = sub.add_parser("check", help="check a rig file: every key with its value and source, bus budget, trajectory",
                       description="Check a rig file against the schema of every rig key (after extends) and "
                                   "print each key, its value and where it came from (a file of the extends chain "
                                   "or the default), the CAN bus budget and the trajectory check. Starts nothing. "
                                   "Exit code 0: good; 2: refused (the first error names file, table and key).")
    c.add_argument("--rig", required=True, help="rig file (TOML)")
    c.add_argument("--json", action="store_true", help="one JSON object instead of the listing")
    c.set_defaults(func=_check)
    r = sub.add_parser("sim-rig", help="the simulated rig (virtual CAN hub + simulated robot) alone, in the "
                                       "foreground, for a controller started apart (run --connect-sim)")
    r.add_argument("--rig", default="config/sim_planar4.toml", help="rig file (default config/sim_planar4.toml)")
    r.add_argument("--socket", required=True, help="hub socket path (the robot's control channel: SOCKET.simctl)")
    r.add_argument("--lockstep", action="store_true", help="lockstep (default real time)")
    r.add_argument("--vision-port", type=_port, default=None,
                   help="lockstep: the controller's UDP vision port (run --vision-port); real time: given by the "
                        "controller when it starts the robot")
    r.add_argument("--ideal", action="store_true", help="simulated sensors without noise, latency or offsets")
    r.add_argument("--trace", default=None, metavar="FILE",
                   help="the simulated robot's fail-safe log (drive states, brakes, pose, true tensions)")
    r.set_defaults(func=_sim_rig)

    s = sub.add_parser("sim-robot", help="the simulated robot on the virtual CAN bus (normally started by run)")
    try:
        from sim_bus.sim_robot import add_arguments
    except ImportError:  # not built yet
        return
    add_arguments(s)
    s.set_defaults(func=_sim_robot)


def _port(v: str) -> int:
    try:
        p = int(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {v!r}") from None
    if not 1 <= p <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 1..65535, got {p}")
    return p


def _run(args) -> int:
    from cdpr_rt.runtime.runner import run_main
    return run_main(args)


def _check(args) -> int:
    from cdpr_rt.runtime.check import check_main
    return check_main(args)
def _sim_rig(args) -> int:
    from cdpr_rt.runtime.runner import sim_rig_main
    return sim_rig_main(args)


def _sim_robot(args) -> int:
    from sim_bus.sim_robot import run_from_args
    return run_from_args(args)
