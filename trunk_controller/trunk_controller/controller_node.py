"""
trunk_controller: regulate the trunk's tip to a goal pose from the joint estimate.

One command per estimate: each JointState on trunk/joint_states (the vision
estimate) gives one velocity command, stamped with the estimate's stamp, computed by
``SetpointController.step`` (paper [34] with a filtered pseudoinverse, limits and
null-space subtasks). A watchdog zeroes the command when estimates stop.

Subscriptions
-------------
trunk/joint_states (sensor_msgs/JointState, position = q), reliable depth 10.
trunk/goal_pose (geometry_msgs/PoseStamped in trunk_base), transient local depth 1:
    p_d from the position and the z axis of the orientation; non-finite values, a
    zero quaternion or another frame are refused with a reason (the last good goal
    stays).
trunk/obstacles (visualization_msgs/MarkerArray of SPHERE markers in trunk_base),
    transient local depth 1: replaces the set; markers in another frame refuse the
    whole message.

Publications
------------
trunk/velocity_command (sensor_msgs/JointState, velocity = qdot, names phi1,
    kappa1, ...), reliable depth 10: one per estimate received, with its stamp; zero
    when the estimate is invalid or stale or there is no goal yet; and, while no
    valid estimate has come for input_timeout, zeros every watchdog_period (stamped
    with the node clock's now) until estimates return.
velocity_controller/commands (std_msgs/Float64MultiArray), when
    publish_group_command is true: the same vector, for a ros2_control
    JointGroupVelocityController (remap the topic to the controller's).
/diagnostics (diagnostic_msgs/DiagnosticArray): status, ||e||, condition number of
    J, smallest singular value, minimum clearance, velocity scaling, limited joints,
    counts of estimates, commands, refused input.

Parameters
----------
The shared robot description (read only, from the /** section), and, validated on
set (a bad value is refused with the reason):
beta (1/s, 1 or 5 values > 0), gamma (1/s, >= 0), q_r (2N values), subtask
('posture', 'obstacles', 'both', 'none'), clearance_margin (m), obstacle_influence
(m), obstacle_gain, velocity_limits (phi, kappa) or 2N values (rad/s, 1/(m s)),
bend_margin (rad), limit_gain (1/s), singular_threshold, damping, escape_gain (1/s),
tolerance, stall_time (s), input_timeout (s, > 0), publish_group_command (bool);
read only: watchdog_period (s), diagnostics_period (s).

The node clock may be simulated time (use_sim_time); every age and timer uses it.

"""

import math
from typing import Optional

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.time import Time
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trunk_kinematics.ros_interface import (BASE_FRAME, declare_robot_parameters, describe,
                                            diagnostic_array, DropCounter,
                                            joint_state_vector, LATCHED_QOS,
                                            make_joint_state, RELIABLE_QOS,
                                            spheres_from_markers, spin_node)
from visualization_msgs.msg import MarkerArray

from .controller import (ControllerOutput, ControllerStatus, goal_from_pose, GoalStatus,
                         SetpointController, SUBTASK_MODES)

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

# Parameters that configure the core: name -> (default, description).
_GAINS = {
    'beta': ([1.0] * 5, 'Task gain beta (1/s): 1 value or the 5 diagonal entries, > 0.'),
    'gamma': (0.5, 'Posture subtask gain gamma of g = gamma (q_r - q) (1/s), >= 0.'),
    'subtask': ('obstacles', "Null-space subtask: 'posture', 'obstacles', 'both' or "
                "'none'."),
    'clearance_margin': (0.02, 'Clearance kept between body and obstacle surfaces (m).'),
    'obstacle_influence': (0.03, 'The clearance penalty acts below margin + this (m).'),
    'obstacle_gain': (2e4, 'Gain of the clearance penalty gradient in g, >= 0.'),
    'velocity_limits': ([2.0, 10.0], 'Joint velocity limits (phi rad/s, kappa 1/(m s)) or '
                        '2N values; the whole vector is scaled to respect them.'),
    'bend_margin': (0.1, 'Curvature limit margin: |kappa l| <= max_bend - this (rad).'),
    'limit_gain': (5.0, 'Outward curvature rate near a limit <= this times the room (1/s).'),
    'singular_threshold': (2e-4, 'Singular values of J below this are filtered; above, '
                           'J# = J^+ (> 0).'),
    'damping': (2e-4, 'Damping of the filtered singular values (> 0).'),
    'escape_gain': (1.0, 'Rate of the straight-pose singularity escape (1/s), >= 0.'),
    'tolerance': (5e-3, '||e|| at or below this counts as converged (> 0); above the '
                  "estimate's noise, or a noisy plateau reads as GOAL_UNREACHABLE."),
    'stall_time': (2.0, 'GOAL_UNREACHABLE when ||e|| has not fallen for this long (s).'),
}


class ControllerNode(Node):
    """Turns joint estimates into velocity commands towards the goal pose."""

    def __init__(self, **kwargs) -> None:
        """Declare parameters, build the controller, create the endpoints."""
        super().__init__('trunk_controller', **kwargs)
        self.config = declare_robot_parameters(self)
        self.model = self.config.model()
        self.names = self.model.joint_names()
        for name, (default, description) in _GAINS.items():
            self.declare_parameter(name, default, describe(description))
        self.declare_parameter('q_r', [float(v) for v in self.config.q_ref],
                               describe('Posture of the posture subtask, q (rad, 1/m).'))
        self.declare_parameter('input_timeout', 0.1, describe(
            'No valid estimate for this long (by the node clock; an estimate stamped '
            'longer ago counts as none) -> zero command (s).', range_min=1e-3,
            range_max=60.0))
        self.declare_parameter('publish_group_command', False, describe(
            'Also publish qdot as std_msgs/Float64MultiArray on '
            'velocity_controller/commands.'))
        self.declare_parameter('watchdog_period', 0.02, describe(
            'Period of the watchdog and of its zero commands (s).', read_only=True,
            range_min=1e-3, range_max=10.0))
        self.declare_parameter('diagnostics_period', 1.0, describe(
            'Period of /diagnostics (s).', read_only=True, range_min=0.01, range_max=3600.0))
        self.controller = self._build(self._values({}))
        self.input_timeout = float(self.get_parameter('input_timeout').value)
        self.publish_group = bool(self.get_parameter('publish_group_command').value)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self.goal: Optional[np.ndarray] = None
        self.obstacles = []
        self.last_valid_stamp: Optional[Time] = None
        self.last: ControllerOutput = ControllerOutput(
            np.zeros(self.model.n_joints), ControllerStatus.NO_GOAL)
        self.received = 0
        self.commands = 0
        self.watchdog_commands = 0
        self.estimate_drops = DropCounter(self, 'joint_states')
        self.goal_drops = DropCounter(self, 'goal_pose')
        self.obstacle_drops = DropCounter(self, 'obstacle markers')

        self.command_pub = self.create_publisher(JointState, 'trunk/velocity_command',
                                                 RELIABLE_QOS)
        self.group_pub = self.create_publisher(Float64MultiArray,
                                               'velocity_controller/commands', RELIABLE_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', RELIABLE_QOS)
        self.create_subscription(JointState, 'trunk/joint_states', self.on_estimate,
                                 RELIABLE_QOS)
        self.create_subscription(PoseStamped, 'trunk/goal_pose', self.on_goal, LATCHED_QOS)
        self.create_subscription(MarkerArray, 'trunk/obstacles', self.on_obstacles,
                                 LATCHED_QOS)
        self.create_timer(float(self.get_parameter('watchdog_period').value), self.watchdog)
        self.create_timer(float(self.get_parameter('diagnostics_period').value),
                          self.publish_diagnostics)
        self.get_logger().info(
            f'trunk_controller: {self.model.n_sections} sections, lambda = '
            f'{self.controller.lam:g} 1/s, subtask {self.controller.subtask}, '
            f'input_timeout {self.input_timeout:g} s')

    # ------------------------------------------------------------- parameters
    def _values(self, changes: dict) -> dict:
        """Return the controller parameters with ``changes`` applied."""
        names = list(_GAINS) + ['q_r']
        values = {n: self.get_parameter(n).value for n in names}
        values.update({k: v for k, v in changes.items() if k in values})
        return values

    def _build(self, v: dict) -> SetpointController:
        """Make the core controller from parameter values; ValueError with a reason."""
        beta = list(v['beta'])
        if len(beta) not in (1, 5):
            raise ValueError(f'beta: 1 or 5 values, got {len(beta)}')
        subtask = str(v['subtask'])
        if subtask not in SUBTASK_MODES:
            raise ValueError(f'subtask: one of {SUBTASK_MODES}, got {subtask!r}')
        q_r = list(v['q_r'])
        if len(q_r) != self.model.n_joints:
            raise ValueError(f'q_r: {self.model.n_joints} values, got {len(q_r)}')
        return SetpointController(
            self.model, beta=beta[0] if len(beta) == 1 else beta, gamma=float(v['gamma']),
            q_r=q_r, subtask=subtask, body_radius=self.config.body_radius,
            clearance_margin=float(v['clearance_margin']),
            obstacle_influence=float(v['obstacle_influence']),
            obstacle_gain=float(v['obstacle_gain']),
            velocity_limits=list(v['velocity_limits']),
            bend_margin=float(v['bend_margin']), limit_gain=float(v['limit_gain']),
            singular_threshold=float(v['singular_threshold']), damping=float(v['damping']),
            escape_gain=float(v['escape_gain']), tolerance=float(v['tolerance']),
            stall_time=float(v['stall_time']))

    def _on_set_parameters(self, params) -> SetParametersResult:
        """Validate a change by building the controller it gives; refuse with a reason."""
        changes = {p.name: p.value for p in params}
        timeout = changes.get('input_timeout', self.input_timeout)
        try:
            timeout = float(timeout)
        except (TypeError, ValueError):
            timeout = math.nan
        if not (math.isfinite(timeout) and timeout > 0.0):
            return SetParametersResult(
                successful=False, reason=f'input_timeout: must be finite and > 0, got '
                f'{changes.get("input_timeout")}')
        try:
            controller = self._build(self._values(changes))
        except (TypeError, ValueError) as err:
            return SetParametersResult(successful=False, reason=str(err))
        self.controller = controller
        self.input_timeout = timeout
        self.publish_group = bool(changes.get('publish_group_command', self.publish_group))
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------- inputs
    def on_goal(self, msg: PoseStamped) -> None:
        """Take a new goal pose; refuse a bad one with a reason (the old one stays)."""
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
        self.goal = p_d
        self.get_logger().info(f'goal p_d = {np.array2string(p_d, precision=4)}')

    def on_obstacles(self, msg: MarkerArray) -> None:
        """Take the obstacle spheres (refused markers counted; another frame: all)."""
        frames = {m.header.frame_id for m in msg.markers} - {'', BASE_FRAME}
        if frames:
            self.obstacle_drops.drop(f'frame {sorted(frames)[0]!r} is not {BASE_FRAME}')
            return
        spheres, refused = spheres_from_markers(msg)
        for _ in range(refused):
            self.obstacle_drops.drop('not a finite ADD SPHERE')
        self.obstacles = spheres

    def on_estimate(self, msg: JointState) -> None:
        """Publish one command for one estimate (zero when invalid, stale or no goal)."""
        self.received += 1
        stamp = Time.from_msg(msg.header.stamp, clock_type=self.get_clock().clock_type)
        q, problem = joint_state_vector(msg, self.names)
        n = self.model.n_joints
        if problem is not None:
            self.estimate_drops.drop(problem.value)
            out = ControllerOutput(np.zeros(n), ControllerStatus.HALTED_INVALID_INPUT)
        elif self._age(stamp) > self.input_timeout:
            self.estimate_drops.drop('stale stamp')
            out = ControllerOutput(np.zeros(n), ControllerStatus.HALTED_STALE_INPUT)
        else:
            if self.last_valid_stamp is None or stamp > self.last_valid_stamp:
                self.last_valid_stamp = stamp
            if self.goal is None:
                out = ControllerOutput(np.zeros(n), ControllerStatus.NO_GOAL)
            else:
                out = self.controller.step(q, self.goal, self.obstacles,
                                           t=stamp.nanoseconds * 1e-9)
        self._publish(out, msg.header.stamp)

    def watchdog(self) -> None:
        """Publish a zero command while no valid estimate has come for input_timeout."""
        if self.last_valid_stamp is not None and \
                self._age(self.last_valid_stamp) <= self.input_timeout:
            return
        self.watchdog_commands += 1
        out = ControllerOutput(np.zeros(self.model.n_joints),
                               ControllerStatus.HALTED_STALE_INPUT)
        self._publish(out, self.get_clock().now().to_msg())

    # ------------------------------------------------------------- outputs
    def _age(self, stamp: Time) -> float:
        """Return how long ago ``stamp`` was by the node clock (s)."""
        return (self.get_clock().now() - stamp).nanoseconds * 1e-9

    def _publish(self, out: ControllerOutput, stamp) -> None:
        """Publish the command (and the group command when enabled)."""
        self.last = out
        self.command_pub.publish(make_joint_state(self.names, stamp, velocity=out.qdot))
        if self.publish_group:
            self.group_pub.publish(Float64MultiArray(data=[float(v) for v in out.qdot]))
        self.commands += 1

    def publish_diagnostics(self) -> None:
        """Publish the last status with ||e||, conditioning, clearance and counts."""
        out = self.last
        drops = (self.estimate_drops.key_values() + self.goal_drops.key_values()
                 + self.obstacle_drops.key_values())
        self.diag_pub.publish(diagnostic_array(
            self, 'trunk_controller: controller', _LEVEL[out.status], out.status.name,
            {'status': out.status.name, 'error_norm': out.error_norm,
             'condition_number': out.condition_number, 'sigma_min': out.sigma_min,
             'min_clearance': out.min_clearance, 'velocity_scale': out.scale,
             'limited_joints': ' '.join(self.names[j] for j in out.limited_joints),
             'estimates': self.received, 'commands': self.commands,
             'watchdog_commands': self.watchdog_commands,
             'goal': 'none' if self.goal is None else np.array2string(self.goal,
                                                                      precision=4),
             'obstacles': len(self.obstacles)},
            extra=drops))


def main(args=None) -> int:
    """Run the node (ros2 run trunk_controller controller)."""
    return spin_node(ControllerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
