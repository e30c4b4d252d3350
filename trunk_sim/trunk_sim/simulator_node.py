"""
trunk_sim: the simulated Elephant Trunk and its fixed cameras.

Integrates joint velocity commands (TrunkRobot) and renders every camera of the
robot description (CameraRig: one TrunkCamera per camera, all from one scene), with
one of two clocks. Each frame is a frame set: every camera's image and camera_info
carry the same stamp.

- ``realtime``: a steady timer at ``frame_rate`` integrates the latest command over
  the measured time since the previous frame (at most 0.1 s), renders and publishes,
  stamped with the node's clock. The frame rate achieved is in /diagnostics.
- ``lockstep``: sim time starts at 1 s and advances by exactly dt = 1 / frame_rate
  per frame. For frame k the node publishes /clock = t_k, then every camera's image
  and camera_info, markers_seen_true and joint_states_true, all stamped t_k, and
  waits (up to ``lockstep_timeout`` wall seconds) for a velocity command stamped t_k;
  it integrates that command over dt and publishes frame k + 1 (one command per frame
  set, whatever the number of cameras). On a time-out it goes on with the latest
  command it has. Runs are deterministic and go as fast as the loop answers. Other nodes run
  with use_sim_time.

In both modes a command received more than ``command_timeout`` (sim time) ago counts
as zero: the robot stops, as a real drive's watchdog would stop it.

Subscriptions
-------------
trunk/velocity_command (sensor_msgs/JointState, velocity = q dot, names phi1,
kappa1, ... matched by name), reliable depth 10.
trunk/obstacles (visualization_msgs/MarkerArray, SPHERE markers in trunk_base),
transient local depth 1. At most ``max_obstacles`` spheres are kept (the rest are
ignored, counted and warned about, throttled); spheres that cannot appear in a camera's
image (behind it, outside its view, absurdly large, non-finite) are not drawn.

Publications
------------
<camera>/image_raw for each camera (sensor_msgs/Image, mono8, frame
<camera>_optical, or trunk_camera_optical for the one camera named ``camera`` of a
one-camera file), reliable depth 5 (a best-effort, sensor-data subscriber matches it).
<camera>/camera_info (sensor_msgs/CameraInfo, plumb_bob; K, D, P of the camera, P =
[K | 0]), reliable depth 5, the image's stamp.
trunk/markers_seen_true (diagnostic_msgs/DiagnosticArray, reliable depth 10, stamped
with the frame): ground truth of which markers each camera's image shows. One status
per camera (name = the camera's name, hardware_id its frame id, message "n of M
markers seen"), with a KeyValue per marker (key = the marker id, value = the
trunk_sim.PlateView name: SEEN, HIDDEN, OUTSIDE, FACING_AWAY, OBLIQUE, TOO_SMALL,
BEHIND). A blanked camera's status says "blank" and a silent one's "silent", with no
KeyValues (their images show no marker). For evaluation only.
trunk/joint_states_true (sensor_msgs/JointState: position = true q, velocity = the
mean q dot applied over the last step), reliable depth 10. Ground truth, for
evaluation only.
/clock (rosgraph_msgs/Clock), lockstep only, reliable depth 1.
/diagnostics (diagnostic_msgs/DiagnosticArray): frame rate, render time per camera
(median and max, ms, including its Image message), sim time, commands received,
dropped, clipped, stale, lockstep time-outs, obstacles kept and ignored.

Parameters
----------
The shared robot description (read only, from the /** section of the params file),
and:
frame_rate (Hz, > 0, default 955, read only): camera frame rate; dt = 1 / frame_rate.
clock_mode ('realtime' | 'lockstep', read only).
lockstep_timeout (s, > 0): wall time to wait for the command that answers a frame.
command_timeout (s, > 0, default 0.1): older commands count as zero.
initial_q (2N, read only; default q_ref): start configuration.
max_joint_velocity (> 0; rad/s for phi, 1/(m s) for kappa): per-joint limit.
actuator_time_constant (s, >= 0): first-order lag of the actuators.
velocity_noise (>= 0, units/s): Gaussian noise on the applied joint velocity.
pixel_noise (grey levels, >= 0), blur (px, >= 0), brightness (gain, >= 0): image
effects.
seed (int, read only): seed of the image and velocity noise (camera i: seed + i).
blank_cameras (string list, default empty, settable at run time): these cameras
publish black images (a camera that failed: its stream goes on, it sees nothing).
silent_cameras (string list, default empty, settable at run time): these cameras
publish nothing (neither image nor camera_info). Names not among the cameras are
refused with the reason.
max_obstacles (int, >= 0, default 64): obstacle spheres beyond this many are ignored.
diagnostics_period (s, > 0, read only).

Malformed commands (wrong names or length, NaN, inf) are dropped, counted and warned
about (throttled); so are refused obstacle markers. No callback raises.

"""

import math
import time

import cv2
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
from rcl_interfaces.msg import IntegerRange
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.time import Time
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import CameraInfo, Image, JointState
from trunk_kinematics.ros_camera import camera_info_msg, image_msg
from trunk_kinematics.ros_interface import (BASE_FRAME, declare_robot_parameters, describe,
                                            diagnostic_array, DropCounter, joint_state_vector,
                                            LATCHED_QOS, make_joint_state, non_negative,
                                            positive, refuse_unless, RELIABLE_QOS,
                                            spheres_from_markers, spin_node)
from visualization_msgs.msg import MarkerArray

from .camera import CameraRig, PlateView, Spheres
from .robot import Clip, TrunkRobot

IMAGE_QOS = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE,
                       history=HistoryPolicy.KEEP_LAST)
"""Images and camera_info: reliable, so that reliable and best-effort readers match."""
CLOCK_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                       history=HistoryPolicy.KEEP_LAST)
LOCKSTEP_START_NS = 1_000_000_000
OBSTACLE_WARN_PERIOD = 2.0  # s between warnings about ignored obstacles
MAX_REALTIME_STEP = 0.1  # s: a longer stall is integrated as this much


def _mode(value):
    return None if value in ('realtime', 'lockstep') else \
        f"must be 'realtime' or 'lockstep', got {value!r}"


class TrunkSimulator(Node):
    """Integrates velocity commands, renders the camera, publishes ground truth."""

    def __init__(self, **kwargs) -> None:
        """Declare and check the parameters, build robot and camera, start the clock."""
        super().__init__('trunk_sim', **kwargs)
        self.config = declare_robot_parameters(self)
        self.model = self.config.model()
        self.names = self.model.joint_names()
        n = self.model.n_joints
        declare = self.declare_parameter
        declare('frame_rate', 955.0, describe(
            'Camera frame rate (Hz); lockstep dt = 1 / frame_rate.', read_only=True,
            range_min=0.1, range_max=100000.0))
        declare('clock_mode', 'realtime', describe(
            "'realtime' (timer at frame_rate) or 'lockstep' (publishes /clock, waits for "
            'the command answering each frame).', read_only=True))
        declare('lockstep_timeout', 0.5, describe(
            'Lockstep: wall time to wait for the command stamped with the frame (s).',
            range_min=1e-4, range_max=3600.0))
        declare('command_timeout', 0.1, describe(
            'A velocity command older than this (s, sim time) counts as zero.',
            range_min=1e-6, range_max=3600.0))
        declare('initial_q', [float(v) for v in self.config.q_ref], describe(
            'Start configuration q (rad, 1/m), 2N values; default q_ref.', read_only=True))
        declare('max_joint_velocity', 4.0, describe(
            'Per-joint velocity limit (rad/s for phi, 1/(m s) for kappa).',
            range_min=1e-9, range_max=1e9))
        declare('actuator_time_constant', 0.0, describe(
            'First-order actuator lag (s); 0 for none.', range_min=0.0, range_max=100.0))
        declare('velocity_noise', 0.0, describe(
            'Std of Gaussian noise on the applied joint velocity (units/s).',
            range_min=0.0, range_max=1e3))
        declare('pixel_noise', 0.0, describe(
            'Std of Gaussian pixel noise (grey levels).', range_min=0.0, range_max=255.0))
        declare('blur', 0.0, describe('Gaussian blur sigma (px); 0 for none.',
                                      range_min=0.0, range_max=100.0))
        declare('brightness', 1.0, describe('Gain on the grey levels (1 nominal).',
                                            range_min=0.0, range_max=10.0))
        seed = describe('Seed of the image and velocity noise.', read_only=True)
        seed.integer_range = [IntegerRange(from_value=0, to_value=2 ** 31 - 1, step=1)]
        declare('seed', 0, seed)
        declare('diagnostics_period', 1.0, describe(
            'Period of /diagnostics (s).', read_only=True, range_min=0.01, range_max=3600.0))
        camera_names = tuple(self.config.camera_names)
        for name, what in (('blank_cameras', 'publish black images'),
                           ('silent_cameras', 'publish nothing')):
            d = describe(f'Cameras that {what} (names among {list(camera_names)}); '
                         'settable at run time.')
            d.dynamic_typing = True   # an empty list has no element type
            declare(name, [], d)
        max_obs = describe('Obstacle spheres beyond this many are ignored (warned about).')
        max_obs.integer_range = [IntegerRange(from_value=0, to_value=100000, step=1)]
        declare('max_obstacles', 64, max_obs)

        def names_check(value):
            if not isinstance(value, (list, tuple)) or any(
                    not isinstance(v, str) for v in value):
                return f'must be a list of camera names, got {value!r}'
            unknown = [v for v in value if v not in camera_names]
            if unknown:
                return f'{unknown} not among the cameras {list(camera_names)}'
            return None

        def count_check(value):
            ok = isinstance(value, int) and not isinstance(value, bool) and \
                0 <= value <= 100000
            return None if ok else f'must be an integer in [0, 100000], got {value!r}'

        def q_check(value):
            try:
                ok = len(value) == n and all(math.isfinite(float(v)) for v in value)
            except TypeError:
                ok = False
            return None if ok else f'must be {n} finite numbers'

        checks = {
            'frame_rate': positive, 'clock_mode': _mode, 'lockstep_timeout': positive,
            'command_timeout': positive, 'initial_q': q_check,
            'max_joint_velocity': positive, 'actuator_time_constant': non_negative,
            'velocity_noise': non_negative, 'pixel_noise': non_negative,
            'blur': non_negative, 'brightness': non_negative,
            'seed': lambda v: None if int(v) >= 0 else 'must be >= 0',
            'diagnostics_period': positive, 'blank_cameras': names_check,
            'silent_cameras': names_check, 'max_obstacles': count_check,
        }
        for name, check in checks.items():  # overrides bypass the on-set callback
            reason = check(self.get_parameter(name).value)
            if reason:
                raise ValueError(f'parameter {name}: {reason}')
        self.add_on_set_parameters_callback(refuse_unless(checks))
        self.add_post_set_parameters_callback(self._apply_parameters)

        p = self.get_parameter
        self.frame_rate = float(p('frame_rate').value)
        self.dt = 1.0 / self.frame_rate
        self.mode = p('clock_mode').value
        self.lockstep = self.mode == 'lockstep'
        self.command_timeout = float(p('command_timeout').value)
        seed = int(p('seed').value)
        self.robot = TrunkRobot(
            self.model, np.array(p('initial_q').value, dtype=float),
            max_joint_velocity=float(p('max_joint_velocity').value),
            time_constant=float(p('actuator_time_constant').value),
            velocity_noise=float(p('velocity_noise').value), seed=seed + 1)
        self.rig = CameraRig.from_config(
            self.config, noise_sigma=float(p('pixel_noise').value),
            blur=float(p('blur').value), brightness=float(p('brightness').value), seed=seed)
        self.blank_cameras = frozenset(p('blank_cameras').value or ())
        self.silent_cameras = frozenset(p('silent_cameras').value or ())
        self.max_obstacles = int(p('max_obstacles').value)
        self.obstacles = []              # the kept spheres, (centre (3,), radius)
        self._spheres = Spheres.of([])
        self._obstacle_warned = -math.inf

        # state
        self.command = np.zeros(n)
        self.command_stamp = None        # header stamp (sec, nanosec) of the latest command
        self.command_received_ns = None  # sim time (ns) at which it arrived
        self.last_qdot = np.zeros(n)
        self.frame = 0                   # frames published
        self.sim_ns = LOCKSTEP_START_NS
        self.waiting = False
        self.counts = {'commands received': 0, 'frames with stale command': 0,
                       'steps clipped velocity': 0, 'steps clipped curvature': 0,
                       'lockstep timeouts': 0, 'obstacles ignored (over max_obstacles)': 0}
        self.drops = DropCounter(self, 'velocity commands')
        self.marker_drops = DropCounter(self, 'obstacle markers')
        self._render_times = {name: [] for name in self.rig.names}
        self._diag_frames = 0
        self._diag_wall = time.monotonic()

        self.image_pubs = {c.name: self.create_publisher(Image, f'{c.name}/image_raw',
                                                         IMAGE_QOS) for c in self.rig}
        self.info_pubs = {c.name: self.create_publisher(CameraInfo, f'{c.name}/camera_info',
                                                        IMAGE_QOS) for c in self.rig}
        self.seen_pub = self.create_publisher(DiagnosticArray, 'trunk/markers_seen_true',
                                              RELIABLE_QOS)
        self.truth_pub = self.create_publisher(JointState, 'trunk/joint_states_true',
                                               RELIABLE_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', RELIABLE_QOS)
        self.clock_pub = (self.create_publisher(ClockMsg, '/clock', CLOCK_QOS)
                          if self.lockstep else None)
        self.create_subscription(JointState, 'trunk/velocity_command', self.on_command,
                                 RELIABLE_QOS)
        self.create_subscription(MarkerArray, 'trunk/obstacles', self.on_obstacles,
                                 LATCHED_QOS)
        self.camera_infos = {c.name: camera_info_msg(c.camera, Time().to_msg())
                             for c in self.rig}
        self._black = {c.name: np.zeros((c.height, c.width), np.uint8) for c in self.rig}

        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        if self.lockstep:
            # fires when a frame has waited lockstep_timeout for its command; reset
            # at every frame. The first firing publishes frame 0.
            self.timeout_timer = self.create_timer(
                float(p('lockstep_timeout').value), self._on_lockstep_timeout,
                clock=self._steady)
        else:
            self._last_tick = None
            self.create_timer(self.dt, self._on_realtime_tick, clock=self._steady)
        self.create_timer(float(p('diagnostics_period').value), self.publish_diagnostics,
                          clock=self._steady)
        sizes = ', '.join(f'{c.name} {c.width}x{c.height}' for c in self.rig)
        self.get_logger().info(
            f'trunk_sim: {self.model.n_sections} sections, {len(self.config.markers)} '
            f'markers ({self.config.rig}), {len(self.rig)} cameras ({sizes}), '
            f'{self.frame_rate:g} Hz, {self.mode} clock')

    # ---------------------------------------------------------------- parameters
    def _apply_parameters(self, params) -> None:
        for param in params:
            name, value = param.name, param.value
            if name == 'command_timeout':
                self.command_timeout = float(value)
            elif name == 'lockstep_timeout' and self.lockstep:
                self.timeout_timer.timer_period_ns = int(float(value) * 1e9)
            elif name == 'max_joint_velocity':
                self.robot.max_joint_velocity[:] = float(value)
            elif name == 'actuator_time_constant':
                self.robot.time_constant = float(value)
            elif name == 'velocity_noise':
                self.robot.velocity_noise[:] = float(value)
            elif name == 'pixel_noise':
                self.rig.set_effects(noise_sigma=float(value))
            elif name == 'blur':
                self.rig.set_effects(blur=float(value))
            elif name == 'brightness':
                self.rig.set_effects(brightness=float(value))
            elif name == 'blank_cameras':
                self.blank_cameras = frozenset(value or ())
            elif name == 'silent_cameras':
                self.silent_cameras = frozenset(value or ())
            elif name == 'max_obstacles':
                self.max_obstacles = int(value)

    # ---------------------------------------------------------------- input
    def _now_ns(self) -> int:
        return self.sim_ns if self.lockstep else self.get_clock().now().nanoseconds

    def on_command(self, msg: JointState) -> None:
        """Keep a well-formed velocity command; in lockstep, answer the waiting frame."""
        try:
            qdot, problem = joint_state_vector(msg, self.names, 'velocity')
            if problem is not None:
                self.drops.drop(problem.value)
                return
            self.counts['commands received'] += 1
            self.command = qdot
            stamp = (msg.header.stamp.sec, msg.header.stamp.nanosec)
            self.command_stamp = stamp
            self.command_received_ns = self._now_ns()
            if self.lockstep and self.waiting and stamp == self._stamp_tuple(self.sim_ns):
                self._lockstep_advance()
        except Exception as err:  # noqa: B902 - a callback must not raise
            self.drops.drop(f'unusable: {err}')

    def on_obstacles(self, msg: MarkerArray) -> None:
        """Replace the obstacle spheres drawn in the images."""
        try:
            spheres, refused = spheres_from_markers(msg)
        except Exception as err:  # noqa: B902 - a callback must not raise
            self.marker_drops.drop(f'unusable: {err}')
            return
        for _ in range(refused):
            self.marker_drops.drop('not a finite ADD SPHERE')
        extra = len(spheres) - self.max_obstacles
        if extra > 0:
            self.counts['obstacles ignored (over max_obstacles)'] += extra
            now = time.monotonic()
            if now - self._obstacle_warned >= OBSTACLE_WARN_PERIOD:
                self._obstacle_warned = now
                self.get_logger().warning(
                    f'{len(spheres)} obstacle spheres: only the first max_obstacles = '
                    f'{self.max_obstacles} are drawn, {extra} ignored')
            spheres = spheres[:self.max_obstacles]
        self.obstacles = spheres
        self._spheres = Spheres.of(spheres)

    def current_command(self) -> np.ndarray:
        """Return the command to apply now: the latest, or zero once it is stale."""
        if self.command_received_ns is None:
            return np.zeros(self.model.n_joints)
        age = (self._now_ns() - self.command_received_ns) * 1e-9
        if age > self.command_timeout + 1e-12:
            self.counts['frames with stale command'] += 1
            return np.zeros(self.model.n_joints)
        return self.command

    # ---------------------------------------------------------------- clocks
    @staticmethod
    def _stamp_tuple(ns: int):
        return (ns // 1_000_000_000, ns % 1_000_000_000)

    def _frame_ns(self, k: int) -> int:
        return LOCKSTEP_START_NS + int(round(k * 1e9 / self.frame_rate))

    def _on_lockstep_timeout(self) -> None:
        try:
            if self.frame == 0:
                self._publish_frame()
                return
            self.counts['lockstep timeouts'] += 1
            self._lockstep_advance()
        except Exception as err:  # noqa: B902 - a callback must not raise
            self.get_logger().error(f'lockstep step failed: {err}')

    def _lockstep_advance(self) -> None:
        """Integrate the answer to frame k over dt, then publish frame k + 1."""
        self.waiting = False
        self._step(self.current_command(), self.dt)
        self.sim_ns = self._frame_ns(self.frame)
        self._publish_frame()

    def _on_realtime_tick(self) -> None:
        try:
            now = time.monotonic()
            if self._last_tick is not None:
                dt = min(now - self._last_tick, MAX_REALTIME_STEP)
                if dt > 0.0:
                    self._step(self.current_command(), dt)
            self._last_tick = now
            self._publish_frame()
        except Exception as err:  # noqa: B902 - a callback must not raise
            self.get_logger().error(f'frame failed: {err}')

    def _step(self, qdot: np.ndarray, dt: float) -> None:
        result = self.robot.step(qdot, dt)
        self.last_qdot = result.qdot
        if Clip.VELOCITY in result.status:
            self.counts['steps clipped velocity'] += 1
        if Clip.CURVATURE in result.status:
            self.counts['steps clipped curvature'] += 1

    # ---------------------------------------------------------------- output
    def _publish_frame(self) -> None:
        """Publish /clock (lockstep), every camera's image and camera_info, ground truth."""
        if self.lockstep:
            stamp = Time(nanoseconds=self.sim_ns).to_msg()
            self.clock_pub.publish(ClockMsg(clock=stamp))
        else:
            stamp = self.get_clock().now().to_msg()
        q = self.robot.q
        scene = self.rig.scene(q)
        out = []       # (camera name, Image)
        seen = DiagnosticArray()
        seen.header.stamp = stamp
        for cam in self.rig:
            name = cam.name
            status = DiagnosticStatus(level=DiagnosticStatus.OK, name=name,
                                      hardware_id=cam.camera.frame_id)
            seen.status.append(status)
            if name in self.silent_cameras:
                status.message = 'silent'
                continue
            if name in self.blank_cameras:
                status.message = 'blank'
                out.append((name, image_msg(self._black[name], stamp, cam.camera.frame_id)))
                continue
            t0 = time.perf_counter()
            result = cam.render_scene(scene, self._spheres)
            msg = image_msg(result.image, stamp, cam.camera.frame_id)
            self._render_times[name].append(time.perf_counter() - t0)
            out.append((name, msg))
            views = result.view
            status.values = [KeyValue(key=str(i), value=v.name) for i, v in views.items()]
            n_seen = sum(1 for v in views.values() if v is PlateView.SEEN)
            status.message = f'{n_seen} of {len(views)} markers seen'
        self.frame += 1
        self._diag_frames += 1
        self.waiting = self.lockstep
        if self.lockstep:
            self.timeout_timer.reset()
        for name, msg in out:
            self.image_pubs[name].publish(msg)
            info = self.camera_infos[name]
            info.header.stamp = stamp
            self.info_pubs[name].publish(info)
        self.seen_pub.publish(seen)
        self.truth_pub.publish(make_joint_state(self.names, stamp, BASE_FRAME,
                                                position=q, velocity=self.last_qdot))

    def publish_diagnostics(self) -> None:
        """Publish frame rate, render time, sim time and command counts."""
        now = time.monotonic()
        period = max(now - self._diag_wall, 1e-9)
        rate = self._diag_frames / period
        render = {}
        for name, times in self._render_times.items():
            t = np.array(times) * 1e3
            render[f'render time median (ms) {name}'] = float(np.median(t)) if t.size else 0.0
            render[f'render time max (ms) {name}'] = float(t.max()) if t.size else 0.0
            times.clear()
        self._diag_frames = 0
        self._diag_wall = now
        dropped = self.drops.total + self.marker_drops.total
        stale = self.counts['frames with stale command'] > 0
        level = DiagnosticStatus.OK if dropped == 0 else DiagnosticStatus.WARN
        message = 'ok' if dropped == 0 else 'malformed input dropped'
        values = {'clock mode': self.mode, 'frame rate set (Hz)': self.frame_rate,
                  'frame rate achieved (Hz)': rate, 'frames': self.frame,
                  'cameras': len(self.rig),
                  'blank cameras': ' '.join(sorted(self.blank_cameras)),
                  'silent cameras': ' '.join(sorted(self.silent_cameras)),
                  'sim time (s)': self._now_ns() * 1e-9, 'obstacles': len(self.obstacles),
                  'command stale': stale}
        values.update(render)
        values.update(self.counts)
        self.diag_pub.publish(diagnostic_array(
            self, 'trunk_sim: simulator', level, message, values,
            extra=self.drops.key_values() + self.marker_drops.key_values()))


def main(args=None) -> int:
    """Run the node (ros2 run trunk_sim simulator)."""
    # OpenCV's thread pool costs more than it gains on small images: one thread
    # renders a 256 x 256 frame faster and leaves the other cores to other nodes.
    cv2.setNumThreads(1)
    return spin_node(TrunkSimulator, args)


if __name__ == '__main__':
    raise SystemExit(main())
