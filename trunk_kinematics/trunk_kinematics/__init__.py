"""Constant-curvature kinematics of an N-section continuum robot (ROS-free core)."""

from .config import default_config_path, load_parameters, marker_corners_local, RobotConfig
from .model import (JointFit, rot_x, rot_y, rot_z, section_joints_fit, SectionJoints, skew,
                    tangent_angles, tangent_from_angles, task_pose_from_frame, TrunkModel)
from .transforms import (look_at, matrix_from_quaternion, quaternion_from_matrix,
                         unit_quaternion)

__all__ = [
    'default_config_path', 'JointFit', 'load_parameters', 'look_at', 'marker_corners_local',
    'matrix_from_quaternion', 'quaternion_from_matrix', 'RobotConfig', 'rot_x', 'rot_y',
    'rot_z', 'section_joints_fit', 'SectionJoints', 'skew', 'tangent_angles',
    'tangent_from_angles', 'task_pose_from_frame', 'TrunkModel', 'unit_quaternion',
]
