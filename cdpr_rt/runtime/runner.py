"""`cdpr-rt run`: the main job. On a rig whose buses are all `sim_bus`, it starts the virtual CAN hub and the
simulated robot first (the hardware stand-in), then the controller; on a real rig (socketcan) only the
controller. Prints a live status line, a summary, writes figures, and with --json ends with one JSON line.

Every process it starts is stopped by PID in a finally block, also on failure or Ctrl-C.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from cdpr_rt.config import ConfigError, load_rig
from cdpr_rt.system.lifeline import child_env
from cdpr_rt.runtime.preflight import check_ports, listen_remedy, preflight, telemetry_start_message


def _initial_cpus():
    try:
        return frozenset(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None


# the cores this process may use when it starts, before pin_controller() narrows them
_INITIAL_CPUS = _initial_cpus()


def _log(msg):
    print(f"cdpr-rt: {msg}", file=sys.stderr, flush=True)


def uses_sim_bus(rig) -> bool:
    buses = rig.raw.get("can", {}).get("buses", {})
    return bool(buses) and all(isinstance(b, dict) and b.get("interface") == "sim_bus" for b in buses.values())


class StandinError(RuntimeError):
    """A stand-in process (hub, simulated robot) failed to start: ``code`` 2 when it refused its configuration
    (its one-line message is this one), 1 otherwise."""

    def __init__(self, message: str, code: int = 1):
        super().__init__(message)
        self.code = code


def _one_line(text: str) -> str:
    """The last non-empty line of a child's error output (its one-line message, or a traceback's last line)."""
    lines = [ln.strip() for ln in str(text).splitlines() if ln.strip()]
    return lines[-1] if lines else ""


class SimRig:
    """The hub and the simulated robot, as child processes: one process in real time (the robot inside the
    hub's loop, ``robot_in_hub``), two in lockstep."""

    STANDIN_SCHED = "fifo"

    def __init__(self, rig_path, rig, *, lockstep: bool, ideal: bool | None = None, workdir=None,
                 standin_sched: str | None = None, robot_in_hub: bool | None = None, socket=None, trace=None):
        if standin_sched is not None and standin_sched not in ("mixed", "nice", "fifo", "none"):
            raise ValueError(f"standin_sched must be mixed, nice, fifo or none, not {standin_sched!r}")
        self.standin_sched = standin_sched or self.STANDIN_SCHED
        # real time: the simulated robot runs inside the hub's process and loop (sim_robot.run_hosted), which
        # halves the stand-ins' work per frame; lockstep keeps two processes (its handshake uses the sockets'
        # echoes). $CDPR_ROBOT_IN_HUB=0/1 overrides; a test that kills the robot alone needs two processes.
        if robot_in_hub is None:
            env = os.environ.get("CDPR_ROBOT_IN_HUB", "")
            robot_in_hub = (env != "0") if env in ("0", "1") else not lockstep
        if robot_in_hub and lockstep:
            raise ValueError("the robot inside the hub runs in real time only")
        self.robot_in_hub = bool(robot_in_hub)
        self.rig_path = str(rig_path)
        self.rig = rig
        self.lockstep = lockstep
        self.ideal = ideal
        self.dir = Path(workdir or tempfile.mkdtemp(prefix="cdpr-rt-"))
        self.dir.mkdir(parents=True, exist_ok=True)    # the hub's socket and the robot's status file go here
        self.socket = str(self.dir / "hub.sock") if socket is None else os.fspath(socket)
        self.status_file = str(self.dir / "sim_robot.json")
        self.error_file = str(self.dir / "sim_robot.err")   # the robot's one-line start-up error, if any
        self.trace = None if trace is None else os.fspath(trace)
        self.hub = None
        self.robot = None

    def start_hub(self):
        from sim_bus.hub import start_hub_process
        from sim_bus.sim_robot import rig_bus_specs
        try:
            if self.robot_in_hub:
                # one process: hub + simulated robot, the robot waiting for robot_start (start_robot)
                self.hub = start_hub_process(self.socket, argv=self._robot_cmd("--host-hub"), timeout=60.0,
                                             stdout=None, stderr=None)
            else:
                self.hub = start_hub_process(self.socket, rig_bus_specs(self.rig),
                                             mode="instant" if self.lockstep else "realtime")
        except RuntimeError as exc:     # the child's own message: its stderr (hub) or its error file (robot)
            text = str(exc)
            m = re.match(r"sim_bus hub exited with (-?\d+): (.*)", text, re.S)
            code = 2 if m and m.group(1) == "2" else 1
            msg = self._child_error() or (m and _one_line(m.group(2))) or _one_line(text)
            raise StandinError(msg, code) from None
        self._pin(self.hub.pid)
        return self

    def _child_error(self) -> str:
        try:
            return Path(self.error_file).read_text().strip()
        except OSError:
            return ""

    @staticmethod
    def cpu_plan():
        """(controller cores, stand-in cores): with >= 2 cores the hub and the simulated robot get the first core
        and the controller the others, so a frame sent to the hub does not preempt the control loop."""
        cores = sorted(_INITIAL_CPUS or ())
        if len(cores) < 2:
            return None, None
        return set(cores[1:]), {cores[0]}

    def _pin(self, pid):
        """The stand-ins play hardware, which does not stall: their own core, and a scheduling class that keeps a
        busy shell, Zenoh threads or telemetry from delaying them (STANDIN_SCHED, or $CDPR_STANDIN_SCHED):

        - "fifo" (default): SCHED_FIFO 40 where allowed (root or RLIMIT_RTPRIO). Hub and simulated robot keep
          their core ~90 % busy, so the kernel's RT throttling (sched_rt_runtime_us = 950000 of every 1 s) now
          and then stops both for the rest of that second, <= 50 ms (dmesg: "sched: RT throttling activated"):
          the default rig's CAN sensor limits are 100 ms for this reason (docs/realtime.md).
        - "nice": normal scheduler at nice -15: no throttling, but Zenoh and pytest threads on the same core
          delayed the stand-ins by more than 100 ms under the full test suite.
        - "mixed": hub FIFO, robot nice (starved the robot while arming); "none": as started."""
        _, standin = self.cpu_plan()
        if standin:
            try:
                os.sched_setaffinity(pid, standin)
            except OSError:
                pass
        policy = os.environ.get("CDPR_STANDIN_SCHED", self.standin_sched)
        if policy == "mixed" and self.robot_in_hub:
            policy = "fifo"         # one process: hub and robot share its scheduling
        if policy == "mixed":
            policy = "fifo" if pid == getattr(self.hub, "pid", None) else "nice"
        if policy == "fifo":
            try:
                os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(40))
            except (AttributeError, OSError):
                pass
        elif policy == "nice":
            try:
                os.setpriority(os.PRIO_PROCESS, pid, -15)
            except (AttributeError, OSError):
                pass

    def pin_controller(self):
        ctrl, _ = self.cpu_plan()
        if ctrl:
            try:
                os.sched_setaffinity(0, ctrl)
            except OSError:
                pass

    def bus_overrides(self) -> dict:
        return {"*": {"socket_path": self.socket}}

    def _robot_cmd(self, *args) -> list[str]:
        """`cdpr-rt sim-robot` for this rig, its hub socket, mode and status file, plus ``args``."""
        cmd = [sys.executable, "-m", "cdpr_rt.cli", "sim-robot", "--rig", self.rig_path, "--socket", self.socket,
               "--mode", "lockstep" if self.lockstep else "realtime", "--status-file", self.status_file,
               "--error-file", self.error_file, *args]
        if self.ideal:
            cmd.append("--ideal")
        if self.trace:
            cmd += ["--trace", self.trace]
        return cmd

    def start_robot(self, vision_port: int, extra=()):
        if self.robot_in_hub:
            if extra:
                raise ValueError(f"robot options {list(extra)} need the robot in its own process "
                                 "(robot_in_hub=False)")
            from sim_bus.control import HubControl
            with HubControl(self.socket, timeout=10.0) as hc:
                hc.request("robot_start", vision_port=int(vision_port))
            return self
        self.robot = subprocess.Popen(self._robot_cmd("--vision-port", str(vision_port), *extra),
                                      stdin=subprocess.DEVNULL, env=child_env())
        self._pin(self.robot.pid)
        return self

    def wait_ready(self, timeout: float = 60.0) -> None:
        """The simulated robot is up when its drives answer; we wait for its status file's ready flag."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            proc = self.hub if self.robot_in_hub else self.robot
            if proc is not None and proc.poll() is not None:
                err = self._child_error()
                if err:
                    raise StandinError(err, 2 if proc.returncode == 2 else 1)
                raise StandinError(f"the simulated robot exited with code {proc.returncode} during start-up")
            try:
                st = json.loads(Path(self.status_file).read_text())
                if st.get("rig"):  # the first status is written once its buses and sockets are open
                    return
            except (OSError, ValueError):
                pass
            time.sleep(0.05)
        raise StandinError(f"the simulated robot was not ready within {timeout:.0f} s")

    def pids(self) -> list[int]:
        """The pids of the stand-in processes this SimRig started (hub, then robot if in its own process)."""
        return [p.pid for p in (self.hub, self.robot) if p is not None]

    def robot_status(self) -> dict:
        """The simulated robot's status: asked over its control channel while it runs (the status file is
        rewritten only once a second, so right after a run it may predate the drives' disable), else the file."""
        from sim_bus.sim_robot import SimRobotControl
        try:
            with SimRobotControl(self.socket, timeout=2.0) as ctl:
                return ctl.status()
        except (OSError, ValueError, RuntimeError):
            pass
        try:
            return json.loads(Path(self.status_file).read_text())
        except (OSError, ValueError):
            return {}

    def bus_load(self) -> dict:
        from sim_bus.control import HubControl
        out = {}
        try:
            hc = HubControl(self.socket)
            for name, b in self.rig.raw["can"]["buses"].items():
                st = hc.stats(b.get("channel", name))
                load = st.get("load", st.get("load_cumulative"))
                out[name] = round(float(load), 4) if load is not None else None
            hc.close()
        except Exception as exc:  # noqa: BLE001 - a summary without loads is still a summary
            _log(f"bus load unavailable: {exc}")
        return out

    def stop(self):
        from sim_bus.hub import stop_hub_process
        if self.robot is not None and self.robot.poll() is None:
            self.robot.send_signal(signal.SIGTERM)
            try:
                self.robot.wait(10)
            except subprocess.TimeoutExpired:
                self.robot.kill()
                self.robot.wait(5)
        if self.hub is not None:
            stop_hub_process(self.hub)
            self.hub = None


@contextlib.contextmanager
def simulated_rig(rig_path, rig, *, lockstep: bool, ideal: bool | None = None, workdir=None,
                  standin_sched: str | None = None, before_robot=None, robot_extra=(), vision_port=None,
                  robot_in_hub: bool | None = None, **runtime_kw):
    """Hub + simulated robot (child processes) + a configured Runtime on them, for tests and benchmarks:
    ``with simulated_rig(path, rig, lockstep=False) as (rt, sim): rt.run(3.0)``. On exit, also on error, the
    runtime is asked to stop, both processes are stopped by PID and the runtime's buses and vision socket closed.

    ``before_robot(rt)`` runs between configure() and the robot's start: in real time, set-up that takes a while
    belongs there, since the loop trips "no vision pose while arming" if the vision socket holds only stale poses
    by its first cycle. ``vision_port``: where the robot sends poses (default the runtime's own UDP port)."""
    from cdpr_rt.runtime.loop import Runtime

    runtime_kw.setdefault("log", lambda m: None)
    if robot_in_hub is None and robot_extra:
        robot_in_hub = False            # the robot's command-line options need its own process
    sim = SimRig(rig_path, rig, lockstep=lockstep, ideal=ideal, workdir=workdir, standin_sched=standin_sched,
                 robot_in_hub=robot_in_hub)
    rt = None
    try:
        sim.start_hub()
        rt = Runtime(rig, lockstep=lockstep, bus_overrides=sim.bus_overrides(), **runtime_kw)
        rt.configure()
        if before_robot is not None:
            before_robot(rt)
        sim.start_robot(rt.vision_port if vision_port is None else vision_port, extra=robot_extra)
        sim.wait_ready()
        yield rt, sim
    finally:
        if rt is not None:
            rt.request_stop("simulated rig closed")
        sim.stop()
        if rt is not None:
            rt._shutdown_io()       # idempotent: closes buses and the vision socket if run() never did


def status_line(rt, t_run, e_norm, tau):
    st = rt.supervisor.state.name.lower()
    # called from the loop once a second: the p99 of the last second only (the whole run's is the summary's)
    p99 = rt.stats.recent_p99(1000)
    print(f"\r[{st:8s}] t = {t_run:6.1f} s  |e| = {e_norm * 1000:7.2f} mm  tau = "
          f"{' '.join(f'{x:6.1f}' for x in tau)} N  cycle p99 (1 s) {p99:6.0f} us ",
          end="", file=sys.stderr, flush=True)


def run_main(args) -> int:
    from cdpr_rt.runtime.loop import RigError, Runtime
    try:
        rig = load_rig(args.rig)
    except ConfigError as exc:
        print(f"cdpr-rt run: {exc}", file=sys.stderr)
        return 2
    if args.duration is not None and not (0 < args.duration <= 24 * 3600):
        print("cdpr-rt run: --duration must be in (0, 86400] seconds", file=sys.stderr)
        return 2
    connect = getattr(args, "connect_sim", None)
    sim = (uses_sim_bus(rig) if args.sim is None else args.sim) and not connect
    vision_port = getattr(args, "vision_port", None)
    if connect and args.lockstep and vision_port is None:
        print("cdpr-rt run: --connect-sim with --lockstep needs --vision-port (the one given to cdpr-rt sim-rig)",
              file=sys.stderr)
        return 2
    want_telemetry = args.telemetry_port is not None or bool(rig.raw.get("telemetry"))
    try:
        # everything that can be checked without starting anything: a bad rig never starts a process
        pre = preflight(rig, telemetry=want_telemetry, telemetry_port=args.telemetry_port, ports=False)
    except ConfigError as exc:
        print(f"cdpr-rt run: {exc}", file=sys.stderr)
        return 2
    simrig = None
    tele = None
    rt = None
    try:
        overrides = {}
        slow_msg = None
        lockstep = bool(args.lockstep)
        fallback = None
        if sim and not lockstep:
            from cdpr_rt.system.rtsched import realtime_capable
            try:
                ok, msg = realtime_capable(0.2)
            except ValueError as exc:          # a bad $CDPR_REALTIME_LIMIT
                print(f"cdpr-rt run: {exc}", file=sys.stderr)
                return 2
            if not ok:
                slow_msg = msg
                if getattr(args, "realtime", False):
                    _log(f"warning: this machine looks too slow for the real-time simulated rig ({msg}); expect "
                         f"sensor timeouts or slack cables (--realtime given; without it the simulated rig "
                         f"would run in lockstep)")
                else:
                    # the stand-ins would lag the controller by more than its delay margin and turn their own
                    # lag into slack cables (docs/realtime.md, "Session 5"): run the same rig without wall-clock
                    # timing, and say so
                    lockstep, fallback = True, msg
                    _log(f"this machine is too slow for the real-time simulated rig ({msg}): running it in "
                         f"LOCKSTEP instead (the simulated robot advances one period per controller cycle: tracking "
                         f"and tensions are the rig's, the timing figures are not real-time figures). --realtime "
                         f"forces real time")
        try:
            # the ports the rig listens on are free (checked last: they may be taken any moment)
            check_ports(rig, pre, args.telemetry_port)
        except ConfigError as exc:
            print(f"cdpr-rt run: {exc}", file=sys.stderr)
            return 2
        if sim:
            simrig = SimRig(args.rig, rig, lockstep=lockstep, ideal=args.ideal).start_hub()
            overrides = simrig.bus_overrides()
            _log(f"virtual CAN hub up ({simrig.socket}), {len(rig.raw['can']['buses'])} buses")
        elif connect:
            overrides = {"*": {"socket_path": os.fspath(connect)}}
            _log(f"using the simulated rig at {connect} (cdpr-rt sim-rig)")
        rt = Runtime(rig, lockstep=lockstep, bus_overrides=overrides, vision_port=vision_port,
                     status=None if args.quiet else status_line)
        if getattr(args, "inject_freeze", False):
            _install_freeze_injection()
        try:
            rt.configure()
        except (ConfigError, RigError, ValueError, OSError) as exc:
            print(f"cdpr-rt run: {exc}", file=sys.stderr)
            return 2
        if sim:
            simrig.start_robot(rt.vision_port)
            simrig.wait_ready()
            simrig.pin_controller()
            _log(f"simulated robot up (children: {' '.join(str(p) for p in simrig.pids())})")
        elif connect and not lockstep:
            _start_connected_robot(connect, rt.vision_port)
        if want_telemetry:
            # the publisher process on the stand-in core(s), off the loop's core
            tele = _start_telemetry(rig, rt, args, cpus=SimRig.cpu_plan()[1] if sim else None)
        with _stop_signals(rt) as interrupted:
            result = rt.run(args.duration)
        if not args.quiet:
            print("", file=sys.stderr)
        if simrig is not None:
            result["bus_load"] = simrig.bus_load()
            result["sim_robot"] = simrig.robot_status()
        else:
            result["bus_load"] = {b: round(v.load, 4) for b, v in rt.budget.items()}
        if tele is not None:
            result["telemetry"] = tele.counters() if hasattr(tele, "counters") else {}
        result["mode"] = "lockstep" if lockstep else "realtime"
        if fallback:
            result["lockstep_because"] = f"machine too slow for the real-time simulated rig: {fallback}"
    except RigError as exc:
        print(f"\ncdpr-rt run: {exc}", file=sys.stderr)
        return 1
    except StandinError as exc:
        print(f"cdpr-rt run: {exc}", file=sys.stderr)
        return exc.code
    except TelemetryError as exc:
        print(f"cdpr-rt run: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if rt is not None:
            rt.request_stop("interrupted")
        print("\ncdpr-rt run: interrupted", file=sys.stderr)
        return 130
    finally:
        if tele is not None:
            try:
                tele.stop()
            except Exception:  # noqa: BLE001
                pass
        if simrig is not None:
            simrig.stop()
        if rt is not None:
            rt._shutdown_io()       # idempotent: the buses and the vision socket, also when run() never ran
    _summary(result)
    sig_rc = 130 if interrupted.get("signal") == signal.SIGINT else None
    if sim and not lockstep and result["faults"]:
        robot = (result.get("sim_robot") or {}).get("counters", {})
        behind = robot.get("sync_coalesced", 0)
        if slow_msg or behind:
            _log("the fault may be this machine's, not the rig's: "
                 + "; ".join(x for x in (slow_msg, f"the simulated robot fell behind and skipped {behind} stale "
                                                    f"SYNCs" if behind else None) if x)
                 + ". --lockstep runs the same rig without wall-clock timing")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "result.json").write_text(json.dumps(result, indent=2, default=_json_default))
        if len(rt.series.get("t", [])):
            from cdpr_rt.sim.plots import make_figures
            files = make_figures(rt.series, out, prefix="run_", title=rig.name)
            np.savez_compressed(out / "series.npz", **rt.series)
            rec = result.get("record") or {}
            step = f", a sample every {rec['every_cycles'] * rt.T * 1e3:g} ms" if rec.get("every_cycles") else ""
            _log(f"wrote {out / 'result.json'} and {len(files)} figures in {out} ({len(rt.series['t'])} samples"
                 f"{step})")
    if args.json:
        keys = ("rms_e_10_30", "tau_min", "tau_max", "cycles", "deadline_miss_ratio", "cycle_p99_us", "bus_load",
                "faults")
        print(json.dumps({k: result.get(k) for k in keys}, default=_json_default))
    if sig_rc is not None:
        return sig_rc
    return 0 if not result["faults"] else 3


def _install_freeze_injection() -> None:
    """The test aid of ``cdpr-rt run --inject-freeze`` (bench/failsafe.py): SIGUSR2 blocks the loop inside its cycle
    for good, as a controller hung in a cycle would (its process alive, its sockets open, no frame sent again)."""
    if threading.current_thread() is not threading.main_thread():
        return

    def _freeze(signum, frame):
        _log("--inject-freeze: SIGUSR2, the loop is blocked inside its cycle from now on")
        while True:
            time.sleep(3600)
    signal.signal(signal.SIGUSR2, _freeze)


def _start_connected_robot(socket_path, vision_port: int) -> None:
    """Real time on a `cdpr-rt sim-rig`: the robot inside its hub starts now, sending poses to our port."""
    from cdpr_rt.runtime.loop import RigError
    from sim_bus.control import HubControl, HubError
    with HubControl(socket_path, timeout=10.0) as hc:
        try:
            st = hc.request("robot_status")
        except HubError as exc:
            raise RigError(f"the simulated rig at {socket_path} has no robot inside its hub: {exc}") from None
        if not st.get("started"):
            hc.request("robot_start", vision_port=int(vision_port))
    _log("simulated robot started")


def sim_rig_main(args) -> int:
    """`cdpr-rt sim-rig`: the simulated rig (hub + simulated robot) alone, in the foreground, until SIGTERM/SIGINT,
    for a controller started apart (`cdpr-rt run --connect-sim SOCKET`) that may die without taking it along.
    Real time: one process, the robot inside the hub, started by the controller (robot_start). Lockstep: the robot
    in its own process, sending poses to --vision-port; after its controller has left it free-runs ([sim_robot]
    free_run)."""
    try:
        rig = load_rig(args.rig)
    except ConfigError as exc:
        print(f"cdpr-rt sim-rig: {exc}", file=sys.stderr)
        return 2
    if not uses_sim_bus(rig):
        print(f"cdpr-rt sim-rig: {args.rig}: every [can.buses] table must use interface = \"sim_bus\"",
              file=sys.stderr)
        return 2
    if args.lockstep and args.vision_port is None:
        print("cdpr-rt sim-rig: --lockstep needs --vision-port (the controller's, cdpr-rt run --vision-port)",
              file=sys.stderr)
        return 2
    sock = os.path.abspath(args.socket)
    stop = {"flag": False}

    def _term(signum, frame):
        stop["flag"] = True

    signal.signal(signal.SIGTERM, _term)
    signal.signal(signal.SIGINT, _term)
    sim = SimRig(args.rig, rig, lockstep=bool(args.lockstep), ideal=args.ideal, workdir=os.path.dirname(sock),
                 socket=sock, trace=args.trace)
    try:
        sim.start_hub()
        if args.lockstep:
            sim.start_robot(int(args.vision_port))
            sim.wait_ready()
        _log(f"simulated rig {rig.name} serving at {sock} ({'lockstep' if args.lockstep else 'real time'}; "
             f"children: {' '.join(str(p) for p in sim.pids())}); status {sim.status_file}")
        while not stop["flag"]:
            dead = [p for p in (sim.hub, sim.robot) if p is not None and p.poll() is not None]
            if dead:
                _log(f"a stand-in process exited (pid {dead[0].pid}, code {dead[0].returncode})")
                return 1
            time.sleep(0.1)
    except (RuntimeError, OSError, ValueError) as exc:
        print(f"cdpr-rt sim-rig: {exc}", file=sys.stderr)
        return 1
    finally:
        sim.stop()
    return 0


@contextlib.contextmanager
def _stop_signals(rt, fast_within: float = 1.0):
    """While the loop runs: SIGINT and SIGTERM take the graceful stop (hold, ramp down, disable); a second signal
    within ``fast_within`` s of the first skips what is left of the hold and the ramp, but the drives are still
    disabled. Yields a dict whose "signal" is the first signal received (or absent)."""
    seen: dict = {}

    def handler(signum, frame):
        now = time.monotonic()
        name = signal.Signals(signum).name
        if "signal" not in seen:
            seen["signal"], seen["t"] = signum, now
            rt.request_stop(f"{name}: graceful stop")
            _log(f"{name}: stopping (hold, ramp down, disable); again within {fast_within:.0f} s skips the ramp")
        elif now - seen["t"] <= fast_within:
            rt.request_stop(f"{name} twice: fast stop", fast=True)
            _log(f"{name} again: skipping the ramp, disabling the drives")
        else:
            seen["t"] = now
    old = {}
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, handler)
    except ValueError:          # not the main thread: the caller's handlers stay
        pass
    try:
        yield seen
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _summary(r):
    def f(x, fmt):
        return "n/a" if x is None else fmt.format(x)
    s = r.get("stats", {})
    lines = [
        f"state {r['state']}, {r['cycles']} cycles in {r['wall_s']} s, deadline misses "
        f"{r['deadline_miss_ratio'] * 100:.3f} %",
        f"tracking: rms |e| over 10-30 s {f(r['rms_e_10_30'], '{:.4f}')} m; tensions "
        f"{f(r['tau_min'], '{:.1f}')} .. {f(r['tau_max'], '{:.1f}')} N",
        f"cycle compute median {s.get('cycle_median_us')} us, p99 {s.get('cycle_p99_us')} us; wake-up late p99 "
        f"{s.get('wake_late_p99_us')} us; sensor-to-command p99 {s.get('sensor_to_cmd_p99_us')} us",
        "bus load: " + ", ".join(f"{k} {v * 100:.1f} %" for k, v in r.get("bus_load", {}).items() if v is not None),
        "faults: " + ("none" if not r["faults"] else "; ".join(f"{x['trigger']}: {x['reason']}" for x in r["faults"])),
    ]
    if r.get("mode"):
        lines.insert(0, f"mode {r['mode']}" + (f" ({r['lockstep_because']}; --realtime forces real time)"
                                                if r.get("lockstep_because") else ""))
    print("summary:\n  " + "\n  ".join(lines), file=sys.stderr, flush=True)


def _start_telemetry(rig, rt, args, cpus=None):
    """The `cdpr-rt run` publisher (``[telemetry] process = true``: a child process, else a thread)."""
    try:
        from cdpr_rt.telemetry.publisher import settings_from_rig
    except ImportError:
        return None
    st = settings_from_rig(rig.raw)
    sess = dict(st["session"])
    if args.telemetry_port is not None:
        sess["listen"] = [f"tcp/127.0.0.1:{args.telemetry_port}"]
    try:
        tele = start_publisher(rig, rt, sess, st["rates"] or None, process=st["process"], cpus=st["cpus"] or cpus)
    except Exception as exc:  # noqa: BLE001 - Zenoh's own errors (ZError) are not one class we can import here
        raise TelemetryError(telemetry_start_message(exc, sess.get("listen"),
                                                     listen_remedy(rig.source, args.telemetry_port))) from None
    _log(f"telemetry on {sess.get('listen')}" + (f" (process {tele.pid})" if st["process"] else " (thread)"))
    return tele


class TelemetryError(RuntimeError):
    """The telemetry publisher could not start; the message is one line."""


def start_publisher(rig, rt, session_cfg, rates, *, process: bool = True, commands=None, cpus=None):
    """Start the telemetry publisher for a configured Runtime and wire the loop to it (before ``rt.run()``).

    ``process=True``: a :class:`~cdpr_rt.telemetry.process.TelemetryProcess`; ``rt.ring`` becomes its
    shared-memory ring (same dtype and capacity), ``rt.events`` its event ring, and with ``commands`` enabled
    (a CommandChannel) the channel's queryables and validation move to the child and ``rt.commands`` becomes the
    relay the loop polls. ``cpus``: the child's cores (None: those of the calling thread).
    ``process=False``: the TelemetryThread in this process, on ``rt.ring``, as before.
    """
    from cdpr_rt.safety.supervisor import State
    names = [s.name.lower() for s in State]   # the loop writes int(State) per sample
    config = {"rig": rig.name, "source": rig.source}
    if process:
        from cdpr_rt.telemetry.process import TelemetryProcess
        enabled = commands is not None and commands.enabled
        tele = TelemetryProcess(rt.ring.dtype, rt.ring.capacity, rig.name, session_cfg, rates, config=config,
                                state_names=names, command_rig=rig if enabled else None, cpus=cpus)
        tele.start()
        rt.ring = tele.ring
        rt.events = tele.events
        if enabled:
            rt.commands = tele.commands
        return tele
    from cdpr_rt.telemetry.publisher import TelemetryThread
    tele = TelemetryThread(rt.ring, rig.name, session_cfg, rates, config=config, commands=commands,
                           state_names=names)
    tele.start()
    rt.events = tele.events
    return tele
