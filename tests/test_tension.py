"""Tension distribution (cdpr_rt.control.tension): equilibrium residual and BOTH bounds for every solver,
min(tau) == t_min for the r = 1 closed form, optimality of the r > 1 active set against a brute-force oracle,
infeasible wrenches and fallbacks, max_step, non-finite inputs, factory validation."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from cdpr_rt.control.tension import ClosedFormSolver, QPSolver, TensionResult, make_solver

T_MIN, T_MAX = 5.0, 200.0
KINDS = ("closed_form", "qp")


# ---------------------------------------------------------------------------------------------- geometry (test-own)
def _rot2(phi):
    c, s = np.cos(phi), np.sin(phi)
    return np.array([[c, -s], [s, c]])


def _rot3(phi, theta, psi):
    cx, sx, cy, sy, cz, sz = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta), np.cos(psi), np.sin(psi)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


# planar: anchors at the corners of a 2 m square, attachments at the corners of a 0.2 x 0.1 m rectangle, crossed
# in x (anchor (-1,-1) -> body corner (+0.1,-0.05), ...): wrench-closure for |x|,|y|,|phi| <= 0.3
PLANAR_A = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
PLANAR_B = np.array([[0.1, -0.05], [-0.1, -0.05], [-0.1, 0.05], [0.1, 0.05]])
# spatial: anchors at the corners of a 2 m cube, attachments at the corners of a 0.4 x 0.4 x 0.1 m box with x and
# z mirrored (wrench-closure for positions and angles within +-0.15)
CUBE = np.array([[x, y, z] for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)], dtype=float)
SPATIAL_A = CUBE
SPATIAL_B = CUBE * np.array([-1.0, 1.0, -1.0]) * np.array([0.2, 0.2, 0.05])


def planar_J(q, A=PLANAR_A, B=PLANAR_B):
    """J = -[u_i; b_i x u_i] (3 x n), u_i unit vector from anchor A_i to attachment B_i."""
    x, y, phi = q
    R = _rot2(phi)
    J = np.zeros((3, len(A)))
    for i in range(len(A)):
        b = R @ B[i]
        d = np.array([x, y]) + b - A[i]
        u = d / np.linalg.norm(d)
        J[:2, i] = -u
        J[2, i] = -(b[0] * u[1] - b[1] * u[0])
    return J


def spatial_J(q, A=SPATIAL_A, B=SPATIAL_B):
    R = _rot3(*q[3:])
    J = np.zeros((6, len(A)))
    for i in range(len(A)):
        b = R @ B[i]
        d = q[:3] + b - A[i]
        u = d / np.linalg.norm(d)
        J[:3, i] = -u
        J[3:, i] = -np.cross(b, u)
    return J


def random_planar(rng):
    return planar_J(np.r_[rng.uniform(-0.3, 0.3, 2), rng.uniform(-0.3, 0.3)])


def random_spatial(rng):
    return spatial_J(np.r_[rng.uniform(-0.15, 0.15, 3), rng.uniform(-0.15, 0.15, 3)])


def positive_null_vector(J):
    """Independent (SVD) check of wrench closure for r = 1."""
    nb = np.linalg.svd(J)[2][-1]
    nb = nb if nb.sum() > 0 else -nb
    return nb if (nb > 1e-9 * np.abs(nb).max()).all() else None


def feasible_wrench(J, rng):
    tau = rng.uniform(T_MIN + 0.5, T_MAX - 0.5, J.shape[1])
    return J @ tau


def rel_res(J, tau, w):
    return np.linalg.norm(J @ tau - w) / max(1.0, np.linalg.norm(w))


def assert_valid(res, J, w):
    assert res.feasible and res.status == "ok", res
    assert np.all(np.isfinite(res.tau))
    assert rel_res(J, res.tau, w) <= 1e-6
    assert np.all(res.tau >= T_MIN - 1e-6) and np.all(res.tau <= T_MAX + 1e-6), res.tau
    assert res.residual == pytest.approx(np.linalg.norm(J @ res.tau - w), abs=1e-9)
    np.testing.assert_array_equal(res.active_lower, res.tau <= T_MIN + 1e-6)
    np.testing.assert_array_equal(res.active_upper, res.tau >= T_MAX - 1e-6)


def test_geometry_is_wrench_closure():
    rng = np.random.default_rng(0)
    for _ in range(50):
        assert positive_null_vector(random_planar(rng)) is not None


# ------------------------------------------------------------------------------------------------ feasible wrenches
@pytest.mark.parametrize("kind", KINDS)
def test_planar_feasible_residual_and_bounds(kind):
    rng = np.random.default_rng(1)
    s = make_solver(kind, 3, 4, T_MIN, T_MAX)
    for _ in range(400):
        J = random_planar(rng)
        w = feasible_wrench(J, rng)
        assert_valid(s.solve(J, w), J, w)


@pytest.mark.parametrize("kind", KINDS)
def test_spatial_feasible_residual_and_bounds(kind):
    rng = np.random.default_rng(2)
    s = make_solver(kind, 6, 8, T_MIN, T_MAX)
    for _ in range(300):
        J = random_spatial(rng)
        w = feasible_wrench(J, rng)
        assert_valid(s.solve(J, w), J, w)


def test_bounds_close_to_t_max_are_respected():
    """Wrenches that need some cable near t_max (an upper-bound-ignoring solver fails here)."""
    rng = np.random.default_rng(3)
    for kind, dof, n, gen in [
        ("closed_form", 3, 4, random_planar),
        ("qp", 3, 4, random_planar),
        ("closed_form", 6, 8, random_spatial),
        ("qp", 6, 8, random_spatial),
    ]:
        s = make_solver(kind, dof, n, T_MIN, T_MAX)
        hits = 0
        for _ in range(100):
            J = gen(rng)
            tau = rng.uniform(T_MIN, 0.3 * T_MAX, n)
            tau[rng.integers(n)] = T_MAX - 0.01
            w = J @ tau
            res = s.solve(J, w)
            if res.feasible:
                hits += 1
                assert_valid(res, J, w)
        assert hits >= 50, (kind, dof, hits)


def test_closed_form_r1_min_is_t_min_and_matches_eq25():
    rng = np.random.default_rng(4)
    s = ClosedFormSolver(3, 4, T_MIN, T_MAX)
    for _ in range(300):
        J = random_planar(rng)
        w = feasible_wrench(J, rng)
        res = s.solve(J, w)
        assert res.feasible
        assert res.tau.min() == T_MIN
        assert res.active_lower.sum() >= 1 and res.active_lower[np.argmin(res.tau)]
        # eq. 25 computed independently: pinv(J) w + kappa nbar with kappa giving min = t_min
        nb = positive_null_vector(J)
        p = np.linalg.pinv(J) @ w
        ref = p + np.max((T_MIN - p) / nb) * nb
        np.testing.assert_allclose(res.tau, ref, rtol=0, atol=1e-8 * T_MAX)


def test_closed_form_r1_general_shape():
    """r = 1 outside 3 x 4 (numpy path): 5 x 6 with a known positive null vector."""
    rng = np.random.default_rng(6)
    s = ClosedFormSolver(5, 6, T_MIN, T_MAX)
    for _ in range(100):
        v = rng.uniform(0.5, 1.5, 6)
        M = rng.normal(size=(5, 6))
        J = M - np.outer(M @ v, v) / (v @ v)
        tau = rng.uniform(T_MIN + 0.5, T_MAX / 4, 6)
        w = J @ tau
        res = s.solve(J, w)
        assert_valid(res, J, w)
        assert res.tau.min() == T_MIN
        # unique on the line tau + k v
        k = (res.tau - tau) / v
        np.testing.assert_allclose(k, k[0], atol=1e-7)


def _oracle_min_norm(J, w, t_ref=None):
    """Brute force for r = 2: min |tau - t_ref| over J tau = w, box, by enumerating active sets of size <= 2."""
    n = J.shape[1]
    U, S, Vt = np.linalg.svd(J)
    p = np.linalg.pinv(J) @ w
    N = Vt[J.shape[0] :].T
    lam0 = np.zeros(N.shape[1]) if t_ref is None else N.T @ (t_ref - p)
    C = np.vstack([N, -N])
    b = np.r_[T_MIN - p, p - T_MAX]
    best, best_d = None, np.inf
    for k in range(0, 3):
        for act in itertools.combinations(range(2 * n), k):
            if k:
                A = C[list(act)]
                if np.linalg.matrix_rank(A) < k:
                    continue
                lam = lam0 - A.T @ np.linalg.solve(A @ A.T, A @ lam0 - b[list(act)])
            else:
                lam = lam0
            if np.all(C @ lam >= b - 1e-9):
                d = np.linalg.norm(lam - lam0)
                if d < best_d:
                    best, best_d = lam, d
    return None if best is None else p + N @ best


def test_closed_form_r2_is_min_norm_against_oracle_and_qp():
    rng = np.random.default_rng(7)
    cf = ClosedFormSolver(6, 8, T_MIN, T_MAX)
    qp0 = QPSolver(6, 8, T_MIN, T_MAX, tau_ref=0.0)  # same problem through OSQP
    n_active = 0
    for _ in range(60):
        J = random_spatial(rng)
        w = feasible_wrench(J, rng)
        res = cf.solve(J, w)
        assert_valid(res, J, w)
        ref = _oracle_min_norm(J, w)
        np.testing.assert_allclose(res.tau, ref, atol=1e-7 * T_MAX)
        q = qp0.solve(J, w)
        assert q.feasible
        np.testing.assert_allclose(res.tau, q.tau, atol=1e-4)
        n_active += int(res.active_lower.any())
    assert n_active >= 30  # the lower bound is active in most cases: the active set is exercised


def test_closed_form_r2_with_t_ref():
    rng = np.random.default_rng(8)
    t_ref = np.full(8, 60.0)
    cf = ClosedFormSolver(6, 8, T_MIN, T_MAX, t_ref=t_ref)
    for _ in range(30):
        J = random_spatial(rng)
        w = feasible_wrench(J, rng)
        res = cf.solve(J, w)
        assert_valid(res, J, w)
        np.testing.assert_allclose(res.tau, _oracle_min_norm(J, w, t_ref), atol=1e-7 * T_MAX)


def test_qp_tracks_tau_ref():
    """With a feasible interior optimum the QP returns the projection of tau_ref onto J tau = w."""
    rng = np.random.default_rng(9)
    s = QPSolver(3, 4, T_MIN, T_MAX)  # tau_ref = mid
    mid = np.full(4, 0.5 * (T_MIN + T_MAX))
    for _ in range(50):
        J = random_planar(rng)
        w = J @ (mid + rng.uniform(-20, 20, 4))
        res = s.solve(J, w)
        ref = mid + np.linalg.pinv(J) @ (w - J @ mid)
        if T_MIN < ref.min() and ref.max() < T_MAX:
            np.testing.assert_allclose(res.tau, ref, atol=1e-5)


# ------------------------------------------------------------------------------------------- infeasible wrenches
def _huge_wrench(J, rng):
    d = rng.normal(size=J.shape[0])
    return d / np.linalg.norm(d) * 2.0 * J.shape[1] * T_MAX * np.abs(J).max() * 3


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("geom", ["planar", "spatial"])
def test_huge_wrench_fallbacks(kind, geom):
    rng = np.random.default_rng(10)
    gen, dof, n = (random_planar, 3, 4) if geom == "planar" else (random_spatial, 6, 8)
    last = make_solver(kind, dof, n, T_MIN, T_MAX, fallback="last_feasible")
    clamp = make_solver(kind, dof, n, T_MIN, T_MAX, fallback="clamp")
    J = gen(rng)
    w_big = _huge_wrench(J, rng)
    # no feasible solution seen yet: last_feasible behaves as clamp
    r0 = last.solve(J, w_big)
    assert not r0.feasible and r0.status == "clamped"
    w_ok = feasible_wrench(J, rng)
    good = last.solve(J, w_ok).copy()
    assert good.feasible
    for _ in range(5):
        J2 = gen(rng)
        w2 = _huge_wrench(J2, rng)
        r = last.solve(J2, w2)
        assert not r.feasible and r.status == "fallback_last"
        np.testing.assert_array_equal(r.tau, good.tau)
        assert r.residual == pytest.approx(np.linalg.norm(J2 @ r.tau - w2))
        assert r.residual > 1.0
        c = clamp.solve(J2, w2)
        assert not c.feasible and c.status == "clamped"
        assert np.all(np.isfinite(c.tau))
        assert np.all(c.tau >= T_MIN) and np.all(c.tau <= T_MAX)
        assert c.residual == pytest.approx(np.linalg.norm(J2 @ c.tau - w2))
        assert c.residual > 1.0
        np.testing.assert_array_equal(c.active_lower, c.tau <= T_MIN + 1e-6)
        np.testing.assert_array_equal(c.active_upper, c.tau >= T_MAX - 1e-6)
    # recovers on the next feasible wrench; reset() forgets the last feasible solution
    assert_valid(last.solve(J, w_ok), J, w_ok)
    last.reset()
    assert last.solve(J, w_big).status == "clamped"


def test_closed_form_clamp_is_clip_of_eq25():
    rng = np.random.default_rng(11)
    s = ClosedFormSolver(3, 4, T_MIN, T_MAX, fallback="clamp")
    J = random_planar(rng)
    nb = positive_null_vector(J)
    w = J @ np.array([T_MIN, T_MAX, T_MAX, T_MAX]) * 1.5  # needs tensions above t_max
    p = np.linalg.pinv(J) @ w
    ref = p + np.max((T_MIN - p) / nb) * nb
    assert ref.max() > T_MAX
    res = s.solve(J, w)
    assert res.status == "clamped"
    np.testing.assert_allclose(res.tau, np.clip(ref, T_MIN, T_MAX), atol=1e-8 * T_MAX)


# all anchors above the platform: every cable pulls upwards -> no wrench closure, downward force impossible
TOP_A = np.array([[-1.0, 1.0], [-0.4, 1.0], [0.4, 1.0], [1.0, 1.0]])


@pytest.mark.parametrize("fallback", ["last_feasible", "clamp"])
def test_no_wrench_closure(fallback):
    J = planar_J(np.array([0.0, 0.0, 0.0]), A=TOP_A, B=PLANAR_B)
    nb = np.linalg.svd(J)[2][-1]
    assert nb.min() < 0 < nb.max()  # mixed-sign null vector: no wrench closure
    w_down = np.array([0.0, -50.0, 0.0])
    for kind in KINDS:
        s = make_solver(kind, 3, 4, T_MIN, T_MAX, fallback=fallback)
        res = s.solve(J, w_down)
        assert not res.feasible and res.status == "clamped"
        assert np.all(np.isfinite(res.tau)) and np.all(res.tau >= T_MIN) and np.all(res.tau <= T_MAX)
        assert res.residual == pytest.approx(np.linalg.norm(J @ res.tau - w_down))
    # eq. 25 needs a positive null vector: the closed form refuses even a wrench a positive tau produces
    rng = np.random.default_rng(12)
    w_up = J @ rng.uniform(20, 30, 4)
    cf = ClosedFormSolver(3, 4, T_MIN, T_MAX, fallback=fallback)
    assert not cf.solve(J, w_up).feasible
    assert QPSolver(3, 4, T_MIN, T_MAX).solve(J, w_up).feasible  # the bounded QP still finds one


@pytest.mark.parametrize("kind", KINDS)
def test_singular_J(kind):
    rng = np.random.default_rng(13)
    J = random_planar(rng)
    J[2] = J[0]  # rank 2
    s = make_solver(kind, 3, 4, T_MIN, T_MAX, fallback="clamp")
    res = s.solve(J, np.array([1.0, 2.0, 3.0]))
    assert not res.feasible
    assert np.all(np.isfinite(res.tau)) and np.all(res.tau >= T_MIN) and np.all(res.tau <= T_MAX)


# ------------------------------------------------------------------------------------------------------ max_step
def test_qp_max_step_binds_and_is_respected():
    rng = np.random.default_rng(14)
    step = 2.0
    s = QPSolver(3, 4, T_MIN, T_MAX, max_step=step, fallback="clamp")
    free = QPSolver(3, 4, T_MIN, T_MAX)
    n_binding = 0
    for _ in range(50):
        J = random_planar(rng)
        w = feasible_wrench(J, rng)
        opt = free.solve(J, w).tau.copy()
        # another solution of the same wrench, 20 N (along nbar) away from the QP optimum
        nb = positive_null_vector(J)
        prev = opt + 20.0 * nb / nb.max()
        if prev.max() > T_MAX:
            prev = opt - 20.0 * nb / nb.max()
            if prev.min() < T_MIN:
                continue
        res = s.solve(J, w, tau_prev=prev)
        assert_valid(res, J, w)
        assert np.abs(res.tau - prev).max() <= step + 1e-6
        assert np.abs(opt - prev).max() > step  # without the limit it would have moved further
        n_binding += int(np.abs(res.tau - prev).max() > step - 1e-3)
    assert n_binding >= 25


@pytest.mark.parametrize("fallback", ["last_feasible", "clamp"])
def test_qp_max_step_sequence_with_jump(fallback):
    """A smooth wrench sequence with a jump: every output moves <= max_step from the previous one."""
    rng = np.random.default_rng(15)
    step = 1.0
    s = QPSolver(3, 4, T_MIN, T_MAX, max_step=step, fallback=fallback)
    J = random_planar(rng)
    tau_a = np.array([40.0, 50.0, 60.0, 70.0])
    tau_b = np.array([120.0, 30.0, 90.0, 60.0])
    prev = s.solve(J, J @ tau_a).tau.copy()  # first call: no previous output, no step limit
    statuses = set()
    for k in range(300):
        tau_k = tau_a if k < 20 else tau_b  # jump at k = 20
        w = J @ tau_k + 0.01 * np.sin(k / 10.0)
        res = s.solve(J, w)  # tau_prev=None: the previous output is used
        statuses.add(res.status)
        assert np.all(np.isfinite(res.tau))
        assert np.abs(res.tau - prev).max() <= step + 1e-6
        assert np.all(res.tau >= T_MIN - 1e-6) and np.all(res.tau <= T_MAX + 1e-6)
        if res.feasible:
            assert rel_res(J, res.tau, w) <= 1e-6
        prev = res.tau.copy()
    assert "ok" in statuses
    if fallback == "clamp":
        assert "clamped" in statuses and res.status == "ok"  # converges at max_step per cycle
    else:
        assert "fallback_last" in statuses


# ------------------------------------------------------------------------------------------------- non-finite input
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("geom", ["planar", "spatial"])
def test_non_finite_inputs(kind, geom):
    rng = np.random.default_rng(16)
    gen, dof, n = (random_planar, 3, 4) if geom == "planar" else (random_spatial, 6, 8)
    J = gen(rng)
    w = feasible_wrench(J, rng)
    bad = []
    for val in (np.nan, np.inf, -np.inf):
        Jb = J.copy()
        Jb[1, 2] = val
        bad.append((Jb, w))
        wb = w.copy()
        wb[0] = val
        bad.append((J, wb))
    last = make_solver(kind, dof, n, T_MIN, T_MAX, fallback="last_feasible")
    clamp = make_solver(kind, dof, n, T_MIN, T_MAX, fallback="clamp")
    good = last.solve(J, w).copy()
    assert good.feasible
    tau_prev = np.full(n, 1000.0)
    for Jb, wb in bad:
        r = last.solve(Jb, wb)
        assert not r.feasible and r.status == "fallback_last"
        np.testing.assert_array_equal(r.tau, good.tau)
        assert not np.isnan(r.residual)
        c = clamp.solve(Jb, wb, tau_prev=tau_prev)
        assert not c.feasible and c.status == "infeasible"
        np.testing.assert_array_equal(c.tau, np.full(n, T_MAX))  # tau_prev clipped
        c = clamp.solve(Jb, wb)
        assert c.status == "infeasible" and np.all(c.tau == T_MIN)
        assert c.residual == np.inf
    # both recover
    assert_valid(last.solve(J, w), J, w)
    assert_valid(clamp.solve(J, w), J, w)


def test_qp_non_finite_tau_prev_is_ignored():
    rng = np.random.default_rng(17)
    s = QPSolver(3, 4, T_MIN, T_MAX, max_step=1.0)
    J = random_planar(rng)
    w = feasible_wrench(J, rng)
    assert_valid(s.solve(J, w, tau_prev=np.array([np.nan, 1.0, 2.0, 3.0])), J, w)


# ------------------------------------------------------------------------------------------ interface / factory
def test_result_is_reused_and_copy_is_independent():
    rng = np.random.default_rng(18)
    for kind in KINDS:
        s = make_solver(kind, 3, 4, T_MIN, T_MAX)
        J = random_planar(rng)
        r1 = s.solve(J, feasible_wrench(J, rng))
        keep = r1.copy()
        assert isinstance(keep, TensionResult) and keep is not r1
        r2 = s.solve(J, feasible_wrench(J, rng))
        assert r2 is r1 and r2.tau is r1.tau
        assert not np.array_equal(keep.tau, r2.tau)
        keep.tau[:] = -1.0
        assert np.all(r2.tau >= T_MIN - 1e-6)


def test_accepts_lists_and_rejects_wrong_shapes():
    rng = np.random.default_rng(19)
    J = random_planar(rng)
    w = feasible_wrench(J, rng)
    for kind in KINDS:
        s = make_solver(kind, 3, 4, T_MIN, T_MAX)
        assert_valid(s.solve(J.tolist(), w.tolist()), J, w)
        with pytest.raises(ValueError):
            s.solve(J.T, w)
        with pytest.raises(ValueError):
            s.solve(J, w[:2])


@pytest.mark.parametrize(
    "args, match",
    [
        (("simplex", 3, 4, 5.0, 100.0), "unknown tension solver kind"),
        (("qp", 3, 4, -1.0, 100.0), "t_min must be >= 0"),
        (("closed_form", 3, 4, 100.0, 100.0), "t_min < t_max"),
        (("closed_form", 3, 4, 150.0, 100.0), "t_min < t_max"),
        (("qp", 3, 3, 5.0, 100.0), "n_cables > dof"),
        (("closed_form", 3, 4, 5.0, float("nan")), "finite"),
    ],
)
def test_factory_validation(args, match):
    with pytest.raises(ValueError, match=match):
        make_solver(*args)


def test_factory_options():
    with pytest.raises(ValueError, match="fallback"):
        make_solver("qp", 3, 4, 5.0, 100.0, fallback="zero")
    with pytest.raises(ValueError, match="max_step"):
        make_solver("qp", 3, 4, 5.0, 100.0, max_step=-1.0)
    assert isinstance(make_solver("closed_form", 6, 8, 5.0, 100.0), ClosedFormSolver)
    assert isinstance(make_solver("qp", 6, 8, 5.0, 100.0, max_step=3.0), QPSolver)


def test_deterministic():
    rng = np.random.default_rng(20)
    cases = [(J, feasible_wrench(J, rng)) for J in (random_spatial(rng) for _ in range(20))]
    for kind in KINDS:
        a = make_solver(kind, 6, 8, T_MIN, T_MAX)
        b = make_solver(kind, 6, 8, T_MIN, T_MAX)
        for J, w in cases:
            np.testing.assert_array_equal(a.solve(J, w).tau, b.solve(J, w).tau)
