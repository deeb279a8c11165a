"""Trajectories (circle, CSV spline, whole-trajectory check) and rig-file validation."""

import math
import tomllib

import numpy as np
import pytest

from cdpr_rt.config import ConfigError, load_rig, parse_rig
from cdpr_rt.control.trajectory import (
    CircleTrajectory,
    SplineTrajectory,
    TrajectoryError,
    check_trajectory,
    make_trajectory,
)
from tests.conftest import CONFIG


def test_circle_is_eq92_with_consistent_derivatives():
    tr = CircleTrajectory([0.0, 0.5, 0.0], 0.25, 30.0)
    q, qd, qdd = np.zeros(3), np.zeros(3), np.zeros(3)
    for t in (0.0, 3.3, 17.0):
        tr.sample(t, q, qd, qdd)
        assert q[0] == pytest.approx(0.25 * math.cos(math.pi / 15 * t))
        assert q[1] == pytest.approx(0.25 * math.sin(math.pi / 15 * t) + 0.5)
        h = 1e-5
        a, b = np.zeros(3), np.zeros(3)
        tr.sample(t + h, a, np.zeros(3), np.zeros(3))
        tr.sample(t - h, b, np.zeros(3), np.zeros(3))
        np.testing.assert_allclose((a - b) / (2 * h), qd, atol=1e-8)


def _write_csv(path, rows, header="t,x,y,phi"):
    path.write_text(header + "\n" + "\n".join(",".join(str(v) for v in r) for r in rows) + "\n")


def test_csv_spline_passes_through_poses_with_continuous_velocity_and_acceleration(tmp_path):
    p = tmp_path / "traj.csv"
    rows = [(0.0, 0.0, 0.5, 0.0), (1.0, 0.1, 0.55, 0.02), (2.5, 0.05, 0.6, 0.0), (4.0, -0.1, 0.5, -0.02)]
    _write_csv(p, rows)
    tr = SplineTrajectory.from_csv(p)
    q, qd, qdd = np.zeros(3), np.zeros(3), np.zeros(3)
    for r in rows:
        tr.sample(r[0], q, qd, qdd)
        np.testing.assert_allclose(q, r[1:], atol=1e-12)
    # zero velocity at both ends, continuity of qd and qdd across a knot
    tr.sample(0.0, q, qd, qdd)
    assert np.abs(qd).max() == 0.0
    eps = 1e-7
    left, right = [np.zeros(3) for _ in range(3)], [np.zeros(3) for _ in range(3)]
    tr.sample(1.0 - eps, *left)
    tr.sample(1.0 + eps, *right)
    np.testing.assert_allclose(left[1], right[1], atol=1e-5)
    np.testing.assert_allclose(left[2], right[2], atol=1e-4)
    # velocity is the derivative of position
    tr.sample(1.7, q, qd, qdd)
    a, b = np.zeros(3), np.zeros(3)
    tr.sample(1.7 + 1e-6, a, np.zeros(3), np.zeros(3))
    tr.sample(1.7 - 1e-6, b, np.zeros(3), np.zeros(3))
    np.testing.assert_allclose((a - b) / 2e-6, qd, atol=1e-6)


@pytest.mark.parametrize(
    "text,msg",
    [
        ("t,x,y,phi\n0,0,0.5,0\n", "at least two"),
        ("t,x,y,phi\n0,0,0.5,0\n0,0.1,0.5,0\n", "increase strictly"),
        ("t,x,y,phi\n0,0,0.5,0\n1,abc,0.5,0\n", "line 3: not a number"),
        ("t,x,y\n0,0,0.5\n1,0,0.5\n", "header"),
        ("t,x,y,phi\n0,0,0.5,0\n1,0.5,0\n", "line 3: expected 4 values"),
    ],
)
def test_bad_csv_is_refused_with_the_line(tmp_path, text, msg):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(TrajectoryError, match=msg):
        SplineTrajectory.from_csv(p)


def test_paper_circle_passes_the_trajectory_check(planar_rig):
    rep = check_trajectory(planar_rig, make_trajectory(planar_rig), duration=30.0, dt=0.05)
    assert rep.ok, str(rep)
    assert planar_rig.tension["t_min"] - 1e-9 <= rep.tau_min < rep.tau_max <= planar_rig.tension["t_max"]


def test_spatial_circle_passes_the_trajectory_check(spatial_rig):
    rep = check_trajectory(spatial_rig, make_trajectory(spatial_rig), duration=20.0, dt=0.1)
    assert rep.ok, str(rep)


def test_trajectory_check_names_the_first_bad_sample(tmp_path, planar_rig):
    # a path that leaves the frame at t = 2 s: the first infeasible sample is reported, not a later one
    p = tmp_path / "out.csv"
    _write_csv(p, [(0, 0.0, 0.5, 0.0), (2, 0.3, 0.5, 0.0), (4, 0.69, 0.5, 0.0), (6, 0.0, 0.5, 0.0)])
    tr = SplineTrajectory.from_csv(p)
    rep = check_trajectory(planar_rig, tr, dt=0.01)
    assert not rep.ok
    assert 2.0 < rep.t_bad <= 4.0 and "no tensions within" in rep.reason
    # it is the first: the sample before it passes the same check
    ok_before = check_trajectory(planar_rig, tr, duration=rep.t_bad - 0.01, dt=0.01)
    assert ok_before.ok
    assert str(rep).startswith(f"trajectory refused at sample {rep.first_bad}")
    # too fast: 0.2 m in 0.1 s
    p2 = tmp_path / "fast.csv"
    _write_csv(p2, [(0, 0.0, 0.5, 0.0), (0.1, 0.2, 0.5, 0.0)])
    rep2 = check_trajectory(planar_rig, SplineTrajectory.from_csv(p2), dt=0.005)
    assert not rep2.ok and "speed" in rep2.reason


def _rig_dict():
    return tomllib.loads((CONFIG / "paper_planar4.toml").read_text())


@pytest.mark.parametrize(
    "mutate,msg",
    [
        (lambda d: d["dynamics"].pop("mass"), r"\[dynamics\] mass: missing required key"),
        (lambda d: d["dynamics"].__setitem__("mass", "eight"), r"\[dynamics\] mass: expected a number"),
        (lambda d: d["control"]["outer"].__setitem__("kp", [5.0, 5.0]), r"\[control.outer\] kp: expected 3 numbers"),
        (lambda d: d["tension"].__setitem__("t_min", 400.0), r"\[tension\] t_min .* must be below t_max"),
        (lambda d: d["tension"].__setitem__("solver", "magic"), r"\[tension\] solver: must be one of"),
        (lambda d: d["geometry"]["anchors"].pop(), r"\[geometry\] attachments: 4 points for 3 anchors"),
        (lambda d: d["rig"].__setitem__("dof", 4), r"\[rig\] dof: must be 3"),
        (lambda d: d["actuator"].__setitem__("pulley_radius", -0.04), r"\[actuator\] pulley_radius: must be > 0"),
        (lambda d: d["control"]["outer"].__setitem__("theta_hat0", [50.0, 0.45]), r"theta_hat0: element 0"),
        (lambda d: d.pop("control"), r"\[control\]: missing required table"),
        (lambda d: d["rig"].__setitem__("name", "a/b"), r"\[rig\] name"),
    ],
)
def test_bad_rig_is_refused_naming_the_key(mutate, msg):
    d = _rig_dict()
    mutate(d)
    with pytest.raises(ConfigError, match=msg):
        parse_rig(d, "rig.toml")


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read rig file"):
        load_rig(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[rig\nname=")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_rig(bad)
