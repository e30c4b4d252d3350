"""
shape_publisher: the shape of the trunk for a joint vector q.

Subscriptions
-------------
trunk/joint_states (sensor_msgs/JointState, position = q, names phi1, kappa1, ...),
reliable depth 10.

Publications
------------
trunk/tip_pose (geometry_msgs/PoseStamped): tip frame T_0^N in trunk_base.
trunk/section_poses (geometry_msgs/PoseArray): section end frames T_0^1..T_0^N.
trunk/markers (visualization_msgs/MarkerArray): backbone LINE_STRIP and plates.
/diagnostics (diagnostic_msgs/DiagnosticArray): messages in, dropped and why.
Every output carries the JointState's stamp.

Parameters
----------
The shared robot description (section_lengths, max_bend, marker_size, ...; read
only, from the /** section of the params file), and
points_per_section (int, >= 1): backbone samples per section in the markers.
diagnostics_period (s, > 0): how often /diagnostics is published.

Malformed JointStates (wrong names or length, non-finite values) are dropped,
counted and warned about (throttled); no callback raises.

"""

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray, PoseStamped
from rcl_interfaces.msg import IntegerRange
from rclpy.node import Node
from sensor_msgs.msg import JointState
from visualization_msgs.msg import MarkerArray

from .ros_interface import (declare_robot_parameters, describe, diagnostic_array, DropCounter,
                            joint_state_vector, pose_array, pose_stamped, positive,
                            refuse_unless, RELIABLE_QOS, shape_markers, spin_node)


class ShapePublisher(Node):
    """Publishes tip pose, section poses and RViz markers of each JointState."""

    def __init__(self, **kwargs) -> None:
        """Declare parameters, check the robot description, create the endpoints."""
        super().__init__('shape_publisher', **kwargs)
        self.config = declare_robot_parameters(self)
        self.model = self.config.model()
        self.names = self.model.joint_names()
        pps = describe('Backbone samples per section in trunk/markers.')
        pps.integer_range = [IntegerRange(from_value=1, to_value=200, step=1)]
        self.declare_parameter('points_per_section', 10, pps)
        self.declare_parameter('diagnostics_period', 1.0,
                               describe('Period of /diagnostics (s).', range_min=0.01,
                                        range_max=3600.0))
        self.add_on_set_parameters_callback(refuse_unless({
            'points_per_section': lambda v: None if int(v) >= 1 else 'must be >= 1',
            'diagnostics_period': positive,
        }))
        self.received = 0
        self.published = 0
        self.drops = DropCounter(self, 'joint_states')
        self.tip_pub = self.create_publisher(PoseStamped, 'trunk/tip_pose', RELIABLE_QOS)
        self.sections_pub = self.create_publisher(PoseArray, 'trunk/section_poses',
                                                  RELIABLE_QOS)
        self.markers_pub = self.create_publisher(MarkerArray, 'trunk/markers', RELIABLE_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', RELIABLE_QOS)
        self.create_subscription(JointState, 'trunk/joint_states', self.on_joint_state,
                                 RELIABLE_QOS)
        self.create_timer(self.get_parameter('diagnostics_period').value,
                          self.publish_diagnostics)
        self.get_logger().info(
            f'shape_publisher: {self.model.n_sections} sections, '
            f'{self.model.total_length:.3f} m')

    def on_joint_state(self, msg: JointState) -> None:
        """Publish the shape of one q; drop malformed messages."""
        self.received += 1
        q, problem = joint_state_vector(msg, self.names)
        if problem is not None:
            self.drops.drop(problem.value)
            return
        frames = self.model.frames(q)
        stamp = msg.header.stamp
        self.tip_pub.publish(pose_stamped(frames[-1], stamp))
        self.sections_pub.publish(pose_array(frames[1:], stamp))
        pps = int(self.get_parameter('points_per_section').value)
        self.markers_pub.publish(shape_markers(
            frames, self.model.backbone(q, pps), stamp, self.config.marker_size,
            self.config.marker_offset, self.config.body_radius))
        self.published += 1

    def publish_diagnostics(self) -> None:
        """Publish counts of messages in, published and dropped."""
        level = DiagnosticStatus.OK if self.drops.total == 0 else DiagnosticStatus.WARN
        self.diag_pub.publish(diagnostic_array(
            self, 'trunk_kinematics: shape_publisher', level,
            'ok' if self.drops.total == 0 else 'malformed joint states dropped',
            {'received': self.received, 'published': self.published},
            extra=self.drops.key_values()))


def main(args=None) -> int:
    """Run the node (ros2 run trunk_kinematics shape_publisher)."""
    return spin_node(ShapePublisher, args)


if __name__ == '__main__':
    raise SystemExit(main())
