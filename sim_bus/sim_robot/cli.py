"""The simulated robot's command line (``cdpr-rt sim-robot``, ``python -m sim_bus.sim_robot``)."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading

import can

from cdpr_rt.config import ConfigError, load_rig
from cdpr_rt.system.lifeline import die_with_parent
from cdpr_rt.system.rtsched import set_timer_slack

from .bus import BUS_INTERFACES
from .launch import run_hosted, run_sim_robot


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--rig", default="config/sim_planar4.toml", help="rig file (TOML)")
    parser.add_argument(
        "--socket",
        default=None,
        help="sim_bus hub socket path (required with --bus-config sim_bus); the control channel is SOCKET.simctl",
    )
    parser.add_argument(
        "--bus-config",
        choices=BUS_INTERFACES,
        default="sim_bus",
        help="sim_bus: every bus on the hub at --socket (default); rig: the rig's own [can.buses] "
        "python-can config (e.g. socketcan vcan0..2); --socket then only names the control "
        "channel (optional)",
    )
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument("--vision-port", type=int, default=None, help="UDP port of the controller's vision receiver")
    parser.add_argument(
        "--zenoh-connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="publish vision over Zenoh, connecting to ENDPOINT (e.g. tcp/127.0.0.1:7447)",
    )
    parser.add_argument("--ideal", action="store_true", default=None, help="no noise, no latency, no offsets")
    parser.add_argument("--duration", type=float, default=None, help="stop after this much sim time (s)")
    parser.add_argument("--status-file", default=None, help="JSON status, written every second and on exit")
    parser.add_argument(
        "--barrier-timeout",
        type=float,
        default=0.05,
        help="lockstep: max wait for our drive frames' echoes before the load cells (s)",
    )
    parser.add_argument(
        "--host-hub",
        action="store_true",
        help="real time: be the sim_bus hub at --socket too, with the robot inside the hub's loop "
        "(no sockets between them; the rig's buses are the hub's channels). Without "
        "--vision-port the robot starts on the hub command robot_start",
    )
    parser.add_argument(
        "--trace",
        default=None,
        metavar="FILE",
        help="fail-safe log (JSON lines): drive state changes, brake engagements, and the pose and "
        "true tensions every [sim_robot] trace_dt of sim time (docs/sim_robot.md)",
    )
    parser.add_argument("--log-level", default="INFO")
    parser.add_argument("--error-file", default=None, help=argparse.SUPPRESS)  # cdpr-rt run: start-up error here
    return parser


def _refuse(args, exc) -> int:
    """An error as one line (config, socket in use, bus), exit code 2: during start-up (no status file written
    yet) to --error-file when the parent gave one (the parent prints it), else to stderr."""
    msg = str(exc).split("\n")[0] or type(exc).__name__
    path = getattr(args, "error_file", None)
    status = getattr(args, "status_file", None)
    if path and not (status and os.path.exists(status)):
        try:
            with open(path, "w") as f:
                f.write(msg + "\n")
            return 2
        except OSError:
            pass
    print(f"cdpr-rt sim-robot: {msg}", file=sys.stderr, flush=True)
    return 2


def run_from_args(args) -> int:
    die_with_parent()  # started with lifeline.child_env() (cdpr-rt run): end with the process that started us
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        stream=sys.stderr,
        format="%(asctime)s sim_robot %(levelname)s: %(message)s",
    )
    stop = threading.Event()

    def _term(signum, frame):
        stop.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _term)
        signal.signal(signal.SIGINT, _term)
    bus_config = getattr(args, "bus_config", "sim_bus")
    if args.mode == "realtime":
        set_timer_slack(1)  # the 1 kHz rounds start on time, not up to 50 us late
    if bus_config == "sim_bus" and not args.socket:
        return _refuse(args, "--socket is required with --bus-config sim_bus")
    try:
        rig = load_rig(args.rig)  # a bad rig: one line naming the key, before any socket is opened
    except ConfigError as exc:
        return _refuse(args, exc)
    if getattr(args, "host_hub", False):
        if args.mode != "realtime" or bus_config != "sim_bus":
            return _refuse(args, "--host-hub needs --mode realtime and the sim_bus buses")
        box = {}

        def _term_hub(signum, frame):
            stop.set()
            if "hub" in box:
                box["hub"].stop()

        def _serving(hub):
            box["hub"] = hub
            if stop.is_set():
                hub.stop()

        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, _term_hub)
            signal.signal(signal.SIGINT, _term_hub)
        try:
            run_hosted(
                rig,
                socket_path=args.socket,
                vision_port=args.vision_port,
                zenoh_connect=args.zenoh_connect,
                ideal=args.ideal,
                duration=args.duration,
                status_file=args.status_file,
                on_serving=_serving,
                trace=getattr(args, "trace", None),
            )
        except (OSError, ValueError, RuntimeError, can.CanError) as exc:
            return _refuse(args, exc)
        return 0
    try:
        run_sim_robot(
            rig,
            socket_path=args.socket,
            mode=args.mode,
            vision_port=args.vision_port,
            zenoh_connect=args.zenoh_connect,
            ideal=args.ideal,
            duration=args.duration,
            status_file=args.status_file,
            stop_event=stop,
            barrier_timeout=args.barrier_timeout,
            bus_interface=bus_config,
            trace=getattr(args, "trace", None),
        )
    except (OSError, ValueError, can.CanError) as exc:
        return _refuse(args, exc)
    return 0


def main(argv=None) -> int:
    parser = add_arguments(
        argparse.ArgumentParser(
            prog="python -m sim_bus.sim_robot", description="simulated CDPR on the sim_bus virtual CAN bus"
        )
    )
    return run_from_args(parser.parse_args(argv))
