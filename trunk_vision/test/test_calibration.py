"""Extrinsic calibration from the robot at q_ref, on exact projected corners with noise."""
import math

import cv2
import numpy as np
import pytest
from trunk_kinematics import default_config_path, RobotConfig
from trunk_vision.calibration import (CalibrationStatus, ExtrinsicCalibrator,
                                      parameters_document, write_parameters)
from trunk_vision.estimator import MultiCameraEstimator
import yaml


@pytest.fixture(scope='module')
def cfg():
    return RobotConfig.from_yaml()


def observe(cfg, q, noise, rng, cameras=None, min_cos=0.2):
    """Return per camera the raw corners of the markers it sees at q, with noise (px)."""
    model = cfg.model()
    cameras = cfg.cameras if cameras is None else cameras
    facing = MultiCameraEstimator(model, cameras, cfg.markers, q_ref=q).facing(q, min_cos)
    X = cfg.markers.corners_base(model.frames(q))
    out = {}
    for cam in cameras:
        px = cam.project(X)
        out[cam.name] = {m.id: px[i] + rng.normal(0.0, noise, (4, 2))
                         for i, m in enumerate(cfg.markers)
                         if facing[cam.name][m.id] and np.all(cam.in_image(px[i], 1.0))}
    return out


def perturbed(cameras, rng, metres=0.05, degrees=3.0):
    """Return the cameras with their poses off by a few cm and degrees."""
    out = []
    for cam in cameras:
        axis = rng.normal(size=3)
        dR, _ = cv2.Rodrigues(axis / np.linalg.norm(axis) * math.radians(degrees))
        shift = rng.normal(size=3)
        centre = cam.position + metres * shift / np.linalg.norm(shift)
        R0 = dR @ cam.R0
        out.append(cam.replace(R0=R0, x0=-R0 @ centre))
    return out


def pose_errors(true, R0, x0):
    """Return (centre distance (m), angle (rad)) between a camera and a pose."""
    centre = -R0.T @ x0
    c = 0.5 * (np.trace(true.R0.T @ R0) - 1.0)
    return np.linalg.norm(true.position - centre), math.acos(min(1.0, c))


def test_round_trip_exact_corners(cfg):
    rng = np.random.default_rng(3)
    obs = observe(cfg, cfg.q_ref, 0.0, rng)
    guess = perturbed(cfg.cameras, rng)
    result = ExtrinsicCalibrator(cfg.model(), cfg.markers, cfg.q_ref).calibrate(guess, obs)
    assert result.converged
    for cam in cfg.cameras:
        cal = result.cameras[cam.name]
        assert cal.status == CalibrationStatus.OK, cal.reason
        assert len(cal.markers_used) == 6 and cal.corners_used == 24
        assert cal.rms_px < 1e-6 and cal.pnp_rms_px < 1e-6
        d, a = pose_errors(cam, cal.R0, cal.x0)
        assert d < 1e-7 and a < 1e-8
        # it started from the guess: 5 cm and 3 degrees off
        assert cal.moved_from_guess[0] == pytest.approx(0.05, abs=1e-6)
        assert math.degrees(cal.moved_from_guess[1]) == pytest.approx(3.0, abs=1e-5)
    np.testing.assert_allclose(result.dq, 0.0, atol=1e-8)


def test_round_trip_with_noise_within_the_posterior(cfg):
    # corners with 0.1 px noise per coordinate, corner_sigma set to it: each pose must
    # lie within 4 posterior stds (of its largest axis) of the truth; over seeds 0-5
    # the errors were 0.2-2.4 stds. A fit that stayed at the guess (40 mm, 2 deg off)
    # or got a Jacobian wrong would be tens of stds off.
    rng = np.random.default_rng(7)
    sigma = 0.1
    obs = observe(cfg, cfg.q_ref, sigma, rng)
    guess = perturbed(cfg.cameras, rng, 0.04, 2.0)
    calibrator = ExtrinsicCalibrator(cfg.model(), cfg.markers, cfg.q_ref, corner_sigma=sigma)
    result = calibrator.calibrate(guess, obs)
    for cam in cfg.cameras:
        cal = result.cameras[cam.name]
        assert cal.ok, cal.reason
        # the RMS corner distance of 2-D noise with 6 of 48 residuals fitted away:
        # sigma sqrt(2) sqrt(1 - 6 / 48) = 0.132 px, give or take 10 % (an RMS of 48
        # samples) and what the robot's fitted joints take away
        assert 0.07 < cal.rms_px < 0.2
        assert 0.003 < cal.position_std < 0.006
        assert math.radians(0.15) < cal.rotation_std < math.radians(0.3)
        d, a = pose_errors(cam, cal.R0, cal.x0)
        assert d < 4 * cal.position_std and a < 4 * cal.rotation_std
    assert 0.09 < result.rms_px < 0.17          # over 192 residuals
    assert not result.q_mismatch
    # q_ref was right: section 1 (the gauge) stays at its prior mean
    np.testing.assert_allclose(result.dq[:2], 0.0, atol=1e-8)


def test_camera_that_sees_one_marker_is_refused(cfg):
    rng = np.random.default_rng(11)
    obs = observe(cfg, cfg.q_ref, 0.05, rng)
    keep = sorted(obs['cam2'])[0]
    obs['cam2'] = {keep: obs['cam2'][keep]}
    guess = perturbed(cfg.cameras, rng)
    result = ExtrinsicCalibrator(cfg.model(), cfg.markers, cfg.q_ref).calibrate(guess, obs)
    refused = result.cameras['cam2']
    assert refused.status == CalibrationStatus.TOO_FEW_MARKERS
    assert refused.reason == f'sees 1 marker(s) [{keep}], needs at least 2'
    # the refused camera keeps the given pose; the others are calibrated
    np.testing.assert_array_equal(refused.R0, guess[2].R0)
    assert [result.cameras[c.name].ok for c in cfg.cameras] == [True, True, False, True]
    assert result.calibrated_cameras(guess)[2] is guess[2]


def test_single_frontal_marker_is_ill_conditioned(cfg):
    # allowed to try one marker, the pose from four coplanar corners seen head-on is
    # refused by its covariance
    rng = np.random.default_rng(5)
    obs = observe(cfg, cfg.q_ref, 0.05, rng)
    one = {'cam0': {1: obs['cam0'][1]}}
    calibrator = ExtrinsicCalibrator(cfg.model(), cfg.markers, cfg.q_ref, min_markers=1)
    cal = calibrator.calibrate(cfg.cameras[:1], one).cameras['cam0']
    assert cal.status == CalibrationStatus.ILL_CONDITIONED
    assert cal.position_std > 0.05
    assert cal.reason.startswith('posterior std ')


def test_wrong_q_ref_shows_up(cfg):
    # the robot is held bent in section 3 (0.15 rad), the calibration is told straight
    model = cfg.model()
    q_true = cfg.q_ref.copy()
    q_true[4:6] = [0.4, 0.15 / model.section_lengths[2]]
    rng = np.random.default_rng(13)
    obs = observe(cfg, q_true, 0.05, rng)
    guess = perturbed(cfg.cameras, rng)
    good = ExtrinsicCalibrator(model, cfg.markers, cfg.q_ref).calibrate(
        guess, observe(cfg, cfg.q_ref, 0.05, rng))
    result = ExtrinsicCalibrator(model, cfg.markers, cfg.q_ref).calibrate(guess, obs)
    pnp_good = max(c.pnp_rms_px for c in good.cameras.values())
    pnp_bad = min(c.pnp_rms_px for c in result.cameras.values() if np.isfinite(c.pnp_rms_px))
    assert pnp_good < 0.1 and pnp_bad > 1.0
    # the joint fit finds the bend the cameras agree on, far beyond its prior
    assert result.q_mismatch and not good.q_mismatch
    assert result.q[5] * model.section_lengths[2] == pytest.approx(0.15, abs=0.01)
    # held at q_ref, the residual stays
    fixed = ExtrinsicCalibrator(model, cfg.markers, cfg.q_ref, estimate_q=False,
                                max_rms_px=100.0).calibrate(guess, obs)
    assert fixed.rms_px > 1.0 and good.rms_px < 0.1


def test_written_file_loads_with_the_calibrated_poses(cfg, tmp_path):
    rng = np.random.default_rng(17)
    obs = observe(cfg, cfg.q_ref, 0.0, rng)
    del obs['cam3']
    guess = perturbed(cfg.cameras, rng)
    result = ExtrinsicCalibrator(cfg.model(), cfg.markers, cfg.q_ref).calibrate(guess, obs)
    assert result.cameras['cam3'].status == CalibrationStatus.TOO_FEW_MARKERS
    with open(default_config_path(), encoding='utf-8') as f:
        document = yaml.safe_load(f)
    path = str(tmp_path / 'calibrated.yaml')
    write_parameters(path, document, result.calibrated_cameras(guess), 'residuals\nhere')
    with open(path, encoding='utf-8') as f:
        assert f.readline() == '# residuals\n'
    loaded = RobotConfig.from_yaml(path)
    assert loaded.camera_names == ['cam0', 'cam1', 'cam2', 'cam3']
    for cam, got in zip(cfg.cameras[:3], loaded.cameras[:3]):
        np.testing.assert_allclose(got.R0, cam.R0, atol=1e-9)
        np.testing.assert_allclose(got.x0, cam.x0, atol=1e-9)
        np.testing.assert_array_equal(got.K, cam.K)
        assert (got.width, got.height) == (cam.width, cam.height)
    # the refused camera keeps the guess it was given
    np.testing.assert_array_equal(loaded.cameras[3].R0, guess[3].R0)
    # the robot, the rig and the node sections come across unchanged
    np.testing.assert_array_equal(loaded.section_lengths, cfg.section_lengths)
    assert loaded.markers.ids == cfg.markers.ids and loaded.rig == cfg.rig
    np.testing.assert_array_equal(loaded.markers.corners_local, cfg.markers.corners_local)
    document['trunk_controller'] = {'ros__parameters': {'beta': [3.0]}}
    assert parameters_document(document, loaded.cameras)['trunk_controller'] == \
        document['trunk_controller']


def test_one_camera_file_becomes_a_named_group():
    document = {'/**': {'ros__parameters': {
        'section_lengths': [0.2, 0.2], 'marker_size': 0.05,
        'camera_matrix': [200.0, 0.0, 128.0, 0.0, 200.0, 128.0, 0.0, 0.0, 1.0],
        'camera_rotation': [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
        'camera_translation': [0.0, 0.0, 1.0]}}}
    cfg = RobotConfig.from_parameters(document['/**']['ros__parameters'])
    moved = cfg.cameras[0].replace(x0=[0.01, 0.0, 1.2])
    params = parameters_document(document, [moved])['/**']['ros__parameters']
    assert 'camera_translation' not in params and params['camera_names'] == ['camera']
    assert params['camera']['translation'] == [0.01, 0.0, 1.2]
    again = RobotConfig.from_parameters(params)
    np.testing.assert_array_equal(again.x0, [0.01, 0.0, 1.2])


def test_round_trip_on_rendered_images(cfg):
    """Render every camera at q_ref (noise 1), detect, calibrate: the true poses back."""
    from trunk_sim.camera import CameraRig
    from trunk_vision.detection import MarkerDetector

    rng = np.random.default_rng(9)
    frames = CameraRig.from_config(cfg, noise_sigma=1.0, seed=9).render_all(cfg.q_ref)
    detector = MarkerDetector(cfg.markers.dictionary, cfg.markers.ids)
    obs = {name: detector.detect(frame.image).corners for name, frame in frames.items()}
    assert all(len(c) >= 2 for c in obs.values()), {n: sorted(c) for n, c in obs.items()}
    guess = perturbed(cfg.cameras, rng)
    result = ExtrinsicCalibrator(cfg.model(), cfg.markers, cfg.q_ref).calibrate(guess, obs)
    for cam in cfg.cameras:
        cal = result.cameras[cam.name]
        assert cal.status == CalibrationStatus.OK, cal.reason
        d, a = pose_errors(cam, cal.R0, cal.x0)
        # from 5 cm and 3 deg off to within a few mm and a few tenths of a degree
        assert d < 0.01 and math.degrees(a) < 0.3, (cam.name, d, math.degrees(a))
        assert cal.rms_px < 0.5
