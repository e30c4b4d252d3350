"""StateFilter: exact prediction, growing and shrinking uncertainty, gating, tip covariance."""

import numpy as np
from numpy.testing import assert_allclose
import pytest
from scipy.spatial.transform import Rotation
from trunk_kinematics import RobotConfig, TrunkModel, wrap_angle
from trunk_vision import (CorrectionStatus, EstimateStatus, FilterStatus, Method,
                          ShapeEstimate, ShapeEstimator, StateFilter)

LENGTHS = [0.24, 0.22, 0.20, 0.18]
Q_BENT = np.array([0.3, 1.0, -0.5, 1.5, 0.2, -1.0, 1.0, 0.5])


@pytest.fixture(scope='module')
def model():
    return TrunkModel(LENGTHS)


def fit(q, cov, valid=None):
    """Return a vision fit of q with covariance cov (2N, 2N), all sections valid by default."""
    n = len(q) // 2
    valid = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
    return ShapeEstimate(np.asarray(q, float), valid, 0.1, Method.REFINED,
                         EstimateStatus.OK if valid.all() else EstimateStatus.PARTIAL,
                         covariance=np.asarray(cov, float))


def end_jacobians(model, q, eps=1e-6):
    """Return d(end origin)/dq (N, 3, 2N) by central differences of model.frames."""
    J = np.zeros((model.n_sections, 3, q.size))
    for j in range(q.size):
        dq = np.zeros(q.size)
        dq[j] = eps
        diff = model.frames(q + dq)[1:, :3, 3] - model.frames(q - dq)[1:, :3, 3]
        J[:, :, j] = diff / (2 * eps)
    return J


def test_zero_noise_prediction_follows_euler_integration(model):
    # commands on a millisecond grid, with a gap longer than the timeout and a watchdog
    # zero; the test integrates them by Euler in 1 ms steps
    timeout_ms = 100
    commands = {0: [4.0, 0.5, -0.3, 0.2, 0.0, -0.4, 0.7, 0.1],
                40: [0.5, 0.2, 0.1, -0.6, 0.3, 0.2, 0.0, 0.3],
                90: [0.2, -0.1, 0.4, 0.1, -0.2, 0.0, 0.5, -0.2],      # stale from 190 on
                350: [0.0] * 8,                                        # watchdog zero
                420: [0.3, 0.3, 0.3, 0.3, -0.3, -0.3, -0.3, -0.3]}
    f = StateFilter(model, process_std=0.0, slip=0.0, command_timeout=timeout_ms * 1e-3)
    q0 = np.array([3.0, 0.5, -1.0, -0.8, 0.2, 0.9, -3.1, 0.1])       # phi1 wraps
    status = f.correct(0.0, fit(q0, np.zeros((8, 8))))
    assert status.status == CorrectionStatus.INITIALISED
    for stamp, c in commands.items():
        f.add_command(stamp * 1e-3, c)
    stamps = sorted(commands)
    q = q0.copy()
    checks = {35, 100, 260, 400, 600}
    for k in range(601):
        if k in checks:
            state = f.predict(k * 1e-3)
            expected = q.copy()
            expected[0::2] = wrap_angle(expected[0::2])
            assert_allclose(state.q, expected, rtol=0, atol=1e-12)
            assert np.all(state.covariance == 0.0)
        last = [s for s in stamps if s <= k]
        if last and k - last[-1] < timeout_ms:
            q = q + np.asarray(commands[last[-1]]) * 1e-3
    assert q[0] > np.pi and f.current().q[0] < 0.0        # phi1 went past pi: wrapped


def test_stale_command_counts_as_zero(model):
    f = StateFilter(model, process_std=0.0, command_timeout=0.1)
    f.correct(1.0, fit(Q_BENT, 1e-6 * np.eye(8)))
    c = np.array([0.1, 0.2, -0.1, 0.3, 0.0, -0.2, 0.1, 0.05])
    f.add_command(1.0, c)
    state = f.predict(2.0)
    assert_allclose(state.q, Q_BENT + 0.1 * c, atol=1e-12)
    assert_allclose(f.command_at(1.05), c)
    assert np.all(f.command_at(1.15) == 0.0)
    # a later command takes over; a watchdog zero stops the motion before the timeout
    f.add_command(2.0, c)
    f.add_command(2.03, np.zeros(8))
    assert_allclose(f.predict(3.0).q, Q_BENT + 0.13 * c, atol=1e-12)


def test_prediction_holds_curvatures_at_their_limits(model):
    f = StateFilter(model, process_std=0.0, command_timeout=1.0)
    q0 = np.zeros(8)
    f.correct(0.0, fit(q0, 1e-6 * np.eye(8)))
    limit = model.kappa_limits[0]
    c = np.zeros(8)
    c[1] = 2.0 * limit                       # kappa1 reaches its limit at 0.5 s
    f.add_command(0.0, c)
    f.add_command(0.8, -c)                   # then back, from the limit, not from 1.6 x
    q = f.predict(0.8).q
    assert q[1] == limit
    assert_allclose(q[[0, 2, 3, 4, 5, 6, 7]], 0.0, atol=0.0)
    q = f.predict(1.05).q                    # 0.25 s back: half the way to straight
    assert_allclose(q[1], 0.5 * limit, rtol=1e-12)
    c = np.zeros(8)
    c[3] = -4.0 * model.kappa_limits[1]      # and the lower limit, over two intervals
    f.add_command(1.1, c)
    f.add_command(1.2, c)
    assert f.predict(1.6).q[3] == -model.kappa_limits[1]


def test_process_noise_with_slip(model):
    f = StateFilter(model, process_std=(0.01, 0.03), slip=0.2, command_timeout=0.5)
    P0 = 1e-6 * np.eye(8)
    f.correct(0.0, fit(Q_BENT, P0))
    c = np.array([0.1, 0.2, -0.1, 0.3, 0.0, -0.2, 0.1, 0.05])
    f.add_command(0.1, c)
    P = f.predict(0.4).covariance
    sigma2 = np.tile([0.01 ** 2, 0.03 ** 2], 4)
    expected = P0 + np.diag(sigma2 * 0.4 + (0.2 * c) ** 2 * 0.3)
    assert_allclose(P, expected, rtol=1e-12, atol=1e-18)


def test_unseen_sections_cross_the_bound_at_the_predicted_time(model):
    bound = 0.005
    f = StateFilter(model, process_std=(0.02, 0.05), max_position_std=bound)
    P0 = 1e-8 * np.eye(8)
    f.correct(0.0, fit(Q_BENT, P0))
    assert f.current().valid
    # no correction: P(t) = P0 + D t with q fixed, so every end's variance is a + b t
    D = np.diag(np.tile([0.02 ** 2, 0.05 ** 2], 4))
    J = end_jacobians(model, Q_BENT)
    a = np.einsum('sij,jk,sik->s', J, P0, J)
    b = np.einsum('sij,jk,sik->s', J, D, J)
    t_cross = float(np.min((bound ** 2 - a) / b))
    assert 0.01 < t_cross < 10.0
    before, after = f.predict(0.999 * t_cross), f.predict(1.001 * t_cross)
    assert before.valid and before.status == FilterStatus.OK
    assert not after.valid and after.status == FilterStatus.UNCERTAIN
    assert_allclose(f.predict(t_cross).section_position_std.max(), bound, rtol=1e-6)
    assert_allclose(after.section_position_std, np.sqrt(a + b * 1.001 * t_cross), rtol=1e-6)


def test_unseen_section_keeps_its_value_and_crosses_the_bound(model):
    # sections 1-3 measured exactly at 30 Hz, section 4 never: its joints keep their
    # value, their variance grows as P0 + D t, and the tip crosses the bound when
    # J4 P44(t) J4^T reaches bound^2 (the other sections' covariance is zero)
    bound = 0.004
    std = np.array([0.1, 0.3])
    f = StateFilter(model, process_std=std, max_position_std=bound)
    q_true = Q_BENT.copy()
    P0 = 1e-8 * np.eye(8)
    f.correct(0.0, fit(q_true, P0))
    J4 = end_jacobians(model, q_true)[3][:, 6:8]
    a = np.trace(J4 @ P0[6:8, 6:8] @ J4.T)
    t_cross = (bound ** 2 - a) / np.trace(J4 @ np.diag(std ** 2) @ J4.T)
    dt = 1.0 / 30.0
    k_cross = int(np.floor(t_cross / dt)) + 1         # first frame past the crossing
    assert 3 < k_cross < 300
    partial = [True, True, True, False]
    for k in range(1, k_cross + 1):
        result = f.correct(k * dt, fit(q_true, np.zeros((8, 8)), partial))
        assert result.status == CorrectionStatus.APPLIED
        assert result.measured_sections == (1, 2, 3)
        state = f.current()
        assert_allclose(state.q[6:8], q_true[6:8], rtol=0, atol=0)
        assert_allclose(state.covariance[6:8, 6:8], P0[6:8, 6:8] + np.diag(std ** 2) * k * dt,
                        rtol=1e-12)
        assert state.valid == (k < k_cross), k
    assert state.status == FilterStatus.UNCERTAIN
    assert state.section_position_std[3] > bound >= state.section_position_std[2]
    # a fit of every section brings the uncertainty down below the fit's and the bound
    R = 1e-7 * np.eye(8)
    P_predicted = state.covariance + np.diag(np.tile(std ** 2, 4)) * dt
    result = f.correct((k_cross + 1) * dt, fit(q_true, R))
    assert result.status == CorrectionStatus.APPLIED
    state = f.current()
    assert state.valid and state.status == FilterStatus.OK
    assert np.all(state.section_position_std < 0.2 * bound)
    assert np.linalg.eigvalsh(R - state.covariance).min() > -1e-18
    assert np.linalg.eigvalsh(P_predicted - state.covariance).min() > -1e-18


def test_correction_is_the_information_form_fusion(model):
    rng = np.random.default_rng(5)
    A = rng.normal(size=(8, 8)) * 1e-2
    B = rng.normal(size=(8, 8)) * 1e-2
    P0 = A @ A.T + 1e-5 * np.eye(8)
    R = B @ B.T + 1e-5 * np.eye(8)
    f = StateFilter(model, process_std=0.0, gate_probability=1 - 1e-12)
    f.correct(0.0, fit(Q_BENT, P0))
    z = Q_BENT + rng.normal(size=8) * 1e-2
    result = f.correct(0.5, fit(z, R))
    assert result.status == CorrectionStatus.APPLIED and result.dof == 8
    P_expected = np.linalg.inv(np.linalg.inv(P0) + np.linalg.inv(R))
    q_expected = P_expected @ (np.linalg.solve(P0, Q_BENT) + np.linalg.solve(R, z))
    state = f.current()
    assert_allclose(state.covariance, P_expected, rtol=1e-7, atol=1e-12)
    assert_allclose(state.q, q_expected, rtol=0, atol=1e-10)
    y = z - Q_BENT
    assert_allclose(result.mahalanobis2, y @ np.linalg.solve(P0 + R, y), rtol=1e-9)


def test_phi_innovation_is_wrapped(model):
    f = StateFilter(model, process_std=0.0)
    q = Q_BENT.copy()
    q[0] = np.pi - 0.01
    var = 1e-4
    f.correct(0.0, fit(q, var * np.eye(8)))
    z = q.copy()
    z[0] = -np.pi + 0.01                 # 0.02 rad beyond +pi, not 2 pi - 0.02 back
    result = f.correct(0.1, fit(z, 3 * var * np.eye(8)))
    assert result.status == CorrectionStatus.APPLIED
    assert_allclose(result.mahalanobis2, 0.02 ** 2 / (4 * var), rtol=1e-9)
    # gain 1/4: the estimate moves 0.005 rad towards +pi and stays in (-pi, pi]
    assert_allclose(f.current().q[0], np.pi - 0.005, atol=1e-12)
    assert_allclose(wrap_angle(np.array([np.pi, -np.pi, 3 * np.pi + 0.1, 0.2])),
                    [np.pi, np.pi, -np.pi + 0.1, 0.2], atol=1e-12)


def test_wild_outlier_is_gated_then_reinitialises(model):
    f = StateFilter(model, process_std=0.0, max_outliers=2)
    R = 1e-6 * np.eye(8)
    f.correct(0.0, fit(Q_BENT, R))
    before = f.current()
    wild = Q_BENT.copy()
    wild[3] += 0.5                       # 500 std away
    for k in range(1, 3):
        result = f.correct(0.1 * k, fit(wild, R))
        assert result.status == CorrectionStatus.OUTLIER
        assert result.mahalanobis2 > 1e4
        assert_allclose(f.current().q, before.q, atol=0)
        assert_allclose(f.current().covariance, before.covariance, atol=0)
    # a third one in a row: the robot is not where the filter believes; take the fit
    result = f.correct(0.3, fit(wild, R))
    assert result.status == CorrectionStatus.REINITIALISED
    assert_allclose(f.current().q, wild, atol=1e-12)
    # a consistent fit is applied, and resets the count
    assert f.correct(0.4, fit(wild, R)).status == CorrectionStatus.APPLIED
    assert f.correct(0.5, fit(Q_BENT, R)).status == CorrectionStatus.OUTLIER


def test_late_fit_is_applied_at_its_own_time(model):
    c = np.array([0.1, 0.2, -0.1, 0.3, 0.0, -0.2, 0.1, 0.05])
    R = 1e-5 * np.eye(8)
    z = Q_BENT + 0.001

    def start():
        f = StateFilter(model, process_std=(0.02, 0.05), command_timeout=1.0)
        f.correct(0.0, fit(Q_BENT, R))
        f.add_command(0.0, c)
        f.add_command(0.2, -c)
        return f

    late = start()
    late.predict(0.5)
    assert late.correct(0.3, fit(z, R)).status == CorrectionStatus.APPLIED
    assert late.time == 0.5
    in_order = start()
    in_order.predict(0.3)
    in_order.correct(0.3, fit(z, R))
    in_order.predict(0.5)
    assert_allclose(late.current().q, in_order.current().q, atol=1e-15)
    assert_allclose(late.current().covariance, in_order.current().covariance, atol=1e-18)
    # older than the last correction: refused, nothing changes
    before = late.current().q
    assert late.correct(0.2, fit(z, R)).status == CorrectionStatus.TOO_OLD
    assert_allclose(late.current().q, before, atol=0)
    with pytest.raises(ValueError):
        late.predict(0.1)


def test_initialisation_and_reset(model):
    f = StateFilter(model, max_position_std=0.005)
    state = f.predict(1.0)
    assert not state.valid and state.status == FilterStatus.UNINITIALISED and state.q is None
    none_valid = fit(Q_BENT, 1e-8 * np.eye(8), [False] * 4)
    assert f.correct(1.0, none_valid).status == CorrectionStatus.NOT_MEASURED
    no_cov = ShapeEstimate(Q_BENT, np.ones(4, bool), 0.1, Method.HOMOGRAPHY, EstimateStatus.OK)
    assert f.correct(1.0, no_cov).status == CorrectionStatus.NO_COVARIANCE
    assert not f.initialised
    # a partial fit initialises; the sections it does not see get the broad prior
    cov = np.full((8, 8), 0.0)
    cov[:4, :4] = 1e-8 * np.eye(4)
    cov[range(4, 8), range(4, 8)] = np.inf          # beyond the last observed section
    result = f.correct(1.0, fit(Q_BENT, cov, [True, True, False, False]))
    assert result.status == CorrectionStatus.INITIALISED
    state = f.current()
    prior = np.empty(4)
    prior[0::2] = np.pi ** 2
    prior[1::2] = model.kappa_limits[2:] ** 2
    assert_allclose(np.diag(state.covariance)[4:], prior)
    assert_allclose(state.q, Q_BENT)
    assert state.section_position_std[1] < 0.005 < state.section_position_std[2]
    assert state.status == FilterStatus.UNCERTAIN
    f.reset()
    assert not f.initialised and f.current().status == FilterStatus.UNINITIALISED


def test_tip_covariance_matches_monte_carlo(model):
    rng = np.random.default_rng(7)
    f = StateFilter(model, process_std=0.0)
    A = rng.normal(size=(8, 8)) * 2e-3
    P = A @ A.T
    f.correct(0.0, fit(Q_BENT, P))
    state = f.current()
    T0 = model.tip_frame(Q_BENT)
    assert_allclose(state.T_base_tip, T0, atol=1e-12)
    samples = rng.multivariate_normal(Q_BENT, P, size=20000)
    d = np.empty((samples.shape[0], 6))
    for i, q in enumerate(samples):
        T = model.tip_frame(q)
        d[i, :3] = T[:3, 3] - T0[:3, 3]
        # rotation about the base frame's fixed axes: R = exp([w]) R0
        d[i, 3:] = Rotation.from_matrix(T[:3, :3] @ T0[:3, :3].T).as_rotvec()
    mc = np.cov(d.T)
    scale = np.sqrt(np.outer(np.diag(mc), np.diag(mc)))
    assert_allclose(state.tip_covariance / scale, mc / scale, atol=0.05)
    assert_allclose(np.diag(state.tip_covariance), np.diag(mc), rtol=0.06)


def test_fits_of_the_real_estimator_are_fused():
    # the fit's own covariance, straight home included (phi poorly determined there)
    cfg = RobotConfig.from_yaml()
    model = cfg.model()
    est = ShapeEstimator(model, cfg.K, cfg.R0, cfg.x0, cfg.marker_size, cfg.marker_offset,
                         q_ref=cfg.q_ref)
    f = StateFilter(model, command_timeout=0.2)
    local = cfg.marker_corners_local()
    for k, q in enumerate([np.zeros(8), np.full(8, 0.05), np.full(8, 0.1)]):
        f.add_command(0.1 * k, np.full(8, 0.5))         # the motion to the next shape
        T = model.frames(q)
        corners = {}
        for s in range(1, model.n_sections + 1):
            m = (local @ T[s, :3, :3].T + T[s, :3, 3]) @ cfg.R0.T + cfg.x0
            p = m @ cfg.K.T
            corners[s] = p[:, :2] / p[:, 2:]
        r = est.estimate_full(corners)
        assert r.valid.all()
        result = f.correct(0.1 * k, r)
        assert result.status in (CorrectionStatus.INITIALISED, CorrectionStatus.APPLIED)
        state = f.current()
        assert state.valid
        assert_allclose(model.tip_frame(state.q)[:3, 3], T[-1, :3, 3], atol=1e-3)


def test_max_lag_bounds_the_history_without_changing_the_state(model):
    c = np.array([0.1, 0.2, -0.1, 0.3, 0.0, -0.2, 0.1, 0.05])
    states = []
    for max_lag in (0.5, 100.0):
        f = StateFilter(model, process_std=(0.02, 0.05), slip=0.1, max_lag=max_lag)
        f.correct(0.0, fit(Q_BENT, 1e-6 * np.eye(8)))
        for k in range(60):
            f.add_command(k / 30, c * (-1) ** k)
        states.append(f.predict(2.0))
        if max_lag == 0.5:
            # the anchor moved up to 1.5 s: the commands before it are dropped and a
            # fit older than that is refused
            assert len(f.commands) == 15 and f.commands[0][0] == pytest.approx(45 / 30)
            assert f.correct(1.4, fit(Q_BENT, 1e-6 * np.eye(8))).status == \
                CorrectionStatus.TOO_OLD
    assert_allclose(states[0].q, states[1].q, atol=1e-15)
    assert_allclose(states[0].covariance, states[1].covariance, rtol=1e-12)
