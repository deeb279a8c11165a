"""`cdpr-rt run`: the main job. The runner runs the controller on the rig it is given: on a real rig (socketcan)
the controller alone; on a simulated rig it is also given the stand-in for the hardware (a :class:`Standin`, the
sim_bus hub and simulated robot, which the command line chooses) and starts it first, or an
:class:`AttachedStandin` already running apart. Prints a live status line, a summary, writes figures, and with
--json ends with one JSON line.

Every process it starts is stopped by PID in a finally block, also on failure or Ctrl-C.
"""

from __future__ import annotations

import contextlib
import json
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import numpy as np

from cdpr_rt.config import ConfigError
from cdpr_rt.errors import RigError, TelemetryError
from cdpr_rt.runtime.loop import Runtime
from cdpr_rt.runtime.preflight import check_ports, listen_remedy, preflight, telemetry_start_message
from cdpr_rt.safety.supervisor import State
from cdpr_rt.system.rtsched import realtime_capable
from cdpr_rt.telemetry.process import TelemetryProcess
from cdpr_rt.telemetry.publisher import TelemetryThread, settings_from_rig
from drivers.budget import frames_per_s


class Standin(Protocol):
    """The stand-in for a rig's hardware that the runner starts and stops (sim_bus.rig.SimRig)."""

    socket: str

    def start_hub(self) -> Standin: ...
    def bus_overrides(self) -> dict: ...
    def start_robot(self, vision_port: int) -> object: ...
    def wait_ready(self) -> None: ...
    def pin_controller(self) -> None: ...
    def cpu_plan(self) -> tuple: ...
    def pids(self) -> list[int]: ...
    def bus_load(self) -> dict: ...
    def robot_status(self) -> dict: ...
    def stop(self) -> None: ...


class AttachedStandin(Protocol):
    """A stand-in started apart that outlives the controller (sim_bus.rig.AttachedSimRig): never stopped here."""

    socket: str

    def bus_overrides(self) -> dict: ...
    def start_robot(self, vision_port: int) -> None: ...


def _log(msg):
    print(f"cdpr-rt: {msg}", file=sys.stderr, flush=True)


def status_line(rt, t_run, e_norm, tau):
    st = rt.supervisor.state.name.lower()
    # called from the loop once a second: the p99 of the last second only (the whole run's is the summary's)
    p99 = rt.stats.recent_p99(1000)
    print(
        f"\r[{st:8s}] t = {t_run:6.1f} s  |e| = {e_norm * 1000:7.2f} mm  tau = "
        f"{' '.join(f'{x:6.1f}' for x in tau)} N  cycle p99 (1 s) {p99:6.0f} us ",
        end="",
        file=sys.stderr,
        flush=True,
    )


def run_main(
    args, rig, *, standin: Callable[..., Standin] | None = None, attached: AttachedStandin | None = None
) -> int:
    """`cdpr-rt run` on the loaded ``rig`` with the command's ``args``; returns the exit code.

    ``standin(lockstep=...)``: makes the hardware stand-in of a simulated rig, which the runner starts before the
    controller and stops after it (lockstep is known only once the machine has been measured). ``attached``: a
    stand-in already running apart (``--connect-sim``). Neither: a real rig."""
    if args.duration is not None and not (0 < args.duration <= 24 * 3600):
        print("cdpr-rt run: --duration must be in (0, 86400] seconds", file=sys.stderr)
        return 2
    sim = standin is not None
    connect = attached is not None
    vision_port = getattr(args, "vision_port", None)
    if connect and args.lockstep and vision_port is None:
        print(
            "cdpr-rt run: --connect-sim with --lockstep needs --vision-port (the one given to cdpr-rt sim-rig)",
            file=sys.stderr,
        )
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
    starting = False
    try:
        overrides = {}
        slow_msg = None
        lockstep = bool(args.lockstep)
        fallback = None
        if sim and not lockstep:
            try:
                ok, msg = realtime_capable(0.2, frames_per_s=frames_per_s(pre.budgets))
            except ValueError as exc:  # a bad $CDPR_REALTIME_LIMIT
                print(f"cdpr-rt run: {exc}", file=sys.stderr)
                return 2
            if not ok:
                slow_msg = msg
                if getattr(args, "realtime", False):
                    _log(
                        f"warning: this machine looks too slow for the real-time simulated rig ({msg}); expect "
                        f"sensor timeouts or slack cables (--realtime given; without it the simulated rig "
                        f"would run in lockstep)"
                    )
                else:
                    # the stand-ins would lag the controller by more than its delay margin and turn their own
                    # lag into slack cables (docs/realtime.md): run the same rig without wall-clock timing, and
                    # say so
                    lockstep, fallback = True, msg
                    _log(
                        f"this machine is too slow for the real-time simulated rig ({msg}): running it in "
                        f"LOCKSTEP instead (the simulated robot advances one period per controller cycle: tracking "
                        f"and tensions are the rig's, the timing figures are not real-time figures). --realtime "
                        f"forces real time"
                    )
        try:
            # the ports the rig listens on are free (checked last: they may be taken any moment)
            check_ports(rig, pre, args.telemetry_port)
        except ConfigError as exc:
            print(f"cdpr-rt run: {exc}", file=sys.stderr)
            return 2
        if sim:
            starting = True  # a stand-in that fails to start says why in its own line, with its own code
            simrig = standin(lockstep=lockstep).start_hub()
            starting = False
            overrides = simrig.bus_overrides()
            _log(f"virtual CAN hub up ({simrig.socket}), {len(rig.raw['can']['buses'])} buses")
        elif connect:
            overrides = attached.bus_overrides()
            _log(f"using the simulated rig at {attached.socket} (cdpr-rt sim-rig)")
        rt = Runtime(
            rig,
            lockstep=lockstep,
            bus_overrides=overrides,
            vision_port=vision_port,
            status=None if args.quiet else status_line,
        )
        if getattr(args, "inject_freeze", False):
            _install_freeze_injection()
        try:
            rt.configure()
        except (ConfigError, RigError, ValueError, OSError) as exc:
            print(f"cdpr-rt run: {exc}", file=sys.stderr)
            return 2
        if sim:
            starting = True
            simrig.start_robot(rt.vision_port)
            simrig.wait_ready()
            starting = False
            simrig.pin_controller()
            _log(f"simulated robot up (children: {' '.join(str(p) for p in simrig.pids())})")
        elif connect and not lockstep:
            attached.start_robot(rt.vision_port)
        if want_telemetry:
            # the publisher process on the stand-in core(s), off the loop's core
            tele = _start_telemetry(rig, rt, args, cpus=simrig.cpu_plan()[1] if sim else None)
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
        if starting:
            print(f"cdpr-rt run: {exc}", file=sys.stderr)
            return exc.code
        print(f"\ncdpr-rt run: {exc}", file=sys.stderr)
        return 1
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
            rt._shutdown_io()  # idempotent: the buses and the vision socket, also when run() never ran
    _summary(result)
    sig_rc = 130 if interrupted.get("signal") == signal.SIGINT else None
    if sim and not lockstep and result["faults"]:
        robot = (result.get("sim_robot") or {}).get("counters", {})
        behind = robot.get("sync_coalesced", 0)
        if slow_msg or behind:
            _log(
                "the fault may be this machine's, not the rig's: "
                + "; ".join(
                    x
                    for x in (
                        slow_msg,
                        f"the simulated robot fell behind and skipped {behind} stale SYNCs" if behind else None,
                    )
                    if x
                )
                + ". --lockstep runs the same rig without wall-clock timing"
            )
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "result.json").write_text(json.dumps(result, indent=2, default=_json_default))
        if len(rt.series.get("t", [])):
            # matplotlib only when figures are asked for (allow-listed in tests/test_layers.py)
            from cdpr_rt.sim.plots import make_figures

            files = make_figures(rt.series, out, prefix="run_", title=rig.name)
            np.savez_compressed(out / "series.npz", **rt.series)
            rec = result.get("record") or {}
            step = f", a sample every {rec['every_cycles'] * rt.T * 1e3:g} ms" if rec.get("every_cycles") else ""
            _log(f"wrote {out / 'result.json'} and {len(files)} figures in {out} ({len(rt.series['t'])} samples{step})")
    if args.json:
        keys = (
            "rms_e_10_30",
            "rms_pos_10_30",
            "tau_min",
            "tau_max",
            "cycles",
            "deadline_miss_ratio",
            "cycle_p99_us",
            "bus_load",
            "faults",
        )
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
    except ValueError:  # not the main thread: the caller's handlers stay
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
        f"tracking: rms |e| over 10-30 s {f(r['rms_e_10_30'], '{:.4f}')} m/rad (position "
        f"{f(r.get('rms_pos_10_30'), '{:.4f}')} m); tensions "
        f"{f(r['tau_min'], '{:.1f}')} .. {f(r['tau_max'], '{:.1f}')} N",
        f"cycle compute median {s.get('cycle_median_us')} us, p99 {s.get('cycle_p99_us')} us; wake-up late p99 "
        f"{s.get('wake_late_p99_us')} us; sensor-to-command p99 {s.get('sensor_to_cmd_p99_us')} us",
        "bus load: " + ", ".join(f"{k} {v * 100:.1f} %" for k, v in r.get("bus_load", {}).items() if v is not None),
        "faults: " + ("none" if not r["faults"] else "; ".join(f"{x['trigger']}: {x['reason']}" for x in r["faults"])),
    ]
    if r.get("mode"):
        lines.insert(
            0,
            f"mode {r['mode']}"
            + (f" ({r['lockstep_because']}; --realtime forces real time)" if r.get("lockstep_because") else ""),
        )
    print("summary:\n  " + "\n  ".join(lines), file=sys.stderr, flush=True)


def _start_telemetry(rig, rt, args, cpus=None):
    """The `cdpr-rt run` publisher (``[telemetry] process = true``: a child process, else a thread)."""
    st = settings_from_rig(rig.raw)
    sess = dict(st["session"])
    if args.telemetry_port is not None:
        sess["listen"] = [f"tcp/127.0.0.1:{args.telemetry_port}"]
    try:
        tele = start_publisher(rig, rt, sess, st["rates"] or None, process=st["process"], cpus=st["cpus"] or cpus)
    except Exception as exc:  # noqa: BLE001 - Zenoh's own errors (ZError) are not one class we can import here
        raise TelemetryError(
            telemetry_start_message(exc, sess.get("listen"), listen_remedy(rig.source, args.telemetry_port))
        ) from None
    _log(f"telemetry on {sess.get('listen')}" + (f" (process {tele.pid})" if st["process"] else " (thread)"))
    return tele


def start_publisher(rig, rt, session_cfg, rates, *, process: bool = True, commands=None, cpus=None):
    """Start the telemetry publisher for a configured Runtime and wire the loop to it (before ``rt.run()``).

    ``process=True``: a :class:`~cdpr_rt.telemetry.process.TelemetryProcess`; ``rt.ring`` becomes its
    shared-memory ring (same dtype and capacity), ``rt.events`` its event ring, and with ``commands`` enabled
    (a CommandChannel) the channel's queryables and validation move to the child and ``rt.commands`` becomes the
    relay the loop polls. ``cpus``: the child's cores (None: those of the calling thread).
    ``process=False``: the TelemetryThread in this process, on ``rt.ring``.
    """
    names = [s.name.lower() for s in State]  # the loop writes int(State) per sample
    config = {"rig": rig.name, "source": rig.source}
    if process:
        enabled = commands is not None and commands.enabled
        tele = TelemetryProcess(
            rt.ring.dtype,
            rt.ring.capacity,
            rig.name,
            session_cfg,
            rates,
            config=config,
            state_names=names,
            command_rig=rig if enabled else None,
            cpus=cpus,
        )
        tele.start()
        rt.ring = tele.ring
        rt.events = tele.events
        if enabled:
            rt.commands = tele.commands
        return tele
    tele = TelemetryThread(rt.ring, rig.name, session_cfg, rates, config=config, commands=commands, state_names=names)
    tele.start()
    rt.events = tele.events
    return tele
