"""The safe-action state machine alone (cdpr_rt/safety/safe_action.py): every transition and every stop path of
docs/architecture.md "How every stop ends", with the torque commanded at each step.

The machine is driven here as the loop's act phase drives it: ``step(t)`` each cycle, the torque by the mode it
returns (LAW: the law's command, HELD: scale x held, PRETENSION: scale x the pretension, ZERO: 0), the cycle's
command sent unless the machine ended the run before it (``end_now``). Times are multiples of a period of
0.125 s, so every figure below is exact in binary floating point.
"""

from __future__ import annotations

import numpy as np
import pytest

from cdpr_rt.safety import safe_action as sa
from cdpr_rt.safety.safe_action import Mode, Phase, SafeAction
from cdpr_rt.safety.supervisor import SafetyConfig

T = 0.125
LAW = np.array([10.0, 20.0, 30.0, 40.0])  # what the control law commands (N m at the motor)
PRE = np.array([2.0, 4.0, 6.0, 8.0])  # the pretension


def machine(**kw):
    cfg = dict(hold_time=0.5, stop_hold_time=0.25, ramp_time=1.0, arm_ramp_time=0.5, fault_action="hold", brakes=False)
    cfg.update(kw)
    return SafeAction(4, **cfg)


def command(m: SafeAction, mode: Mode) -> np.ndarray:
    if mode == Mode.LAW:
        return LAW.copy()
    if mode == Mode.HELD:
        return m.held * m.scale
    if mode == Mode.PRETENSION:
        return m.scale * PRE
    return np.zeros(4)


def cycle(m: SafeAction, k: int, fast=False, powered=True):
    """One cycle at t = k T: (mode, torque, transition, phase after)."""
    mode = m.step(k * T, fast, powered)
    tau = command(m, mode)
    if m.transition in (sa.HOLD_DONE, sa.BRAKES_TAKE) and mode == Mode.LAW:
        m.hold_from(tau)  # the law's last command is what the ramp scales
    return mode, tau, m.transition, m.phase


def arm(m: SafeAction, k0: int = 0) -> int:
    """Arming with the first pose at cycle k0; returns the cycle at which RUNNING was reached."""
    k = k0
    m.pose_known(k * T)
    while True:
        mode, tau, tr, ph = cycle(m, k)
        if ph == Phase.RUNNING:
            return k
        k += 1


# ---- arming ------------------------------------------------------------------------------------------------


def test_arming_commands_zero_until_a_pose_then_ramps_to_the_pretension():
    m = machine()
    for k in range(3):  # no pose yet: zero torque
        mode, tau, tr, ph = cycle(m, k)
        assert mode == Mode.ZERO and np.all(tau == 0.0) and tr is None and ph == Phase.ARMING
    m.pose_known(3 * T)
    assert m.transition == sa.POSE_KNOWN
    scales = []
    for k in range(3, 8):
        mode, tau, tr, ph = cycle(m, k)
        assert mode == Mode.PRETENSION
        scales.append(m.scale)
        np.testing.assert_array_equal(tau, m.scale * PRE)
        if k < 7:
            assert ph == Phase.ARMING and tr is None
    # arm_ramp_time 0.5 s = 4 periods: 0, 1/4, 1/2, 3/4, 1, then running
    assert scales == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert tr == sa.PRETENSION_REACHED and ph == Phase.RUNNING
    np.testing.assert_array_equal(tau, PRE)
    mode, tau, tr, ph = cycle(m, 8)
    assert mode == Mode.LAW and tr is None
    np.testing.assert_array_equal(tau, LAW)


def test_a_second_pose_does_not_restart_the_pretension_ramp():
    m = machine()
    m.pose_known(0.0)
    cycle(m, 0)
    cycle(m, 1)
    m.pose_known(2 * T)  # ignored: the ramp started at t = 0
    mode, tau, tr, ph = cycle(m, 2)
    assert m.scale == 0.5 and m.t0 == 0.0


def test_no_pose_within_the_arming_timeout_is_reported_once_per_cycle_after_it():
    m = machine(arm_timeout=0.25)
    trs = [cycle(m, k)[2] for k in range(4)]
    # t = 0, 0.125, 0.25 are within 0.25 s of the first cycle; 0.375 is not
    assert trs == [None, None, None, sa.ARM_TIMEOUT]
    assert m.phase == Phase.ARMING  # the loop trips the fault; the machine then takes it
    m.fault(4 * T, np.ones(4))
    assert m.phase == Phase.HOLDING and m.transition == sa.FAULT_HOLD


def test_fast_stop_while_arming_disables_at_zero_before_the_send():
    m = machine()
    m.pose_known(0.0)
    cycle(m, 0)
    mode, tau, tr, ph = cycle(m, 1, fast=True)
    assert (mode, tr, ph, m.end_now) == (Mode.ZERO, sa.FAST_STOP, Phase.DISABLED, True)
    assert np.all(tau == 0.0)


# ---- graceful stop -----------------------------------------------------------------------------------------


def test_graceful_stop_without_brakes_holds_with_the_law_then_ramps_to_zero():
    m = machine()
    k = arm(m) + 1
    m.stop(k * T)
    assert m.transition == sa.STOP and m.phase == Phase.HOLDING
    seen = []
    while m.phase != Phase.DISABLED:
        k += 1
        mode, tau, tr, ph = cycle(m, k)
        seen.append((mode, tr, m.scale if mode == Mode.HELD else None, tau.tolist()))
    # stop_hold_time 0.25 s = 2 periods of the law (the second hands its command to the ramp), then the ramp
    # over ramp_time 1 s = 8 periods: 7/8 ... 0, the zero command sent (end_now False), then disabled
    assert seen[0] == (Mode.LAW, None, None, LAW.tolist())
    assert seen[1] == (Mode.LAW, sa.HOLD_DONE, None, LAW.tolist())
    scales = [s[2] for s in seen[2:]]
    assert scales == [1 - i / 8 for i in range(1, 9)]
    for mode, _tr, s, tau in seen[2:]:
        assert mode == Mode.HELD
        np.testing.assert_array_equal(tau, s * LAW)
    assert seen[-1][1] == sa.RAMPED_DOWN and seen[-1][3] == [0.0] * 4
    assert m.end_now is False


def test_graceful_stop_with_brakes_is_disabled_from_the_held_law_torque():
    m = machine(brakes=True)
    k = arm(m) + 1
    m.stop(k * T)
    out = [cycle(m, k + i) for i in range(1, 3)]
    assert [o[0] for o in out] == [Mode.LAW, Mode.LAW]
    mode, tau, tr, ph = out[-1]
    # never ramped to slack: the last command is the law's, sent, then the disable; the brakes take the load
    assert (tr, ph, m.end_now) == (sa.BRAKES_TAKE, Phase.DISABLED, False)
    np.testing.assert_array_equal(tau, LAW)
    np.testing.assert_array_equal(m.held, LAW)


def test_fast_stop_during_the_graceful_hold_or_ramp_ends_at_once_at_zero():
    for k_fast in (1, 4):  # in the hold (2 periods), in the ramp
        m = machine()
        k = arm(m) + 1
        m.stop(k * T)
        for i in range(1, k_fast):
            cycle(m, k + i)
        mode, tau, tr, ph = cycle(m, k + k_fast, fast=True)
        assert (mode, tr, ph, m.end_now) == (Mode.ZERO, sa.FAST_STOP, Phase.DISABLED, True)
        assert np.all(tau == 0.0)


def test_a_fast_stop_while_running_waits_for_the_stop_it_comes_with():
    m = machine()
    k = arm(m) + 1
    mode, tau, tr, ph = cycle(m, k, fast=True)
    assert (mode, ph, tr) == (Mode.LAW, Phase.RUNNING, None)
    m.stop(k * T)  # the loop's graceful stop of the same request
    mode, tau, tr, ph = cycle(m, k + 1, fast=True)
    assert (tr, ph, m.end_now) == (sa.FAST_STOP, Phase.DISABLED, True) and np.all(tau == 0.0)


def test_stop_outside_running_does_nothing():
    m = machine()
    m.stop(0.0)
    assert m.phase == Phase.ARMING and m.transition is None


# ---- faults ------------------------------------------------------------------------------------------------

HELD = np.array([5.0, 6.0, 7.0, 8.0])


def test_fault_hold_without_brakes_holds_for_hold_time_then_ramps_and_disables_before_the_send():
    m = machine()
    k = arm(m) + 3
    m.fault(k * T, HELD)
    assert (m.transition, m.phase, m.faulted) == (sa.FAULT_HOLD, Phase.HOLDING, True)
    np.testing.assert_array_equal(m.held, HELD)
    rows = []
    while True:
        mode, tau, tr, ph = cycle(m, k)
        rows.append((round((k * T) - m.t0, 6), mode, m.scale, tau.tolist(), tr))
        if ph == Phase.DISABLED:
            break
        k += 1
    # hold_time 0.5 s: 4 cycles (elapsed 0 .. 0.375) of the held torque, open loop
    for el, mode, s, tau, _tr in rows[:4]:
        assert el < 0.5 and mode == Mode.HELD and s == 1.0 and tau == HELD.tolist()
    # then the ramp over 1 s from elapsed 0.5: scale 1 - (el - 0.5) = 1, 7/8, ..., 0
    ramp = rows[4:]
    assert [r[0] for r in ramp] == [0.5 + i * T for i in range(9)]
    assert [r[2] for r in ramp] == [1 - i / 8 for i in range(9)]
    for _el, _mode, s, tau, _tr in ramp:
        np.testing.assert_array_equal(tau, s * HELD)
    assert ramp[-1][4] == sa.RAMPED_DOWN and m.end_now is True  # disabled without sending (zero) again


def test_fault_hold_with_brakes_disables_at_the_held_torque_after_hold_time():
    m = machine(brakes=True, hold_time=0.25)
    m.pose_known(0.0)
    cycle(m, 0)
    m.fault(T, HELD)  # a fault while arming
    out = [cycle(m, k) for k in (1, 2, 3)]
    assert [o[0] for o in out] == [Mode.HELD] * 3
    assert [o[3] for o in out] == [Phase.HOLDING, Phase.HOLDING, Phase.DISABLED]
    assert out[-1][2] == sa.BRAKES_TAKE and m.end_now is True
    for o in out:
        np.testing.assert_array_equal(o[1], HELD)  # never ramped: the brakes take the held load


def test_fault_zero_commands_zero_until_the_drives_are_unpowered():
    m = machine(fault_action="zero")
    k = arm(m) + 1
    m.fault(k * T, HELD)
    assert (m.transition, m.phase) == (sa.FAULT_ZERO, Phase.QUICK_STOP)
    assert np.all(m.held == 0.0)  # nothing is held: the drives run their own quick stop
    for i in range(3):
        mode, tau, tr, ph = cycle(m, k + i, powered=True)
        assert (mode, ph, tr) == (Mode.ZERO, Phase.QUICK_STOP, None) and np.all(tau == 0.0)
    mode, tau, tr, ph = cycle(m, k + 3, powered=False)
    assert (mode, tr, ph, m.end_now) == (Mode.ZERO, sa.UNPOWERED, Phase.DISABLED, True)


def test_fault_zero_ends_after_ramp_time_even_with_a_drive_still_powered():
    m = machine(fault_action="zero", ramp_time=0.5)
    m.fault(0.0, HELD)
    phases = [cycle(m, k, powered=True)[3] for k in range(5)]
    # elapsed 0, 0.125, 0.25, 0.375 < 0.5: quick stop; 0.5: disabled
    assert phases == [Phase.QUICK_STOP] * 4 + [Phase.DISABLED]


def test_fault_during_the_graceful_ramp_holds_the_last_checked_command():
    m = machine()
    k = arm(m) + 1
    m.stop(k * T)
    for i in range(1, 5):
        cycle(m, k + i)
    assert m.phase == Phase.RAMPING
    m.fault((k + 5) * T, 0.5 * LAW)
    mode, tau, tr, ph = cycle(m, k + 5)
    assert (mode, ph) == (Mode.HELD, Phase.HOLDING)
    np.testing.assert_array_equal(tau, 0.5 * LAW)


def test_a_fault_is_taken_once_and_not_after_the_disable():
    m = machine()
    m.fault(0.0, HELD)
    m.fault(0.25, 2 * HELD)  # latched: the first one stands
    assert m.t0 == 0.0
    np.testing.assert_array_equal(m.held, HELD)
    m2 = machine(brakes=True)
    k = arm(m2) + 1
    m2.stop(k * T)
    cycle(m2, k + 1)
    cycle(m2, k + 2)
    assert m2.phase == Phase.DISABLED
    m2.fault((k + 3) * T, HELD)
    assert m2.phase == Phase.DISABLED and not m2.faulted
    assert cycle(m2, k + 3)[0] == Mode.ZERO


def test_fast_stop_in_a_fault_hold_skips_the_rest_at_zero():
    m = machine()
    m.fault(0.0, HELD)
    cycle(m, 0)
    mode, tau, tr, ph = cycle(m, 1, fast=True)
    assert (mode, tr, ph, m.end_now) == (Mode.ZERO, sa.FAST_STOP, Phase.DISABLED, True)
    assert np.all(tau == 0.0)


# ---- construction ------------------------------------------------------------------------------------------


def test_from_safety_takes_the_rig_figures():
    cfg = SafetyConfig(hold_time=0.7, stop_hold_time=0.2, ramp_time=2.0, arm_ramp_time=1.5, fault_action="zero")
    m = SafeAction.from_safety(4, cfg, brakes=True)
    assert (m.hold_time, m.stop_hold_time, m.ramp_time, m.arm_ramp_time) == (0.7, 0.2, 2.0, 1.5)
    assert m.zero_on_fault and m.brakes and m.held.shape == (4,)


@pytest.mark.parametrize(
    "kw", [dict(fault_action="brake"), dict(ramp_time=0.0), dict(arm_ramp_time=-1.0), dict(hold_time=-0.1)]
)
def test_bad_figures_are_refused(kw):
    with pytest.raises(ValueError):
        machine(**kw)


def test_reset_returns_to_arming_with_nothing_held():
    m = machine()
    m.fault(0.0, HELD)
    cycle(m, 0)
    m.reset()
    assert (m.phase, m.faulted, m.pretensioned, m.t_first) == (Phase.ARMING, False, False, None)
    assert np.all(m.held == 0.0)
