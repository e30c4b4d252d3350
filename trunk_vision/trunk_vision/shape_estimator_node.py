"""
shape_estimator: the shape of the trunk (q) from the images of one fixed camera.

Subscriptions
-------------
camera/image_raw (sensor_msgs/Image, sensor-data QoS with a queue of one: the newest
image, no backlog): mono8; rgb8/bgr8 converted;
other encodings, empty images and size != step * height are dropped and counted.
camera/camera_info (sensor_msgs/CameraInfo): K (a K of zeros is refused with an
error) and plumb_bob distortion, removed from the corners (cv2.undistortPoints).

Publications
------------
trunk/joint_states (sensor_msgs/JointState, position = q), stamped with the image's
stamp; exactly one per image that gives an estimate of every section (with
publish_partial false, the default: a JointState carries no validity, so a consumer
such as the controller must never be handed a section that was not observed).
trunk/tip_pose (geometry_msgs/PoseStamped), trunk/section_poses (PoseArray).
vision/debug_image (sensor_msgs/Image, mono8, throttled): detections and the fitted
model's corners drawn over the image.
/diagnostics (diagnostic_msgs/DiagnosticArray): rate, time per frame, plates seen,
reprojection RMS, which sections were valid in the last estimate (a section that
cannot be observed keeps its previous value in q and is reported not valid here),
frames without an estimate and why, frames dropped and why.

Services
--------
capture_reference (std_srvs/Trigger): the next image becomes the reference image at
q_ref (plates it does not show keep their model-predicted corners); the corners are
saved to ``reference_file`` when set.

Parameters
----------
The shared robot description (read only), and
method (str): 'refined' (default) or 'homography' (the paper's).
reference_file (str): YAML of reference corners to load at start-up ('' : predict
them from the model at q_ref).
debug_period (s, >= 0): minimum time between debug images (0: none).
diagnostics_period (s, > 0).
publish_partial (bool): also publish estimates in which some section could not be
observed (it keeps its previous value); default false.

"""

import time

import cv2
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray, PoseStamped
import numpy as np
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_srvs.srv import Trigger
from trunk_kinematics.ros_camera import image_to_mono
from trunk_kinematics.ros_interface import (CAMERA_FRAME, declare_robot_parameters, describe,
                                            diagnostic_array, DropCounter, make_joint_state,
                                            non_negative, pose_array, pose_stamped, positive,
                                            refuse_unless, RELIABLE_QOS, SENSOR_QOS,
                                            spin_node)

from .detection import MarkerDetector
from .estimator import EstimateStatus, Method, ShapeEstimator
from .reference import load_reference, save_reference


class ShapeEstimatorNode(Node):
    """Detect the plates in each image and publish q, tip and section poses."""

    def __init__(self, **kwargs) -> None:
        """Declare parameters, check the robot description, create the endpoints."""
        super().__init__('shape_estimator', **kwargs)
        self.config = declare_robot_parameters(self)
        self.model = self.config.model()
        self.names = self.model.joint_names()
        self.declare_parameter('method', 'refined', describe(
            "Estimator: 'refined' (joint least squares) or 'homography' (the paper's)."))
        self.declare_parameter('reference_file', '', describe(
            'YAML of reference corners (empty: predicted from the model at q_ref).'))
        self.declare_parameter('debug_period', 0.1, describe(
            'Minimum time between debug images (s); 0 for none.', range_min=0.0,
            range_max=3600.0))
        self.declare_parameter('diagnostics_period', 1.0, describe(
            'Period of /diagnostics (s).', range_min=0.01, range_max=3600.0))
        self.declare_parameter('publish_partial', False, describe(
            'Also publish estimates in which some section was not observed (it keeps '
            'its previous value; a JointState cannot say so). Default false: safe for a '
            'controller.'))
        self.add_on_set_parameters_callback(refuse_unless({
            'method': lambda v: None if v in ('refined', 'homography')
            else "must be 'refined' or 'homography'",
            'debug_period': non_negative,
            'diagnostics_period': positive,
        }))
        method = self.get_parameter('method').value
        if method not in ('refined', 'homography'):
            raise ValueError(f"method must be 'refined' or 'homography', got {method!r}")
        ref_path = self.get_parameter('reference_file').value
        reference, q_ref = None, self.config.q_ref
        if ref_path:
            try:
                reference, q_ref = load_reference(ref_path)
            except (OSError, ValueError) as err:
                raise ValueError(f'reference_file: {err}') from None
        self.q_ref = q_ref
        self.K = self.config.K.copy()
        self.distortion = self.config.distortion.copy()
        self.reference = reference
        self.estimator = self._make_estimator()
        self.detector = MarkerDetector(self.model.n_sections)
        self.capture_pending = False
        self.received = 0
        self.published = 0
        self.no_estimate = {}
        self.frame_times = []
        self.last_plates = 0
        self.last_rms = float('nan')
        self.last_valid = ''
        self.last_debug = -np.inf
        self.t_start = time.monotonic()
        self.image_drops = DropCounter(self, 'images')
        self.info_drops = DropCounter(self, 'camera_info')
        self.joint_pub = self.create_publisher(JointState, 'trunk/joint_states', RELIABLE_QOS)
        self.tip_pub = self.create_publisher(PoseStamped, 'trunk/tip_pose', RELIABLE_QOS)
        self.sections_pub = self.create_publisher(PoseArray, 'trunk/section_poses',
                                                  RELIABLE_QOS)
        self.debug_pub = self.create_publisher(Image, 'vision/debug_image', SENSOR_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', RELIABLE_QOS)
        # Sensor-data QoS with a queue of one: a servo wants the newest image, not a
        # backlog (with the default depth 5, a slow frame queued up to five images,
        # ~30 ms of latency at 100 Hz in bench_loop).
        newest_only = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                                 durability=DurabilityPolicy.VOLATILE,
                                 history=HistoryPolicy.KEEP_LAST)
        self.create_subscription(Image, 'camera/image_raw', self.on_image, newest_only)
        self.create_subscription(CameraInfo, 'camera/camera_info', self.on_camera_info,
                                 RELIABLE_QOS)
        self.create_service(Trigger, 'capture_reference', self.on_capture_reference)
        self.create_timer(self.get_parameter('diagnostics_period').value,
                          self.publish_diagnostics)
        self.get_logger().info(f'shape_estimator: method {method}, reference '
                               f"{ref_path or 'predicted from the model'}")

    def _make_estimator(self) -> ShapeEstimator:
        c = self.config
        return ShapeEstimator(self.model, self.K, c.R0, c.x0, c.marker_size, c.marker_offset,
                              q_ref=self.q_ref, reference_corners=self.reference,
                              method=self.get_parameter('method').value)

    # ------------------------------------------------------------ callbacks
    def on_camera_info(self, msg: CameraInfo) -> None:
        """Take K and the distortion from camera_info; refuse an uncalibrated K."""
        K = np.asarray(msg.k, dtype=float).reshape(3, 3)
        if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1.0:
            self.info_drops.drop('uncalibrated or invalid K')
            return
        d = np.asarray(msg.d, dtype=float)
        if d.size and not np.all(np.isfinite(d)):
            self.info_drops.drop('non-finite distortion')
            return
        if not np.array_equal(K, self.K):
            self.K = K
            self.estimator = self._make_estimator()
        self.distortion = d if d.size else np.zeros(5)

    def on_capture_reference(self, request, response):
        """Make the next image the reference image (at q_ref)."""
        self.capture_pending = True
        response.success = True
        response.message = 'the next image becomes the reference image at q_ref'
        return response

    def _undistort(self, corners):
        if not np.any(self.distortion != 0) or not corners:
            return corners
        ids = list(corners)
        pts = np.concatenate([corners[s] for s in ids]).reshape(-1, 1, 2)
        und = cv2.undistortPoints(pts, self.K, self.distortion, P=self.K).reshape(-1, 4, 2)
        return {s: und[k] for k, s in enumerate(ids)}

    def on_image(self, msg: Image) -> None:
        """Estimate q from one image and publish it with the image's stamp."""
        self.received += 1
        t0 = time.perf_counter()
        img, problem = image_to_mono(msg)
        if problem is not None:
            self.image_drops.drop(problem)
            return
        det = self.detector.detect(img)
        corners = self._undistort(det.corners)
        self.last_plates = len(corners)
        if self.capture_pending:
            self._capture(corners, img.shape)
        if not corners:
            self._no_estimate('no usable plates')
            return
        result = self.estimator.estimate_full(
            corners, method=Method(self.get_parameter('method').value))
        if result.status in (EstimateStatus.NO_PLATES, EstimateStatus.FAILED):
            self._no_estimate(result.status.value)
            return
        self.last_rms = result.reprojection_rms
        self.last_valid = ''.join('1' if v else '0' for v in result.valid)
        if not all(result.valid) and not self.get_parameter('publish_partial').value:
            self._no_estimate(EstimateStatus.PARTIAL.value)
            return
        stamp = msg.header.stamp
        frames = self.model.frames(result.q)
        self.joint_pub.publish(make_joint_state(self.names, stamp, position=result.q))
        self.tip_pub.publish(pose_stamped(frames[-1], stamp))
        self.sections_pub.publish(pose_array(frames[1:], stamp))
        self.published += 1
        self.frame_times.append(time.perf_counter() - t0)
        self._debug(img, det.corners, result.q, msg)

    def _no_estimate(self, reason: str) -> None:
        self.no_estimate[reason] = self.no_estimate.get(reason, 0) + 1

    def _capture(self, corners, shape) -> None:
        self.capture_pending = False
        if not corners:
            self.get_logger().error('capture_reference: no plate seen; reference kept')
            return
        # plates not seen in the reference image keep their model-predicted corners
        reference = self.estimator.predict_corners(self.q_ref)
        reference.update(corners)
        missing = sorted(set(reference) - set(corners))
        self.reference = reference
        self.estimator = self._make_estimator()
        path = self.get_parameter('reference_file').value
        if path:
            save_reference(path, reference, self.q_ref, (shape[1], shape[0]))
        self.get_logger().info(
            f"reference captured{' and saved to ' + path if path else ''}"
            + (f'; plates {missing} not seen, predicted from the model' if missing else ''))

    def _debug(self, img, corners, q, msg) -> None:
        period = float(self.get_parameter('debug_period').value)
        now = time.monotonic()
        if period <= 0 or now - self.last_debug < period or \
                self.debug_pub.get_subscription_count() == 0:
            return
        self.last_debug = now
        out = img.copy()
        for c in corners.values():
            cv2.polylines(out, [np.rint(c).astype(np.int32)], True, 255, 1)
        for c in self.estimator.predict_corners(q).values():
            if np.all(np.isfinite(c)):
                for u, v in c:
                    cv2.circle(out, (int(round(u)), int(round(v))), 2, 0, 1)
        dbg = Image()
        dbg.header.stamp = msg.header.stamp
        dbg.header.frame_id = msg.header.frame_id or CAMERA_FRAME
        dbg.height, dbg.width = out.shape
        dbg.encoding = 'mono8'
        dbg.step = out.shape[1]
        dbg.data = out.tobytes()
        self.debug_pub.publish(dbg)

    def publish_diagnostics(self) -> None:
        """Publish rate, time per frame, plates seen, reprojection RMS and drops."""
        times = np.array(self.frame_times[-1000:]) * 1e3
        self.frame_times = self.frame_times[-1000:]
        elapsed = max(time.monotonic() - self.t_start, 1e-9)
        drops = self.image_drops.total + self.info_drops.total + sum(self.no_estimate.values())
        level = DiagnosticStatus.OK if drops == 0 else DiagnosticStatus.WARN
        message = 'ok'
        if self.no_estimate:
            message = 'frames without estimate: ' + ', '.join(
                f'{k} ({v})' for k, v in sorted(self.no_estimate.items()))
        elif drops:
            message = 'malformed input dropped'
        values = {
            'received': self.received, 'published': self.published,
            'rate (Hz)': self.published / elapsed,
            'time per frame median (ms)': float(np.median(times)) if times.size else 0.0,
            'time per frame p99 (ms)': float(np.percentile(times, 99)) if times.size else 0.0,
            'plates seen': self.last_plates, 'reprojection RMS (px)': self.last_rms,
            'sections valid (1..N)': self.last_valid,
            'method': self.get_parameter('method').value,
        }
        for k, v in sorted(self.no_estimate.items()):
            values[f'no estimate ({k})'] = v
        self.diag_pub.publish(diagnostic_array(
            self, 'trunk_vision: shape_estimator', level, message, values,
            extra=self.image_drops.key_values() + self.info_drops.key_values()))


def main(args=None) -> int:
    """Run the node (ros2 run trunk_vision shape_estimator)."""
    return spin_node(ShapeEstimatorNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
