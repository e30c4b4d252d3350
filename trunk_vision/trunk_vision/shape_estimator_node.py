"""
shape_estimator: the shape of the trunk (q) from the images of every fixed camera.

Structure (real time at the camera's rate, and lockstep): the estimation worker
takes the images, camera_info and velocity commands itself, between frame sets
(``DirectIntake``: not through the executor, whose Python wait-set rebuild per
callback cost more than the estimation at the camera's rate), and keeps the newest
frame of each camera (a drop-oldest queue of one). It groups the cameras' frames by
stamp (exactly equal stamps, or within ``sync_window`` for unsynchronised cameras:
the newest complete set, or what has come when ``set_timeout`` passes; a camera
silent for ``silent_after`` is not waited for), tracks each camera's markers from
corners predicted at the frame's stamp (``MarkerDetector.track``: windows around the
prediction, no search; one camera after another), undistorts them through each
camera's model, and fits q to every camera's corners at once
(``MultiCameraEstimator``, a warm start). The state filter (``StateFilter``)
predicts q from the commanded q dot (``trunk/velocity_command``, or handed over by a
controller in the same process: ``take_command``) and corrects it
with each fit: a section unseen for some frames keeps its predicted value while its
uncertainty grows, and the estimate is published while every section end's position
std stays within ``max_position_std``. Cold starts (no prior yet, or a warm fit that
does not reach the data) and the full-frame search for lost markers run in threads
of their own, ``background_nice`` below the worker's priority (and with
``cpu_affinity`` on the CPUs the worker's core leaves), never in the intake and never
in the tracking path; until a cold start succeeds the estimate is withheld. With no
estimate published for ``reacquire_after`` (the robot moved where the prior no longer
finds it), the node starts again as at its start: a full-frame detection and a cold
start.

Subscriptions
-------------
<camera>/image_raw (sensor_msgs/Image, sensor-data QoS with a queue of one), one per
camera of ``camera_names`` (``camera/`` for a one-camera file): mono8; rgb8/bgr8
converted; other encodings, empty images, size != step * height, another size than
the camera's, malformed stamps, stamps later than the node clock by more than
``future_tolerance`` and stamps before the camera's previous image (unless the node
clock itself went back: then the filter starts afresh) are dropped and counted.
<camera>/camera_info (sensor_msgs/CameraInfo, sensor-data QoS): K, plumb_bob D and the
size, validated (a bad one never replaces a good one); the pose stays the parameters'.
Taken at most every ``CAMERA_INFO_POLL_S`` (0.05 s): a new calibration applies within it.
trunk/velocity_command (sensor_msgs/JointState, velocity = q dot): the filter's input;
wrong names or lengths, non-finite values, malformed or future stamps are dropped and
counted. Not subscribed with ``subscribe_commands=False`` (estimator_controller).

Every refused message is counted in /diagnostics and warned about (rate-limited); no
callback raises.

Publications
------------
trunk/joint_states (sensor_msgs/JointState, position = q), stamped with the images'
stamp, one per frame set whose estimate is valid.
trunk/tip_pose (geometry_msgs/PoseStamped), trunk/tip_pose_covariance
(geometry_msgs/PoseWithCovarianceStamped: the filter's tip covariance),
trunk/section_poses (geometry_msgs/PoseArray): with the same stamps, each built and
published while it has a subscriber.
vision/debug_image (sensor_msgs/Image, bgr8): every camera side by side, detected
corners (green) and the fitted model's corners (red), at most every debug_period of
the node clock.
/diagnostics (diagnostic_msgs/DiagnosticArray): per camera frames received, dropped,
markers tracked and lost (``<camera> markers lost by id``: "id: frame sets, ...";
``<camera> markers lost (<why>)``: why tracking did not confirm a marker, counted also
where the window around its prediction then found it, and "not tried again yet" for
frame sets a lost marker rested without a try); time per frame set; cold starts;
re-acquisitions; frames without a valid estimate and why; with ``cpu_by_stage``, the
worker thread's CPU per frame set in each stage (``worker CPU per frame set by stage
(us)``: "stage: us, ...", over ``worker CPU by stage: frame sets``; thread CPU time, so
a stage is not charged the time the thread stood preempted in it).

Services
--------
capture_reference (std_srvs/Trigger): the next frame set becomes the reference image
of each camera at q_ref (the homography method); saved to ``reference_file`` when set.

Parameters
----------
The shared robot, markers and cameras description (read only), and the table
ESTIMATOR_NODE_PARAMETERS (names, defaults, ranges and descriptions; the README lists
them): method, reference_file, debug_period, diagnostics_period, cpu_by_stage,
publish_partial, use_filter, sync_window, set_timeout, silent_after, search_period,
background_nice, cpu_affinity, reacquire_after, corner_sigma, restart_px, process_std,
max_position_std, command_timeout, future_tolerance. Start values are checked at start
(a bad or unknown name stops the node with one line naming it), changes are validated
on set and applied after set (the filter, the estimator's warm start and the reference
stay).

"""

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
import math
import os
import sys
import threading
import time
from typing import Callable, Collection, Dict, List, Optional, Tuple

from builtin_interfaces.msg import Time as TimeMsg
import cv2
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray, PoseStamped, PoseWithCovarianceStamped
import numpy as np
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_srvs.srv import Trigger
from trunk_kinematics import diagnostic_names
from trunk_kinematics.affinity import CPU_AFFINITY, cpus_left, pin_for_parameter, pin_thread
from trunk_kinematics.cpu_by_stage import CpuByStage, format_means
from trunk_kinematics.params import ParamSpec, ParamTable, ParamType
from trunk_kinematics.ros_camera import camera_from_info, MonoDecoder
from trunk_kinematics.ros_interface import (BASE_FRAME, checked_vector, clock_ns,
                                            declare_robot_parameters,
                                            declare_table, diagnostic_array, DirectIntake,
                                            DropCounter,
                                            JointStateDecoder, JointStateEncoder, pose_array,
                                            pose_from_matrix, pose_stamped,
                                            raw_without_stamp, refuse_unknown_parameters,
                                            RELIABLE_QOS, SENSOR_QOS, spin_node,
                                            time_msg, watch_table)

from .detection import LOST_PREFIX
from .estimator import Method, RESTART_PX
from .kernels import warm_up
from .pipeline import REACQUIRE_AFTER_S, VisionPipeline
from .reference import load_reference, save_reference

NEWEST_ONLY = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.VOLATILE,
                         history=HistoryPolicy.KEEP_LAST)
"""Images: best effort, a queue of one: a servo wants the newest image, not a backlog."""

CAMERA_INFO_POLL_S = 0.05
"""camera_info is taken at most this often (s): it comes with every image and rarely
changes, and its takes and comparison had cost the intake 18 us a frame per camera at
955 Hz. A new calibration applies within this time; the reader keeps the newest."""

METHODS = tuple(m.value for m in Method)

WORKER_STAGES = ('intake', 'predict', 'track', 'undistort', 'fit', 'filter', 'publish',
                 'listeners (same process)', 'other (poses and debug)')
"""The worker's stages (``cpu_by_stage``), in the order of a frame set's work."""

ESTIMATOR_NODE_PARAMETERS = ParamTable([
    ParamSpec('method', ParamType.STR, 'refined',
              "Estimator: 'refined' (joint least squares over every camera) or 'homography' "
              "(the paper's, per camera and marker).", choices=METHODS),
    ParamSpec('reference_file', ParamType.STR, '',
              'YAML of reference corners, loaded at start when it exists, written by '
              'capture_reference (empty, or no file yet: predicted from the model at q_ref).',
              read_only=True),
    ParamSpec('debug_period', ParamType.FLOAT, 0.1,
              'Minimum time between debug images (s of the node clock); 0 for none.',
              range=(0.0, 3600.0)),
    ParamSpec('diagnostics_period', ParamType.FLOAT, 1.0, 'Period of /diagnostics (s).',
              read_only=True, range=(0.01, 3600.0)),
    ParamSpec('cpu_by_stage', ParamType.BOOL, False,
              "Charge the worker thread's CPU time to the stages of each frame set ("
              + ', '.join(WORKER_STAGES) + ') and give the means per frame set in '
              '/diagnostics; each stage costs about a microsecond more. Turning it on '
              'starts afresh.'),
    ParamSpec('publish_partial', ParamType.BOOL, False,
              'Without the filter: also publish fits in which some section was not '
              'observed (it keeps its previous value; a JointState cannot say so).'),
    ParamSpec('use_filter', ParamType.BOOL, True,
              'Predict q from the commanded q dot between fits and publish while every '
              'section end is within max_position_std (else: publish fits alone).',
              read_only=True),
    ParamSpec('sync_window', ParamType.FLOAT, 0.0,
              'Images whose stamps differ by at most this form one frame set (s); 0: equal '
              'stamps (synchronised cameras, the simulator).', range=(0.0, 1.0)),
    ParamSpec('set_timeout', ParamType.FLOAT, 0.05,
              'Wall time to wait for the rest of a frame set before using what came (s).',
              range=(1e-4, 10.0)),
    ParamSpec('silent_after', ParamType.FLOAT, 0.5,
              'A camera with no image for this long (wall s) is not waited for.',
              range=(1e-3, 3600.0)),
    ParamSpec('search_period', ParamType.FLOAT, 0.05,
              'Full-frame search for lost markers, at most this often per camera (wall s).',
              range=(1e-3, 3600.0)),
    ParamSpec('background_nice', ParamType.INT, 10,
              "The niceness of the search and cold-start threads above the node's (Linux; "
              '0: the same): the search for lost markers and the cold starts yield the CPU '
              'to tracking and to the other processes of the host, and take what is left.',
              read_only=True, range=(0, 19)),
    replace(CPU_AFFINITY, description=CPU_AFFINITY.description + (
        ' A controller composed with the estimator runs there too; the search and '
        'cold-start threads run on the CPUs left, where there are any.')),
    ParamSpec('reacquire_after', ParamType.FLOAT, REACQUIRE_AFTER_S,
              'With no estimate published for this long (s of the stamps), start again '
              'from a full-frame detection and a cold start, and again every this long '
              'while none comes: the prediction no longer finds a robot that moved '
              'unseen. 0: never.', range=(0.0, 3600.0)),
    ParamSpec('corner_sigma', ParamType.FLOAT, 0.1,
              'Corner noise (px) assumed for the fit covariance.', read_only=True,
              range=(1e-4, 100.0)),
    ParamSpec('restart_px', ParamType.FLOAT, RESTART_PX,
              "A warm fit any of whose markers' corners stay off by more than this RMS (px) "
              'is retried from a cold start. Keep it above the corner error of correct '
              'fits (up to about 0.9 px on oblique plates): a correct fit above it is '
              'withheld.',
              read_only=True, range=(1e-3, 100.0)),
    ParamSpec('process_std', ParamType.FLOAT_LIST, (0.02, 0.05),
              'Filter process noise of the twists (rad/sqrt(s)) and curvatures '
              '(1/(m sqrt(s))): what the commanded q dot does not explain.', read_only=True,
              range=(0.0, 1e3), length=2),
    ParamSpec('max_position_std', ParamType.FLOAT, 0.005,
              'The estimate is valid while every section end position std is below this (m).',
              read_only=True, range=(1e-6, 10.0)),
    ParamSpec('command_timeout', ParamType.FLOAT, 0.1,
              'The filter treats a velocity command older than this as zero (s).',
              read_only=True, range=(1e-4, 60.0)),
    ParamSpec('future_tolerance', ParamType.FLOAT, 0.5,
              'Images and commands stamped later than the node clock by more than this are '
              'refused (s; not checked before the clock has started).', range=(0.0, 60.0)),
])
"""The shape estimator node's parameters (the README lists them)."""


@dataclass
class _Frame:
    stamp_ns: int
    image: np.ndarray
    received: float        # time.monotonic() at arrival


class _CameraSlot:
    """One camera's state: its model, detector, newest frame and counters."""

    def __init__(self, model) -> None:
        self.model = model
        self.latest: Optional[_Frame] = None
        self.last_rx = -math.inf
        self.received = 0
        self.replaced = 0
        self.tracked = 0
        self.lost = 0
        self.lost_ids: Dict[int, int] = {}    # marker id -> frame sets it was lost in
        self.lost_why: Dict[str, int] = {}    # why tracking did not confirm a marker
        self.search_image: Optional[Tuple[np.ndarray, float]] = None   # (image, stamp s)
        self.last_stamp_ns: Optional[int] = None   # of the newest image accepted
        self.drops: Optional[DropCounter] = None
        self.info_drops: Optional[DropCounter] = None
        self.info_key: Optional[bytes] = None   # of the camera_info last taken
        self.decoder = MonoDecoder()            # reads its serialized images


class ShapeEstimatorNode(Node):
    """Track the markers in every camera's images and publish q, tip and section poses."""

    def __init__(self, subscribe_commands: bool = True,
                 foreign_parameters: Collection[str] = (), **kwargs) -> None:
        """
        Declare parameters, check the description, create the endpoints and workers.

        ``subscribe_commands`` False: no trunk/velocity_command subscription; the
        commands come from a node of the same process through ``take_command``.
        ``foreign_parameters``: names given to the process that belong to such a node
        (not refused here as unknown). Other keyword arguments go to rclpy's Node.
        """
        super().__init__('shape_estimator', **kwargs)
        self.config = declare_robot_parameters(self)
        self.model = self.config.model()
        warm_up()  # load the compiled kernels now, not in the first image callbacks
        self.names = self.model.joint_names()
        self.joint_encoder = JointStateEncoder(self.names, position=True)
        self.command_decoder = JointStateDecoder(self.names, 'velocity')
        self.parameter_table = ESTIMATOR_NODE_PARAMETERS   # the README's rows
        self.values = declare_table(self, ESTIMATOR_NODE_PARAMETERS)
        """The parameters' current values (coerced), updated after each accepted set."""
        watch_table(self, ESTIMATOR_NODE_PARAMETERS, self._apply_values)
        refuse_unknown_parameters(self, allowed_names=foreign_parameters)
        p = self.values.get
        self.background_cpus: List[int] = []
        """The CPUs of the search and cold-start threads ([]: the process's)."""
        if p('cpu_affinity'):
            # the loop's core is the worker's (and the middleware's, which hands it the
            # images): the background jobs take the CPUs left, where there are any
            others = cpus_left(p('cpu_affinity'))
            pin_for_parameter(p('cpu_affinity'))
            self.background_cpus = others

        ref_path = p('reference_file')
        references, q_ref = None, self.config.q_ref
        if ref_path and os.path.exists(ref_path):
            try:
                references, q_ref = load_reference(ref_path)
            except (OSError, ValueError) as err:
                raise ValueError(f'parameter reference_file: {err}') from None
        self.q_ref = np.asarray(q_ref, dtype=float)
        self.references = references
        self.use_filter = p('use_filter')
        self.pipeline = VisionPipeline(
            self.model, self.config.cameras, self.config.markers, q_ref=self.q_ref,
            references=references, method=p('method'), use_filter=self.use_filter,
            publish_partial=p('publish_partial'), process_std=tuple(p('process_std')),
            max_position_std=p('max_position_std'), command_timeout=p('command_timeout'),
            corner_sigma=p('corner_sigma'), restart_px=p('restart_px'),
            reacquire_after=p('reacquire_after'))
        self.slots: Dict[str, _CameraSlot] = {}
        for cam in self.config.cameras:
            slot = _CameraSlot(cam)
            slot.drops = DropCounter(self, f'{cam.name} images')
            slot.info_drops = DropCounter(self, f'{cam.name} camera_info')
            self.slots[cam.name] = slot
        self.command_drops = DropCounter(self, 'velocity commands')

        # state shared by the threads
        self._lock = threading.Lock()        # estimator, filter, counters
        self._running = True
        self._stopping = threading.Event()   # the search thread's wake-up at shutdown
        self.capture_pending = False
        self.counts = {diagnostic_names.EST_FRAME_SETS: 0, diagnostic_names.EST_PUBLISHED: 0,
                       diagnostic_names.EST_COLD_STARTS: 0, 'cold starts ok': 0,
                       'cold starts overtaken': 0, diagnostic_names.EST_SETS_INCOMPLETE: 0}
        self.no_estimate: Dict[str, int] = {}
        self.frame_times: List[float] = []
        self.cpu = CpuByStage(p('cpu_by_stage'), WORKER_STAGES)
        """The worker's CPU per frame set by stage (``cpu_by_stage``)."""
        self.last_rms = math.nan
        self.last_valid = ''
        self.last_debug_ns = None
        self.last_status = 'waiting for images'
        self._cold_busy = False
        self._last_search = {}

        self.joint_pub = self.create_publisher(JointState, 'trunk/joint_states', RELIABLE_QOS)
        self.tip_pub = self.create_publisher(PoseStamped, 'trunk/tip_pose', RELIABLE_QOS)
        self.tip_cov_pub = self.create_publisher(PoseWithCovarianceStamped,
                                                 'trunk/tip_pose_covariance', RELIABLE_QOS)
        self.sections_pub = self.create_publisher(PoseArray, 'trunk/section_poses',
                                                  RELIABLE_QOS)
        self.debug_pub = self.create_publisher(Image, 'vision/debug_image', SENSOR_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', RELIABLE_QOS)
        # images, camera_info and commands are taken by the worker itself, between frame
        # sets, not through the executor (see DirectIntake)
        self.intake = DirectIntake(self)
        for name in self.slots:
            # raw: the pixels are read from the bytes, no Image is built (MonoDecoder)
            self.intake.subscribe(Image, f'{name}/image_raw',
                                  lambda raw, n=name: self.on_image(n, raw), NEWEST_ONLY,
                                  raw=True)
            # raw: the same camera_info comes with every image, and is compared as bytes;
            # it does not wake the worker (the images do), and is taken with them at
            # most every CAMERA_INFO_POLL_S
            self.intake.subscribe(CameraInfo, f'{name}/camera_info',
                                  lambda raw, n=name: self.on_camera_info(n, raw),
                                  SENSOR_QOS, raw=True, wakes=False,
                                  poll_period=CAMERA_INFO_POLL_S)
        if subscribe_commands:
            # raw: the stamp and q dot are read from the bytes (JointStateDecoder). They
            # wake the worker: the filter integrates every command, and a reader queue
            # of 10 left untaken between slow frames would lose the older ones (a
            # command timer at 955 Hz against a 30 Hz camera)
            self.intake.subscribe(JointState, 'trunk/velocity_command', self.on_command,
                                  RELIABLE_QOS, raw=True)
        self.estimate_listeners: List[Callable[[TimeMsg, np.ndarray], None]] = []
        """Called with (stamp, q) in the worker after each trunk/joint_states (same process)."""
        self.create_service(Trigger, 'capture_reference', self.on_capture_reference)
        self.create_timer(p('diagnostics_period'), self.publish_diagnostics)

        self.search_tid: Optional[int] = None   # the search thread's, once it runs
        self.cold_tid: Optional[int] = None     # the cold start thread's, once it runs
        self._cold_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix='cold',
                                             initializer=self._cold_thread_started)
        self._cold_pool.submit(int)   # start its thread now, not at the first cold start
        self._worker = threading.Thread(target=self._run, name='estimate', daemon=True)
        self._searcher = threading.Thread(target=self._search, name='search', daemon=True)
        self._worker.start()
        self._searcher.start()
        self.get_logger().info(
            f'shape_estimator: {len(self.slots)} camera(s) {list(self.slots)}, '
            f'{len(self.config.markers)} markers ({self.config.rig} rig), method '
            f"{p('method')}, filter {'on' if self.use_filter else 'off'}, reference "
            f"{ref_path or 'predicted from the model'}")

    @property
    def estimator(self):
        """Return the pipeline's (tracking) estimator."""
        return self.pipeline.estimator

    @property
    def state_filter(self):
        """Return the pipeline's state filter."""
        return self.pipeline.filter

    def destroy_node(self) -> bool:
        """Stop the worker threads, then destroy the node."""
        self._running = False
        self.intake.wake()
        self._stopping.set()
        self._worker.join(timeout=2.0)
        self._searcher.join(timeout=2.0)
        self._cold_pool.shutdown(wait=False, cancel_futures=True)
        return super().destroy_node()

    # ------------------------------------------------------------ callbacks
    def on_image(self, name: str, raw: bytes) -> None:
        """Keep the newest frame of camera ``name`` (a serialized Image); nothing else."""
        slot = self.slots[name]
        slot.received += 1
        try:
            self._take_image(slot, raw)
        except Exception as err:  # noqa: B902 - nothing may raise out of a callback
            slot.drops.drop_error(err)

    def _stamp_problem(self, sec: int, nanosec: int, last_ns: Optional[int]) -> Optional[str]:
        """
        Return why a stamp is refused (malformed, in the future, before ``last_ns``), or None.

        ``sec``, ``nanosec``: the stamp's fields (builtin_interfaces/Time).

        The future is the node clock's plus future_tolerance, judged once the clock has
        started; a stamp before the last accepted one (``last_ns``) is refused unless the
        node clock itself went back before that one (a restarted simulation).
        """
        if not (0 <= sec and 0 <= nanosec < 1_000_000_000):
            return 'invalid stamp'
        stamp_ns = sec * 1_000_000_000 + nanosec
        now_ns = clock_ns(self.get_clock())
        if now_ns > 0 and stamp_ns - now_ns > self.values['future_tolerance'] * 1e9:
            return 'stamp in the future'
        if last_ns is not None and stamp_ns < last_ns and now_ns >= last_ns:
            return 'stamp before the previous one'
        return None

    def _take_image(self, slot: _CameraSlot, raw: bytes) -> None:
        img, (sec, nanosec), problem = slot.decoder.decode(raw)
        if problem is None and (img.shape[1], img.shape[0]) != (slot.model.width,
                                                                slot.model.height):
            problem = (f"size {img.shape[1]}x{img.shape[0]} is not the camera's "
                       f'{slot.model.width}x{slot.model.height}')
        if problem is None:
            problem = self._stamp_problem(sec, nanosec, slot.last_stamp_ns)
        if problem is not None:
            slot.drops.drop(problem)
            return
        # the stamp as integer ns: a Time message is built only for a frame set's
        # estimate (about 7 us each in the loop, for every image of every camera)
        frame = _Frame(sec * 1_000_000_000 + nanosec, img, time.monotonic())
        if slot.last_stamp_ns is not None and frame.stamp_ns < slot.last_stamp_ns:
            # the node clock went back (a restarted simulation): start the filter afresh
            with self._lock:
                self.pipeline.reset()
        slot.last_stamp_ns = frame.stamp_ns
        if slot.latest is not None:
            slot.replaced += 1
        slot.latest = frame
        slot.last_rx = frame.received

    def on_camera_info(self, name: str, raw) -> None:
        """
        Take K, D and the size from camera_info; a bad one never replaces a good one.

        ``raw``: the serialised message. One whose bytes after the stamp equal those of
        the one last taken is the same camera: not deserialised or checked again.
        """
        slot = self.slots[name]
        try:
            key = raw_without_stamp(raw)
            if key == slot.info_key:
                return
            msg = deserialize_message(raw, CameraInfo)
            camera, reason = camera_from_info(msg, slot.model)
            if camera is None:
                slot.info_drops.drop(reason)
                return
            if np.array_equal(camera.K, slot.model.K) and \
                    np.array_equal(camera.distortion, slot.model.distortion):
                slot.info_key = key
                return
            with self._lock:
                self.pipeline.set_camera(camera)
                slot.model = camera
            slot.info_key = key
        except Exception as err:  # noqa: B902 - nothing may raise out of a callback
            slot.info_drops.drop_error(err)

    def on_command(self, raw: bytes) -> None:
        """Give the filter the commanded q dot at its stamp (a serialized JointState)."""
        try:
            stamp, qdot, problem = self.command_decoder.decode(raw)
            if problem is not None:
                self.command_drops.drop(problem.value)
                return
            self._add_command(stamp, qdot)
        except Exception as err:  # noqa: B902 - nothing may raise out of a callback
            self.command_drops.drop_error(err)

    def take_command(self, stamp: TimeMsg, qdot: np.ndarray) -> None:
        """
        Give the filter a commanded q dot at its stamp (a malformed or future one dropped).

        The path of a controller in the same process, which hands over each command it
        publishes (in its own thread); q dot is checked as ``on_command`` checks a
        message's, and both go on to ``_add_command``.
        """
        qdot, problem = checked_vector(qdot, self.model.n_joints)
        if problem is not None:
            self.command_drops.drop(problem.value)
            return
        self._add_command(stamp, qdot)

    def _add_command(self, stamp: TimeMsg, qdot: np.ndarray) -> None:
        """Give the filter a checked q dot, unless its stamp is malformed or future."""
        reason = self._stamp_problem(stamp.sec, stamp.nanosec, None)
        if reason is not None:
            self.command_drops.drop(reason)
            return
        with self._lock:
            self.pipeline.add_command(stamp.sec + 1e-9 * stamp.nanosec, qdot)

    def _apply_values(self, changes) -> None:
        """Take the accepted parameter changes (after set)."""
        self.values.update(changes)
        if 'cpu_by_stage' in changes:
            self.cpu.set_enabled(changes['cpu_by_stage'])
        if 'reacquire_after' in changes:
            with self._lock:
                self.pipeline.reacquire_after = float(changes['reacquire_after'])

    def on_capture_reference(self, request, response):
        """Make the next frame set the reference images (at q_ref)."""
        self.capture_pending = True
        response.success = True
        response.message = 'the next frame set becomes the reference images at q_ref'
        return response

    # ------------------------------------------------------------ frame sets
    def _take_set(self) -> Optional[Dict[str, _Frame]]:
        """
        Wait for the newest complete frame set (or what came by set_timeout).

        Takes what has arrived first (images, camera_info, commands: the intake's
        handlers, in this thread), so that a set is built from the newest frames.
        """
        window_ns = int(self.values['sync_window'] * 1e9)
        timeout = self.values['set_timeout']
        silent = self.values['silent_after']
        if not self.intake.serve(0.0, 'images'):
            return None
        while self._running:
            now = time.monotonic()
            pending = {n: s.latest for n, s in self.slots.items() if s.latest is not None}
            wait = 0.1
            if pending:
                newest = max(f.stamp_ns for f in pending.values())
                members = {n: f for n, f in pending.items()
                           if abs(f.stamp_ns - newest) <= window_ns}
                active = [n for n, s in self.slots.items() if now - s.last_rx <= silent]
                first = min(f.received for f in members.values())
                complete = all(n in members for n in active)
                if complete or now - first >= timeout:
                    for n in members:
                        self.slots[n].latest = None
                    if not complete:
                        self.counts[diagnostic_names.EST_SETS_INCOMPLETE] += 1
                    return members
                wait = max(1e-4, first + timeout - now)
            if not self.intake.serve(wait, 'images'):
                return None                     # the node is going
        return None

    # ------------------------------------------------------------ the worker
    def _run(self) -> None:
        """Estimate each frame set: track, fit, filter, publish (never raises)."""
        cpu = self.cpu
        while True:
            frames = self._take_set()
            cpu.mark('intake')
            if frames is None:
                return
            try:
                self._estimate_set(frames)
                cpu.mark('other (poses and debug)')
                cpu.unit_done()
            except Exception as err:  # noqa: B902 - the worker must survive anything
                if not self.context.ok():
                    return                      # the publishers' end at shutdown
                self._no_estimate(f'error: {type(err).__name__}')
                self.get_logger().error(f'frame set failed: {err}', throttle_duration_sec=2.0)

    def _track(self, name: str, frame: _Frame, expected):
        """Return the detection of one camera's frame (tracked, or searched)."""
        slot = self.slots[name]
        det = self.pipeline.track(name, frame.image, expected, frame.stamp_ns * 1e-9)
        if expected is not None:
            slot.tracked += len(det.corners)
            slot.lost += len(det.lost)
            for m in det.lost:
                slot.lost_ids[m] = slot.lost_ids.get(m, 0) + 1
            for k, v in det.rejected.items():
                if k.startswith(LOST_PREFIX):
                    why = k[len(LOST_PREFIX):]
                    slot.lost_why[why] = slot.lost_why.get(why, 0) + v
            if det.lost:
                slot.search_image = frame.image, frame.stamp_ns * 1e-9
        return det

    def _estimate_set(self, frames: Dict[str, _Frame]) -> None:
        t_start = time.perf_counter()
        stamp_ns = max(f.stamp_ns for f in frames.values())
        stamp = time_msg(stamp_ns)
        t = stamp_ns * 1e-9
        self.counts[diagnostic_names.EST_FRAME_SETS] += 1
        cpu = self.cpu
        with self._lock:
            self.pipeline.reacquire_if_lost(t)
            prior = self.pipeline.prior(t)
        expected = None if prior is None else self.pipeline.expected(prior)
        cpu.mark('predict')
        # one camera after another: the tracking kernels hold the GIL, so threads would
        # add switches and no speed
        dets = {n: self._track(n, f, None if expected is None else expected.get(n, {}))
                for n, f in frames.items()}
        cpu.mark('track')
        raw = {n: d.corners for n, d in dets.items()}
        observations, sigmas = self.pipeline.observations(dets)
        cpu.mark('undistort')
        if self.capture_pending:
            self._capture(observations)
        method = Method(self.values['method'])
        if prior is None and method == Method.REFINED:
            self._start_cold(t, observations, sigmas)
            self._no_estimate('cold start running')
            return
        with self._lock:
            fit = self.pipeline.fit(observations, sigmas, prior, method)
        self.last_rms = fit.reprojection_rms
        self.last_valid = ''.join('1' if v else '0' for v in fit.valid)
        if self.pipeline.needs_cold_start(fit):
            self._start_cold(t, observations, sigmas)
        cpu.mark('fit')
        with self._lock:
            out = self.pipeline.publishable(t, fit)
        cpu.mark('filter')
        self.last_status = out.status
        if out.q is None:
            self._no_estimate(out.status)
            return
        self._publish(stamp, out, frames, raw, t_start)

    def _publish(self, stamp, out, frames, raw, t_start) -> None:
        q = out.q
        # the controller's input first: the time per frame set ends here
        self.joint_pub.publish(self.joint_encoder.encode(stamp, position=q))
        self.counts['published'] += 1
        self.frame_times.append(time.perf_counter() - t_start)
        self.cpu.mark('publish')
        for listener in self.estimate_listeners:
            listener(stamp, q)
        self.cpu.mark('listeners (same process)')
        # the poses are built only for topics someone listens to (at the camera's rate
        # they cost a tenth of a frame set)
        tip, cov, sections = (p.get_subscription_count() > 0 for p in
                              (self.tip_pub, self.tip_cov_pub, self.sections_pub))
        if tip or cov or sections:
            frames_q = self.model.frames(q)
        if tip:
            self.tip_pub.publish(pose_stamped(frames_q[-1], stamp))
        if cov and out.state is not None:
            msg = PoseWithCovarianceStamped()
            msg.header.stamp = stamp
            msg.header.frame_id = BASE_FRAME
            msg.pose.pose = pose_from_matrix(frames_q[-1])
            msg.pose.covariance = [float(v) for v in out.state.tip_covariance.reshape(-1)]
            self.tip_cov_pub.publish(msg)
        if sections:
            self.sections_pub.publish(pose_array(frames_q[1:], stamp))
        self._debug(stamp, frames, raw, q)

    # ------------------------------------------------------------ cold starts, search
    def _start_cold(self, t: float, observations, sigmas) -> None:
        """Run a cold start on these observations in the cold thread (one at a time)."""
        with self._lock:
            if self._cold_busy or not any(observations.values()):
                return
            self._cold_busy = True
        self.counts[diagnostic_names.EST_COLD_STARTS] += 1
        self._cold_pool.submit(self._cold, t, observations, sigmas)

    def _cold(self, t: float, observations, sigmas) -> None:
        try:
            fit = self.pipeline.cold_fit(observations, sigmas)   # long: no lock held
            if fit is not None:
                with self._lock:
                    taken = self.pipeline.restart_from(t, fit)
                self.counts['cold starts ok' if taken else 'cold starts overtaken'] += 1
        except Exception as err:  # noqa: B902 - a worker must survive anything
            self.get_logger().error(f'cold start failed: {err}', throttle_duration_sec=2.0)
        finally:
            with self._lock:
                self._cold_busy = False

    def _run_in_background(self, what: str) -> int:
        """
        Lower the calling thread's priority by background_nice (Linux); return its id.

        The search and the cold starts are background jobs: below the worker's
        priority (and the camera driver's), they take the CPU that tracking leaves
        (the README's "The closed loop in real time" gives the runs); with
        cpu_affinity, on the CPUs the worker's core leaves (``background_cpus``).
        """
        tid = threading.get_native_id()
        if self.background_cpus:
            try:
                pin_thread(self.background_cpus)
            except ValueError as err:
                self.get_logger().warning(f'the {what} stays on the cpu_affinity CPUs: {err}')
        nice = self.values['background_nice']
        if nice and hasattr(os, 'setpriority'):
            try:
                base = os.getpriority(os.PRIO_PROCESS, tid)
                os.setpriority(os.PRIO_PROCESS, tid, min(19, base + nice))
            except OSError as err:
                self.get_logger().warning(f'background_nice not applied to the {what}: {err}')
        return tid

    def _cold_thread_started(self) -> None:
        self.cold_tid = self._run_in_background('cold starts')

    def _search(self) -> None:
        """Search the newest image of each camera for its lost markers, off the tracking path."""
        self.search_tid = self._run_in_background('search')
        # its own event, not the frames' condition: that one is notified on every
        # image, which made the search run at the frame rate instead of search_period
        while not self._stopping.wait(timeout=float(self.values['search_period'])):
            for name, slot in self.slots.items():
                newest, slot.search_image = slot.search_image, None
                if newest is None:
                    continue
                try:
                    self.pipeline.search(name, *newest)
                except Exception:  # noqa: B902 - the search must survive anything
                    continue

    # ------------------------------------------------------------ outputs
    def _no_estimate(self, reason: str) -> None:
        self.no_estimate[reason] = self.no_estimate.get(reason, 0) + 1

    def _capture(self, observations) -> None:
        seen = {n: dict(c) for n, c in observations.items() if c}
        if not seen:
            self.get_logger().error('capture_reference: no marker seen; reference kept')
            self.capture_pending = False
            return
        with self._lock:
            self.references = seen
            self.pipeline.set_references(seen)
        path = self.values['reference_file']
        if path:
            save_reference(path, seen, self.q_ref)
        self.capture_pending = False        # done: the file (if any) is complete
        self.get_logger().info(
            f"reference captured{' and saved to ' + path if path else ''}: "
            + ', '.join(f'{n}: {len(c)} markers' for n, c in seen.items())
            + '; markers not seen keep their model-predicted corners')

    def _debug(self, stamp, frames, raw, q) -> None:
        period = self.values['debug_period']
        # the clock is read only when an image may be due: at every frame set it cost
        # more than the two checks before it
        if period <= 0 or self.debug_pub.get_subscription_count() == 0:
            return
        now = clock_ns(self.get_clock())
        if self.last_debug_ns is not None and now - self.last_debug_ns < period * 1e9:
            return
        self.last_debug_ns = now
        predicted = self.estimator.predict_all(q, undistorted=False)
        tiles = []
        for name, slot in self.slots.items():
            frame = frames.get(name)
            if frame is None:
                tile = np.zeros((slot.model.height, slot.model.width, 3), np.uint8)
            else:
                tile = cv2.cvtColor(frame.image, cv2.COLOR_GRAY2BGR)
                for c in raw.get(name, {}).values():
                    cv2.polylines(tile, [np.rint(c).astype(np.int32)], True, (0, 255, 0), 1)
                for c in predicted.get(name, {}).values():
                    for u, v in c:
                        if np.isfinite(u) and np.isfinite(v) and abs(u) < 1e4 and abs(v) < 1e4:
                            cv2.circle(tile, (int(round(u)), int(round(v))), 1, (0, 0, 255), -1)
            cv2.putText(tile, name, (3, 12), cv2.FONT_HERSHEY_PLAIN, 0.9, (255, 255, 0), 1)
            tiles.append(tile)
        height = max(t.shape[0] for t in tiles)
        tiles = [np.pad(t, ((0, height - t.shape[0]), (0, 0), (0, 0))) for t in tiles]
        out = np.hstack(tiles)
        msg = Image()
        msg.header.stamp = stamp
        msg.header.frame_id = BASE_FRAME
        msg.height, msg.width = out.shape[:2]
        msg.encoding = 'bgr8'
        msg.step = out.shape[1] * 3
        msg.data = out.tobytes()
        self.debug_pub.publish(msg)

    def publish_diagnostics(self) -> None:
        """Publish per-camera counts, time per frame set, cold starts and misses."""
        times = np.array(self.frame_times[-1000:]) * 1e3
        self.frame_times = self.frame_times[-1000:]
        drops = sum(s.drops.total + s.info_drops.total for s in self.slots.values())
        missed = sum(self.no_estimate.values())
        level = DiagnosticStatus.OK if drops + missed == 0 else DiagnosticStatus.WARN
        message = 'ok'
        if self.no_estimate:
            message = 'frame sets without a valid estimate: ' + ', '.join(
                f'{k} ({v})' for k, v in sorted(self.no_estimate.items()))
        elif drops:
            message = 'malformed input dropped'
        values = dict(self.counts)
        values[diagnostic_names.EST_REACQUISITIONS] = self.pipeline.reacquisitions
        values.update({
            diagnostic_names.EST_TIME_MEDIAN: float(np.median(times)) if times.size else 0.0,
            diagnostic_names.EST_TIME_P99: float(np.percentile(times, 99))
            if times.size else 0.0,
            'reprojection RMS (px)': self.last_rms,
            'sections valid (1..N)': self.last_valid, diagnostic_names.STATUS: self.last_status,
            'method': self.values['method'],
        })
        for name, slot in self.slots.items():
            values[diagnostic_names.est_received(name)] = slot.received
            values[diagnostic_names.est_replaced(name)] = slot.replaced
            values[f'{name} markers tracked'] = slot.tracked
            values[f'{name} markers lost'] = slot.lost
            if slot.lost_ids:
                values[f'{name} markers lost by id'] = ', '.join(
                    f'{m}: {n}' for m, n in sorted(slot.lost_ids.items()))
            for why, n in sorted(slot.lost_why.items()):
                values[f'{name} markers lost ({why})'] = n
            values[f'{name} full-frame searches'] = self.pipeline.searches.get(name, 0)
        for k, v in sorted(self.no_estimate.items()):
            values[f'no estimate ({k})'] = v
        if self.cpu.enabled:
            units, means = self.cpu.means()
            values[diagnostic_names.EST_CPU_FRAME_SETS] = units
            values[diagnostic_names.EST_CPU_BY_STAGE] = format_means(means)
        extra = self.command_drops.key_values()
        for slot in self.slots.values():
            extra += slot.drops.key_values() + slot.info_drops.key_values()
        self.diag_pub.publish(diagnostic_array(
            self, diagnostic_names.ESTIMATOR, level, message, values, extra=extra))


SWITCH_INTERVAL_S = 5e-4
"""
The interpreter's switch interval of a process that runs this node (s).

The worker, the cold start, the search and the executor share the interpreter: hand
it over every 0.5 ms, not Python's 5 ms (measured when image callbacks ran in the
executor beside the worker, one camera at 955 Hz: 52-60 % of the frames estimated
against 40-44 %; not measured again since the worker takes the images).
"""


def main(args=None) -> int:
    """Run the node (ros2 run trunk_vision shape_estimator)."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    return spin_node(ShapeEstimatorNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
