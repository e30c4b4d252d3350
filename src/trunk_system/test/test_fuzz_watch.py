"""The fuzz campaign's watch: outputs taken raw in batches, every number checked."""

import math
import time

from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped
import numpy as np
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from trunk_kinematics import default_config_path, RobotConfig, testing
from trunk_kinematics.ros_interface import RELIABLE_QOS, shape_markers
from trunk_system.fuzz_nodes import raw_stamp, SENTINEL_FRAME, Watch
from visualization_msgs.msg import MarkerArray


def _markers(cfg, stamp: Time) -> MarkerArray:
    model = cfg.model()
    q = np.asarray(cfg.q_ref, dtype=float) + 0.2
    return shape_markers(model.frames(q), model.backbone(q, 10), stamp, cfg.markers,
                         cfg.body_radius)


def test_the_stamps_are_read_from_the_serialized_bytes():
    cfg = RobotConfig.from_yaml(default_config_path())
    raw = serialize_message(_markers(cfg, Time(sec=5, nanosec=7)))
    assert raw_stamp('trunk/markers', raw) == 5 + 7e-9
    assert math.isnan(raw_stamp('trunk/markers', serialize_message(MarkerArray())))
    pose = PoseStamped()
    pose.header.stamp = Time(sec=12, nanosec=500_000_000)
    assert raw_stamp('trunk/tip_pose', serialize_message(pose)) == 12.5


def test_the_watch_counts_bad_outputs_and_skips_the_fuzzed_topic_until_its_sentinel():
    cfg = RobotConfig.from_yaml(default_config_path())
    names = list(cfg.model().joint_names())
    limits = np.full(len(names), 0.5)
    with testing.RosHarness(testing.test_domain_id('fuzz watch')) as ros:
        watch = Watch(ros.domain_id, cfg, [], limits)
        try:
            pub = ros.node('outputs')
            cmd = pub.create_publisher(JointState, 'trunk/velocity_command', RELIABLE_QOS)
            est = pub.create_publisher(JointState, 'trunk/joint_states', RELIABLE_QOS)
            markers = pub.create_publisher(MarkerArray, 'trunk/markers', RELIABLE_QOS)
            assert ros.spin_until(lambda: min(p.get_subscription_count()
                                              for p in (cmd, est, markers)) > 0, 10.0)

            def command(k: int, value: float) -> JointState:
                msg = JointState(name=names, velocity=[value] * len(names))
                msg.header.stamp = Time(sec=100 + k)
                return msg

            t0 = time.monotonic()
            # a good command, a non-finite one, one over the limits
            for k, value in enumerate((0.1, math.nan, 0.9)):
                cmd.publish(command(k, value))
            good = _markers(cfg, Time(sec=200))
            bad = _markers(cfg, Time(sec=201))
            bad.markers[-1].scale.x = math.inf
            markers.publish(good)
            markers.publish(bad)
            # the fuzzed topic: its messages are not checked, its sentinel is seen
            with watch.lock:
                watch.fuzzing = 'trunk/joint_states'
            est.publish(JointState(name=names, position=[math.nan] * len(names)))
            sentinel = JointState()
            sentinel.header.frame_id = SENTINEL_FRAME
            est.publish(sentinel)
            assert watch.sentinel_seen.wait(10.0)
            assert ros.spin_until(lambda: watch.watched['trunk/markers'] == 2, 10.0)
            assert watch.wait_checked(30.0) == 0
            assert watch.bad['trunk/velocity_command'] == {'non-finite': 1, 'out of limit': 1}
            assert watch.bad['trunk/markers'] == {'non-finite': 1, 'out of limit': 0}
            assert watch.bad['trunk/joint_states'] == {'non-finite': 0, 'out of limit': 0}
            assert watch.watched['trunk/velocity_command'] == 3
            assert watch.watched['trunk/joint_states'] == 0
            # each event: (receipt on the monotonic clock, (stamp, the vector))
            events = watch.since('trunk/velocity_command', 0.0)
            assert [s for _, (s, _) in events] == [100.0, 101.0, 102.0]
            assert np.allclose(events[0][1][1], 0.1)
            # received after they were sent, by the middleware's clock made monotonic
            assert all(t0 - 0.05 < t < time.monotonic() for t, _ in events)
            assert [s for _, (s, _) in watch.since('trunk/markers', 0.0)] == [200.0, 201.0]
        finally:
            watch.close()
