"""The controller node in-process on simulated time: estimates in, commands out."""

from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
import numpy as np
from numpy.testing import assert_allclose, assert_array_equal
import pytest
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trunk_controller import SetpointController
from trunk_controller.controller import CONTROLLER_PARAMETERS
from trunk_controller.controller_node import ControllerNode
from trunk_kinematics import load_parameters, quaternion_from_matrix
from trunk_kinematics.ros_interface import (LATCHED_QOS, make_joint_state, pose_stamped,
                                            RELIABLE_QOS, sphere_markers)
from trunk_kinematics.testing import RosHarness
from visualization_msgs.msg import MarkerArray

T0_NS = 100 * 10 ** 9


def _stamp(ns: int) -> TimeMsg:
    return TimeMsg(sec=ns // 10 ** 9, nanosec=ns % 10 ** 9)


def _ns(stamp: TimeMsg) -> int:
    return stamp.sec * 10 ** 9 + stamp.nanosec


class Loop:
    """A node on simulated time, and a probe that drives its clock and inputs."""

    def __init__(self, ros: RosHarness, **overrides) -> None:
        params = dict(load_parameters())
        params.update({'use_sim_time': True, 'input_timeout': 0.1,
                       'watchdog_period': 0.02})
        params.update(overrides)
        self.ros = ros
        self.node = ros.add(ControllerNode(
            context=ros.context,
            parameter_overrides=[Parameter(k, value=v) for k, v in params.items()]))
        self.probe = ros.node('probe')
        self.commands, self.groups, self.diags = [], [], []
        self.probe.create_subscription(JointState, 'trunk/velocity_command',
                                       self.commands.append, RELIABLE_QOS)
        self.probe.create_subscription(Float64MultiArray, 'velocity_controller/commands',
                                       self.groups.append, RELIABLE_QOS)
        self.probe.create_subscription(DiagnosticArray, '/diagnostics', self.diags.append,
                                       RELIABLE_QOS)
        self.clock_pub = self.probe.create_publisher(Clock, '/clock', RELIABLE_QOS)
        self.estimate_pub = self.probe.create_publisher(JointState, 'trunk/joint_states',
                                                        RELIABLE_QOS)
        self.goal_pub = self.probe.create_publisher(PoseStamped, 'trunk/goal_pose',
                                                    LATCHED_QOS)
        for pub in (self.clock_pub, self.estimate_pub, self.goal_pub):
            assert ros.wait_for_subscribers(pub)
        assert ros.spin_until(lambda: self.node.command_pub.get_subscription_count() >= 1)
        self.now_ns = 0
        self.names = self.node.model.joint_names()

    def set_clock(self, ns: int) -> None:
        """Publish /clock and spin until the node's clock shows it (also going back)."""
        self.now_ns = ns
        self.clock_pub.publish(Clock(clock=_stamp(ns)))
        # exactly: the estimates are taken in a thread of their own, so one sent next
        # must not meet the clock before this /clock
        assert self.ros.spin_until(
            lambda: self.node.get_clock().now().nanoseconds == ns, timeout=5.0)

    def start(self) -> None:
        """Set the clock to T0 and wait for the watchdog's zeros (no estimate yet)."""
        self.set_clock(T0_NS)
        assert self.ros.spin_until(lambda: self.node.watchdog_commands >= 1, timeout=5.0)
        assert all(np.all(np.asarray(c.velocity) == 0.0) for c in self.commands)

    def start_with_goal(self, seed: int) -> np.ndarray:
        """
        Start the clock, send the goal of a random shape, return another shape's q.

        q is ``sample_q(default_rng(seed), 0.6)``, the goal the tip of the shape of
        ``seed + 1``.
        """
        model = self.node.model
        q = model.sample_q(np.random.default_rng(seed), bend=0.6)
        self.start()
        self.send_goal(model.tip_frame(model.sample_q(np.random.default_rng(seed + 1),
                                                      bend=0.6)))
        return q

    def send_goal(self, T: np.ndarray) -> None:
        """Publish a goal frame and wait until the node has it."""
        self.goal_pub.publish(pose_stamped(T, _stamp(self.now_ns)))
        assert self.ros.spin_until(lambda: self.node.goal is not None, timeout=5.0)

    def send_estimate(self, q: np.ndarray, stamp_ns: int) -> JointState:
        """Publish one estimate and return the command answering it."""
        if stamp_ns >= self.now_ns:
            # 1 ms later by the clock, as after an image's processing: the watchdog's
            # zeros carry the clock's now, so they never share an estimate's stamp
            self.set_clock(stamp_ns + 10 ** 6)
        before = len(self.answers(stamp_ns))
        self.estimate_pub.publish(make_joint_state(self.names, _stamp(stamp_ns), position=q))
        assert self.ros.spin_until(lambda: len(self.answers(stamp_ns)) > before, timeout=5.0)
        return self.answers(stamp_ns)[-1]

    def answers(self, stamp_ns: int) -> list:
        """Return the commands stamped ``stamp_ns``."""
        return [c for c in self.commands if _ns(c.header.stamp) == stamp_ns]


@pytest.fixture
def ros():
    with RosHarness() as harness:
        yield harness


def _core(node: ControllerNode) -> SetpointController:
    """Return a fresh core of the node's configuration (the same law, no history)."""
    return SetpointController.from_config(node.model, node.controller.config,
                                          node.config.body_radius)


def test_one_command_per_estimate_with_its_stamp(ros):
    loop = Loop(ros, publish_group_command=True)
    model = loop.node.model
    rng = np.random.default_rng(3)
    q_goal = model.sample_q(rng, bend=0.6)
    loop.start()
    # no goal yet: zero, still one per estimate
    q = model.sample_q(rng, bend=0.6)
    cmd = loop.send_estimate(q, T0_NS)
    assert_array_equal(cmd.velocity, np.zeros(model.n_joints))
    assert list(cmd.name) == model.joint_names()
    watchdog = loop.node.watchdog_commands   # zeros before any estimate came
    loop.send_goal(model.tip_frame(q_goal))
    core = _core(loop.node)
    p_d = model.task_pose(q_goal)
    assert_allclose(loop.node.goal, p_d, atol=1e-9)
    stamps = []
    for k in range(1, 11):
        ns = T0_NS + k * 10 ** 7
        loop.set_clock(ns)
        cmd = loop.send_estimate(q, ns)
        stamps.append(ns)
        expected = core.velocity(q, p_d)
        assert_allclose(cmd.velocity, expected, rtol=1e-6, atol=1e-9)
        assert np.linalg.norm(expected) > 1e-3
        q = q + 0.01 * np.asarray(cmd.velocity)
    ros.spin_for(0.1)
    # exactly one command per estimate, each with the estimate's stamp; no watchdog
    for ns in stamps:
        assert len(loop.answers(ns)) == 1
    assert loop.node.watchdog_commands == watchdog
    assert len(loop.commands) == 11 + watchdog
    assert ros.spin_until(lambda: len(loop.groups) >= 11, timeout=5.0)
    assert_allclose(loop.groups[-1].data, loop.commands[-1].velocity)


def test_watchdog_zeroes_within_input_timeout_and_the_loop_resumes(ros):
    loop = Loop(ros)
    model = loop.node.model
    q = loop.start_with_goal(seed=4)
    step = 10 ** 7  # 10 ms of sim time
    for k in range(5):
        cmd = loop.send_estimate(q, T0_NS + k * step)
        assert np.any(np.asarray(cmd.velocity) != 0.0)
        loop.set_clock(T0_NS + (k + 1) * step)
    last_ns = T0_NS + 4 * step
    watchdog = loop.node.watchdog_commands   # zeros before any estimate came
    # estimates stop; sim time goes on in 5 ms steps
    t = loop.now_ns
    while loop.node.watchdog_commands == watchdog and t < last_ns + 10 ** 9:
        t += 5 * 10 ** 6
        loop.set_clock(t)
        ros.spin_for(0.02)
    assert loop.node.watchdog_commands > watchdog
    first = next(c for c in loop.commands if _ns(c.header.stamp) > last_ns)
    assert_array_equal(first.velocity, np.zeros(model.n_joints))
    # zeroed after input_timeout has passed, and no later than one watchdog period on
    waited = (_ns(first.header.stamp) - last_ns) * 1e-9
    assert 0.1 < waited <= 0.1 + 0.02 + 0.005 + 1e-9
    # it keeps publishing zeros while the estimates are missing
    count = loop.node.watchdog_commands
    for _ in range(10):
        t += 5 * 10 ** 6
        loop.set_clock(t)
    assert ros.spin_until(lambda: loop.node.watchdog_commands >= count + 2, timeout=5.0)
    assert all(np.all(np.asarray(c.velocity) == 0.0) for c in loop.commands
               if _ns(c.header.stamp) > last_ns)
    # a stale estimate (stamped before now - input_timeout) counts as none
    cmd = loop.send_estimate(q, t - 2 * 10 ** 8)
    assert_array_equal(cmd.velocity, np.zeros(model.n_joints))
    assert loop.node.estimate_drops.counts.get('stale stamp') == 1
    # estimates return: commands again, watchdog quiet
    cmd = loop.send_estimate(q, t)
    assert np.any(np.asarray(cmd.velocity) != 0.0)
    count = loop.node.watchdog_commands
    for k in range(1, 6):
        loop.set_clock(t + k * step)
        loop.send_estimate(q, t + k * step)
    ros.spin_for(0.05)
    assert loop.node.watchdog_commands == count


def test_bad_input_gives_zero_commands_and_bad_goals_are_refused(ros):
    loop = Loop(ros)
    model = loop.node.model
    loop.start()
    loop.send_goal(model.tip_frame(model.sample_q(np.random.default_rng(6), bend=0.6)))
    good = loop.node.goal.copy()
    q = model.sample_q(np.random.default_rng(7), bend=0.6)
    bad_q = q.copy()
    bad_q[2] = np.nan
    cmd = loop.send_estimate(bad_q, T0_NS)
    assert_array_equal(cmd.velocity, np.zeros(model.n_joints))
    assert loop.node.estimate_drops.counts == {'non-finite value': 1}
    # a zero quaternion, a NaN position, another frame: refused, the goal stays
    zero_q = pose_stamped(np.eye(4), _stamp(T0_NS))
    zero_q.pose.orientation.w = 0.0
    nan_p = pose_stamped(np.eye(4), _stamp(T0_NS))
    nan_p.pose.position.x = float('nan')
    other = pose_stamped(np.eye(4), _stamp(T0_NS), frame_id='trunk_camera_optical')
    for k, msg in enumerate((zero_q, nan_p, other)):   # depth 1: one at a time
        loop.goal_pub.publish(msg)
        assert ros.spin_until(lambda: loop.node.goal_drops.total == k + 1, timeout=5.0)
    assert_array_equal(loop.node.goal, good)
    assert set(loop.node.goal_drops.counts) == {
        'zero quaternion', 'non-finite value',
        "frame 'trunk_camera_optical' is not trunk_base"}
    # diagnostics carry the status and the figures
    assert ros.spin_until(lambda: loop.diags, timeout=5.0) or loop.set_clock(T0_NS + 10 ** 9)
    assert ros.spin_until(lambda: loop.diags, timeout=5.0)
    keys = {kv.key for kv in loop.diags[-1].status[0].values}
    assert {'status', 'error_norm', 'condition_number', 'min_clearance'} <= keys


def test_parameters_are_validated_on_set(ros):
    loop = Loop(ros)
    node = loop.node
    refused = [
        ('beta', [1.0, 1.0, 0.0, 1.0, 1.0], 'beta'),
        ('beta', [1.0, 2.0], 'beta'),
        ('gamma', -0.5, 'gamma'),
        ('subtask', 'sideways', 'subtask'),
        ('velocity_limits', [2.0, -1.0], 'velocity_limits'),
        ('bend_margin', 1.5, 'bend_margin'),
        ('singular_threshold', 0.0, 'singular_threshold'),
        ('q_r', [0.0, 0.0], 'q_r'),
        ('input_timeout', 0.0, 'input_timeout'),
    ]
    before = node.controller.config
    for name, value, reason in refused:
        result = node.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful, name
        assert reason in result.reason
        assert node.controller.config == before
    # a good change is taken, and the controller follows it
    result = node.set_parameters([Parameter('beta', value=[2.0, 3.0, 2.0, 4.0, 2.5]),
                                  Parameter('input_timeout', value=0.25)])
    assert all(r.successful for r in result)
    assert node.controller.lam == 2.0 and node.input_timeout == 0.25
    # the shared robot description is read only
    result = node.set_parameters([Parameter('section_lengths', value=[0.3] * 4)])[0]
    assert not result.successful


def test_goal_pose_orientation_maps_to_tangent_angles(ros):
    loop = Loop(ros)
    model = loop.node.model
    q = model.sample_q(np.random.default_rng(8), bend=0.6)
    T = model.tip_frame(q)
    loop.start()
    msg = pose_stamped(T, _stamp(T0_NS), frame_id='')
    x, y, z, w = quaternion_from_matrix(T[:3, :3])
    msg.pose.orientation.x, msg.pose.orientation.y = -2 * x, -2 * y   # scaled, negated
    msg.pose.orientation.z, msg.pose.orientation.w = -2 * z, -2 * w
    loop.goal_pub.publish(msg)
    assert ros.spin_until(lambda: loop.node.goal is not None, timeout=5.0)
    assert_allclose(loop.node.goal, model.task_pose(q), atol=1e-9)


def test_obstacles_reach_the_controller(ros):
    loop = Loop(ros)
    model = loop.node.model
    pub = loop.probe.create_publisher(MarkerArray, 'trunk/obstacles', LATCHED_QOS)
    assert ros.wait_for_subscribers(pub)
    loop.start()
    q = model.sample_q(np.random.default_rng(9), bend=0.6)
    loop.send_goal(model.tip_frame(model.sample_q(np.random.default_rng(10), bend=0.6)))
    point = model.backbone(q, 5)[10]
    obstacles = [(point + np.array([0.0, 0.0, 0.09]), 0.04), (np.array([1.0, 1.0, 1.0]), 0.1)]
    pub.publish(sphere_markers(obstacles, _stamp(T0_NS), replace=True))
    assert ros.spin_until(lambda: len(loop.node.obstacles) == 2, timeout=5.0)
    cmd = loop.send_estimate(q, T0_NS + 10 ** 7)
    core = _core(loop.node)
    out = core.compute(q, loop.node.goal, loop.node.obstacles)
    assert_allclose(cmd.velocity, out.qdot, rtol=1e-6, atol=1e-9)
    assert out.min_clearance < 0.05   # the near sphere is in the penalty's zone
    assert np.linalg.norm(out.qdot - core.compute(q, loop.node.goal).qdot) > 1e-3
    assert loop.node.last.min_clearance == pytest.approx(out.min_clearance)
    # markers in another frame are refused as a whole; the set stays
    pub.publish(sphere_markers(obstacles[:1], _stamp(T0_NS), frame_id='trunk_camera_optical'))
    assert ros.spin_until(lambda: loop.node.obstacle_drops.total == 1, timeout=5.0)
    assert len(loop.node.obstacles) == 2


# ------------------------------------------------------------------ hostile input
def _sane(loop) -> None:
    """Check that every command so far is finite and within the velocity limits."""
    limits = loop.node.controller.velocity_limits
    for c in loop.commands:
        v = np.asarray(c.velocity)
        assert np.all(np.isfinite(v)) and np.all(np.abs(v) <= limits)


def _stamp_after(loop, kind: str) -> TimeMsg:
    if kind == 'negative':
        return TimeMsg(sec=-1, nanosec=0)
    if kind == '2038':
        return TimeMsg(sec=2147483647, nanosec=0)
    if kind == 'nanosec':
        return TimeMsg(sec=loop.now_ns // 10 ** 9, nanosec=4294967295)
    return _stamp(loop.now_ns + 60 * 10 ** 9)   # now + 60 s


@pytest.mark.parametrize('kind', ['negative', '2038', 'now+60s', 'nanosec'])
def test_one_bad_stamp_neither_kills_nor_silences_the_watchdog(ros, kind):
    loop = Loop(ros)
    model = loop.node.model
    q = loop.start_with_goal(seed=40)
    step = 10 ** 7
    for k in range(3):
        loop.send_estimate(q, T0_NS + k * step)
    received_ns = loop.now_ns   # the clock when the last good estimate came
    before = len(loop.commands)
    loop.estimate_pub.publish(make_joint_state(loop.names, _stamp_after(loop, kind),
                                               position=q))
    assert ros.spin_until(lambda: loop.node.received == 4, timeout=5.0)
    assert ros.spin_until(lambda: len(loop.commands) > before, timeout=5.0)
    answer = loop.commands[before]
    assert_array_equal(answer.velocity, np.zeros(model.n_joints))
    assert loop.node.estimate_drops.total == 1
    assert _ns(answer.header.stamp) >= 0 and answer.header.stamp.nanosec < 10 ** 9
    # input stops: the watchdog zeroes within input_timeout plus one period (by the clock)
    watchdog = loop.node.watchdog_commands
    t = loop.now_ns
    while loop.node.watchdog_commands == watchdog and t < received_ns + 10 ** 9:
        t += 5 * 10 ** 6
        loop.set_clock(t)
        ros.spin_for(0.02)
    assert loop.node.watchdog_commands > watchdog
    first = loop.commands[-(loop.node.watchdog_commands - watchdog)]
    waited = (_ns(first.header.stamp) - received_ns) * 1e-9
    assert 0.1 < waited <= 0.1 + 0.02 + 0.005 + 1e-9
    _sane(loop)


def test_estimates_going_back_in_time_are_refused(ros):
    loop = Loop(ros)
    model = loop.node.model
    q = loop.start_with_goal(seed=42)
    loop.send_estimate(q, T0_NS + 3 * 10 ** 7)
    cmd = loop.send_estimate(q, T0_NS + 2 * 10 ** 7)   # 10 ms earlier than the last
    assert_array_equal(cmd.velocity, np.zeros(model.n_joints))
    assert loop.node.estimate_drops.counts == {'stamp before the previous estimate': 1}
    cmd = loop.send_estimate(q, T0_NS + 4 * 10 ** 7)
    assert np.any(np.asarray(cmd.velocity) != 0.0)


def test_time_held_for_stale_input_is_not_a_stall_of_the_goal(ros):
    loop = Loop(ros, stall_time=0.5)
    q = loop.start_with_goal(seed=42)
    loop.send_estimate(q, T0_NS + 10 ** 7)
    assert loop.node.last.status.name != 'GOAL_UNREACHABLE'
    # no estimate for 1 s (twice stall_time): the watchdog holds the robot
    watchdog = loop.node.watchdog_commands
    t = loop.now_ns
    while t < T0_NS + 11 * 10 ** 8:
        t += 5 * 10 ** 7
        loop.set_clock(t)
        ros.spin_for(0.02)
    assert loop.node.watchdog_commands > watchdog
    # estimates come back with the same q: the stall window starts again here
    loop.send_estimate(q, loop.now_ns)
    assert loop.node.last.status.name != 'GOAL_UNREACHABLE'
    # ... and a real stall, the error not falling while commanded, is still found
    statuses = []
    for _ in range(14):
        loop.send_estimate(q, loop.now_ns + 5 * 10 ** 7)
        statuses.append(loop.node.last.status.name)
    assert statuses[0] != 'GOAL_UNREACHABLE' and statuses[-1] == 'GOAL_UNREACHABLE'


def test_a_clock_that_goes_back_starts_the_stamps_again(ros):
    loop = Loop(ros)
    model = loop.node.model
    q = loop.start_with_goal(seed=42)
    assert np.any(np.asarray(loop.send_estimate(q, T0_NS + 3 * 10 ** 7).velocity) != 0.0)
    # the simulation restarts: its clock and the estimates' stamps begin again at 1 s
    loop.set_clock(10 ** 9)
    cmd = loop.send_estimate(q, 10 ** 9 + 10 ** 7)
    assert loop.node.estimate_drops.counts == {}
    assert loop.node.clock_restarts == 1
    assert np.any(np.asarray(cmd.velocity) != 0.0)
    # within the new run of the clock, going back is refused as before
    loop.send_estimate(q, 10 ** 9 + 3 * 10 ** 7)
    cmd = loop.send_estimate(q, 10 ** 9 + 2 * 10 ** 7)
    assert_array_equal(cmd.velocity, np.zeros(model.n_joints))
    assert loop.node.estimate_drops.counts == {'stamp before the previous estimate': 1}


class _Lines:
    """A logger stand-in that keeps the lines (and passes them on)."""

    def __init__(self, logger) -> None:
        self.logger, self.info_lines = logger, []

    def info(self, text, **kwargs):
        self.info_lines.append(text)
        return self.logger.info(text, **kwargs)

    def __getattr__(self, name):
        return getattr(self.logger, name)


def test_hostile_goals_are_refused_and_a_flood_is_throttled(ros):
    loop = Loop(ros)
    node = loop.node
    lines = _Lines(node.get_logger())
    node._logger = lines   # rclpy's Node.get_logger() returns this attribute
    loop.start()
    huge = pose_stamped(np.eye(4), _stamp(T0_NS))
    huge.pose.position.z = 0.5
    huge.pose.orientation.x, huge.pose.orientation.w = 1e200, 0.0
    loop.goal_pub.publish(huge)
    assert ros.spin_until(lambda: node.goal is not None, timeout=5.0)
    assert np.all(np.isfinite(node.goal))
    assert_allclose(node.goal[3:], [0.0, np.pi], atol=1e-12)   # z axis turned down
    far = pose_stamped(np.eye(4), _stamp(T0_NS))
    far.pose.position.x = 1e6
    loop.goal_pub.publish(far)
    assert ros.spin_until(lambda: node.goal_drops.total == 1, timeout=5.0)
    assert node.goal_drops.counts == {'position beyond goal_max_distance': 1}
    # a flood of 30 different goals: each taken and counted, far fewer lines
    for k in range(30):
        T = np.eye(4)
        T[:3, 3] = [0.01 * k, 0.0, 0.6]
        loop.goal_pub.publish(pose_stamped(T, _stamp(T0_NS)))
        assert ros.spin_until(lambda: node.goals == 2 + k, timeout=5.0)
    assert node.goals == 31
    assert len(lines.info_lines) <= 3, lines.info_lines
    q = node.model.sample_q(np.random.default_rng(44), bend=0.6)
    loop.send_estimate(q, T0_NS + 10 ** 7)
    _sane(loop)


def test_hostile_obstacles_are_capped_refused_and_counted(ros):
    loop = Loop(ros, max_obstacles=16)
    node = loop.node
    pub = loop.probe.create_publisher(MarkerArray, 'trunk/obstacles', LATCHED_QOS)
    assert ros.wait_for_subscribers(pub)
    loop.start()
    loop.send_goal(node.model.tip_frame(node.model.sample_q(np.random.default_rng(45),
                                                            bend=0.6)))
    many = [(np.array([0.5, 0.5, 0.001 * k]), 0.02) for k in range(1000)]
    pub.publish(sphere_markers(many, _stamp(T0_NS), replace=True))
    assert ros.spin_until(lambda: len(node.obstacles) == 16, timeout=10.0)
    assert node.obstacle_drops.counts == {'beyond max_obstacles': 984}
    hostile = [(np.array([0.0, 1e6, 0.0]), 0.1), (np.array([0.2, 0.0, 0.3]), 1e6),
               (np.array([np.nan, 0.0, 0.3]), 0.1), (np.array([0.3, 0.3, 0.3]), 0.05)]
    pub.publish(sphere_markers(hostile, _stamp(T0_NS), replace=True))
    assert ros.spin_until(lambda: len(node.obstacles) == 1, timeout=5.0)
    assert_allclose(node.obstacles[0][0], [0.3, 0.3, 0.3])
    assert node.obstacle_drops.counts['beyond obstacle_max_distance'] == 2
    assert node.obstacle_drops.counts['not a finite ADD SPHERE'] == 1
    q = node.model.sample_q(np.random.default_rng(46), bend=0.6)
    cmd = loop.send_estimate(q, T0_NS + 10 ** 7)
    assert np.any(np.asarray(cmd.velocity) != 0.0)
    _sane(loop)
    loop.diags.clear()
    loop.set_clock(T0_NS + 2 * 10 ** 9)   # the diagnostics period passes on the node clock
    assert ros.spin_until(lambda: loop.diags, timeout=5.0)
    keys = {kv.key: kv.value for kv in loop.diags[-1].status[0].values}
    assert keys['obstacle markers dropped'] == str(node.obstacle_drops.total)


def test_a_change_is_applied_after_set_and_keeps_the_stall_history(ros):
    loop = Loop(ros)
    node = loop.node
    model = node.model
    q = model.sample_q(np.random.default_rng(47), bend=0.6)
    loop.start()
    loop.send_goal(model.tip_frame(model.sample_q(np.random.default_rng(48), bend=0.6)))
    for k in range(3):
        loop.send_estimate(q, T0_NS + k * 10 ** 7)
    core = node.controller
    history = (core._goal.copy(), core._ref_time, core._ref_norm)
    assert node.set_parameters([Parameter('gamma', value=1), Parameter('beta', value=[3.0]),
                                Parameter('future_tolerance', value=0.2)])[0].successful
    assert node.controller is core and core.gamma == 1.0 and core.lam == 3.0
    assert node.future_tolerance == 0.2
    assert_array_equal(core._goal, history[0])
    assert (core._ref_time, core._ref_norm) == history[1:]
    for name, value in (('gamma', 'big'), ('gamma', float('nan')), ('beta', 2.0),
                        ('max_obstacles', 1.5), ('bend_margin', 2.0)):
        result = node.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful and name in result.reason, (name, result.reason)
    assert core.gamma == 1.0 and core.lam == 3.0 and node.controller is core


def test_bad_or_unknown_start_values_stop_the_node_naming_them(ros):
    from trunk_kinematics.params import ParamError
    base = [Parameter(k, value=v) for k, v in load_parameters().items()]
    for name, value, reason in (('betta', [1.0], 'unknown'), ('gamma', 'big', 'number'),
                                ('beta', 2.0, 'scalar'), ('q_r', [0.0] * 3, '8 entries'),
                                ('diagnostics_period', 0.0, 'diagnostics_period')):
        with pytest.raises(ParamError) as err:
            ControllerNode(context=ros.context,
                           parameter_overrides=base + [Parameter(name, value=value)])
        assert err.value.name == name and reason in str(err.value), str(err.value)
    # no controller section at all (an empty file): the table's values
    node = ros.add(ControllerNode(context=ros.context, parameter_overrides=base +
                                  [Parameter('gamma', value=1)]))
    assert node.controller.lam == 2.0
    assert node.controller.singular_threshold == \
        CONTROLLER_PARAMETERS['singular_threshold'].default
    assert node.controller.gamma == 1.0
    assert list(node.get_parameter('q_r').value) == [0.0] * 8


def test_before_the_clock_starts_an_estimate_is_judged_by_its_receipt(ros):
    # use_sim_time before the first /clock: the node clock reads 0 and cannot tell
    # whether a stamp lies in the future; the estimate is answered, not refused
    loop = Loop(ros)
    node = loop.node
    assert node.get_clock().now().nanoseconds == 0
    model = node.model
    loop.send_goal(model.tip_frame(model.sample_q(np.random.default_rng(49), bend=0.6)))
    q = model.sample_q(np.random.default_rng(50), bend=0.6)
    loop.estimate_pub.publish(make_joint_state(loop.names, _stamp(T0_NS), position=q))
    assert ros.spin_until(lambda: loop.answers(T0_NS), timeout=5.0)
    assert np.any(np.asarray(loop.answers(T0_NS)[0].velocity) != 0.0)
    assert node.estimate_drops.total == 0


def test_timer_mode_answers_the_newest_estimate_on_each_tick(ros):
    loop = Loop(ros, command_mode='timer', command_rate=100.0)
    model = loop.node.model
    rng = np.random.default_rng(8)
    loop.start()
    loop.send_goal(model.tip_frame(model.sample_q(rng, bend=0.6)))
    q = model.sample_q(rng, bend=0.6)
    loop.set_clock(T0_NS + 10 ** 6)
    stamps = [T0_NS + k * 10 ** 5 for k in range(1, 4)]     # three estimates in one tick
    for ns in stamps:
        loop.estimate_pub.publish(make_joint_state(loop.names, _stamp(ns), position=q))
    assert ros.spin_until(lambda: loop.node.received == 3, timeout=5.0)
    assert all(not loop.answers(ns) for ns in stamps)       # nothing until the tick
    loop.set_clock(T0_NS + 2 * 10 ** 7)
    assert ros.spin_until(lambda: loop.answers(stamps[-1]), timeout=5.0)
    ros.spin_for(0.1)
    assert [len(loop.answers(ns)) for ns in stamps] == [0, 0, 1]
    assert loop.node.skipped == 2
    expected = _core(loop.node).velocity(q, loop.node.goal)
    assert_allclose(loop.answers(stamps[-1])[0].velocity, expected, rtol=1e-6, atol=1e-9)
