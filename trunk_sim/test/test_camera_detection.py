"""Rendered plates are where the geometry says: cv2.aruco finds them at the true corners."""

import cv2
import numpy as np
import pytest
from trunk_kinematics import one_camera_config_path, RobotConfig
from trunk_sim import PlateView, TrunkCamera


@pytest.fixture(scope='module')
def cfg():
    # the first design: one camera named 'camera' and a flag per section, id s
    return RobotConfig.from_yaml(one_camera_config_path())


def _detector():
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    return cv2.aruco.ArucoDetector(dictionary, params)


def _detect(detector, image):
    corners, ids, _ = detector.detectMarkers(image)
    if ids is None:
        return {}
    return {int(i): c.reshape(4, 2).astype(float) for i, c in zip(ids.ravel(), corners)}


def test_corners_land_within_a_fraction_of_a_pixel_at_2048(cfg):
    scale = 8
    cam = TrunkCamera.from_config(cfg, scale=scale)
    assert (cam.width, cam.height) == (8 * cfg.image_width, 8 * cfg.image_height)
    model = cfg.model()
    rng = np.random.default_rng(3)
    detector = _detector()
    errors = []
    qs = [np.zeros(model.n_joints)] + [model.sample_q(rng, bend=cfg.workspace_bend)
                                       for _ in range(19)]
    for q in qs:
        frame = cam.render_frame(q)
        found = _detect(detector, frame.image)
        for s, seen in frame.seen().items():
            if seen:
                assert s in found, f'plate {s} seen but not found'
                errors.append(np.linalg.norm(found[s] - frame.corners[s], axis=1) / scale)
    errors = np.concatenate(errors)
    assert errors.size >= 40
    print(f'2048 px: {errors.size} corners, median {np.median(errors):.4f}, '
          f'max {errors.max():.4f} (256-px units)')
    assert errors.max() <= 0.15
    assert np.median(errors) <= 0.05


def test_every_seen_plate_is_found_at_256(cfg):
    cam = TrunkCamera.from_config(cfg)
    model = cfg.model()
    rng = np.random.default_rng(4)
    detector = _detector()
    errors = []
    seen_count = away_count = 0
    for _ in range(60):
        q = model.sample_q(rng, bend=cfg.workspace_bend)
        frame = cam.render_frame(q)
        found = _detect(detector, frame.image)
        assert set(found) <= set(range(1, model.n_sections + 1))  # no wrong ids
        for s in range(1, model.n_sections + 1):
            if frame.visible[s] and frame.unhidden[s]:
                seen_count += 1
                assert s in found, f'plate {s} seen but not found'
                errors.append(np.linalg.norm(found[s] - frame.corners[s], axis=1))
            if frame.view[s] is PlateView.FACING_AWAY:
                away_count += 1
                assert s not in found, f'plate {s} faces away but was found'
    errors = np.concatenate(errors)
    print(f'256 px: {seen_count} plates seen, {away_count} facing away, corner error '
          f'median {np.median(errors):.3f} px, max {errors.max():.3f} px')
    assert seen_count >= 40 and away_count >= 5
    assert np.median(errors) <= 0.5


def test_obstacles_hide_what_is_behind_them(cfg):
    cam = TrunkCamera.from_config(cfg)
    model = cfg.model()
    q = np.zeros(model.n_joints)
    clear = cam.render_frame(q)
    s = model.n_sections
    assert clear.seen()[s]
    # a sphere between the camera and the tip plate's centre
    frames = model.frames(q)
    centre = frames[s, :3, :3] @ np.array([*cfg.marker_offset, 0.0]) + frames[s, :3, 3]
    eye = -cfg.R0.T @ cfg.x0
    sphere = (centre + 0.3 * (eye - centre), 0.05)
    blocked = cam.render_frame(q, obstacles=[sphere])
    assert blocked.visible[s] and not blocked.unhidden[s]
    assert blocked.view[s] is PlateView.HIDDEN
    assert not _detect(_detector(), blocked.image).get(s) is not None
    # the sphere is drawn where it projects
    u, v = np.rint(cam.project(sphere[0][None])[0]).astype(int)
    assert blocked.image[v, u] != clear.image[v, u]


def test_distorted_image_agrees_with_project(cfg):
    distortion = np.array([-1.0, 0.5, 0.004, -0.006, 0.0])
    scale = 4  # finer than 256 px, so that the detector's own error is small
    cam = TrunkCamera.from_config(cfg, distortion=distortion, scale=scale)
    ideal = TrunkCamera.from_config(cfg, distortion=np.zeros(5), scale=scale)
    model = cfg.model()
    rng = np.random.default_rng(8)
    detector = _detector()
    errors, shifts = [], []
    for _ in range(25):
        q = model.sample_q(rng, bend=cfg.workspace_bend)
        frame = cam.render_frame(q)
        plain = ideal.render_frame(q)
        found = _detect(detector, frame.image)
        for s, seen in frame.seen().items():
            if seen and s in found:
                errors.append(np.linalg.norm(found[s] - frame.corners[s], axis=1) / scale)
                shifts.append(np.linalg.norm(plain.corners[s] - frame.corners[s], axis=1)
                              / scale)
    errors, shifts = np.concatenate(errors), np.concatenate(shifts)
    print(f'distorted, 1024 px: {errors.size} corners, median error {np.median(errors):.3f} '
          f'px, max {errors.max():.3f}; distortion moves them by {np.median(shifts):.2f} px '
          '(median; 256-px units)')
    assert errors.size >= 60
    assert np.median(shifts) > 1.0           # the distortion matters ...
    assert np.median(errors) <= 0.1          # ... and the image follows project()
