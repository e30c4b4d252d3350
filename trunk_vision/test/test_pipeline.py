"""VisionPipeline: tracking, cold start, filtered estimates on rendered frame sets."""

import dataclasses

import numpy as np
from numpy.testing import assert_allclose
import pytest
from trunk_kinematics import one_camera_config_path, RobotConfig
from trunk_sim.camera import CameraRig
from trunk_vision import EstimateStatus
from trunk_vision.detection import Detection, DetectionStatus
from trunk_vision.pipeline import RETRY_LOST_S, SEARCH_REST_S, VisionPipeline


@pytest.fixture(scope='module')
def config():
    return RobotConfig.from_yaml()


def test_tracked_corners_of_a_rendered_frame_match_the_truth(config):
    model = config.model()
    q = model.sample_q(np.random.default_rng(5), bend=0.4)
    pipeline = VisionPipeline.from_config(config)
    frames = CameraRig.from_config(config, noise_sigma=1.0, seed=0).render_all(q)
    expected = pipeline.expected(q)
    tracked = 0
    for name, frame in frames.items():
        det = pipeline.track(name, frame.image, expected[name])
        for m, c in det.corners.items():
            # refined corners within half a pixel; ArUco's own (refinement refused, a
            # small or partly covered marker: weighted less in the fit) within two
            bound = 0.5 if det.refined.get(m) else 2.0
            assert np.abs(c - frame.corners[m]).max() < bound, (name, m, det.refined.get(m))
            tracked += 1
        # every marker the simulator shows whole is confirmed (or recovered)
        seen = {m for m, v in frame.seen().items() if v and m in expected[name]}
        assert seen <= set(det.corners), (name, seen - set(det.corners))
    assert tracked >= 8


def test_observations_undistort_every_marker_and_leave_out_those_off_the_lens(config):
    # all of a camera's markers go through the lens model in one call: each must come
    # back as its own undistortion, and a marker with a corner beyond the lens' fold
    # (strong barrel: no inverse there) must be left out, not passed on with a NaN
    barrel = [dataclasses.replace(c, distortion=[-0.5, 0.0, 0.0, 0.0, 0.0])
              for c in config.cameras]
    pipeline = VisionPipeline(config.model(), barrel, config.markers, config.q_ref)
    cam = barrel[0]
    K = cam.K
    rng = np.random.default_rng(11)
    corners = {}
    for m in range(1, 6):                  # inside: normalised radius 0.1-0.4
        xn = rng.uniform(-0.28, 0.28, (4, 2))
        corners[m] = cam.project_camera(np.column_stack([xn, np.ones(4)]))
    # distorted radius 0.6: above the fold's 0.544 (r (1 - 0.5 r^2) peaks at r = 0.816)
    off = corners[5].copy()
    off[2] = [K[0, 2] + 0.6 * K[0, 0], K[1, 2]]
    corners[6] = off
    det = Detection(corners, dict(corners), dict.fromkeys(corners, True), (), {}, False,
                    DetectionStatus.OK)
    obs, sigmas = pipeline.observations({cam.name: det})
    assert sorted(obs[cam.name]) == [1, 2, 3, 4, 5]
    for m in range(1, 6):
        assert_allclose(obs[cam.name][m], cam.undistort_pixels(corners[m]), rtol=0,
                        atol=1e-12)
        # and it is the ideal pixel: through the lens again, the raw corner
        ideal = cam.normalised_of_pixels(obs[cam.name][m])
        assert_allclose(cam.project_camera(np.column_stack([ideal, np.ones(4)])),
                        corners[m], rtol=0, atol=1e-9)
    assert set(sigmas[cam.name]) == set(corners)


@pytest.mark.parametrize('forward', [True, False])
def test_a_robot_that_jumped_is_found_again_after_reacquire_after(config, forward):
    # The fuzz campaign restarted its simulator with the robot bent here: the robot
    # jumped home in one frame. Tracking and the search look only for the markers the
    # prior predicts, so the estimator withheld every estimate from then on. Without
    # an estimate for reacquire_after it starts again (full-frame detection, cold
    # start) and finds the robot; either way round.
    model = config.model()
    bent = np.array([-2.083, -0.672, -1.929, -0.743, 1.378, 1.215, 0.288, -1.376])
    home = np.zeros(model.n_joints)
    before, after = (bent, home) if forward else (home, bent)
    rig = CameraRig.from_config(config, noise_sigma=1.0, seed=2)
    images = [{n: r.image for n, r in rig.render_all(q, labels=False).items()}
              for q in (before, after)]
    dt = 0.01
    for reacquire_after in (0.0, 0.3):
        pipeline = VisionPipeline.from_config(config, reacquire_after=reacquire_after)
        found = None
        for k in range(100):
            t = k * dt
            pipeline.add_command(t, np.zeros(model.n_joints))
            out = pipeline.step(t, images[k >= 20])
            if k == 19:
                assert out.q is not None and np.abs(out.q - before).max() < 0.01
            if k >= 20 and out.q is not None and np.abs(out.q - after).max() < 0.01:
                found = t if found is None else found
        if reacquire_after == 0.0:
            # never started again: the prior stays where the robot was
            assert found is None and pipeline.reacquisitions == 0
        else:
            assert pipeline.reacquisitions >= 1
            # after the jump the prediction coasts until its uncertainty reaches the
            # bound (0.2 s here), then reacquire_after passes, then the cold start's
            # frame set (found at 0.71-0.73 s, the jump at 0.2 s)
            assert found is not None and found - 0.2 <= 0.3 + 0.3 + 2 * dt, found


def test_first_frame_set_cold_starts_then_estimates_follow(config):
    model = config.model()
    rng = np.random.default_rng(6)
    q = model.sample_q(rng, bend=0.5)
    rig = CameraRig.from_config(config, noise_sigma=1.0, seed=1)
    pipeline = VisionPipeline.from_config(config)
    images = {n: r.image for n, r in rig.render_all(q).items()}
    first = pipeline.step(0.0, images)
    assert first.q is None and first.status == 'cold start running'
    assert pipeline.filter.initialised
    tips = []
    for k in range(1, 6):
        out = pipeline.step(k / 60.0, {n: r.image for n, r in rig.render_all(q).items()})
        assert out.q is not None, out.status
        assert out.state is not None and out.state.tip_covariance.shape == (6, 6)
        tips.append(np.linalg.norm(model.tip_frame(out.q)[:3, 3] - model.tip_frame(q)[:3, 3]))
    # four cameras, noise 1 grey level: a few tenths of a mm at most
    assert max(tips) < 5e-4
    # without the filter, the fit itself
    raw = VisionPipeline.from_config(config, use_filter=False)
    assert raw.step(0.0, images).q is None
    out = raw.step(1 / 60.0, images)
    assert out.q is not None and out.state is None


def test_a_cold_start_of_an_older_frame_set_is_predicted_forward_with_the_commands(config):
    # the node's cold start fits a frame set some time back while frames keep coming
    # and the robot moves: its restart must predict to now with the commands since,
    # and a fit older than the filter's last correction must not be taken
    model = config.model()
    q0 = model.sample_q(np.random.default_rng(7), bend=0.4)
    qdot = np.tile([0.3, 0.8], model.n_sections)
    pipeline = VisionPipeline.from_config(config)
    cameras = {c.name: c for c in config.cameras}
    obs = {n: {m: cameras[n].undistort_pixels(c) for m, c in corners.items()}
           for n, corners in pipeline.expected(q0).items()}
    # commands sent from t = 0 on, the cold start's frame set stamped 0 (q0)
    for k in range(5):
        pipeline.add_command(0.02 * k, qdot)
    fit = pipeline.cold_fit(obs, None)
    assert fit is not None
    assert pipeline.restart_from(0.0, fit)
    prior = pipeline.prior(0.08)
    moved = model.clip_to_limits(q0 + 0.08 * qdot)
    assert np.abs(prior - moved).max() < 1e-3, (prior, moved)
    # the filter now holds a correction at 0.0; a cold start of an older set is refused
    assert pipeline.filter.corrected_at == 0.0
    assert not pipeline.restart_from(-0.05, fit)
    assert pipeline.filter.corrected_at == 0.0


def test_a_warm_fit_under_two_unseen_flags_converges_and_claims_only_what_it_sees():
    # A pose that lost the robot in a real-time run of bench_loop (one camera at
    # 955 Hz): flags 1 and 2 hidden behind the trunk, 3 and 4 seen. Sections 1-3 hang
    # under one observed end, and a valley of shapes fits the two seen flags alike:
    # the fit used to crawl along it until its iterations ran out (NOT_CONVERGED,
    # a cold start every frame set). It stops once a step no longer matters, and
    # says that only section 4 is determined.
    config = RobotConfig.from_yaml(one_camera_config_path())
    hidden = np.array([0.03, -0.21, -0.46, 0.2, -0.5, 0.4, 0.24, -0.56])
    pipeline = VisionPipeline.from_config(config)
    for seed in range(5):
        frame = CameraRig.from_config(config, noise_sigma=1.0, seed=seed).render_all(
            hidden, labels=True)['camera']
        assert {m: v.name for m, v in frame.view.items()} == \
            {1: 'HIDDEN', 2: 'HIDDEN', 3: 'SEEN', 4: 'SEEN'}
        det = pipeline.track('camera', frame.image, pipeline.expected(hidden)['camera'])
        obs, sigmas = pipeline.observations({'camera': det})
        fit = pipeline.fit(obs, sigmas, hidden)
        assert fit.converged and fit.iterations < pipeline.estimator.max_iterations
        assert fit.status is EstimateStatus.PARTIAL
        assert not pipeline.needs_cold_start(fit)
        assert fit.valid.tolist() == [False, False, False, True]
        assert max(fit.marker_rms.values()) < 0.3      # the seen flags fit


def test_a_plate_seen_obliquely_does_not_send_a_correct_fit_to_cold_starts():
    # A pose that stopped the robot for good in a real-time run of bench_loop (one
    # camera at 955 Hz): holding home, the controller had bent sections 2-4 a little.
    # Every flag is seen. The renderer of then sampled pixels at their centres, which
    # left flag 3's refined corners 0.3-0.4 px off, both long sides tilted the same way.
    # With a restart bound of 0.3 px every warm fit went to a cold start, which ended
    # NOT_CONVERGED too, so every estimate was withheld and the watchdog held the robot
    # there. The fit is right, and is estimated on every frame set.
    config = RobotConfig.from_yaml(one_camera_config_path())
    model = config.model()
    q = np.array([0.037, 0.055, -0.002, -0.196, -0.007, 0.244, -0.006, -0.094])
    rig = CameraRig.from_config(config, noise_sigma=1.0, seed=0)
    pipeline = VisionPipeline.from_config(config)
    dt = 1 / 955.0
    outs = []
    for k in range(12):
        if k:
            pipeline.add_command((k - 1) * dt, np.zeros(model.n_joints))
        frame = rig.render_all(q, labels=True)['camera']
        assert all(v.name == 'SEEN' for v in frame.view.values())
        outs.append(pipeline.step(k * dt, {'camera': frame.image}))
    assert outs[0].status == 'cold start running'
    for out in outs[1:]:
        assert out.q is not None, out.status
        assert np.linalg.norm(model.tip_frame(out.q)[:3, 3] - model.tip_frame(q)[:3, 3]) < 1e-3
    # The images now put every corner within hundredths of a pixel; the case is flag 3
    # turned by 0.04 rad about its centre (0.6-0.7 px at its corners, 0.35 px RMS after
    # the fit), such as optics can leave. A restart bound of 0.3 px fails this.
    det = pipeline.track('camera', frame.image, pipeline.expected(q)['camera'])
    corners = det.corners[3]
    centre = corners.mean(axis=0)
    c, s = np.cos(0.04), np.sin(0.04)
    det.corners[3] = centre + (corners - centre) @ np.array([[c, s], [-s, c]])
    fit = pipeline.fit(*pipeline.observations({'camera': det}), q)
    assert fit.status is EstimateStatus.OK and not pipeline.needs_cold_start(fit)
    assert fit.marker_rms[('camera', 3)] > 0.3
    tip = model.tip_frame(fit.q)[:3, 3] - model.tip_frame(q)[:3, 3]
    assert np.linalg.norm(tip) < 2e-3


class _StubDetector:
    """Tracking keeps ``tracked`` and loses the rest; a window search finds any marker."""

    def __init__(self, tracked):
        self.tracked = set(tracked)
        self.windows = 0
        self.held = []
        self.tried = []
        self.marker = None
        self.refined = False

    def track(self, image, predicted, held=None):
        self.held.append(None if held is None else set(held))
        self.tried.append(set(predicted))
        corners = {m: c for m, c in predicted.items() if m in self.tracked}
        lost = tuple(m for m in predicted if m not in self.tracked)
        return Detection(corners, dict(corners), dict.fromkeys(corners, True), lost,
                         full_frame=False)

    def detect(self, image):
        # the window around one marker (or the whole image): ArUco's corners only
        # (refinement refused), unless ``refined``
        self.windows += 1
        square = np.array([[4.0, 4.0], [12.0, 4.0], [12.0, 12.0], [4.0, 12.0]])
        return Detection({self.marker: square}, {self.marker: square},
                         {self.marker: self.refined})


def test_a_marker_found_only_unrefined_is_not_searched_again_while_its_section_is_held(config):
    # a small or oblique marker that tracking loses and a window finds only as ArUco's
    # corners, on most frames, cost a window each time: while another marker of its
    # section is tracked in the image, it is left to the full-frame search instead
    pipeline = VisionPipeline.from_config(config)
    name = config.camera_names[0]
    markers = config.markers
    held, weak = [m.id for m in markers.of_section(2)[:2]]
    alone = markers.of_section(3)[0].id        # no other marker of section 3 is tracked
    stub = _StubDetector(tracked=[held])
    pipeline.detectors[name] = stub
    detect = stub.detect

    def window(image):
        # the windows come in the order of the lost markers (the prediction's)
        stub.marker = order.pop(0) if order else weak
        return detect(image)
    stub.detect = window
    box = np.array([[20.0, 20.0], [30.0, 20.0], [30.0, 30.0], [20.0, 30.0]])
    expected = {held: box, weak: box + 40.0, alone: box + [80.0, 0.0]}
    image = np.zeros((128, 128), np.uint8)

    order = [weak, alone]
    det = pipeline.track(name, image, expected)
    assert stub.windows == 2 and {held, weak, alone} <= set(det.corners)
    assert not det.refined[weak] and not det.refined[alone]
    # the next frame set: the weak marker's section is held, the lone one's is not
    order = [alone]
    det = pipeline.track(name, image, expected)
    assert stub.windows == 3
    assert weak in det.lost and alone in det.corners and held in det.corners
    assert weak in pipeline.lost[name]           # the full-frame search looks for it


def _one_held_one_covered(config):
    """Return a pipeline whose first camera tracks one marker and loses another."""
    pipeline = VisionPipeline.from_config(config)
    name = config.camera_names[0]
    held, covered = [m.id for m in config.markers.of_section(2)[:2]]
    stub = _StubDetector(tracked=[held])
    stub.marker = held                         # the window does not find the covered one
    pipeline.detectors[name] = stub
    box = np.array([[20.0, 20.0], [30.0, 20.0], [30.0, 30.0], [20.0, 30.0]])
    expected = {held: box, covered: box + 40.0}
    image = np.zeros((128, 128), np.uint8)
    return pipeline, stub, name, held, covered, box, expected, image


def test_a_marker_lost_twice_is_tracked_again_only_every_retry_interval(config):
    # a marker drawn too small or too oblique to be read is predicted on every frame
    # and lost on every frame: after two losses in a row tracking tries it only every
    # RETRY_LOST_S of the frames' stamps, and it stays lost for the full-frame search
    pipeline, stub, name, held, covered, box, expected, image = _one_held_one_covered(config)
    dt = 0.0015
    ratio = RETRY_LOST_S / dt                  # tried every ceil(ratio) frame sets
    assert ratio > 3 and 0.1 < ratio % 1 < 0.9
    tried_at = []
    for k in range(30):
        det = pipeline.track(name, image, expected, k * dt)
        if covered in stub.tried[-1]:
            tried_at.append(k)
        else:
            assert det.status is DetectionStatus.SOME_LOST
        assert covered in det.lost and pipeline.lost[name] == (covered,)
        assert held in det.corners
    every = int(ratio) + 1
    assert tried_at[:2] == [0, 1]                # lost once: tried in the next frame set
    assert np.all(np.diff(tried_at[1:]) == every), tried_at
    assert det.rejected.get('lost: not tried again yet', 0) == (0 if 29 in tried_at else 1)
    # once the marker can be read again, the next try confirms it, and it is tried on
    # every frame set after
    stub.tracked.add(covered)
    k = tried_at[-1] + every
    det = pipeline.track(name, image, expected, k * dt)
    assert covered in det.corners and pipeline.lost[name] == ()
    assert pipeline.track(name, image, expected, (k + 1) * dt).corners.keys() == {held, covered}
    # stamps that go back (a replay started again) do not keep a marker resting
    stub.tracked.discard(covered)
    for t in (0.5, 0.501, 0.502, -10.0):
        pipeline.track(name, image, expected, t)
    assert covered in stub.tried[-1]
    # without stamps every frame set tries it
    for _ in range(3):
        pipeline.track(name, image, expected)
        assert covered in stub.tried[-1]


def test_markers_lost_or_just_found_start_with_the_wide_pass(config):
    # a held marker's prediction is close: the fine passes first (cheaper, closer);
    # a lost one's may be far off, and the search's corners are a frame set old
    pipeline, stub, name, held, covered, box, expected, image = _one_held_one_covered(config)
    pipeline.track(name, image, expected)
    assert stub.held[-1] == {held, covered} and pipeline.lost[name] == (covered,)
    pipeline.track(name, image, expected)
    assert stub.held[-1] == {held}
    # found again by the full-frame search: its corners are a frame set old
    stub.tracked.add(covered)
    pipeline.reacquired[name] = {covered: box + 41.0}
    pipeline.track(name, image, expected)
    assert stub.held[-1] == {held} and pipeline.lost[name] == ()
    pipeline.track(name, image, expected)
    assert stub.held[-1] == {held, covered}


def test_a_lost_marker_rests_from_the_full_frame_search_between_fruitless_searches(config):
    # most lost markers are too small to refine, or covered, for seconds: a marker the
    # search finds only as ArUco's corners is looked for again after 0.1, 0.2, 0.4 s,
    # then every 0.8 s of stamps, and the camera is not searched in between
    pipeline, stub, name, held, covered, box, expected, image = _one_held_one_covered(config)
    first, longest = SEARCH_REST_S
    stub.marker = covered
    dt = 0.01

    def run(k0, k1, wanted):
        searched = []
        for k in range(k0, k1):
            pipeline.track(name, image, wanted, k * dt)
            before = pipeline.searches[name]
            pipeline.search(name, image, k * dt)
            if pipeline.searches[name] > before:
                searched.append(k * dt)
        return np.array(searched)

    searched = run(0, 250, expected)
    assert pipeline.lost[name] == (covered,)
    rests = [min(longest, first * 2 ** i) for i in range(len(searched) - 1)]
    # (the first frame set's window gave the marker; it is lost from the second)
    assert np.isclose(searched[0], dt) and len(searched) == 6, searched
    assert np.allclose(np.diff(searched), rests, atol=1.01 * dt), (searched, rests)
    # a marker lost afresh is looked for at once; then the camera's lost markers rest
    # together (the search looked for both), not one after another
    other = config.markers.of_section(3)[0].id
    both = {**expected, other: box + [80.0, 0.0]}
    searched = run(250, 400, both)
    assert pipeline.lost[name] == (covered, other)
    assert np.isclose(searched[0], 2.5), searched
    assert np.all(np.diff(searched) >= first - 1.01 * dt), searched
    until = {m: r[1] for m, r in pipeline.search_rest[name].items()}
    assert until.keys() == {covered, other} and until[covered] == until[other]
    # found refined (it can be tracked from there): its rest ends, and when tracking
    # loses it again it is looked for at once
    stub.refined = True
    k = int(round(until[covered] / dt)) + 1
    assert pipeline.search(name, image, k * dt) == 1
    assert covered not in pipeline.search_rest[name]
    stub.refined = False
    pipeline.track(name, image, both, (k + 1) * dt)
    assert covered in pipeline.lost[name]
    assert len(run(k + 2, k + 3, both)) == 1
    # stamps that go back (a replay started again) do not keep a marker resting
    pipeline.search(name, image, 10.0)
    assert pipeline.search_rest[name][covered][1] > 10.0
    before = pipeline.searches[name]
    pipeline.search(name, image, 1.0)
    assert pipeline.searches[name] == before + 1
    # without stamps, every call searches
    before = pipeline.searches[name]
    for _ in range(3):
        pipeline.search(name, image)
    assert pipeline.searches[name] == before + 3
