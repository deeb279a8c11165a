"""Every supervisor trigger driven into the real Runtime on the simulated rig, in lockstep: the fault injected
through the simulated robot (or the hub, or the robot's death), then the safe sequence checked end to end.

Lockstep is deterministic and independent of the machine's speed: these tests never skip. Each case checks
  - the one fault latched, with its trigger, detected within the trigger's limit (in simulated time);
  - the supervisor's states: configured -> arming -> running -> fault, and nothing after;
  - every cycle's command (the telemetry ring): the last running command held for hold_time, then a linear
    ramp to zero over ramp_time (fault_action = "hold"), or zero at once after a quick stop ("zero");
  - the last command on the bus (a listening client): zero torque with controlword "shutdown" (0x06) to every
    drive that can still be reached, and what the emulated drives ended in (not OPERATION ENABLED, zero torque).
The harness is tests/lockstep_rig.py; the injection commands are documented in docs/sim_robot.md.
"""

from __future__ import annotations

import numpy as np
import pytest

from cdpr_rt.config import load_rig
from cdpr_rt.safety.supervisor import State
from sim_bus.sim_robot import SimRobot
from tests.lockstep_rig import LOCKSTEP_SAFETY, RIG, run_fault

pytestmark = pytest.mark.slow

T = 0.001
T_INJECT = 1.0  # simulated s: arming (0.5 s ramp) done, half a second of tracking
CW_SHUTDOWN = 0x06
CW_QUICK_STOP = 0x02
LIMIT = LOCKSTEP_SAFETY

# name: (injections, trigger, detection window after the injection in simulated s (lo, hi), run options)
CASES = {
    "stale_vision": (
        [(T_INJECT, "stop_vision", {})],
        "vision_timeout",
        # the last pose sent is the capture at T_INJECT - 1/200 s at the latest
        (LIMIT["vision_timeout"] - 0.005, LIMIT["vision_timeout"] + 0.005 + 2 * T),
        {},
    ),
    "silent_load_cells": (
        [(T_INJECT, "silence_loadcells", {})],
        "loadcell_timeout",
        (LIMIT["loadcell_timeout"], LIMIT["loadcell_timeout"] + 2 * T),
        {},
    ),
    "silent_drive": (
        [(T_INJECT, "silence_drive", {"axis": 2})],
        "drive_timeout",
        (LIMIT["drive_timeout"], LIMIT["drive_timeout"] + 2 * T),
        {},
    ),
    "drive_fault": ([(T_INJECT, "drive_fault", {"axis": 1})], "drive_fault", (0.0, 2 * T), {}),
    "drive_fault_zero_action": (
        [(T_INJECT, "drive_fault", {"axis": 1})],
        "drive_fault",
        (0.0, 2 * T),
        {"safety": {"fault_action": "zero"}},
    ),
    # winches without brakes: the held torque ramps down before the disable
    "drive_fault_no_brakes": (
        [(T_INJECT, "drive_fault", {"axis": 1})],
        "drive_fault",
        (0.0, 2 * T),
        {"actuator": {"brake": False}},
    ),
    "bus_off": ([(T_INJECT, "hub", {"request": "bus_off", "channel": "drives_b"})], "bus_off", (0.0, 2 * T), {}),
    # the sensor bus bus-off: the load cells' frames are lost, the drive buses carry the safe sequence
    "bus_off_sensor_bus": (
        [(T_INJECT, "hub", {"request": "bus_off", "channel": "sensors"})],
        "bus_off",
        (0.0, 2 * T),
        {},
    ),
    # a babbling node: 5 frames a round for 20 rounds; the supervisor tolerates 50 per second (leaky bucket)
    "unknown_id_frames": (
        [(T_INJECT, "inject_frames", {"bus": "sensors", "id": 0x5A5, "data": [0] * 8, "count": 5, "rounds": 20})],
        "bad_frames",
        (0.0, 20 * T),
        {},
    ),
    # the drives' TPDO1 id with one byte (wrong DLC) and a load-cell id with a 3-byte payload (garbage)
    "wrong_dlc_frames": (
        [
            (T_INJECT, "inject_frames", {"bus": "drives_a", "id": 0x181, "data": [1], "count": 3, "rounds": 30}),
            (T_INJECT, "inject_frames", {"bus": "sensors", "id": 0x050, "data": [0xFF] * 3, "count": 2, "rounds": 30}),
        ],
        "bad_frames",
        (0.0, 30 * T),
        {},
    ),
    # a load-cell channel that reads zero (its gain lost): below tension_floor for tension_cycles cycles
    "tension_low": ([(T_INJECT, "loadcell_error", {"axis": 0, "scale": 0.0})], "tension_low", (20 * T, 22 * T), {}),
    # a channel reading 200 N high (the ceiling lowered into the amplifier's range, +-327 N at 0.01 N/bit)
    "tension_high": (
        [(T_INJECT, "loadcell_error", {"axis": 1, "offset": 200.0})],
        "tension_high",
        (20 * T, 22 * T),
        {"safety": {"tension_ceiling": 150.0}},
    ),
    # a 100 N sideways push for 1 s: the error passes max_error (0.3 m); slack cables, clamped motors and an
    # infeasible wrench, which such a push also brings, are let through (their limits out of the way)
    "tracking_error": (
        [(T_INJECT, "push", {"force": [100.0, 0.0, 0.0], "duration": 1.0})],
        "tracking_error",
        (T, 1.0),
        {"safety": {"tension_floor": 0.0, "infeasible_cycles": 100000, "saturation_time": 50.0}},
    ),
    # 120 N up for 1 s with the drives clamped at 7 N m (175 N of cable tension; tracking needs up to 5.5 N m):
    # the lower cables' motors at the limit for saturation_time (0.2 s)
    "saturation": (
        [(T_INJECT, "push", {"force": [0.0, 120.0, 0.0], "duration": 1.0})],
        "saturation",
        (0.2, 1.0),
        {
            "safety": {"max_error": 5.0, "infeasible_cycles": 100000, "tension_floor": 0.0},
            "actuator": {"max_torque": 7.0},
        },
    ),
    # 600 N down: no tensions within [t_min, t_max] balance it (the wrench is infeasible); the load cells saturate
    # on the way (their readings then count as missing), so their timeout is moved out of the way too
    "workspace": (
        [(T_INJECT, "push", {"force": [0.0, -600.0, 0.0], "duration": 1.0})],
        "workspace",
        (50 * T, 1.0),
        {
            "safety": {
                "max_error": 50.0,
                "saturation_time": 50.0,
                "loadcell_timeout": 5.0,
                "tension_cycles": 100000,
                "tension_floor": 0.0,
            }
        },
    ),
}


def _check_safe_sequence(run, trigger, window, fault_action):
    res, rt = run.result, run.runtime
    sf = rt.safety
    # one fault, this trigger, detected within its window after the injection (simulated time)
    assert res["state"] == "fault", res["faults"]
    assert [f["trigger"] for f in res["faults"]] == [trigger], res["faults"]
    f = run.fault
    lo, hi = window
    assert run.t_inject + lo - 1e-9 <= f["t"] <= run.t_inject + hi + 1e-9, (f, run.t_inject, window)
    # the supervisor's transitions, in order, and nothing after the fault
    assert [s.split(":")[0] for s in run.states] == ["configured -> arming", "arming -> running", "running -> fault"], (
        run.states
    )
    assert run.states[-1] == f"running -> fault: {trigger}"
    assert rt.supervisor.state == State.FAULT
    # every cycle's state: arming, then running, then fault to the end (the ring holds every cycle)
    st = run.samples["state"]
    assert st[0] == State.ARMING and st[-1] == State.FAULT
    changes = st[np.r_[True, st[1:] != st[:-1]]].tolist()
    assert changes == [State.ARMING, State.RUNNING, State.FAULT], changes
    t, tau = run.samples["t"], run.samples["tau_m"]
    i_trip = int(np.argmax(st == State.FAULT))
    assert t[i_trip] == pytest.approx(f["t"])
    # the last command that passed every check (the cycle before the trip) is the one held
    hold = tau[i_trip - 1]
    assert np.abs(hold).max() > 0.1  # a real pretension, not an idle drive
    after = slice(i_trip + 1, None)
    ta, tau_a = t[after], tau[after]
    if fault_action == "zero":
        # the quick stop, then zero torque (no hold, no ramp of ours) until the drives report their power
        # stage off (their own quick-stop ramp), at most ramp_time
        assert np.all(tau_a == 0.0), tau_a
        assert 0 < ta.size < round(sf.ramp_time / T), ta.size
        assert not any(rt.drives.powered()), rt.drives.axis_state_names()
        assert np.all(rt.last_command == 0.0)
    else:
        el = ta - ta[0]
        if rt.brakes:
            # winches with brakes: every cycle holds the command, then the drives are disabled from it (no
            # ramp to slack cables); hold_time of cycles, give or take the one at el == hold_time (rounding)
            np.testing.assert_array_equal(tau_a, np.broadcast_to(hold, tau_a.shape))
            assert abs(ta.size - round(sf.hold_time / T)) <= 1, ta.size
            assert res["t_end"] == pytest.approx(ta[0] + sf.hold_time, abs=1.5 * T)
            np.testing.assert_array_equal(rt.last_command, hold)
        else:
            held = el < sf.hold_time - 1e-9
            assert held.sum() == round(sf.hold_time / T)
            np.testing.assert_array_equal(tau_a[held], np.broadcast_to(hold, tau_a[held].shape))
            s = 1.0 - (el[~held] - sf.hold_time) / sf.ramp_time
            np.testing.assert_allclose(tau_a[~held], s[:, None] * hold[None, :], atol=1e-12)
            assert s.min() > 0.0 and s.min() <= T / sf.ramp_time + 1e-9  # ramped down to the last step
            assert res["t_end"] == pytest.approx(ta[0] + sf.hold_time + sf.ramp_time, abs=1.5 * T)
            assert np.all(rt.last_command == 0.0)  # what the loop sent last: zero torque
        # the whole sequence ran on the loop's own clock, cycle by cycle
        assert np.all(np.diff(ta) == pytest.approx(T))


def _check_bus_and_drives(run, dead_nodes=(), faulted_axis=None, robot_alive=True, quick_stop=False):
    """The drives' last command frames on the bus, and the emulated drives' final state."""
    frames = run.bus_frames
    for node, seq in frames.items():
        assert seq, f"no RPDO1 to node {node} on the bus"
        if node in dead_nodes:
            continue
        cw, raw = seq[-1]
        assert (cw, raw) == (CW_SHUTDOWN, 0), (node, seq[-3:])
        if quick_stop:
            assert (CW_QUICK_STOP, 0) in seq[-3:], (node, seq[-3:])
    if not robot_alive:
        assert run.robot_final is None
        return
    st = run.robot_final
    assert st is not None, "the simulated robot did not answer after the run"
    for i, d in enumerate(st["drives"]):
        if i == faulted_axis:
            assert d.startswith("FAULT"), st["drives"]
        else:
            assert not d.startswith("OPERATION ENABLED"), st["drives"]
    assert np.all(np.asarray(st["tau_m"]) == 0.0), st["tau_m"]


@pytest.mark.parametrize("case", list(CASES))
def test_fault_goes_safe_in_lockstep(case, tmp_path):
    inject, trigger, window, opts = CASES[case]
    run = run_fault(tmp_path, inject=inject, duration=4.0, **opts)
    action = opts.get("safety", {}).get("fault_action", "hold")
    _check_safe_sequence(run, trigger, window, action)
    c = run.result["counters"]
    if case == "bus_off":
        # the bus-off bus carries nothing more (the hub rejects what is sent); its drives keep the last torque
        # that reached them (a drive-side RPDO / heartbeat watchdog is what stops those on a rig); the robot's
        # lockstep rounds stop with it, so its state is not the rig's: only the healthy bus is checked
        dead = {a.node for a in run.runtime.drives.axes if a.bus == "drives_b"}
        n_before = round(T_INJECT / T)
        for node in dead:
            assert len(run.bus_frames[node]) <= n_before + 10, len(run.bus_frames[node])
        for node, seq in run.bus_frames.items():
            if node not in dead:
                assert seq[-1] == (CW_SHUTDOWN, 0)
        assert c["lockstep_misses"] > 0
        return
    _check_bus_and_drives(run, faulted_axis=1 if case.startswith("drive_fault") else None, quick_stop=action == "zero")
    if trigger == "bad_frames":
        unclaimed = sum(x["unclaimed"] for x in c["router"].values())
        assert unclaimed + c["drives"]["bad_dlc"] + c["loadcells"]["bad_dlc"] > run.runtime.safety.bad_frame_limit
        if case == "unknown_id_frames":
            assert unclaimed > run.runtime.safety.bad_frame_limit
        else:
            assert c["drives"]["bad_dlc"] > 0 and c["loadcells"]["bad_dlc"] > 0, c
        # counted and dropped: the good frames went on being used until the trip (no sensor timed out)
        assert "frames above" in run.fault["reason"]
    if case == "silent_load_cells":
        # the robot answered every round but without the load cells: the loop ran on without them
        assert c["lockstep_misses"] >= round(LIMIT["loadcell_timeout"] / T)
    elif case == "bus_off_sensor_bus":
        assert run.fault["reason"] == "bus sensors is bus-off" and c["lockstep_misses"] > 0
    else:
        assert c["lockstep_misses"] == 0


def test_simulated_robot_killed_goes_safe_in_lockstep(tmp_path):
    """The robot process SIGKILLed while running: its frames stop at once (drive feedback and load cells); the
    loop's lockstep wait gives up after Runtime(lockstep_timeout) and runs on, so the supervisor sees both
    silences on the simulated clock and the load cells' (checked first) trips, 20 ms after the last frame."""
    t_kill = T_INJECT
    run = run_fault(tmp_path, kill_robot_at=t_kill, duration=4.0)
    f = run.result["faults"]
    # the signal is sent once the loop's clock reads t_kill; the robot may have answered one more round or one
    # less by then (its last frame at t_kill +- T), so the window is loadcell_timeout after that
    _check_safe_sequence(run, "loadcell_timeout", (LIMIT["loadcell_timeout"] - 2 * T, 0.5), "hold")
    assert "no load-cell frame" in f[0]["reason"]
    # the loop kept commanding: zero torque and shutdown went out on every drive bus, with no robot to apply it
    _check_bus_and_drives(run, robot_alive=False)
    assert run.result["counters"]["lockstep_misses"] >= round(LIMIT["loadcell_timeout"] / T)


def test_overruns_go_safe_in_lockstep(tmp_path):
    """Lockstep has no deadlines; Runtime(lockstep_stall=f) makes cycle k overrun by f(k) periods, as a slow
    real-time cycle does: its command goes out for f(k) + 1 robot rounds (the drives hold it; the plant
    advances f(k) + 1 periods) and the loop skips f(k) cycles. From cycle 1000 on, overrun_limit (10) cycles
    each one period late, in a row: the tenth trips ``overruns``."""
    k0 = round(T_INJECT / T)
    n = LIMIT["overrun_limit"]

    def stall(k):
        return 1 if k0 <= k < k0 + 2 * n else 0  # cycles k0, k0 + 2, ..., k0 + 2 (n - 1)

    run = run_fault(tmp_path, stall=stall, duration=4.0)
    # cycle k0 overruns into k0 + 2, ...: the n-th late cycle in a row is at k0 + 2 n (2 periods per cycle)
    run.t_inject = k0 * T
    _check_safe_sequence(run, "overruns", (2 * n * T, 2 * n * T + 2 * T), "hold")
    assert f"{n} deadline misses in a row" in run.fault["reason"]
    c = run.result["counters"]
    assert c["overruns"] == n and c["lockstep_misses"] == 0
    # the stalled stretch: every skipped cycle is missing from the ring, none was run twice
    t = run.samples["t"]
    gaps = np.round(np.diff(t) / T).astype(int)
    assert set(gaps.tolist()) == {1, 2}
    assert np.count_nonzero(gaps == 2) == c["overruns"]
    _check_bus_and_drives(run)
    # the robot advanced one period per round: its clock is the loop's (stalled rounds included)
    # (then the disable, one round more with brakes, two without; and the robot's own run while its brakes close)
    rounds_after = 1 if run.runtime.brakes else 2
    assert run.robot_final["t"] == pytest.approx(
        run.result["t_end"] + rounds_after * T + run.robot_final.get("free_run_s", 0.0), abs=1e-9
    )


def test_fault_injection_commands_act_on_the_plant_and_refuse_bad_input():
    """The robot's fault-injection part alone (no hub: the robot is not opened)."""

    def fresh():
        r = SimRobot(load_rig(RIG), socket_path="/nonexistent/hub.sock", mode="lockstep", ideal=True)
        r.frozen = False  # off the fixture: slack cables (no torque), the platform falls
        return r

    base, pushed = fresh(), fresh()
    f = [20.0, -5.0, 0.5]
    assert pushed.command({"cmd": "push", "force": f, "duration": 0.05})["ok"]
    assert pushed.stepper is None  # the numpy plant integrates while a push acts
    # the same state, the same torques: the push adds M^-1 f to the acceleration (planar, phi = 0:
    # M = diag(m, m, I))
    p0, p1 = base.plant, pushed.plant
    tau_m = np.full(4, 2.0)
    _, a0 = p0._deriv(0.3, p0.q, np.zeros(3), tau_m)
    _, a1 = p1._deriv(0.3, p1.q, np.zeros(3), tau_m)
    b = p0.body
    np.testing.assert_allclose(
        a1 - a0, np.array(f) / [b.mass, b.mass, float(np.ravel(b.inertia)[0])], rtol=1e-9, atol=1e-12
    )
    for _ in range(50):
        pushed._advance(0.001)
    assert pushed.stepper is None  # (50 ms of push: the tick at t = 0.05 ends it)
    pushed._advance(0.001)  # the push has ended: the scalar stepper again
    assert pushed.stepper is not None and pushed.status()["faults"]["push"] is None
    # a load-cell channel's gain and zero
    r = fresh()
    r.plant.tau[:] = [10.0, 20.0, 30.0, 40.0]
    r.command({"cmd": "loadcell_error", "axis": 1, "scale": 0.5, "offset": 3.0})
    np.testing.assert_allclose(r._loadcell_error(r.plant.tau), [10.0, 13.0, 30.0, 40.0])
    r.command({"cmd": "clear"})
    np.testing.assert_allclose(r._loadcell_error(r.plant.tau), r.plant.tau)
    # scheduled: applied at the first advance at or after its time, not before
    r.command({"cmd": "at", "t": 0.0025, "do": {"cmd": "stop_vision"}})
    r._advance(0.001)
    r._advance(0.001)
    assert not r.vision_stopped
    r._advance(0.001)
    r._advance(0.001)
    assert r.vision_stopped and r.status()["faults"]["scheduled"] == 0
    for bad in (
        {"cmd": "push", "force": [1.0, 2.0]},
        {"cmd": "push", "force": [float("nan"), 0.0, 0.0]},
        {"cmd": "at", "t": 1.0, "do": {"cmd": "at", "t": 2.0}},
        {"cmd": "at", "t": 1.0},
        {"cmd": "inject_frames", "bus": "nope", "id": 1},
        {"cmd": "loadcell_error", "axis": 9, "scale": 0.0},
    ):
        with pytest.raises((ValueError, KeyError)):
            r.command(bad)
