"""Service: sd_notify against a fake NOTIFY_SOCKET, heartbeat-gated watchdog, signals, logging, the unit file.

The fake runtime below is also used by the subprocess tests (``--runtime test_service:FakeRuntime`` with
this directory on PYTHONPATH).
"""

import configparser
import logging
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from cdpr_rt.runtime import systemd as svc

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "config" / "systemd" / "cdpr-rt.service"


class FakeRuntime:
    """Protocol stand-in: a heartbeat thread; [fake] in the rig dict tunes it; SIGUSR1 stalls the heartbeat."""

    def __init__(self, rig_cfg):
        f = rig_cfg.get("fake", {})
        self.cfg = f
        self.heartbeat = 0
        self.state = "init"
        self.calls = []
        self._stall = threading.Event()
        self._stop = threading.Event()
        self._done = threading.Event()
        self._thread = None
        if f.get("stall_on_usr1") and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGUSR1, lambda *a: self._stall.set())

    def configure(self):
        self.calls.append("configure")
        if self.cfg.get("fail_configure"):
            raise ValueError("[geometry] anchors: expected 4 rows")
        self.state = "configured"

    def start(self):
        self.calls.append("start")
        self.state = "running"
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self):
        n_end = self.cfg.get("finish_after_beats")
        while not self._stop.is_set():
            if not self._stall.is_set():
                self.heartbeat += 1
            if n_end and self.heartbeat >= n_end:
                self.state = self.cfg.get("end_state", "stopped")
                self._done.set()
                return
            time.sleep(0.002)
        if self.cfg.get("never_stops"):
            return
        self.state = "stopped"
        self._done.set()

    def request_stop(self):
        self.calls.append("request_stop")
        self.state = "stopping"
        self._stop.set()

    def wait(self, timeout):
        return self._done.wait(timeout)

    def stall(self):
        self._stall.set()


# ---- helpers ----------------------------------------------------------------------------------------------------
class NotifySocket:
    """A bound AF_UNIX datagram socket standing in for systemd's notify socket."""

    def __init__(self, abstract=False):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        if abstract:
            name = f"cdpr-rt-test-{os.getpid()}-{id(self)}"
            self.sock.bind("\0" + name)
            self.env = "@" + name
            self._dir = None
        else:
            self._dir = tempfile.mkdtemp(prefix="sdn", dir="/tmp")  # short: sun_path is 108 bytes
            path = os.path.join(self._dir, "notify")
            self.sock.bind(path)
            self.env = path
        self.messages = []

    def recv(self, timeout=30.0):
        self.sock.settimeout(timeout)
        msg = self.sock.recv(4096).decode()
        self.messages.append(msg)
        return msg

    def drain(self):
        self.sock.setblocking(False)
        try:
            while True:
                self.messages.append(self.sock.recv(4096).decode())
        except BlockingIOError:
            pass
        return self.messages

    def wait_for(self, pred, timeout=30.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                m = self.recv(max(0.01, end - time.monotonic()))
            except TimeoutError:
                break
            if pred(m):
                return m
        raise AssertionError(f"no matching notify message; got {self.messages}")

    def count(self, line):
        return sum(line in m.split("\n") for m in self.messages)

    def close(self):
        self.sock.close()
        if self._dir:
            shutil.rmtree(self._dir, ignore_errors=True)


@pytest.fixture
def nsock():
    made = []

    def make(abstract=False):
        s = NotifySocket(abstract)
        made.append(s)
        return s

    try:
        yield make
    finally:
        for s in made:
            s.close()


# ---- sd_notify ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("abstract", [False, True])
def test_notifier_sends_datagrams(nsock, abstract):
    s = nsock(abstract)
    n = svc.Notifier(s.env)
    assert n.enabled
    assert n.ready() and not n.ready()  # READY=1 only once
    n.status("running\nline2")
    n.watchdog()
    n.stopping()
    n.close()
    msgs = [s.recv(2) for _ in range(4)]
    assert msgs[0] == f"READY=1\nMAINPID={os.getpid()}"
    assert msgs[1:] == ["STATUS=running line2", "WATCHDOG=1", "STOPPING=1"]
    s.drain()
    assert s.count("READY=1") == 1


def test_notifier_without_socket_is_noop(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = svc.Notifier()
    assert not n.enabled and n.ready() is False and n.watchdog() is False
    assert not svc.Notifier("relative/path").enabled


def test_notifier_survives_missing_socket():
    n = svc.Notifier("/tmp/does-not-exist-cdpr-rt.sock")
    assert n.watchdog() is False and n.errors == 1


def test_watchdog_interval_env():
    pid = str(os.getpid())
    assert svc.watchdog_interval({"WATCHDOG_USEC": "2000000"}) == 1.0
    assert svc.watchdog_interval({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": pid}) == 1.0
    assert svc.watchdog_interval({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}) is None
    assert svc.watchdog_interval({"WATCHDOG_USEC": "x"}) is None
    assert svc.watchdog_interval({"WATCHDOG_USEC": "0"}) is None
    assert svc.watchdog_interval({}) is None


class HB:
    heartbeat = 0


def test_pinger_pings_only_when_heartbeat_advances(nsock):
    s = nsock()
    hb = HB()
    p = svc.WatchdogPinger(svc.Notifier(s.env), hb, interval=1.0)
    assert p.tick() is False  # baseline
    hb.heartbeat += 5
    assert p.tick() is True
    assert p.tick() is False and p.stalls == 1  # stalled
    assert p.tick() is False and p.stalls == 2
    hb.heartbeat += 1
    assert p.tick() is True
    s.drain()
    assert s.messages == ["WATCHDOG=1", "WATCHDOG=1"] and p.pings == 2


def test_pinger_thread_stops_pinging_on_stall(nsock):
    s = nsock()
    hb = HB()
    stop = threading.Event()
    stalled = threading.Event()

    def loop():
        while not stop.is_set():
            if not stalled.is_set():
                hb.heartbeat += 1
            time.sleep(0.001)

    th = threading.Thread(target=loop)
    th.start()
    p = svc.WatchdogPinger(svc.Notifier(s.env), hb, interval=0.02)
    p.start()
    try:
        s.wait_for(lambda m: m == "WATCHDOG=1")
        s.wait_for(lambda m: m == "WATCHDOG=1")
        stalled.set()
        # wait for 2 stalled checks after the stall, then for 3 more: no ping may appear in between (counted
        # from the stall: a loaded machine may have held the loop thread past a check before it)
        s0 = p.stalls
        end = time.monotonic() + 30
        while p.stalls < s0 + 2 and time.monotonic() < end:
            time.sleep(0.005)
        before = len(s.drain())
        while p.stalls < s0 + 5 and time.monotonic() < end:
            time.sleep(0.005)
        after = len(s.drain())
        assert p.stalls >= s0 + 5 and after == before
        stalled.clear()  # loop recovers -> pings resume
        s.wait_for(lambda m: m == "WATCHDOG=1")
    finally:
        p.stop()
        stop.set()
        th.join(5)


# ---- logging ---------------------------------------------------------------------------------------------------
def test_rate_limit_filter_and_journal_format():
    import io

    now = [0.0]
    stream = io.StringIO()
    h = logging.StreamHandler(stream)
    h.setFormatter(svc.JournalFormatter("%(message)s"))
    flt = svc.RateLimitFilter(burst=3, interval=10.0, clock=lambda: now[0])
    h.addFilter(flt)
    lg = logging.getLogger("cdpr_rt.test.ratelimit")
    lg.propagate = False
    lg.addHandler(h)
    lg.setLevel(logging.DEBUG)
    try:
        for _ in range(10):
            lg.error("bus-off on %s", "can0")
        lg.warning("other message")
        now[0] = 11.0
        lg.error("bus-off on %s", "can0")
        for _ in range(5):
            lg.info("tick")
        flt.flush(lg)
    finally:
        lg.removeHandler(h)
    lines = stream.getvalue().splitlines()
    assert lines[:3] == ["<3>cdpr_rt.test.ratelimit: bus-off on can0"] * 3
    assert lines[3] == "<4>cdpr_rt.test.ratelimit: other message"
    assert lines[4] == "<3>cdpr_rt.test.ratelimit: bus-off on can0 (7 similar messages suppressed)"
    assert lines[5:8] == ["<6>cdpr_rt.test.ratelimit: tick"] * 3
    assert lines[8] == "<6>cdpr_rt.test.ratelimit: tick (2 similar messages suppressed)"
    assert len(lines) == 9 and flt.suppressed_total == 9


# ---- run_service in-process ------------------------------------------------------------------------------------
def _rig(tmp_path, fake: str = "") -> Path:
    p = tmp_path / "rig.toml"
    p.write_text('[rig]\nname = "fake4"\ndof = 3\n\n[fake]\n' + fake)
    return p


def test_run_service_graceful_stop(nsock, tmp_path):
    s = nsock()
    made = []

    def factory(cfg):
        assert cfg["rig"]["name"] == "fake4"
        made.append(FakeRuntime(cfg))
        return made[-1]

    stop = threading.Event()
    result = []
    th = threading.Thread(
        target=lambda: result.append(
            svc.run_service(_rig(tmp_path), factory, notifier=svc.Notifier(s.env), stop_event=stop)
        )
    )
    th.start()
    try:
        s.wait_for(lambda m: m.startswith("READY=1"))
        end = time.monotonic() + 30
        while not (made and made[0].heartbeat > 10) and time.monotonic() < end:
            time.sleep(0.01)
        stop.set()
        th.join(30)
    finally:
        stop.set()
        th.join(30)
    assert result == [0]
    assert made[0].calls == ["configure", "start", "request_stop"] and made[0].state == "stopped"
    s.drain()
    assert s.count("READY=1") == 1 and s.count("STOPPING=1") == 1
    kinds = [m.split("=")[0] for m in s.messages]
    assert kinds.index("READY") < kinds.index("STOPPING")


@pytest.mark.parametrize(
    "fake, rc, ready",
    [
        ("fail_configure = true\n", svc.EXIT_CONFIG, 0),
        ('finish_after_beats = 20\nend_state = "fault"\n', svc.EXIT_FAULT, 1),
        ("finish_after_beats = 20\n", svc.EXIT_OK, 1),
    ],
)
def test_run_service_exit_codes(nsock, tmp_path, fake, rc, ready):
    s = nsock()
    got = svc.run_service(_rig(tmp_path, fake), FakeRuntime, notifier=svc.Notifier(s.env))
    s.drain()
    assert got == rc and s.count("READY=1") == ready


def test_run_service_stop_timeout_and_bad_rig(nsock, tmp_path):
    stop = threading.Event()
    stop.set()  # stop requested right after READY
    rt = []

    def factory(cfg):
        rt.append(FakeRuntime(cfg))
        return rt[-1]

    # stop requested before start: runtime never started, clean exit
    assert svc.run_service(_rig(tmp_path), factory, stop_event=stop) == 0 and rt[0].calls == ["configure"]
    assert svc.run_service(tmp_path / "missing.toml", FakeRuntime) == svc.EXIT_CONFIG
    (tmp_path / "bad.toml").write_text("[rig\n")
    assert svc.run_service(tmp_path / "bad.toml", FakeRuntime) == svc.EXIT_CONFIG

    stop2 = threading.Event()
    res = []
    th = threading.Thread(
        target=lambda: res.append(
            svc.run_service(_rig(tmp_path, "never_stops = true\n"), factory, stop_event=stop2, stop_timeout=0.2)
        )
    )
    th.start()
    try:
        end = time.monotonic() + 30
        while not (len(rt) == 2 and rt[1].heartbeat > 0) and time.monotonic() < end:
            time.sleep(0.01)
    finally:
        stop2.set()
        th.join(30)
    assert res == [svc.EXIT_ERROR]


def test_load_factory_errors():
    assert svc.load_factory("test_service:FakeRuntime") is FakeRuntime
    for bad in ("nocolon", "os:path.nonexistent_xyz", ":x"):
        with pytest.raises((ValueError, AttributeError, ImportError)):
            svc.load_factory(bad)


# ---- the service as a process ----------------------------------------------------------------------------------
def _start_service(rig, env_extra, procs):
    env = dict(os.environ)
    env.update(env_extra)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "tests"), str(ROOT), env.get("PYTHONPATH", "")])
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cdpr_rt.cli",
            "service",
            "--rig",
            str(rig),
            "--runtime",
            "test_service:FakeRuntime",
            "--stop-timeout",
            "5",
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    procs.append(p)
    return p


@pytest.fixture
def procs():
    ps = []
    try:
        yield ps
    finally:
        for p in ps:
            if p.poll() is None:
                os.kill(p.pid, signal.SIGKILL)
                p.wait(10)


def test_service_process_ready_watchdog_sigterm(nsock, tmp_path, procs):
    s = nsock()
    p = _start_service(_rig(tmp_path), {"NOTIFY_SOCKET": s.env, "WATCHDOG_USEC": "100000"}, procs)
    s.wait_for(lambda m: m.startswith("READY=1"))
    s.wait_for(lambda m: m == "WATCHDOG=1")
    s.wait_for(lambda m: m == "WATCHDOG=1")
    os.kill(p.pid, signal.SIGTERM)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    s.drain()
    assert s.count("READY=1") == 1 and s.count("STOPPING=1") == 1
    assert any(m == f"READY=1\nMAINPID={p.pid}" for m in s.messages)
    assert s.messages.index("STOPPING=1") > [i for i, m in enumerate(s.messages) if m.startswith("READY")][0]
    assert "<6>cdpr_rt.runtime.systemd: stop requested" in err
    assert all(re.match(r"^(<\d>|    )", line) for line in err.splitlines()), err


def test_service_process_stalled_heartbeat_stops_watchdog(nsock, tmp_path, procs):
    s = nsock()
    p = _start_service(
        _rig(tmp_path, "stall_on_usr1 = true\n"), {"NOTIFY_SOCKET": s.env, "WATCHDOG_USEC": "60000"}, procs
    )
    s.wait_for(lambda m: m.startswith("READY=1"))
    s.wait_for(lambda m: m == "WATCHDOG=1")
    os.kill(p.pid, signal.SIGUSR1)  # the fake loop stops incrementing its heartbeat
    stalls = []
    lines_seen = threading.Condition()

    def read_err():
        for line in p.stderr:
            with lines_seen:
                m = re.search(r"heartbeat stalled at (\d+)", line)
                if m:
                    stalls.append(int(m.group(1)))
                lines_seen.notify_all()

    th = threading.Thread(target=read_err, daemon=True)
    th.start()

    def stuck():
        # stalled checks in a row at the same heartbeat: the stall of SIGUSR1 (a loaded machine may delay the
        # fake loop past a check before it, at a smaller heartbeat that then advances again)
        n = 0
        for v in reversed(stalls):
            if v != stalls[-1]:
                break
            n += 1
        return n

    def wait_stalls(n):
        with lines_seen:
            assert lines_seen.wait_for(lambda: stuck() >= n, timeout=30), stalls

    wait_stalls(2)
    before = s.drain().count("WATCHDOG=1")
    wait_stalls(5)  # three more watchdog periods without a ping
    after = s.drain().count("WATCHDOG=1")
    assert before >= 1 and after == before
    os.kill(p.pid, signal.SIGTERM)
    p.wait(30)
    th.join(10)
    assert p.returncode == 0
    s.drain()
    assert s.count("STOPPING=1") == 1 and s.count("READY=1") == 1


# ---- unit file -------------------------------------------------------------------------------------------------
def _unit():
    cp = configparser.ConfigParser(strict=True, interpolation=None, delimiters=("=",))
    cp.optionxform = str
    cp.read_string(UNIT.read_text())
    return cp


def test_unit_file_settings():
    u = _unit()["Service"]
    assert u["Type"] == "notify" and u["Restart"] == "on-failure" and u["KillSignal"] == "SIGTERM"
    assert u["ExecStart"] == "/opt/cdpr-rt/.venv/bin/cdpr-rt service --rig /etc/cdpr-rt/rig.toml --stop-timeout 8"
    assert u["CPUSchedulingPolicy"] == "fifo" and 1 <= int(u["CPUSchedulingPriority"]) <= 99
    assert int(u["LimitRTPRIO"]) >= int(u["CPUSchedulingPriority"]) and u["LimitMEMLOCK"] == "infinity"
    for k in ("NoNewPrivileges", "ProtectHome", "PrivateTmp"):
        assert u[k] == "yes"
    assert u["ProtectSystem"] == "strict"
    assert "RestrictRealtime" not in u
    fams = u["RestrictAddressFamilies"].split()
    assert {"AF_CAN", "AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK"} <= set(fams)
    assert u["WatchdogSec"] and u["TimeoutStopSec"]
    # the graceful stop must fit in TimeoutStopSec
    assert 8 < float(u["TimeoutStopSec"].rstrip("s"))
    assert set(u["RestartPreventExitStatus"].split()) == {str(svc.EXIT_CONFIG), str(svc.EXIT_FAULT)}


def _verify(unit_text, tmp_path):
    root = tmp_path / "root"
    sysdir = None
    for cand in ("/usr/lib/systemd/system", "/lib/systemd/system"):
        if Path(cand).is_dir():
            sysdir = cand
            break
    assert sysdir, "no system unit directory to copy"
    shutil.copytree(sysdir, root / sysdir.lstrip("/"), symlinks=True)
    (root / "etc/systemd/system").mkdir(parents=True)
    (root / "etc/systemd/system/cdpr-rt.service").write_text(unit_text)
    exe = root / "opt/cdpr-rt/.venv/bin/cdpr-rt"
    exe.parent.mkdir(parents=True)
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    r = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", "--generators=no", f"--root={root}", "cdpr-rt.service"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    complaints = [line for line in (r.stdout + r.stderr).splitlines() if "cdpr-rt" in line]
    return r.returncode, complaints


@pytest.mark.skipif(
    shutil.which("systemd-analyze") is None,
    reason="systemd-analyze not installed (scripts/install_service_test_deps.sh installs it)",
)
def test_systemd_analyze_verify_accepts_unit(tmp_path):
    rc, complaints = _verify(UNIT.read_text(), tmp_path / "good")
    assert rc == 0 and complaints == [], complaints
    # the check can fail: a broken copy is reported
    bad = UNIT.read_text().replace("Type=notify", "Type=notifyy").replace("[Install]", "[Install]\nBogus=1")
    rc, complaints = _verify(bad, tmp_path / "bad")
    assert any("notifyy" in c for c in complaints) and any("Bogus" in c for c in complaints)
