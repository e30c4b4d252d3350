"""The shape_publisher node in-process: JointState in, poses out; bad input survived."""

from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseArray, PoseStamped
import numpy as np
from numpy.testing import assert_allclose
import pytest
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from trunk_kinematics import load_parameters, matrix_from_quaternion, TrunkModel
from trunk_kinematics.ros_interface import make_joint_state, RELIABLE_QOS
from trunk_kinematics.shape_publisher_node import ShapePublisher
from trunk_kinematics.testing import RosHarness
from visualization_msgs.msg import MarkerArray


def _overrides():
    return [Parameter(k, value=v) for k, v in load_parameters().items()]


@pytest.fixture
def ros():
    with RosHarness() as harness:
        yield harness


def test_joint_state_in_poses_out(ros):
    node = ros.add(ShapePublisher(context=ros.context, parameter_overrides=_overrides()))
    probe = ros.node('probe')
    tips, sections, markers = [], [], []
    probe.create_subscription(PoseStamped, 'trunk/tip_pose', tips.append, RELIABLE_QOS)
    probe.create_subscription(PoseArray, 'trunk/section_poses', sections.append, RELIABLE_QOS)
    probe.create_subscription(MarkerArray, 'trunk/markers', markers.append, RELIABLE_QOS)
    pub = probe.create_publisher(JointState, 'trunk/joint_states', RELIABLE_QOS)
    assert ros.wait_for_subscribers(pub)
    assert ros.spin_until(lambda: node.tip_pub.get_subscription_count() >= 1)

    model = TrunkModel(node.config.section_lengths)
    q = np.array([0.3, 1.5, -1.0, -2.0, 2.5, 0.0, 0.1, 3.0])
    stamp = Time(sec=12, nanosec=345)
    # names in another order: matched by name
    msg = make_joint_state(model.joint_names()[::-1], stamp, position=q[::-1])
    pub.publish(msg)
    assert ros.spin_until(lambda: tips and sections and markers, timeout=5.0)
    T = model.frames(q)
    tip = tips[0]
    assert tip.header.stamp == stamp and tip.header.frame_id == 'trunk_base'
    p = tip.pose.position
    assert_allclose([p.x, p.y, p.z], T[-1][:3, 3], atol=1e-12)
    o = tip.pose.orientation
    assert_allclose(matrix_from_quaternion([o.x, o.y, o.z, o.w]), T[-1][:3, :3], atol=1e-9)
    assert len(sections[0].poses) == 4
    for s, pose in enumerate(sections[0].poses, start=1):
        assert_allclose([pose.position.x, pose.position.y, pose.position.z], T[s][:3, 3],
                        atol=1e-12)
    line = markers[0].markers[0]
    assert len(line.points) == 1 + 4 * 10
    # a thin box at every ArUco marker of the rig, at the marker's pose
    boxes = {m.id: m for m in markers[0].markers if m.ns == 'trunk/markers'}
    assert sorted(boxes) == list(node.config.markers.ids)
    for marker in node.config.markers:
        box = boxes[marker.id].pose.position
        assert_allclose([box.x, box.y, box.z],
                        (T[marker.section] @ marker.T_end_marker)[:3, 3], atol=1e-12)


def test_malformed_joint_states_are_dropped(ros):
    node = ros.add(ShapePublisher(context=ros.context, parameter_overrides=_overrides()))
    probe = ros.node('probe')
    tips = []
    probe.create_subscription(PoseStamped, 'trunk/tip_pose', tips.append, RELIABLE_QOS)
    pub = probe.create_publisher(JointState, 'trunk/joint_states', RELIABLE_QOS)
    assert ros.wait_for_subscribers(pub)
    names = node.model.joint_names()
    bad = [
        make_joint_state(names[:-1], Time(), position=np.zeros(7)),          # length
        make_joint_state(['a'] * 8, Time(), position=np.zeros(8)),             # names
        make_joint_state(names, Time(), position=[0, np.nan, 0, 0, 0, 0, 0, 0]),
        make_joint_state(names, Time(), position=[0, np.inf, 0, 0, 0, 0, 0, 0]),
        make_joint_state(names, Time()),                                       # empty
    ]
    for msg in bad:
        pub.publish(msg)
    assert ros.spin_until(lambda: node.drops.total == len(bad), timeout=5.0)
    ros.spin_for(0.2)
    assert tips == [] and node.published == 0
    assert node.drops.counts == {'wrong number of values': 2, 'wrong joint names': 1,
                                 'non-finite value': 2}
    # and it still works afterwards
    pub.publish(make_joint_state(names, Time(sec=1), position=np.zeros(8)))
    assert ros.spin_until(lambda: len(tips) == 1, timeout=5.0)
    assert tips[0].pose.position.z == pytest.approx(node.model.total_length)


def test_at_most_max_rate_shapes_per_second_of_stamps(ros):
    # the estimator's 955 Hz is more than the node can draw (about 2 ms a shape): it
    # publishes at most max_rate per second of the stamps, and a stamp before the
    # last one published (a replay started again) is published at once
    node = ros.add(ShapePublisher(context=ros.context, parameter_overrides=_overrides()
                                  + [Parameter('max_rate', value=60.0)]))
    probe = ros.node('probe')
    tips = []
    probe.create_subscription(PoseStamped, 'trunk/tip_pose', tips.append, RELIABLE_QOS)
    assert ros.spin_until(lambda: node.tip_pub.get_subscription_count() >= 1)
    names = node.model.joint_names()

    def feed(ms):
        for t in ms:
            stamp = Time(sec=5 + t // 1000, nanosec=(t % 1000) * 1_000_000)
            node.on_joint_state(serialize_message(make_joint_state(names, stamp,
                                                                   position=np.zeros(8))))

    feed(range(0, 101))                       # 1 kHz for 0.1 s
    # 0, then the first stamp at least 1/60 s after the last one published
    want = [0, 17, 34, 51, 68, 85]
    feed([40])                                # back before the last one: published
    want.append(40)
    assert ros.spin_until(lambda: len(tips) == len(want), timeout=5.0)
    ros.spin_for(0.1)
    got = [(m.header.stamp.sec - 5) * 1000 + m.header.stamp.nanosec // 1_000_000 for m in tips]
    assert got == want
    assert (node.received, node.published, node.skipped) == (102, 7, 95)
    # 0: every one
    assert node.set_parameters([Parameter('max_rate', value=0.0)])[0].successful
    feed([41, 42, 43])
    assert ros.spin_until(lambda: len(tips) == len(want) + 3, timeout=5.0)
    assert node.skipped == 95


def test_bad_robot_description_refuses_to_start(ros):
    overrides = _overrides() + [Parameter('section_lengths', value=[0.2, -0.1, 0.2, 0.2])]
    with pytest.raises(ValueError, match='parameter section_lengths: must lie in'):
        ShapePublisher(context=ros.context, parameter_overrides=overrides)
    overrides = _overrides() + [Parameter('section_lengths', value=[0.2, 0.2])]
    with pytest.raises(ValueError, match='parameter max_bend: must have 1 or 2 values, got 4'):
        ShapePublisher(context=ros.context, parameter_overrides=overrides)


def test_hostile_joint_states_are_dropped_and_counted(ros):
    node = ros.add(ShapePublisher(context=ros.context, parameter_overrides=_overrides()))
    probe = ros.node('probe')
    tips = []
    probe.create_subscription(PoseStamped, 'trunk/tip_pose', tips.append, RELIABLE_QOS)
    pub = probe.create_publisher(JointState, 'trunk/joint_states', RELIABLE_QOS)
    assert ros.wait_for_subscribers(pub)
    names = node.model.joint_names()
    bad = [
        make_joint_state(names, Time(sec=-1), position=np.zeros(8)),
        make_joint_state(names, Time(sec=1, nanosec=4294967295), position=np.zeros(8)),
    ]
    for msg in bad:
        pub.publish(msg)
    assert ros.spin_until(lambda: node.drops.total == len(bad), timeout=5.0)
    assert node.drops.counts == {'malformed stamp': 2}
    assert tips == [] and node.published == 0
    # absurd but finite q: a finite shape (or a drop), never a raise or a NaN
    huge = [1e308, 1e308, -1e308, 1e-308, 0.0, 1e300, 1e308, -1e308]
    pub.publish(make_joint_state(names, Time(sec=2), position=huge))
    pub.publish(make_joint_state(names, Time(sec=3), position=np.zeros(8)))
    assert ros.spin_until(lambda: tips and tips[-1].header.stamp.sec == 3, timeout=5.0)
    for tip in tips:
        p, o = tip.pose.position, tip.pose.orientation
        assert np.all(np.isfinite([p.x, p.y, p.z, o.x, o.y, o.z, o.w]))


def test_points_per_section_is_checked_on_set_and_applied_after(ros):
    node = ros.add(ShapePublisher(context=ros.context, parameter_overrides=_overrides()))
    result = node.set_parameters([Parameter('points_per_section', value=0)])[0]
    assert not result.successful and 'points_per_section' in result.reason
    assert node.points_per_section == 10
    assert node.set_parameters([Parameter('points_per_section', value=3)])[0].successful
    assert node.points_per_section == 3
    result = node.set_parameters([Parameter('diagnostics_period', value=2.0)])[0]
    assert not result.successful   # read only


def test_shape_publisher_section_of_the_yaml_agrees_with_its_table():
    from trunk_kinematics import default_config_path
    from trunk_kinematics.shape_publisher_node import SHAPE_PUBLISHER_PARAMETERS
    import yaml
    with open(default_config_path(), 'r', encoding='utf-8') as f:
        doc = yaml.safe_load(f)
    section = (doc.get('shape_publisher') or {}).get('ros__parameters') or {}
    SHAPE_PUBLISHER_PARAMETERS.resolve(section)   # raises ParamError naming a bad one
