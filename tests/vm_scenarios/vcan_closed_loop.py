"""The closed loop in lockstep: `cdpr_rt.runtime.loop.Runtime` against the simulated robot (sim_bus/sim_robot/).

    python tests/vm_scenarios/vcan_closed_loop.py --out R.json [--transport vcan|sim_bus] [--duration 1.5]
                                                  [--rig config/vcan_planar4.toml] [--workdir DIR]
    python tests/vm_scenarios/vcan_closed_loop.py --case RIG DURATION OUT [--case RIG DURATION OUT ...]

--transport vcan (default; inside the VM of scripts/vm_run.sh, which has vcan0..vcanN up): the controller and
the simulated robot both open the rig's own socketcan buses (the robot with `bus_interface="rig"`), so every
frame goes through the kernel's CAN stack. --transport sim_bus (on the host, no CAN needed): the same rig with
every bus overridden to the sim_bus hub, started here in instant mode; the robot on the hub as usual.
Either way the robot runs in a thread of this process (one import of numpy, not two: the VM's imports take
20-30 s), lockstep, with the rig's [sim_robot].ideal sensors, and its control channel on a path under
--workdir (no hub is needed for it on vcan). Each `--case` is one such run, one after the other in this process
(one boot and one import for several rigs); the single-run options are one case.

A tap (a bus of its own on every rig bus, as a bus analyser) counts the frames of the run by kind (CAN FD, bit
rate switching, lengths) and adds up the time each takes on the wire at the table's `bitrate` / `data_bitrate`
(sim_bus.timing, exact stuffing): on vcan, which has no bit timing, that is the load the traffic would put on a
real bus, over the simulated time of the run's cycles.

The JSON result of a case (written also on failure, with "exception") holds the Runtime's result, its series,
the robot's final status, the taps' counts and the scenario's wall times; tests/test_vcan_vm.py asserts on it.
Exit code 0 only if no case raised. Everything started here (hub process, robot thread, taps, sockets) is
stopped in finally blocks.
"""

from __future__ import annotations

import time

T_START = time.monotonic()

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import traceback  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def _jsonable(o):
    import numpy as np

    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, float) and o != o:
        return None
    return o


def _cpu_flags() -> list[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                have = set(line.split(":", 1)[1].split())
                return sorted(f for f in ("sse4_2", "avx", "avx2", "fma", "avx512f") if f in have)
    except OSError:
        pass
    return []


def _log(logs: list, m: str) -> None:
    """The Runtime's log line, kept for the result and shown on stderr (the VM streams it: progress)."""
    line = f"{time.monotonic() - T_START:7.2f} {m}"
    logs.append(line)
    print(line, file=sys.stderr, flush=True)


class RobotThread:
    """The simulated robot in a thread; close() stops and joins it and closes its buses and sockets."""

    def __init__(self, robot):
        self.robot = robot
        self.stop = threading.Event()
        self.status = None
        self.error = None
        self.thread = threading.Thread(target=self._run, name="sim_robot", daemon=True)

    def _run(self):
        try:
            self.status = self.robot.run(stop_event=self.stop)
        except BaseException as exc:  # noqa: BLE001 - reported in the result
            self.error = f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"

    def start(self):
        self.thread.start()
        return self

    def close(self):
        self.stop.set()
        if self.thread.is_alive():
            self.thread.join(30.0)
        self.robot.close()
        return not self.thread.is_alive()


class BusTap:
    """A listening node on every bus of the rig (its own python-can bus, FD if the table says ``fd = true``):
    per bus the frames seen, of which CAN FD and with bit rate switching, their data lengths, and the wire time
    they take at the table's bitrates (sim_bus.timing.frame_duration, exact stuffing)."""

    def __init__(self, rig, transport: str, socket_path: str | None):
        import can

        from sim_bus import timing

        self._timing = timing
        self.lock = threading.Lock()
        self.stats: dict[str, dict] = {}
        self.buses = []
        self.notifiers = []
        try:
            for name, cfg in rig.raw["can"]["buses"].items():
                fd = cfg.get("fd") is True
                if transport == "sim_bus":
                    kw = {"interface": "sim_bus", "channel": cfg["channel"], "socket_path": socket_path}
                else:
                    kw = {"interface": "socketcan", "channel": cfg["channel"], "fd": fd}
                bus = can.Bus(**kw)
                self.buses.append(bus)
                st = {"frames": 0, "fd": 0, "brs": 0, "error_frames": 0, "lengths": {}, "ids": set(), "busy_s": 0.0}
                st.update(fd_bus=fd, bitrate=int(cfg["bitrate"]), data_bitrate=cfg.get("data_bitrate") if fd else None)
                self.stats[name] = st
                self.notifiers.append(can.Notifier(bus, [self._listener(st)], timeout=0.05))
        except BaseException:
            self.close()
            raise

    def _listener(self, st):
        import can

        timing = self._timing

        lock = self.lock

        class On(can.Listener):
            def on_message_received(self, msg):
                with lock:
                    count(msg)

        def count(msg):
            if msg.is_error_frame:
                st["error_frames"] += 1
                return
            data = bytes(msg.data)
            dur, _bits = timing.frame_duration(
                msg.arbitration_id,
                msg.is_extended_id,
                len(data) if not msg.is_remote_frame else msg.dlc,
                data,
                is_remote=msg.is_remote_frame,
                is_fd=msg.is_fd,
                bitrate_switch=msg.bitrate_switch,
                bitrate=st["bitrate"],
                data_bitrate=st["data_bitrate"],
            )
            st["frames"] += 1
            st["fd"] += msg.is_fd
            st["brs"] += msg.bitrate_switch
            st["lengths"][len(data)] = st["lengths"].get(len(data), 0) + 1
            st["ids"].add(msg.arbitration_id)
            st["busy_s"] += dur

        return On()

    def close(self) -> None:
        for n in self.notifiers:
            n.stop(2.0)
        self.notifiers = []
        for bus in self.buses:
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001 - closing is best effort
                pass
        self.buses = []

    def result(self, sim_time: float) -> dict:
        with self.lock:
            out = {}
            for name, st in self.stats.items():
                d = {k: v for k, v in st.items() if k not in ("ids", "lengths")}
                d["ids"] = sorted(st["ids"])
                d["lengths"] = {str(k): v for k, v in sorted(st["lengths"].items())}
                d["load"] = st["busy_s"] / sim_time if sim_time > 0 else None
                out[name] = d
            return out


def run(args, res: dict) -> None:
    """One case: ``args`` has rig, duration, transport, workdir."""
    t_imp = time.monotonic()
    import numpy as np

    from cdpr_rt.config import load_rig
    from cdpr_rt.runtime.loop import Runtime
    from sim_bus.sim_robot import SimRobot, SimRobotControl

    res["import_s"] = round(time.monotonic() - t_imp, 2)
    print(
        f"{time.monotonic() - T_START:7.2f} imports done ({res['import_s']} s); {args.rig}", file=sys.stderr, flush=True
    )
    res["numpy"] = np.__version__

    rig = load_rig(args.rig)
    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="vcan-cl-"))
    workdir.mkdir(parents=True, exist_ok=True)
    logs: list[str] = []
    res["runtime_log"] = logs
    hub = robot_thread = rt = tap = None
    sock = None
    try:
        if args.transport == "sim_bus":
            from sim_bus.hub import start_hub_process

            sock = str(workdir / "hub.sock")
            from sim_bus.sim_robot import rig_bus_specs

            hub = start_hub_process(sock, rig_bus_specs(rig), mode="instant")
            res["hub_pid"] = hub.pid
            overrides = {"*": {"interface": "sim_bus", "socket_path": sock}}
            robot_kw = {"socket_path": sock, "bus_interface": "sim_bus"}
        else:
            overrides = {}
            # no hub: the path only names the robot's control channel (<path>.simctl)
            robot_kw = {"socket_path": str(workdir / "robot"), "bus_interface": "rig"}

        rt = Runtime(
            rig,
            lockstep=True,
            bus_overrides=overrides,
            vision_port=None,
            log=lambda m: _log(logs, m),
        )
        rt.configure()
        res["vision_port"] = rt.vision_port
        # the barrier waits for the echoes of the robot's own frames, by the wall clock: 2 s (not 50 ms) so that a
        # loaded host or the TCG guest does not time it out and leave the round's order to chance
        robot = SimRobot(rig, mode="lockstep", vision_port=rt.vision_port, barrier_timeout=2.0, **robot_kw)
        robot.open()
        robot_thread = RobotThread(robot).start()

        # the control channel answers without a hub
        with SimRobotControl(robot_kw["socket_path"], timeout=30.0) as ctl:
            st = ctl.wait_ready(60.0)
        res["ctl_status_before"] = {
            "rig": st["rig"],
            "mode": st["mode"],
            "ideal": st["ideal"],
            "t": st["t"],
            "started": st["started"],
        }

        tap = BusTap(rig, args.transport, sock)
        t_run = time.monotonic()
        result = rt.run(args.duration)
        res["run_wall_s"] = round(time.monotonic() - t_run, 2)
        time.sleep(0.5)  # the taps' notifiers read the last frames
        tap.close()
        res["bus"] = tap.result(result["cycles"] * rig.control["period"])

        s = rt.series
        e = np.asarray(s.get("e_norm", []), float)
        tau = np.asarray(s.get("tau_meas", np.zeros((0, rig.n))), float)
        res["result"] = {
            k: result.get(k)
            for k in (
                "faults",
                "state",
                "cycles",
                "rms_e_10_30",
                "tau_min",
                "tau_max",
                "run_t0",
                "events",
                "stats",
                "counters",
                "wall_s",
            )
        }
        res["series"] = {k: np.asarray(v).tolist() for k, v in s.items()}
        res["e_norm_max"] = float(e.max()) if e.size else None
        res["e_norm_final"] = float(e[-1]) if e.size else None
        res["e_norm_first"] = float(e[0]) if e.size else None
        res["tau_series_min"] = float(tau.min()) if tau.size else None
        res["tau_series_max"] = float(tau.max()) if tau.size else None
        res["tau_final"] = tau[-1].tolist() if tau.size else None
        c = result["counters"]
        res["frames_rx"] = {b: v["rx"] for b, v in c["router"].items()}
        res["error_frames"] = {b: v["error_frames"] for b, v in c["router"].items()}
        res["unclaimed"] = {b: v["unclaimed"] for b, v in c["router"].items()}
        res["vision"] = c["vision"]
        res["vision_fused"] = c["estimator"]["frames"]
        res["channels"] = {name: getattr(bus, "channel_info", None) for name, bus in rt.buses.items()}
        res["protocols"] = {name: str(getattr(bus, "protocol", None)) for name, bus in rt.buses.items()}
    finally:
        if tap is not None:
            tap.close()
        if rt is not None:
            rt._shutdown_io()  # run() closes its buses and UDP socket itself; this covers a failure before it
        if robot_thread is not None:
            res["robot_thread_stopped"] = robot_thread.close()
            res["robot_error"] = robot_thread.error
            st = robot_thread.status or robot_thread.robot.status()
            res["robot"] = {
                k: st.get(k)
                for k in (
                    "t",
                    "started",
                    "released_at",
                    "q",
                    "tension",
                    "min_tension",
                    "max_tension",
                    "slack_events",
                    "counters",
                    "drives",
                )
            }
        if hub is not None:
            from sim_bus.hub import stop_hub_process

            res["hub_rc"] = stop_hub_process(hub)


def run_case(args, rig: str, duration: float, out: str) -> int:
    """One run of ``rig`` for ``duration`` s; its JSON result to ``out``; 0 if nothing raised."""
    t0 = time.monotonic()
    case = argparse.Namespace(**{**vars(args), "rig": rig, "duration": duration})
    if case.workdir and len(args.case or ()) > 1:
        case.workdir = str(Path(case.workdir) / Path(out).stem)
    res = {
        "transport": case.transport,
        "rig": rig,
        "duration": duration,
        "in_vm": bool(os.environ.get("CDPR_IN_VM")),
        "kernel": platform.release(),
        "python": platform.python_version(),
        "cpu_flags": _cpu_flags(),
    }
    rc = 0
    try:
        run(case, res)
        if res.get("robot_error"):
            rc = 1
    except BaseException as exc:  # noqa: BLE001 - reported in the result and the exit code
        res["exception"] = f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"
        rc = 1
    res["case_wall_s"] = round(time.monotonic() - t0, 2)
    res["wall_s"] = round(time.monotonic() - T_START, 2)
    tmp = f"{out}.tmp"
    with open(tmp, "w") as f:
        json.dump(_jsonable(res), f)
    os.replace(tmp, out)
    print(
        f"vcan_closed_loop: {case.transport}: {Path(rig).name}: state {res.get('result', {}).get('state')}, cycles "
        f"{res.get('result', {}).get('cycles')}, e_norm max {res.get('e_norm_max')}, case wall {res['case_wall_s']} s, "
        f"since start {res['wall_s']} s" + (f"\n{res['exception']}" if "exception" in res else ""),
        file=sys.stderr,
    )
    return rc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", help="JSON result file (the single run)")
    ap.add_argument("--transport", choices=("vcan", "sim_bus"), default="vcan")
    ap.add_argument("--rig", default=str(REPO / "config" / "vcan_planar4.toml"))
    ap.add_argument("--duration", type=float, default=1.5, help="trajectory seconds after arming")
    ap.add_argument(
        "--case",
        nargs=3,
        action="append",
        metavar=("RIG", "DURATION", "OUT"),
        help="one run (repeatable; the runs follow one another in this process); replaces --rig/--duration/--out",
    )
    ap.add_argument(
        "--workdir",
        default=None,
        help="dir for the hub / control-channel Unix sockets (default: a new tmp dir; with several cases one "
        "subdir each). In the VM it must be guest-local (e.g. under /tmp): binding a Unix socket on the "
        "9p-shared repo or a --rwdir fails with ENXIO",
    )
    args = ap.parse_args(argv)
    if args.case:
        cases = [(rig, float(d), out) for rig, d, out in args.case]
    elif args.out:
        cases = [(args.rig, args.duration, args.out)]
    else:
        ap.error("give --out or at least one --case")
    rc = 0
    for rig, duration, out in cases:
        rc |= run_case(args, rig, duration, out)
    return rc


if __name__ == "__main__":
    sys.exit(main())
