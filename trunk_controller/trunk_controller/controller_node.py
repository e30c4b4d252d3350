"""
trunk_controller: regulate the trunk's tip to a goal pose from the joint estimate.

One command per estimate: each JointState on trunk/joint_states (the vision
estimate) gives one velocity command at once, stamped with the estimate's stamp,
computed by ``SetpointController.step`` (paper [34] with a filtered pseudoinverse,
limits and null-space subtasks). With ``command_mode: timer`` a timer at
``command_rate`` answers the newest estimate instead (src/bench_loop.py compares the
two). The estimates are taken and answered by a thread of the node's own
(``DirectIntake``), not through the executor, or, in one process with the estimator
(trunk_system's estimator_controller), handed over by its worker
(``take_estimate``); a thread of its own runs the watchdog, which zeroes the
command when estimates stop; the goal, obstacle, parameter and diagnostics
callbacks run in the executor; all hold one lock. The time the robot is held
so (or by stale estimates) does not count towards GOAL_UNREACHABLE: the core's stall
window starts again with the next accepted estimate.

Subscriptions
-------------
trunk/joint_states (sensor_msgs/JointState, position = q), reliable depth 10 (not
    subscribed with ``subscribe_estimates=False``: estimator_controller).
    Refused (counted, zero command): wrong names or length, non-finite values, a
    malformed stamp (sec < 0 or nanosec >= 1e9; the zero command then carries the
    clock's now), a stamp later than the node clock by more than future_tolerance
    (once the clock has started),
    one before the last accepted estimate's (unless the node clock itself went back
    since: a restarted simulation or bag, after which the stamps start again), one
    older than input_timeout.
trunk/goal_pose (geometry_msgs/PoseStamped in trunk_base), transient local depth 1:
    p_d from the position and the z axis of the orientation; non-finite values, a
    zero quaternion, a position beyond goal_max_distance or another frame are
    refused with a reason (the last good goal stays). Goals are logged when they
    change, at most once a second, and counted.
trunk/obstacles (visualization_msgs/MarkerArray of SPHERE markers in trunk_base),
    transient local depth 1: replaces the set; markers in another frame refuse the
    whole message; spheres beyond obstacle_max_distance (centre or radius) are
    refused, and those beyond the first max_obstacles ignored, each counted.

Every refused message is counted in /diagnostics and warned about (rate-limited);
no callback raises.

Publications
------------
trunk/velocity_command (sensor_msgs/JointState, velocity = qdot, names phi1,
    kappa1, ...), reliable depth 10: one per estimate received, with its stamp; zero
    when the estimate is refused or there is no goal yet; and, while no valid
    estimate has been received for input_timeout (by the node clock at receipt,
    whatever the stamps), zeros every watchdog_period (stamped with the node clock's
    now) until estimates return. Always finite and within velocity_limits.
velocity_controller/commands (std_msgs/Float64MultiArray), when
    publish_group_command is true: the same vector, for a ros2_control
    JointGroupVelocityController (remap the topic to the controller's).
/diagnostics (diagnostic_msgs/DiagnosticArray): status, ||e||, condition number of
    J, smallest singular value, minimum clearance, velocity scaling, limited joints,
    counts of estimates, commands, goals, refused input.

Parameters
----------
The shared robot description (read only, from the /** section), and the table
CONTROLLER_NODE_PARAMETERS (the core's CONTROLLER_PARAMETERS and the node's own:
names, defaults, ranges and descriptions; the README lists them): start values are
checked at start (a bad or unknown name stops the node with one line naming it),
changes are validated on set (refused with the reason) and applied after set,
without rebuilding the controller (its stall history stays).

The node clock may be simulated time (use_sim_time); every age and timer uses it.

"""

import math
import threading
import time
from typing import Callable, Collection, List, Optional, Tuple

from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trunk_kinematics import diagnostic_names
from trunk_kinematics.params import ParamSpec, ParamTable, ParamType
from trunk_kinematics.ros_interface import (BASE_FRAME, checked_vector, clock_ns,
                                            declare_robot_parameters,
                                            declare_table, diagnostic_array, DirectIntake,
                                            DropCounter, holding, JointStateDecoder,
                                            JointStateEncoder, LATCHED_QOS,
                                            refuse_unknown_parameters,
                                            RELIABLE_QOS, spheres_from_markers, spin_node,
                                            time_msg, watch_table)
from visualization_msgs.msg import MarkerArray

from .controller import (CONTROLLER_PARAMETERS, ControllerConfig, ControllerOutput,
                         ControllerStatus, goal_from_pose, GoalStatus, NODE_NAME,
                         SetpointController, zero_output)
from .kernels import warm_up

_LEVEL = {
    ControllerStatus.CONVERGING: DiagnosticStatus.OK,
    ControllerStatus.CONVERGED: DiagnosticStatus.OK,
    ControllerStatus.NEAR_SINGULARITY: DiagnosticStatus.WARN,
    ControllerStatus.AT_LIMIT: DiagnosticStatus.WARN,
    ControllerStatus.GOAL_UNREACHABLE: DiagnosticStatus.WARN,
    ControllerStatus.NO_GOAL: DiagnosticStatus.WARN,
    ControllerStatus.HALTED_STALE_INPUT: DiagnosticStatus.ERROR,
    ControllerStatus.HALTED_INVALID_INPUT: DiagnosticStatus.ERROR,
}

_NODE_PARAMETERS = [
    ParamSpec('input_timeout', ParamType.FLOAT, 0.1,
              'No valid estimate received for this long (by the node clock at receipt; an '
              'estimate stamped longer ago counts as none) -> zero command (s).',
              range=(1e-3, 60.0)),
    ParamSpec('future_tolerance', ParamType.FLOAT, 0.5,
              'An estimate stamped later than the node clock by more than this is refused '
              '(s).', range=(0.0, 60.0)),
    ParamSpec('publish_group_command', ParamType.BOOL, False,
              'Also publish qdot as std_msgs/Float64MultiArray on '
              'velocity_controller/commands.'),
    ParamSpec('max_obstacles', ParamType.INT, 64,
              'Obstacle spheres beyond this many in one message are ignored, with a '
              'warning.', range=(0, 100000)),
    ParamSpec('obstacle_max_distance', ParamType.FLOAT, 10.0,
              'Spheres whose centre lies farther from the base, or whose radius is larger, '
              'are refused (m).', range=(0.0, 1e6)),
    ParamSpec('goal_max_distance', ParamType.FLOAT, 10.0,
              'Goals whose position lies farther from the base are refused (m).',
              range=(0.0, 1e6)),
    ParamSpec('command_mode', ParamType.STR, 'estimate',
              "'estimate': one command per estimate, at once; 'timer': a timer at "
              'command_rate answers the newest estimate received since its last tick (older '
              'ones are skipped).', read_only=True, choices=('estimate', 'timer')),
    ParamSpec('command_rate', ParamType.FLOAT, 955.0,
              "Rate of the command timer in 'timer' mode (Hz).", read_only=True,
              range=(0.1, 1e5)),
    ParamSpec('watchdog_period', ParamType.FLOAT, 0.02,
              'Period of the watchdog and of its zero commands (s of the node clock).',
              read_only=True,
              range=(1e-3, 10.0)),
    ParamSpec('diagnostics_period', ParamType.FLOAT, 1.0, 'Period of /diagnostics (s).',
              read_only=True, range=(0.01, 3600.0)),
]

CONTROLLER_NODE_PARAMETERS = ParamTable(list(CONTROLLER_PARAMETERS) + _NODE_PARAMETERS)
"""The node's parameters: the core's (CONTROLLER_PARAMETERS) and the node's own."""

_GOAL_LOG_PERIOD = 1.0
"""At most one goal line per this many seconds (wall clock); a goal flood is counted."""


class ControllerNode(Node):
    """Turns joint estimates into velocity commands towards the goal pose."""

    def __init__(self, subscribe_estimates: bool = True,
                 foreign_parameters: Collection[str] = (), **kwargs) -> None:
        """
        Declare parameters, build the controller, create the endpoints.

        ``subscribe_estimates`` False: no trunk/joint_states subscription; the
        estimates come from a node of the same process through ``take_estimate``.
        ``foreign_parameters``: names given to the process that belong to such a node
        (not refused here as unknown). Other keyword arguments go to rclpy's Node.
        """
        super().__init__(NODE_NAME, **kwargs)
        self.config = declare_robot_parameters(self)
        self.model = self.config.model()
        warm_up()  # load the compiled kernels now, not in the first callbacks
        self.names = self.model.joint_names()
        self.command_encoder = JointStateEncoder(self.names, velocity=True)
        self.estimate_decoder = JointStateDecoder(self.names, 'position')
        # q_r's default is the robot's reference pose, of the robot's size
        self.table = CONTROLLER_NODE_PARAMETERS.replace(
            'q_r', default=tuple(float(v) for v in self.config.q_ref),
            length=self.model.n_joints)
        self.parameter_table = self.table   # the README's rows (trunk_system.param_docs)
        values = declare_table(self, self.table)
        try:
            self.controller = SetpointController.from_config(
                self.model, self._core_config(values), self.config.body_radius)
        except ValueError as err:
            raise ValueError(f'controller parameters: {err}') from None
        self.input_timeout = values['input_timeout']
        self.future_tolerance = values['future_tolerance']
        self.publish_group = values['publish_group_command']
        self.max_obstacles = values['max_obstacles']
        self.obstacle_max_distance = values['obstacle_max_distance']
        self.goal_max_distance = values['goal_max_distance']
        # the estimates are answered in a thread of their own (the intake below); every
        # other callback runs in the executor, and each holds this lock throughout
        self._lock = threading.Lock()
        watch_table(self, self.table, self._locked(self._apply), validate=self._validate)
        refuse_unknown_parameters(self, allowed_names=foreign_parameters)

        self.goal: Optional[np.ndarray] = None
        self.goals = 0
        self._logged_goal: Optional[np.ndarray] = None
        self._goal_logged_at = -math.inf
        self.obstacles = []
        self.last_stamp_ns: Optional[int] = None
        """Stamp (ns) of the last accepted estimate (estimates must not go back before it)."""
        self.last_receipt_ns: Optional[int] = None
        """Node clock (ns) when the last accepted estimate was received (the watchdog's)."""
        self.last: ControllerOutput = zero_output(self.model.n_joints,
                                                  ControllerStatus.NO_GOAL)
        self.received = 0
        self.commands = 0
        self.watchdog_commands = 0
        self._held = False
        """A zero command went out for stale input since the last accepted estimate."""
        self.clock_restarts = 0
        """Times the node clock was found to have gone back (the stamps start again)."""
        self.estimate_drops = DropCounter(self, 'joint_states')
        self.goal_drops = DropCounter(self, 'goal_pose')
        self.obstacle_drops = DropCounter(self, 'obstacle markers')

        self.command_pub = self.create_publisher(JointState, 'trunk/velocity_command',
                                                 RELIABLE_QOS)
        self.group_pub = self.create_publisher(Float64MultiArray,
                                               'velocity_controller/commands', RELIABLE_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', RELIABLE_QOS)
        # the estimates are taken by a thread of the node's own, not through the executor
        # (whose Python wait-set rebuild per callback cost as much as the answer)
        self.intake = DirectIntake(self)
        if subscribe_estimates:
            # raw: the stamp and q are read from the bytes (JointStateDecoder)
            self.intake.subscribe(JointState, 'trunk/joint_states',
                                  self._locked(self.on_estimate), RELIABLE_QOS, raw=True)
        self.command_listeners: List[Callable[[TimeMsg, np.ndarray], None]] = []
        """Called with (stamp, qdot) after each command is published (same process)."""
        self.create_subscription(PoseStamped, 'trunk/goal_pose', self._locked(self.on_goal),
                                 LATCHED_QOS)
        self.create_subscription(MarkerArray, 'trunk/obstacles',
                                 self._locked(self.on_obstacles), LATCHED_QOS)
        self.command_mode = values['command_mode']
        self._pending: Optional[tuple] = None     # (stamp, q, problem), 'timer' mode
        self.skipped = 0
        if self.command_mode == 'timer':
            self.create_timer(1.0 / values['command_rate'], self._locked(self._on_command_timer))
        self.create_timer(values['diagnostics_period'], self._locked(self.publish_diagnostics))
        self._running = True
        self._worker = None
        if subscribe_estimates:
            self._worker = threading.Thread(target=self._take_estimates, name='estimates',
                                            daemon=True)
            self._worker.start()
        self._stopping = threading.Event()
        self._watchdog = threading.Thread(target=self._run_watchdog, name='watchdog',
                                          args=(values['watchdog_period'],), daemon=True)
        self._watchdog.start()
        self.get_logger().info(
            f'trunk_controller: {self.model.n_sections} sections, lambda = '
            f'{self.controller.lam:g} 1/s, subtask {self.controller.subtask}, '
            f'input_timeout {self.input_timeout:g} s')

    def _locked(self, callback):
        """Return ``callback`` made to hold the node's lock while it runs."""
        return holding(self._lock, callback)

    def _take_estimates(self) -> None:
        """Answer the estimates as they come (the intake's thread; never raises)."""
        while self._running and self.intake.serve(0.1, 'estimates'):
            pass

    def _run_watchdog(self, period: float) -> None:
        """
        Run ``watchdog`` every ``period`` s of the node clock, under the lock (never raises).

        A thread of its own, not an executor timer: each wake-up of rclpy's executor
        cost 1.2 ms of this node's interpreter (6 % of a core at 50 Hz). It looks at the
        node clock every half period of wall time and runs the watchdog once that clock
        has moved a period on, as a timer on the clock would: with sim time, not while
        the clock stands (a lockstep frame waiting for its answer, which a zero command
        stamped with it would give), nor before it has started.
        """
        period_ns = int(period * 1e9)
        last = None
        while not self._stopping.wait(period / 2.0):
            try:
                now = clock_ns(self.get_clock())
                if now == 0 or (last is not None and 0 <= now - last < period_ns):
                    continue
                # a clock that jumped a period or more on owes one more run (a timer's
                # catch-up), not one per period it jumped
                if last is None or now < last:
                    last = now
                else:
                    last = max(last + period_ns, now - period_ns)
                with self._lock:
                    self.watchdog()
            except Exception as err:  # noqa: B902 - the watchdog must survive anything
                if not self.context.ok():
                    return
                self.get_logger().error(f'watchdog failed: {err}', throttle_duration_sec=2.0)

    def destroy_node(self) -> bool:
        """Stop the estimates' and the watchdog's threads, then destroy the node."""
        self._running = False
        self._stopping.set()
        self.intake.wake()
        if self._worker is not None:
            self._worker.join(timeout=2.0)
        self._watchdog.join(timeout=2.0)
        return super().destroy_node()

    # ------------------------------------------------------------- parameters
    @staticmethod
    def _core_config(values: dict, base: Optional[ControllerConfig] = None
                     ) -> ControllerConfig:
        """Return the core's config from (coerced) parameter values over ``base``."""
        core = {k: v for k, v in values.items() if k in CONTROLLER_PARAMETERS}
        if base is None:
            return ControllerConfig(**core)
        return base.replaced(**core)

    def _validate(self, changes: dict) -> Optional[str]:
        """On set: refuse a change the core cannot take (rules that need the robot)."""
        reason = self.controller.check(self._core_config(changes, self.controller.config))
        return None if reason is None else f'controller parameters: {reason}'

    def _apply(self, changes: dict) -> None:
        """After set: reconfigure the core in place (its stall history stays)."""
        if any(k in CONTROLLER_PARAMETERS for k in changes):
            self.controller.configure(self._core_config(changes, self.controller.config))
        self.input_timeout = changes.get('input_timeout', self.input_timeout)
        self.future_tolerance = changes.get('future_tolerance', self.future_tolerance)
        self.publish_group = changes.get('publish_group_command', self.publish_group)
        self.max_obstacles = changes.get('max_obstacles', self.max_obstacles)
        self.obstacle_max_distance = changes.get('obstacle_max_distance',
                                                 self.obstacle_max_distance)
        self.goal_max_distance = changes.get('goal_max_distance', self.goal_max_distance)

    # ------------------------------------------------------------- inputs
    def on_goal(self, msg: PoseStamped) -> None:
        """Take a new goal pose; refuse a bad one with a reason (the old one stays)."""
        try:
            self._take_goal(msg)
        except Exception as err:  # noqa: B902 - nothing may raise out of a callback
            self.goal_drops.drop_error(err)

    def _take_goal(self, msg: PoseStamped) -> None:
        if msg.header.frame_id not in ('', BASE_FRAME):
            self.goal_drops.drop(f'frame {msg.header.frame_id!r} is not {BASE_FRAME}')
            return
        p, o = msg.pose.position, msg.pose.orientation
        p_d, status = goal_from_pose([p.x, p.y, p.z], [o.x, o.y, o.z, o.w])
        if status is not GoalStatus.OK:
            reason = ('zero quaternion' if status is GoalStatus.ZERO_QUATERNION
                      else 'non-finite value')
            self.goal_drops.drop(reason)
            return
        if float(np.linalg.norm(p_d[:3])) > self.goal_max_distance:
            self.goal_drops.drop('position beyond goal_max_distance')
            return
        self.goal = p_d
        self.goals += 1
        self._log_goal()

    def _log_goal(self) -> None:
        """Log the goal when it changed, at most once per _GOAL_LOG_PERIOD (wall clock)."""
        if self.goal is None or (self._logged_goal is not None
                                 and np.array_equal(self.goal, self._logged_goal)):
            return
        now = time.monotonic()
        if now - self._goal_logged_at < _GOAL_LOG_PERIOD:
            return   # the diagnostics timer logs the latest one later
        self._goal_logged_at = now
        self._logged_goal = self.goal.copy()
        self.get_logger().info(f'goal p_d = {np.array2string(self.goal, precision=4)} '
                               f'({self.goals} goals so far)')

    def on_obstacles(self, msg: MarkerArray) -> None:
        """Take the obstacle spheres (refused markers counted; another frame: all)."""
        try:
            self._take_obstacles(msg)
        except Exception as err:  # noqa: B902 - nothing may raise out of a callback
            self.obstacle_drops.drop_error(err)

    def _take_obstacles(self, msg: MarkerArray) -> None:
        frames = {m.header.frame_id for m in msg.markers} - {'', BASE_FRAME}
        if frames:
            self.obstacle_drops.drop(f'frame {sorted(frames)[0]!r} is not {BASE_FRAME}')
            return
        spheres, refused = spheres_from_markers(msg)
        for _ in range(refused):
            self.obstacle_drops.drop('not a finite ADD SPHERE')
        near = []
        for centre, radius in spheres:
            if float(np.linalg.norm(centre)) > self.obstacle_max_distance or \
                    radius > self.obstacle_max_distance:
                self.obstacle_drops.drop('beyond obstacle_max_distance')
            else:
                near.append((centre, radius))
        if len(near) > self.max_obstacles:
            self.obstacle_drops.drop('beyond max_obstacles', len(near) - self.max_obstacles)
            near = near[:self.max_obstacles]
        self.obstacles = near

    def on_estimate(self, raw: bytes) -> None:
        """
        Answer one estimate at once, or keep it for the command timer ('timer' mode).

        ``raw``: a serialized JointState. Bytes that are not one are counted and not
        answered (the watchdog stops the robot once no valid estimate comes).
        """
        try:
            stamp, q, problem = self.estimate_decoder.decode(raw)
        except Exception as err:  # noqa: B902 - nothing may raise out of a callback
            self.estimate_drops.drop_error(err)
            return
        self._on_estimate(stamp, q, problem)

    def take_estimate(self, stamp: TimeMsg, q: np.ndarray) -> None:
        """
        Answer an estimate handed over by a node of the same process (its q, its stamp).

        As ``on_estimate``, without the message (q is checked as a message's would be):
        called in the handing node's thread, under this node's lock.
        """
        q, problem = checked_vector(q, self.model.n_joints)
        with self._lock:
            self._on_estimate(stamp, q, problem)

    def _on_estimate(self, stamp: TimeMsg, q: Optional[np.ndarray], problem) -> None:
        self.received += 1
        if self.command_mode == 'timer':
            if self._pending is not None:
                self.skipped += 1
            self._pending = (stamp, q, problem)
            return
        self._command(stamp, q, problem)

    def _on_command_timer(self) -> None:
        """'timer' mode: answer the newest estimate received since the last tick."""
        pending, self._pending = self._pending, None
        if pending is not None:
            self._command(*pending)

    def _command(self, stamp: TimeMsg, q: Optional[np.ndarray], problem) -> None:
        """
        Publish one command for one estimate (zero when invalid, stale or no goal).

        ``problem``: why q was refused (a JointStateProblem), or None.
        """
        now_ns = clock_ns(self.get_clock())
        try:
            out, stamp = self._answer(stamp, q, problem, now_ns)
        except Exception as err:  # noqa: B902 - nothing may raise out of a callback
            self.estimate_drops.drop_error(err)
            out = self._zero(ControllerStatus.HALTED_INVALID_INPUT)
            stamp = time_msg(now_ns)
        self._publish(out, stamp)

    def _answer(self, stamp_msg: TimeMsg, q: Optional[np.ndarray], problem,
                now_ns: int) -> Tuple[ControllerOutput, TimeMsg]:
        """
        Return the command for one estimate and the stamp it carries.

        The stamp and the node clock (``now_ns``) are compared as integer nanoseconds
        of the node clock (the stamp is taken to be of that clock, as rclpy's Time of
        it would be): rclpy's Time and Duration objects had cost this answer about
        30 us at each estimate.
        """
        sec, nanosec = stamp_msg.sec, stamp_msg.nanosec
        if sec < 0 or nanosec >= 10 ** 9:
            # a malformed stamp is not passed on: the zero command carries the clock's
            self.estimate_drops.drop('malformed stamp')
            return self._zero(ControllerStatus.HALTED_INVALID_INPUT), time_msg(now_ns)
        if problem is not None:
            self.estimate_drops.drop(problem.value)
            return self._zero(ControllerStatus.HALTED_INVALID_INPUT), stamp_msg
        stamp_ns = sec * 10 ** 9 + nanosec
        age = (now_ns - stamp_ns) * 1e-9
        # a clock that has not started (sim time before the first /clock) cannot tell
        # the future: such an estimate is judged by its receipt alone
        if now_ns > 0 and -age > self.future_tolerance:
            self.estimate_drops.drop('stamp in the future')
            return self._zero(ControllerStatus.HALTED_INVALID_INPUT), stamp_msg
        if age > self.input_timeout:
            self.estimate_drops.drop('stale stamp')
            self._held = True
            return self._zero(ControllerStatus.HALTED_STALE_INPUT), stamp_msg
        if self.last_receipt_ns is not None and now_ns < self.last_receipt_ns:
            # the node clock itself went back (a restarted simulation, a bag played
            # again): the earlier stamps belong to the old run of the clock
            self.last_stamp_ns = None
            self.controller.reset()
            self.clock_restarts += 1
        if self.last_stamp_ns is not None and stamp_ns < self.last_stamp_ns:
            self.estimate_drops.drop('stamp before the previous estimate')
            return self._zero(ControllerStatus.HALTED_INVALID_INPUT), stamp_msg
        self.last_stamp_ns = stamp_ns
        self.last_receipt_ns = now_ns
        if self._held:
            # the robot was held (stale input): the time it stood still is not a
            # stall of the goal's progress
            self.controller.restart_progress_window(stamp_ns * 1e-9)
            self._held = False
        if self.goal is None:
            return self._zero(ControllerStatus.NO_GOAL), stamp_msg
        out = self.controller.step(q, self.goal, self.obstacles, t=stamp_ns * 1e-9)
        return out, stamp_msg

    def _zero(self, status: ControllerStatus) -> ControllerOutput:
        """Return a zero command of this status."""
        return zero_output(self.model.n_joints, status)

    def watchdog(self) -> None:
        """
        Publish a zero command while no valid estimate has been received for input_timeout.

        Freshness is judged by the node clock at receipt, never by the estimates'
        stamps, so that no stamp can keep the watchdog quiet; a clock that went back
        (a restarted simulation) makes the last receipt stale too.
        """
        now_ns = clock_ns(self.get_clock())
        if self.last_receipt_ns is not None:
            age = (now_ns - self.last_receipt_ns) * 1e-9
            if 0.0 <= age <= self.input_timeout:
                return
        self.watchdog_commands += 1
        self._held = True
        self._publish(self._zero(ControllerStatus.HALTED_STALE_INPUT), time_msg(now_ns))

    # ------------------------------------------------------------- outputs
    def _publish(self, out: ControllerOutput, stamp) -> None:
        """Publish the command (and the group command when enabled)."""
        self.last = out
        self.command_pub.publish(self.command_encoder.encode(stamp, velocity=out.qdot))
        for listener in self.command_listeners:
            listener(stamp, out.qdot)
        if self.publish_group:
            self.group_pub.publish(Float64MultiArray(data=[float(v) for v in out.qdot]))
        self.commands += 1

    def publish_diagnostics(self) -> None:
        """Publish the last status with ||e||, conditioning, clearance and counts."""
        self._log_goal()   # the latest goal of a flood the throttle held back
        out = self.last
        drops = (self.estimate_drops.key_values() + self.goal_drops.key_values()
                 + self.obstacle_drops.key_values())
        self.diag_pub.publish(diagnostic_array(
            self, diagnostic_names.CONTROLLER, _LEVEL[out.status], out.status.name,
            {diagnostic_names.STATUS: out.status.name, 'error_norm': out.error_norm,
             'condition_number': out.condition_number, 'sigma_min': out.sigma_min,
             'min_clearance': out.min_clearance, 'velocity_scale': out.scale,
             'limited_joints': ' '.join(self.names[j] for j in out.limited_joints),
             diagnostic_names.CTL_ESTIMATES: self.received,
             diagnostic_names.CTL_COMMANDS: self.commands, 'goals': self.goals,
             diagnostic_names.CTL_WATCHDOG_COMMANDS: self.watchdog_commands,
             'clock restarts': self.clock_restarts,
             'command mode': self.command_mode, 'estimates skipped (timer)': self.skipped,
             'goal': 'none' if self.goal is None else np.array2string(self.goal,
                                                                      precision=4),
             'obstacles': len(self.obstacles)},
            extra=drops))


def main(args=None) -> int:
    """Run the node (ros2 run trunk_controller controller)."""
    return spin_node(ControllerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
