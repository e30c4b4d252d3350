"""
The closed loop seen from outside: goal and obstacles in, progress and latency out.

``LoopMonitor`` is a node the main job and the end-to-end benchmark run beside the
simulator, the estimator and the controller. It publishes the goal (PoseStamped) and
the obstacles (MarkerArray, transient local), and watches the loop without taking
part in it: frames (the first camera's camera_info, published with each image and
stamped alike; raw, only the header stamp is read), estimates, commands and the
simulator's ground truth (for evaluation only; nothing it computes is fed back). Per
frame stamp it keeps the time at which the frame, the estimate and the command
answering it arrived here, which gives the end-to-end latency and the drops at each
stage.

These topics come at the frame rate, so they are not spun by an executor, which
costs a wake-up per message: a thread takes what has arrived in batches every
``POLL_PERIOD``, and each message's arrival is the middleware's own time of receipt
(``received_timestamp``, system clock), set when it arrived whatever the thread was
doing. Only /diagnostics is on the monitor node's executor.

For a sequence of goals, ``set_goal`` publishes the next one, stamped with the loop's
clock (the last ground-truth stamp: sim time in lockstep), and ``GoalSequencer``
(ROS-free) decides from what the monitor saw when to move on and when to stop: the
tip converged (tolerance held for a while), the goal's time limit, the controller's
GOAL_UNREACHABLE on /diagnostics, or the cameras lost the robot (no estimate and the
controller HALTED_STALE_INPUT for longer than a bound).
"""

from dataclasses import dataclass
import enum
import math
import threading
import time
from typing import Dict, List, Optional, Sequence, Tuple

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
import numpy as np
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, JointState
from trunk_controller.controller import task_error
from trunk_kinematics import diagnostic_names, RobotConfig, rot_x, rot_y
from trunk_kinematics.ros_interface import (BASE_FRAME, DirectIntake, JointStateDecoder,
                                            LATCHED_QOS, RELIABLE_QOS, sphere_markers,
                                            stamp_of_raw_header, stamp_to_seconds)
from visualization_msgs.msg import MarkerArray


WATCH_QOS = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE,
                       history=HistoryPolicy.KEEP_LAST)
"""A watcher must lose nothing: a deep reader queue, so that a thread held up for a
while (the interpreter lock, a loaded machine) catches up instead of dropping states
(depth 10 lost ~100 of 600 true states under a CI load)."""

LIGHT_WATCH_QOS = QoSProfile(depth=5000, reliability=ReliabilityPolicy.BEST_EFFORT,
                             history=HistoryPolicy.KEEP_LAST)
"""The light watcher's estimates, commands and true states: best effort, so that the
watcher does not make the loop's writers dearer. A reliable reader costs a
JointState's writer 30-40 us per message, a best-effort one about 5 (the 955 Hz
loop: 41-45 us to one or two best-effort readers against 77 and 109 us to one or two
reliable ones, ``bench_publish``'s JointState with its reader's QoS changed,
2026-12-18, 18:20). The queue is as deep as the reliable one's, and on this host the
middleware's shared memory does not lose what a reader keeps up with."""

FRAME_WATCH_QOS = QoSProfile(depth=2000, reliability=ReliabilityPolicy.BEST_EFFORT,
                             history=HistoryPolicy.KEEP_LAST)
"""The frames' camera_info: best effort like its publisher, deep enough for 2 s at
955 Hz between two batches."""

POLL_PERIOD = 0.005
"""Seconds between two batches of the watched topics (their arrival times are the
middleware's, so this sets only how fresh the monitor's view is)."""

SIM_PUBLISHED = 'simulator frame sets published'
SIM_MISSED = 'simulator frames missed (behind the set rate)'
SIM_TIMEOUTS = 'simulator lockstep time-outs (unanswered)'
"""Rows of LoopMonitor.stage_counts that callers read by name."""


class Poller:
    """
    Take the watched topics' messages in batches in a thread, not through an executor.

    The subscriptions belong to a node of their own (a ``DirectIntake``'s, which no
    executor runs); every ``period`` the thread takes each one's messages until none
    is left and hands each to its handler with its arrival (s since the epoch, the
    middleware's ``received_timestamp``). The loop monitor and the fuzz campaign's
    watch use it.
    """

    def __init__(self, context, period: float = POLL_PERIOD,
                 name: str = 'trunk_monitor_watch') -> None:
        self.node = Node(name, context=context,
                         start_parameter_services=False, enable_rosout=False)
        self.period = float(period)
        self._intake = DirectIntake(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name='monitor_poll', daemon=True)
        self._thread.start()

    def add(self, msg_type, topic: str, qos: QoSProfile, handler, raw: bool) -> None:
        """Watch ``topic``: ``handler(message or bytes, arrival (s))`` for each message."""
        def hand_over(msg, info) -> None:
            received = info.get('received_timestamp') or 0
            handler(msg, received * 1e-9 if received > 0 else time.time())

        self._intake.subscribe(msg_type, topic, hand_over, qos, raw=raw, with_info=True)

    def poll(self) -> int:
        """Take and hand over every message that has arrived; return how many."""
        return self._intake.take()

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            try:
                self.poll()
            except Exception:  # a destroyed handle at shutdown: stop watching
                if self._stop.is_set():
                    return
                raise

    def stop(self) -> None:
        """Stop the thread (after its current batch) and destroy the node."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.node.destroy_node()


def goal_pose_msg(p_d: Sequence[float], stamp) -> PoseStamped:
    """Return a PoseStamped whose position and z axis are those of p_d."""
    from trunk_kinematics import quaternion_from_matrix

    R = rot_y(p_d[4]) @ rot_x(p_d[3])  # a = Ry(theta_y) Rx(theta_x) e_z
    x, y, z, w = quaternion_from_matrix(R)
    msg = PoseStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = BASE_FRAME
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in p_d[:3])
    msg.pose.orientation.x, msg.pose.orientation.y = float(x), float(y)
    msg.pose.orientation.z, msg.pose.orientation.w = float(z), float(w)
    return msg


class LoopMonitor(Node):
    """Publish goal and obstacles; record arrivals of images, estimates and commands."""

    def __init__(self, config: RobotConfig, p_d: Sequence[float],
                 obstacles: Sequence[Tuple[Sequence[float], float]] = (),
                 watch_images: bool = True, light: bool = False, **kwargs) -> None:
        """
        Create the publishers (latched) and the watching subscriptions.

        ``light``: estimates, commands and true states arrive as raw bytes, of which only
        the header's stamp is read, through best-effort readers (``LIGHT_WATCH_QOS``),
        so that watching a 955 Hz loop costs it and the loop's writers little CPU (the
        end-to-end benchmark); the true states are watched from the first
        ``true_error()`` (or ``watch_truth()``) on, not at the frame rate all along.
        In both modes a frame's arrival is that of the first camera's camera_info.
        """
        super().__init__('trunk_monitor', **kwargs)
        self.config = config
        self.model = config.model()
        self.names = self.model.joint_names()
        self._positions = JointStateDecoder(self.names, 'position')
        self._velocities = JointStateDecoder(self.names, 'velocity')
        self.p_d = np.asarray(p_d, dtype=float)
        self.obstacles = [(np.asarray(c, float), float(r)) for c, r in obstacles]
        self.lock = threading.Lock()
        self.image_wall: Dict[Tuple[int, int], float] = {}
        self.estimate_wall: Dict[Tuple[int, int], float] = {}
        self.command_wall: Dict[Tuple[int, int], float] = {}
        self.truth: List[Tuple[float, np.ndarray]] = []
        self.last_estimate: Optional[np.ndarray] = None
        self.last_command: Optional[np.ndarray] = None
        self.goal_pub = self.create_publisher(PoseStamped, 'trunk/goal_pose', LATCHED_QOS)
        self.obstacle_pub = self.create_publisher(MarkerArray, 'trunk/obstacles', LATCHED_QOS)
        self.light = bool(light)
        self._poller = Poller(self.context)
        watch = self._poller.add
        if watch_images:
            # the first camera's frames (every camera's frame of a set has its stamp),
            # timed by their camera_info: published right after the image with its
            # stamp, and no 64 KB copy for the watcher to take at the camera's rate
            watch(CameraInfo, f'{config.camera_names[0]}/camera_info', FRAME_WATCH_QOS,
                  self._on_image, raw=True)
        self._raw_truth: List[bytes] = []
        self._watching_truth = False
        if self.light:
            watch(JointState, 'trunk/joint_states', LIGHT_WATCH_QOS, self._on_raw_estimate,
                  raw=True)
            watch(JointState, 'trunk/velocity_command', LIGHT_WATCH_QOS,
                  self._on_raw_command, raw=True)
        else:
            # raw, read by JointStateDecoder: at 955 Hz rclpy's conversion of the three
            # would cost the main job's process 7 % of a core more (25 us each, the
            # README's publish block)
            watch(JointState, 'trunk/joint_states', WATCH_QOS, self._on_estimate, raw=True)
            watch(JointState, 'trunk/velocity_command', WATCH_QOS, self._on_command,
                  raw=True)
            watch(JointState, 'trunk/joint_states_true', WATCH_QOS, self._on_truth,
                  raw=True)
        self.diagnostics: Dict[str, Dict[str, str]] = {}
        self.controller_status: List[Tuple[float, str]] = []
        """(stamp (s, the controller's clock), status name) of each controller report."""
        self.estimate_times: List[float] = []
        """Stamps (s) of the estimates received, in arrival order."""
        self.judged_until: Optional[float] = None
        """Stamp (s) of the last true state ``converged_since`` looked at: the time its
        answer is measured to (more states may have come since)."""
        self.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics,
                                 RELIABLE_QOS)
        self.publish_setpoint()

    def loop_stamp(self):
        """
        Return the loop clock's now as a Time message: the last true state's stamp.

        Before any true state has arrived it is zero, so that a goal published at the
        start applies from the first state on, whatever clock the loop runs on.
        """
        from builtin_interfaces.msg import Time as TimeMsg

        with self.lock:
            t = self.truth[-1][0] if self.truth else 0.0
        sec = int(math.floor(t))
        return TimeMsg(sec=sec, nanosec=min(int(round((t - sec) * 1e9)), 999999999))

    def publish_setpoint(self) -> None:
        """(Re)publish the goal and the obstacles, stamped with the loop clock."""
        stamp = self.loop_stamp()
        self.goal_pub.publish(goal_pose_msg(self.p_d, stamp))
        self.obstacle_pub.publish(sphere_markers(self.obstacles, stamp, replace=True))

    def set_goal(self, p_d: Sequence[float]) -> None:
        """Publish a new goal (the obstacles stay); convergence is watched afresh."""
        with self.lock:
            self.p_d = np.asarray(p_d, dtype=float)
            # watch convergence from the states that arrive from now on
            self._goal_index = len(self.truth)
            self._conv_tol = None
        self.goal_pub.publish(goal_pose_msg(self.p_d, self.loop_stamp()))

    def destroy_node(self) -> None:
        """Stop watching (the polling thread and its node), then destroy the node."""
        self._poller.stop()
        super().destroy_node()

    # -- handlers of the polled topics: cheap, they only note what arrived when
    def _on_image(self, raw: bytes, arrival: float) -> None:
        key = stamp_of_raw_header(raw)
        with self.lock:
            self.image_wall.setdefault(key, arrival)

    def _on_raw_estimate(self, raw: bytes, arrival: float) -> None:
        key = stamp_of_raw_header(raw)
        with self.lock:
            self.estimate_wall.setdefault(key, arrival)
            self.estimate_times.append(key[0] + 1e-9 * key[1])

    def _on_raw_command(self, raw: bytes, arrival: float) -> None:
        key = stamp_of_raw_header(raw)
        with self.lock:
            self.command_wall.setdefault(key, arrival)

    def _on_raw_truth(self, raw: bytes, arrival: float) -> None:
        with self.lock:
            self._raw_truth.append(raw)

    def watch_truth(self) -> None:
        """Light mode: subscribe to the true states now (they were not watched so far)."""
        if self.light and not self._watching_truth:
            self._watching_truth = True
            self._poller.add(JointState, 'trunk/joint_states_true', LIGHT_WATCH_QOS,
                             self._on_raw_truth, raw=True)

    def _decode_truth(self) -> None:
        """Decode the true states that came raw (light mode) into ``truth``."""
        with self.lock:
            pending, self._raw_truth = self._raw_truth, []
        decoded = []
        for raw in pending:
            got = self._decoded(raw, self._positions)
            if got is not None and got[2] is None:
                decoded.append((stamp_to_seconds(got[0]), got[1]))
        with self.lock:
            self.truth.extend(decoded)

    @staticmethod
    def _decoded(raw: bytes, decoder: JointStateDecoder):
        """Return ``decoder.decode(raw)``, or None for bytes that are not a JointState."""
        try:
            return decoder.decode(raw)
        except Exception:  # noqa: B902 - rclpy raises several kinds; not one of the loop's
            return None

    def _on_estimate(self, raw: bytes, arrival: float) -> None:
        got = self._decoded(raw, self._positions)
        if got is None:
            return
        stamp, q, problem = got
        with self.lock:
            self.estimate_wall.setdefault((stamp.sec, stamp.nanosec), arrival)
            if problem is None:
                self.last_estimate = q
                self.estimate_times.append(stamp_to_seconds(stamp))

    def _on_command(self, raw: bytes, arrival: float) -> None:
        got = self._decoded(raw, self._velocities)
        if got is None:
            return
        stamp, v, problem = got
        with self.lock:
            self.command_wall.setdefault((stamp.sec, stamp.nanosec), arrival)
            if problem is None:
                self.last_command = v

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        with self.lock:
            for status in msg.status:
                values = {kv.key: kv.value for kv in status.values}
                self.diagnostics[status.name] = {'message': status.message, **values}
                status_key = diagnostic_names.STATUS
                if status.name == diagnostic_names.CONTROLLER and status_key in values:
                    self.controller_status.append(
                        (stamp_to_seconds(msg.header.stamp), values[status_key]))

    def _on_truth(self, raw: bytes, arrival: float) -> None:
        got = self._decoded(raw, self._positions)
        if got is not None and got[2] is None:
            with self.lock:
                self.truth.append((stamp_to_seconds(got[0]), got[1]))

    # -- what the main job asks
    def true_error(self) -> Optional[Tuple[float, float, float]]:
        """Return (sim time, tip position error (m), direction error (rad)), or None."""
        if self.light:
            self.watch_truth()
            self._decode_truth()
        with self.lock:
            if not self.truth:
                return None
            t, q = self.truth[-1]
        e = task_error(self.model.task_pose(q), self.p_d)
        return t, float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))

    def converged_since(self, position_tol: float, angle_tol: float) -> Optional[float]:
        """
        Return how long (sim s) the true tip has stayed within tolerance, or None.

        Incremental: each call looks only at the true states that arrived since the
        last one (a rescan of thousands of states per poll starved the executor
        thread of the interpreter and lost messages).
        """
        tol = (position_tol, angle_tol)
        with self.lock:
            if getattr(self, '_conv_tol', None) != tol:
                self._conv_tol, self._conv_start = tol, None
                self._conv_index = getattr(self, '_goal_index', 0)
            new = self.truth[self._conv_index:]
            self._conv_index = len(self.truth)
            if self.truth:
                self.judged_until = self.truth[-1][0]
        for t, q in new:
            e = task_error(self.model.task_pose(q), self.p_d)
            if np.linalg.norm(e[:3]) < position_tol and np.linalg.norm(e[3:]) < angle_tol:
                if self._conv_start is None:
                    self._conv_start = t
            else:
                self._conv_start = None
        if self._conv_start is None or self.judged_until is None:
            return None
        return self.judged_until - self._conv_start

    def counts(self) -> Dict[str, int]:
        """Return how many images, estimates, commands and true states arrived."""
        with self.lock:
            return {'images': len(self.image_wall), 'estimates': len(self.estimate_wall),
                    'commands': len(self.command_wall),
                    'truth': len(self.truth) + len(self._raw_truth)}

    def stage_counts(self) -> Dict[str, object]:
        """
        Return the frames at each stage of the loop, from the nodes' last /diagnostics.

        The simulator: frame sets published, periods of the set rate it missed (real
        time), and frames it advanced without their answer (lockstep: the command
        did not come within lockstep_timeout). The estimator: images received (every
        camera), images replaced in its queue of one before the worker took them
        (dropped: the worker was busy), frame sets estimated and estimates
        published. The controller:
        estimates received, commands answering them, and watchdog zeros. Counts
        since each node started (int); nan where a node has not reported.
        """
        with self.lock:
            diag = {k: dict(v) for k, v in self.diagnostics.items()}
        sim = diag.get(diagnostic_names.SIMULATOR, {})
        est = diag.get(diagnostic_names.ESTIMATOR, {})
        ctl = diag.get(diagnostic_names.CONTROLLER, {})

        def num(d: Dict[str, str], key: str) -> float:
            try:
                return float(d[key])
            except (KeyError, ValueError):
                return math.nan

        def total(key) -> float:
            return sum((num(est, key(c)) for c in self.config.camera_names),
                       0.0) if est else math.nan

        d = diagnostic_names
        commands, watchdog = num(ctl, d.CTL_COMMANDS), num(ctl, d.CTL_WATCHDOG_COMMANDS)
        counts = {
            SIM_PUBLISHED: num(sim, d.SIM_FRAMES),
            SIM_MISSED: num(sim, d.SIM_FRAMES_MISSED),
            SIM_TIMEOUTS: num(sim, d.SIM_LOCKSTEP_TIMEOUTS),
            'estimator images received': total(d.est_received),
            'estimator images dropped (replaced before use)': total(d.est_replaced),
            'estimator frame sets estimated': num(est, d.EST_FRAME_SETS),
            'estimator estimates published': num(est, d.EST_PUBLISHED),
            'controller estimates received': num(ctl, d.CTL_ESTIMATES),
            'controller commands answering estimates': commands - watchdog,
            'controller watchdog zero commands': watchdog,
        }
        # counts read as counts (the summary prints floats to 4 digits)
        return {k: int(v) if math.isfinite(v) else v for k, v in counts.items()}

    def latency_stats(self, skip_first: int = 0) -> Dict[str, float]:
        """
        Return end-to-end figures per image stamp, in ms and counts.

        latency = arrival here of the command answering an image - arrival here of
        that image (both the middleware's times of receipt here, one clock); stages
        count the images that got an estimate and a command.
        """
        with self.lock:
            images = dict(self.image_wall)
            estimates = dict(self.estimate_wall)
            commands = dict(self.command_wall)
        keys = sorted(images)[skip_first:]
        lat = np.array([commands[k] - images[k] for k in keys if k in commands]) * 1e3
        est_lat = np.array([estimates[k] - images[k] for k in keys if k in estimates]) * 1e3
        out = {
            'images': len(keys),
            'estimated': int(sum(k in estimates for k in keys)),
            'commanded': int(sum(k in commands for k in keys)),
        }
        if lat.size:
            out.update({'latency_ms_median': float(np.median(lat)),
                        'latency_ms_p99': float(np.percentile(lat, 99)),
                        'latency_ms_max': float(lat.max())})
        if est_lat.size:
            out.update({'image_to_estimate_ms_median': float(np.median(est_lat)),
                        'image_to_estimate_ms_p99': float(np.percentile(est_lat, 99))})
        if len(keys) >= 2:
            span = images[keys[-1]] - images[keys[0]]
            out['image_rate_hz'] = (len(keys) - 1) / span if span > 0 else math.nan
        return out


class GoalOutcome(enum.Enum):
    """How one goal of the main job's sequence ended."""

    CONVERGED = 'converged'
    """The true tip held the tolerance for the hold time."""
    TIME_LIMIT = 'time limit'
    """The goal's time limit passed first (the sequence goes on)."""
    UNREACHABLE = 'goal unreachable'
    """The controller reported GOAL_UNREACHABLE (the sequence stops)."""
    ROBOT_LOST = 'robot lost'
    """No valid estimate and the controller halted on stale input for longer than the
    bound: the cameras lost the robot (the sequence stops)."""
    WALL_LIMIT = 'wall-clock limit'
    """The run's wall-clock limit passed (the sequence stops)."""


@dataclass
class GoalRecord:
    """One goal of the sequence: what it was and how it ended (loop clock, s)."""

    index: int
    p_d: np.ndarray
    start: float
    end: float = math.nan
    outcome: Optional[GoalOutcome] = None
    held: float = 0.0
    """How long the tolerance had held when the goal ended (s)."""


class GoalSequencer:
    """
    Decide, from what the loop monitor saw, when to move to the next goal or stop.

    ROS-free: ``update`` is given the loop clock's now (the last true state's stamp),
    how long the true tip has been within tolerance, the controller statuses reported
    since the last call (stamped with the controller's clock), the stamp of the last
    valid estimate and the wall clock. The current goal ends when the tolerance has
    held for ``hold`` (CONVERGED), when ``goal_time`` has passed since it started
    (TIME_LIMIT; the next goal follows), when the controller reports
    GOAL_UNREACHABLE for it while the tip is not within tolerance (UNREACHABLE), or
    when there has been no valid estimate, with the controller reporting
    HALTED_STALE_INPUT, for ``stale_limit`` s of the loop clock or ``stale_wall``
    s of the wall clock (ROBOT_LOST; in lockstep the loop clock itself slows down
    when nothing answers the frames, hence the wall bound; before the first valid
    estimate of the run only the wall bound applies, since the estimator may still
    be starting while a real-time loop clock runs on). The last two stop the
    sequence, as does ``wall_limit``.
    """

    def __init__(self, goals: Sequence[np.ndarray], goal_time: float, hold: float,
                 stale_limit: float = 2.0, stale_wall: float = 20.0,
                 wall_limit: float = math.inf) -> None:
        """Start before the first goal; ``start`` begins it."""
        if len(goals) == 0:
            raise ValueError('a goal sequence needs at least one goal')
        self.goals = [np.asarray(g, dtype=float) for g in goals]
        self.goal_time, self.hold = float(goal_time), float(hold)
        self.stale_limit, self.stale_wall = float(stale_limit), float(stale_wall)
        self.wall_limit = float(wall_limit)
        self.records: List[GoalRecord] = []
        self.finished = False
        self._wall_start = math.nan
        self._stale_since: Optional[Tuple[float, float]] = None

    @property
    def current(self) -> Optional[GoalRecord]:
        """Return the goal being regulated to (None before start and once finished)."""
        return None if self.finished or not self.records else self.records[-1]

    def start(self, t: float, wall: float) -> np.ndarray:
        """Begin the first goal at loop time ``t``; return it."""
        self._wall_start = wall
        self.records = [GoalRecord(0, self.goals[0], t)]
        return self.goals[0]

    def stop_reason(self) -> Optional[GoalOutcome]:
        """Return why the sequence stopped early (None when every goal was run)."""
        if not self.records:
            return None
        last = self.records[-1].outcome
        return last if last in (GoalOutcome.UNREACHABLE, GoalOutcome.ROBOT_LOST,
                                GoalOutcome.WALL_LIMIT) else None

    def all_converged(self) -> bool:
        """Tell whether every goal of the sequence converged."""
        return len(self.records) == len(self.goals) and all(
            r.outcome is GoalOutcome.CONVERGED for r in self.records)

    def update(self, t: Optional[float], held: Optional[float],
               statuses: Sequence[Tuple[float, str]], last_estimate: Optional[float],
               wall: float) -> Optional[np.ndarray]:
        """
        Look at the loop; return the next goal to publish when one starts, else None.

        Parameters
        ----------
        t : float or None
            Loop clock now (s): the last true state's stamp; None before any.
        held : float or None
            How long the true tip has been within tolerance of the current goal (s).
        statuses : sequence of (stamp (s), status name)
            Controller reports received since the last call.
        last_estimate : float or None
            Stamp of the last valid estimate (s).
        wall : float
            Wall clock now (s, monotonic).

        """
        goal = self.current
        if goal is None:
            return None
        if wall - self._wall_start > self.wall_limit:
            return self._end(goal, t, held, GoalOutcome.WALL_LIMIT, stop=True)
        if t is None:
            return None
        if held is not None and held >= self.hold:
            return self._end(goal, t, held, GoalOutcome.CONVERGED)
        within = held is not None
        # statuses stamped after the goal started speak of this goal
        mine = [s for stamp, s in statuses if stamp > goal.start]
        if 'GOAL_UNREACHABLE' in mine and not within:
            return self._end(goal, t, held, GoalOutcome.UNREACHABLE, stop=True)
        if mine:
            stale = mine[-1] == 'HALTED_STALE_INPUT'
            if stale and self._stale_since is None:
                self._stale_since = (t, wall)
            elif not stale:
                self._stale_since = None
        if self._stale_since is not None:
            since = max(self._stale_since[0],
                        -math.inf if last_estimate is None else last_estimate)
            # before the first estimate the estimator may still be starting (its
            # kernels, its first cold start): only the wall bound applies then
            lost_by_loop = last_estimate is not None and t - since >= self.stale_limit
            if lost_by_loop or wall - self._stale_since[1] >= self.stale_wall:
                return self._end(goal, t, held, GoalOutcome.ROBOT_LOST, stop=True)
        if t - goal.start >= self.goal_time:
            return self._end(goal, t, held, GoalOutcome.TIME_LIMIT)
        return None

    def _end(self, goal: GoalRecord, t: Optional[float], held: Optional[float],
             outcome: GoalOutcome, stop: bool = False) -> Optional[np.ndarray]:
        goal.end = goal.start if t is None else t
        goal.outcome, goal.held = outcome, held or 0.0
        self._stale_since = None
        if stop or goal.index + 1 == len(self.goals):
            self.finished = True
            return None
        self.records.append(GoalRecord(goal.index + 1, self.goals[goal.index + 1], goal.end))
        return self.goals[goal.index + 1]
