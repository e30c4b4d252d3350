"""
trunk_sim: the simulated Elephant Trunk and its fixed camera.

Integrates joint velocity commands (TrunkRobot) and renders the camera's images
(TrunkCamera), with one of two clocks:

- ``realtime``: a steady timer at ``frame_rate`` integrates the latest command over
  the measured time since the previous frame (at most 0.1 s), renders and publishes,
  stamped with the node's clock. The frame rate achieved is in /diagnostics.
- ``lockstep``: sim time starts at 1 s and advances by exactly dt = 1 / frame_rate
  per frame. For frame k the node publishes /clock = t_k, then the image, camera_info
  and joint_states_true, all stamped t_k, and waits (up to ``lockstep_timeout`` wall
  seconds) for a velocity command stamped t_k; it integrates that command over dt
  and publishes frame k + 1. On a time-out it goes on with the latest command it
  has. Runs are deterministic and go as fast as the loop answers. Other nodes run
  with use_sim_time.

In both modes a command received more than ``command_timeout`` (sim time) ago counts
as zero: the robot stops, as a real drive's watchdog would stop it.

Subscriptions
-------------
trunk/velocity_command (sensor_msgs/JointState, velocity = q dot, names phi1,
kappa1, ... matched by name), reliable depth 10.
trunk/obstacles (visualization_msgs/MarkerArray, SPHERE markers in trunk_base),
transient local depth 1.

Publications
------------
camera/image_raw (sensor_msgs/Image, mono8, frame trunk_camera_optical), reliable
depth 5 (a best-effort, sensor-data subscriber matches it).
camera/camera_info (sensor_msgs/CameraInfo, plumb_bob; K, D, P of the camera, P =
[K | 0]), reliable depth 5, the image's stamp.
trunk/joint_states_true (sensor_msgs/JointState: position = true q, velocity = the
mean q dot applied over the last step), reliable depth 10. Ground truth, for
evaluation only.
/clock (rosgraph_msgs/Clock), lockstep only, reliable depth 1.
/diagnostics (diagnostic_msgs/DiagnosticArray): frame rate, render time, sim time,
commands received, dropped, clipped, stale, lockstep time-outs.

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
seed (int, read only): seed of the image and velocity noise.
diagnostics_period (s, > 0, read only).

Malformed commands (wrong names or length, NaN, inf) are dropped, counted and warned
about (throttled); so are refused obstacle markers. No callback raises.

"""

import math
import time

import cv2
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
import numpy as np
from rcl_interfaces.msg import IntegerRange
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.time import Time
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import CameraInfo, Image, JointState
from trunk_kinematics.ros_interface import (BASE_FRAME, CAMERA_FRAME, declare_robot_parameters,
                                            describe, diagnostic_array, DropCounter,
                                            joint_state_vector, LATCHED_QOS, make_joint_state,
                                            non_negative, positive, refuse_unless,
                                            RELIABLE_QOS, spheres_from_markers, spin_node)
from visualization_msgs.msg import MarkerArray

from .camera import TrunkCamera
from .robot import Clip, TrunkRobot

IMAGE_QOS = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE,
                       history=HistoryPolicy.KEEP_LAST)
"""Images and camera_info: reliable, so that reliable and best-effort readers match."""
CLOCK_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                       history=HistoryPolicy.KEEP_LAST)
LOCKSTEP_START_NS = 1_000_000_000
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
            'diagnostics_period': positive,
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
        self.camera = TrunkCamera.from_config(
            self.config, noise_sigma=float(p('pixel_noise').value),
            blur=float(p('blur').value), brightness=float(p('brightness').value), seed=seed)
        self.obstacles = []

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
                       'lockstep timeouts': 0}
        self.drops = DropCounter(self, 'velocity commands')
        self.marker_drops = DropCounter(self, 'obstacle markers')
        self._render_times = []
        self._diag_frames = 0
        self._diag_wall = time.monotonic()

        self.image_pub = self.create_publisher(Image, 'camera/image_raw', IMAGE_QOS)
        self.info_pub = self.create_publisher(CameraInfo, 'camera/camera_info', IMAGE_QOS)
        self.truth_pub = self.create_publisher(JointState, 'trunk/joint_states_true',
                                               RELIABLE_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', RELIABLE_QOS)
        self.clock_pub = (self.create_publisher(ClockMsg, '/clock', CLOCK_QOS)
                          if self.lockstep else None)
        self.create_subscription(JointState, 'trunk/velocity_command', self.on_command,
                                 RELIABLE_QOS)
        self.create_subscription(MarkerArray, 'trunk/obstacles', self.on_obstacles,
                                 LATCHED_QOS)
        self.camera_info = self._camera_info()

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
        self.get_logger().info(
            f'trunk_sim: {self.model.n_sections} sections, {self.camera.width}x'
            f'{self.camera.height} camera, {self.frame_rate:g} Hz, {self.mode} clock')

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
                self.camera.set_effects(noise_sigma=float(value))
            elif name == 'blur':
                self.camera.set_effects(blur=float(value))
            elif name == 'brightness':
                self.camera.set_effects(brightness=float(value))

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
        self.obstacles = spheres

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
        """Publish /clock (lockstep), image, camera_info and ground truth of q."""
        if self.lockstep:
            stamp = Time(nanoseconds=self.sim_ns).to_msg()
            self.clock_pub.publish(ClockMsg(clock=stamp))
        else:
            stamp = self.get_clock().now().to_msg()
        t0 = time.perf_counter()
        image = self.camera.render(self.robot.q, self.obstacles)
        self._render_times.append(time.perf_counter() - t0)
        msg = Image()
        msg.header.stamp = stamp
        msg.header.frame_id = CAMERA_FRAME
        msg.height, msg.width = image.shape
        msg.encoding = 'mono8'
        msg.is_bigendian = 0
        msg.step = image.shape[1]
        msg.data = image.tobytes()
        self.camera_info.header.stamp = stamp
        self.frame += 1
        self._diag_frames += 1
        self.waiting = self.lockstep
        if self.lockstep:
            self.timeout_timer.reset()
        self.image_pub.publish(msg)
        self.info_pub.publish(self.camera_info)
        self.truth_pub.publish(make_joint_state(self.names, stamp, BASE_FRAME,
                                                position=self.robot.q,
                                                velocity=self.last_qdot))

    def _camera_info(self) -> CameraInfo:
        cam = self.camera
        info = CameraInfo()
        info.header.frame_id = CAMERA_FRAME
        info.width, info.height = cam.width, cam.height
        info.distortion_model = 'plumb_bob'
        info.d = [float(v) for v in cam.distortion]
        info.k = [float(v) for v in cam.K.ravel()]
        info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        P = np.zeros((3, 4))
        P[:, :3] = cam.K
        info.p = [float(v) for v in P.ravel()]
        return info

    def publish_diagnostics(self) -> None:
        """Publish frame rate, render time, sim time and command counts."""
        now = time.monotonic()
        period = max(now - self._diag_wall, 1e-9)
        rate = self._diag_frames / period
        times = np.array(self._render_times) * 1e3
        self._render_times = []
        self._diag_frames = 0
        self._diag_wall = now
        dropped = self.drops.total + self.marker_drops.total
        stale = self.counts['frames with stale command'] > 0
        level = DiagnosticStatus.OK if dropped == 0 else DiagnosticStatus.WARN
        message = 'ok' if dropped == 0 else 'malformed input dropped'
        values = {'clock mode': self.mode, 'frame rate set (Hz)': self.frame_rate,
                  'frame rate achieved (Hz)': rate, 'frames': self.frame,
                  'render time median (ms)': float(np.median(times)) if times.size else 0.0,
                  'render time max (ms)': float(times.max()) if times.size else 0.0,
                  'sim time (s)': self._now_ns() * 1e-9, 'obstacles': len(self.obstacles),
                  'command stale': stale}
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
