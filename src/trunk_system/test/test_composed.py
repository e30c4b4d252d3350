"""The shape estimator and the controller in one process (estimator_controller)."""

import os

from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped
import numpy as np
from numpy.testing import assert_array_equal
import pytest
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image, JointState
from trunk_kinematics import load_parameters, RobotConfig
from trunk_kinematics.params import ParamError
from trunk_kinematics.ros_camera import image_msg
from trunk_kinematics.ros_interface import (joint_state_vector, LATCHED_QOS, pose_stamped,
                                            RELIABLE_QOS, SENSOR_QOS)
from trunk_kinematics.testing import RosHarness
from trunk_sim.camera import CameraRig
from trunk_system.composed import make_nodes

Q = np.array([0.4, 1.2, -0.8, -1.5, 1.9, 1.8, -0.3, 1.2])   # bent, well seen by the cameras
GOAL_Q = np.array([0.3, 1.0, -0.6, -1.2, 1.6, 1.5, -0.2, 1.0])


def _overrides(**extra):
    params = load_parameters()
    params.update(extra)
    return [Parameter(k, value=v) for k, v in params.items()]


@pytest.fixture
def ros():
    with RosHarness() as harness:
        yield harness


def _ns(stamp) -> int:
    return stamp.sec * 10 ** 9 + stamp.nanosec


def test_estimates_go_to_the_controller_and_commands_to_the_filter_in_memory(ros):
    cfg = RobotConfig.from_parameters(load_parameters())
    model = cfg.model()
    # a controller parameter beside the estimator's: each node takes its own
    estimator, controller = (ros.add(n) for n in make_nodes(
        context=ros.context, parameter_overrides=_overrides(debug_period=0.0,
                                                            input_timeout=0.5)))
    assert controller.input_timeout == 0.5
    probe = ros.node('probe')
    estimates, commands = [], []
    probe.create_subscription(JointState, 'trunk/joint_states', estimates.append,
                              RELIABLE_QOS)
    probe.create_subscription(JointState, 'trunk/velocity_command', commands.append,
                              RELIABLE_QOS)
    images = {n: probe.create_publisher(Image, f'{n}/image_raw', SENSOR_QOS)
              for n in cfg.camera_names}
    goal = probe.create_publisher(PoseStamped, 'trunk/goal_pose', LATCHED_QOS)
    goal.publish(pose_stamped(model.tip_frame(GOAL_Q), Time()))
    assert ros.spin_until(lambda: controller.goal is not None, 10.0)
    assert ros.spin_until(lambda: all(p.get_subscription_count() >= 1
                                      for p in images.values()), 10.0)
    # the probe is the only reader of either topic: the two nodes do not subscribe to
    # each other's through the middleware
    assert ros.spin_until(lambda: estimator.joint_pub.get_subscription_count() == 1
                          and controller.command_pub.get_subscription_count() == 1, 10.0)
    ros.spin_for(0.5)
    assert estimator.joint_pub.get_subscription_count() == 1
    assert controller.command_pub.get_subscription_count() == 1

    rig = CameraRig.from_config(cfg, noise_sigma=1.0, seed=3)
    frames = rig.render_all(Q)
    sent = []
    for k in range(30):
        stamp = estimator.get_clock().now().to_msg()    # fresh by the controller's clock
        sent.append(_ns(stamp))
        n = len(estimates)
        for name, pub in images.items():
            pub.publish(image_msg(frames[name].image, stamp, name + '_optical'))
        # the first frame set goes to a cold start; later ones are tracked
        ros.spin_until(lambda: len(estimates) > n
                       or (k == 0 and estimator.counts['cold starts ok']), 10.0)
        ros.spin_until(lambda: {_ns(e.header.stamp) for e in estimates}
                       <= {_ns(c.header.stamp) for c in commands}, 5.0)
    assert estimator.counts['cold starts ok'] >= 1
    assert len(estimates) >= 10
    # one command per estimate, stamped with it, from the estimate handed over
    by_stamp = {_ns(c.header.stamp): c for c in commands}
    assert controller.received == estimator.counts['published'] == len(estimates)
    assert controller.estimate_drops.total == 0
    for msg in estimates:
        assert _ns(msg.header.stamp) in sent
        assert _ns(msg.header.stamp) in by_stamp
    moving = [by_stamp[_ns(m.header.stamp)] for m in estimates]
    assert all(np.linalg.norm(c.velocity) > 0 for c in moving), [c.velocity for c in moving]
    # and each such command is the filter's input, at its stamp
    # (it keeps those from its last correction on: the last one)
    assert estimator.command_drops.total == 0
    qdot, problem = joint_state_vector(moving[-1], model.joint_names(), 'velocity')
    assert problem is None
    t = _ns(moving[-1].header.stamp) * 1e-9
    # (the filter keeps stamps as float seconds: a few hundred ns at this epoch)
    kept = estimator.state_filter.commands
    at = [v for s, v in kept if abs(s - t) < 1e-6]
    assert len(at) == 1, (t, [s for s, _ in kept])
    assert_array_equal(at[0], qdot)


def test_a_bad_vector_handed_over_is_refused_as_a_message_would_be(ros):
    # the hand-overs skip the messages, not their checks: a non-finite or short q (or
    # q dot) is counted and answered with a zero, never raised into the other node
    estimator, controller = (ros.add(n) for n in make_nodes(
        context=ros.context, parameter_overrides=_overrides(debug_period=0.0)))
    got = []
    controller.command_listeners.append(lambda stamp, qdot: got.append(qdot))
    n = controller.model.n_joints
    stamp = controller.get_clock().now().to_msg()
    bad_q = np.full(n, 0.1)
    bad_q[3] = np.nan
    controller.take_estimate(stamp, bad_q)
    controller.take_estimate(stamp, np.zeros(n - 1))
    assert len(got) == 2 and not any(np.any(v) for v in got), got
    assert controller.last.status.name == 'HALTED_INVALID_INPUT'
    assert controller.estimate_drops.counts == {'non-finite value': 1,
                                                'wrong number of values': 1}
    kept = len(estimator.state_filter.commands)
    estimator.take_command(stamp, np.full(n, np.inf))
    estimator.take_command(stamp, np.zeros(n + 1))
    assert estimator.command_drops.counts == {'non-finite value': 1,
                                              'wrong number of values': 1}
    assert len(estimator.state_filter.commands) == kept


def test_a_name_neither_node_declares_is_refused(ros):
    with pytest.raises(ParamError, match='input_timeuot'):
        make_nodes(context=ros.context, parameter_overrides=_overrides(input_timeuot=0.5))
    with pytest.raises(ParamError, match='debug_perid'):
        make_nodes(context=ros.context, parameter_overrides=_overrides(debug_perid=0.0))


def test_the_real_set_as_one_process_gives_it_both_nodes_parameters(tmp_path):
    from trunk_kinematics import default_config_path
    from trunk_system.nodesets import build, main

    params = default_config_path()
    per_node = {'shape_estimator': {'debug_period': 0.0},
                'controller': {'command_mode': 'timer'}}
    two = build('real', params, {}, str(tmp_path / 'two'), node_parameters=per_node)
    assert list(two.children) == ['shape_estimator', 'controller']
    one = build('real', params, {'camera/image_raw': '/cam/image'}, str(tmp_path / 'one'),
                node_parameters=per_node, lockstep=True, one_process=True)
    assert list(one.children) == ['estimator_controller']
    command = one.children['estimator_controller'].command
    for arg in ('debug_period:=0.0', 'command_mode:=timer', 'use_sim_time:=true',
                'camera/image_raw:=/cam/image'):
        assert arg in command, command
    with pytest.raises(ValueError, match='real only'):
        build('estimator', params, {}, str(tmp_path / 'x'), one_process=True)
    with pytest.raises(SystemExit):
        main(['estimator', '--one-process'])


def test_cpu_affinity_pins_the_process_of_both_nodes(ros):
    from trunk_kinematics.affinity import pin_process

    original = os.sched_getaffinity(0)
    cpu = max(original)
    try:
        estimator, controller = make_nodes(
            context=ros.context, parameter_overrides=_overrides(cpu_affinity=[cpu]))
        ros.add(estimator)
        ros.add(controller)
        # the controller's watchdog, started after the estimator pinned the process
        assert os.sched_getaffinity(controller._watchdog.native_id) == {cpu}
        assert os.sched_getaffinity(estimator._worker.native_id) == {cpu}
    finally:
        pin_process(original)


def test_estimator_cpus_choices():
    from trunk_system.nodesets import estimator_cpus

    available = sorted(os.sched_getaffinity(0))
    assert estimator_cpus('none') == []
    assert estimator_cpus('auto') == (available[-1:] if len(available) >= 2 else [])
    assert estimator_cpus('3,1,3') == [1, 3]
    for bad in ('one', '1,,2', '-1', ''):
        with pytest.raises(ValueError, match='--estimator-cpus'):
            estimator_cpus(bad)
