"""Shape of a continuum robot from one fixed camera (ROS-free core)."""

from .estimator import (EstimateStatus, Method, plate_points_jacobian, ShapeEstimate,
                        ShapeEstimator)
from .homography import (decompose_homography, homography_dlt, plane_rotation,
                         plane_rotation_full, PlaneRotation, PlaneStatus)

__all__ = [
    'decompose_homography', 'EstimateStatus', 'homography_dlt', 'Method', 'plane_rotation',
    'plane_rotation_full', 'plate_points_jacobian', 'PlaneRotation', 'PlaneStatus',
    'ShapeEstimate', 'ShapeEstimator',
]
