"""TrunkCamera.project() against cv2.projectPoints; the renderer's determinism."""

import cv2
import numpy as np
from numpy.testing import assert_allclose, assert_array_equal
import pytest
from trunk_kinematics import look_at, one_camera_config_path, RobotConfig
from trunk_sim import PlateView, TrunkCamera


@pytest.fixture(scope='module')
def cfg():
    # the first design: one camera named 'camera' and a flag per section, id s
    return RobotConfig.from_yaml(one_camera_config_path())


def _random_camera(cfg, rng, skew, distortion):
    eye = rng.uniform([-0.8, -0.8, 1.2], [0.8, 0.8, 2.0])
    target = rng.uniform([-0.1, -0.1, 0.2], [0.1, 0.1, 0.6])
    R0, x0 = look_at(eye, target, up=(1.0, 0.0, 0.0))
    f = rng.uniform(200.0, 400.0)
    K = np.array([[f, skew, rng.uniform(100, 150)],
                  [0.0, f * rng.uniform(0.9, 1.1), rng.uniform(100, 150)],
                  [0.0, 0.0, 1.0]])
    return TrunkCamera(cfg.model(), K, 256, 256, R0, x0, cfg.marker_size,
                       cfg.marker_offset, distortion=distortion)


def _cv2_pixels(cam, points):
    """cv2.projectPoints with K = I (distortion only), then the full K, skew included."""
    rvec, _ = cv2.Rodrigues(cam.R0)
    xn, _ = cv2.projectPoints(points.reshape(-1, 1, 3), rvec, cam.x0, np.eye(3),
                              cam.distortion)
    xn = xn.reshape(-1, 2)
    return (cam.K @ np.vstack([xn.T, np.ones(len(xn))]))[:2].T


@pytest.mark.parametrize('skew', [0.0, 3.7])
@pytest.mark.parametrize('distorted', [False, True])
def test_project_matches_cv2_project_points(cfg, skew, distorted):
    rng = np.random.default_rng(11)
    worst = 0.0
    for _ in range(20):
        d = rng.uniform(-0.05, 0.05, 5) * [4, 1, 0.1, 0.1, 1] if distorted else None
        cam = _random_camera(cfg, rng, skew, d)
        points = rng.uniform([-0.4, -0.4, 0.0], [0.4, 0.4, 0.9], (200, 3))
        ours = cam.project(points)
        theirs = _cv2_pixels(cam, points)
        worst = max(worst, float(np.abs(ours - theirs).max()))
        if skew == 0.0:  # with no skew cv2 takes the full K directly
            rvec, _ = cv2.Rodrigues(cam.R0)
            direct, _ = cv2.projectPoints(points.reshape(-1, 1, 3), rvec, cam.x0, cam.K,
                                          cam.distortion)
            assert_allclose(ours, direct.reshape(-1, 2), atol=1e-9, rtol=0)
    assert worst < 1e-9


def test_corners_are_projected_marker_corners(cfg):
    cam = TrunkCamera.from_config(cfg)
    model = cfg.model()
    q = model.sample_q(np.random.default_rng(5), bend=cfg.workspace_bend)
    frames = model.frames(q)
    result = cam.render_frame(q)
    for s in range(1, model.n_sections + 1):
        local = cfg.marker_corners_local()
        base = (frames[s, :3, :3] @ local.T).T + frames[s, :3, 3]
        assert_allclose(result.corners[s], cam.project(base), atol=1e-12)
    assert_allclose(np.stack(list(cam.plate_corners(q).values())),
                    np.stack(list(result.corners.values())), atol=1e-12)


def test_same_seed_same_images_bit_for_bit(cfg):
    model = cfg.model()
    rng = np.random.default_rng(2)
    qs = [model.sample_q(rng, bend=cfg.workspace_bend) for _ in range(5)]
    options = {'noise_sigma': 4.0, 'blur': 0.8, 'brightness': 1.1, 'seed': 1234}
    a = TrunkCamera.from_config(cfg, **options)
    b = TrunkCamera.from_config(cfg, **options)
    c = TrunkCamera.from_config(cfg, **{**options, 'seed': 1235})
    imgs_a = [a.render(q) for q in qs]
    imgs_b = [b.render(q) for q in qs]
    imgs_c = [c.render(q) for q in qs]
    for x, y, w in zip(imgs_a, imgs_b, imgs_c):
        assert x.dtype == np.uint8 and x.shape == (cfg.image_height, cfg.image_width)
        assert_array_equal(x, y)
        assert np.count_nonzero(x != w) > 0.3 * x.size  # another seed: other noise
    # successive frames of one camera get fresh noise
    assert np.count_nonzero(imgs_a[0] != a.render(qs[0])) > 0.3 * imgs_a[0].size
    # noise has the asked-for spread where the scene is flat (the background)
    quiet = TrunkCamera.from_config(cfg)
    noisy = TrunkCamera.from_config(cfg, noise_sigma=4.0, seed=9)
    diff = noisy.render(qs[0]).astype(float) - quiet.render(qs[0]).astype(float)
    flat = quiet.render(qs[0]) == quiet.background
    assert abs(diff[flat].std() - 4.0) < 0.1 and abs(diff[flat].mean()) < 0.1


def test_plates_facing_away_are_not_drawn(cfg):
    cam = TrunkCamera.from_config(cfg)
    model = cfg.model()
    # bend the last section away from the camera until its plate turns its back
    q = np.zeros(model.n_joints)
    q[-1] = -model.kappa_limits[-1]
    q[-2] = 0.0
    away = cam.render_frame(q)
    q2 = q.copy()
    q2[-1] = 0.0
    straight = cam.render_frame(q2)
    facing = {s: r.view[s] for r in (away,) for s in r.view}
    if facing[model.n_sections] is not PlateView.FACING_AWAY:
        q[-1] = model.kappa_limits[-1]
        away = cam.render_frame(q)
    assert away.view[model.n_sections] is PlateView.FACING_AWAY
    assert not away.visible[model.n_sections] and not away.unhidden[model.n_sections]
    assert straight.visible[model.n_sections]
