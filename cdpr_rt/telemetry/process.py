"""Telemetry publisher in its own process: the loop's process keeps its GIL and core to itself.

:class:`TelemetryProcess` creates the shared-memory sample ring and event ring (:mod:`cdpr_rt.ipc.shm_ring`)
and starts a child (``spawn`` context: the parent has threads, so no ``fork``) that attaches to them and runs the
unchanged :class:`~cdpr_rt.telemetry.publisher.TelemetryThread` on them, with its Zenoh session. The loop only
writes to shared memory (``ring.push()/commit()``, ``events.push()``), never blocks, never touches Zenoh.

Command channel (when enabled): the queryables and the validation (``validate_trajectory(rig, t, q)``, the slow part)
run in the child; an accepted command is pickled over a one-way pipe to a relay thread of the parent, which only
wakes when a command arrives and puts it in a ``queue.Queue``; the loop's ``commands.poll()`` is a
``get_nowait`` on that queue. The child refuses with "busy" once 16 accepted commands are not yet polled
(counted through a shared word the parent increments in ``poll()``).

Control: ``start()`` returns once the child has opened its session and declared everything, or raises with the
child's error; ``counters()`` / ``wait_for_subscribers()`` are requests over a pipe (never call them from the
loop's thread); ``stop()`` asks the child to drain, publish ``telemetry_end`` and close, then ends it by PID if it
does not, and unlinks the shared memory - also when start-up failed. The child ignores SIGINT (a terminal's
Ctrl-C reaches the whole process group; the parent stops it after the loop's own stop), stops gracefully on
SIGTERM, and exits when its parent goes away (end of file on the control pipe).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import signal
import threading
import time
import traceback

from cdpr_rt.control.trajectory import validate_trajectory
from cdpr_rt.errors import TelemetryError
from cdpr_rt.ipc.shm_ring import ShmEventQueue, ShmRing

from . import schema as wire
from .command import CommandChannel
from .publisher import TelemetryThread

COMMAND_QUEUE = 16


class _ForwardQueue:
    """Child side: stands in for CommandChannel's queue; put_nowait() sends the command to the parent."""

    def __init__(self, conn, consumed, maxsize: int):
        self.conn = conn
        self.consumed = consumed
        self.maxsize = maxsize
        self.sent = 0

    def put_nowait(self, cmd):
        if self.sent - self.consumed.value >= self.maxsize:
            raise queue.Full
        self.conn.send(cmd)  # called under CommandChannel's lock: one sender at a time
        self.sent += 1

    def get_nowait(self):
        raise queue.Empty

    def qsize(self) -> int:
        return max(0, self.sent - self.consumed.value)


class CommandRelay:
    """Parent side of the command channel: the runtime polls it like a CommandChannel (never blocks)."""

    enabled = True

    def __init__(self, conn, consumed):
        self._conn = conn
        self._consumed = consumed
        self._q: queue.Queue = queue.Queue()
        self.received = 0
        self._th = threading.Thread(target=self._relay, name="telemetry-commands", daemon=True)
        self._th.start()

    def _relay(self):
        while True:
            try:
                cmd = self._conn.recv()  # sleeps in the kernel until the child sends one
            except (EOFError, OSError):
                return
            self.received += 1
            self._q.put(cmd)

    def poll(self):
        try:
            cmd = self._q.get_nowait()
        except queue.Empty:
            return None
        self._consumed.value += 1
        return cmd

    def pending(self) -> int:
        return self._q.qsize()

    def stats(self) -> dict:
        return {"enabled": True, "received": self.received, "pending": self.pending()}

    def join(self, timeout=5.0):
        self._th.join(timeout)


def _child_main(spec, ctrl, cmd_conn, consumed):
    """The telemetry process: attach, publish, answer control requests until told to stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def _term(*_):
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, _term)
    ring = events = th = None
    try:
        if spec["cpus"]:
            os.sched_setaffinity(0, spec["cpus"])  # before Zenoh starts its threads: they inherit it
        ring = ShmRing.attach(**spec["ring"])
        events = ShmEventQueue.attach(**spec["events"])
        commands = None
        if spec["command_rig"] is not None:
            rig = spec["command_rig"]
            commands = CommandChannel(
                enabled=True, dof=rig.dof, trajectory_validator=lambda t, q: validate_trajectory(rig, t, q)
            )
            commands._queue = _ForwardQueue(cmd_conn, consumed, COMMAND_QUEUE)
        th = TelemetryThread(
            ring,
            spec["rig_name"],
            spec["session_cfg"],
            spec["rates"],
            events=events,
            config=spec["config"],
            state_names=spec["state_names"],
            commands=commands,
        )
        th.start()  # opens the session: errors go to the parent
        ctrl.send(("ready", {"schema_id": th.schema_id, "pid": os.getpid()}))
    except BaseException as exc:  # noqa: BLE001 - reported to the parent's start()
        try:
            ctrl.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=8)}"))
        except Exception:  # noqa: BLE001
            pass
        if th is not None:
            th.stop()
        return
    try:
        while True:
            try:
                if not ctrl.poll(0.5):
                    continue
                req = ctrl.recv()
            except (EOFError, OSError):
                break  # the parent is gone
            op = req[0]
            if op == "counters":
                ctrl.send(("ok", _counters(th)))
            elif op == "wait":
                ctrl.send(("ok", th.wait_for_subscribers(req[1], req[2])))
            elif op == "stop":
                break
            else:
                ctrl.send(("error", f"unknown request {op!r}"))
    except SystemExit:
        pass
    finally:
        th.stop()
        try:
            ctrl.send(("stopped", _counters(th)))
        except Exception:  # noqa: BLE001
            pass
        ring.close()
        events.close()


def _counters(th) -> dict:
    c = th.counters()
    c["error"] = None if th.error is None else f"{type(th.error).__name__}: {th.error}"
    c["alive"] = th.is_alive()
    if th.commands.enabled:
        c["commands"] = th.commands.stats()
    return c


class TelemetryProcess:
    """Publish the loop's samples from a child process; the loop writes ``ring`` / ``events`` (shared memory).

    ``dtype``/``capacity``: the sample ring. ``session_cfg``, ``rates``, ``config``, ``state_names``: as for
    :class:`~cdpr_rt.telemetry.publisher.TelemetryThread`. ``command_rig``: a :class:`cdpr_rt.config.Rig` to
    enable the command channel (the child validates trajectories against it); then ``commands`` is the
    :class:`CommandRelay` the runtime polls. ``cpus``: cores for the child (and its Zenoh threads); None keeps
    the affinity of the thread that calls start().
    """

    def __init__(
        self,
        dtype,
        capacity: int,
        rig_name: str,
        session_cfg=None,
        rates: dict | None = None,
        *,
        config: dict | None = None,
        state_names=wire.DEFAULT_STATE_NAMES,
        command_rig=None,
        cpus=None,
        events_maxlen: int = 256,
        start_timeout: float = 60.0,
    ):
        self.rig = wire.validate_rig_name(rig_name)
        self.cpus = sorted(int(c) for c in cpus) if cpus else None
        self.start_timeout = start_timeout
        self._spec = {
            "rig_name": self.rig,
            "session_cfg": session_cfg,
            "rates": rates,
            "config": config or {},
            "state_names": list(state_names),
            "command_rig": command_rig,
            "cpus": self.cpus,
        }
        self._dtype, self._capacity, self._events_maxlen = dtype, capacity, events_maxlen
        self.ring = None
        self.events = None
        self.commands = None
        self.proc = None
        self.schema_id = wire.build_schema(dtype, self.rig, state_names)["schema_id"]
        self.error = None
        self._ctrl = None
        self._lock = threading.Lock()
        self._final = None
        self._stopped = False

    @property
    def pid(self):
        return self.proc.pid if self.proc is not None else None

    # ---- lifecycle -----------------------------------------------------------------------------------------
    def start(self):
        ctx = mp.get_context("spawn")
        try:
            self.ring = ShmRing(self._dtype, self._capacity)
            self.events = ShmEventQueue(self._events_maxlen)
            spec = dict(
                self._spec, ring=self.ring.spec(), events={"name": self.events.ring.name, "maxlen": self.events.maxlen}
            )
            self._ctrl, child_ctrl = ctx.Pipe()
            cmd_r, cmd_w = ctx.Pipe(duplex=False)
            consumed = ctx.RawValue("Q", 0)
            self.proc = ctx.Process(
                target=_child_main, args=(spec, child_ctrl, cmd_w, consumed), name=f"telemetry-{self.rig}", daemon=True
            )
            self.proc.start()
            child_ctrl.close()
            cmd_w.close()  # so the relay sees end-of-file when the child exits
            if self._spec["command_rig"] is not None:
                self.commands = CommandRelay(cmd_r, consumed)
            else:
                cmd_r.close()
            deadline = time.monotonic() + self.start_timeout
            while not self._ctrl.poll(0.1):
                if not self.proc.is_alive():
                    raise RuntimeError(f"telemetry process exited with code {self.proc.exitcode} during start-up")
                if time.monotonic() > deadline:
                    raise RuntimeError(f"telemetry process did not open its session within {self.start_timeout} s")
            try:
                kind, info = self._ctrl.recv()
            except EOFError:
                self.proc.join(5)
                raise RuntimeError(
                    f"telemetry process exited with code {self.proc.exitcode} during start-up "
                    "(is the main module guarded by `if __name__ == '__main__':`?)"
                ) from None
            if kind != "ready":
                first, _, detail = str(info).partition("\n")
                err = TelemetryError(f"telemetry process failed to start: {first}")
                err.detail = detail  # the child's traceback
                raise err
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self, timeout: float = 10.0):
        """Drain, publish telemetry_end, end the child (by PID if it does not exit), unlink the shared memory."""
        if self._stopped:
            return
        self._stopped = True
        try:
            p = self.proc
            if p is not None and p.is_alive() and self._ctrl is not None:
                try:
                    with self._lock:
                        self._ctrl.send(("stop",))
                        end = time.monotonic() + timeout
                        while time.monotonic() < end and p.is_alive() and not self._ctrl.poll(0.1):
                            pass
                        if self._ctrl.poll(0):
                            kind, c = self._ctrl.recv()
                            if kind == "stopped":
                                self._final = c
                except (EOFError, OSError):
                    pass
            if p is not None and p.pid is not None:  # pid is None if it never started
                p.join(timeout)
                if p.is_alive():
                    os.kill(p.pid, signal.SIGTERM)
                    p.join(5)
                if p.is_alive():
                    os.kill(p.pid, signal.SIGKILL)
                    p.join(5)
            if self._final is not None and self._final.get("error"):
                self.error = RuntimeError(self._final["error"])
        finally:
            if self._ctrl is not None:
                self._ctrl.close()
            if self.commands is not None:
                self.commands.join(5)
            for shm in (self.ring, self.events):
                if shm is not None:
                    shm.unlink()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # ---- requests (not from the loop's thread) -------------------------------------------------------------
    def _request(self, msg, timeout):
        with self._lock:
            if self._stopped or self._ctrl is None:
                raise RuntimeError("telemetry process stopped")
            self._ctrl.send(msg)
            if not self._ctrl.poll(timeout):
                raise RuntimeError(f"telemetry process did not answer {msg[0]!r} within {timeout} s")
            kind, body = self._ctrl.recv()
        if kind != "ok":
            raise RuntimeError(f"telemetry process: {body}")
        return body

    def counters(self) -> dict:
        """The child's publisher counters (the final ones after stop()); ``{"error": ...}`` if it is gone."""
        if self._stopped:
            if self._final is not None:
                return dict(self._final)
            raise RuntimeError("telemetry process stopped without reporting its counters")
        try:
            c = self._request(("counters",), 10.0)
        except (RuntimeError, OSError, EOFError) as exc:  # the child died: say so, do not fail the caller
            code = self.proc.exitcode if self.proc is not None else None
            self.error = RuntimeError(f"telemetry process unreachable (exit code {code}): {exc}")
            return {"error": str(self.error), "alive": self.is_alive()}
        if c.get("error"):
            self.error = RuntimeError(c["error"])
        return c

    def wait_for_subscribers(self, timeout: float = 10.0, key: str = "state") -> bool:
        if key not in ("state", "stats", "events"):
            raise ValueError(f"key must be state, stats or events, got {key!r}")
        return bool(self._request(("wait", timeout, key), timeout + 10.0))

    def is_alive(self) -> bool:
        return self.proc is not None and self.proc.is_alive()
