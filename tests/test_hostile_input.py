"""Well-formed but wrong input injected into a running loop (lockstep against the simulated robot, except the two
that are about a process or a pure function): every case is counted and ignored, or the loop faults and reaches
the safe state; never a hang. The harness (tests/lockstep_rig.py) reads the simulated robot's true tensions every
cycle from the first injection on.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import struct
import subprocess
import sys
import threading
import time

import can
import numpy as np
import pytest

from cdpr_rt.config import ConfigError, load_rig
from cdpr_rt.control.trajectory import validate_trajectory
from cdpr_rt.safety.supervisor import SafetyConfig
from cdpr_rt.telemetry.command import CommandChannel
from drivers.backends import make_drives
from drivers.loadcell import LoadCells
from drivers.odrive import CMD_GET_ENCODER_ESTIMATES, CMD_HEARTBEAT, can_id
from drivers.vision import encode_pose
from tests.conftest import ROOT, free_port
from tests.lockstep_rig import RIG, run_injected
from tests.test_drivers import make_rig

pytestmark = pytest.mark.slow

T = 0.001
T_MIN = 10.0  # the default rig's [tension] t_min
T_MAX = 300.0
SW_ENABLED = 0x0237  # OPERATION ENABLED (+ voltage enabled, remote)


def _ms(tr: float) -> int:
    return round(tr / T)


def _tpdo1(sw: int, vel: int) -> bytes:
    return struct.pack("<Hi", sw, vel)


def _assert_safe_stop(run, trigger, within: float):
    """The loop faulted on ``trigger`` within ``within`` s of the first injection and ran the safe sequence to
    its end (hold, then the disable: from the held torque on a braked rig, after a ramp without brakes)."""
    assert not run.hung and run.error is None, run.error
    res = run.result
    assert res["state"] == "fault" and run.trigger == trigger, res["faults"]
    assert -1e-9 <= run.t_fault - run.t_inject <= within + 1e-9, (run.t_fault, run.t_inject)
    # the hold, then the disable (from the held torque with brakes, after the ramp without)
    run.assert_safe_end()


def _assert_ignored(run):
    assert not run.hung and run.error is None, run.error
    res = run.result
    assert res["faults"] == [] and res["state"] == "stopped", res["faults"]
    lo, hi = run.tension_range("safe")
    # the true tensions stayed within the rig's band until the trajectory's end (the stop's ramp to zero aside)
    assert lo > T_MIN - 5.0 and hi < T_MAX, (lo, hi)


# ---- 1. a capture time 100 s ahead with an absurd position: refused, the loop never hangs ------------------------
def test_future_absurd_pose_is_refused_and_never_hangs(tmp_path):
    def step(inj, tr):
        # (at 1e200 m the velocity solve through J raises: "singular J J^T")
        if 500 <= _ms(tr) < 550:
            inj.vision(encode_pose(inj.seq + 1, inj.now + 100.0, [1e200, 1e200, 0.0], 3))

    run = run_injected(step, 2.0, tmp_path=tmp_path)
    print("\n" + run.row("test_future_absurd_pose_is_refused_and_never_hangs", T_MIN))
    assert not run.hung, "the loop did not end"
    c = run.result["counters"]
    assert c["vision"]["out_of_order"] == 0  # the real feed went on being fused
    _assert_ignored(run)
    assert c["rejected"]["vision_future"] == 50
    assert c["estimator"]["frames"] >= 0.19 * 200 * 3.0


def test_an_exception_in_every_cycle_is_a_fault_and_the_safe_stop_ends(tmp_path):
    """The velocity solve (or anything in a cycle) raising every cycle: logged once with its traceback, then the
    safe sequence to its end, never a loop that re-sends the held torques."""

    def raising(*a, **kw):
        raise np.linalg.LinAlgError("singular J J^T: the pose has no wrench closure")

    def step(inj, tr):
        if _ms(tr) == 500:
            inj.rt.estimator.predict = raising
            inj.mark()

    run = run_injected(step, 2.0, tmp_path=tmp_path)
    print("\n" + run.row("test_an_exception_in_every_cycle_is_a_fault_and_the_safe_stop_ends", T_MIN))
    assert not run.hung, "the loop did not end"
    _assert_safe_stop(run, "exception", within=T)
    assert "LinAlgError" in run.result["faults"][0]["reason"]
    tracebacks = [line for line in run.logs if "Traceback" in line]
    assert len(tracebacks) == 1 and "raising" in tracebacks[0] and "LinAlgError" in tracebacks[0]
    # the hold was the last checked command, then the ramp: never above it
    held = np.array(run.sent[2][1])
    assert all(np.all(np.abs(tq) <= np.abs(held) + 1e-9) for _, tq in run.sent[2:])


# ---- 2. capture times 2 s ahead: dropped, the real feed goes on --------------------------------------------------
def test_future_capture_times_do_not_silence_the_feed(tmp_path):
    def step(inj, tr):
        if 500 <= _ms(tr) < 600:
            pose = inj.latest_pose()
            inj.vision(encode_pose(inj.seq + 1, inj.now + 2.0, pose, 3))

    run = run_injected(step, 2.0, tmp_path=tmp_path)
    print("\n" + run.row("test_future_capture_times_do_not_silence_the_feed", T_MIN))
    c = run.result["counters"]
    assert c["vision"]["out_of_order"] == 0  # the real feed went on being fused
    _assert_ignored(run)
    assert c["rejected"]["vision_future"] == 100
    assert c["estimator"]["frames"] >= 0.19 * 200 * 3.0


# ---- 3. an old sequence number with a fresh capture time: not a sender restart -----------------------------------
def test_old_sequence_with_fresh_time_is_not_a_restart(tmp_path):
    def step(inj, tr):
        if _ms(tr) == 500:
            pose = inj.latest_pose()
            pose[0] += 0.05
            inj.vision(encode_pose(inj.seq - 50, inj.now, pose, 3))

    run = run_injected(step, 2.0, tmp_path=tmp_path)
    print("\n" + run.row("test_old_sequence_with_fresh_time_is_not_a_restart", T_MIN))
    v = run.result["counters"]["vision"]
    assert v["restarts"] == 0, v
    _assert_ignored(run)
    assert v["restart_pending"] == 1


# ---- 4. SWITCH ON DISABLED without the fault bit: a fault, not a silent zero torque ------------------------------
def test_drive_leaving_operation_enabled_is_a_fault(tmp_path):
    def step(inj, tr):
        if 500 <= _ms(tr) < 520:
            inj.frame("drives_a", 0x182, _tpdo1(0x0240, 0))  # node 2: SWITCH ON DISABLED, fault bit clear

    run = run_injected(step, 2.0, tmp_path=tmp_path)
    print("\n" + run.row("test_drive_leaving_operation_enabled_is_a_fault", T_MIN))
    _assert_safe_stop(run, "drive_state", within=T)
    f = run.result["faults"][0]
    assert "node 2" in f["reason"] and "SWITCH ON DISABLED" in f["reason"] and "0x0240" in f["reason"]
    assert any("node 2" in line and "SWITCH ON DISABLED" in line for line in run.logs)


# ---- 5. a velocity at the int32 extremes: not a reading, no winch driven to its limit ----------------------------
def test_winch_speed_beyond_the_drive_is_not_a_reading(tmp_path):
    def step(inj, tr):
        if 500 <= _ms(tr) < 550:
            for bus, node, vel in (
                ("drives_a", 1, 2**31 - 1),
                ("drives_a", 2, -(2**31)),
                ("drives_b", 3, 2**31 - 1),
                ("drives_b", 4, -(2**31)),
            ):
                inj.frame(bus, 0x180 + node, _tpdo1(SW_ENABLED, vel))

    run = run_injected(step, 2.0, tmp_path=tmp_path)
    print("\n" + run.row("test_winch_speed_beyond_the_drive_is_not_a_reading", T_MIN))
    _assert_ignored(run)
    assert run.result["counters"]["rejected"]["drive_speed"] == 200
    assert run.max_abs_torque() < 0.9 * 20.0  # never near the drive limit


# ---- 6. load-cell frames flagged saturated: missing, kept from the law -------------------------------------------
def test_saturated_load_cells_are_missing_not_measured(tmp_path):
    def step(inj, tr):
        if 500 <= _ms(tr) < 1050:
            inj.frame("sensors", 0x050, struct.pack("<4h", 32767, -32768, 32767, -32768))

    run = run_injected(step, 2.0, tmp_path=tmp_path)
    print("\n" + run.row("test_saturated_load_cells_are_missing_not_measured", T_MIN))
    _assert_ignored(run)
    assert run.result["counters"]["rejected"]["loadcell_saturated"] == 4 * 550
    assert run.max_abs_torque() < 0.9 * 20.0


def test_default_tension_ceiling_lies_within_the_load_cell_range(tmp_path):
    """tension_high must be able to trip on the default rig: its ceiling below what the load cells can report."""
    rig = load_rig(RIG)
    lc = LoadCells(rig.raw)
    assert lc.range_max == pytest.approx(327.66)  # int16 counts of 0.01 N, one below saturation
    cfg = SafetyConfig.from_section(rig.section("safety"), rig.tension["t_max"], tension_range=lc.range_max)
    assert T_MAX < cfg.tension_ceiling < lc.range_max
    # and one given above the range is refused, naming the key
    rig.raw["safety"]["tension_ceiling"] = 390.0
    with pytest.raises(ConfigError, match="tension_ceiling"):
        SafetyConfig.from_section(rig.section("safety"), rig.tension["t_max"], tension_range=lc.range_max)


# ---- 7. NMT stop of every node, boot-up heartbeats, EMCY ------------------------------------------------------
def test_nmt_stop_of_all_nodes_is_a_fault_and_the_disable_reaches_them(tmp_path):
    def step(inj, tr):
        if _ms(tr) == 500:
            inj.wire("drives_a", 0x000, bytes([0x02, 0x00]))  # NMT stop, all nodes
            inj.wire("drives_b", 0x000, bytes([0x02, 0x00]))

    run = run_injected(step, 2.0, tmp_path=tmp_path)
    print("\n" + run.row("test_nmt_stop_of_all_nodes_is_a_fault_and_the_disable_reaches_them", T_MIN))
    assert not run.hung and run.error is None
    res = run.result
    # after the controller exited: every simulated drive out of OPERATION ENABLED, NMT operational, no torque
    drives = run.robot_final["drives"]
    assert all("OPERATION ENABLED" not in d and "nmt=0x05" in d for d in drives), drives
    assert np.allclose(run.robot_final["tau_m"], 0.0)
    # the stopped drives' heartbeats (100 ms) or their silence (drive_timeout, 100 ms) trip first
    assert res["state"] == "fault" and run.trigger in ("nmt_state", "drive_timeout"), res["faults"]
    assert run.t_fault - run.t_inject <= 0.1 + 3 * T
    assert res["safe_stop"]["nmt_started"] == [1, 2, 3, 4]
    assert res["safe_stop"]["unconfirmed"] == []
    assert any("NMT start" in line for line in run.logs)


@pytest.mark.parametrize("what", ["bootup", "emcy"])
def test_bootup_heartbeat_and_emcy_are_faults_with_a_log_line(what, tmp_path):
    def step(inj, tr):
        if _ms(tr) == 500:
            if what == "bootup":
                inj.frame("drives_b", 0x703, b"\x00")
            else:
                inj.frame("drives_b", 0x083, struct.pack("<HB5x", 0x5113, 0x04))

    run = run_injected(step, 2.0, tmp_path=tmp_path)
    print("\n" + run.row(f"test_bootup_heartbeat_and_emcy_are_faults_with_a_log_line[{what}]", T_MIN))
    trigger = {"bootup": "nmt_state", "emcy": "emcy"}[what]
    _assert_safe_stop(run, trigger, within=T)
    text = {"bootup": "BOOTUP", "emcy": "0x5113"}[what]
    f = run.result["faults"][0]
    assert "node 3" in f["reason"] and text in f["reason"]
    assert any("node 3" in line and text in line for line in run.logs)


# ---- 8. the hold after a fault: the last command that passed every check, not the tripping cycle's -------------
def test_hold_is_the_last_command_that_passed_every_check(tmp_path):
    def step(inj, tr):
        # poses that walk away 2 cm per cycle, each a plausible step from the one before: the estimator
        # re-initialises on every fifth, |e| jumps, and the cycle it passes max_error computes its command from
        # the corrupted pose
        if 500 <= _ms(tr) < 560 and inj.rt.supervisor.fault is None:
            pose = inj.latest_pose()
            pose[0] += 0.02
            inj.vision(encode_pose(inj.seq + 1, inj.now, pose, 3))

    run = run_injected(step, 2.0, tmp_path=tmp_path)
    print("\n" + run.row("test_hold_is_the_last_command_that_passed_every_check", T_MIN))
    assert not run.hung and run.error is None
    assert run.trigger == "tracking_error", run.result["faults"]
    sent = {round(t / T): tq for t, tq in run.sent}
    kf = round(run.t_fault / T)
    prev, tripping, hold = np.array(sent[kf]), np.array(sent[kf + 1]), np.array(sent[kf + 2])
    # (the drivers' tau_sent read at cycle k is what cycle k-1 sent)
    assert np.abs(tripping - prev).max() > 1e-3, "the corrupted pose did not reach the command"
    assert np.allclose(hold, prev, atol=1e-9), (hold, prev, tripping)
    _assert_safe_stop(run, "tracking_error", within=0.05)


# ---- 9. Ctrl-C: the same safe stop as SIGTERM -----------------------------------------------------------------
def _run_cli(tmp_path, signals):
    out = tmp_path / "out"
    err = tmp_path / "stderr.txt"
    cmd = [
        sys.executable,
        "-m",
        "cdpr_rt.cli",
        "run",
        "--rig",
        str(RIG),
        "--lockstep",
        "--duration",
        "30",
        "--quiet",
        "--out",
        str(out),
        "--telemetry-port",
        str(free_port()),
    ]
    with open(err, "wb") as ef:
        p = subprocess.Popen(
            cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=ef, stdin=subprocess.DEVNULL, start_new_session=True
        )
    try:
        deadline = time.monotonic() + 90.0
        while b"pretension reached" not in err.read_bytes():
            assert p.poll() is None, err.read_text()
            assert time.monotonic() < deadline, "the run never reached the running state"
            time.sleep(0.05)
        time.sleep(0.5)
        for dt in signals:
            time.sleep(dt)
            p.send_signal(signal.SIGINT)
        rc = p.wait(90.0)
    finally:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)
    return rc, out, err.read_text()


def test_sigint_takes_the_safe_stop(tmp_path):
    rc, out, err = _run_cli(tmp_path, [0.0])
    assert rc == 130, err
    res = json.loads((out / "result.json").read_text())
    assert res["state"] == "stopped" and res["faults"] == []
    kinds = [e[2] for e in res["events"]]
    # the graceful stop to its end: the simulated rig's winches have brakes, so the pose is held, then disabled
    assert any("SIGINT" in k for k in kinds) and any("brakes take the load" in k for k in kinds), kinds
    drives = res["sim_robot"]["drives"]
    assert all("OPERATION ENABLED" not in d for d in drives), drives


def test_second_sigint_skips_the_ramp_but_disables(tmp_path):
    rc, out, err = _run_cli(tmp_path, [0.0, 0.1])
    assert rc == 130, err
    res = json.loads((out / "result.json").read_text())
    kinds = [e[2] for e in res["events"]]
    assert not any("ramped down" in k or "brakes take the load" in k for k in kinds), kinds
    assert any("fast stop" in k for k in kinds), kinds
    assert "skipping the ramp" in err
    drives = res["sim_robot"]["drives"]
    assert all("OPERATION ENABLED" not in d for d in drives), drives


# ---- 10. a trajectory request lasting 1e300 s: bounded work, and it says so ------------------------------------
def test_trajectory_of_1e300_seconds_is_refused_quickly():
    rig = load_rig(RIG)
    q0 = [float(x) for x in rig.trajectory["q0"]]
    box = {}
    th = threading.Thread(target=lambda: box.update(r=validate_trajectory(rig, [0.0, 1e300], [q0, q0])), daemon=True)
    th.start()
    th.join(30.0)
    assert not th.is_alive(), "the validator did not return"
    ok, msg = box["r"]
    assert not ok and "cap" in msg and "not checked" in msg, msg
    ch = CommandChannel(enabled=True, trajectory_validator=lambda t, q: validate_trajectory(rig, t, q), dof=3)
    ok, reply = ch.handle("trajectory", json.dumps({"poses": [{"t": 0, "q": q0}, {"t": 1e300, "q": q0}]}).encode())
    assert not ok and "longest trajectory" in reply["error"], reply
    # a short request is sampled inside its intervals: 30 cm in 10 ms is refused for its speed (a check at
    # 10 ms steps saw only the two ends, where the spline is at rest)
    ok, msg = validate_trajectory(rig, [0.0, 0.01], [q0, [q0[0] + 0.3, q0[1], q0[2]]])
    assert not ok and "speed" in msg, msg
    # one within the cap is still checked to the end
    ok, msg = validate_trajectory(rig, [0.0, 5.0], [q0, [0.12, 0.55, 0.0]])
    assert ok and "501 samples" in msg, msg


# ---- the drivers' own checks, without a bus (both protocols) --------------------------------------------------
@pytest.mark.parametrize("protocol", ["cia402", "odrive"])
def test_drivers_refuse_impossible_speeds_and_report_state_changes_once_armed(protocol):
    rig = make_rig(protocol)
    d = make_drives(rig)
    d.max_omega = 50.0
    gear = d.axes[0].gear_ratio
    if protocol == "cia402":
        k = 2 * math.pi / 1000.0 / gear  # pulley rad/s per velocity count
        feedback = lambda vel: ("drives_a", 0x181, struct.pack("<Hi", SW_ENABLED, round(vel / k)))  # noqa: E731
        leave = ("drives_a", 0x181, struct.pack("<Hi", 0x0240, 0))
        before = ("drives_a", 0x701, b"\x00")  # boot-up heartbeat, before arming: a notice only
    else:
        feedback = lambda vel: (
            "drives_a",
            can_id(1, CMD_GET_ENCODER_ESTIMATES),  # noqa: E731
            struct.pack("<ff", 0.0, vel * gear / (2 * math.pi)),
        )
        leave = ("drives_a", can_id(1, CMD_HEARTBEAT), struct.pack("<IBBBx", 0, 1, 0, 0))  # IDLE, no error
        before = leave

    def give(f):
        assert d.handle(f[0], can.Message(arbitration_id=f[1], data=f[2], is_extended_id=False), 1.0)

    give(feedback(40.0))
    assert d.omega[0] == pytest.approx(40.0, rel=1e-6) and d.last_rx[0] == 1.0
    d.last_rx[0] = 0.5
    give(feedback(60.0))  # beyond the winch: not a reading
    assert d.counters["implausible"] == 1 and d.omega[0] == pytest.approx(40.0, rel=1e-6) and d.last_rx[0] == 0.5
    give(before)
    assert d.device_fault is None and len(d.notices) == 1 and "node 1" in d.notices[0]
    d.armed = True
    give(leave)
    trig, text = d.device_fault
    assert trig == "drive_state" and "node 1" in text
    assert ("SWITCH ON DISABLED" in text) if protocol == "cia402" else ("IDLE" in text)
