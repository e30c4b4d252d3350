"""ShapeEstimator (one camera, flags) on exact projected corners, Jacobians, occlusion."""

import numpy as np
from numpy.testing import assert_allclose
import pytest
from trunk_kinematics import one_camera_config_path, RobotConfig
from trunk_vision import (EstimateStatus, Method, plate_points_jacobian, points_jacobian,
                          ShapeEstimator)
from trunk_vision.reference import load_reference, save_reference


ONE_CAMERA = one_camera_config_path()


@pytest.fixture(scope='module')
def setup():
    cfg = RobotConfig.from_yaml(ONE_CAMERA)
    model = cfg.model()
    est = ShapeEstimator(model, cfg.K, cfg.R0, cfg.x0, cfg.marker_size, cfg.marker_offset,
                         q_ref=cfg.q_ref)
    return cfg, model, est


def _project(cfg, model, q):
    """Project the plate corners with a pinhole written here (not the estimator's)."""
    T = model.frames(q)
    out, facing = {}, {}
    local = cfg.marker_corners_local()
    for s in range(1, model.n_sections + 1):
        X = local @ T[s, :3, :3].T + T[s, :3, 3]
        m = X @ cfg.R0.T + cfg.x0
        p = m @ cfg.K.T
        out[s] = p[:, :2] / p[:, 2:]
        axis = cfg.R0 @ T[s, :3, 2]
        facing[s] = bool(axis @ m.mean(axis=0) < 0)
    return out, facing


def test_plate_jacobian_matches_finite_differences(setup):
    cfg, model, _ = setup
    rng = np.random.default_rng(0)
    local = cfg.marker_corners_local()
    for q in [model.sample_q(rng, 1.0), np.zeros(8), model.sample_q(rng, 1.0, 0.5)]:
        _, X, J = plate_points_jacobian(model, q, local)
        eps = 1e-6
        for j in range(8):
            dq = np.zeros(8)
            dq[j] = eps
            _, Xp, _ = plate_points_jacobian(model, q + dq, local)
            _, Xm, _ = plate_points_jacobian(model, q - dq, local)
            assert_allclose(J[..., j], (Xp - Xm) / (2 * eps), atol=1e-8)


def test_points_jacobian_matches_finite_differences(setup):
    _, model, _ = setup
    rng = np.random.default_rng(5)
    sections = np.array([1, 3, 4, 2, 4])
    local = rng.normal(0.0, 0.1, (5, 3))
    for q in [model.sample_q(rng, 1.0), np.zeros(8)]:
        _, X, J = points_jacobian(model, q, sections, local)
        for j in range(8):
            dq = np.zeros(8)
            dq[j] = 1e-6
            Xp = points_jacobian(model, q + dq, sections, local, False)[1]
            Xm = points_jacobian(model, q - dq, sections, local, False)[1]
            assert_allclose(J[..., j], (Xp - Xm) / 2e-6, atol=1e-8)


def test_residual_jacobian_matches_finite_differences(setup):
    cfg, model, est = setup
    rng = np.random.default_rng(1)
    q = model.sample_q(rng, 0.6)
    pack = est._pack({'camera': {1: np.zeros((4, 2)), 2: np.zeros((4, 2)),
                                 4: np.zeros((4, 2))}})
    r, Jr = est.residuals_jacobian(q, pack)
    eps = 1e-7
    for j in range(8):
        dq = np.zeros(8)
        dq[j] = eps
        rp, _ = est.residuals_jacobian(q + dq, pack, False)
        rm, _ = est.residuals_jacobian(q - dq, pack, False)
        assert_allclose(Jr[:, j], (rp - rm) / (2 * eps), atol=1e-4, rtol=1e-6)


@pytest.mark.parametrize('method', ['homography', 'refined'])
def test_exact_corners_recover_q(setup, method):
    cfg, model, est = setup
    rng = np.random.default_rng(2)
    checked = 0
    for _ in range(40):
        q = model.sample_q(rng, cfg.workspace_bend)
        corners, facing = _project(cfg, model, q)
        if not all(facing.values()):
            continue
        est.reset()
        r = est.estimate_full(corners, method=method)
        assert r.method == Method(method)
        assert r.status == EstimateStatus.OK and r.valid.all()
        assert_allclose(model.frames(r.q), model.frames(q), atol=1e-7)
        assert r.reprojection_rms < 1e-5
        checked += 1
    assert checked >= 25
    # the DESIGN.md call
    q_est, valid = est.estimate(corners)
    assert valid.all() and q_est.shape == (8,)


def test_hidden_middle_plate(setup):
    cfg, model, est = setup
    rng = np.random.default_rng(3)
    tested = 0
    for _ in range(30):
        q = model.sample_q(rng, cfg.workspace_bend)
        corners, facing = _project(cfg, model, q)
        if not all(facing.values()):
            continue
        del corners[2]
        est.reset()
        h = est.estimate_full(corners, method='homography')
        # the paper's path cannot give sections 2 and 3 without plate 2
        assert list(h.valid) == [True, False, False, True]
        est.reset()
        r = est.estimate_full(corners, method='refined')
        # sections 2 and 3 share plate 3's pose: valid when that fixes their shapes
        assert r.valid[0] and r.valid[3]
        for s in (1, 2):
            # valid implies a well-determined shape; near-ambiguous pairs are not valid
            assert not r.valid[s] or r.section_shape_std[s] <= est.max_chord_std
        assert r.end_valid[3] == r.valid.all()
        assert_allclose(model.frames(r.q)[-1], model.frames(q)[-1], atol=1e-6)
        tested += 1
    assert tested >= 15


def test_unobservable_sections_not_valid(setup):
    cfg, model, est = setup
    q = np.array([0.3, 1.0, -0.5, 1.5, 0.2, -1.0, 1.0, 0.5])
    corners, _ = _project(cfg, model, q)
    est.reset()
    r = est.estimate_full({1: corners[1], 2: corners[2]})
    assert list(r.valid) == [True, True, False, False]
    assert list(r.end_valid) == [True, True, False, False]
    assert r.status == EstimateStatus.PARTIAL
    assert np.all(np.isinf(r.section_position_std[2:]))
    r = est.estimate_full({})
    assert r.status == EstimateStatus.NO_PLATES and not r.valid.any()
    # bad shapes and non-finite corners are ignored, not trusted
    r = est.estimate_full({1: np.zeros((3, 2)), 9: corners[1], 2: np.full((4, 2), np.nan)})
    assert r.status == EstimateStatus.NO_PLATES


def test_noisy_corners_refined_beats_homography(setup):
    cfg, model, est = setup
    rng = np.random.default_rng(4)
    err_h, err_r = [], []
    while len(err_r) < 30:
        q = model.sample_q(rng, cfg.workspace_bend)
        corners, facing = _project(cfg, model, q)
        if not all(facing.values()):
            continue
        noisy = {s: c + rng.normal(0, 0.3, c.shape) for s, c in corners.items()}
        tip = model.frames(q)[-1, :3, 3]
        est.reset()
        err_h.append(np.linalg.norm(model.frames(
            est.estimate_full(noisy, method='homography').q)[-1, :3, 3] - tip))
        est.reset()
        err_r.append(np.linalg.norm(model.frames(
            est.estimate_full(noisy, method='refined').q)[-1, :3, 3] - tip))
    assert np.median(err_r) < 0.5 * np.median(err_h)
    assert np.median(err_r) < 0.0036 * model.total_length


def test_reference_yaml_round_trip(setup, tmp_path):
    cfg, model, est = setup
    path = str(tmp_path / 'ref.yaml')
    save_reference(path, est.reference_corners, cfg.q_ref, (256, 256))
    refs, q_ref = load_reference(path)
    corners = refs['camera']
    assert sorted(corners) == [1, 2, 3, 4]
    for s in corners:
        assert_allclose(corners[s], est.reference_corners[s], atol=1e-12)
    assert_allclose(q_ref, cfg.q_ref)
    bad = tmp_path / 'bad.yaml'
    bad.write_text('corners: {1: [[0, 0]]}\nq_ref: [0]\n')
    with pytest.raises(ValueError, match='marker 1 are not 4 finite'):
        load_reference(str(bad))
