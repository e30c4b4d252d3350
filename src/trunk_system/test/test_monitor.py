"""LoopMonitor: the watched topics are taken in batches and timed by their receipt."""

import math

import numpy as np
import pytest
from sensor_msgs.msg import CameraInfo, JointState
from trunk_kinematics import default_config_path, RobotConfig, testing
from trunk_kinematics.ros_interface import RELIABLE_QOS, SENSOR_QOS
from trunk_system.monitor import LoopMonitor


def _stamped(msg, k: int):
    msg.header.stamp.sec, msg.header.stamp.nanosec = 100 + k, 1000 * k
    return msg


def _joint_state(names, k: int, field: str, value: float) -> JointState:
    msg = _stamped(JointState(), k)
    msg.name = list(names)
    setattr(msg, field, [value] * len(names))
    return msg


def _frames_estimates_commands(light: bool):
    """Publish 6 frames, estimates of 4 and commands of 3; return the monitor's view."""
    cfg = RobotConfig.from_yaml(default_config_path())
    model = cfg.model()
    with testing.RosHarness(testing.test_domain_id('monitor' + str(light))) as ros:
        monitor = LoopMonitor(cfg, model.task_pose(np.zeros(model.n_joints)), light=light,
                              context=ros.context)
        try:
            ros.add(monitor)
            pub = ros.node('publisher')
            info = pub.create_publisher(CameraInfo, f'{cfg.camera_names[0]}/camera_info',
                                        SENSOR_QOS)
            est = pub.create_publisher(JointState, 'trunk/joint_states', RELIABLE_QOS)
            cmd = pub.create_publisher(JointState, 'trunk/velocity_command', RELIABLE_QOS)
            truth = pub.create_publisher(JointState, 'trunk/joint_states_true', RELIABLE_QOS)
            names = monitor.names
            watched = (info, est, cmd) if light else (info, est, cmd, truth)
            # every subscription of the monitor's (polled) node matched
            assert ros.spin_until(
                lambda: min(p.get_subscription_count() for p in watched) > 0, 10.0)
            for k in range(6):
                info.publish(_stamped(CameraInfo(), k))
                if k < 4:
                    est.publish(_joint_state(names, k, 'position', 0.1 * k))
                if k < 3:
                    cmd.publish(_joint_state(names, k, 'velocity', 0.01))
                truth.publish(_joint_state(names, k, 'position', 0.0))
                ros.spin_once(0.005)
            assert ros.spin_until(lambda: monitor.counts()['commands'] == 3
                                  and monitor.counts()['images'] == 6, 10.0)
            stats = monitor.latency_stats()
            if light:
                # the true states are watched only from now on: none came so far
                assert monitor.true_error() is None
                assert ros.spin_until(lambda: truth.get_subscription_count() > 0, 10.0)
                truth.publish(_joint_state(names, 9, 'position', 0.0))
            assert ros.spin_until(lambda: monitor.true_error() is not None, 10.0)
            return stats, monitor.true_error(), monitor
        finally:
            monitor.destroy_node()


def test_the_light_monitor_counts_each_stage_of_every_frame():
    stats, err, monitor = _frames_estimates_commands(light=True)
    assert (stats['images'], stats['estimated'], stats['commanded']) == (6, 4, 3)
    # latencies from the middleware's times of receipt: one per commanded frame
    assert math.isfinite(stats['latency_ms_median'])
    assert math.isfinite(stats['image_to_estimate_ms_median'])
    assert monitor.estimate_times == pytest.approx([100 + k + 1e-6 * k for k in range(4)])
    assert err is not None and err[0] == pytest.approx(109.000009)
    assert not monitor._poller._thread.is_alive()


def test_the_full_monitor_decodes_estimates_commands_and_truth():
    stats, err, monitor = _frames_estimates_commands(light=False)
    assert (stats['images'], stats['estimated'], stats['commanded']) == (6, 4, 3)
    assert monitor.last_estimate is not None
    assert monitor.last_estimate == pytest.approx([0.3] * len(monitor.names))
    assert monitor.last_command == pytest.approx([0.01] * len(monitor.names))
    # the last true state's stamp (every one was watched from the start)
    assert err is not None and err[0] == pytest.approx(105.000005)
    assert len(monitor.truth) == 6


def test_converged_since_is_measured_to_the_last_state_it_looked_at():
    _, _, monitor = _frames_estimates_commands(light=False)
    # every true state is the goal's (q = 0): within tolerance from the first, at 100 s
    held = monitor.converged_since(1e-3, math.radians(0.5))
    assert monitor.judged_until == pytest.approx(105.000005)
    assert held == pytest.approx(monitor.judged_until - 100.0)
    # a state off the goal that comes later belongs to the next answer, and ends the hold
    monitor.truth.append((106.0, np.full(len(monitor.names), 0.5)))
    assert monitor.judged_until == pytest.approx(105.000005)
    assert monitor.converged_since(1e-3, math.radians(0.5)) is None
    assert monitor.judged_until == 106.0
