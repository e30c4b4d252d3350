"""The shape_estimator node in-process, fed rendered images with stamps."""

from builtin_interfaces.msg import Time
import cv2
import numpy as np
import pytest
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_srvs.srv import Trigger
from trunk_kinematics import load_parameters, RobotConfig
from trunk_kinematics.ros_interface import joint_state_vector, RELIABLE_QOS, SENSOR_QOS
from trunk_kinematics.testing import RosHarness
from trunk_sim.camera import TrunkCamera
from trunk_vision.detection import MarkerDetector
from trunk_vision.reference import load_reference
from trunk_vision.shape_estimator_node import ShapeEstimatorNode


def _fully_seen(cam, model, rng, bend=0.25):
    """Return (q, image) of a near-straight shape whose four plates are all detected."""
    detector = MarkerDetector(ids=range(1, model.n_sections + 1))
    for _ in range(400):
        q = model.sample_q(rng, bend)
        img = cam.render(q)
        if len(detector.detect(img).corners) == model.n_sections:
            return q, img
    raise AssertionError('no fully seen shape found')


def _overrides(**extra):
    params = load_parameters()
    params.update(extra)
    return [Parameter(k, value=v) for k, v in params.items()]


def _image(img, stamp, encoding='mono8'):
    msg = Image()
    msg.header.stamp = stamp
    msg.header.frame_id = 'trunk_camera_optical'
    msg.height, msg.width = img.shape[:2]
    msg.encoding = encoding
    msg.step = img.shape[1] * (1 if img.ndim == 2 else img.shape[2])
    msg.data = img.tobytes()
    return msg


@pytest.fixture
def ros():
    with RosHarness() as harness:
        yield harness


def test_images_in_joint_states_out_with_stamps(ros):
    cfg = RobotConfig.from_yaml()
    model = cfg.model()
    cam = TrunkCamera.from_config(cfg, noise_sigma=1.0, seed=5)
    node = ros.add(ShapeEstimatorNode(context=ros.context, parameter_overrides=_overrides()))
    probe = ros.node('probe')
    got = []
    probe.create_subscription(JointState, 'trunk/joint_states', got.append, RELIABLE_QOS)
    pub = probe.create_publisher(Image, 'camera/image_raw', SENSOR_QOS)
    assert ros.wait_for_subscribers(pub)
    assert ros.spin_until(lambda: node.joint_pub.get_subscription_count() >= 1)
    rng = np.random.default_rng(11)
    detector = MarkerDetector(ids=range(1, model.n_sections + 1))
    sent = {}
    k = 0
    for _ in range(400):
        if len(sent) == 6:
            break
        # near-straight shapes, where the default camera sees every plate
        q = model.sample_q(rng, 0.25)
        frame = cam.render_frame(q)
        if len(detector.detect(frame.image).corners) < model.n_sections:
            continue
        stamp = Time(sec=100 + k, nanosec=7)
        sent[(stamp.sec, stamp.nanosec)] = q
        rgb = np.repeat(frame.image[:, :, None], 3, axis=2)
        pub.publish(_image(rgb if k % 2 else frame.image, stamp, 'rgb8' if k % 2 else 'mono8'))
        k += 1
        n = len(sent)
        assert ros.spin_until(lambda: len(got) >= n, timeout=5.0)
    assert len(sent) == 6 and len(got) == len(sent)
    for msg in got:
        key = (msg.header.stamp.sec, msg.header.stamp.nanosec)
        q_true = sent[key]
        q, problem = joint_state_vector(msg, model.joint_names())
        assert problem is None
        tip_err = np.linalg.norm(model.frames(q)[-1, :3, 3] - model.frames(q_true)[-1, :3, 3])
        assert tip_err < 0.005 * model.total_length
        assert msg.header.frame_id == 'trunk_base'


def test_malformed_images_and_camera_info_survived(ros):
    cfg = RobotConfig.from_yaml()
    cam = TrunkCamera.from_config(cfg, seed=5)
    node = ros.add(ShapeEstimatorNode(context=ros.context, parameter_overrides=_overrides()))
    probe = ros.node('probe')
    got = []
    probe.create_subscription(JointState, 'trunk/joint_states', got.append, RELIABLE_QOS)
    pub = probe.create_publisher(Image, 'camera/image_raw', SENSOR_QOS)
    info_pub = probe.create_publisher(CameraInfo, 'camera/camera_info', RELIABLE_QOS)
    assert ros.wait_for_subscribers(pub) and ros.wait_for_subscribers(info_pub)
    q_good, good = _fully_seen(cam, cfg.model(), np.random.default_rng(2))
    bad = [_image(good, Time(), 'mono16'), _image(good[:10], Time()), Image()]
    short = _image(good, Time())
    short.data = short.data[:-5]
    bad.append(short)
    for msg in bad:
        pub.publish(msg)
        ros.spin_until(lambda: False, timeout=0.05)
    assert ros.spin_until(lambda: node.image_drops.total >= 3, timeout=5.0)
    assert node.image_drops.total == 3
    assert node.image_drops.counts['empty image'] == 1
    assert node.image_drops.counts["unsupported encoding 'mono16'"] == 1
    assert node.image_drops.counts['size != step * height'] == 1
    # the 10-row image is well formed but shows no complete plate: no estimate, said why
    assert ros.spin_until(lambda: node.no_estimate.get('no usable plates', 0) == 1, 5.0)
    info = CameraInfo()
    info_pub.publish(info)                                   # K of zeros
    assert ros.spin_until(lambda: node.info_drops.total == 1, timeout=5.0)
    assert np.allclose(node.K, cfg.K)
    pub.publish(_image(np.full((256, 256), 60, np.uint8), Time(sec=3)))
    assert ros.spin_until(lambda: node.no_estimate.get('no usable plates', 0) == 2, 5.0)
    pub.publish(_image(good, Time(sec=4)))
    assert ros.spin_until(lambda: len(got) == 1, timeout=5.0)
    assert got[0].header.stamp.sec == 4
    model = cfg.model()
    q = np.asarray(got[0].position)
    tip_err = np.linalg.norm(model.frames(q)[-1, :3, 3] - model.frames(q_good)[-1, :3, 3])
    assert tip_err < 0.005 * model.total_length


def test_capture_reference_service(ros, tmp_path):
    cfg = RobotConfig.from_yaml()
    cam = TrunkCamera.from_config(cfg, seed=5)
    path = str(tmp_path / 'ref.yaml')
    node = ros.add(ShapeEstimatorNode(context=ros.context, parameter_overrides=_overrides(
        reference_file='', method='homography')))
    node.set_parameters([Parameter('reference_file', value=path)])
    probe = ros.node('probe')
    client = probe.create_client(Trigger, 'capture_reference')
    assert client.wait_for_service(timeout_sec=5.0)
    future = client.call_async(Trigger.Request())
    assert ros.spin_until(future.done, timeout=5.0) and future.result().success
    pub = probe.create_publisher(Image, 'camera/image_raw', SENSOR_QOS)
    assert ros.wait_for_subscribers(pub)
    pub.publish(_image(cam.render(cfg.q_ref), Time(sec=1)))
    assert ros.spin_until(lambda: not node.capture_pending, timeout=5.0)
    corners, q_ref = load_reference(path)
    frame = cam.render_frame(cfg.q_ref)
    assert sorted(corners) == [1, 2, 3, 4]
    assert np.allclose(q_ref, cfg.q_ref)
    seen = [s for s, ok in frame.seen().items() if ok]
    assert seen
    for s in seen:
        assert np.abs(corners[s] - frame.corners[s]).max() < 0.3


def test_bad_method_refuses_to_start(ros):
    with pytest.raises(ValueError, match='method'):
        ShapeEstimatorNode(context=ros.context, parameter_overrides=_overrides(method='x'))


@pytest.mark.parametrize('publish_partial', [False, True])
def test_partial_estimates_are_withheld_unless_asked(ros, publish_partial):
    cfg = RobotConfig.from_yaml()
    model = cfg.model()
    cam = TrunkCamera.from_config(cfg, seed=3)
    node = ros.add(ShapeEstimatorNode(context=ros.context, parameter_overrides=_overrides(
        publish_partial=publish_partial)))
    probe = ros.node('probe')
    got = []
    probe.create_subscription(JointState, 'trunk/joint_states', got.append, RELIABLE_QOS)
    pub = probe.create_publisher(Image, 'camera/image_raw', SENSOR_QOS)
    assert ros.wait_for_subscribers(pub)
    q, img = _fully_seen(cam, model, np.random.default_rng(2))
    pub.publish(_image(img, Time(sec=1)))
    assert ros.spin_until(lambda: len(got) == 1, timeout=10.0)
    # paint the tip plate over: section 4 cannot be observed any more
    corners = cam.plate_corners(q)[4]
    centre = corners.mean(axis=0)
    box = np.rint(centre + 1.6 * (corners - centre)).astype(np.int32)
    hidden = img.copy()
    cv2.fillConvexPoly(hidden, box, int(cam.background))
    pub.publish(_image(hidden, Time(sec=2)))
    assert ros.spin_until(lambda: node.received == 2, timeout=10.0)
    ros.spin_for(0.2)
    assert node.last_valid == '1110'
    if publish_partial:
        assert len(got) == 2 and got[1].header.stamp.sec == 2
    else:
        assert len(got) == 1
        assert node.no_estimate.get('some sections not observable') == 1
