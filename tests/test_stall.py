"""The stall check (cdpr_rt/safety/stall.py) with numbers, the supervisor's stall trigger, and in lockstep: a
start fixture that never lets go is the stall fault within stall_time of running, with its reason; a robot with
stiff gains leaves the fixture at the end of the pretension ramp (sim_bus/sim_robot/fixture.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cdpr_rt.config import load_rig
from cdpr_rt.runtime.loop import Runtime
from cdpr_rt.safety.stall import StallCheck
from cdpr_rt.safety.supervisor import SafetyConfig, Supervisor
from sim_bus.rig import simulated_rig
from sim_bus.sim_robot import SimRobotControl
from tests.conftest import run_in_thread
from tests.lockstep_rig import LOCKSTEP_TIMEOUT, MISS_WAIT, RIG, run_fault

T = 0.001
RP = 0.04
V_PATH = 2 * math.pi * 0.25 / 30.0  # m/s: the default rig's circle (0.25 m radius, 30 s)


def _check(**kw) -> StallCheck:
    args = dict(stall_time=1.0, motion=0.002, path=0.01, error=0.05, pulley_radius=RP)
    args.update(kw)
    return StallCheck(**args)


def _path(t):
    """The default rig's circle from its start: (0.25, 0.5) counter-clockwise."""
    w = 2 * math.pi * t / 30.0
    return [0.25 * math.cos(w), 0.5 + 0.25 * math.sin(w), 0.0]


def _run(chk, n, q_of, omega_of, t0=0.0):
    """n cycles of T from t0; returns (cycle index, reason) of the first stall, else (None, None)."""
    for k in range(n):
        t = t0 + k * T
        q, qd = q_of(t), _path(t)
        r = chk.update(t, q, qd, omega_of(t), math.dist(q, qd))
        if r is not None:
            return k, r
    return None, None


def test_a_held_platform_on_a_moving_path_is_a_stall_after_exactly_stall_time():
    chk = _check()
    q0 = [0.1, 0.55, 0.0]
    rng = np.random.default_rng(1)
    k, reason = _run(chk, 3000, lambda t: (np.array(q0) + rng.normal(0, 2e-4, 3)).tolist(), lambda t: [0.0] * 4)
    # the window opens at the first call (k = 0): the stall is the cycle at 1.000 s, not one later
    assert k == 1000, k
    # the path moved 1 s x 52.4 mm/s along the circle (chord ~ arc): in the reason, with the error
    assert "no motion for 1.00 s" in reason and "desired pose moved 52.3 mm" in reason, reason
    e1 = math.dist(q0, _path(1.0))  # (the pose handed in has 0.2 mm of noise)
    assert float(reason.split("tracking error ")[1].split(" mm")[0]) == pytest.approx(e1 * 1e3, abs=1.0), reason
    assert "held or the winches are blocked" in reason


def test_the_first_window_counts_from_the_start_of_running():
    """reset(t_start): the cycle the pretension was reached (its command the ramp's last) opens the window; the
    first law cycle, one period later, is the first update."""
    chk = _check()
    chk.reset(0.5)
    k, reason = _run(chk, 2000, lambda t: [0.1, 0.55, 0.0], lambda t: [0.0] * 4, t0=0.501)
    assert 0.501 + k * T == pytest.approx(1.5), k
    assert reason.startswith("no motion for 1.00 s")


def test_a_tracking_robot_never_stalls():
    """The robot on the path (lagging 20 mm, vision noise), the winches turning as the cable lengths change."""
    chk = _check()
    rng = np.random.default_rng(2)
    # a winch speed of the order of the path's (v / r_p), varying: cable i changes length at v cos(w t + i)
    k, _ = _run(
        chk,
        30000,
        lambda t: (np.array(_path(t - 0.4)) + rng.normal(0, 2e-4, 3)).tolist(),
        lambda t: [V_PATH / RP * math.cos(2 * math.pi * t / 30 + i) for i in range(4)],
    )
    assert k is None


def test_the_pose_alone_or_the_encoders_alone_moving_is_not_a_stall():
    # pose moves, encoders read zero (a rig whose winch feedback is stale is another fault's business)
    chk = _check()
    assert _run(chk, 5000, lambda t: _path(t - 0.2), lambda t: [0.0] * 4)[0] is None
    # encoders turn (3 mm of cable in 0.5 s), pose frozen (the vision stuck: vision_timeout's business)
    chk = _check()
    w = 0.006 / RP
    assert _run(chk, 5000, lambda t: [0.1, 0.55, 0.0], lambda t: [w, -w, w, -w])[0] is None


def test_a_still_robot_on_a_still_path_is_not_a_stall_unless_far_from_it():
    hold = [0.2, 0.5, 0.0]
    chk = _check()
    for k in range(5000):  # holding the pose, 1 mm off: quiet windows, one after another
        assert chk.update(k * T, [0.201, 0.5, 0.0], hold, [0.0] * 4, 0.001) is None
    # stuck 60 mm from a target that does not move: the law asks for motion (error >= stall_error)
    chk = _check()
    r = None
    for k in range(2000):
        r = chk.update(k * T, [0.26, 0.5, 0.0], hold, [0.0] * 4, 0.06)
        if r is not None:
            break
    assert k == 1000 and "tracking error 60.0 mm" in r and "desired pose moved 0.0 mm" in r


def test_a_robot_that_stops_mid_run_is_reported_stall_time_after_its_last_motion():
    chk = _check()
    t_stop = 3.0
    q_stop = _path(t_stop - 0.3)

    def q_of(t):
        return _path(t - 0.3) if t < t_stop else q_stop

    def om(t):
        return [V_PATH / RP] * 4 if t < t_stop else [0.0] * 4

    k, reason = _run(chk, 8000, q_of, om)
    # the last motion beyond 2 mm started the window no earlier than 2 mm / 52 mm/s before the stop
    t_stall = k * T
    assert t_stop + 1.0 - 0.002 / V_PATH - 2 * T <= t_stall <= t_stop + 1.0 + T, t_stall
    assert reason.startswith("no motion for 1.0")


def test_the_winches_integrate_their_speed_with_the_real_interval_and_per_cable_radii():
    """A winch turning slowly, 1.5 mm of cable per second: still (below 2 mm) within a window, but a stall only
    after the window; with 3 mm/s it moved. Calls 2 ms apart (missed cycles) integrate the same."""
    for dt in (T, 2 * T):
        chk = _check(pulley_radius=[RP, RP, 0.02, RP])
        k_stall = None
        for k in range(int(1.5 / dt)):
            t = k * dt
            # cable 3 has a 20 mm pulley: 1.5 mm/s of cable at 0.075 rad/s
            r = chk.update(t, [0.1, 0.55, 0.0], _path(t), [0.0, 0.0, 0.0015 / 0.02, 0.0], 0.15)
            if r is not None:
                k_stall = k
                break
        assert k_stall is not None and k_stall * dt == pytest.approx(1.0, abs=1e-9)
        assert "at most 1.50 mm of cable" in r, r
        chk = _check(pulley_radius=[RP, RP, 0.02, RP])
        for k in range(int(3.0 / dt)):
            t = k * dt
            assert chk.update(t, [0.1, 0.55, 0.0], _path(t), [0.0, 0.0, -0.003 / 0.02, 0.0], 0.15) is None


def test_off_and_bad_settings():
    chk = _check(stall_time=0.0)
    assert _run(chk, 3000, lambda t: [0.1, 0.55, 0.0], lambda t: [0.0] * 4)[0] is None
    for bad in (dict(stall_time=-1.0), dict(motion=0.0), dict(path=-0.01), dict(error=0.0)):
        with pytest.raises(ValueError):
            _check(**bad)


def test_the_supervisor_trips_stall_with_the_reason():
    sup = Supervisor(SafetyConfig(), T)
    kw = dict(
        vision_age=0.0,
        loadcell_age=0.0,
        drive_age=0.0,
        tension_min=20.0,
        tension_max=50.0,
        n_saturated=0,
        error_norm=0.2,
        feasible=True,
        bus_off=None,
        drive_fault=None,
        overrun=False,
    )
    assert sup.check(cycle=1, t=0.001, **kw) is None
    f = sup.check(cycle=2, t=0.002, stall="no motion for 1.00 s while asked to move", **kw)
    assert f.trigger == "stall" and f.reason == "no motion for 1.00 s while asked to move" and f.cycle == 2
    assert sup.state.name == "FAULT"


# ---- lockstep -----------------------------------------------------------------------------------------------


def test_lockstep_a_fixture_that_never_lets_go_is_a_stall_within_one_second_of_running(tmp_path):
    """The fixture jammed from t = 0 (the robot's `fixture` fault): the pretension ramp (0.5 s here), then the
    law runs against a platform that never moves. The stall fault comes stall_time (1 s) after the first running
    cycle, not the tracking-error limit 11 s later; the robot never left the fixture and the safe stop ran."""
    r = run_fault(tmp_path, inject=[(0.0, "fixture", {"on": True})], duration=4.0, ideal=False)
    res = r.result
    assert r.trigger == "stall", res["faults"]
    run_t0 = res["run_t0"]
    assert run_t0 == pytest.approx(0.5, abs=0.002)  # LOCKSTEP_SAFETY arm_ramp_time
    assert 0.0 < r.t_fault - run_t0 <= 1.0 + 1e-6, (r.t_fault, run_t0)
    reason = r.fault["reason"]
    assert reason.startswith("no motion for 1.00 s") and "held or the winches are blocked" in reason, reason
    # the desired pose moved ~52 mm in that second: the reason says how much (the circle at 52.4 mm/s)
    moved = float(reason.split("desired pose moved ")[1].split(" mm")[0])
    assert 45.0 < moved < 55.0, reason
    st = r.robot_final
    assert st is not None and st["released_at"] is None and st["frozen"] and st["faults"]["fixture"]
    assert st["q"] == pytest.approx([0.1, 0.55, 0.0], abs=1e-12)  # it never moved
    r.assert_safe_end()


STIFF = """extends = "{base}"
[control.outer]
kp = [40.0, 40.0, 2.0]
kd = [60.0, 60.0, 3.0]
alpha1 = 2.0
sigma1 = 0.001
"""


def test_lockstep_stiff_gains_leave_the_fixture_at_pretension_and_never_stall(tmp_path):
    """Stiff gains (Kp = 40, Kd = 60): the law's pretension at t = 0 pulls towards the path (the start pose is
    158 mm off it), so the cables never balance gravity on the fixture; the arming step lets the platform go once
    the ramp has reached the pretension (release_after = arm_ramp_time, 1 s), and it then moves towards the
    path under the cable forces: no stall, no fault."""
    path = tmp_path / "stiff.toml"
    path.write_text(STIFF.format(base=RIG))
    rig = load_rig(path)
    rig.raw.pop("telemetry", None)
    with simulated_rig(
        path,
        rig,
        make_runtime=Runtime,
        lockstep=True,
        ideal=False,
        workdir=tmp_path,
        lockstep_timeout=LOCKSTEP_TIMEOUT,
        lockstep_miss_wait=MISS_WAIT,
    ) as (rt, sim):
        with SimRobotControl(sim.socket, timeout=10.0) as ctl:
            ctl.wait_ready(30.0)
            th, box = run_in_thread(rt, 2.5)
            th.join(240.0)
            assert not th.is_alive() and "error" not in box, box.get("error")
            st = ctl.status()
    res = box["result"]
    assert res["faults"] == [], res["faults"]
    assert st["released_by"] == "pretension", st["released_by"]
    # released with the last ramp command (the full pretension), the round of the first running cycle
    assert st["released_at"] == pytest.approx(res["run_t0"], abs=0.0015), (st["released_at"], res["run_t0"])
    # it moved towards the path (the law pulls 158 mm): far beyond any stall limit, closer to the path
    q = np.array(st["q"])
    assert np.abs(q[:2] - [0.1, 0.55]).max() > 0.02, q
    assert math.dist(q[:2], _path(st["t"] - res["run_t0"])[:2]) < math.dist([0.1, 0.55], _path(0.0)[:2])
