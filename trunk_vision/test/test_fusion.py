"""MultiCameraEstimator: one fit over several cameras' markers (synthetic corners)."""

import dataclasses

import numpy as np
from numpy.testing import assert_allclose
import pytest
from trunk_kinematics import RobotConfig
from trunk_vision import EstimateStatus, Method, MultiCameraEstimator


@pytest.fixture(scope='module')
def setup():
    cfg = RobotConfig.from_yaml()
    model = cfg.model()
    return cfg, model, MultiCameraEstimator(model, cfg.cameras, cfg.markers, cfg.q_ref)


def _observe(cfg, est, q, rng=None, sigma=0.0, cameras=None):
    """Return the corners every camera sees of q: facing it, inside its image."""
    pred = est.predict_all(q)
    facing = est.facing(q, 0.3)
    out = {}
    for name, corners in pred.items():
        if cameras is not None and name not in cameras:
            continue
        cam = cfg.camera(name)
        out[name] = {m: c + (rng.normal(0.0, sigma, c.shape) if sigma else 0.0)
                     for m, c in corners.items() if facing[name][m] and cam.in_image(c).all()}
    return out


def _tip(model, q):
    return model.tip_frame(q)[:3, 3]


def test_exact_corners_give_the_exact_shape_from_any_prior(setup):
    cfg, model, est = setup
    rng = np.random.default_rng(11)
    checked = 0
    for _ in range(25):
        q = model.sample_q(rng, cfg.workspace_bend)
        obs = _observe(cfg, est, q)
        # an unrelated shape as the prior, as a newcomer feeding shapes one after another
        r = est.estimate_full(obs, q_init=model.sample_q(rng, cfg.workspace_bend))
        if not r.end_valid.all():
            continue    # a shape whose markers the cameras do not all see
        assert r.status == EstimateStatus.OK and r.converged
        assert np.linalg.norm(_tip(model, r.q) - _tip(model, q)) < 1e-6
        assert r.reprojection_rms < 1e-6
        checked += 1
    assert checked >= 20


def test_a_fit_that_stops_short_is_never_ok(setup):
    cfg, model, _ = setup
    # few iterations and no cold start: many fits stop short of the data
    est = MultiCameraEstimator(model, cfg.cameras, cfg.markers, cfg.q_ref, max_iterations=8)
    rng = np.random.default_rng(12)
    short = ok = 0
    for _ in range(30):
        q = model.sample_q(rng, cfg.workspace_bend)
        obs = _observe(cfg, est, q)
        prior = model.sample_q(rng, cfg.workspace_bend)
        r = est.estimate_full(obs, q_init=prior, allow_cold=False)
        off = np.linalg.norm(_tip(model, r.q) - _tip(model, q))
        if off > 1e-6:
            short += 1
            assert r.status in (EstimateStatus.NOT_CONVERGED, EstimateStatus.FAILED)
            assert not r.valid.any() and not r.end_valid.any()
            # with a cold start allowed, the same call reaches the shape
            again = est.estimate_full(obs, q_init=prior)
            if again.end_valid.all():
                assert np.linalg.norm(_tip(model, again.q) - _tip(model, q)) < 1e-6
        elif r.status == EstimateStatus.OK:
            ok += 1
    assert short >= 5 and ok >= 1


def test_section_seen_by_one_camera_only_is_determined(setup):
    cfg, model, est = setup
    rng = np.random.default_rng(13)
    for _ in range(50):
        q = model.sample_q(rng, cfg.workspace_bend)
        obs = _observe(cfg, est, q)
        seers = {s: [c for c, d in obs.items() if any(cfg.markers.section_of(m) == s
                                                      for m in d)] for s in (1, 2, 3, 4)}
        lone = [s for s, c in seers.items() if len(c) == 1]
        if lone and all(seers.values()):
            break
    else:
        pytest.fail('no shape with a section seen by one camera alone')
    est.reset()
    r = est.estimate_full(obs)
    assert r.valid.all() and r.end_valid.all(), (lone, seers)
    assert np.linalg.norm(_tip(model, r.q) - _tip(model, q)) < 1e-6


def test_a_blind_camera_changes_nothing(setup):
    cfg, model, est = setup
    rng = np.random.default_rng(14)
    q = model.sample_q(rng, cfg.workspace_bend)
    obs = _observe(cfg, est, q, rng, sigma=0.1)
    est.reset()
    a = est.estimate_full(obs)
    blind = dict(obs)
    blind['cam2'] = {}
    est.reset()
    b = est.estimate_full({**obs, 'cam2': obs['cam2'], 'not_a_camera': {1: np.zeros((4, 2))}})
    assert_allclose(b.q, a.q, atol=1e-12)
    # a camera that sees nothing: every section the others see stays determined
    others = {c: d for c, d in obs.items() if c != 'cam2'}
    est.reset()
    c = est.estimate_full(others)
    est.reset()
    d = est.estimate_full(blind)
    assert_allclose(d.q, c.q, atol=1e-12)
    assert list(d.valid) == list(c.valid)


def test_a_disagreeing_camera_shows_in_the_residual(setup):
    cfg, model, est = setup
    rng = np.random.default_rng(15)
    q = np.array([0.3, 0.8, -0.7, -1.2, 1.4, 1.5, 0.2, -1.8])
    obs = _observe(cfg, est, q, rng, sigma=0.05)
    est.reset()
    good = est.estimate_full(obs)
    assert max(good.marker_rms.values()) < 0.3
    # cam1 believes itself 2 cm and 1 degree from where it is
    wrong = cfg.cameras[1]
    c, s = np.cos(np.radians(1.0)), np.sin(np.radians(1.0))
    moved = wrong.replace(R0=np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ wrong.R0,
                          x0=wrong.x0 + [0.02, 0.0, 0.0])
    bad_est = MultiCameraEstimator(model, [cfg.cameras[0], moved, *cfg.cameras[2:]],
                                   cfg.markers, cfg.q_ref)
    bad = bad_est.estimate_full(obs)
    cam1 = [v for (name, _), v in bad.marker_rms.items() if name == 'cam1']
    rest = [v for (name, _), v in bad.marker_rms.items() if name != 'cam1']
    assert len(cam1) >= 2 and np.median(cam1) > 1.0 and np.median(cam1) > 3 * np.median(rest)


def test_noisy_corners_accuracy_and_homography_per_camera(setup):
    cfg, model, est = setup
    rng = np.random.default_rng(16)
    err_r, err_h = [], []
    while len(err_r) < 20:
        q = model.sample_q(rng, cfg.workspace_bend)
        obs = _observe(cfg, est, q, rng, sigma=0.1)
        est.reset()
        r = est.estimate_full(obs)
        if not r.end_valid.all():
            continue
        err_r.append(np.linalg.norm(_tip(model, r.q) - _tip(model, q)))
        est.reset()
        h = est.estimate_full(obs, method='homography')
        assert h.method == Method.HOMOGRAPHY
        err_h.append(np.linalg.norm(_tip(model, h.q) - _tip(model, q)))
    # 0.1 px of corner noise: the fused fit gives the tip to a few tenths of a mm
    assert np.median(err_r) < 0.0003 * model.total_length
    assert np.median(err_r) < 0.2 * np.median(err_h)


def test_posterior_covariance_matches_the_scatter(setup):
    cfg, model, est = setup
    rng = np.random.default_rng(17)
    q = np.array([0.5, 1.0, -0.4, 1.5, 2.0, -1.2, 1.0, 0.9])
    obs0 = _observe(cfg, est, q)
    tips, cov = [], None
    for _ in range(60):
        noisy = {c: {m: x + rng.normal(0.0, est.corner_sigma, x.shape) for m, x in d.items()}
                 for c, d in obs0.items()}
        r = est.estimate_full(noisy, q_init=q)
        tips.append(r.q)
        cov = r.covariance
    scatter = np.std(np.array(tips), axis=0)
    predicted = np.sqrt(np.diag(cov))
    assert np.all(np.isfinite(predicted))
    assert_allclose(scatter, predicted, rtol=0.5)


@pytest.mark.parametrize('distorted', [False, True])
def test_expected_markers_are_those_in_front_facing_and_inside(setup, distorted):
    # the compiled prediction against its definition in CameraModel's own terms:
    # depth, the facing cosine, the (distorted) projection and the image's border
    cfg, model, _ = setup
    cameras = cfg.cameras
    if distorted:
        cameras = [dataclasses.replace(c, distortion=[-0.12, 0.03, 0.002, -0.001, 0.01])
                   for c in cameras]
    est = MultiCameraEstimator(model, cameras, cfg.markers, cfg.q_ref)
    rng = np.random.default_rng(5)
    counts = {True: 0, False: 0}
    for _ in range(60):
        q = model.sample_q(rng, cfg.workspace_bend)
        for min_cos, margin in ((0.2, 2.0), (-0.5, 30.0)):
            got = est.expected_markers(q, min_cos, margin)
            X = cfg.markers.corners_base(model.frames(q))
            facing = est.facing(q, min_cos)
            for cam in cameras:
                for k, m in enumerate(cfg.markers):
                    px = cam.project(X[k]) if np.all(cam.depth(X[k]) > 1e-3) else None
                    want = px is not None and facing[cam.name][m.id] and \
                        bool(cam.in_image(px, margin).all())
                    assert (m.id in got[cam.name]) == want
                    counts[want] += 1
                    if want:
                        assert_allclose(got[cam.name][m.id], px, rtol=0, atol=1e-9)
    # both outcomes occur often enough for the test to mean something
    assert min(counts.values()) > 200


def test_a_fit_is_the_same_whatever_the_fits_before_it(setup):
    # the estimator keeps the arrays of the last markers seen and the observable
    # sections of each pattern of them: a sequence of frame sets with markers and
    # sigmas that come and go fits each one as a new estimator fits it alone
    cfg, model, est = setup
    rng = np.random.default_rng(23)
    q = model.sample_q(rng, cfg.workspace_bend)
    seq = MultiCameraEstimator(model, cfg.cameras, cfg.markers, cfg.q_ref)
    full = _observe(cfg, est, q, rng, 0.3)
    names = [n for n in full if full[n]]
    for k in range(24):
        obs = {n: dict(c) for n, c in full.items()}
        sigmas = None
        if k % 3 == 1:            # a marker of a camera gone
            n = names[k % len(names)]
            obs[n].pop(next(iter(obs[n])))
        if k % 4 == 2:            # one marker with a coarser sigma
            n = names[(k // 4) % len(names)]
            sigmas = {n: {next(iter(obs[n])): 1.0}}
        if k % 5 == 3:            # a camera without any
            obs[names[(k // 5) % len(names)]] = {}
        prior = q + rng.normal(0.0, 0.02, q.shape)
        got = seq.estimate_full(obs, q_init=prior, allow_cold=False, sigmas=sigmas,
                                check_ambiguity=False)
        alone = MultiCameraEstimator(model, cfg.cameras, cfg.markers, cfg.q_ref).estimate_full(
            obs, q_init=prior, allow_cold=False, sigmas=sigmas, check_ambiguity=False)
        assert np.array_equal(got.q, alone.q), k
        assert np.array_equal(got.valid, alone.valid) and got.status == alone.status, k
        assert got.marker_rms == alone.marker_rms, k
