"""
Marker detection and refinement on real photographs, and tracking on rendered sequences.

The photographs (test/data/real_photos, see its README) are a ChArUco board and a sheet
of single markers, DICT_6X6_250, 640 x 480, with the camera's calibration.
"""

import os

import cv2
import numpy as np
import pytest
from trunk_kinematics import one_camera_config_path, RobotConfig
from trunk_sim.camera import TrunkCamera
from trunk_vision.detection import (DetectionStatus, DICTIONARY_NAMES, MarkerDetector,
                                    refine_corners)

ONE_CAMERA = one_camera_config_path()

DATA = os.path.join(os.path.dirname(__file__), 'data', 'real_photos')
BOARD_PHOTOS = ('choriginal.jpg', 'img_00.jpg', 'img_02.jpg', 'img_03.jpg',
                'chocclusion_original.jpg')
PHOTOS = BOARD_PHOTOS + ('singlemarkersoriginal.jpg',)


def _photo(name: str) -> np.ndarray:
    img = cv2.imread(os.path.join(DATA, name), cv2.IMREAD_GRAYSCALE)
    assert img is not None and img.shape == (480, 640)
    return img


def _resized(img: np.ndarray, width: int) -> np.ndarray:
    if width == img.shape[1]:
        return img
    return cv2.resize(img, (width, width * img.shape[0] // img.shape[1]),
                      interpolation=cv2.INTER_AREA)


def _noisy(img: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    if sigma == 0:
        return img
    noise = np.random.default_rng(seed).normal(0.0, sigma, img.shape)
    return np.clip(img + noise, 0, 255).astype(np.uint8)


def _opencv_default_ids(img: np.ndarray) -> set:
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
    detector = cv2.aruco.ArucoDetector(dictionary, cv2.aruco.DetectorParameters())
    _, ids, _ = detector.detectMarkers(img)
    return set() if ids is None else set(ids.ravel().tolist())


@pytest.mark.parametrize('name', PHOTOS)
def test_detection_rate_at_least_opencv_default(name):
    detector = MarkerDetector('DICT_6X6_250')
    img0 = _photo(name)
    found_total, default_total = 0, 0
    for width in (640, 320, 256):
        for k, sigma in enumerate((0.0, 10.0, 25.0)):
            img = _noisy(_resized(img0, width), sigma, seed=100 * width + k)
            ours = set(detector.detect(img).corners)
            default = _opencv_default_ids(img)
            assert len(ours) >= len(default), (width, sigma, sorted(default - ours))
            found_total += len(ours)
            default_total += len(default)
            if width == 640 and sigma == 0:
                expected = 6 if name.startswith('single') else \
                    13 if 'occlusion' in name else 17
                assert len(ours) == expected
    # the second pass finds markers on top of the default's on some photos
    assert found_total >= default_total


def test_second_pass_finds_more_than_the_default_overall():
    detector = MarkerDetector('DICT_6X6_250')
    ours, default = 0, 0
    for name in PHOTOS:
        for width in (320, 256):
            img = _noisy(_resized(_photo(name), width), 10.0, seed=width)
            ours += len(detector.detect(img).corners)
            default += len(_opencv_default_ids(img))
    assert ours > default


@pytest.fixture(scope='module')
def calibration():
    fs = cv2.FileStorage(os.path.join(DATA, 'tutorial_camera_charuco.yml'),
                         cv2.FILE_STORAGE_READ)
    K = fs.getNode('camera_matrix').mat()
    dist = fs.getNode('distortion_coefficients').mat()
    fs.release()
    assert K.shape == (3, 3)
    return K, dist


def _board_residuals(img, K, dist, detected, raw_for_pose):
    """
    Residuals of marker corners against the board homography from the saddle points.

    The chessboard's saddle points are predicted from a pose of the raw marker corners,
    then found by cornerSubPix on the saddles themselves; their homography (undistorted
    pixels) does not depend on any marker corner's accuracy.
    """
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
    board = cv2.aruco.CharucoBoard((5, 7), 0.04, 0.02, dictionary)
    model = dict(zip(board.getIds().ravel().tolist(), board.getObjPoints()))
    chess = board.getChessboardCorners()

    def undistort(px):
        px = np.asarray(px, np.float64).reshape(-1, 1, 2)
        return cv2.undistortPoints(px, K, dist, P=K).reshape(-1, 2)

    ids = sorted(raw_for_pose)
    ok, rvec, tvec = cv2.solvePnP(np.concatenate([model[i] for i in ids]),
                                  np.concatenate([raw_for_pose[i] for i in ids]), K, dist)
    assert ok
    predicted, _ = cv2.projectPoints(chess, rvec, tvec, K, dist)
    predicted = predicted.reshape(-1, 2).astype(np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    saddles = cv2.cornerSubPix(img, predicted.reshape(-1, 1, 2).copy(), (5, 5), (-1, -1),
                               criteria).reshape(-1, 2)
    keep = np.linalg.norm(saddles - predicted, axis=1) < 3.0
    assert keep.sum() >= 20
    H, _ = cv2.findHomography(chess[keep, :2], undistort(saddles[keep]), 0)
    out = {}
    for i, c in detected.items():
        board_px = cv2.perspectiveTransform(model[i][:, None, :2].astype(np.float64), H)
        out[i] = np.linalg.norm(undistort(c) - board_px.reshape(-1, 2), axis=1)
    return out


def test_corner_accuracy_against_board_homography(calibration):
    K, dist = calibration
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    subpix = cv2.aruco.ArucoDetector(dictionary, params)
    detector = MarkerDetector('DICT_6X6_250')
    ours_all, subpix_all = [], []
    for name in BOARD_PHOTOS:
        img = _photo(name)
        det = detector.detect(img)
        corners, ids, _ = subpix.detectMarkers(img)
        sp = {int(i): c.reshape(4, 2) for c, i in zip(corners, ids.ravel())}
        common = sorted(set(sp) & {i for i, r in det.refined.items() if r})
        assert len(common) >= 12
        ours = _board_residuals(img, K, dist, {i: det.corners[i] for i in common},
                                det.raw_corners)
        theirs = _board_residuals(img, K, dist, {i: sp[i] for i in common},
                                  det.raw_corners)
        ours = np.concatenate([ours[i] for i in common])
        theirs = np.concatenate([theirs[i] for i in common])
        # per photo, the refined corners are no worse than SUBPIX's (RMS, px)
        assert np.sqrt(np.mean(ours ** 2)) <= np.sqrt(np.mean(theirs ** 2)), name
        ours_all.append(ours)
        subpix_all.append(theirs)
    ours_rms = np.sqrt(np.mean(np.concatenate(ours_all) ** 2))
    subpix_rms = np.sqrt(np.mean(np.concatenate(subpix_all) ** 2))
    assert ours_rms < 0.6
    assert ours_rms < 0.75 * subpix_rms


def test_refine_corners_reports_failure_on_pure_noise():
    quad = np.array([[20.0, 20.0], [40.0, 20.0], [40.0, 40.0], [20.0, 40.0]])
    for seed in range(20):
        rng = np.random.default_rng(seed)
        noise = rng.normal(128.0, 40.0, (64, 64)).clip(0, 255).astype(np.uint8)
        out, ok = refine_corners(noise, quad + rng.uniform(-0.5, 0.5, (4, 2)))
        assert not ok
    out, ok = refine_corners(noise, quad)
    assert not ok and np.array_equal(out, quad)
    # several quads at once: each keeps its input
    quads = np.stack([quad, quad + 3.0])
    out, ok = refine_corners(noise, quads)
    assert out.shape == (2, 4, 2) and not ok.any() and np.array_equal(out, quads)


def _motion_kernel(length: int, angle_deg: float) -> np.ndarray:
    k = np.zeros((length, length), np.float32)
    k[length // 2, :] = 1.0
    rot = cv2.getRotationMatrix2D(((length - 1) / 2.0, (length - 1) / 2.0), angle_deg, 1.0)
    k = cv2.warpAffine(k, rot, (length, length))
    return k / k.sum()


def test_motion_blur_falls_back_to_raw_corners():
    cfg = RobotConfig.from_yaml(ONE_CAMERA)
    model = cfg.model()
    cam = TrunkCamera.from_config(cfg, noise_sigma=1.0, seed=3)
    detector = MarkerDetector(ids=range(1, model.n_sections + 1))
    best, raw, fallbacks = [], [], 0
    for length in (7, 9):
        for angle in (0.0, 30.0, 90.0):
            kernel = _motion_kernel(length, angle)
            rng = np.random.default_rng(length)
            for _ in range(12):
                frame = cam.render_frame(model.sample_q(rng, 0.25))
                det = detector.detect(cv2.filter2D(frame.image, -1, kernel))
                for i, c in det.corners.items():
                    if not frame.seen()[i]:
                        continue
                    best.append(np.linalg.norm(c - frame.corners[i], axis=1).mean())
                    raw.append(np.linalg.norm(det.raw_corners[i] - frame.corners[i],
                                              axis=1).mean())
                    if not det.refined[i]:
                        # a refused refinement leaves ArUco's corners as they were
                        assert np.array_equal(c, det.raw_corners[i])
                        fallbacks += 1
    assert len(best) >= 20
    assert fallbacks >= len(best) // 2                  # blurred edges are refused
    assert np.mean(best) <= np.mean(raw)


def test_motion_blur_on_photos_refined_not_worse(calibration):
    K, dist = calibration
    detector = MarkerDetector('DICT_6X6_250')
    for length, min_markers in ((5, 100), (7, 10)):
        best, raw = [], []
        for name in BOARD_PHOTOS:
            sharp = _photo(name)
            pose = detector.detect(sharp).raw_corners
            for angle in (0.0, 45.0, 90.0):
                det = detector.detect(cv2.filter2D(sharp, -1, _motion_kernel(length, angle)))
                if not det.corners:
                    continue
                b = _board_residuals(sharp, K, dist, det.corners, pose)
                r = _board_residuals(sharp, K, dist, det.raw_corners, pose)
                best += [b[i].mean() for i in b]
                raw += [r[i].mean() for i in r]
        assert len(best) >= min_markers
        assert np.mean(best) <= np.mean(raw), length


def test_dictionary_and_ids_are_checked():
    with pytest.raises(ValueError, match='DICT_4X4_50'):
        MarkerDetector('DICT_4X4_51')
    with pytest.raises(ValueError, match='not in DICT_4X4_50'):
        MarkerDetector(ids=[1, 50])
    assert 'DICT_6X6_250' in DICTIONARY_NAMES
    bad = MarkerDetector().detect(np.zeros((0, 0), np.uint8))
    assert bad.status is DetectionStatus.BAD_IMAGE


@pytest.fixture(scope='module')
def sequence():
    """Render a smooth motion of the trunk whose four plates are all seen, with noise."""
    cfg = RobotConfig.from_yaml(ONE_CAMERA)
    model = cfg.model()
    cam = TrunkCamera.from_config(cfg, noise_sigma=1.0, seed=4)
    detector = MarkerDetector(ids=range(1, model.n_sections + 1))
    rng = np.random.default_rng(21)
    for _ in range(400):
        q_c = model.sample_q(rng, 0.25)
        if len(detector.detect(cam.render(q_c)).corners) == model.n_sections:
            break
    d_a = np.array([0.05, 0.2, -0.05, 0.2, 0.05, -0.2, 0.05, 0.3])
    frames = [cam.render_frame(q_c + np.sin(t) * d_a) for t in np.linspace(0.0, 1.0, 30)]
    return cam, detector, frames


def test_track_matches_full_frame_detection(sequence):
    _, detector, frames = sequence
    rng = np.random.default_rng(9)
    compared, previous = 0, None
    for frame in frames:
        full = detector.detect(frame.image)
        # predictions: the true corners perturbed by up to 2 px, and the previous frame's
        for predicted in ({i: c + rng.uniform(-2.0, 2.0, (4, 2))
                           for i, c in frame.corners.items() if i in full.corners},
                          previous):
            if predicted is None:
                continue
            tracked = detector.track(frame.image, predicted)
            assert not tracked.full_frame and tracked.status is DetectionStatus.OK
            assert sorted(tracked.corners) == sorted(predicted) and not tracked.lost
            for i, c in tracked.corners.items():
                assert full.refined[i] and tracked.refined[i]
                np.testing.assert_allclose(c, full.corners[i], atol=0.05)
                compared += 1
        previous = dict(full.corners)
    assert compared >= 200


def test_track_reports_lost_markers_and_detect_finds_them_again(sequence):
    cam, detector, frames = sequence
    frame = frames[0]
    img = frame.image
    predicted = {i: frame.corners[i] for i in (1, 2, 3, 4)}
    assert sorted(detector.track(img, predicted).corners) == [1, 2, 3, 4]
    # plate 2 hidden (with most of its quiet border, not its neighbours'): lost, not
    # guessed
    c2 = frame.corners[2]
    centre = c2.mean(axis=0)
    hidden = img.copy()
    cv2.fillConvexPoly(hidden, np.rint(centre + 1.3 * (c2 - centre)).astype(np.int32),
                       int(cam.background))
    t = detector.track(hidden, predicted)
    assert t.lost == (2,) and sorted(t.corners) == [1, 3, 4]
    assert t.status is DetectionStatus.SOME_LOST
    assert sum(n for why, n in t.rejected.items() if why.startswith('lost')) == 1
    # a prediction far from its marker (the marker moved away): lost
    moved = dict(predicted)
    moved[3] = predicted[3] + np.array([15.0, -12.0])
    t = detector.track(img, moved)
    assert 3 in t.lost and 3 not in t.corners
    # the corners of another marker, predicted as marker 4: its cells read another id
    swapped = {4: predicted[1]}
    t = detector.track(img, swapped)
    assert t.lost == (4,) and t.status is DetectionStatus.NO_MARKERS
    assert t.rejected == {'lost: cells do not read as the id': 1}
    # the full-frame search finds the lost marker again
    back = detector.detect(img)
    assert sorted(back.corners) == [1, 2, 3, 4] and back.full_frame
    np.testing.assert_allclose(back.corners[2], frame.corners[2], atol=0.5)


def test_detect_rejects_ids_not_of_the_robot():
    cfg = RobotConfig.from_yaml(ONE_CAMERA)
    cam = TrunkCamera.from_config(cfg, seed=1)
    img = cam.render(np.zeros(8))
    det = MarkerDetector(ids=[1, 2]).detect(img)
    assert set(det.corners) <= {1, 2} and len(det.corners) >= 1
    assert det.rejected.get('unknown id', 0) >= 1
    # all ids of the dictionary when ids is None
    assert set(MarkerDetector().detect(img).corners) >= set(det.corners)
