"""CameraModel: projection against OpenCV, exact undistortion, validation; marker rigs."""

import cv2
import numpy as np
from numpy.testing import assert_allclose
import pytest
from trunk_kinematics import CameraModel, collar_rig, flag_rig, Marker, MarkerSet

K = np.array([[300.0, 0.0, 131.0], [0.0, 310.0, 120.0], [0.0, 0.0, 1.0]])
D = np.array([0.12, -0.05, 0.001, -0.002, 0.01])


def _camera(K=K, d=D, name='cam0'):
    R = cv2.Rodrigues(np.array([0.1, -0.2, 0.05]))[0]
    return CameraModel(name, K, d, 256, 240, R, [0.02, -0.01, 1.0])


def _points(n=200, seed=0):
    return np.random.default_rng(seed).uniform([-0.4, -0.4, -0.2], [0.4, 0.4, 0.2], (n, 3))


def test_project_matches_opencv():
    cam = _camera()
    X = _points()
    ref, _ = cv2.projectPoints(X, cv2.Rodrigues(cam.R0)[0], cam.x0, cam.K, cam.distortion)
    assert_allclose(cam.project(X), ref.reshape(-1, 2), atol=1e-9)
    ideal, _ = cv2.projectPoints(X, cv2.Rodrigues(cam.R0)[0], cam.x0, cam.K, None)
    assert_allclose(cam.project(X, distort=False), ideal.reshape(-1, 2), atol=1e-9)


def test_skew_enters_u_only():
    Ks = K.copy()
    Ks[0, 1] = 4.0
    cam = _camera(Ks, np.zeros(5))
    m = cam.to_camera(_points())
    xn = m[:, :2] / m[:, 2:]
    assert_allclose(cam.project(_points()), np.column_stack([
        Ks[0, 0] * xn[:, 0] + 4.0 * xn[:, 1] + Ks[0, 2], Ks[1, 1] * xn[:, 1] + Ks[1, 2]]))


@pytest.mark.parametrize('skew', [0.0, 3.0])
def test_undistort_inverts_the_lens(skew):
    Ks = K.copy()
    Ks[0, 1] = skew
    cam = _camera(Ks)
    X = _points(500, 1)
    raw = cam.project(X)
    assert_allclose(cam.undistort_pixels(raw), cam.project(X, distort=False), atol=1e-9)
    bad = cam.undistort_pixels(np.array([[np.nan, 1.0], [1e9, 1e9], [100.0, 100.0]]))
    assert np.isnan(bad[:2]).all() and np.isfinite(bad[2]).all()


def test_undistort_gives_nan_beyond_the_fold_of_the_lens():
    # strong barrel, r_d = r (1 - 0.5 r^2): r_d rises to 0.544 at r = 0.816 and then
    # falls, so a raw point beyond 0.544 has no inverse, and one inside has two (the
    # one below the fold is the lens' own)
    cam = _camera(d=np.array([-0.5, 0.0, 0.0, 0.0, 0.0]))
    r = np.linspace(0.02, 0.8, 40)
    ang = np.linspace(0.0, 6.0, 40)
    xn = np.column_stack([r * np.cos(ang), r * np.sin(ang)])
    raw = cam.pixels_of_normalised(cam.distort_normalised(xn))
    assert_allclose(cam.undistort_pixels(raw), cam.pixels_of_normalised(xn), rtol=0,
                    atol=1e-9)
    r_d = np.array([0.56, 0.7, 1.5])
    beyond = cam.pixels_of_normalised(np.column_stack([r_d * 0.6, r_d * 0.8]))
    assert np.isnan(cam.undistort_pixels(beyond)).all()


@pytest.mark.parametrize('kwargs, words', [
    ({'name': 'cam-0'}, 'camera name'),
    ({'name': 'a__b'}, 'camera name'),
    ({'R0': np.diag([1.0, 1.0, -1.0])}, 'rotation'),
    ({'K': np.array([[300, 0, 128], [0, 300, 128], [0, 0, 2.0]])}, 'upper triangular'),
    ({'K': np.array([[np.inf, 0, 128], [0, 300, 128], [0, 0, 1.0]])}, 'finite'),
    ({'distortion': [0.1, 0.0, 0.0]}, '5 coefficients'),
    ({'width': 0}, 'image size'),
])
def test_bad_camera_is_refused(kwargs, words):
    values = {'name': 'cam0', 'K': K, 'distortion': D, 'width': 256, 'height': 240,
              'R0': np.eye(3), 'x0': [0, 0, 1]}
    values.update(kwargs)
    with pytest.raises(ValueError, match=words):
        CameraModel(**values)


def test_flag_rig_is_the_first_design():
    rig = flag_rig(4, 0.1, (0.0, 0.14))
    assert [m.id for m in rig] == [1, 2, 3, 4] and [m.section for m in rig] == [1, 2, 3, 4]
    assert_allclose(rig[0].corners_local(), [[-0.05, 0.19, 0], [0.05, 0.19, 0],
                                             [0.05, 0.09, 0], [-0.05, 0.09, 0]])


def test_collar_faces_look_out_with_their_tops_towards_the_tip():
    rig = collar_rig(2, 0.1, 0.07, faces=4, twist=np.pi / 4)
    assert [m.id for m in rig] == list(range(1, 9))
    for m in rig:
        c = m.corners_local()
        radial = m.centre[:2] / np.linalg.norm(m.centre[:2])
        assert_allclose(np.linalg.norm(m.centre[:2]), 0.07)
        assert_allclose(m.normal[:2], radial, atol=1e-12)
        assert c[0, 2] > c[3, 2] and c[1, 2] > c[2, 2]       # top edge nearer the tip
        # seen from outside, the corners run clockwise (OpenCV's order in an image)
        e1, e2 = c[1] - c[0], c[2] - c[1]
        assert np.cross(e1, e2) @ m.normal < 0
    a = [np.arctan2(m.centre[1], m.centre[0]) for m in rig]
    assert_allclose(np.mod(a[4] - a[0], 2 * np.pi), np.pi / 4)


def test_marker_set_checks_ids():
    with pytest.raises(ValueError, match='twice'):
        MarkerSet(flag_rig(2, 0.1) + [Marker(1, 2, 0.1, np.eye(4))], 2)
    with pytest.raises(ValueError, match='larger dictionary'):
        MarkerSet(collar_rig(4, 0.1, 0.3, faces=13), 4)
    ms = MarkerSet(collar_rig(4, 0.1, 0.3, faces=13), 4, 'DICT_4X4_100')
    assert len(ms) == 52 and ms.section_of(52) == 4
    frames = np.tile(np.eye(4), (5, 1, 1))
    frames[:, 2, 3] = np.arange(5) * 0.2
    assert_allclose(ms.corners_base(frames)[0], ms.corners_local[0] + [0, 0, 0.2])
