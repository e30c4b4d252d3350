"""Shape of a continuum robot from fixed cameras (ROS-free core)."""

from .estimator import (EstimateStatus, Method, MultiCameraEstimator, plate_points_jacobian,
                        points_jacobian, ShapeEstimate, ShapeEstimator)
from .homography import (decompose_homography, homography_dlt, plane_rotation,
                         plane_rotation_full, PlaneRotation, PlaneStatus)
from .kernels import warm_up
from .state_filter import (CorrectionResult, CorrectionStatus, FilteredState, FilterStatus,
                           StateFilter)

__all__ = [
    'CorrectionResult', 'CorrectionStatus', 'decompose_homography', 'EstimateStatus',
    'FilteredState', 'FilterStatus', 'homography_dlt', 'Method', 'MultiCameraEstimator',
    'plane_rotation', 'plane_rotation_full', 'plate_points_jacobian', 'PlaneRotation',
    'PlaneStatus', 'points_jacobian', 'ShapeEstimate', 'ShapeEstimator', 'StateFilter',
    'warm_up',
]
