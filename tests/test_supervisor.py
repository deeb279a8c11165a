"""The safety supervisor's triggers, one cycle at a time (pure: plain numbers in, a latched fault out)."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest

from cdpr_rt.config import ConfigError, Section
from cdpr_rt.safety.supervisor import SafetyConfig, State, Supervisor

T = 1e-3
NOMINAL = dict(
    vision_age=0.002,
    loadcell_age=0.001,
    drive_age=0.001,
    tension_min=20.0,
    tension_max=60.0,
    n_saturated=0,
    error_norm=0.01,
    feasible=True,
    bus_off=None,
    drive_fault=None,
    overrun=False,
    bad_frames=0,
)


def run(sup, k0, n, **over):
    """Cycles k0 .. k0+n-1 with NOMINAL inputs except ``over``; the first cycle that returned a fault, or None."""
    for k in range(k0, k0 + n):
        f = sup.check(cycle=k, t=k * T, **{**NOMINAL, **over})
        if f is not None:
            return k
    return None


def make(**cfg):
    sup = Supervisor(SafetyConfig(**cfg), T)
    sup.transition(State.RUNNING, 0.0)
    return sup


def test_nominal_cycles_never_trip():
    sup = make()
    assert run(sup, 0, 5000) is None and sup.fault is None


def test_overruns_trip_on_the_limit_th_late_cycle_in_a_row_and_an_on_time_cycle_resets_the_count():
    sup = make(overrun_limit=30)
    for start in range(0, 300, 30):  # 29 late, 1 on time, again and again: never 30 in a row
        assert run(sup, start, 29, overrun=True) is None
        assert run(sup, start + 29, 1) is None
    assert sup.fault is None
    assert run(sup, 1000, 40, overrun=True) == 1029  # the 30th in a row
    assert sup.fault.trigger == "overruns" and "30 deadline misses in a row" in sup.fault.reason


def test_a_fault_is_latched_with_its_first_trigger():
    sup = make(loadcell_timeout=0.1)
    assert run(sup, 0, 10, loadcell_age=0.1001) == 0
    f = sup.fault
    assert f.trigger == "loadcell_timeout" and f.cycle == 0 and "100.1 ms" in f.reason
    # later conditions, nominal or other faults, never replace it
    run(sup, 10, 10, bus_off="drives_a")
    run(sup, 20, 10)
    assert sup.fault is f and sup.counts == {"loadcell_timeout": 1}


@pytest.mark.parametrize(
    "over,trigger",
    [
        (dict(vision_age=0.051), "vision_timeout"),
        (dict(vision_age=None), None),  # no vision configured: never a vision timeout
        (dict(drive_age=0.0101), "drive_timeout"),
        (dict(bus_off="drives_b"), "bus_off"),
        (dict(drive_fault="axis 2: statusword 0x0008"), "drive_fault"),
        (dict(error_norm=0.31), "tracking_error"),
    ],
)
def test_each_immediate_trigger_trips_on_the_first_cycle_over_its_limit(over, trigger):
    sup = make()
    k = run(sup, 0, 100, **over)
    if trigger is None:
        assert k is None
    else:
        assert k == 0 and sup.fault.trigger == trigger


@pytest.mark.parametrize(
    "over,trigger,cycles",
    [
        (dict(tension_min=0.4), "tension_low", 20),  # tension_floor 0.5 N for tension_cycles = 20
        (dict(tension_max=401.0), "tension_high", 20),  # tension_ceiling 400 N
        (dict(feasible=False), "workspace", 50),  # infeasible_cycles = 50
        (dict(n_saturated=1), "saturation", 200),  # saturation_time 0.2 s at 1 kHz
    ],
)
def test_each_persistent_trigger_trips_after_its_cycle_count_and_one_good_cycle_resets_it(over, trigger, cycles):
    sup = make(tension_ceiling=400.0)
    assert run(sup, 0, cycles - 1, **over) is None
    assert run(sup, cycles - 1, 1) is None  # one good cycle: the count starts again
    assert run(sup, cycles, cycles - 1, **over) is None
    assert run(sup, 2 * cycles - 1, 1, **over) == 2 * cycles - 1
    assert sup.fault.trigger == trigger


def test_bad_frames_leaky_bucket_tolerates_bursts_up_to_the_limit_and_a_rate_below_it():
    # limit 50 per 1 s: the bucket drains at 50 frames/s
    sup = make(bad_frame_limit=50, bad_frame_window=1.0)
    total = 0
    assert run(sup, 0, 1, bad_frames=total) is None
    total += 50  # a burst of exactly the limit: tolerated
    assert run(sup, 1, 1, bad_frames=total) is None
    # a sustained 40 frames/s (below the drain rate) for 10 s: tolerated
    for k in range(2, 10_002):
        if k % 25 == 0:
            total += 1
        assert sup.check(cycle=k, t=k * T, **{**NOMINAL, "bad_frames": total}) is None
    # 60 frames/s (above it): the bucket fills by 10 frames/s and trips within ~5 s
    tripped = None
    for k in range(10_002, 20_002):
        if k % 50 == 0:
            total += 3
        if sup.check(cycle=k, t=k * T, **{**NOMINAL, "bad_frames": total}) is not None:
            tripped = k
            break
    assert tripped is not None and sup.fault.trigger == "bad_frames"
    assert 3.0 < (tripped - 10_002) * T < 7.0


def test_safety_section_from_config_names_bad_keys():
    with pytest.raises(ConfigError, match=r"rig.toml: \[safety\] overrun_limit"):
        SafetyConfig.from_section(Section({"overrun_limit": 0}, "safety", "rig.toml"), t_max=300.0)


LEVEL = [0.1, 0.0, 1.5, 0.0, 0.0, 0.0]


def pose(**ang):
    q = list(LEVEL)
    for name, j in (("phi", 3), ("theta", 4), ("psi", 5)):
        q[j] = ang.get(name, 0.0)
    return q


@pytest.mark.parametrize(
    "q, words",
    [
        (pose(phi=0.36), ["tilted 0.360 rad (20.6 deg) from level", "roll 0.360", "limit max_tilt 0.350"]),
        (pose(theta=-0.36), ["tilted 0.360 rad", "pitch -0.360"]),
        # roll and pitch of 0.25 rad each: each inside 0.35, together a tilt of acos(cos^2 0.25) = 0.352 rad
        (pose(phi=0.25, theta=0.25), ["tilted 0.352 rad"]),
        (pose(psi=-0.36), ["turned -0.360 rad (-20.6 deg) about z (yaw psi)", "limit max_yaw 0.350"]),
        ([0.0, 0.5, 0.36], ["turned 0.360 rad", "(phi)"]),
    ],
)
def test_an_attitude_beyond_its_limit_trips_on_the_first_cycle_with_the_angles_in_the_reason(q, words):
    """Tilt from level (spatial: acos(cos phi cos theta)) beyond max_tilt, turn about z (|psi|; planar |phi|)
    beyond max_yaw: the attitude fault on the first cycle, naming the angle, its value and the limit."""
    sup = make(max_tilt=0.35, max_yaw=0.35)
    assert run(sup, 0, 100, pose=[0.0, 0.5, 0.34] if len(q) == 3 else pose(phi=0.24, theta=0.24, psi=0.34)) is None
    assert run(sup, 100, 10, pose=q) == 100
    assert sup.fault.trigger == "attitude"
    for w in words:
        assert w in sup.fault.reason, (w, sup.fault.reason)


def test_a_pitch_near_the_zyx_singularity_is_an_attitude_fault_that_says_so():
    sup = make(max_tilt=1.4)
    assert run(sup, 0, 10, pose=pose(theta=1.39)) is None
    assert run(sup, 10, 10, pose=pose(theta=1.45)) == 10
    assert "tilted 1.450 rad" in sup.fault.reason
    assert "pitch within 0.121 rad of the ZYX singularity" in sup.fault.reason


def test_attitude_limits_from_the_rig_follow_vision_max_angle_and_refuse_what_could_never_trip():
    sec = Section({}, "safety", "rig.toml")
    d = SafetyConfig.from_section(sec, t_max=300.0, max_angle=0.6)
    assert d.max_tilt == pytest.approx(0.48) and d.max_yaw == pytest.approx(0.48)
    d = SafetyConfig.from_section(sec, t_max=300.0, max_angle=math.pi)
    assert d.max_tilt == pytest.approx(1.4) and d.max_yaw == pytest.approx(0.8 * math.pi)
    with pytest.raises(ConfigError, match=r"rig.toml: \[safety\] max_tilt: 0.6 rad is not below \[vision\] max_angle"):
        SafetyConfig.from_section(Section({"max_tilt": 0.6}, "safety", "rig.toml"), t_max=300.0, max_angle=0.6)
    with pytest.raises(ConfigError, match=r"\[safety\] max_yaw: 0.7 rad is not below"):
        SafetyConfig.from_section(Section({"max_yaw": 0.7}, "safety", "rig.toml"), t_max=300.0, max_angle=0.6)
    with pytest.raises(ConfigError, match=r"max_tilt: 1.55 rad is not below pi/2 - 0.05 rad"):
        SafetyConfig.from_section(Section({"max_tilt": 1.55}, "safety", "rig.toml"), t_max=300.0, max_angle=3.0)


def test_the_safety_package_imports_nothing_of_runtime_drivers_telemetry_or_sim_bus():
    """The supervisor, its event log and the safe-action machine are core: importing them alone pulls in no
    module of the layers above."""
    code = (
        "import sys; import cdpr_rt.safety.supervisor, cdpr_rt.safety.events, cdpr_rt.safety.safe_action; "
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('drivers', 'sim_bus') or "
        "m.startswith(('cdpr_rt.runtime', 'cdpr_rt.telemetry', 'cdpr_rt.system', 'cdpr_rt.ipc'))); "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
