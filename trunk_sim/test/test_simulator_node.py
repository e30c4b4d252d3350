"""The simulator node in-process: lockstep integration, watchdog, bad input, parameters."""

import time

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from numpy.testing import assert_allclose, assert_array_equal
import pytest
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, JointState
from trunk_kinematics import (diagnostic_names, load_parameters, one_camera_config_path,
                              RobotConfig)
from trunk_kinematics.ros_interface import (joint_state_vector, LATCHED_QOS, make_joint_state,
                                            RELIABLE_QOS, SENSOR_QOS, sphere_markers)
from trunk_kinematics.testing import RosHarness
from trunk_sim import CameraRig, TrunkCamera
from trunk_sim.simulator_node import TrunkSimulator
from visualization_msgs.msg import MarkerArray


ONE_CAMERA = one_camera_config_path()


def _overrides(path=ONE_CAMERA, **extra):
    """Return the parameters of a file (the first design's one camera by default)."""
    params = dict(load_parameters(path))
    params.update(extra)
    return [Parameter(k, value=v) for k, v in params.items()]


def _three_cameras(**extra):
    """Return the default file's parameters with three of its four cameras."""
    params = {k: v for k, v in load_parameters().items() if not k.startswith('cam3.')}
    params['camera_names'] = ['cam0', 'cam1', 'cam2']
    params.update(extra)
    return [Parameter(k, value=v) for k, v in params.items()]


@pytest.fixture
def ros():
    with RosHarness() as harness:
        yield harness


class Probe:
    """Stands in for estimator and controller: records frames, answers commands."""

    def __init__(self, ros, names):
        self.node = ros.node('probe')
        self.names = names
        self.truth, self.images, self.infos, self.clocks = [], [], [], []
        self.answer = None          # qdot to answer every frame with, or None
        self.answers_left = np.inf
        self.pub = self.node.create_publisher(JointState, 'trunk/velocity_command',
                                              RELIABLE_QOS)
        self.node.create_subscription(JointState, 'trunk/joint_states_true', self.on_truth,
                                      RELIABLE_QOS)
        self.node.create_subscription(Image, 'camera/image_raw', self.images.append,
                                      SENSOR_QOS)
        self.node.create_subscription(CameraInfo, 'camera/camera_info', self.infos.append,
                                      RELIABLE_QOS)
        self.node.create_subscription(Clock, '/clock', self.clocks.append, RELIABLE_QOS)

    def on_truth(self, msg):
        self.truth.append(msg)
        if self.answer is not None and self.answers_left > 0:
            self.answers_left -= 1
            self.pub.publish(make_joint_state(self.names, msg.header.stamp,
                                              velocity=self.answer))

    def q(self, i):
        return joint_state_vector(self.truth[i], self.names)[0]


def _ns(stamp):
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def test_lockstep_constant_command_advances_exactly(ros):
    node = ros.add(TrunkSimulator(context=ros.context, parameter_overrides=_overrides(
        clock_mode='lockstep', lockstep_timeout=0.5)))
    names = node.model.joint_names()
    probe = Probe(ros, names)
    qdot = np.linspace(-0.6, 0.8, node.model.n_joints)
    probe.answer = qdot
    assert ros.wait_for_subscribers(probe.pub)
    k = 40
    assert ros.spin_until(lambda: len(probe.truth) >= k + 3, timeout=30.0)
    assert ros.spin_until(lambda: len(probe.images) >= k + 3, timeout=5.0)
    # the probe answers every frame it sees, so from its first one on every step
    # integrates qdot over exactly dt
    dt = 1.0 / 955.0
    first = 0
    q_a = probe.q(first)
    assert_allclose(probe.q(first + k) - q_a, k * dt * qdot, rtol=0, atol=1e-12)
    truth_v = np.array(probe.truth[first + k].velocity)
    assert_allclose(truth_v, qdot, atol=1e-9)
    stamps = [_ns(m.header.stamp) for m in probe.truth[:k + 3]]
    assert_allclose(np.diff(stamps), dt * 1e9, atol=1.0)
    # image, camera_info and /clock carry the frame's sim time
    by_stamp = {_ns(m.header.stamp): m for m in probe.truth}
    for img in probe.images[:k]:
        assert _ns(img.header.stamp) in by_stamp
        assert img.encoding == 'mono8' and img.header.frame_id == 'trunk_camera_optical'
    assert {_ns(c.clock) for c in probe.clocks[:k]} <= set(by_stamp)
    assert {_ns(i.header.stamp) for i in probe.infos[:k]} <= set(by_stamp)
    # an image is the renderer's image of the true q, bit for bit (no noise by default)
    cfg = RobotConfig.from_yaml(ONE_CAMERA)
    camera = TrunkCamera.from_config(cfg)
    img = probe.images[first + k]
    q_img = joint_state_vector(by_stamp[_ns(img.header.stamp)], names)[0]
    pixels = np.frombuffer(bytes(img.data), np.uint8).reshape(img.height, img.width)
    assert_array_equal(pixels, camera.render(q_img))
    info = probe.infos[0]
    assert_allclose(np.reshape(info.k, (3, 3)), cfg.K)
    assert_allclose(np.reshape(info.p, (3, 4))[:, :3], cfg.K)
    assert_allclose(info.d, cfg.distortion)
    assert (info.width, info.height) == (cfg.image_width, cfg.image_height)
    assert node.drops.total == 0


def test_paused_lockstep_waits_and_resumes_on_the_grid(ros):
    # started paused, no frame comes until cleared; paused in the run, sim time stands
    # (the frame waiting is answered, not advanced) and resumes on the same grid
    node = ros.add(TrunkSimulator(context=ros.context, parameter_overrides=_overrides(
        clock_mode='lockstep', lockstep_timeout=0.05, paused=True)))
    probe = Probe(ros, node.model.joint_names())
    probe.answer = np.full(node.model.n_joints, 0.1)
    assert ros.wait_for_subscribers(probe.pub)
    ros.spin_for(0.5)                            # ten lockstep time-outs
    assert node.frame == 0 and probe.truth == []
    # a value that is not a bool is refused with the table's reason, and changes nothing
    result = node.set_parameters([Parameter('paused', value='no')])[0]
    assert not result.successful and 'paused' in result.reason, result.reason
    assert node.paused is True
    assert node.set_parameters([Parameter('paused', value=False)])[0].successful
    assert ros.spin_until(lambda: len(probe.truth) >= 10, timeout=10.0)
    assert node.set_parameters([Parameter('paused', value=True)])[0].successful
    ros.spin_for(0.1)                            # what was in flight lands
    frames, q = node.frame, node.robot.q.copy()
    timeouts = node.counts[diagnostic_names.SIM_LOCKSTEP_TIMEOUTS]
    ros.spin_for(0.5)
    assert node.frame == frames
    assert node.counts[diagnostic_names.SIM_LOCKSTEP_TIMEOUTS] == timeouts
    assert_array_equal(node.robot.q, q)
    assert node.set_parameters([Parameter('paused', value=False)])[0].successful
    assert ros.spin_until(lambda: len(probe.truth) >= frames + 10, timeout=10.0)
    # every frame once, on the grid of dt, across the pause
    stamps = [_ns(m.header.stamp) for m in probe.truth]
    assert_allclose(np.diff(stamps), 1e9 / 955.0, atol=1.0)


def test_paused_realtime_publishes_nothing_and_the_robot_stands(ros):
    node = ros.add(TrunkSimulator(context=ros.context, parameter_overrides=_overrides(
        frame_rate=200.0, command_timeout=100.0)))
    names = node.model.joint_names()
    probe = Probe(ros, names)
    assert ros.wait_for_subscribers(probe.pub)
    qdot = np.full(node.model.n_joints, 0.2)
    probe.pub.publish(make_joint_state(names, Time(), velocity=qdot))
    assert ros.spin_until(lambda: len(probe.images) >= 5, timeout=10.0)
    assert node.set_parameters([Parameter('paused', value=True)])[0].successful
    ros.spin_for(0.1)
    images, q = len(probe.images), node.robot.q.copy()
    ros.spin_for(0.5)                            # a hundred periods
    assert len(probe.images) == images
    assert_array_equal(node.robot.q, q)
    t0 = time.monotonic()
    assert node.set_parameters([Parameter('paused', value=False)])[0].successful
    assert ros.spin_until(lambda: len(probe.images) >= images + 5, timeout=10.0)
    # the pause is not integrated: the robot moved only for the time since it resumed
    moved = np.max(np.abs(node.robot.q - q))
    assert 0.0 < moved <= 0.2 * (time.monotonic() - t0) + 1e-9


def test_stale_command_stops_the_robot(ros):
    timeout = 0.02
    node = ros.add(TrunkSimulator(context=ros.context, parameter_overrides=_overrides(
        clock_mode='lockstep', lockstep_timeout=0.005, command_timeout=timeout)))
    probe = Probe(ros, node.model.joint_names())
    qdot = np.full(node.model.n_joints, 0.5)
    probe.answer, probe.answers_left = qdot, 1     # answer one frame, then go silent
    assert ros.wait_for_subscribers(probe.pub)
    assert ros.spin_until(lambda: len(probe.truth) >= 60, timeout=30.0)
    answered = next(i for i, m in enumerate(probe.truth)
                    if node.command_stamp == (m.header.stamp.sec, m.header.stamp.nanosec))
    dt = 1.0 / 955.0
    fresh = int(np.floor(timeout / dt + 1e-9)) + 1   # steps with age 0, dt, ... <= timeout
    last = probe.q(len(probe.truth) - 1)
    assert_allclose(last - probe.q(answered), fresh * dt * qdot, rtol=0, atol=1e-12)
    # the command's age counts from its arrival: the robot moves for `fresh` frames in a
    # row, then stands still. They start once the answer arrived, which on a loaded
    # machine can be after the answered frame's lockstep timeout (the frames that timed
    # out before it step with no command).
    moved = [i for i in range(len(probe.truth) - 1)
             if np.any(probe.q(i + 1) != probe.q(i))]
    assert moved and moved[0] >= answered
    assert moved == list(range(moved[0], moved[0] + fresh))
    assert_array_equal(probe.q(moved[-1] + 1), last)
    assert_array_equal(probe.truth[-1].velocity, np.zeros(node.model.n_joints))
    assert node.counts['frames with stale command'] > 0


@pytest.mark.parametrize('clock', [{'clock_mode': 'lockstep', 'lockstep_timeout': 0.005},
                                   {'clock_mode': 'realtime', 'frame_rate': 200.0}],
                         ids=['lockstep', 'realtime'])
def test_malformed_commands_are_dropped(ros, clock):
    # lockstep takes the commands in the executor, realtime in the frame thread
    node = ros.add(TrunkSimulator(context=ros.context, parameter_overrides=_overrides(
        **clock)))
    names = node.model.joint_names()
    probe = Probe(ros, names)
    assert ros.wait_for_subscribers(probe.pub)
    q0 = node.robot.q.copy()
    bad = [
        make_joint_state(names[:-1], Time(), velocity=np.ones(7)),
        make_joint_state(['x'] * 8, Time(), velocity=np.ones(8)),
        make_joint_state(names, Time(), velocity=[0, np.nan, 0, 0, 0, 0, 0, 0]),
        make_joint_state(names, Time(), velocity=[0, 0, 0, -np.inf, 0, 0, 0, 0]),
        make_joint_state(names, Time(), position=np.ones(8)),        # no velocity
    ]
    for msg in bad:
        probe.pub.publish(msg)
    assert ros.spin_until(lambda: node.drops.total == len(bad), timeout=10.0)
    assert node.drops.counts == {'wrong number of values': 2, 'wrong joint names': 1,
                                 'non-finite value': 2}
    assert_array_equal(node.robot.q, q0)
    assert node.counts['commands received'] == 0
    # still alive: a good command (names in another order) moves the robot
    qdot = np.arange(1.0, 9.0) * 0.1
    probe.pub.publish(make_joint_state(names[::-1], Time(), velocity=qdot[::-1]))
    assert ros.spin_until(lambda: node.counts['commands received'] == 1, timeout=5.0)
    assert_array_equal(node.command, qdot)
    assert ros.spin_until(lambda: not np.array_equal(node.robot.q, q0), timeout=5.0)


def test_obstacles_and_realtime_frames(ros):
    node = ros.add(TrunkSimulator(context=ros.context, parameter_overrides=_overrides(
        frame_rate=200.0)))
    probe = Probe(ros, node.model.joint_names())
    pub = probe.node.create_publisher(MarkerArray, 'trunk/obstacles', LATCHED_QOS)
    obstacles = [(np.array([0.2, 0.0, 0.5]), 0.05)]
    markers = sphere_markers(obstacles, Time())
    pub.publish(markers)
    assert ros.spin_until(lambda: len(node.obstacles) == 1 and len(probe.images) >= 5,
                          timeout=10.0)
    assert_allclose(node.obstacles[0][0], obstacles[0][0])
    assert node.obstacles[0][1] == pytest.approx(0.05)
    assert node.marker_drops.total == len(markers.markers) - 1   # line and plates refused
    img, info = probe.images[-1], probe.infos[-1]
    camera = node.rig['camera']
    assert (img.height, img.width, img.step) == (camera.height, camera.width, camera.width)
    assert ros.spin_until(lambda: any(i.header.stamp == img.header.stamp
                                      for i in probe.infos), timeout=2.0)
    assert info.distortion_model == 'plumb_bob' and info.header.frame_id == img.header.frame_id


def test_realtime_commands_are_taken_when_every_frame_is_late(ros):
    # realtime: the frame thread takes the commands while it waits for the next
    # period; a node too slow for its rate has no time to wait, and must take them all
    # the same (rendering made to take two periods here)
    node = ros.add(TrunkSimulator(context=ros.context, parameter_overrides=_overrides(
        frame_rate=500.0, command_timeout=1.0)))
    for cam in node.rig:
        def slow(*args, render=cam.render_scene, **kwargs):
            time.sleep(0.004)
            return render(*args, **kwargs)
        cam.render_scene = slow
    names = node.model.joint_names()
    probe = Probe(ros, names)
    assert ros.wait_for_subscribers(probe.pub)
    q0 = node.robot.q.copy()
    qdot = np.zeros(node.model.n_joints)
    qdot[1::2] = 0.5
    probe.pub.publish(make_joint_state(names, Time(), velocity=qdot))
    assert ros.spin_until(lambda: node.counts['commands received'] == 1, timeout=5.0)
    assert ros.spin_until(lambda: node.robot.q[1] - q0[1] > 0.02, timeout=5.0)
    assert node.counts[diagnostic_names.SIM_FRAMES_MISSED] > 0      # the frames were late


def test_cpu_affinity_pins_the_simulator_s_process_and_refuses_cpus_not_there(ros):
    import os
    from trunk_kinematics.affinity import pin_process

    original = os.sched_getaffinity(0)
    cpu = min(original)
    try:
        ros.add(TrunkSimulator(context=ros.context,
                               parameter_overrides=_overrides(cpu_affinity=[cpu])))
        threads = [int(t) for t in os.listdir('/proc/self/task')]
        assert all(os.sched_getaffinity(t) == {cpu} for t in threads)
    finally:
        pin_process(original)
    with pytest.raises(ValueError, match=r'parameter cpu_affinity: CPUs \[4095\] are not on '
                                         'this machine'):
        TrunkSimulator(context=ros.context, parameter_overrides=_overrides(cpu_affinity=[4095]))
    with pytest.raises(ValueError, match='cpu_affinity'):
        TrunkSimulator(context=ros.context, parameter_overrides=_overrides(cpu_affinity=[-1]))
    assert os.sched_getaffinity(0) == original


def test_parameters_are_checked(ros):
    with pytest.raises(ValueError, match='clock_mode'):
        TrunkSimulator(context=ros.context, parameter_overrides=_overrides(clock_mode='fast'))
    with pytest.raises(ValueError, match='initial_q'):
        TrunkSimulator(context=ros.context,
                       parameter_overrides=_overrides(initial_q=[0.0, 1.0]))
    node = ros.add(TrunkSimulator(context=ros.context, parameter_overrides=_overrides(
        clock_mode='lockstep', lockstep_timeout=10.0)))
    result = node.set_parameters([Parameter('pixel_noise', value=-1.0)])[0]
    assert not result.successful and 'pixel_noise' in result.reason
    result = node.set_parameters([Parameter('frame_rate', value=100.0)])[0]
    assert not result.successful          # read only
    assert node.set_parameters([Parameter('pixel_noise', value=3.0)])[0].successful
    assert node.rig['camera'].noise_sigma == 3.0
    assert node.set_parameters([Parameter('max_joint_velocity', value=0.5)])[0].successful
    assert_array_equal(node.robot.max_joint_velocity, 0.5)


class RigProbe:
    """Records every camera's images and infos, the truth and markers_seen_true."""

    def __init__(self, ros, names, cameras):
        self.node = ros.node('rig_probe')
        self.names = names
        self.images = {c: [] for c in cameras}
        self.infos = {c: [] for c in cameras}
        self.truth, self.seen = [], []
        self.answer = None
        self.pub = self.node.create_publisher(JointState, 'trunk/velocity_command',
                                              RELIABLE_QOS)
        for c in cameras:
            self.node.create_subscription(Image, f'{c}/image_raw', self.images[c].append,
                                          SENSOR_QOS)
            self.node.create_subscription(CameraInfo, f'{c}/camera_info',
                                          self.infos[c].append, RELIABLE_QOS)
        self.node.create_subscription(JointState, 'trunk/joint_states_true', self.on_truth,
                                      RELIABLE_QOS)
        self.node.create_subscription(DiagnosticArray, 'trunk/markers_seen_true',
                                      self.seen.append, RELIABLE_QOS)

    def on_truth(self, msg):
        self.truth.append(msg)
        if self.answer is not None:
            self.pub.publish(make_joint_state(self.names, msg.header.stamp,
                                              velocity=self.answer))


def _pixels(img):
    return np.frombuffer(bytes(img.data), np.uint8).reshape(img.height, img.width)


def test_three_cameras_one_stamp_lockstep_blank_and_silent(ros):
    cameras = ['cam0', 'cam1', 'cam2']
    node = ros.add(TrunkSimulator(context=ros.context, parameter_overrides=_three_cameras(
        clock_mode='lockstep', lockstep_timeout=0.5)))
    assert node.rig.names == tuple(cameras)
    names = node.model.joint_names()
    probe = RigProbe(ros, names, cameras + ['cam3'])
    qdot = np.linspace(-0.5, 0.7, node.model.n_joints)
    probe.answer = qdot
    assert ros.wait_for_subscribers(probe.pub)
    k = 12
    assert ros.spin_until(lambda: len(probe.truth) >= k + 2 and all(
        len(probe.images[c]) >= k + 2 for c in cameras), timeout=30.0)
    assert probe.images['cam3'] == []                      # not a camera of this robot
    # one command per frame set: q advances by exactly dt * qdot per frame
    dt = 1.0 / 955.0
    q = [joint_state_vector(m, names)[0] for m in probe.truth[:k + 1]]
    assert_allclose(q[k] - q[0], k * dt * qdot, rtol=0, atol=1e-12)
    # every camera's image and camera_info of a frame carry the frame's one stamp
    truth = {_ns(m.header.stamp): m for m in probe.truth}
    stamps = sorted(truth)[:k]
    cfg = RobotConfig.from_parameters({p.name: p.value for p in _three_cameras()})
    rig = CameraRig.from_config(cfg)
    for c in cameras:
        by_stamp = {_ns(m.header.stamp): m for m in probe.images[c]}
        assert set(stamps) <= set(by_stamp)
        assert set(stamps) <= {_ns(m.header.stamp) for m in probe.infos[c]}
        img = by_stamp[stamps[-1]]
        assert img.header.frame_id == f'{c}_optical'
        # the image is the renderer's image of the true q of that stamp, bit for bit
        q_img = joint_state_vector(truth[stamps[-1]], names)[0]
        assert_array_equal(_pixels(img), rig[c].render(q_img))
        assert_allclose(np.reshape(probe.infos[c][0].k, (3, 3)), cfg.camera(c).K)
    # markers_seen_true: one status per camera, a PlateView name per marker id
    assert ros.spin_until(lambda: len(probe.seen) >= k, timeout=5.0)
    seen = {_ns(m.header.stamp): m for m in probe.seen}
    msg = seen[stamps[-1]]
    expected = rig.render_all(joint_state_vector(truth[stamps[-1]], names)[0])
    assert [s.name for s in msg.status] == cameras
    for status in msg.status:
        views = {int(kv.key): kv.value for kv in status.values}
        assert views == {i: v.name for i, v in expected[status.name].view.items()}
        n_seen = sum(v == 'SEEN' for v in views.values())
        assert status.message == f'{n_seen} of 16 markers seen'
    assert sum(v.name == 'SEEN' for r in expected.values() for v in r.view.values()) > 0

    # cam1 fails at run time: blank images; cam2 goes silent
    result = node.set_parameters([Parameter('blank_cameras', value=['cam1']),
                                  Parameter('silent_cameras', value=['cam2'])])
    assert all(r.successful for r in result)
    mark = {c: len(probe.images[c]) for c in cameras}
    frames_before = len(probe.truth)
    assert ros.spin_until(lambda: len(probe.truth) >= frames_before + 10 and
                          len(probe.images['cam1']) >= mark['cam1'] + 8, timeout=30.0)
    ros.spin_for(0.2)
    newest = probe.seen[-1]
    assert {s.name: s.message for s in newest.status}['cam1'] == 'blank'
    assert {s.name: s.message for s in newest.status}['cam2'] == 'silent'
    later = probe.truth[-1].header.stamp
    assert any(m.header.stamp == later for m in probe.images['cam0'])
    blank = probe.images['cam1'][mark['cam1'] + 2:]
    assert blank and all(not _pixels(m).any() for m in blank)
    # cam2 published at most the frames in flight when it was silenced
    assert len(probe.images['cam2']) <= mark['cam2'] + 2
    assert not any(m.header.stamp == later for m in probe.images['cam2'])
    # names that are not cameras are refused with the reason
    bad = node.set_parameters([Parameter('silent_cameras', value=['cam3'])])[0]
    assert not bad.successful and 'cam3' in bad.reason
    assert node.silent_cameras == {'cam2'}
    # and the camera comes back
    assert node.set_parameters([Parameter('silent_cameras', value=[])])[0].successful
    mark2 = len(probe.images['cam2'])
    assert ros.spin_until(lambda: len(probe.images['cam2']) >= mark2 + 3, timeout=10.0)


def test_hostile_obstacles_do_not_stop_frames(ros):
    node = ros.add(TrunkSimulator(context=ros.context, parameter_overrides=_three_cameras(
        clock_mode='lockstep', lockstep_timeout=0.01, max_obstacles=100)))
    probe = RigProbe(ros, node.model.joint_names(), ['cam0'])
    pub = probe.node.create_publisher(MarkerArray, 'trunk/obstacles', LATCHED_QOS)
    far = [(np.array([0.0, 1e6, 0.0]), 0.1), (np.array([1e300, 0.0, 1e300]), 1e300)]
    far += [(np.array([x, 1e5, 0.0]), 0.1) for x in range(200)]
    pub.publish(sphere_markers(far, Time()))
    assert ros.spin_until(lambda: len(node.obstacles) == 100, timeout=10.0)
    assert node.counts['obstacles ignored (over max_obstacles)'] == len(far) - 100
    mark = len(probe.images['cam0'])
    assert ros.spin_until(lambda: len(probe.images['cam0']) >= mark + 10, timeout=20.0)
    assert_array_equal(_pixels(probe.images['cam0'][-1]),
                       node.rig['cam0'].render(node.robot.q))


def test_parameter_table_refuses_misspelt_names_and_applies_in_place(ros):
    from trunk_kinematics.params import ParamError
    from trunk_sim.simulator_node import SIMULATOR_PARAMETERS
    with pytest.raises(ParamError) as err:
        TrunkSimulator(context=ros.context, parameter_overrides=_overrides(frame_rat=30.0))
    assert err.value.name == 'frame_rat'
    with pytest.raises(ParamError, match='parameter max_obstacles: must be an integer'):
        TrunkSimulator(context=ros.context, parameter_overrides=_overrides(max_obstacles=1.5))
    node = ros.add(TrunkSimulator(context=ros.context, parameter_overrides=_overrides(
        clock_mode='lockstep', lockstep_timeout=0.005, initial_q=[0.1] * 8)))
    assert node.parameter_table.names() == SIMULATOR_PARAMETERS.names()
    assert node.describe_parameter('frame_rate').read_only
    assert_array_equal(node.robot.q, [0.1] * 8)
    assert ros.spin_until(lambda: node.frame >= 5, timeout=10.0)
    robot, frames = node.robot, node.frame
    # refused on set, with the table's reason; nothing changes
    result = node.set_parameters([Parameter('blank_cameras', value=['cam9'])])[0]
    assert not result.successful and "'cam9'" in result.reason
    result = node.set_parameters([Parameter('brightness', value='high')])[0]
    assert not result.successful and 'must be a number' in result.reason
    assert node.blank_cameras == frozenset() and node.rig['camera'].brightness == 1.0
    # accepted changes are applied after set, in place: the robot and the frames go on
    assert node.set_parameters([Parameter('brightness', value=2), Parameter(
        'blank_cameras', value=['camera']), Parameter('command_timeout', value=0.3)])[0] \
        .successful
    assert node.rig['camera'].brightness == 2.0 and node.blank_cameras == {'camera'}
    assert node.command_timeout == 0.3
    assert node.robot is robot and node.frame >= frames


def test_hostile_commands_are_clipped_or_refused_never_raise(ros):
    node = ros.add(TrunkSimulator(context=ros.context, parameter_overrides=_overrides(
        clock_mode='lockstep', lockstep_timeout=0.005, max_joint_velocity=0.5)))
    names = node.model.joint_names()
    probe = Probe(ros, names)
    assert ros.wait_for_subscribers(probe.pub)
    q0 = node.robot.q.copy()
    for stamp in (Time(sec=0), Time(sec=2 ** 31 - 1, nanosec=999_999_999)):
        probe.pub.publish(make_joint_state(names, stamp, velocity=np.full(8, 1e308)))
    big = make_joint_state(names, Time(), velocity=np.full(8, 1e308))
    big.header.stamp.nanosec = 4294967295     # a malformed stamp: the command is usable
    probe.pub.publish(big)
    assert ros.spin_until(lambda: node.counts['commands received'] == 3, timeout=10.0)
    frames = node.frame
    assert ros.spin_until(lambda: node.frame >= frames + 20, timeout=20.0)
    # the robot moved at most max_joint_velocity per second of sim time, stays finite
    elapsed = (node.sim_ns - 1_000_000_000) * 1e-9
    assert np.all(np.isfinite(node.robot.q))
    assert np.max(np.abs(node.robot.q - q0)) <= 0.5 * elapsed + 1e-9   # ns stamps
    assert node.counts['steps clipped velocity'] > 0
    assert node.drops.total == 0
