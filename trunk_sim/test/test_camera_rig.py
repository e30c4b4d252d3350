"""The general form: every camera of the default set, the collar rig, hostile obstacles."""

import cv2
import numpy as np
from numpy.testing import assert_allclose, assert_array_equal
import pytest
from trunk_kinematics import one_camera_config_path, RobotConfig
from trunk_sim import CameraRig, PlateView, TrunkCamera

# Every seen marker at least this wide (px, its shortest side) is read. Below it, a
# few are not: of 978 seen collar markers of 60 random shapes (noise 1), cv2.aruco
# missed 6, all of them under 18 px and most under 16 (2026-12-18).
_LEGIBLE_PX = 18.0


@pytest.fixture(scope='module')
def cfg():
    return RobotConfig.from_yaml()


def _detect(markers, image):
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, markers.dictionary))
    corners, ids, _ = cv2.aruco.ArucoDetector(dictionary, params).detectMarkers(image)
    if ids is None:
        return {}
    return {int(i): c.reshape(4, 2).astype(float) for i, c in zip(ids.ravel(), corners)}


def test_every_seen_marker_of_every_camera_is_found(cfg):
    assert cfg.rig == 'collar' and len(cfg.cameras) == 4 and len(cfg.markers) == 16
    rig = CameraRig.from_config(cfg)
    model = cfg.model()
    rng = np.random.default_rng(6)
    errors = []
    seen = dict.fromkeys(rig.names, 0)
    away = hidden = missed = 0
    for _ in range(15):
        q = model.sample_q(rng, bend=cfg.workspace_bend)
        frames = model.frames(q)
        results = rig.render_all(q)
        assert list(results) == list(cfg.camera_names)
        for name, frame in results.items():
            cam = rig[name]
            assert frame.image.shape == (cam.height, cam.width)
            assert set(frame.view) == set(cfg.markers.ids)
            # true corners are the CameraModel's projection of the MarkerSet's corners
            truth = cam.camera.project(cfg.markers.corners_base(frames))
            for k, i in enumerate(cfg.markers.ids):
                assert_allclose(frame.corners[i], truth[k], atol=1e-9)
            found = _detect(cfg.markers, frame.image)
            assert set(found) <= set(cfg.markers.ids)          # no wrong ids
            for i, view in frame.view.items():
                if view is PlateView.SEEN:
                    seen[name] += 1
                    corners = frame.corners[i]
                    side = np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1).min()
                    if i not in found:
                        # near the size bound (min_marker_px, 14 px) a marker turned
                        # across the pixel grid can blur past reading, as in a camera
                        assert side < _LEGIBLE_PX, f'{name}: marker {i} seen but not found'
                        missed += 1
                        continue
                    errors.append(np.linalg.norm(found[i] - frame.corners[i], axis=1))
                elif view is PlateView.FACING_AWAY:
                    away += 1
                    assert i not in found, f'{name}: marker {i} faces away but was found'
                elif view is PlateView.HIDDEN:
                    hidden += 1
    errors = np.concatenate(errors)
    print(f'seen per camera {seen} ({missed} not found), {away} facing away, {hidden} hidden; '
          f'corner error '
          f'median {np.median(errors):.3f} px, max {errors.max():.3f} px')
    assert all(n >= 15 for n in seen.values())     # every camera sees markers
    assert missed <= 0.02 * sum(seen.values())
    assert away >= 100                             # a collar's back faces are not drawn
    assert np.median(errors) <= 0.5


def test_one_camera_form_is_the_first_design(cfg):
    one = RobotConfig.from_yaml(one_camera_config_path())
    model = one.model()
    legacy = TrunkCamera(model, one.K, one.image_width, one.image_height, one.R0, one.x0,
                         one.marker_size, one.marker_offset)
    general = TrunkCamera.from_config(one, body_radius=0.03)
    assert legacy.camera.name == 'camera' and legacy.markers.ids == (1, 2, 3, 4)
    q = model.sample_q(np.random.default_rng(1), bend=one.workspace_bend)
    a, b = legacy.render_frame(q), general.render_frame(q)
    assert_array_equal(a.image, b.image)
    assert a.view == b.view and set(a.corners) == {1, 2, 3, 4}
    frames = model.frames(q)
    for s in range(1, 5):
        flag = one.marker_corners_local() @ frames[s, :3, :3].T + frames[s, :3, 3]
        assert_allclose(a.corners[s], legacy.project(flag), atol=1e-12)
    with pytest.raises(TypeError):
        TrunkCamera(model, one.cameras[0])              # the general form needs markers


def test_a_sphere_hides_a_collar_marker(cfg):
    rig = CameraRig.from_config(cfg, camera_names=['cam0'])
    cam = rig['cam0']
    model = cfg.model()
    q = np.zeros(model.n_joints)
    clear = cam.render_frame(q)
    seen = [i for i, v in clear.view.items() if v is PlateView.SEEN]
    assert seen
    i = seen[-1]
    k = cfg.markers.index[i]
    centre = cfg.markers.corners_base(model.frames(q))[k].mean(axis=0)
    sphere = (centre + 0.3 * (cam.camera.position - centre), 0.04)
    blocked = cam.render_frame(q, [sphere])
    assert blocked.view[i] is PlateView.HIDDEN
    assert not blocked.unhidden[i] and blocked.visible[i]
    assert i not in _detect(cfg.markers, blocked.image)
    u, v = np.rint(cam.project(sphere[0][None])[0]).astype(int)
    assert blocked.image[v, u] != clear.image[v, u]


def test_a_non_finite_shape_renders_an_empty_frame_and_never_raises(cfg):
    # the renderer's compiled geometry takes whatever the scene holds: non-finite
    # joints put every point at NaN, which must draw nothing and see nothing, and a
    # huge curvature still gives a frame (the robot clips q before it gets here)
    rig = CameraRig.from_config(cfg, noise_sigma=0.0)
    n = cfg.model().n_joints
    background = {c.name: c.background for c in rig}
    for bad in (np.nan, np.inf, -np.inf):
        q = np.zeros(n)
        q[1] = q[2] = bad
        for labels in (False, True):
            for name, frame in rig.render_all(q, labels=labels).items():
                assert set(frame.view.values()) == {PlateView.BEHIND}, name
                assert not any(frame.visible.values())
                assert frame.image.min() == frame.image.max() == background[name], name
    q = np.zeros(n)
    q[1::2] = 1e300
    frames = rig.render_all(q)
    for c in rig:
        assert frames[c.name].image.shape == (c.height, c.width)
    assert all(v is not PlateView.SEEN or np.all(np.isfinite(f.corners[i]))
               for f in frames.values() for i, v in f.view.items())


def test_hostile_obstacles_are_skipped_and_never_raise(cfg):
    rig = CameraRig.from_config(cfg)
    q = np.zeros(cfg.model().n_joints)
    clean = rig.render_all(q)
    far = np.random.default_rng(0).uniform(-1e6, 1e6, (3000, 3))
    hostile = [(np.array([0.0, 1e6, 0.0]), 0.1), (np.array([1e300, 0.0, 1e300]), 1.0),
               (np.array([np.nan, 0.0, 0.0]), 0.1), (np.array([0.0, 0.0, np.inf]), 0.1),
               (np.array([0.0, 0.0, 0.5]), 1e300), (np.array([0.0, 0.0, 0.5]), -1.0),
               (np.array([0.0, 0.0, 0.5]), np.nan), (np.array([0.0, 0.0, 0.5]), 0.0)]
    hostile += [(c, 0.1) for c in far]
    # and each camera's own position: a sphere around the camera cannot be drawn
    hostile += [(c.camera.position, 0.05) for c in rig]
    results = rig.render_all(q, hostile)
    for name, frame in results.items():
        assert_array_equal(frame.image, clean[name].image)
        assert frame.view == clean[name].view
    # a sane sphere among them is still drawn
    results = rig.render_all(q, hostile + [(np.array([0.3, 0.0, 0.5]), 0.05)])
    assert not np.array_equal(results['cam0'].image, clean['cam0'].image)
