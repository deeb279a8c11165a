"""Real socketcan over vcan0..2, inside the QEMU VM of scripts/vm_run.sh (docs/vcan_vm.md).

Tests marked `vm` skip only when the VM cannot start on this machine (no qemu, no kernel image, ...;
they fail instead with CDPR_VM_REQUIRED=1). Anything that goes wrong inside the VM fails the test.
The closed-loop scenario (tests/vm_scenarios/vcan_closed_loop.py) also runs on the host over the
sim_bus hub (not marked `vm`), and the vcan run is compared with it.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

try:
    from vmutil import REPO, require_vm, run_in_vm, vm_skip_or_fail
except ImportError:  # tests/ imported as a package
    from tests.vmutil import REPO, require_vm, run_in_vm, vm_skip_or_fail

N_FRAMES = 100

# Runs inside the guest with the project .venv python. Writes its findings to argv[1] (a host dir
# shared read-write); the host test asserts on them.
GUEST_SCRIPT = textwrap.dedent(
    r'''
    import json, logging, socket, sys, time
    import can
    from can.interfaces.socketcan import constants as C

    out_path, n = sys.argv[1], int(sys.argv[2])
    logged = []

    class Keep(logging.Handler):
        def emit(self, record):
            logged.append(f"{record.levelname}: {record.getMessage()}")

    logging.getLogger("can").addHandler(Keep(level=logging.WARNING))
    res = {"python": sys.version.split()[0], "can_version": can.__version__}

    def err_filter(bus):
        raw = bus.socket.getsockopt(C.SOL_CAN_RAW, C.CAN_RAW_ERR_FILTER, 4)
        return int.from_bytes(raw, sys.byteorder)

    def fast_path(res):
        """drivers.socketcan_fast (the loop's receive and send) against python-can's recv and send."""
        import struct
        from drivers import socketcan_fast as F
        tx, a, ref = (can.Bus(interface="socketcan", channel="vcan0") for _ in range(3))
        bad = []
        read = F.raw_reader(a)
        res["fast_is_socketcan"] = F.is_socketcan(a)
        frames = [can.Message(arbitration_id=0x181, data=bytes([0x37, 2, 16, 0, 0, 0]), is_extended_id=False),
                  can.Message(arbitration_id=0x080, data=b"", is_extended_id=False),
                  can.Message(arbitration_id=0x1ABCDE, data=b"ext", is_extended_id=True),
                  can.Message(arbitration_id=0x120, is_remote_frame=True, dlc=3, is_extended_id=False),
                  can.Message(arbitration_id=0x40, is_error_frame=True, dlc=8, data=bytes(8), is_extended_id=False),
                  can.Message(arbitration_id=0x7FF, data=bytes(range(8)), is_extended_id=False)]
        for m in frames:
            tx.send(m)
        got, end = [], time.monotonic() + 10
        while len(got) < len(frames) and time.monotonic() < end:
            r = read()
            if r is None:
                time.sleep(0.001)
            else:
                got.append(r)
        want = [ref.recv(2.0) for _ in frames]
        res["fast_rx_n"] = len(got)
        res["fast_rx_kinds"] = [type(g).__name__ for g in got]
        for g, w in zip(got, want):
            if w is None:
                bad.append("python-can received fewer frames")
                break
            if type(g) is tuple:
                if (g[0], bytes(g[1]), g[2]) != (w.arbitration_id, bytes(w.data), w.timestamp):
                    bad.append(f"raw {g!r} != {w!r}")
            else:
                for slot in ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "is_fd",
                             "is_rx", "bitrate_switch", "error_state_indicator", "dlc", "timestamp", "channel"):
                    if getattr(g, slot) != getattr(w, slot):
                        bad.append(f"{slot}: {getattr(g, slot)!r} != {getattr(w, slot)!r} ({w!r})")
                if bytes(g.data) != bytes(w.data):
                    bad.append(f"data {g!r} != {w!r}")
        res["fast_rx_empty"] = read() is None
        # the sender: a reused Message, its payload refreshed each send; then a changed length
        cmd = can.Message(arbitration_id=0x201, data=bytearray(4), is_extended_id=False)
        send = F.frame_sender(tx, cmd)
        sent = []
        for k in range(5):
            struct.pack_into("<Hh", cmd.data, 0, 0x0F, 100 * k - 200)
            send(0.0)
            sent.append(bytes(cmd.data).hex())
        cmd.data = bytearray(b"\x01\x02\x03\x04\x05\x06")
        send(0.0)
        sent.append(bytes(cmd.data).hex())
        send(0.5)                                      # with a timeout: python-can's own send
        sent.append(bytes(cmd.data).hex())
        seen = [ref.recv(2.0) for _ in sent]
        res["fast_tx"] = [None if m is None else [m.arbitration_id, bytes(m.data).hex()] for m in seen]
        res["fast_tx_sent"] = [[0x201, h] for h in sent]
        # cost per frame, python-can recv(0) against the raw reader, in this run (TCG: a ratio, not a time)
        def cost(fn, k=150):
            for i in range(k):
                tx.send(can.Message(arbitration_id=0x181, data=bytes(6), is_extended_id=False))
            time.sleep(0.2)
            t0, n = time.perf_counter(), 0
            while fn() is not None:
                n += 1
            return (time.perf_counter() - t0) / max(n, 1), n
        time.sleep(0.2)
        while read() is not None:                      # the sender's frames reached a as well
            pass
        rc, rn = cost(lambda: a.recv(0))
        fc, fn_ = cost(read)
        res["fast_rx_cost_us"] = {"python_can": round(rc * 1e6, 1), "raw": round(fc * 1e6, 1), "n": [rn, fn_]}
        while ref.recv(0) is not None:
            pass
        res["fast_bad"] = bad
        for b in (tx, a, ref):
            b.shutdown()

    try:
        tx = can.Bus(interface="socketcan", channel="vcan0")
        rx = can.Bus(interface="socketcan", channel="vcan0")
        # Same channel, error frames ignored: CAN_RAW_ERR_FILTER stays 0.
        rx_noerr = can.Bus(interface="socketcan", channel="vcan0", ignore_rx_error_frames=True)
        res["channel_info"] = rx.channel_info
        res["err_filter_default"] = err_filter(rx)
        res["err_filter_ignored"] = err_filter(rx_noerr)

        sent = []
        for i in range(n):
            arb = 0x100 + i
            data = bytes([i & 0xFF, (i >> 8) & 0xFF, 0xA5, 0x5A, i % 7, 0, 0, 0xFF])[: 1 + i % 8]
            tx.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
            sent.append([arb, data.hex()])
        recv = []
        deadline = time.monotonic() + 20
        while len(recv) < n and time.monotonic() < deadline:
            m = rx.recv(timeout=1.0)
            if m is not None and not m.is_error_frame:
                recv.append([m.arbitration_id, bytes(m.data).hex()])
        res["sent"], res["recv"] = sent, recv
        res["recv_channel"] = m.channel if recv else None
        # The sender does not see its own frames (receive_own_messages=False).
        res["tx_own"] = tx.recv(timeout=0.2) is not None
        # rx_noerr also got all data frames; drain them so only the error frame test remains.
        noerr_data = 0
        while rx_noerr.recv(timeout=0.2) is not None:
            noerr_data += 1
        res["noerr_data_frames"] = noerr_data

        # Error frame: sent on vcan with CAN_ERR_FLAG; delivered only where the filter allows.
        err_msg = can.Message(arbitration_id=0x40,  # CAN_ERR_BUSOFF
                              is_error_frame=True, is_extended_id=False, dlc=8, data=bytes(8))
        try:
            tx.send(err_msg)
            res["err_send"] = "ok"
        except can.CanError as e:
            res["err_send"] = f"{type(e).__name__}: {e}"
        got = rx.recv(timeout=2.0)
        res["err_rx_default"] = None if got is None else {
            "is_error_frame": got.is_error_frame, "arbitration_id": got.arbitration_id}
        res["err_rx_ignored"] = rx_noerr.recv(timeout=0.5) is not None
        for b in (tx, rx, rx_noerr):
            b.shutdown()
        fast_path(res)
    except Exception as e:  # reported to the host, which fails the test with it
        res["exception"] = f"{type(e).__name__}: {e}"
    res["log"] = logged
    with open(out_path, "w") as f:
        json.dump(res, f)
    print(f"guest: wrote {out_path}")
    sys.exit(1 if "exception" in res else 0)
    '''
)


@pytest.mark.vm
def test_socketcan_vcan0_send_recv_and_error_frames(tmp_path):
    require_vm()
    script = tmp_path / "guest_vcan.py"
    script.write_text(GUEST_SCRIPT)
    result = tmp_path / "result.json"

    rc, out, err, wall = run_in_vm(["python", str(script), str(result), str(N_FRAMES)], timeout=300, rwdirs=[tmp_path])
    vm_skip_or_fail(rc, err)
    print(f"VM wall time {wall:.1f}s\n--- stdout\n{out}\n--- stderr\n{err}", file=sys.stderr)
    assert result.exists(), f"guest wrote no result file (rc={rc})\nstdout:\n{out}\nstderr:\n{err}"
    res = json.loads(result.read_text())
    assert "exception" not in res, res["exception"] + "\n" + err
    assert rc == 0, f"guest exit {rc}\n{err}"
    assert res["log"] == [], f"python-can logged warnings/errors: {res['log']}"

    # 100 frames, received in the order sent, with ids and payloads intact.
    assert len(res["sent"]) == N_FRAMES
    assert len(res["recv"]) == N_FRAMES, f"received {len(res['recv'])}/{N_FRAMES}"
    assert res["recv"] == res["sent"]
    assert [a for a, _ in res["recv"]] == [0x100 + i for i in range(N_FRAMES)]
    assert res["recv_channel"] == "vcan0"
    assert res["tx_own"] is False
    assert res["noerr_data_frames"] == N_FRAMES

    # Error-frame reception settings: python-can enables all error classes by default and leaves
    # the filter at 0 with ignore_rx_error_frames=True; the kernel honours both.
    assert res["err_filter_default"] == 0x1FFFFFFF
    assert res["err_filter_ignored"] == 0
    assert res["err_send"] == "ok", res["err_send"]
    assert res["err_rx_default"] is not None, "error frame not received with error filter on"
    assert res["err_rx_default"]["is_error_frame"] is True
    assert res["err_rx_ignored"] is False, "error frame delivered despite ignore_rx_error_frames"

    # drivers.socketcan_fast, the loop's drain and send on socketcan, against python-can's recv and send
    print(f"socketcan receive per frame, python-can / raw reader: {res['fast_rx_cost_us']}", file=sys.stderr)
    assert res["fast_is_socketcan"] is True
    assert res["fast_rx_n"] == 6 and res["fast_bad"] == [], res["fast_bad"]
    assert res["fast_rx_kinds"] == ["tuple", "tuple", "Message", "Message", "Message", "tuple"]
    assert res["fast_rx_empty"] is True
    assert res["fast_tx"] == res["fast_tx_sent"]
    assert res["fast_rx_cost_us"]["n"] == [150, 150]


# ---------------------------------------------------------------------------------------------------------------
# The closed loop in lockstep over vcan (controller = cdpr_rt.runtime.loop.Runtime, robot = sim_bus/sim_robot/ with
# bus_interface="rig"), and the same scenarios over the sim_bus hub on the host. One VM boot (vcan0..vcan4, all
# with the CAN FD MTU) runs the three rigs one after the other in one guest process: the planar rig on three
# classic buses, its FD variant (four axes on one CAN FD bus) and the spatial rig (eight axes on four buses + the
# sensor bus). The wall times of each are printed (docs/vcan_vm.md has the figures).

SCENARIO = REPO / "tests" / "vm_scenarios" / "vcan_closed_loop.py"
CL_RIG = REPO / "config" / "vcan_planar4.toml"
FD_RIG = REPO / "config" / "vcan_planar4_fd.toml"
SP_RIG = REPO / "config" / "vcan_spatial8.toml"
# 3 s of trajectory: the error peaks (0.205 m at ~1.45 s from the initial 0.158 m off the circle) and has fallen to a
# third by the end, so "bounded and not diverging" is visible: 3402 lockstep cycles (the VM's run time:
# docs/vcan_vm.md).
CL_DURATION = 3.0
FD_DURATION = 1.5
SP_DURATION = 1.0
CASES = {"fd": (FD_RIG, FD_DURATION), "spatial": (SP_RIG, SP_DURATION), "planar": (CL_RIG, CL_DURATION)}
CL_VM_TIMEOUT = 1500.0
FD_BUS = "drives_a"
LOAD_LIMIT = 0.7


def _case_args(cases, d: Path) -> list[str]:
    args = []
    for name in cases:
        rig, duration = CASES[name]
        args += ["--case", str(rig), str(duration), str(d / f"{name}.json")]
    return args


def expected_cycles(rig, duration: float) -> int:
    """The number of cycles Runtime.run(duration) executes in lockstep, with the loop's own float arithmetic.

    Lockstep: t_k = k T. Cycle 0 already has the t = 0 pose (ideal sensors: no latency), so the pretension ramp
    starts at t = 0 and RUNNING begins on the first cycle with (t - 0) / arm_ramp_time >= 1 (run_t0 = that t); the
    stop starts on the first RUNNING cycle with t - run_t0 >= duration; then stop_hold_time of hold, then (winches
    with brakes) STOPPED on the cycle that ends the hold, or the ramp-down over ramp_time and the cycle on which
    the ramp reaches 0 (STOPPED); that cycle is the last one counted."""
    from cdpr_rt.safety.supervisor import SafetyConfig

    sc = SafetyConfig.from_section(rig.section("safety"), rig.tension["t_max"])
    brakes = rig.section("actuator").boolean("brake", False)
    T = rig.control["period"]
    state, phase, phase_t0, run_t0 = "arming", None, 0.0, None
    k = 0
    while k < 10_000_000:
        t = k * T
        if state == "arming":
            if min(1.0, (t - phase_t0) / sc.arm_ramp_time) >= 1.0:
                state, run_t0 = "running", t
        elif state == "running":
            if t - run_t0 >= float(duration):
                state, phase, phase_t0 = "stopping", "hold", t
        elif phase == "hold":
            if t - phase_t0 >= sc.stop_hold_time:
                if brakes:
                    return k + 1
                phase, phase_t0 = "ramp", t
        elif max(0.0, 1.0 - (t - phase_t0) / sc.ramp_time) <= 0.0:
            return k + 1
        k += 1
    raise AssertionError("no stop")


def expected_vision_frames(rig, cycles: int) -> int:
    """Ideal lockstep vision: captures at j / rate, j = 0, 1, ..., each delivered in the reply of its own round,
    so the poses fused up to the last cycle (t = (cycles - 1) T) are j = 0 .. floor((cycles - 1) T rate)."""
    rate = float(rig.raw["sim_robot"]["vision_rate"])
    return math.floor((cycles - 1) * rig.control["period"] * rate + 1e-9) + 1


def _load_result(path: Path, rc: int, out: str, err: str) -> dict:
    assert path.exists(), f"the scenario wrote no result (rc={rc})\nstdout:\n{out}\nstderr:\n{err[-6000:]}"
    res = json.loads(path.read_text())
    assert "exception" not in res, res["exception"] + "\n" + err[-6000:]
    assert res.get("robot_error") is None, res["robot_error"]
    assert rc == 0, f"scenario exit {rc}\n{err[-6000:]}"
    return res


@pytest.fixture(scope="module")
def cl_rig():
    from cdpr_rt.config import load_rig

    return load_rig(CL_RIG)


def _run_on_host(d: Path, cases) -> dict:
    """The scenarios on the host over the sim_bus hub (instant mode), in a process group of their own: on a
    timeout the group (the scenario and the hubs it started) is killed, by its id."""
    proc = subprocess.Popen(
        [sys.executable, str(SCENARIO), "--transport", "sim_bus", "--workdir", str(d / "w"), *_case_args(cases, d)],
        cwd=str(REPO),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    # the exit code is 1 if any case failed: each case's own result says whether it did
    return {name: _load_result(d / f"{name}.json", 0, out, err) for name in cases}


@pytest.fixture(scope="module")
def sim_bus_closed_loop(tmp_path_factory):
    return _run_on_host(tmp_path_factory.mktemp("cl_sim_bus"), ["planar"])["planar"]


@pytest.fixture(scope="module")
def sim_bus_fd_spatial(tmp_path_factory):
    """The FD and the spatial scenarios on the host over sim_bus, in one process."""
    return _run_on_host(tmp_path_factory.mktemp("fd_sp_sim_bus"), ["fd", "spatial"])


@pytest.fixture(scope="module")
def vcan_cases(tmp_path_factory):
    """The three scenarios inside one VM over socketcan vcan0..4 (FD MTU), one after the other in one guest
    process (skips only if the VM cannot start). A case that failed fails its own tests, not the others'."""
    require_vm()
    d = tmp_path_factory.mktemp("cl_vcan")
    # no --workdir: the robot's control-channel socket must be guest-local (Unix sockets cannot be bound on 9p)
    rc, out, err, wall = run_in_vm(
        ["python", str(SCENARIO), "--transport", "vcan", *_case_args(CASES, d)],
        timeout=CL_VM_TIMEOUT,
        rwdirs=[d],
        nvcan=5,
        fd=True,
    )
    vm_skip_or_fail(rc, err)
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    walls = []
    for name in CASES:
        f = d / f"{name}.json"
        if f.exists():
            r = json.loads(f.read_text())
            walls.append(
                f"{name}: case {r.get('case_wall_s')} s (imports {r.get('import_s')} s, Runtime.run "
                f"{r.get('run_wall_s')} s, {r.get('result', {}).get('cycles')} cycles)"
            )
    print(
        f"closed loops over vcan: VM wall time {wall:.1f}s (host load {load:.1f}); "
        + "; ".join(walls)
        + f"\n--- stderr\n{err[-4000:]}",
        file=sys.stderr,
    )
    return {"rc": rc, "out": out, "err": err, "wall": wall, "dir": d}


def _vcan_case(vcan_cases, name: str) -> dict:
    v = vcan_cases
    # the guest's exit code is 1 if any case failed: each case's own result says whether it did
    res = _load_result(v["dir"] / f"{name}.json", 0, v["out"], v["err"])
    res["vm_wall_s"] = v["wall"]
    return res


@pytest.fixture(scope="module")
def vcan_closed_loop(vcan_cases):
    return _vcan_case(vcan_cases, "planar")


def _check_closed_loop(res: dict, rig) -> None:
    """What a lockstep run of CL_DURATION must show, on either transport."""
    r = res["result"]
    assert r["faults"] == [], r["faults"]
    assert r["state"] == "stopped"
    n = expected_cycles(rig, CL_DURATION)
    # k = 0..300 arming (RUNNING from t = 0.3), 301..3300 running, 3301..3401 hold (3.401 - 3.3 is the first
    # difference >= 0.1 in floats), then disabled from the held torque (the rig's winches have brakes): 3402 cycles
    assert n == 3402
    assert r["cycles"] == n
    assert r["run_t0"] == pytest.approx(0.3)
    assert [e[2] for e in r["events"]] == [
        "configured -> arming: enable drives",
        "arming -> running: pretension reached",
        f"running -> stopping: trajectory done ({CL_DURATION:.0f} s)",
        "stopping -> stopped: held, the brakes take the load",
    ]
    assert [e[0] for e in r["events"]] == pytest.approx([0.0, 0.3, 0.3 + CL_DURATION, (n - 1) * 0.001])
    assert res["robot_thread_stopped"] is True
    assert res["ctl_status_before"]["rig"] == rig.name and res["ctl_status_before"]["ideal"] is True
    # every measured tension stays positive while running (tau_min is over all cycles, the series every 10th)
    assert r["tau_min"] > 1.0 and res["tau_series_min"] > 1.0  # measured 2.45 N
    assert r["tau_max"] < rig.tension["t_max"]
    # the error is bounded and does not diverge: it starts 0.158 m off the circle, peaks at 0.205 m and falls
    e = res["series"]["e_norm"]
    assert len(e) == 3000 // 10 and all(math.isfinite(x) for x in e)
    assert res["e_norm_first"] == pytest.approx(0.158, abs=0.002)
    assert res["e_norm_max"] < 0.3
    assert res["e_norm_final"] < 0.1 and res["e_norm_final"] < 0.5 * res["e_norm_max"]
    assert max(e[-50:]) < max(e[-100:-50])  # still falling over the last 1 s
    # frames on all three buses, no error frames, nothing unclaimed; the vision poses all fused
    drive_buses = sorted(set(rig.raw["can"]["drives"]["buses"]))
    for b in drive_buses:
        assert res["frames_rx"][b] >= 2 * n, (b, res["frames_rx"])  # TPDO1 of 2 axes per SYNC, + TPDO2, heartbeats
    assert res["frames_rx"]["sensors"] >= n  # one load-cell frame per cycle
    assert res["error_frames"] == {b: 0 for b in res["frames_rx"]}
    assert res["unclaimed"] == {b: 0 for b in res["frames_rx"]}
    v = res["vision"]
    assert v["accepted"] == expected_vision_frames(rig, n) == 681
    assert res["vision_fused"] == v["accepted"]
    assert v["malformed"] == v["late"] == v["duplicate"] == v["out_of_order"] == 0
    rc = res["robot"]["counters"]
    # the robot told its own echoes from the controller's frames (on socketcan: MSG_CONFIRM) and every barrier held
    assert rc["echo_rx"] > 0 and rc["frames_rx"] > 0
    assert rc["barrier_timeouts"] == 0 and rc["send_fail"] == 0 and rc["error_frames"] == 0
    assert rc["vision_sent"] >= v["accepted"]


def test_closed_loop_over_sim_bus_lockstep(sim_bus_closed_loop, cl_rig):
    res = sim_bus_closed_loop
    assert "sim_bus" in res["channels"]["drives_a"]
    _check_closed_loop(res, cl_rig)


@pytest.mark.vm
def test_closed_loop_over_vcan_lockstep(vcan_closed_loop, cl_rig):
    res = vcan_closed_loop
    assert res["in_vm"] is True
    assert res["channels"] == {
        "drives_a": "socketcan channel 'vcan0'",
        "drives_b": "socketcan channel 'vcan1'",
        "sensors": "socketcan channel 'vcan2'",
    }
    _check_closed_loop(res, cl_rig)


@pytest.mark.vm
def test_closed_loop_vcan_equals_sim_bus(vcan_closed_loop, sim_bus_closed_loop, cl_rig):
    """Lockstep + ideal sensors: the controller sees the same numbers over the kernel's CAN stack as over the hub.

    Measured: every recorded series (q, q_des, tau_meas, tau_des, theta_hat, delta_hat) bit-identical; e_norm
    differs by 1 ulp (2.8e-17) at some samples: it is sqrt(e @ e) of identical e, and numpy's dot takes a different
    SIMD path on the host (AVX-512) than in the TCG guest (AVX2, no AVX-512), summing in another order. e_norm is
    only logged, never fed back, so this does not grow; the tolerance below (1e-12 relative) is that, with margin.
    Not compared: the robot's final state and the drive-bus frame counts beyond a bound, both set by wall-clock
    steps outside the lockstep: the drivers' set-up pokes SYNC every 1 ms until the drives answer (1-3 bare rounds,
    each answered by a TPDO1 of both axes of a bus, read either by the set-up's notifier or later by the loop's
    router), and after the last cycle the loop sends zero torques and the disable without waiting for replies, so
    how many of those rounds the robot runs before it is stopped is a race."""
    import numpy as np

    a, b = vcan_closed_loop, sim_bus_closed_loop
    ra, rb = a["result"], b["result"]
    assert ra["cycles"] == rb["cycles"]
    assert ra["events"] == rb["events"]
    assert ra["run_t0"] == rb["run_t0"]
    assert ra["tau_min"] == rb["tau_min"] and ra["tau_max"] == rb["tau_max"]
    assert set(a["series"]) == set(b["series"])
    for k in a["series"]:
        x, y = np.asarray(a["series"][k], float), np.asarray(b["series"][k], float)
        assert x.shape == y.shape, k
        assert np.allclose(x, y, rtol=1e-12, atol=1e-15), (k, float(np.max(np.abs(x - y))))
    for k in ("q", "q_des", "tau_meas", "tau_des", "theta_hat", "delta_hat", "t"):
        assert a["series"][k] == b["series"][k], k  # measured: bit-identical
    assert a["e_norm_final"] == pytest.approx(b["e_norm_final"], rel=1e-12)
    assert a["e_norm_max"] == pytest.approx(b["e_norm_max"], rel=1e-12)
    assert a["tau_final"] == b["tau_final"]
    assert a["vision"] == b["vision"] and a["vision_fused"] == b["vision_fused"]
    assert a["frames_rx"]["sensors"] == b["frames_rx"]["sensors"]
    bare = max(a["robot"]["counters"]["bare_rounds"], b["robot"]["counters"]["bare_rounds"])
    for bus in sorted(set(cl_rig.raw["can"]["drives"]["buses"])):
        assert abs(a["frames_rx"][bus] - b["frames_rx"][bus]) <= 2 * bare, (bus, a["frames_rx"], b["frames_rx"])


# ---------------------------------------------------------------------------------------------------------------
# The FD rig (config/vcan_planar4_fd.toml: the four axes on vcan0, one CAN FD bus) and the spatial rig
# (config/vcan_spatial8.toml: eight axes on vcan0..3, load cells on vcan4).


@pytest.fixture(scope="module")
def fd_rig():
    from cdpr_rt.config import load_rig

    return load_rig(FD_RIG)


@pytest.fixture(scope="module")
def sp_rig():
    from cdpr_rt.config import load_rig

    return load_rig(SP_RIG)


def _check_fd_closed_loop(res: dict, rig, duration: float = FD_DURATION) -> None:
    """What a lockstep run of the FD rig must show, on either transport: the classic rig's stop sequence, every
    frame on the FD bus an FD frame with bit rate switching and an FD length, the load-cell bus classic, and the
    bus time of the FD bus's frames (at 1 Mbit/s nominal, 5 Mbit/s data) under the 70 % limit."""
    from drivers import budget as bud

    r = res["result"]
    assert r["faults"] == [], r["faults"]
    assert r["state"] == "stopped"
    n = expected_cycles(rig, duration)
    assert r["cycles"] == n
    assert [e[2] for e in r["events"]] == [
        "configured -> arming: enable drives",
        "arming -> running: pretension reached",
        f"running -> stopping: trajectory done ({duration:.0f} s)",  # the loop prints whole seconds
        "stopping -> stopped: held, the brakes take the load",
    ]
    assert 1.0 < r["tau_min"] and r["tau_max"] < rig.tension["t_max"]
    assert res["e_norm_max"] < 0.3 and math.isfinite(res["e_norm_final"])
    b = res["bus"]
    fd = b[FD_BUS]
    assert fd["fd_bus"] and fd["bitrate"] == 1_000_000 and fd["data_bitrate"] == 5_000_000
    # every axis's RPDO + SYNC + TPDO1 each cycle (TPDO2 every 10th, heartbeats): > 9 frames a cycle, all FD + BRS
    assert fd["frames"] > 9 * n and fd["fd"] == fd["brs"] == fd["frames"], fd
    assert set(map(int, fd["lengths"])) <= set(bud.FD_SIZES)
    cyclic = {0x080} | {base + k for base in (0x180, 0x200, 0x700) for k in (1, 2, 3, 4)}
    assert cyclic <= set(fd["ids"]), sorted(cyclic - set(fd["ids"]))
    assert b["sensors"]["frames"] >= n - 1 and b["sensors"]["fd"] == 0
    assert b["drives_b"]["frames"] == 0  # the idle bus of the FD rig
    assert all(v["error_frames"] == 0 for v in b.values())
    # the bus time the loop's traffic takes, over the simulated time of the run: under the limit the budget
    # promises for it, and near the budget's worst case (exact stuffing < worst case; TPDO2 and heartbeats are
    # not all in the budget's plan)
    planned = bud.check_budget(rig.raw)[FD_BUS].load
    assert 0.3 < fd["load"] < LOAD_LIMIT, fd["load"]
    assert fd["load"] < planned * 1.1, (fd["load"], planned)
    assert res["unclaimed"] == {k: 0 for k in res["unclaimed"]}
    rc = res["robot"]["counters"]
    assert rc["barrier_timeouts"] == 0 and rc["send_fail"] == 0 and rc["error_frames"] == 0


def test_fd_closed_loop_over_sim_bus_lockstep(sim_bus_fd_spatial, fd_rig):
    res = sim_bus_fd_spatial["fd"]
    assert "sim_bus" in res["channels"][FD_BUS]
    _check_fd_closed_loop(res, fd_rig)


@pytest.mark.vm
def test_fd_closed_loop_over_vcan_lockstep(vcan_cases, fd_rig):
    """The FD rig on real SocketCAN FD frames: vcan0 with the FD MTU, the controller's and the robot's buses
    opened with python-can's fd=True (drivers/bus.py passes it; a socket without it never sees FD frames)."""
    res = _vcan_case(vcan_cases, "fd")
    assert res["in_vm"] is True
    assert res["channels"] == {
        "drives_a": "socketcan channel 'vcan0'",
        "drives_b": "socketcan channel 'vcan1'",
        "sensors": "socketcan channel 'vcan2'",
    }
    assert res["protocols"] == {
        "drives_a": "CanProtocol.CAN_FD",
        "drives_b": "CanProtocol.CAN_20",
        "sensors": "CanProtocol.CAN_20",
    }
    _check_fd_closed_loop(res, fd_rig)


@pytest.mark.vm
def test_fd_closed_loop_vcan_equals_sim_bus(vcan_cases, sim_bus_fd_spatial):
    """Lockstep, ideal sensors: the FD run over the kernel's CAN FD stack is the run over the hub, number for
    number (e_norm to 1 ulp, as for the classic rig), and its frames have the same kinds and lengths."""
    _check_same_run(_vcan_case(vcan_cases, "fd"), sim_bus_fd_spatial["fd"])


def _check_same_run(a: dict, b: dict) -> None:
    import numpy as np

    ra, rb = a["result"], b["result"]
    assert ra["cycles"] == rb["cycles"] and ra["events"] == rb["events"] and ra["faults"] == rb["faults"]
    assert ra["tau_min"] == rb["tau_min"] and ra["tau_max"] == rb["tau_max"]
    assert set(a["series"]) == set(b["series"])
    for k in a["series"]:
        x, y = np.asarray(a["series"][k], float), np.asarray(b["series"][k], float)
        assert x.shape == y.shape, k
        assert np.allclose(x, y, rtol=1e-12, atol=1e-15), (k, float(np.max(np.abs(x - y))))
    for k in ("q", "q_des", "tau_meas", "tau_des", "t"):
        assert a["series"][k] == b["series"][k], k
    for bus in a["bus"]:
        x, y = a["bus"][bus], b["bus"][bus]
        assert (x["fd_bus"], x["ids"]) == (y["fd_bus"], y["ids"]), bus
        assert x["fd"] == x["frames"] if x["fd_bus"] else x["fd"] == 0
        # frame counts differ only by the set-up's and the stop's wall-clock rounds (test_closed_loop_vcan_equals_...)
        assert x["frames"] == pytest.approx(y["frames"], rel=0.02), bus
        assert x["load"] == pytest.approx(y["load"], rel=0.02), bus


def _check_spatial_closed_loop(res: dict, rig, duration: float = SP_DURATION) -> None:
    """A second of the spatial trajectory after arming: no fault, every tension in [0, t_max] and the desired ones
    in [t_min, t_max], the error bounded; frames on the four drive buses and the sensor bus, each under 70 %."""
    r = res["result"]
    assert r["faults"] == [], r["faults"]
    assert r["state"] == "stopped"
    n = expected_cycles(rig, duration)
    assert r["cycles"] == n
    t_min, t_max = rig.tension["t_min"], rig.tension["t_max"]
    assert 0.0 < r["tau_min"] and r["tau_max"] < t_max
    tau_des = res["series"]["tau_des"]
    assert min(min(row) for row in tau_des) >= t_min - 1e-6 and max(max(row) for row in tau_des) <= t_max + 1e-6
    assert res["e_norm_max"] < 0.3 and math.isfinite(res["e_norm_final"])
    b = res["bus"]
    for bus in ("drives_a", "drives_b", "drives_c", "drives_d"):
        assert b[bus]["frames"] > 4 * n and b[bus]["fd"] == 0, (bus, b[bus])
        assert 0.2 < b[bus]["load"] < LOAD_LIMIT, (bus, b[bus]["load"])
    assert b["sensors"]["frames"] >= 2 * (n - 1) and b["sensors"]["load"] < LOAD_LIMIT
    assert all(v["error_frames"] == 0 for v in b.values())


def test_spatial_closed_loop_over_sim_bus_lockstep(sim_bus_fd_spatial, sp_rig):
    _check_spatial_closed_loop(sim_bus_fd_spatial["spatial"], sp_rig)


@pytest.mark.vm
def test_spatial_closed_loop_over_vcan_lockstep(vcan_cases, sp_rig):
    res = _vcan_case(vcan_cases, "spatial")
    assert res["in_vm"] is True
    assert res["channels"] == {f"drives_{x}": f"socketcan channel 'vcan{i}'" for i, x in enumerate("abcd")} | {
        "sensors": "socketcan channel 'vcan4'"
    }
    _check_spatial_closed_loop(res, sp_rig)
