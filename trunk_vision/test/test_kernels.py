"""The compiled detection kernels against direct computations."""

import dataclasses

from builtin_interfaces.msg import Time
import cv2
import numpy as np
from numpy.testing import assert_allclose
from rclpy.serialization import serialize_message
from trunk_kinematics import kernels as kin, RobotConfig
from trunk_kinematics.ros_camera import image_msg, mono_from_raw
from trunk_kinematics.testing import compiled_signatures, in_fresh_interpreter, new_signatures
from trunk_sim.camera import CameraRig
from trunk_vision import kernels, warm_up
from trunk_vision.detection import MarkerDetector, refine_quads, RefineStatus
from trunk_vision.pipeline import VisionPipeline


def test_bilinear_sampling_at_pixels_between_them_and_beyond_the_border():
    warm_up()
    img = np.arange(20, dtype=np.uint8).reshape(4, 5) * 10
    x = np.array([0.0, 4.0, 1.5, 2.0, -3.0, 9.0])
    y = np.array([0.0, 3.0, 0.0, 1.5, 1.0, 3.0])
    expected = [0.0, 190.0, 15.0, 95.0, 50.0, 190.0]
    assert_allclose(kernels.sample_bilinear(img, x, y), expected, atol=1e-4)


def test_edge_profiles_are_the_bilinear_samples_inside_the_image_and_across_its_border():
    # the edge pass samples profiles that lie inside the image without the clamps:
    # every sample must still be the clamped bilinear one, and a quad by the border
    # has profiles of both kinds
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (40, 50)).astype(np.uint8)
    quads = np.array([[[1.2, 2.0], [20.3, 1.1], [21.0, 18.7], [0.6, 19.5]],     # by the border
                      [[15.4, 12.2], [38.1, 13.0], [37.2, 33.9], [14.8, 32.6]]])  # inside
    half_width, step, end_margin, k = 1.75, 0.25, 1.5, 12
    _, prof, *_ = kernels.edge_pass(img, quads, half_width, step, end_margin, k)
    offsets = np.arange(-half_width, half_width + 1e-9, step)
    clamped = 0
    for q, c in enumerate(quads):
        centre = c.mean(axis=0)
        for i in range(4):
            a, d = c[i], c[(i + 1) % 4] - c[i]
            length = np.hypot(*d)
            t = d / length
            n = np.array([-t[1], t[0]])
            if (centre - a) @ n > 0.0:
                n = -n                                  # outwards
            for j in range(k):
                b = a + (end_margin + j / (k - 1) * (length - 2.0 * end_margin)) * t
                x, y = b[0] + offsets * n[0], b[1] + offsets * n[1]
                clamped += not (0.0 <= x.min() and x.max() < 49.0 and
                                0.0 <= y.min() and y.max() < 39.0)
                assert_allclose(prof[q, i, j], kernels.sample_bilinear(img, x, y),
                                rtol=0.0, atol=1e-9)
    assert 0 < clamped < 4 * k


def _marker_image(marker_id=3, side=60, pad=40):
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    marker = cv2.aruco.generateImageMarker(dictionary, marker_id, side, borderBits=1)
    img = np.full((side + 2 * pad, side + 2 * pad), 255, np.uint8)
    img[pad:pad + side, pad:pad + side] = marker
    # the marker's outer corners (pixel edges at +-0.5 of the centres), OpenCV's order
    lo, hi = pad - 0.5, pad + side - 0.5
    return img, np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]])


def test_refinement_finds_the_corners_of_a_sharp_marker_and_cells_read_its_id():
    img, corners = _marker_image()
    r = refine_quads(img, corners[None] + np.array([0.6, -0.4]), pull_in=4.0, max_shift=4.0)
    assert r.ok[0]
    assert_allclose(r.corners[0], corners, atol=0.05)
    assert r.dark[0] < 5 and r.bright[0] > 250
    det = MarkerDetector(ids=[3, 7])
    errors = det.read_errors(img, [3, 7], np.stack([r.corners[0]] * 2), r.dark.repeat(2),
                             r.bright.repeat(2))
    assert errors[0] == 0 and errors[1] >= 3


def test_quad_problems_are_named_in_order():
    good = np.array([[10.0, 10.0], [30.0, 10.0], [30.0, 30.0], [10.0, 30.0]])
    assert kernels.quad_problem(good, 64, 64, 6.0) == 0
    assert kernels.quad_problem(np.where(good == 30.0, np.nan, good), 64, 64, 6.0) == 1
    assert kernels.quad_problem(good * 0.2 + 10.0, 64, 64, 6.0) == 2
    assert kernels.quad_problem(good[[0, 2, 1, 3]], 64, 64, 6.0) == 3
    assert kernels.quad_problem(good + 40.0, 64, 64, 6.0) == 4


def test_tracking_names_why_each_lost_marker_was_lost():
    img, corners = _marker_image()
    det = MarkerDetector(ids=[3, 7, 8, 9, 11, 12])
    blank = corners - 38.0                     # the white margin: no edges to refine
    t = det.track(img, {3: corners + [0.3, -0.2], 7: corners + 200.0, 8: blank,
                        9: corners[[0, 2, 1, 3]], 11: corners, 12: np.zeros(6), 40: corners})
    assert_allclose(t.corners[3], corners, atol=0.05) and t.refined[3]
    assert sorted(t.corners) == [3] and sorted(t.lost) == [7, 8, 9, 11, 12]
    named = {'unknown id': 1, 'lost: quad off the image': 1, 'lost: quad not convex': 1,
             'lost: malformed quad': 1, 'lost: cells do not read as the id': 1}
    assert {k: v for k, v in t.rejected.items() if k in named} == named
    # the blank quad fails one of the refinement's checks, named as such
    (why, count), = [(k, v) for k, v in t.rejected.items() if k not in named]
    assert count == 1 and why[len('lost: '):] in [s.value for s in RefineStatus][1:]
    # a prediction 2.5 px off: beyond the fine profiles, within the wide pass's reach,
    # whether it starts there (a marker not held) or retries there (a held one)
    off = corners + [2.5, -2.5]
    assert_allclose(det.track(img, {3: off}).corners[3], corners, atol=0.05)
    assert_allclose(det.track(img, {3: off}, held=[]).corners[3], corners, atol=0.05)


def test_after_warm_up_the_node_s_frames_compile_nothing():
    # The shape estimator node warms up at start; its images then come from ROS
    # messages, read-only views of their bytes, which numba types apart from writable
    # arrays: a kind warm_up() missed is compiled in the first frames, seconds each.
    # In a fresh interpreter: in the test session, test_fusion's calls compiled the
    # read-only kind of expected_corners that warm_up() missed, and hid it here.
    assert not in_fresh_interpreter(_new_signatures_of_the_node_s_frames)


def _new_signatures_of_the_node_s_frames():
    warm_up()
    before = compiled_signatures(kernels, kin)
    plain = RobotConfig.from_yaml()
    # and through a lens (the simulated cameras have none; a real one always has)
    lens = dataclasses.replace(plain, cameras=tuple(
        c.replace(distortion=[-0.12, 0.03, 0.002, -0.001, 0.01]) for c in plain.cameras))
    for config in (plain, lens):
        model = config.model()
        rig = CameraRig.from_config(config, noise_sigma=1.0, seed=3)
        pipeline = VisionPipeline.from_config(config)
        q = model.sample_q(np.random.default_rng(3), bend=0.3)
        for k in range(4):
            images = {}
            for name, frame in rig.render_all(q, labels=False).items():
                # as the node reads them: from the serialized message
                raw = serialize_message(image_msg(frame.image, Time(), name))
                images[name], _, problem = mono_from_raw(raw)
                assert problem is None and not images[name].flags.writeable
            pipeline.add_command(0.01 * k, np.zeros(model.n_joints))
            out = pipeline.step(0.01 * k, images)
            assert k == 0 or out.q is not None, out.status
            for name, image in images.items():
                pipeline.search(name, image, 0.01 * k)
    return new_signatures(before, compiled_signatures(kernels, kin))


def test_the_grid_cost_is_numpy_s_projection_error_and_inf_behind_the_camera():
    from trunk_kinematics import TrunkModel

    rng = np.random.default_rng(7)

    def candidates(n_phi, n_theta, length=0.2, bend=2.0):
        phi, theta = np.meshgrid(np.linspace(-np.pi, np.pi, n_phi, endpoint=False),
                                 np.linspace(-bend, bend, n_theta), indexing='ij')
        q = np.stack([phi.reshape(-1), theta.reshape(-1) / length], axis=1)
        return TrunkModel(np.full(q.shape[0], length)).section_transforms(q.reshape(-1))

    A1, A2 = candidates(6, 5), candidates(8, 7)
    T0 = np.eye(4)
    T0[:3, 3] = [0.01, -0.02, 0.35]
    v = 3
    local = rng.normal(scale=0.02, size=(v, 4, 3))
    # a camera 0.6 m above, looking down: the most bent candidates reach behind it
    KR = np.tile(np.array([[300.0, 0.0, 0.0], [0.0, -300.0, 0.0], [0.0, 0.0, -1.0]]),
                 (v, 1, 1))
    Kx = np.tile([128.0, 128.0, 0.6], (v, 1))
    meas = rng.uniform(50.0, 200.0, size=(v, 4, 2))
    T = np.einsum('ij,ajk,bkl->abil', T0, A1, A2)
    X = np.einsum('...ij,vpj->...vpi', T[..., :3, :3], local) + T[..., None, None, :3, 3]
    p = np.einsum('vij,...vpj->...vpi', KR, X) + Kx[:, None, :]
    z = p[..., 2]
    cost = np.sum((p[..., :2] / z[..., None] - meas) ** 2, axis=(-1, -2, -3))
    expected = np.where(np.all(z > 1e-3, axis=(-1, -2)), cost, np.inf)
    got = kernels.grid_cost(T0, A1, A2, local, KR, Kx, meas)
    assert got.shape == (len(A1), len(A2))
    behind = ~np.isfinite(expected)
    assert 0 < behind.sum() < behind.size
    assert np.array_equal(~np.isfinite(got), behind)
    assert_allclose(got[~behind], expected[~behind], rtol=1e-12)
