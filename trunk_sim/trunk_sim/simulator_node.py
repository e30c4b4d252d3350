"""
trunk_sim: the simulated Elephant Trunk and its fixed cameras.

Integrates joint velocity commands (TrunkRobot) and renders every camera of the
robot description (CameraRig: one TrunkCamera per camera, all from one scene), with
one of two clocks. Each frame is a frame set: every camera's image and camera_info
carry the same stamp.

- ``realtime``: a thread of the node's own publishes a frame every 1 / ``frame_rate``
  s of the steady clock: it integrates the latest command over the measured time since
  the previous frame (at most 0.1 s), renders and publishes, stamped with the node's
  clock. When the node falls more than a period behind (rendering takes longer than
  a period), the next frame comes at once and the missed ones are not made up. The
  same thread takes the velocity commands (trunk_kinematics.ros_interface.DirectIntake)
  while it waits for the next period and before each frame: the executor's timer and
  callbacks cost a fifth to a third of the node's CPU per frame. The frame rate
  achieved is in /diagnostics.
- ``lockstep``: sim time starts at 1 s and advances by exactly dt = 1 / frame_rate
  per frame. For frame k the node publishes /clock = t_k, then every camera's image
  and camera_info, markers_seen_true and joint_states_true, all stamped t_k, and
  waits (up to ``lockstep_timeout`` wall seconds) for a velocity command stamped t_k;
  it integrates that command over dt and publishes frame k + 1 (one command per frame
  set, whatever the number of cameras). On a time-out it goes on with the latest
  command it has. Runs are deterministic and go as fast as the loop answers. Other nodes run
  with use_sim_time. A thread of the node's own takes the commands and advances the
  frames (a DirectIntake, as in realtime), not the executor.

In both modes a command received more than ``command_timeout`` (sim time) ago counts
as zero: the robot stops, as a real drive's watchdog would stop it. While ``paused``
is true no frame comes and the robot stands (in lockstep sim time stands too, and the
frame waiting is answered once it is cleared): started paused, the simulator lets a
recorder and the other nodes subscribe before frame 0 (``src/run_demo`` does so).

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
with the frame; published only while it has a subscriber, since the occlusion
bookkeeping costs a fifth of the rendering): ground truth of which markers each
camera's image shows. One status per camera (name = the camera's name, hardware_id
its frame id, message "n of M markers seen"), with a KeyValue per marker (key = the
marker id, value = the trunk_sim.PlateView name: SEEN, HIDDEN, OUTSIDE, FACING_AWAY,
OBLIQUE, TOO_SMALL, BEHIND). A blanked camera's status says "blank" and a silent
one's "silent", with no KeyValues (their images show no marker). For evaluation only.
trunk/joint_states_true (sensor_msgs/JointState: position = true q, velocity = the
mean q dot applied over the last step), reliable depth 10, published only while it
has a subscriber. Ground truth, for evaluation only.
/clock (rosgraph_msgs/Clock), lockstep only, reliable depth 1.
/diagnostics (diagnostic_msgs/DiagnosticArray): frame rate, render time per camera
(median and max, ms, including its Image message), sim time, commands received,
dropped, clipped, stale, lockstep time-outs, obstacles kept and ignored.

Parameters
----------
The shared robot description (read only, from the /** section of the params file),
and the table SIMULATOR_PARAMETERS (names, defaults, ranges and descriptions; the
README lists them): frame_rate, clock_mode, lockstep_timeout, command_timeout,
initial_q (default q_ref), max_joint_velocity, actuator_time_constant, velocity_noise,
pixel_noise, blur, brightness, seed, diagnostics_period, blank_cameras and
silent_cameras (names among the cameras, settable at run time), max_obstacles,
cpu_affinity. Start values are checked at start (a bad or unknown name stops the node
with one line naming it), changes are validated on set (refused with the reason) and
applied after set, in place (the robot's state, the noise generators and the frame
count stay).

Malformed commands (wrong names or length, NaN, inf) are dropped, counted and warned
about (throttled); so are refused obstacle markers. No callback raises.

"""

import math
import threading
import time

import cv2
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from rclpy.time import Time
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import CameraInfo, Image, JointState
from trunk_kinematics import diagnostic_names
from trunk_kinematics.affinity import CPU_AFFINITY, pin_for_parameter
from trunk_kinematics.params import ParamSpec, ParamTable, ParamType
from trunk_kinematics.ros_camera import camera_info_msg, ImageEncoder
from trunk_kinematics.ros_interface import (BASE_FRAME, clock_ns, declare_robot_parameters,
                                            declare_table, diagnostic_array,
                                            DirectIntake, DropCounter, holding,
                                            JointStateDecoder, JointStateEncoder,
                                            LATCHED_QOS, refuse_unknown_parameters,
                                            RELIABLE_QOS, restamped, spheres_from_markers,
                                            spin_node, time_msg, watch_table)
from visualization_msgs.msg import MarkerArray

from .camera import CameraRig, PlateView, Spheres
from .kernels import warm_up
from .robot import Clip, TrunkRobot

IMAGE_QOS = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE,
                       history=HistoryPolicy.KEEP_LAST)
"""Images and camera_info: reliable, so that reliable and best-effort readers match."""
CLOCK_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                       history=HistoryPolicy.KEEP_LAST)
LOCKSTEP_START_NS = 1_000_000_000
OBSTACLE_WARN_PERIOD = 2.0  # s between warnings about ignored obstacles
MAX_REALTIME_STEP = 0.1  # s: a longer stall is integrated as this much


CLOCK_MODES = ('realtime', 'lockstep')

SIMULATOR_PARAMETERS = ParamTable([
    ParamSpec('frame_rate', ParamType.FLOAT, 955.0,
              'Camera frame rate (Hz); lockstep dt = 1 / frame_rate.', read_only=True,
              range=(0.1, 100000.0)),
    ParamSpec('clock_mode', ParamType.STR, 'realtime',
              "'realtime' (a frame every 1 / frame_rate s of the steady clock) or 'lockstep' "
              '(publishes /clock, waits for the command answering each frame).',
              read_only=True, choices=CLOCK_MODES),
    ParamSpec('lockstep_timeout', ParamType.FLOAT, 0.5,
              'Lockstep: wall time to wait for the command stamped with the frame (s).',
              range=(1e-4, 3600.0)),
    ParamSpec('command_timeout', ParamType.FLOAT, 0.1,
              'A velocity command older than this (s, sim time) counts as zero.',
              range=(1e-6, 3600.0)),
    ParamSpec('initial_q', ParamType.FLOAT_LIST, None,
              "Start configuration q (rad, 1/m), 2N values; the node's default is the "
              "robot's q_ref.", read_only=True),
    ParamSpec('max_joint_velocity', ParamType.FLOAT, 4.0,
              'Per-joint velocity limit (rad/s for phi, 1/(m s) for kappa).',
              range=(1e-9, 1e9)),
    ParamSpec('actuator_time_constant', ParamType.FLOAT, 0.0,
              'First-order actuator lag (s); 0 for none.', range=(0.0, 100.0)),
    ParamSpec('velocity_noise', ParamType.FLOAT, 0.0,
              'Std of Gaussian noise on the applied joint velocity (units/s).',
              range=(0.0, 1e3)),
    ParamSpec('pixel_noise', ParamType.FLOAT, 0.0,
              'Std of Gaussian pixel noise (grey levels).', range=(0.0, 255.0)),
    ParamSpec('blur', ParamType.FLOAT, 0.0, 'Gaussian blur sigma (px); 0 for none.',
              range=(0.0, 100.0)),
    ParamSpec('brightness', ParamType.FLOAT, 1.0, 'Gain on the grey levels (1 nominal).',
              range=(0.0, 10.0)),
    ParamSpec('seed', ParamType.INT, 0,
              'Seed of the image and velocity noise (camera i: seed + i).', read_only=True,
              range=(0, 2 ** 31 - 1)),
    ParamSpec('diagnostics_period', ParamType.FLOAT, 1.0, 'Period of /diagnostics (s).',
              read_only=True, range=(0.01, 3600.0)),
    ParamSpec('blank_cameras', ParamType.STR_LIST, (),
              'Cameras that publish black images (a camera that failed: its stream goes on, '
              'it sees nothing); names among the cameras, settable at run time.'),
    ParamSpec('silent_cameras', ParamType.STR_LIST, (),
              'Cameras that publish nothing (neither image nor camera_info); names among '
              'the cameras, settable at run time.'),
    ParamSpec('paused', ParamType.BOOL, False,
              'No frame while true: the robot stands, and in lockstep sim time with it '
              '(the frame waiting is answered once cleared); settable at run time. Start '
              'with it true to let recorders and other nodes subscribe before frame 0.'),
    ParamSpec('max_obstacles', ParamType.INT, 64,
              'Obstacle spheres beyond this many in one message are ignored (counted, '
              'warned about).', range=(0, 100000)),
    CPU_AFFINITY,
])
"""The simulator's parameters (initial_q and the camera names are the robot's)."""


class TrunkSimulator(Node):
    """Integrates velocity commands, renders the camera, publishes ground truth."""

    def __init__(self, **kwargs) -> None:
        """Declare and check the parameters, build robot and camera, start the clock."""
        super().__init__('trunk_sim', **kwargs)
        self.config = declare_robot_parameters(self)
        self.model = self.config.model()
        warm_up()  # load the compiled kernels now, not in the first frames
        self.names = self.model.joint_names()
        self.command_decoder = JointStateDecoder(self.names, 'velocity')
        self.truth_encoder = JointStateEncoder(self.names, BASE_FRAME, position=True,
                                               velocity=True)
        n = self.model.n_joints
        # the robot-sized defaults and the camera names come from the robot description
        self.table = SIMULATOR_PARAMETERS.replace(
            'initial_q', default=tuple(float(v) for v in self.config.q_ref), length=n)
        cameras = tuple(self.config.camera_names)
        for name in ('blank_cameras', 'silent_cameras'):
            self.table = self.table.replace(name, choices=cameras)
        self.parameter_table = self.table   # the README's rows (trunk_system.param_docs)
        values = declare_table(self, self.table)
        # in realtime mode the frames and the commands are the frame thread's (below);
        # every executor callback holds this lock throughout, as the frame thread does
        # for each frame and each command
        self._lock = threading.Lock()
        watch_table(self, self.table, self._locked(self._apply))
        refuse_unknown_parameters(self)
        pin_for_parameter(values['cpu_affinity'])

        self.frame_rate = values['frame_rate']
        self.dt = 1.0 / self.frame_rate
        self.mode = values['clock_mode']
        self.lockstep = self.mode == 'lockstep'
        self.command_timeout = values['command_timeout']
        seed = values['seed']
        self.robot = TrunkRobot(
            self.model, np.array(values['initial_q'], dtype=float),
            max_joint_velocity=values['max_joint_velocity'],
            time_constant=values['actuator_time_constant'],
            velocity_noise=values['velocity_noise'], seed=seed + 1)
        self.rig = CameraRig.from_config(
            self.config, noise_sigma=values['pixel_noise'],
            blur=values['blur'], brightness=values['brightness'], seed=seed)
        self.blank_cameras = frozenset(values['blank_cameras'] or ())
        self.silent_cameras = frozenset(values['silent_cameras'] or ())
        self.max_obstacles = values['max_obstacles']
        self.paused = values['paused']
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
                       diagnostic_names.SIM_LOCKSTEP_TIMEOUTS: 0,
                       'obstacles ignored (over max_obstacles)': 0,
                       diagnostic_names.SIM_FRAMES_MISSED: 0}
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
        # the frame thread (below) takes the commands itself, not the executor
        self.intake = DirectIntake(self)
        # raw: the stamp and q dot are read from the bytes (JointStateDecoder); in real
        # time a command waits for the next frame, which applies it, and does not wake
        # the frame thread (in lockstep it answers the waiting frame)
        self.intake.subscribe(JointState, 'trunk/velocity_command',
                              self._locked(self.on_command), RELIABLE_QOS, raw=True,
                              wakes=self.lockstep)
        self.create_subscription(MarkerArray, 'trunk/obstacles',
                                 self._locked(self.on_obstacles), LATCHED_QOS)
        # camera_info serialized once and restamped, images encoded straight to bytes: at
        # 955 Hz rclpy's conversion of the messages is a share of the frame period
        self.camera_infos = {c.name: serialize_message(camera_info_msg(c.camera,
                                                                       Time().to_msg()))
                             for c in self.rig}
        self._image_encoders = {c.name: ImageEncoder(c.height, c.width, c.camera.frame_id)
                                for c in self.rig}
        self._black = {c.name: np.zeros((c.height, c.width), np.uint8) for c in self.rig}

        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(values['diagnostics_period'], self._locked(self.publish_diagnostics),
                          clock=self._steady)
        self.lockstep_timeout = values['lockstep_timeout']
        # lockstep: when the frame waiting has waited lockstep_timeout for its command
        # (wall s); set again at every frame. Frame 0 comes once the first has passed.
        self._deadline = time.monotonic() + self.lockstep_timeout
        self._running = True
        self._last_tick = None
        # one thread publishes the frames and takes the commands, in either mode: the
        # executor's wake-up per command cost the lockstep simulator a sixth of its CPU
        self._frames = threading.Thread(
            target=self._run_lockstep if self.lockstep else self._run_frames, name='frames',
            daemon=True)
        self._frames.start()
        sizes = ', '.join(f'{c.name} {c.width}x{c.height}' for c in self.rig)
        self.get_logger().info(
            f'trunk_sim: {self.model.n_sections} sections, {len(self.config.markers)} '
            f'markers ({self.config.rig}), {len(self.rig)} cameras ({sizes}), '
            f'{self.frame_rate:g} Hz, {self.mode} clock')

    def _locked(self, callback):
        """Return ``callback`` made to hold the node's lock while it runs."""
        return holding(self._lock, callback)

    def destroy_node(self) -> bool:
        """Stop the frame thread, then destroy the node."""
        self._running = False
        if getattr(self, '_frames', None) is not None:
            self.intake.wake()
            self._frames.join(timeout=2.0)
        return super().destroy_node()

    # ---------------------------------------------------------------- parameters
    def _apply(self, changes: dict) -> None:
        """After set: apply the accepted (coerced) changes in place; the state stays."""
        for name, value in changes.items():
            if name == 'command_timeout':
                self.command_timeout = value
            elif name == 'lockstep_timeout':
                self.lockstep_timeout = value
                self._deadline = time.monotonic() + value
                self.intake.wake()           # the frame thread waits for the new deadline
            elif name == 'max_joint_velocity':
                self.robot.max_joint_velocity[:] = value
            elif name == 'actuator_time_constant':
                self.robot.time_constant = value
            elif name == 'velocity_noise':
                self.robot.velocity_noise[:] = value
            elif name == 'pixel_noise':
                self.rig.set_effects(noise_sigma=value)
            elif name == 'blur':
                self.rig.set_effects(blur=value)
            elif name == 'brightness':
                self.rig.set_effects(brightness=value)
            elif name == 'blank_cameras':
                self.blank_cameras = frozenset(value)
            elif name == 'silent_cameras':
                self.silent_cameras = frozenset(value)
            elif name == 'max_obstacles':
                self.max_obstacles = value
            elif name == 'paused':
                self._set_paused(value)

    def _set_paused(self, paused: bool) -> None:
        """Pause, or resume where it stood: lockstep answers the frame left waiting."""
        was, self.paused = self.paused, paused
        if paused or not was:
            return
        self.get_logger().info(f'resumed at frame {self.frame}')
        self.intake.wake()               # the frame thread waits for the new state
        if not self.lockstep:
            self._last_tick = None       # the pause is not integrated: the robot stood
            return
        if self.frame == 0:
            self._publish_frame()
        elif self.waiting and self.command_stamp == self._stamp_tuple(self.sim_ns):
            self._lockstep_advance()     # answered while paused
        else:
            self._deadline = time.monotonic() + self.lockstep_timeout   # a full one

    # ---------------------------------------------------------------- input
    def _now_ns(self) -> int:
        return self.sim_ns if self.lockstep else clock_ns(self.get_clock())

    def on_command(self, raw: bytes) -> None:
        """
        Keep a well-formed velocity command; in lockstep, answer the waiting frame.

        ``raw``: a serialized JointState.
        """
        try:
            stamp_msg, qdot, problem = self.command_decoder.decode(raw)
            if problem is not None:
                self.drops.drop(problem.value)
                return
            self.counts['commands received'] += 1
            self.command = qdot
            stamp = (stamp_msg.sec, stamp_msg.nanosec)
            self.command_stamp = stamp
            self.command_received_ns = self._now_ns()
            if self.lockstep and self.waiting and not self.paused and \
                    stamp == self._stamp_tuple(self.sim_ns):
                self._lockstep_advance()
        except Exception as err:  # noqa: B902 - a callback must not raise
            self.drops.drop_error(err)

    def on_obstacles(self, msg: MarkerArray) -> None:
        """Replace the obstacle spheres drawn in the images (never raises)."""
        try:
            self._take_obstacles(msg)
        except Exception as err:  # noqa: B902 - a callback must not raise
            self.marker_drops.drop_error(err)

    def _take_obstacles(self, msg: MarkerArray) -> None:
        spheres, refused = spheres_from_markers(msg)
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
        self._spheres = Spheres.of(spheres)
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
            if self.paused:
                return
            if self.frame == 0:
                self._publish_frame()
                return
            self.counts[diagnostic_names.SIM_LOCKSTEP_TIMEOUTS] += 1
            self._lockstep_advance()
        except Exception as err:  # noqa: B902 - a callback must not raise
            self.get_logger().error(f'lockstep step failed: {err}')

    def _lockstep_advance(self) -> None:
        """Integrate the answer to frame k over dt, then publish frame k + 1."""
        self.waiting = False
        self._step(self.current_command(), self.dt)
        self.sim_ns = self._frame_ns(self.frame)
        self._publish_frame()

    def _run_lockstep(self) -> None:
        """Take the commands as they come (each answer advances a frame) and time the waits."""
        while self._running and self.context.ok():
            wait = self._deadline - time.monotonic()
            if wait > 0.0:
                # returns when a command came (on_command, which may advance the frame
                # and so move the deadline), on a wake-up, or when the time is up
                if not self.intake.serve(wait, 'velocity commands'):
                    return
                continue
            with self._lock:
                # paused, the time-outs go on doing nothing, a lockstep_timeout apart
                self._deadline = time.monotonic() + self.lockstep_timeout
                self._on_lockstep_timeout()

    def _run_frames(self) -> None:
        """Publish a frame every period and take the commands between (realtime)."""
        deadline = time.monotonic()
        while self._running and self.context.ok():
            if self.paused:
                # no frame to time: take the commands until resumed (_set_paused wakes
                # this wait), then start a new grid
                if not self.intake.serve(0.1, 'velocity commands'):
                    return
                deadline = time.monotonic()
                continue
            wait = deadline - time.monotonic()
            # returns when the time is up (or on a wake-up), with the commands that came
            # handed to on_command; a frame that is due (or late: no wait) first takes
            # the commands that came
            if not self.intake.serve(max(wait, 0.0), 'velocity commands'):
                return
            if wait > 0.0:
                continue
            with self._lock:
                self._on_realtime_tick()
            # the next period, on the grid of the first (a wake-up a little late does
            # not shift it); more than a period behind, the next frame comes at once and
            # the missed ones are not made up (no burst)
            deadline += self.dt
            now = time.monotonic()
            if deadline < now - self.dt:
                deadline = now

    def _on_realtime_tick(self) -> None:
        try:
            if self.paused:
                return                   # paused since the frame thread looked, under the lock
            now = time.monotonic()
            if self._last_tick is not None:
                # periods that passed without a frame: the node could not keep the rate
                late = int((now - self._last_tick) * self.frame_rate + 0.5) - 1
                if late > 0:
                    self.counts[diagnostic_names.SIM_FRAMES_MISSED] += late
                dt = min(now - self._last_tick, MAX_REALTIME_STEP)
                if dt > 0.0:
                    self._step(self.current_command(), dt)
            self._last_tick = now
            self._publish_frame()
        except Exception as err:  # noqa: B902 - a callback must not raise
            if self.context.ok():   # not the publishers' end at shutdown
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
            stamp = time_msg(self.sim_ns)
            self.clock_pub.publish(ClockMsg(clock=stamp))
        else:
            stamp = time_msg(clock_ns(self.get_clock()))
        q = self.robot.q
        scene = self.rig.scene(q)
        out = []       # (camera name, serialized Image)
        # the occlusion bookkeeping (a label image per camera, and the message: 9 us a
        # frame) only for a subscriber
        truth = self.seen_pub.get_subscription_count() > 0
        seen = None
        if truth:
            seen = DiagnosticArray()
            seen.header.stamp = stamp
        for cam in self.rig:
            name = cam.name
            status = None
            if truth:
                status = DiagnosticStatus(level=DiagnosticStatus.OK, name=name,
                                          hardware_id=cam.camera.frame_id)
                seen.status.append(status)
            if name in self.silent_cameras or name in self.blank_cameras:
                silent = name in self.silent_cameras
                if status is not None:
                    status.message = 'silent' if silent else 'blank'
                if not silent:
                    out.append((name, self._image_encoders[name].encode(self._black[name],
                                                                        stamp)))
                continue
            t0 = time.perf_counter()
            result = cam.render_scene(scene, self._spheres, labels=truth)
            msg = self._image_encoders[name].encode(result.image, stamp)
            self._render_times[name].append(time.perf_counter() - t0)
            out.append((name, msg))
            if truth:
                views = result.view
                status.values = [KeyValue(key=str(i), value=v.name)
                                 for i, v in views.items()]
                n_seen = sum(1 for v in views.values() if v is PlateView.SEEN)
                status.message = f'{n_seen} of {len(views)} markers seen'
        self.frame += 1
        self._diag_frames += 1
        self.waiting = self.lockstep
        if self.lockstep:
            self._deadline = time.monotonic() + self.lockstep_timeout
        for name, msg in out:
            self.image_pubs[name].publish(msg)
            self.info_pubs[name].publish(restamped(self.camera_infos[name], stamp))
        if truth:
            self.seen_pub.publish(seen)
        # ground truth only while it has a reader (one that comes has the next frame's):
        # with none, its write still took a tenth of the node's CPU per frame at 955 Hz
        if self.truth_pub.get_subscription_count() > 0:
            self.truth_pub.publish(self.truth_encoder.encode(stamp, position=q,
                                                             velocity=self.last_qdot))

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
                  diagnostic_names.SIM_FRAME_RATE: rate,
                  diagnostic_names.SIM_FRAMES: self.frame,
                  'cameras': len(self.rig),
                  'blank cameras': ' '.join(sorted(self.blank_cameras)),
                  'silent cameras': ' '.join(sorted(self.silent_cameras)),
                  'sim time (s)': self._now_ns() * 1e-9, 'obstacles': len(self.obstacles),
                  'command stale': stale}
        values.update(render)
        values.update(self.counts)
        self.diag_pub.publish(diagnostic_array(
            self, diagnostic_names.SIMULATOR, level, message, values,
            extra=self.drops.key_values() + self.marker_drops.key_values()))


def main(args=None) -> int:
    """Run the node (ros2 run trunk_sim simulator)."""
    # OpenCV's thread pool costs more than it gains on small images: one thread
    # renders a 256 x 256 frame faster and leaves the other cores to other nodes.
    cv2.setNumThreads(1)
    return spin_node(TrunkSimulator, args)


if __name__ == '__main__':
    raise SystemExit(main())
