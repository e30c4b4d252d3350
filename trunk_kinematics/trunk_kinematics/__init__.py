"""Constant-curvature kinematics of an N-section continuum robot (ROS-free core)."""

from .camera import CameraModel, check_camera_name, LEGACY_CAMERA_NAME
from .config import (ConfigError, default_config_path, load_parameters, marker_corners_local,
                     one_camera_config_path, RobotConfig)
from .kernels import warm_up
from .markers import (ARUCO_DICTIONARIES, collar_rig, flag_marker, flag_rig, Marker,
                      MarkerSet, square_corners)
from .model import (JointFit, rot_x, rot_y, rot_z, section_joints_fit, SectionJoints, skew,
                    tangent_angles, tangent_from_angles, task_pose_from_frame, TrunkModel)
from .transforms import (look_at, matrix_from_quaternion, quaternion_from_matrix,
                         unit_quaternion, wrap_angle)

__all__ = [
    'ARUCO_DICTIONARIES', 'CameraModel', 'check_camera_name', 'collar_rig', 'ConfigError',
    'default_config_path', 'flag_marker', 'flag_rig', 'JointFit', 'LEGACY_CAMERA_NAME',
    'load_parameters', 'look_at', 'Marker', 'marker_corners_local', 'MarkerSet',
    'matrix_from_quaternion', 'one_camera_config_path', 'quaternion_from_matrix',
    'RobotConfig', 'rot_x', 'rot_y',
    'rot_z', 'section_joints_fit', 'SectionJoints', 'skew', 'square_corners',
    'tangent_angles', 'tangent_from_angles', 'task_pose_from_frame', 'TrunkModel',
    'unit_quaternion', 'warm_up', 'wrap_angle',
]
