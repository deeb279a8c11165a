"""Kinematics and dynamics: finite differences, Property 1-3, wrench closure of the chosen geometries."""

import numpy as np
import pytest

from cdpr_rt.model import dynamics as dyn
from cdpr_rt.model.kinematics import Geometry, euler_rate_matrix, euler_rate_matrix_dot, omega_body, rotation
from cdpr_rt.model.workspace import closure_margin, is_wrench_closure

rng = np.random.default_rng(42)


def random_pose(rig, scale=0.1):
    c = np.array(rig.trajectory["center"], float)
    q = c + rng.uniform(-scale, scale, rig.dof)
    return q


def fd_jacobian(f, q, h=1e-6):
    cols = []
    for i in range(q.size):
        dq = np.zeros_like(q)
        dq[i] = h
        cols.append((f(q + dq) - f(q - dq)) / (2 * h))
    return np.array(cols).T


@pytest.mark.parametrize("rigname", ["planar_rig", "spatial_rig"])
def test_structure_matrix_matches_finite_differences_of_lengths(rigname, request):
    rig = request.getfixturevalue(rigname)
    g = rig.geometry
    for _ in range(20):
        q = random_pose(rig)
        dl_dq = fd_jacobian(g.lengths, q)  # n x dof
        J = g.structure_matrix(q)  # dof x n, ldot = -J^T qdot
        np.testing.assert_allclose(-J.T, dl_dq, rtol=1e-6, atol=1e-8)
        # J-bar with base-frame angular velocity
        Jb = g.jacobian_bar(q)
        np.testing.assert_allclose(Jb @ g.upsilon(q), dl_dq, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("rigname", ["planar_rig", "spatial_rig"])
def test_velocity_from_winch_length_rates_inverts_the_length_rates(rigname, request):
    """Encoder velocity: the cable length rates of a motion, measured as finite differences of the cable lengths
    along it, give back its qdot; noise on one encoder is spread over the least-squares solution."""
    rig = request.getfixturevalue(rigname)
    g = rig.geometry
    for _ in range(20):
        q = random_pose(rig)
        qdot = rng.normal(0.0, 0.05, rig.dof)
        h = 1e-6
        ldot = (g.lengths(q + h * qdot) - g.lengths(q - h * qdot)) / (2 * h)  # what the winches measure
        out = np.zeros(rig.dof)
        np.testing.assert_allclose(g.velocity_from_length_rates(q, ldot, out=out), qdot, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(out, qdot, rtol=1e-6, atol=1e-9)
    # redundancy (n > dof): 1 mm/s of error on one cable moves the estimate by less than it would with n = dof
    q = random_pose(rig)
    J = g.structure_matrix(q)
    bump = np.zeros(g.n)
    bump[0] = 1e-3
    dq = g.velocity_from_length_rates(q, bump, J=J)
    assert np.linalg.norm(-J.T @ dq - bump) > 0  # not fitted exactly: the others disagree
    assert np.linalg.norm(-J.T @ dq) < np.linalg.norm(bump)  # the projection onto J's range shrinks it


def test_planar_fast_path_equals_general_formula(planar_rig):
    g = planar_rig.geometry
    out = np.zeros((3, g.n))
    for _ in range(10):
        q = random_pose(planar_rig)
        g.structure_matrix(q, out=out)
        np.testing.assert_allclose(out, -(g.jacobian_bar(q) @ g.upsilon(q)).T, atol=1e-14)


def test_euler_rate_matrix_is_R_times_paper_omega():
    for _ in range(10):
        eta = rng.uniform(-1, 1, 3)
        np.testing.assert_allclose(euler_rate_matrix(*eta), rotation(*eta) @ omega_body(eta[0], eta[1]), atol=1e-14)
        # angular velocity from the rotation matrix derivative: [w]x = Rdot R^T
        etad = rng.uniform(-1, 1, 3)
        h = 1e-6
        Rd = (rotation(*(eta + h * etad)) - rotation(*(eta - h * etad))) / (2 * h)
        W = Rd @ rotation(*eta).T
        w = np.array([W[2, 1], W[0, 2], W[1, 0]])
        np.testing.assert_allclose(w, euler_rate_matrix(*eta) @ etad, atol=1e-8)
        Ed_fd = (euler_rate_matrix(*(eta + h * etad)) - euler_rate_matrix(*(eta - h * etad))) / (2 * h)
        np.testing.assert_allclose(euler_rate_matrix_dot(eta, etad), Ed_fd, atol=1e-8)


@pytest.mark.parametrize("rigname", ["planar_rig", "spatial_rig"])
def test_regressor_times_theta_equals_inverse_dynamics(rigname, request):
    rig = request.getfixturevalue(rigname)
    body = rig.body
    for _ in range(20):
        q = random_pose(rig, 0.3)
        qd, qdd = rng.normal(size=rig.dof), rng.normal(size=rig.dof)
        Y = dyn.regressor(rig.dof, q, qd, qdd, body.gravity)
        lhs = Y @ body.theta
        rhs = dyn.mass_matrix(body, q) @ qdd + dyn.coriolis(body, q, qd) @ qd + dyn.gravity(body, q)
        np.testing.assert_allclose(lhs, rhs, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(lhs, dyn.inverse_dynamics(body, q, qd, qdd), rtol=1e-10, atol=1e-10)
        # and with other parameters: the regressor is linear in theta
        th2 = body.theta * rng.uniform(0.5, 2.0, body.theta.size)
        np.testing.assert_allclose(
            Y @ th2, dyn.inverse_dynamics(body.with_theta(th2), q, qd, qdd), rtol=1e-10, atol=1e-10
        )


def test_spatial_mass_matrix_properties(spatial_rig):
    body = spatial_rig.body
    for _ in range(20):
        q = random_pose(spatial_rig, 0.5)
        qd = rng.normal(size=6)
        M = dyn.mass_matrix(body, q)
        np.testing.assert_allclose(M, M.T, atol=1e-12)
        assert np.linalg.eigvalsh(M).min() > 0  # Property 1
        h = 1e-6
        Md = (dyn.mass_matrix(body, q + h * qd) - dyn.mass_matrix(body, q - h * qd)) / (2 * h)
        S = Md - 2 * dyn.coriolis(body, q, qd)
        np.testing.assert_allclose(S, -S.T, atol=1e-6)  # Property 2
        # Property 5 does not hold for every valid C; we check the one our C is built for: C(q, qd) qd is the
        # Euler-Lagrange velocity term, against the energy derivative d/dt(1/2 qd^T M qd) = qd^T(M qdd + C qd)
        # with qdd = 0: 1/2 qd^T Mdot qd = qd^T C qd
        assert abs(0.5 * qd @ Md @ qd - qd @ dyn.coriolis(body, q, qd) @ qd) < 1e-6


def test_forward_dynamics_inverts_inverse_dynamics(spatial_rig, planar_rig):
    for rig in (spatial_rig, planar_rig):
        q = random_pose(rig, 0.2)
        qd, qdd = rng.normal(size=rig.dof), rng.normal(size=rig.dof)
        w = dyn.inverse_dynamics(rig.body, q, qd, qdd)
        np.testing.assert_allclose(dyn.forward_dynamics(rig.body, q, qd, w), qdd, atol=1e-9)


def test_paper_geometry_is_wrench_closure_along_the_circle(planar_rig):
    g = planar_rig.geometry
    t = np.linspace(0, 30, 121)
    for ti in t:
        q = np.array([0.25 * np.cos(np.pi / 15 * ti), 0.25 * np.sin(np.pi / 15 * ti) + 0.5, 0.0])
        assert closure_margin(g.structure_matrix(q)) > 0.1
    assert closure_margin(g.structure_matrix(np.array(planar_rig.trajectory["q0"]))) > 0.1


def test_wrench_closure_detects_a_non_closure_layout():
    # all four cables pulling from above: no cable can pull the end-effector up... down; not wrench-closure
    g = Geometry([[-1, 2], [-0.3, 2], [0.3, 2], [1, 2]], [[-0.1, 0.05], [-0.05, 0.05], [0.05, 0.05], [0.1, 0.05]])
    assert not is_wrench_closure(g.structure_matrix(np.array([0.0, 0.5, 0.0])))
    assert closure_margin(g.structure_matrix(np.array([0.0, 0.5, 0.0]))) <= 1e-9
