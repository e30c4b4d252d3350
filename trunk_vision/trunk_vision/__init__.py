"""Shape of a continuum robot from one fixed camera (ROS-free core)."""

from .estimator import (EstimateStatus, Method, plate_points_jacobian, ShapeEstimate,
                        ShapeEstimator)
from .homography import (decompose_homography, homography_dlt, plane_rotation,
                         plane_rotation_full, PlaneRotation, PlaneStatus)
from .state_filter import (CorrectionResult, CorrectionStatus, FilteredState, FilterStatus,
                           StateFilter, wrap_to_pi)

__all__ = [
    'CorrectionResult', 'CorrectionStatus', 'decompose_homography', 'EstimateStatus',
    'FilteredState', 'FilterStatus', 'homography_dlt', 'Method', 'plane_rotation',
    'plane_rotation_full', 'plate_points_jacobian', 'PlaneRotation', 'PlaneStatus',
    'ShapeEstimate', 'ShapeEstimator', 'StateFilter', 'wrap_to_pi',
]
