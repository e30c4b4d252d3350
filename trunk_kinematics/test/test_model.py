"""Tests of the kinematic model against independent computations."""

import numpy as np
from numpy.testing import assert_allclose
import pytest
from scipy.integrate import solve_ivp
from trunk_kinematics import (JointFit, rot_z, section_joints_fit, tangent_from_angles,
                              TrunkModel)


def _lengths(n, rng):
    return rng.uniform(0.1, 0.3, n)


def _random_q(model, rng, straight=0.25):
    """Random q over the full range, some sections exactly straight, some tiny kappa."""
    q = model.sample_q(rng, straight_fraction=straight)
    tiny = rng.random(model.n_sections) < 0.15
    q[1::2][tiny] = rng.choice([1e-9, -1e-9, 1e-12], tiny.sum())
    return q


def _integrate_backbone(model, q):
    """Frames at section ends by integrating r' = R e_z, R' = R [w]x numerically."""
    R = np.eye(3)
    r = np.zeros(3)
    out = [np.eye(4)]
    for s in range(model.n_sections):
        phi, kappa = q[2 * s], q[2 * s + 1]
        R = R @ rot_z(phi)  # twist at the section's start
        w = np.array([0.0, -kappa, 0.0])  # bend about the local y axis, body frame

        def rhs(_, y, w=w):
            Rm = y[3:].reshape(3, 3)
            wx = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
            return np.concatenate([Rm[:, 2], (Rm @ wx).reshape(-1)])

        sol = solve_ivp(rhs, (0.0, model.section_lengths[s]),
                        np.concatenate([r, R.reshape(-1)]), method='DOP853',
                        rtol=1e-12, atol=1e-14)
        r = sol.y[:3, -1]
        R = sol.y[3:, -1].reshape(3, 3)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = r
        out.append(T)
        # The integrated frame drifts from the twisted start's x/y only through R.
    return np.array(out)


@pytest.mark.parametrize('n', [1, 4, 7])
def test_forward_kinematics_matches_ode_integration(n):
    rng = np.random.default_rng(100 + n)
    model = TrunkModel(_lengths(n, rng))
    for _ in range(100):
        q = _random_q(model, rng)
        T = model.frames(q)
        T_ode = _integrate_backbone(model, q)
        assert_allclose(T, T_ode, atol=1e-9, rtol=0)
        # backbone points along the arcs agree with the frames at the section ends
        pts = model.backbone(q, 5)
        assert_allclose(pts[5::5], T[1:, :3, 3], atol=1e-12)


def test_section_transform_is_paper_equation_5():
    model = TrunkModel([0.2])
    rng = np.random.default_rng(3)
    for _ in range(50):
        phi, kappa, ls = rng.uniform(-np.pi, np.pi), rng.uniform(-10, 10), 0.2
        A = model.section_transform(phi, kappa, ls)
        c, s = np.cos(kappa * ls), np.sin(kappa * ls)
        cp, sp = np.cos(phi), np.sin(phi)
        R = np.array([[cp * c, -sp, -cp * s], [sp * c, cp, -sp * s], [s, 0, c]])
        t = np.array([-cp / kappa + cp * c / kappa, -sp / kappa + sp * c / kappa, s / kappa])
        assert_allclose(A[:3, :3], R, atol=1e-14)
        assert_allclose(A[:3, 3], t, atol=1e-12)


def test_straight_limits_are_exact():
    model = TrunkModel([0.3, 0.2])
    q = np.array([0.7, 0.0, -2.0, 0.0])
    T = model.frames(q)
    assert_allclose(T[-1][:3, 3], [0, 0, 0.5], atol=1e-15)
    assert_allclose(T[1][:3, :3], rot_z(0.7), atol=1e-15)
    for k in (1e-12, -1e-12, 1e-9):
        Tk = model.frames(np.array([0.7, k, -2.0, k]))
        assert np.all(np.isfinite(Tk))
        assert_allclose(Tk, T, atol=1e-9)


def _central_difference(fun, q, h):
    cols = []
    for j in range(q.size):
        dq = np.zeros_like(q)
        dq[j] = h
        cols.append((fun(q + dq) - fun(q - dq)) / (2 * h))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize('n', [1, 4, 7])
def test_task_jacobian_matches_finite_differences(n):
    rng = np.random.default_rng(200 + n)
    model = TrunkModel(_lengths(n, rng))
    cases = [np.zeros(2 * n), np.tile([0.3, 0.0], n), np.tile([1.0, 1e-9], n)]
    cases += [_random_q(model, rng) for _ in range(110)]
    cases += [model.sample_q(rng, bend=1e-3) for _ in range(10)]  # near straight
    for q in cases:
        p, J = model.task_pose_and_jacobian(q)
        assert_allclose(p, model.task_pose(q), atol=1e-15)
        J_fd = _central_difference(model.task_pose, q, 1e-6)
        assert_allclose(J, J_fd, atol=2e-7, rtol=0)
        assert_allclose(model.jacobian(q), J, atol=0)


@pytest.mark.parametrize('n', [1, 4])
def test_backbone_jacobians_match_finite_differences(n):
    rng = np.random.default_rng(300 + n)
    model = TrunkModel(_lengths(n, rng))
    cases = [np.zeros(2 * n), np.tile([0.5, 1e-9], n)]
    cases += [_random_q(model, rng) for _ in range(100)]
    for q in cases:
        pts, J = model.backbone_jacobians(q, 4)
        assert pts.shape == (1 + 4 * n, 3) and J.shape == (1 + 4 * n, 3, 2 * n)
        J_fd = _central_difference(lambda x: model.backbone(x, 4), q, 1e-6)
        assert_allclose(J, J_fd, atol=2e-8, rtol=0)


def test_section_joints_round_trip_full_range():
    rng = np.random.default_rng(4)
    ls = 0.22
    model = TrunkModel([ls])
    for _ in range(500):
        phi = rng.uniform(-np.pi + 1e-6, np.pi)
        bend = rng.uniform(-(np.pi - 0.1), np.pi - 0.1)
        R = model.section_rotation(phi, bend / ls, ls)
        phi_e, kappa_e = model.section_joints(R, ls)
        assert phi_e == pytest.approx(phi, abs=1e-12)
        assert kappa_e == pytest.approx(bend / ls, abs=1e-11)
    # straight: R = Rz(phi) still gives phi
    fit = section_joints_fit(rot_z(2.5), ls)
    assert fit.phi == pytest.approx(2.5, abs=1e-14) and fit.kappa == 0.0
    assert fit.status == JointFit.STRAIGHT


def test_section_joints_of_perturbed_rotation_is_nearest_model_rotation():
    rng = np.random.default_rng(5)
    ls = 0.2
    model = TrunkModel([ls])
    for _ in range(100):
        phi, bend = rng.uniform(-3, 3), rng.uniform(-2.5, 2.5)
        R_true = model.section_rotation(phi, bend / ls, ls)
        w = rng.normal(scale=0.02, size=3)
        th = np.linalg.norm(w)
        k = w / th
        Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = R_true @ (np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx)
        fit = section_joints_fit(R, ls)
        assert fit.status == JointFit.LEAST_SQUARES

        def cost(p, R=R):
            return np.linalg.norm(model.section_rotation(p[0], p[1] / ls, ls) - R)

        best = cost([fit.phi, fit.kappa * ls])
        assert best == pytest.approx(fit.residual, abs=1e-12)
        # a local minimum: every nearby model rotation is farther
        for d in rng.normal(scale=1e-4, size=(20, 2)):
            assert cost([fit.phi + d[0], fit.kappa * ls + d[1]]) >= best - 1e-15
        # and close to the truth
        assert abs(np.angle(np.exp(1j * (fit.phi - phi)))) < 0.1
        assert abs(fit.kappa * ls - bend) < 0.1


def test_task_pose_convention():
    model = TrunkModel([0.2, 0.2])
    rng = np.random.default_rng(6)
    for _ in range(50):
        q = model.sample_q(rng)
        T = model.tip_frame(q)
        p = model.task_pose(q)
        assert_allclose(tangent_from_angles(p[3], p[4]), T[:3, 2], atol=1e-12)
        assert_allclose(p[:3], T[:3, 3], atol=0)


def test_limits_and_validation():
    model = TrunkModel([0.2, 0.1], max_bend=[1.0, 0.5])
    assert_allclose(model.kappa_limits, [5.0, 5.0])
    q = np.array([0.0, 10.0, 0.0, -10.0])
    assert not model.within_limits(q)
    assert_allclose(model.clip_to_limits(q), [0.0, 5.0, 0.0, -5.0])
    assert_allclose(model.clip_to_limits(q, margin=0.1), [0.0, 4.5, 0.0, -4.0])
    assert model.joint_names() == ['phi1', 'kappa1', 'phi2', 'kappa2']
    with pytest.raises(ValueError):
        TrunkModel([])
    with pytest.raises(ValueError):
        TrunkModel([0.1, -0.1])
    with pytest.raises(ValueError):
        TrunkModel([0.1], max_bend=4.0)
    with pytest.raises(ValueError):
        model.frames(np.zeros(3))


def test_quaternions_near_the_float_range_do_not_overflow():
    from trunk_kinematics import matrix_from_quaternion, unit_quaternion
    # 1e200 squared overflows: the norm is taken after scaling by the largest component
    assert_allclose(matrix_from_quaternion([1e200, 0.0, 0.0, 0.0]), np.diag([1.0, -1.0, -1.0]),
                    atol=1e-15)
    assert_allclose(unit_quaternion([3e300, 0.0, 0.0, 4e300]), [0.6, 0.0, 0.0, 0.8],
                    atol=1e-15)
    assert_allclose(unit_quaternion([1e-200, 0.0, 0.0, 1e-200], min_norm=0.0) @ [1, 0, 0, 1],
                    np.sqrt(2.0), atol=1e-15)
    with pytest.raises(ValueError, match='non-zero'):
        unit_quaternion([1e-200, 0.0, 0.0, 1e-200])   # below the default min_norm
    for bad in ([0.0, 0.0, 0.0, 0.0], [np.inf, 0.0, 0.0, 1.0], [np.nan, 0, 0, 1], [1, 0, 0]):
        with pytest.raises(ValueError):
            matrix_from_quaternion(bad) if len(bad) == 4 else unit_quaternion(bad)
