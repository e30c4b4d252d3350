"""The shape_publisher node in-process: JointState in, poses out; bad input survived."""

from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseArray, PoseStamped
import numpy as np
from numpy.testing import assert_allclose
import pytest
from rclpy.parameter import Parameter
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


def test_bad_robot_description_refuses_to_start(ros):
    overrides = _overrides() + [Parameter('section_lengths', value=[0.2, -0.1, 0.2, 0.2])]
    with pytest.raises(ValueError, match='parameter section_lengths: must lie in'):
        ShapePublisher(context=ros.context, parameter_overrides=overrides)
    overrides = _overrides() + [Parameter('section_lengths', value=[0.2, 0.2])]
    with pytest.raises(ValueError, match='parameter max_bend: must have 1 or 2 values, got 4'):
        ShapePublisher(context=ros.context, parameter_overrides=overrides)
