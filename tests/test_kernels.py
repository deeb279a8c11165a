"""One equivalence test per fast kernel: the kernel that runs in the loop against the reference beside it.

Inputs are random over the workspace of the real rig files (poses around the trajectory centre, wrenches that
need tensions across the whole box), on both rigs where the law has a kernel for both, plus the corner cases each
kernel has (infeasible tension, no wrench closure, a saturated projection, leakage, outliers and out-of-order
frames). Tolerances are stated per test: a kernel and its reference do the same arithmetic in another order
(unrolled sums, Cramer's rule instead of an SVD), so they agree to rounding, amplified only by the conditioning
of the problem or by the number of recursive steps.
"""

import math

import numpy as np
import pytest

from cdpr_rt.config import load_rig
from cdpr_rt.control.inner import RiseInnerLoop
from cdpr_rt.control.outer import OuterLoop
from cdpr_rt.control.tension import ClosedFormSolver, QPSolver
from cdpr_rt.control.tension.active_set import project, project2
from cdpr_rt.estimation.estimator import PoseEstimator, PoseEstimatorReference
from cdpr_rt.model.dynamics import RigidBody, inverse_dynamics, spatial_regressor
from cdpr_rt.model.kinematics import Geometry
from tests.conftest import CONFIG

PLANAR_RIGS = ("paper_planar4.toml", "sim_planar4.toml")
ALL_RIGS = PLANAR_RIGS + ("spatial8.toml",)


def _rig(name):
    return load_rig(CONFIG / name)


def _poses(rig, rng, k, spread=0.1):
    """k poses around the trajectory centre: positions within +-spread m, angles within +-spread/2 rad."""
    c = np.asarray(rig.trajectory["center"], float)
    s = np.full(rig.dof, spread)
    s[2 if rig.dof == 3 else slice(3, 6)] = spread / 2
    return c + rng.uniform(-1.0, 1.0, (k, rig.dof)) * s


# ---- outer loop (eqs. 17, 26-29): planar kernel _step_planar vs step_reference -------------------------------
@pytest.mark.parametrize("rig_name", PLANAR_RIGS)
def test_outer_planar_kernel_equals_reference(rig_name):
    """2000 steps fed the same random states; the estimates move, reach the projection band (saturated
    projection: errors large enough to push theta_hat against its bounds) and then leak back with zero error.
    Tolerance 1e-9 (N, kg, kg m^2): the two forms differ only in the order of 2-term sums; their rounding
    (1e-16 relative) accumulates over the Euler steps of the estimates, still 1e-9 after 3000 steps."""
    rig = _rig(rig_name)
    g = dict(rig.control["outer"])
    kern, ref = OuterLoop(3, g, rig.body.gravity), OuterLoop(3, g, rig.body.gravity)
    rng = np.random.default_rng(11)
    lo, hi = kern.theta_min, kern.theta_max
    worst, hit_bound = 0.0, False
    qd = np.asarray(rig.trajectory["center"], float)
    for k in range(3000):
        big = 1000 <= k < 2000  # large errors: the projection saturates
        leak = k >= 2000  # zero error: only the leakage terms act
        q = qd + (0.0 if leak else rng.normal(size=3) * (0.5 if big else 0.02))
        v = np.zeros(3) if leak else rng.normal(size=3) * (5.0 if big else 0.1)
        qdd = np.zeros(3) if leak else rng.normal(size=3) * (20.0 if big else 0.05)
        zero = np.zeros(3)
        wa = kern.step(q, v, qd, zero, qdd, 1e-3).copy()
        wb = ref.step_reference(q, v, qd, zero, qdd, 1e-3).copy()
        worst = max(
            worst,
            np.abs(wa - wb).max(),
            np.abs(kern.theta_hat - ref.theta_hat).max(),
            abs(kern.delta_hat - ref.delta_hat),
            np.abs(kern.r - ref.r).max(),
            np.abs(kern.u - ref.u).max(),
            np.abs(kern.e - ref.e).max(),
        )
        band = kern.band * (hi - lo)
        hit_bound |= bool(np.any(kern.theta_hat <= lo + band) or np.any(kern.theta_hat >= hi - band))
    assert worst < 1e-9
    assert hit_bound, "the comparison never reached the projection band"
    assert np.any(kern.theta_hat != np.asarray(g["theta_hat0"]))


# ---- outer loop (eqs. 17, 26-29): spatial kernel _step_spatial vs step_reference -----------------------------
def test_outer_spatial_kernel_equals_reference():
    """The spatial rig's gains; 3000 steps fed the same random states along random desired motions (the
    regressor's rotational block moves with the desired angles, rates and accelerations), with a phase of large
    errors that drives theta_hat into the projection band and a phase of zero error (leakage only).
    Tolerance 1e-9 (N, N m, kg, kg m^2): the same products summed in another order (the 6 x 4 regressor product
    unrolled over its non-zero entries); the rounding accumulates over the Euler steps of the estimates."""
    rig = _rig("spatial8.toml")
    g = dict(rig.control["outer"])
    kern, ref = OuterLoop(6, g, rig.body.gravity), OuterLoop(6, g, rig.body.gravity)
    rng = np.random.default_rng(18)
    lo, hi = kern.theta_min, kern.theta_max
    worst, hit_bound = 0.0, False
    for k, qd in enumerate(_poses(rig, rng, 3000, spread=0.3)):
        big = 1000 <= k < 2000
        leak = k >= 2000
        qd_dot = rng.normal(size=6) * 0.3
        qd_ddot = rng.normal(size=6) * (20.0 if big else 0.5)
        q = qd + (0.0 if leak else rng.normal(size=6) * (0.5 if big else 0.02))
        v = qd_dot + (0.0 if leak else rng.normal(size=6) * (5.0 if big else 0.1))
        wa = kern.step(q, v, qd, qd_dot, qd_ddot, 1e-3).copy()
        wb = ref.step_reference(q, v, qd, qd_dot, qd_ddot, 1e-3).copy()
        worst = max(
            worst,
            np.abs(wa - wb).max(),
            np.abs(kern.theta_hat - ref.theta_hat).max(),
            abs(kern.delta_hat - ref.delta_hat),
            np.abs(kern.r - ref.r).max(),
            np.abs(kern.u - ref.u).max(),
            np.abs(kern.e - ref.e).max(),
        )
        band = kern.band * (hi - lo)
        hit_bound |= bool(np.any(kern.theta_hat <= lo + band) or np.any(kern.theta_hat >= hi - band))
    assert worst < 1e-9
    assert hit_bound, "the comparison never reached the projection band"
    assert np.all(kern.theta_hat != np.asarray(g["theta_hat0"]))


# ---- tension distribution (eq. 25): 3 x 4 kernel _solve_3x4 vs solve_reference (SVD) -------------------------
@pytest.mark.parametrize("rig_name", PLANAR_RIGS)
def test_closed_form_3x4_kernel_equals_svd_reference(rig_name):
    """Random poses of the rig; wrenches of random tensions across [t_min, t_max] (feasible), far outside it
    (infeasible: both fallbacks), at a pose with no wrench closure and with a singular J. Tolerance 1e-9 t_max
    on tau: both compute the same line p + kappa nbar, one by Cramer's rule on 3x3 minors, one by an SVD; the
    structure matrices of the workspace have condition numbers below 1e2, so they agree to ~1e-13 t_max."""
    rig = _rig(rig_name)
    ts = rig.tension
    rng = np.random.default_rng(12)
    statuses = set()
    for fallback in ("last_feasible", "clamp"):
        kern = ClosedFormSolver(3, 4, ts["t_min"], ts["t_max"], fallback=fallback)
        ref = ClosedFormSolver(3, 4, ts["t_min"], ts["t_max"], fallback=fallback)
        for q in _poses(rig, rng, 300):
            J = rig.geometry.structure_matrix(q)
            cases = [
                J @ rng.uniform(ts["t_min"], ts["t_max"], 4),  # feasible, or just outside the box
                J @ rng.uniform(ts["t_min"], ts["t_max"], 4) * 10.0,
            ]  # infeasible
            for w in cases:
                a = kern.solve(J, w).copy()
                b = ref.solve_reference(J, w).copy()
                statuses.add(a.status)
                assert a.status == b.status and a.feasible == b.feasible
                np.testing.assert_allclose(a.tau, b.tau, rtol=0, atol=1e-9 * ts["t_max"])
                assert a.residual == pytest.approx(b.residual, rel=1e-6, abs=1e-9 * ts["t_max"])
                np.testing.assert_array_equal(a.active_lower, b.active_lower)
                np.testing.assert_array_equal(a.active_upper, b.active_upper)
        # no wrench closure (all cables on one side) and a singular J (two equal columns and a zero row)
        J_open = np.array([[-1.0, -0.9, -0.8, -0.7], [0.1, 0.2, 0.3, 0.4], [0.01, -0.02, 0.03, -0.01]])
        J_sing = np.array([[-1.0, -1.0, 1.0, 1.0], [0.5, 0.5, -0.5, -0.5], [0.0, 0.0, 0.0, 0.0]])
        for J in (J_open, J_sing):
            w = np.array([1.0, 2.0, 0.1])
            a = kern.solve(J, w).copy()
            b = ref.solve_reference(J, w).copy()
            statuses.add(a.status)
            assert a.status == b.status and not a.feasible
            np.testing.assert_allclose(a.tau, b.tau, rtol=0, atol=1e-9 * ts["t_max"])
    assert {"ok", "fallback_last", "clamped"} <= statuses, statuses


# ---- tension distribution (eq. 25), r = 1 and 2: kernel _solve_null vs solve_reference (SVD) ------------------
@pytest.mark.parametrize("n_cables", (8, 7))
def test_closed_form_null_kernel_equals_svd_reference(n_cables):
    """The spatial rig (6 x 8: 2-D null space, the active set of `project2`) and the same rig without its last
    cable (6 x 7: 1-D null space, kappa with min(tau) = t_min), at random poses; wrenches of random tensions
    across [t_min, t_max] (mostly feasible), 3x and 10x that (infeasible: both fallbacks), with and without a
    reference tension t_ref; then a pose with no wrench closure and a rank-deficient J (handed to the
    reference). Tolerance 1e-9 t_max on tau: the same minimum-norm tensions from an LU solve and Gram-Schmidt
    instead of an SVD; the structure matrices of the workspace are well conditioned (measured agreement
    ~2e-14 t_max)."""
    rig = _rig("spatial8.toml")
    ts = rig.tension
    geo = Geometry(rig.geometry.A[:n_cables], rig.geometry.B[:n_cables])
    rng = np.random.default_rng(19)
    statuses, tol = set(), 1e-9 * ts["t_max"]
    for fallback, t_ref in (("last_feasible", None), ("clamp", None), ("last_feasible", 150.0)):
        kern = ClosedFormSolver(6, n_cables, ts["t_min"], ts["t_max"], fallback=fallback, t_ref=t_ref)
        ref = ClosedFormSolver(6, n_cables, ts["t_min"], ts["t_max"], fallback=fallback, t_ref=t_ref)
        for q in _poses(rig, rng, 200, spread=0.2):
            J = geo.structure_matrix(q)
            for scale in (1.0, 3.0, 10.0):
                w = J @ rng.uniform(ts["t_min"], ts["t_max"], n_cables) * scale
                a = kern.solve(J, w).copy()
                b = ref.solve_reference(J, w).copy()
                statuses.add(a.status)
                assert a.status == b.status and a.feasible == b.feasible
                np.testing.assert_allclose(a.tau, b.tau, rtol=0, atol=tol)
                assert a.residual == pytest.approx(b.residual, rel=1e-6, abs=tol)
                np.testing.assert_array_equal(a.active_lower, b.active_lower)
                np.testing.assert_array_equal(a.active_upper, b.active_upper)
                if a.feasible:
                    assert np.abs(J @ a.tau - w).max() <= 1e-6 * max(1.0, np.linalg.norm(w))
                    assert a.tau.min() >= ts["t_min"] and a.tau.max() <= ts["t_max"]
        assert kern.kernel_handoffs == 0  # the workspace never needs the reference
    # no wrench closure (every cable pulls towards +x) and a rank-deficient J (two zero rows)
    J_open = np.abs(geo.structure_matrix(np.asarray(rig.trajectory["center"], float)))
    J_sing = geo.structure_matrix(np.asarray(rig.trajectory["center"], float))
    J_sing[4:] = 0.0
    kern = ClosedFormSolver(6, n_cables, ts["t_min"], ts["t_max"], fallback="clamp")
    ref = ClosedFormSolver(6, n_cables, ts["t_min"], ts["t_max"], fallback="clamp")
    for J in (J_open, J_sing):
        w = J @ np.full(n_cables, 50.0)
        before = kern.kernel_handoffs
        a = kern.solve(J, w).copy()
        b = ref.solve_reference(J, w).copy()
        statuses.add(a.status)
        assert a.status == b.status and not a.feasible
        np.testing.assert_allclose(a.tau, b.tau, rtol=0, atol=tol)
    assert kern.kernel_handoffs == before + 1  # the singular J goes to the reference, which judges its rank
    assert {"ok", "fallback_last", "clamped"} <= statuses, statuses


def test_closed_form_spatial_warm_start_along_a_path():
    """The spatial closed form along a smooth path (the trajectory's circle, 1 ms apart, with the gravity wrench
    of a 10 kg platform and a slow sway): the active set is warm-started from the last solve, and the tensions
    still equal the SVD reference at every step (1e-9 t_max). Most steps keep their active bounds (no
    iteration); a change of active set, which the circle brings, iterates from scratch."""
    rig = _rig("spatial8.toml")
    ts = rig.tension
    geo = rig.geometry
    kern = ClosedFormSolver(6, rig.n, ts["t_min"], ts["t_max"])
    ref = ClosedFormSolver(6, rig.n, ts["t_min"], ts["t_max"])
    c = np.asarray(rig.trajectory["center"], float)
    warm = cold = 0
    for k in range(3000):
        t = 2 * np.pi * k / 3000
        q = c + np.array([0.3 * np.cos(t), 0.3 * np.sin(t), 0.05 * np.sin(2 * t), 0.05 * np.sin(t), 0.0, 0.0])
        J = geo.structure_matrix(q)
        w = np.array([5.0 * np.sin(3 * t), 0.0, 98.1, 0.0, 1.0 * np.cos(t), 0.0])
        a = kern.solve(J, w).copy()
        b = ref.solve_reference(J, w).copy()
        assert a.status == b.status == "ok"
        np.testing.assert_allclose(a.tau, b.tau, rtol=0, atol=1e-9 * ts["t_max"])
        np.testing.assert_array_equal(a.active_lower, b.active_lower)
        if k:
            warm += kern.last_iterations == 0
            cold += kern.last_iterations > 0
    assert warm > 0.9 * 2999 and cold >= 1, (warm, cold)


# ---- the active set for r = 2: project2 (lists, unrolled) vs project ------------------------------------------
def _box_problem(rng):
    """A random r = 2 projection problem: an orthonormal 8 x 2 basis N, a particular solution p, a reference
    point lam0 (or None) and a box [t_min, t_max] from wide to empty."""
    N = np.linalg.qr(rng.normal(size=(8, 2)))[0]
    p = rng.uniform(-50.0, 150.0, 8)
    lam0 = None if rng.random() < 0.5 else rng.normal(size=2) * 50.0
    t_min = float(rng.uniform(0.0, 40.0))
    return N, p, lam0, t_min, t_min + float(rng.choice([1.0, 30.0, 300.0]))


def test_project2_kernel_equals_project():
    """Random orthonormal 8 x 2 bases, particular solutions and reference points, boxes from wide to empty: the
    same Goldfarb-Idnani iterations. Tolerance 1e-9 N on tau and equal iteration counts: the same arithmetic,
    unrolled; infeasibility (None) on the same problems."""
    rng = np.random.default_rng(20)
    outcomes = {"solved": 0, "infeasible": 0, "active2": 0}
    for _ in range(3000):
        N, p, lam0, t_min, t_max = _box_problem(rng)
        a, ia, keys = project2(N.tolist(), p.tolist(), None if lam0 is None else lam0.tolist(), t_min, t_max, 1e-7, 36)
        b, ib = project(N, p, lam0, t_min, t_max, 1e-7, 36)
        assert ia == ib
        assert (a is None) == (b is None)
        if a is None:
            outcomes["infeasible"] += 1
            assert keys == ()
            continue
        outcomes["solved"] += 1
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
        on_bound = np.sum((np.isclose(a, t_min, atol=1e-9)) | (np.isclose(a, t_max, atol=1e-9)))
        outcomes["active2"] += int(on_bound >= 2)
        # the reported active bounds are the ones the tensions sit on
        for key in keys:
            assert a[key] == pytest.approx(t_min, abs=1e-7) if key >= 0 else a[~key] == pytest.approx(t_max, abs=1e-7)
    assert min(outcomes.values()) > 100, outcomes


def test_project2_warm_start_equals_the_cold_solve():
    """A warm start is taken only where it is the optimum. The same problem warm-started from its own active
    bounds: no iteration, the same tensions. A nearby problem (p moved by ~3 N, as between two control cycles)
    and an unrelated random one, each warm-started from those bounds: the same tensions and infeasibility
    verdicts as the cold solve of `project`, whether the start was taken or not. Tolerance 1e-9 N: the vertex
    solved directly against the iterates."""
    rng = np.random.default_rng(21)
    count = {"same": 0, "near_taken": 0, "near_rejected": 0, "other_taken": 0, "other_rejected": 0}
    for _ in range(3000):
        N, p, lam0, t_min, t_max = _box_problem(rng)
        lam0_l = None if lam0 is None else lam0.tolist()
        _, _, keys = project2(N.tolist(), p.tolist(), lam0_l, t_min, t_max, 1e-7, 36)
        if not keys:
            continue
        b, _ = project(N, p, lam0, t_min, t_max, 1e-7, 36)
        again, it, keys2 = project2(N.tolist(), p.tolist(), lam0_l, t_min, t_max, 1e-7, 36, warm=keys)
        assert it == 0 and keys2 == keys
        np.testing.assert_allclose(again, b, rtol=0, atol=1e-9)
        count["same"] += 1
        p_near = p + rng.normal(0.0, 3.0, 8)
        p_other = rng.uniform(-50.0, 150.0, 8)
        for name, pp in (("near", p_near), ("other", p_other)):
            b, _ = project(N, pp, lam0, t_min, t_max, 1e-7, 36)
            a, it, _ = project2(N.tolist(), pp.tolist(), lam0_l, t_min, t_max, 1e-7, 36, warm=keys)
            assert (a is None) == (b is None)
            if a is not None:
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
            count[name + ("_taken" if it == 0 and a is not None else "_rejected")] += 1
    assert min(count.values()) >= 10, count
    assert count["near_taken"] > count["near_rejected"], count


# ---- QP (OSQP): the extension object called directly vs the public update/solve API --------------------------
@pytest.mark.parametrize("rig_name", ALL_RIGS)
def test_qp_direct_osqp_calls_equal_public_api(rig_name):
    """Same OSQP problem (the full QP of solve_reference) through both call paths, with the per-cycle step
    limit; then an infeasible wrench. Tolerance 1e-9 N: the same solver iterates on the same data; only the call
    path differs."""
    rig = _rig(rig_name)
    ts = rig.tension
    rng = np.random.default_rng(13)
    fast = QPSolver(rig.dof, rig.n, ts["t_min"], ts["t_max"], max_step=5.0)
    slow = QPSolver(rig.dof, rig.n, ts["t_min"], ts["t_max"], max_step=5.0)
    slow._S = None  # the public-API path
    for q in _poses(rig, rng, 30):
        J = rig.geometry.structure_matrix(q)
        w = J @ rng.uniform(ts["t_min"] + 20.0, 0.5 * ts["t_max"], rig.n)
        a, b = fast.solve_reference(J, w), slow.solve_reference(J, w)
        assert a.status == b.status
        np.testing.assert_allclose(a.tau, b.tau, atol=1e-9)
    w_big = 1e3 * J @ np.full(rig.n, ts["t_max"])
    assert fast.solve_reference(J, w_big).status == slow.solve_reference(J, w_big).status == "fallback_last"
    np.testing.assert_allclose(fast.result.tau, slow.result.tau, atol=1e-9)


# ---- QP, r = 2: the QP in null-space coordinates (_solve_reduced) vs the full QP (solve_reference) ------------
@pytest.mark.parametrize("max_step", (0.0, 5.0))
def test_qp_reduced_kernel_equals_full_qp(max_step):
    """The spatial rig at poses along a random walk, wrenches of tensions along a random walk; without a step
    limit the reference tension is t_min (lower bounds active in most solves), with the 5 N step limit the
    reference tension jumps between 150 and 250 N every 40 solves (the step limit active while the tensions
    follow). Now and then a wrench 50x too large (fallback) and back. Tolerance 1e-6 N on tau: both solve the
    same strictly convex QP with OSQP's polish step, which makes each answer exact on its active set; they
    differ by the rounding of two factorisations and by the equality rows, which the full QP meets to OSQP's
    tolerance and the reduced one to rounding (residuals both within 1e-6 |w|)."""
    rig = _rig("spatial8.toml")
    ts = rig.tension
    rng = np.random.default_rng(21)
    tau_ref = ts["t_min"] if max_step == 0.0 else None
    kern = QPSolver(6, 8, ts["t_min"], ts["t_max"], max_step=max_step, tau_ref=tau_ref)
    ref = QPSolver(6, 8, ts["t_min"], ts["t_max"], max_step=max_step, tau_ref=tau_ref)
    assert kern._R is not None
    statuses, active = set(), 0
    q = np.asarray(rig.trajectory["center"], float)
    t = np.full(8, 100.0)
    for k in range(600):
        if max_step > 0.0 and k % 40 == 0:
            for s in (kern, ref):
                s.set_tau_ref(150.0 if (k // 40) % 2 else 250.0)
        q = q + rng.normal(size=6) * 0.002
        J = rig.geometry.structure_matrix(q)
        t = np.clip(t + rng.normal(size=8) * 1.0, ts["t_min"], 0.95 * ts["t_max"])
        w = J @ t * (50.0 if k % 97 == 5 else 1.0)
        a = kern.solve(J, w).copy()
        b = ref.solve_reference(J, w).copy()
        statuses.add(a.status)
        assert a.status == b.status and a.feasible == b.feasible
        np.testing.assert_allclose(a.tau, b.tau, rtol=0, atol=1e-6)
        if a.feasible:
            limit = 1e-6 * max(1.0, float(np.linalg.norm(w)))
            assert a.residual <= limit and b.residual <= limit
            on_box = np.isclose(a.tau, kern._lo, rtol=0, atol=1e-9) | np.isclose(a.tau, kern._hi, rtol=0, atol=1e-9)
            active += int(on_box.any())
    assert kern.kernel_handoffs == 0
    assert {"ok", "fallback_last"} <= statuses, statuses
    assert active > 100, active  # a bound of the box (t_min, t_max or the step limit) was active


# ---- structure matrix (eq. 6): structure_matrix vs structure_matrix_reference --------------------------------
@pytest.mark.parametrize("rig_name", ALL_RIGS)
def test_structure_matrix_kernel_equals_reference(rig_name):
    """J = -(J-bar Upsilon)^T. Tolerance 1e-12 (J is dimensionless/metres of order 1): the same unit vectors and
    cross products, formed in another order."""
    rig = _rig(rig_name)
    geo = rig.geometry
    rng = np.random.default_rng(14)
    out = np.zeros((rig.dof, rig.n))
    for q in _poses(rig, rng, 500, spread=0.2):
        np.testing.assert_allclose(
            geo.structure_matrix(q, out=out), geo.structure_matrix_reference(q), rtol=0, atol=1e-12
        )


# ---- winch-encoder velocity: planar Cramer kernel vs the least-squares solve ---------------------------------
@pytest.mark.parametrize("rig_name", PLANAR_RIGS)
def test_velocity_from_length_rates_kernel_equals_reference(rig_name):
    """qdot from the cable length rates, least squares -J^T qdot = ldot. Tolerance 1e-10 relative to |qdot|:
    Cramer's rule on J J^T vs numpy's LU solve; J J^T of the workspace is well conditioned (< 1e3)."""
    rig = _rig(rig_name)
    geo = rig.geometry
    rng = np.random.default_rng(15)
    for q in _poses(rig, rng, 500, spread=0.2):
        J = geo.structure_matrix(q)
        qdot = rng.normal(size=3)
        ldot = -J.T @ qdot + rng.normal(0.0, 1e-3, rig.n)  # with encoder noise: a least-squares problem
        a = geo.velocity_from_length_rates(q, ldot, J=J)
        b = geo.velocity_from_length_rates_reference(ldot, J)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-10 * max(1.0, float(np.abs(b).max())))


def test_spatial_velocity_from_length_rates_kernel_equals_reference():
    """The spatial kernel (Cholesky of J J^T by LAPACK) against numpy's LU solve of the same normal equations,
    over the spatial workspace, with encoder noise; and a rank-deficient J is refused as the reference is."""
    rig = _rig("spatial8.toml")
    geo = rig.geometry
    rng = np.random.default_rng(17)
    for q in _poses(rig, rng, 500, spread=0.2):
        J = geo.structure_matrix(q)
        qdot = rng.normal(size=6)
        ldot = -J.T @ qdot + rng.normal(0.0, 1e-3, rig.n)
        a = geo.velocity_from_length_rates(q, ldot.tolist(), J=J)
        b = geo.velocity_from_length_rates_reference(ldot, J)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-10 * max(1.0, float(np.abs(b).max())))
        resid = -J.T @ a - ldot  # the least-squares residual is orthogonal to the columns of -J^T
        assert np.abs(J @ resid).max() < 1e-10 * max(1.0, float(np.abs(ldot).max()))
    J = geo.structure_matrix(np.zeros(6))
    J[5] = 0.0  # no moment about z: J J^T singular
    with pytest.raises(np.linalg.LinAlgError):
        geo.velocity_from_length_rates(np.zeros(6), np.zeros(rig.n), J=J)
    with pytest.raises(np.linalg.LinAlgError):
        geo.velocity_from_length_rates_reference(np.zeros(rig.n), J)


# ---- spatial regressor (eq. 9): spatial_regressor vs M qdd + C qd + G ----------------------------------------
def test_spatial_regressor_kernel_equals_inverse_dynamics():
    """Y(q, qd, qdd) theta = M qdd + C qd + G for random theta and states over the spatial workspace.
    Tolerance 1e-10 relative to the wrench: the same products of R, E, Edot summed in another order."""
    rig = _rig("spatial8.toml")
    rng = np.random.default_rng(16)
    for q in _poses(rig, rng, 300, spread=0.3):
        qd, qdd = rng.normal(size=6), rng.normal(size=6) * 3.0
        theta = rng.uniform([1.0, 0.01, 0.01, 0.01], [20.0, 2.0, 2.0, 2.0])
        body = RigidBody(6, theta[0], theta[1:], rig.body.gravity)
        a = spatial_regressor(q, qd, qdd, body.gravity) @ theta
        b = inverse_dynamics(body, q, qd, qdd)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-10 * max(1.0, float(np.abs(b).max())))


# ---- RISE inner loop (eq. 81): scalar step vs step_reference -------------------------------------------------
@pytest.mark.parametrize("rig_name", ALL_RIGS)
def test_rise_kernel_equals_reference(rig_name):
    """The rig's RISE gains and friction compensation, random tensions and shaft speeds, and a drive limit that
    clamps some steps. Tolerance 1e-9 N m: the integrals are the same Euler sums in another order, over 3000
    steps."""
    rig = _rig(rig_name)
    a, c = rig.actuator, rig.control["rise"]
    mk = lambda: RiseInnerLoop(
        rig.n,
        a["pulley_radius"],
        c["ks"],
        c["kr"],
        c["alpha2"],
        a["comp_viscous"],
        a["comp_coulomb"],
        a["friction_tanh"],
    )
    kern, ref = mk(), mk()
    kern.limit = ref.limit = 2.5
    rng = np.random.default_rng(17)
    worst, saturated = 0.0, 0
    for _ in range(3000):
        tm, td, om = rng.normal(40, 5, rig.n), rng.normal(40, 5, rig.n), rng.normal(0, 1, rig.n)
        ta = kern.step(tm, td, om, 1e-3).copy()
        tb = ref.step_reference(tm, td, om, 1e-3).copy()
        assert kern.n_saturated == ref.n_saturated
        saturated += kern.n_saturated
        worst = max(worst, float(np.abs(ta - tb).max()))
    assert worst < 1e-9
    assert saturated > 0


# ---- pose estimator: PoseEstimator (floats) vs PoseEstimatorReference (numpy) --------------------------------
@pytest.mark.parametrize("dof", (3, 6))
def test_estimator_kernel_equals_reference(dof):
    """The same frames through both: outliers, out-of-order frames, a NaN frame, frames outside the bounds or
    from the future, and a re-initialisation on a real jump. Tolerance 1e-12 m on the predictions and 1e-9
    relative on P: the same per-coordinate Kalman arithmetic, elementwise in both."""
    rng = np.random.default_rng(7)
    bounds = (np.full(6, -1.0), np.full(6, 1.0))
    a = PoseEstimator(dof, pose_std=5e-4, accel_std=0.3, bounds=bounds)
    b = PoseEstimatorReference(dof, pose_std=5e-4, accel_std=0.3, bounds=bounds)
    t, worst = 0.0, 0.0
    events = {"ok": 0, "rejected": 0}
    for k in range(3000):
        t += 0.005
        z = 0.1 * np.sin(0.3 * t + np.arange(dof)) + rng.normal(0.0, 5e-4, dof)
        tc, t_now = t, None
        if k % 97 == 13:
            z[k % dof] += 0.05  # an outlier
        if k % 211 == 50:
            tc = t - 0.02  # out of order
        if k % 503 == 7:
            z[0] = np.nan
        if k % 307 == 11:
            z[1] = 5.0  # outside the bounds
        if k % 401 == 3:
            t_now = t - 1.0  # captured in the future
        if 1500 <= k < 1507:
            z += 0.2  # a real jump: re-initialised after max_rejects
        ra, rb = a.update(tc, z, t_now), b.update(tc, z, t_now)
        assert ra == rb
        events["ok" if ra else "rejected"] += 1
        for tp in (t + 1e-3, t + 3e-3):
            qa, va = a.predict(tp)
            qb, vb = b.predict(tp)
            worst = max(worst, float(np.abs(qa - qb).max()), float(np.abs(va - vb).max()))
        assert (a.frames, a.rejected, a.out_of_order, a.implausible) == (
            b.frames,
            b.rejected,
            b.out_of_order,
            b.implausible,
        )
    np.testing.assert_allclose(a.P, b.P, rtol=1e-9, atol=1e-15)
    assert worst < 1e-12
    assert events["rejected"] > 30 and a.out_of_order > 5 and a.rejected > 30 and a.implausible > 10
    assert math.isfinite(a.t)


def test_estimator_kernel_equals_reference_through_the_yaw_wrap_and_the_singularity():
    """Spatial frames whose yaw turns through +-pi (reported wrapped into (-pi, pi]), a real move across pi that
    re-initialises the filter, and a stretch of frames at the ZYX singularity (theta = pi/2): both filters fuse,
    refuse and count the same frames and predict the same continuous pose (1e-12 rad; the wrap of the
    reference is numpy's remainder, the kernel's math.remainder)."""
    rng = np.random.default_rng(5)
    a = PoseEstimator(6, pose_std=2e-4, accel_std=0.3)
    b = PoseEstimatorReference(6, pose_std=2e-4, accel_std=0.3)
    t, worst, ok = 0.0, 0.0, 0
    for k in range(2000):
        t += 0.005
        psi = 2.5 + 0.6 * t + (0.3 if k >= 1200 else 0.0)  # through pi at t = 1.07 s; a real 0.3 rad move
        z = np.array([0.1, 0.0, 1.5, 0.05, 0.02, math.pi - (math.pi - psi) % (2 * math.pi)])
        z += rng.normal(0.0, 2e-4, 6)
        if 700 <= k < 720:
            z[4] = math.pi / 2  # singular
        ra, rb = a.update(t, z), b.update(t, z)
        assert ra == rb, k
        ok += ra
        qa, va = a.predict(t + 1e-3)
        qb, vb = b.predict(t + 1e-3)
        worst = max(worst, float(np.abs(qa - qb).max()), float(np.abs(va - vb).max()))
    assert (a.frames, a.rejected, a.singular) == (b.frames, b.rejected, b.singular)
    assert a.singular == 20 and a.rejected >= 5
    assert worst < 1e-12
    q, _ = a.predict(t)
    assert q[5] == pytest.approx(2.5 + 0.6 * t + 0.3, abs=5e-3)  # 8.8 rad: continuous, through +pi and +3 pi
