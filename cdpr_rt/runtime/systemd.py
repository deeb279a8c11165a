"""The controller as a systemd ``Type=notify`` daemon (``cdpr-rt service``, cdpr_rt.cli.service).

- sd_notify without dependencies: one AF_UNIX datagram per message to ``$NOTIFY_SOCKET`` (``@`` = abstract).
- READY=1 once, after the runtime is configured; STATUS= on every state change; STOPPING=1 on SIGTERM/SIGINT.
- WATCHDOG=1 every WATCHDOG_USEC/2, but only while the loop's heartbeat counter advances: a stalled loop stops
  the pings and systemd kills and restarts the service (WatchdogSec=).
- Logs go to stderr with ``<N>`` syslog priority prefixes (journald reads them) and a rate limiter.

Exit codes: 0 graceful stop; 1 runtime error / stop timeout; 2 bad configuration (rig file, factory);
3 supervisor fault (the unit sets RestartPreventExitStatus=3 so a fault is not retried blindly).

The runtime is any object made by ``runtime_factory(rig_cfg)`` with ``configure()``, ``start()``,
``request_stop()`` (graceful: hold, ramp down, disable), ``wait(timeout) -> bool`` (True once finished),
a ``heartbeat`` int the loop increments every cycle and a ``state`` str.
"""

from __future__ import annotations

import importlib
import logging
import os
import signal
import socket
import sys
import threading
import time
import tomllib
from typing import Protocol

from cdpr_rt.config import ConfigError, read_rig_dict

log = logging.getLogger("cdpr_rt.runtime.systemd")

EXIT_OK, EXIT_ERROR, EXIT_CONFIG, EXIT_FAULT = 0, 1, 2, 3


class Runtime(Protocol):
    heartbeat: int
    state: str

    def configure(self) -> None: ...
    def start(self) -> None: ...
    def request_stop(self) -> None: ...
    def wait(self, timeout: float | None) -> bool: ...


# ---- sd_notify ---------------------------------------------------------------------------------------------
class Notifier:
    """sd_notify(3) client. A no-op when ``$NOTIFY_SOCKET`` is unset (running outside systemd)."""

    def __init__(self, socket_path: str | None = None):
        path = socket_path if socket_path is not None else os.environ.get("NOTIFY_SOCKET")
        self.path = path or None
        self._addr = None
        self._sock = None
        self._lock = threading.Lock()
        self.sent = 0
        self.errors = 0
        self._ready_sent = False
        if self.path:
            if self.path.startswith("@"):
                self._addr = "\0" + self.path[1:]
            elif self.path.startswith("/"):
                self._addr = self.path
            else:
                log.warning("NOTIFY_SOCKET=%r is neither a path nor @abstract; notifications disabled", self.path)
                self.path = None

    @property
    def enabled(self) -> bool:
        return self._addr is not None

    def notify(self, *assignments: str) -> bool:
        if not self.enabled:
            return False
        msg = "\n".join(assignments).encode()
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.sendto(msg, self._addr)
                self.sent += 1
                return True
            except OSError as exc:
                self.errors += 1
                log.warning("sd_notify %s failed: %s", assignments[0] if assignments else "", exc)
                return False

    def ready(self) -> bool:
        """READY=1, sent at most once."""
        if self._ready_sent:
            return False
        self._ready_sent = True
        return self.notify("READY=1", f"MAINPID={os.getpid()}")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def status(self, text: str) -> bool:
        return self.notify("STATUS=" + str(text).replace("\n", " "))

    def close(self):
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None


def watchdog_interval(env=None) -> float | None:
    """Ping period in seconds (half of WATCHDOG_USEC), or None if the watchdog is off or meant for another PID."""
    env = os.environ if env is None else env
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid and pid.strip() != str(os.getpid()):
        return None
    try:
        v = int(usec)
    except ValueError:
        log.warning("WATCHDOG_USEC=%r is not an integer; watchdog pings disabled", usec)
        return None
    return v / 2e6 if v > 0 else None


class WatchdogPinger:
    """Sends WATCHDOG=1 every ``interval`` s while ``source.heartbeat`` advances between two checks."""

    def __init__(self, notifier: Notifier, source, interval: float | None = None):
        self.notifier = notifier
        self.source = source
        self.interval = interval if interval is not None else watchdog_interval()
        self._last = None
        self._stop = threading.Event()
        self._thread = None
        self.pings = 0
        self.stalls = 0

    def tick(self) -> bool:
        """One check; returns True if a ping was sent."""
        hb = getattr(self.source, "heartbeat", None)
        if hb is None:
            self.stalls += 1
            return False
        advanced = self._last is not None and hb != self._last
        first = self._last is None
        self._last = hb
        if advanced:
            self.pings += 1
            self.notifier.watchdog()
            return True
        if not first:
            self.stalls += 1
            log.error("loop heartbeat stalled at %d: withholding WATCHDOG=1", hb)
        return False

    def start(self):
        if not self.interval:
            return False
        self._thread = threading.Thread(target=self._run, name="watchdog", daemon=True)
        self._thread.start()
        return True

    def _run(self):
        self.tick()  # baseline
        while not self._stop.wait(self.interval):
            self.tick()

    def stop(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2 * (self.interval or 0) + 1)


# ---- logging -------------------------------------------------------------------------------------------------
_PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6, logging.DEBUG: 7}


class JournalFormatter(logging.Formatter):
    """``<prio>logger: message`` — journald strips the prefix and stores the priority; no timestamp needed."""

    def format(self, record):
        prio = _PRIORITY.get(record.levelno, 6 if record.levelno < logging.WARNING else 3)
        text = super().format(record).replace("\n", "\n    ")
        return f"<{prio}>{record.name}: {text}"


class RateLimitFilter(logging.Filter):
    """Let at most ``burst`` identical messages (same logger, level and text) through per ``interval`` s.

    When a suppressed message is next allowed, it carries "(N similar messages suppressed)"; :meth:`flush`
    reports counts still pending (call at shutdown).
    """

    def __init__(self, burst: int = 5, interval: float = 10.0, clock=time.monotonic, max_keys: int = 1024):
        super().__init__()
        self.burst = burst
        self.interval = interval
        self.clock = clock
        self.max_keys = max_keys
        self._state: dict = {}  # key -> [window_start, count_in_window, suppressed]
        self.suppressed_total = 0

    def filter(self, record) -> bool:
        if getattr(record, "_ratelimit_report", False):
            return True
        key = (record.name, record.levelno, record.getMessage())
        now = self.clock()
        st = self._state.get(key)
        if st is None:
            if len(self._state) >= self.max_keys:
                self._state.clear()
            st = self._state[key] = [now, 0, 0]
        if now - st[0] >= self.interval:
            st[0], st[1] = now, 0
        st[1] += 1
        if st[1] > self.burst:
            st[2] += 1
            self.suppressed_total += 1
            return False
        if st[2]:
            record.msg = f"{record.getMessage()} ({st[2]} similar messages suppressed)"
            record.args = None
            st[2] = 0
        return True

    def flush(self, logger: logging.Logger | None = None):
        logger = logger or log
        for (_name, level, text), st in list(self._state.items()):
            if st[2]:
                logger.log(level, "%s (%d similar messages suppressed)", text, st[2], extra={"_ratelimit_report": True})
                st[2] = 0


def setup_logging(level=logging.INFO, stream=None, burst: int = 5, interval: float = 10.0) -> RateLimitFilter:
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(JournalFormatter("%(message)s"))
    flt = RateLimitFilter(burst, interval)
    handler.addFilter(flt)
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_cdpr_rt", False):
            root.removeHandler(h)
    handler._cdpr_rt = True
    root.addHandler(handler)
    root.setLevel(level)
    return flt


# ---- signals and the service -------------------------------------------------------------------------------
def install_signal_handlers(stop: threading.Event):
    """SIGTERM and SIGINT alike set ``stop`` (the graceful stop); every signal's time is kept in
    ``stop.signal_times``, so that a second one within FAST_STOP_WITHIN s asks for the fast stop."""
    stop.signal_times = []

    def handler(signum, frame):
        stop.signal_times.append(time.monotonic())
        stop.set()

    old = {}
    for sig in (signal.SIGTERM, signal.SIGINT):
        old[sig] = signal.signal(sig, handler)
    return old


def load_factory(spec: str):
    """The runtime factory named by ``spec`` ("module:callable", ``cdpr-rt service --runtime``): a plug-in
    resolved by name, the one import of this module made at run time."""
    mod, sep, attr = spec.partition(":")
    if not sep or not mod or not attr:
        raise ValueError(f"runtime factory must be 'module:callable', got {spec!r}")
    obj = importlib.import_module(mod)
    for part in attr.split("."):
        obj = getattr(obj, part)
    if not callable(obj):
        raise ValueError(f"{spec} is not callable")
    return obj


def read_service_rig(path) -> dict:
    """The rig file as a dict for the runtime factory (with `extends` merged, cdpr_rt.config.read_rig_dict); its
    path under ``__source__``. A file that cannot be read or refused is an OSError (exit code 2)."""
    try:
        d = read_rig_dict(path)
    except ConfigError as exc:
        raise OSError(str(exc)) from None
    d["__source__"] = str(path)
    return d


def run_service(
    rig_path,
    runtime_factory,
    *,
    notifier: Notifier | None = None,
    stop_event=None,
    stop_timeout: float = 10.0,
    poll: float = 0.1,
    watchdog_interval_s: float | None = None,
) -> int:
    """Configure, report READY, run until the runtime finishes or a stop signal arrives; returns an exit code."""
    notifier = notifier or Notifier()
    stop = stop_event or threading.Event()
    try:
        rig_cfg = read_service_rig(rig_path)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        log.error("cannot read rig file %s: %s", rig_path, exc)
        notifier.status(f"bad rig file: {exc}")
        return EXIT_CONFIG
    rig_name = (rig_cfg.get("rig") or {}).get("name", "?") if isinstance(rig_cfg.get("rig"), dict) else "?"
    notifier.status(f"configuring rig {rig_name}")
    try:
        runtime = runtime_factory(rig_cfg)
        runtime.configure()
    except (ValueError, KeyError, TypeError) as exc:
        log.error("configuration of rig %s failed: %s", rig_name, exc)
        notifier.status(f"configuration failed: {exc}")
        return EXIT_CONFIG
    except Exception as exc:  # noqa: BLE001
        log.exception("configuration of rig %s failed: %s", rig_name, exc)
        notifier.status(f"configuration failed: {exc}")
        return EXIT_ERROR
    notifier.ready()
    notifier.status(f"rig {rig_name}: {getattr(runtime, 'state', 'configured')}")
    log.info("rig %s configured", rig_name)
    pinger = WatchdogPinger(notifier, runtime, watchdog_interval_s)
    rc = EXIT_OK
    try:
        if stop.is_set():
            raise _StopBeforeStart
        runtime.start()
        if pinger.start():
            log.info("watchdog pings every %.3f s while the loop heartbeat advances", pinger.interval)
        last_state = None
        finished = False
        while not stop.is_set():
            finished = runtime.wait(poll)
            st = getattr(runtime, "state", None)
            if st != last_state:
                notifier.status(f"rig {rig_name}: {st}")
                log.info("runtime state %s", st)
                last_state = st
            if finished:
                break
        if not finished:
            log.info("stop requested: holding, ramping down, disabling drives")
            notifier.stopping()
            notifier.status(f"rig {rig_name}: stopping")
            runtime.request_stop()
            if not _wait_stopped(runtime, stop, stop_timeout):
                log.error("runtime did not stop within %.1f s", stop_timeout)
                rc = EXIT_ERROR
        else:
            notifier.stopping()
        if rc == EXIT_OK and getattr(runtime, "state", None) == "fault":
            log.error("runtime ended in fault")
            rc = EXIT_FAULT
    except _StopBeforeStart:
        notifier.stopping()
    except Exception as exc:  # noqa: BLE001
        log.exception("runtime failed: %s", exc)
        notifier.stopping()
        try:
            runtime.request_stop()
            runtime.wait(stop_timeout)
        except Exception:  # noqa: BLE001
            pass
        rc = EXIT_ERROR
    finally:
        pinger.stop()
    notifier.status(f"rig {rig_name}: exited ({rc})")
    return rc


class _StopBeforeStart(Exception):
    pass


FAST_STOP_WITHIN = 1.0  # s: a second SIGINT/SIGTERM this soon after the first skips the ramp


def _wait_stopped(runtime, stop, timeout: float, poll: float = 0.05) -> bool:
    """Wait for the graceful stop; a second stop signal within FAST_STOP_WITHIN s of the first asks the runtime
    for the fast stop (no hold, no ramp, the drives still disabled) where it has one."""
    deadline = time.monotonic() + timeout
    fast_sent = False
    while True:
        if runtime.wait(min(poll, max(0.0, deadline - time.monotonic()))):
            return True
        times = getattr(stop, "signal_times", [])
        if not fast_sent and len(times) >= 2 and times[1] - times[0] <= FAST_STOP_WITHIN:
            fast = getattr(runtime, "request_fast_stop", None)
            if fast is not None:
                log.info("second stop signal: skipping the ramp, disabling the drives")
                fast()
            fast_sent = True
        if time.monotonic() >= deadline:
            return False
