"""
shape_publisher: the shape of the trunk for a joint vector q.

Subscriptions
-------------
trunk/joint_states (sensor_msgs/JointState, position = q, names phi1, kappa1, ...),
reliable depth 10, taken as bytes and read by ``JointStateDecoder`` (rclpy's
deserialisation for any other layout).

Publications
------------
trunk/tip_pose (geometry_msgs/PoseStamped): tip frame T_0^N in trunk_base.
trunk/section_poses (geometry_msgs/PoseArray): section end frames T_0^1..T_0^N.
trunk/markers (visualization_msgs/MarkerArray): backbone LINE_STRIP and plates.
/diagnostics (diagnostic_msgs/DiagnosticArray): messages in, published, skipped for
max_rate, dropped and why.
Every output carries the JointState's stamp. At most ``max_rate`` shapes per second of
the stamps are published: a JointState stamped less than 1 / max_rate after the last
one published is skipped (one stamped before it, a replay started again, is not).

Parameters
----------
The shared robot description (section_lengths, max_bend, marker_size, ...; read
only, from the /** section of the params file), and the table
SHAPE_PUBLISHER_PARAMETERS:
points_per_section (int, 1..200): backbone samples per section in the markers.
max_rate (Hz, 0: every JointState): the most shapes published per second of stamps.
diagnostics_period (s, read only): how often /diagnostics is published.
Bad or unknown start values stop the node with one line naming the parameter.

Malformed JointStates (wrong names or length, non-finite values, a malformed stamp:
sec < 0 or nanosec >= 1e9, a q whose shape is not finite) are dropped, counted and
warned about (throttled); no callback raises.

"""

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray, PoseStamped
import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import JointState
from visualization_msgs.msg import MarkerArray

from . import diagnostic_names
from .kernels import warm_up
from .params import ParamSpec, ParamTable, ParamType
from .ros_interface import (declare_robot_parameters, declare_table, diagnostic_array,
                            DropCounter, JointStateDecoder, pose_array, pose_stamped,
                            refuse_unknown_parameters, RELIABLE_QOS, shape_markers, spin_node,
                            watch_table)

SHAPE_PUBLISHER_PARAMETERS = ParamTable([
    ParamSpec('points_per_section', ParamType.INT, 10,
              'Backbone samples per section in trunk/markers.', range=(1, 200)),
    ParamSpec('max_rate', ParamType.FLOAT, 60.0,
              'Publish the shape of at most this many JointStates per second of their '
              'stamps (Hz; 0: every one). A display draws at its own rate, and one shape '
              "costs about 2 ms of CPU: at the camera's 955 Hz more than a core. The "
              "estimator publishes trunk/tip_pose and trunk/section_poses at the camera's "
              'rate itself.', range=(0.0, 1e5)),
    ParamSpec('diagnostics_period', ParamType.FLOAT, 1.0, 'Period of /diagnostics (s).',
              read_only=True, range=(0.01, 3600.0)),
])
"""The shape_publisher's own parameters."""


class ShapePublisher(Node):
    """Publishes tip pose, section poses and RViz markers of each JointState."""

    def __init__(self, **kwargs) -> None:
        """Declare parameters, check the robot description, create the endpoints."""
        super().__init__('shape_publisher', **kwargs)
        self.config = declare_robot_parameters(self)
        self.model = self.config.model()
        warm_up()  # load the compiled kernels now, not in the first callbacks
        self.names = self.model.joint_names()
        self.parameter_table = SHAPE_PUBLISHER_PARAMETERS   # the README's rows
        values = declare_table(self, SHAPE_PUBLISHER_PARAMETERS)
        self.points_per_section = values['points_per_section']
        self.max_rate = values['max_rate']
        watch_table(self, SHAPE_PUBLISHER_PARAMETERS, self._apply)
        refuse_unknown_parameters(self)
        self.received = 0
        self.published = 0
        self.skipped = 0
        self._last_ns = None            # stamp of the last shape published (ns)
        self.decoder = JointStateDecoder(self.names, 'position')
        self.drops = DropCounter(self, 'joint_states')
        self.tip_pub = self.create_publisher(PoseStamped, 'trunk/tip_pose', RELIABLE_QOS)
        self.sections_pub = self.create_publisher(PoseArray, 'trunk/section_poses',
                                                  RELIABLE_QOS)
        self.markers_pub = self.create_publisher(MarkerArray, 'trunk/markers', RELIABLE_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', RELIABLE_QOS)
        self.create_subscription(JointState, 'trunk/joint_states', self.on_joint_state,
                                 RELIABLE_QOS, raw=True)
        self.create_timer(values['diagnostics_period'], self.publish_diagnostics)
        self.get_logger().info(
            f'shape_publisher: {self.model.n_sections} sections, '
            f'{self.model.total_length:.3f} m')

    def _apply(self, changes: dict) -> None:
        """After set: take the new sampling and rate."""
        self.points_per_section = changes.get('points_per_section', self.points_per_section)
        self.max_rate = changes.get('max_rate', self.max_rate)

    def on_joint_state(self, raw: bytes) -> None:
        """Publish the shape of one q (a serialized JointState); drop malformed ones."""
        self.received += 1
        try:
            self._publish_shape(raw)
        except Exception as err:  # noqa: B902 - nothing may raise out of a callback
            self.drops.drop_error(err)

    def _publish_shape(self, raw: bytes) -> None:
        stamp, q, problem = self.decoder.decode(raw)
        if stamp.sec < 0 or stamp.nanosec >= 10 ** 9:
            self.drops.drop('malformed stamp')
            return
        if problem is not None:
            self.drops.drop(problem.value)
            return
        stamp_ns = stamp.sec * 10 ** 9 + stamp.nanosec
        if self.max_rate > 0.0 and self._last_ns is not None and \
                0 <= stamp_ns - self._last_ns < 1e9 / self.max_rate:
            self.skipped += 1
            return
        frames = self.model.frames(q)
        backbone = self.model.backbone(q, self.points_per_section)
        if not (np.all(np.isfinite(frames)) and np.all(np.isfinite(backbone))):
            self.drops.drop('shape not finite')
            return
        self.tip_pub.publish(pose_stamped(frames[-1], stamp))
        self.sections_pub.publish(pose_array(frames[1:], stamp))
        self.markers_pub.publish(shape_markers(
            frames, backbone, stamp, self.config.markers, self.config.body_radius))
        self.published += 1
        self._last_ns = stamp_ns

    def publish_diagnostics(self) -> None:
        """Publish counts of messages in, published and dropped."""
        level = DiagnosticStatus.OK if self.drops.total == 0 else DiagnosticStatus.WARN
        self.diag_pub.publish(diagnostic_array(
            self, diagnostic_names.SHAPE_PUBLISHER, level,
            'ok' if self.drops.total == 0 else 'malformed joint states dropped',
            {'received': self.received, 'published': self.published,
             'skipped (max_rate)': self.skipped},
            extra=self.drops.key_values()))


def main(args=None) -> int:
    """Run the node (ros2 run trunk_kinematics shape_publisher)."""
    return spin_node(ShapePublisher, args)


if __name__ == '__main__':
    raise SystemExit(main())
