"""cdpr-rt command line.

This module is the parser: every subcommand and its options, built from argparse and the options' own
validators. A subcommand's handler lives in the module of its command group and returns an exit code:

- ``simulate``                     cdpr_rt.cli.simulate  (offline closed-loop simulation)
- ``run``, ``sim-rig``, ``sim-robot``  cdpr_rt.cli.run   (the controller on a real or a simulated rig)
- ``check``                        cdpr_rt.cli.check     (a rig file, starting nothing)
- ``monitor``, ``record``, ``foxglove``, ``plot``  cdpr_rt.cli.telemetry (telemetry over Zenoh, MCAP recordings)
- ``service``                      cdpr_rt.cli.service   (the systemd daemon)

The command line is the one layer that may import ``sim_bus``: it chooses a simulated or a real rig and hands the
runtime what it needs. A command group's module, with the controller's dependencies (numpy, scipy, OSQP,
Zenoh), is imported by name once its command is chosen (:func:`main`), so ``cdpr-rt --help`` and an argument
error answer without loading them.
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
from pathlib import Path

from cdpr_rt.errors import ConfigError
from cdpr_rt.telemetry.schema import validate_rig_name
from cdpr_rt.telemetry.zenoh_session import check_endpoints
from sim_bus.sim_robot import add_arguments as add_sim_robot_arguments

# `cdpr-rt service` defaults: the installed rig file and the runtime factory (docs/service.md)
DEFAULT_RIG = "/etc/cdpr-rt/rig.toml"
DEFAULT_RUNTIME = "cdpr_rt.runtime.service:make_runtime"


# ---- option validators -----------------------------------------------------------------------------------
def _port(v: str) -> int:
    try:
        p = int(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {v!r}") from None
    if not 1 <= p <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 1..65535, got {p}")
    return p


def _endpoint(value: str) -> str:
    try:
        return check_endpoints("--connect", [value])[0]
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _positive_int(value: str) -> int:
    try:
        v = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _positive_float(value: str) -> float:
    try:
        v = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {value!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {value!r}")
    return v


def _rate_hz(value: str) -> float:
    try:
        v = float(value)
    except ValueError:
        v = math.nan
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"expected a rate in Hz >= 0, got {value!r}")
    return v


def _rig_name(value: str) -> str:
    try:
        return validate_rig_name(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


# ---- the subcommands -------------------------------------------------------------------------------------
def _add_simulate(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="offline closed-loop simulation of the paper's scenarios",
        description="Run the paper's Simulations 1-4 (or a subset) on a rig file and write "
        "metrics.json, series.npz and PNG figures to --out.",
    )
    p.add_argument("--rig", required=True, help="rig file, e.g. config/paper_planar4.toml")
    p.add_argument(
        "--scenario",
        default="nominal",
        help="nominal, pid, nonadaptive, noise, all, or a comma-separated list (default nominal)",
    )
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--duration", type=float, default=None, help="seconds (default: the rig's [simulation])")
    p.add_argument("--jobs", type=int, default=None, help="parallel processes (default: min(scenarios, cores))")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.set_defaults(handler=("simulate", "cmd_simulate"))


def _add_run(sub) -> None:
    p = sub.add_parser(
        "run",
        help="run the 1 kHz controller on a rig (starts the simulated rig for sim_bus rigs)",
        description="Arm the drives, ramp to pretension, track the rig's trajectory, stop; "
        "prints a live status line and a summary.",
    )
    p.add_argument("--rig", default="config/sim_planar4.toml", help="rig file (default config/sim_planar4.toml)")
    p.add_argument("--duration", type=float, default=None, help="seconds of trajectory (default: the rig's, 30)")
    p.add_argument("--json", action="store_true", help="end with one JSON line of results")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument(
        "--lockstep",
        action="store_true",
        help="the simulated robot advances one period per controller cycle (deterministic)",
    )
    mode.add_argument(
        "--realtime",
        action="store_true",
        help="the simulated rig in real time even on a machine measured too slow for it (by "
        "default such a machine runs it in lockstep, with a warning)",
    )
    p.add_argument("--ideal", action="store_true", help="simulated sensors without noise, latency or offsets")
    sim = p.add_mutually_exclusive_group()
    sim.add_argument(
        "--sim",
        dest="sim",
        action="store_true",
        default=None,
        help="start the virtual bus and simulated robot (default when every bus is sim_bus)",
    )
    sim.add_argument("--no-sim", dest="sim", action="store_false", help="never start the simulated rig")
    p.add_argument("--out", default=None, help="directory for result.json, series.npz and figures")
    p.add_argument(
        "--telemetry-port",
        type=_port,
        default=None,
        help="publish telemetry on tcp/127.0.0.1:PORT (default: the rig's [telemetry])",
    )
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.add_argument(
        "--connect-sim",
        default=None,
        metavar="SOCKET",
        help="use the simulated rig already serving at SOCKET (cdpr-rt sim-rig) instead of starting one: "
        "it outlives this process",
    )
    p.add_argument(
        "--vision-port",
        type=_port,
        default=None,
        help="the controller's UDP vision port (default: [vision] port, 0 = any free one); with "
        "--connect-sim --lockstep the one given to cdpr-rt sim-rig",
    )
    p.add_argument(
        "--inject-freeze",
        action="store_true",
        help="TEST AID (bench/failsafe.py): SIGUSR2 then blocks the loop inside its cycle for good, as "
        "a hung controller; never on a rig",
    )
    p.set_defaults(handler=("run", "cmd_run"))


def _add_check(sub) -> None:
    c = sub.add_parser(
        "check",
        help="check a rig file: every key with its value and source, bus budget, trajectory",
        description="Check a rig file against the schema of every rig key (after extends) and "
        "print each key, its value and where it came from (a file of the extends chain "
        "or the default), the CAN bus budget and the trajectory check. Starts nothing. "
        "Exit code 0: good; 2: refused (the first error names file, table and key).",
    )
    c.add_argument("--rig", required=True, help="rig file (TOML)")
    c.add_argument("--json", action="store_true", help="one JSON object instead of the listing")
    c.set_defaults(handler=("check", "cmd_check"))


def _add_sim_rig(sub) -> None:
    r = sub.add_parser(
        "sim-rig",
        help="the simulated rig (virtual CAN hub + simulated robot) alone, in the "
        "foreground, for a controller started apart (run --connect-sim)",
    )
    r.add_argument("--rig", default="config/sim_planar4.toml", help="rig file (default config/sim_planar4.toml)")
    r.add_argument("--socket", required=True, help="hub socket path (the robot's control channel: SOCKET.simctl)")
    r.add_argument("--lockstep", action="store_true", help="lockstep (default real time)")
    r.add_argument(
        "--vision-port",
        type=_port,
        default=None,
        help="lockstep: the controller's UDP vision port (run --vision-port); real time: given by the "
        "controller when it starts the robot",
    )
    r.add_argument("--ideal", action="store_true", help="simulated sensors without noise, latency or offsets")
    r.add_argument(
        "--trace",
        default=None,
        metavar="FILE",
        help="the simulated robot's fail-safe log (drive states, brakes, pose, true tensions)",
    )
    r.set_defaults(handler=("run", "cmd_sim_rig"))


def _add_sim_robot(sub) -> None:
    s = sub.add_parser("sim-robot", help="the simulated robot on the virtual CAN bus (normally started by run)")
    add_sim_robot_arguments(s)
    s.set_defaults(handler=("run", "cmd_sim_robot"))


def _add_tune(sub) -> None:
    p = sub.add_parser(
        "tune",
        help="search the gains on the offline simulation; write a rig file that extends the input and a report",
    )
    p.add_argument("--rig", required=True, help="rig file to tune, e.g. config/paper_planar4.toml")
    p.add_argument(
        "--scenario",
        default="nominal,noise",
        help="scenarios each candidate runs (comma-separated; noise runs once per --seeds)",
    )
    p.add_argument("--budget", type=int, default=30, help="candidate evaluations (default 30)")
    p.add_argument("--out", required=True, help="folder for report.md, history.json and figures")
    p.add_argument("--write", help="tuned rig file to write (default OUT/tuned.toml)")
    p.add_argument("--name", help="[rig] name of the tuned file (default <input name>_tuned)")
    p.add_argument("--duration", type=float, default=10.0, help="s per search run (default 10)")
    p.add_argument("--window", default="5,10", help="error window of the search runs, s (default 5,10)")
    p.add_argument("--seeds", default="1,2", help="noise seeds of the search (default 1,2)")
    p.add_argument(
        "--plant-dt", type=float, default=1e-3, help="plant step of the search runs, s (default 1e-3; 0: the rig's)"
    )
    p.add_argument("--t-margin", type=float, default=2.0, help="N below t_min (and below t_max) allowed")
    p.add_argument(
        "--noise-t-margin",
        type=float,
        default=None,
        help="N below t_min allowed in the noise runs (default: --t-margin)",
    )
    p.add_argument(
        "--max-slack-noise",
        type=int,
        default=None,
        help="slack cable samples (per cable and controller step) allowed per noise run (default: any)",
    )
    p.add_argument("--energy-factor", type=float, default=1.5, help="energy limit against the input gains")
    p.add_argument("--max-error", type=float, default=0.15, help="m: a run beyond it fails")
    p.add_argument("--step", type=float, default=3.0, help="initial simplex: each gain times this factor")
    p.add_argument(
        "--start", help="JSON (or a file of it) of start gains: kp, kd, gamma_theta lists; alpha1, sigma1, epsilon, ks"
    )
    p.add_argument(
        "--fixed",
        help="JSON (or a file of it) of rig-file tables every candidate runs with and the tuned file keeps, "
        'e.g. \'{"tension": {"solver": "qp", "t_max": 100}}\'',
    )
    p.add_argument(
        "--final-duration",
        type=float,
        default=None,
        help="s of the before/after runs of the report (default the rig's; 0 skips them)",
    )
    p.add_argument(
        "--confirm-rig",
        help="a simulated rig (sim_bus) to confirm the best three candidates on, in lockstep (cdpr-rt run "
        "--lockstep on a rig extending it with each candidate's gains); the tuned file takes the best confirmed",
    )
    p.add_argument(
        "--confirm-duration",
        type=_positive_float,
        default=12.0,
        help="s of trajectory of each confirm run (default 12; the error window is 10-30 s of it, else all)",
    )
    p.add_argument("--no-figures", action="store_true")
    p.set_defaults(handler=("tune", "tune_main"))


def _add_telemetry(sub) -> None:
    p = sub.add_parser("monitor", help="live view of a rig's telemetry (or JSON lines)")
    p.add_argument(
        "--connect",
        required=True,
        type=_endpoint,
        metavar="ENDPOINT",
        help="Zenoh endpoint of the controller, e.g. tcp/127.0.0.1:7447",
    )
    p.add_argument("--rig", type=_rig_name, help="rig name (default: the only rig answering)")
    p.add_argument("--json", action="store_true", help="print state samples as JSON lines instead of a view")
    p.add_argument("--count", type=_positive_int, help="with --json: exit after N samples")
    p.add_argument("--timeout", type=_positive_float, help="give up (exit 1) after S seconds")
    p.add_argument("--refresh", type=_positive_float, default=0.2, help="view refresh period, s (default 0.2)")
    p.set_defaults(handler=("telemetry", "monitor_main"))

    p = sub.add_parser("record", help="record a rig's telemetry to an MCAP file")
    p.add_argument("--connect", required=True, type=_endpoint, metavar="ENDPOINT")
    p.add_argument("--rig", type=_rig_name)
    p.add_argument("--out", required=True, type=Path, metavar="FILE.mcap")
    p.add_argument("--duration", type=_positive_float, help="stop after S seconds (default: until SIGINT)")
    p.add_argument(
        "--until-end",
        action="store_true",
        help="stop when the controller publishes telemetry_end and every sample has arrived",
    )
    p.add_argument(
        "--wait", type=_positive_float, default=10.0, help="how long to wait for the rig to answer, s (default 10)"
    )
    p.add_argument("--rig-file", type=Path, metavar="PATH", help="rig file for the 3D scene (default: the status's)")
    p.add_argument("--scene-hz", type=_rate_hz, default=20.0, help="3D scene rate by sample time, Hz (0: no scene)")
    p.set_defaults(handler=("telemetry", "record_main"))

    p = sub.add_parser("foxglove", help="serve a rig's telemetry to Foxglove (WebSocket, live)")
    p.add_argument("--connect", required=True, type=_endpoint, metavar="ENDPOINT")
    p.add_argument("--rig", type=_rig_name)
    p.add_argument("--port", type=_port, default=8765, help="WebSocket port (default 8765)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1, loopback only)")
    p.add_argument(
        "--wait", type=_positive_float, default=10.0, help="how long to wait for the rig to answer, s (default 10)"
    )
    p.add_argument("--rig-file", type=Path, metavar="PATH", help="rig file for the 3D scene (default: the status's)")
    p.add_argument("--scene-hz", type=_rate_hz, default=20.0, help="3D scene rate by sample time, Hz (0: no scene)")
    p.add_argument(
        "--queue", type=_positive_int, default=2048, help="messages queued per viewer, oldest dropped (default 2048)"
    )
    p.set_defaults(handler=("telemetry", "foxglove_main"))

    p = sub.add_parser("plot", help="figures from an MCAP recording")
    p.add_argument("file", type=Path, metavar="FILE.mcap")
    p.add_argument("--out", required=True, type=Path, metavar="DIR")
    p.set_defaults(handler=("telemetry", "plot_main"))


def _add_service(sub) -> None:
    p = sub.add_parser("service", help="run the controller as a systemd service (sd_notify, watchdog)")
    p.add_argument("--rig", default=DEFAULT_RIG, metavar="PATH", help=f"rig file (default {DEFAULT_RIG})")
    p.add_argument(
        "--runtime",
        default=DEFAULT_RUNTIME,
        metavar="MODULE:FACTORY",
        help=f"runtime factory, called with the rig dict (default {DEFAULT_RUNTIME})",
    )
    p.add_argument(
        "--stop-timeout",
        type=float,
        default=10.0,
        help="seconds to wait for the graceful stop (keep below TimeoutStopSec)",
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="simulated rig only: the loop runs in lockstep with a simulated robot started in lockstep "
        "on the rig's sim_bus hub (tests; docs/service.md)",
    )
    p.add_argument(
        "--print-unit-dropin",
        action="store_true",
        help="print the systemd drop-in that binds the unit to the rig's socketcan devices, and exit (docs/service.md)",
    )
    p.add_argument("-v", "--verbose", action="store_true")
    p.set_defaults(handler=("service", "cmd_service"))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cdpr-rt", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for add in (
        _add_simulate,
        _add_tune,
        _add_run,
        _add_check,
        _add_sim_rig,
        _add_sim_robot,
        _add_telemetry,
        _add_service,
    ):
        add(sub)
    return parser


def handler_of(args):
    """The handler of the parsed command: ``(group, name)`` is the function ``name`` of ``cdpr_rt.cli.<group>``,
    imported now (the one import by name of the command line, see the module's docstring)."""
    group, name = args.handler
    return getattr(importlib.import_module(f"{__name__}.{group}"), name)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "handler", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(handler_of(args)(args) or 0)
    except KeyboardInterrupt:
        print("cdpr-rt: interrupted", file=sys.stderr)
        return 130
