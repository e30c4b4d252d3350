"""Rotation, quaternion and angle helpers shared by the packages (ROS-free, numpy)."""

from typing import Sequence, Tuple, Union

import numpy as np

from . import kernels as _kernels


def wrap_angle(angle: Union[float, Sequence[float], np.ndarray]) -> np.ndarray:
    """
    Return angles wrapped to (-pi, pi], same shape; values in range are returned exactly.

    The one wrap of the workspace: the controller's task error and twist targets and the
    state filter's twists use it.
    """
    # pi - mod(pi - a, 2 pi) outside the range, in one compiled ufunc: the six numpy
    # calls it replaces cost 10-15 us on the filter's and the controller's few angles
    return np.asarray(_kernels.wrap_angles(np.asarray(angle, dtype=float)))


def quaternion_from_matrix(R: np.ndarray) -> np.ndarray:
    """Return the unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (3, 3)."""
    R = np.asarray(R, dtype=float)
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    if trace > 0.0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = np.array([(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s,
                      (R[1, 0] - R[0, 1]) / s, 0.25 * s])
    else:
        i = int(np.argmax([R[0, 0], R[1, 1], R[2, 2]]))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
        q = np.empty(4)
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
        q[3] = (R[k, j] - R[j, k]) / s
    q /= np.linalg.norm(q)
    return -q if q[3] < 0.0 else q


def unit_quaternion(xyzw: Sequence[float], min_norm: float = 1e-12) -> np.ndarray:
    """
    Return a quaternion (x, y, z, w) scaled to unit norm, (4,).

    Scaled by its largest component before the norm, so that components near the
    float range (1e200) do not overflow the norm to inf.

    Raises
    ------
    ValueError
        When it is not 4 finite values, or its norm is below ``min_norm``.

    """
    quat = np.asarray(xyzw, dtype=float).reshape(-1)
    if quat.size != 4 or not np.all(np.isfinite(quat)):
        raise ValueError('quaternion must be 4 finite values')
    biggest = float(np.max(np.abs(quat)))
    if biggest == 0.0:
        raise ValueError('quaternion must be non-zero')
    scaled = quat / biggest
    norm = biggest * float(np.sqrt(scaled @ scaled))
    if norm < min_norm:
        raise ValueError('quaternion must be non-zero')
    return scaled / float(np.sqrt(scaled @ scaled))


def matrix_from_quaternion(xyzw: Sequence[float]) -> np.ndarray:
    """Return the rotation matrix (3, 3) of a quaternion (x, y, z, w), normalised."""
    x, y, z, w = unit_quaternion(xyzw)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def look_at(eye: Sequence[float], target: Sequence[float],
            up: Sequence[float] = (0.0, 0.0, 1.0)) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return the camera pose (R0, x0) of an optical frame at ``eye`` facing ``target``.

    Points map as ``m = R0 X + x0`` (base -> camera, z forward, x right, y down);
    ``up`` is the base-frame direction that appears up in the image.
    """
    eye = np.asarray(eye, dtype=float)
    z = np.asarray(target, dtype=float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=float))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError('up is parallel to the viewing direction')
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_cam_base = np.stack([x, y, z])
    return R_cam_base, -R_cam_base @ eye
