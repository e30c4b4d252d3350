"""Detection and estimation on images rendered by trunk_sim (256 x 256, noise on)."""

import numpy as np
import pytest
from trunk_kinematics import one_camera_config_path, RobotConfig
from trunk_sim.camera import TrunkCamera
from trunk_vision import ShapeEstimator
from trunk_vision.detection import corner_sigmas, MarkerDetector, refine_corners

ONE_CAMERA = one_camera_config_path()


@pytest.fixture(scope='module')
def rendered():
    cfg = RobotConfig.from_yaml(ONE_CAMERA)
    model = cfg.model()
    cam = TrunkCamera.from_config(cfg, noise_sigma=1.0, seed=21)
    detector = MarkerDetector(ids=range(1, model.n_sections + 1))
    rng = np.random.default_rng(21)
    frames = []
    for _ in range(30):
        q = model.sample_q(rng, cfg.workspace_bend)
        frame = cam.render_frame(q)
        frames.append((q, frame, detector.detect(frame.image)))
    est = ShapeEstimator(model, cfg.K, cfg.R0, cfg.x0, cfg.marker_size, cfg.marker_offset,
                         q_ref=cfg.q_ref)
    return cfg, model, cam, est, frames


def test_corner_refinement_beats_aruco(rendered):
    *_, frames = rendered
    ours, raw = [], []
    for _, frame, det in frames:
        for s, c in det.corners.items():
            if frame.seen()[s]:
                ours += list(np.linalg.norm(c - frame.corners[s], axis=1))
                raw += list(np.linalg.norm(det.raw_corners[s] - frame.corners[s], axis=1))
    assert len(ours) >= 40
    assert np.median(ours) < 0.15
    assert np.percentile(ours, 90) < 0.3
    assert np.median(ours) < 0.25 * np.median(raw)


def test_noise_free_rendered_corners_are_refined_to_the_truth():
    # The renderer samples each pixel over its square, as a camera does: the refined
    # corners then come within hundredths of a pixel of the truth. (Sampled at the
    # pixel centres, as before 2026-12-18, they were 0.041 px off at the median and
    # 0.148 px at p90 on these shapes: the rendering's error, not the detector's.)
    cfg = RobotConfig.from_yaml(ONE_CAMERA)
    model = cfg.model()
    cam = TrunkCamera.from_config(cfg, noise_sigma=0.0)
    detector = MarkerDetector(ids=range(1, model.n_sections + 1))
    rng = np.random.default_rng(7)
    errors = []
    for _ in range(60):
        frame = cam.render_frame(model.sample_q(rng))
        for s, c in detector.detect(frame.image).corners.items():
            if frame.seen()[s]:
                errors += list(np.linalg.norm(c - frame.corners[s], axis=1))
    assert len(errors) >= 200
    assert np.median(errors) < 0.02
    assert np.percentile(errors, 90) < 0.08


def test_detector_rejects_and_refines():
    cfg = RobotConfig.from_yaml(ONE_CAMERA)
    cam = TrunkCamera.from_config(cfg, seed=1)
    img = cam.render(np.zeros(8))
    # a detector for two sections rejects ids 3 and 4 as unknown
    det = MarkerDetector(ids=[1, 2]).detect(img)
    assert set(det.corners) <= {1, 2}
    assert det.rejected.get('unknown id', 0) >= 1
    # a quad far from any edge: refinement refuses and returns the input
    flat = np.full((64, 64), 128, np.uint8)
    quad = np.array([[20.0, 20.0], [40.0, 20.0], [40.0, 40.0], [20.0, 40.0]])
    out, ok = refine_corners(flat, quad)
    assert not ok and np.array_equal(out, quad)
    assert MarkerDetector().detect(np.zeros((0, 0), np.uint8)).status.name == 'BAD_IMAGE'


def test_refined_tip_error_on_rendered_images(rendered):
    cfg, model, _, est, frames = rendered
    length = model.total_length
    tip_err, section_err = [], []
    for q, _, det in frames:
        est.reset()
        r = est.estimate_full(det.corners, method='refined',
                              sigmas=corner_sigmas(det, est.corner_sigma))
        T_true = model.frames(q)
        T = model.frames(r.q)
        for s in np.nonzero(r.valid)[0]:
            # the section's own shape: its chord in its start frame
            chord = T[s, :3, :3].T @ (T[s + 1, :3, 3] - T[s, :3, 3])
            chord_true = T_true[s, :3, :3].T @ (T_true[s + 1, :3, 3] - T_true[s, :3, 3])
            section_err.append(np.linalg.norm(chord - chord_true))
        if r.end_valid[-1]:
            tip_err.append(np.linalg.norm(T[-1, :3, 3] - T_true[-1, :3, 3]))
    # the default camera rarely sees all four plates of a random workspace shape (they
    # hide each other): add shapes drawn nearer straight until 12 tips are determined
    cam = rendered[2]
    detector = MarkerDetector(ids=range(1, model.n_sections + 1))
    rng = np.random.default_rng(8)
    for _ in range(400):
        if len(tip_err) >= 12:
            break
        q = model.sample_q(rng, 0.3)
        frame = cam.render_frame(q)
        det = detector.detect(frame.image)
        if len(det.corners) < model.n_sections:
            continue
        est.reset()
        r = est.estimate_full(det.corners, method='refined')
        if r.end_valid[-1]:
            T = model.frames(r.q)
            tip_err.append(np.linalg.norm(T[-1, :3, 3] - model.frames(q)[-1, :3, 3]))
    assert len(tip_err) >= 12
    assert np.median(tip_err) <= 0.0036 * length
    assert np.max(tip_err) <= 0.01 * length
    # what is reported valid is never far off
    assert len(section_err) >= 10
    assert np.max(section_err) < 0.01 * length


def test_hidden_middle_plate_on_rendered_images(rendered):
    cfg, model, cam, est, _ = rendered
    detector = MarkerDetector(ids=range(1, model.n_sections + 1))
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(300):
        if checked == 5:
            break
        q = model.sample_q(rng, 0.3)
        det = detector.detect(cam.render(q))
        if len(det.corners) < model.n_sections:
            continue
        corners = {s: c for s, c in det.corners.items() if s != 2}
        est.reset()
        r = est.estimate_full(corners, method='refined',
                              sigmas=corner_sigmas(det, est.corner_sigma))
        T_true = model.frames(q)
        T = model.frames(r.q)
        assert r.valid[0] and r.valid[3]
        assert np.linalg.norm(T[-1, :3, 3] - T_true[-1, :3, 3]) < 0.01 * model.total_length
        # sections 2 and 3 are valid only when plate 3 fixes their own shapes
        for s in (1, 2):
            # valid implies a well-determined shape; near-ambiguous pairs are not valid
            assert not r.valid[s] or r.section_shape_std[s] <= est.max_chord_std
            if r.valid[s]:
                assert np.linalg.norm(T[s + 1, :3, 3] - T_true[s + 1, :3, 3]) < \
                    0.01 * model.total_length
        est.reset()
        h = est.estimate_full(corners, method='homography')
        assert not h.valid[1] and not h.valid[2]
        checked += 1
    assert checked == 5
