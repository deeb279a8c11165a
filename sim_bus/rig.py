"""The simulated rig as child processes: the sim_bus hub and the simulated robot, standing in for the hardware.

- :class:`SimRig` starts, pins, watches and stops them (by PID); ``cdpr-rt run`` is given one for a rig whose
  buses are all sim_bus (:func:`uses_sim_bus`).
- :class:`AttachedSimRig` is a simulated rig started apart (``cdpr-rt sim-rig``) that ``cdpr-rt run
  --connect-sim`` connects to and does not stop.
- :func:`simulated_rig` is hub + robot + a configured controller runtime on them, for tests and benchmarks.
- :func:`sim_rig_main` is ``cdpr-rt sim-rig``: the simulated rig alone, in the foreground.

Every failure to start is a :class:`cdpr_rt.errors.RigError` whose ``code`` is 2 when a child refused its
configuration (its one-line message is the error's) and 1 otherwise.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cdpr_rt.config import ConfigError, load_rig
from cdpr_rt.errors import HubError, RigError
from cdpr_rt.system.lifeline import child_env
from drivers.bus import python_can_config
from sim_bus.control import HubControl
from sim_bus.hub import start_hub_process, stop_hub_process
from sim_bus.sim_robot import SimRobotControl, rig_bus_specs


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
    """True when the rig has buses and every one of them is a sim_bus bus (a simulated rig): the interface as
    python-can resolves it (the table, or can.rc, the environment and the config files)."""
    buses = rig.raw.get("can", {}).get("buses", {})
    return bool(buses) and all(
        isinstance(b, dict) and (b.get("interface") or python_can_config(name, b).get("interface")) == "sim_bus"
        for name, b in buses.items()
    )


def _one_line(text: str) -> str:
    """The last non-empty line of a child's error output (its one-line message, or a traceback's last line)."""
    lines = [ln.strip() for ln in str(text).splitlines() if ln.strip()]
    return lines[-1] if lines else ""


class SimRig:
    """The hub and the simulated robot, as child processes: one process in real time (the robot inside the
    hub's loop, ``robot_in_hub``), two in lockstep."""

    STANDIN_SCHED = "fifo"

    def __init__(
        self,
        rig_path,
        rig,
        *,
        lockstep: bool,
        ideal: bool | None = None,
        workdir=None,
        standin_sched: str | None = None,
        robot_in_hub: bool | None = None,
        socket=None,
        trace=None,
    ):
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
        self.dir.mkdir(parents=True, exist_ok=True)  # the hub's socket and the robot's status file go here
        self.socket = str(self.dir / "hub.sock") if socket is None else os.fspath(socket)
        self.status_file = str(self.dir / "sim_robot.json")
        self.error_file = str(self.dir / "sim_robot.err")  # the robot's one-line start-up error, if any
        self.trace = None if trace is None else os.fspath(trace)
        self.hub = None
        self.robot = None

    def start_hub(self):
        try:
            if self.robot_in_hub:
                # one process: hub + simulated robot, the robot waiting for robot_start (start_robot)
                self.hub = start_hub_process(
                    self.socket, argv=self._robot_cmd("--host-hub"), timeout=60.0, stdout=None, stderr=None
                )
            else:
                # 60 s, as above: a bound for a failed start, not a speed test (a loaded machine takes seconds)
                self.hub = start_hub_process(
                    self.socket, rig_bus_specs(self.rig), mode="instant" if self.lockstep else "realtime", timeout=60.0
                )
        except RuntimeError as exc:  # the child's own message: its stderr (hub) or its error file (robot)
            text = str(exc)
            m = re.match(r"sim_bus hub exited with (-?\d+): (.*)", text, re.S)
            code = 2 if m and m.group(1) == "2" else 1
            msg = self._child_error() or (m and _one_line(m.group(2))) or _one_line(text)
            raise RigError(msg, code) from None
        self.pin_standin(self.hub.pid)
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

    def pin_standin(self, pid):
        """The stand-ins play hardware, which does not stall: their own core, and a scheduling class that keeps a
        busy shell, Zenoh threads or telemetry from delaying them (STANDIN_SCHED, or $CDPR_STANDIN_SCHED):

        - "fifo" (default): SCHED_FIFO 40 where allowed (root or RLIMIT_RTPRIO). Hub and simulated robot keep
          their core mostly busy, so the kernel's RT throttling (sched_rt_runtime_us = 950000 of every 1 s) now
          and then stops both for the rest of that second, <= 50 ms (dmesg: "sched: RT throttling activated"):
          the default rig's CAN sensor limits are 100 ms for this reason (docs/realtime.md).
        - "nice": normal scheduler at nice -15: no throttling, but Zenoh and pytest threads on the same core
          can delay the stand-ins past the sensor limits under a full test run.
        - "mixed": hub FIFO, robot nice (can starve the robot while arming); "none": as started."""
        _, standin = self.cpu_plan()
        if standin:
            try:
                os.sched_setaffinity(pid, standin)
            except OSError:
                pass
        policy = os.environ.get("CDPR_STANDIN_SCHED", self.standin_sched)
        if policy == "mixed" and self.robot_in_hub:
            policy = "fifo"  # one process: hub and robot share its scheduling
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
        cmd = [
            sys.executable,
            "-m",
            "cdpr_rt.cli",
            "sim-robot",
            "--rig",
            self.rig_path,
            "--socket",
            self.socket,
            "--mode",
            "lockstep" if self.lockstep else "realtime",
            "--status-file",
            self.status_file,
            "--error-file",
            self.error_file,
            *args,
        ]
        if self.ideal:
            cmd.append("--ideal")
        if self.trace:
            cmd += ["--trace", self.trace]
        return cmd

    def start_robot(self, vision_port: int, extra=()):
        if self.robot_in_hub:
            if extra:
                raise ValueError(f"robot options {list(extra)} need the robot in its own process (robot_in_hub=False)")
            with HubControl(self.socket, timeout=10.0) as hc:
                hc.request("robot_start", vision_port=int(vision_port))
            return self
        self.robot = subprocess.Popen(
            self._robot_cmd("--vision-port", str(vision_port), *extra), stdin=subprocess.DEVNULL, env=child_env()
        )
        self.pin_standin(self.robot.pid)
        return self

    def wait_ready(self, timeout: float = 60.0) -> None:
        """The simulated robot is up when its drives answer: its status file's first status says so."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            proc = self.hub if self.robot_in_hub else self.robot
            if proc is not None and proc.poll() is not None:
                err = self._child_error()
                if err:
                    raise RigError(err, 2 if proc.returncode == 2 else 1)
                raise RigError(f"the simulated robot exited with code {proc.returncode} during start-up")
            try:
                st = json.loads(Path(self.status_file).read_text())
                if st.get("rig"):  # the first status is written once its buses and sockets are open
                    return
            except (OSError, ValueError):
                pass
            time.sleep(0.05)
        raise RigError(f"the simulated robot was not ready within {timeout:.0f} s")

    def pids(self) -> list[int]:
        """The pids of the stand-in processes this SimRig started (hub, then robot if in its own process)."""
        return [p.pid for p in (self.hub, self.robot) if p is not None]

    def dead(self) -> list:
        """The stand-in processes that have exited."""
        return [p for p in (self.hub, self.robot) if p is not None and p.poll() is not None]

    def robot_status(self) -> dict:
        """The simulated robot's status: asked over its control channel while it runs (the status file is
        rewritten only once a second, so right after a run it may predate the drives' disable), else the file."""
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


class AttachedSimRig:
    """A simulated rig already serving at ``socket`` (``cdpr-rt sim-rig``), which outlives its controller: the
    controller's buses go to its hub, and in real time the robot inside the hub is started for it."""

    def __init__(self, socket):
        self.socket = os.fspath(socket)

    def bus_overrides(self) -> dict:
        return {"*": {"socket_path": self.socket}}

    def start_robot(self, vision_port: int) -> None:
        """Real time: the robot inside the hub starts now (unless it runs already), sending poses to our port."""
        with HubControl(self.socket, timeout=10.0) as hc:
            try:
                st = hc.request("robot_status")
            except HubError as exc:
                raise RigError(f"the simulated rig at {self.socket} has no robot inside its hub: {exc}") from None
            if not st.get("started"):
                hc.request("robot_start", vision_port=int(vision_port))
        _log("simulated robot started")


@contextlib.contextmanager
def simulated_rig(
    rig_path,
    rig,
    *,
    make_runtime,
    lockstep: bool,
    ideal: bool | None = None,
    workdir=None,
    standin_sched: str | None = None,
    before_robot=None,
    robot_extra=(),
    vision_port=None,
    robot_in_hub: bool | None = None,
    **runtime_kw,
):
    """Hub + simulated robot (child processes) + a configured runtime on them, for tests and benchmarks:
    ``with simulated_rig(path, rig, make_runtime=Runtime, lockstep=False) as (rt, sim): rt.run(3.0)``.

    ``make_runtime(rig, lockstep=..., bus_overrides=..., **runtime_kw)`` builds the controller (the runtime's
    ``Runtime`` class); on exit, also on error, it is asked to stop, both processes are stopped by PID and its
    buses and vision socket closed.

    ``before_robot(rt)`` runs between configure() and the robot's start: in real time, set-up that takes a while
    belongs there, since the loop trips "no vision pose while arming" if the vision socket holds only stale poses
    by its first cycle. ``vision_port``: where the robot sends poses (default the runtime's own UDP port)."""
    runtime_kw.setdefault("log", lambda m: None)
    if robot_in_hub is None and robot_extra:
        robot_in_hub = False  # the robot's command-line options need its own process
    sim = SimRig(
        rig_path,
        rig,
        lockstep=lockstep,
        ideal=ideal,
        workdir=workdir,
        standin_sched=standin_sched,
        robot_in_hub=robot_in_hub,
    )
    rt = None
    try:
        sim.start_hub()
        rt = make_runtime(rig, lockstep=lockstep, bus_overrides=sim.bus_overrides(), **runtime_kw)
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
            rt._shutdown_io()  # idempotent: closes buses and the vision socket if run() never did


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
        print(f'cdpr-rt sim-rig: {args.rig}: every [can.buses] table must use interface = "sim_bus"', file=sys.stderr)
        return 2
    if args.lockstep and args.vision_port is None:
        print(
            "cdpr-rt sim-rig: --lockstep needs --vision-port (the controller's, cdpr-rt run --vision-port)",
            file=sys.stderr,
        )
        return 2
    sock = os.path.abspath(args.socket)
    stop = {"flag": False}

    def _term(signum, frame):
        stop["flag"] = True

    signal.signal(signal.SIGTERM, _term)
    signal.signal(signal.SIGINT, _term)
    sim = SimRig(
        args.rig,
        rig,
        lockstep=bool(args.lockstep),
        ideal=args.ideal,
        workdir=os.path.dirname(sock),
        socket=sock,
        trace=args.trace,
    )
    try:
        sim.start_hub()
        if args.lockstep:
            sim.start_robot(int(args.vision_port))
            sim.wait_ready()
        _log(
            f"simulated rig {rig.name} serving at {sock} ({'lockstep' if args.lockstep else 'real time'}; "
            f"children: {' '.join(str(p) for p in sim.pids())}); status {sim.status_file}"
        )
        while not stop["flag"]:
            dead = sim.dead()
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
