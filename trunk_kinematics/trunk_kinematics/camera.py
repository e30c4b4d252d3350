"""
The camera model shared by the simulator, the estimator and the tests (ROS-free).

A fixed, calibrated pinhole camera: intrinsics ``K`` (skew ``K[0, 1]`` allowed, paper
[17]), plumb_bob distortion ``(k1, k2, p1, p2, k3)``, an image size, and its pose
``R0, x0`` that maps base coordinates into the camera's optical frame,
``m = R0 X + x0`` (z forward, x right, y down). Its ``name`` is also its topic namespace
(``<name>/image_raw``) and gives its frame id ``<name>_optical``.

Projection (``project``) and undistortion (``undistort_pixels``) are written here once;
everything else calls them.
"""

from dataclasses import dataclass, field
import re
from typing import Optional, Sequence

import numpy as np

from . import kernels as _kernels
from .transforms import look_at

# A camera name is one ROS 2 name token (it is a topic namespace and a parameter
# group): letters, digits and underscores, not starting with a digit, no '__'.
_TOKEN = re.compile(r'^[A-Za-z][A-Za-z0-9_]*$')

# Corners beyond this (normalised image coordinates) are not undistorted: a
# plumb_bob polynomial is meaningless far outside the image.
_MAX_NORMALISED = 10.0

LEGACY_CAMERA_NAME = 'camera'
"""The name (and topic namespace) of the one camera of a one-camera parameters file."""


def check_camera_name(name: str) -> Optional[str]:
    """Return why ``name`` cannot name a camera (topic namespace, parameter group)."""
    if not isinstance(name, str) or not name:
        return 'must be a non-empty string'
    if '__' in name or not _TOKEN.match(name):
        return (f'{name!r} is not a valid topic namespace token (letters, digits and '
                '"_", not starting with a digit, no "__")')
    return None


def check_intrinsics(K: np.ndarray, width: int, height: int) -> Optional[str]:
    """
    Return why ``K`` is not a usable pinhole intrinsics matrix, or None.

    K must be finite and upper triangular with ``K[2, 2] = 1``; fx, fy must be
    positive and below 1e6 px; the skew below 10 fx; the principal point within a few
    image sizes of the image.
    """
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3):
        return f'must be 3 x 3 (9 values), got shape {K.shape}'
    if not np.all(np.isfinite(K)):
        return 'must be finite'
    if K[1, 0] != 0.0 or K[2, 0] != 0.0 or K[2, 1] != 0.0 or K[2, 2] != 1.0:
        return 'must be upper triangular with K[2, 2] = 1'
    fx, skew, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    if not (0.0 < fx < 1e6 and 0.0 < fy < 1e6):
        return f'fx and fy must lie in (0, 1e6) px, got {fx:g}, {fy:g}'
    if abs(skew) > 10.0 * fx:
        return f'skew {skew:g} is more than 10 fx'
    size = max(int(width), int(height), 1)
    if abs(cx) > 5 * size or abs(cy) > 5 * size:
        return f'principal point ({cx:g}, {cy:g}) lies far outside a {width}x{height} image'
    return None


def check_distortion(d: Sequence[float]) -> Optional[str]:
    """Return why ``d`` is not plumb_bob (k1, k2, p1, p2, k3), or None."""
    d = np.asarray(d, dtype=float).reshape(-1)
    if d.size != 5:
        return f'plumb_bob takes 5 coefficients (k1 k2 p1 p2 k3), got {d.size}'
    if not np.all(np.isfinite(d)):
        return 'must be finite'
    if np.any(np.abs(d) > 1e3):
        return 'coefficients beyond 1e3 are not a lens'
    return None


def check_rotation(R: np.ndarray, tol: float = 1e-6) -> Optional[str]:
    """Return why ``R`` is not a rotation matrix, or None."""
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        return f'must be 3 x 3 (9 values), got shape {R.shape}'
    if not np.all(np.isfinite(R)):
        return 'must be finite'
    if not np.allclose(R @ R.T, np.eye(3), atol=tol) or np.linalg.det(R) < 0.0:
        return 'is not a rotation matrix (R R^T = I, det R = +1)'
    return None


@dataclass(frozen=True)
class CameraModel:
    """
    One fixed camera: intrinsics, distortion, image size and pose in ``trunk_base``.

    Attributes
    ----------
    name : str
        The camera's name: its topic namespace; its frame is ``<name>_optical``.
    K : (3, 3)
        Intrinsics (px), upper triangular, skew allowed.
    distortion : (5,)
        plumb_bob k1, k2, p1, p2, k3 (zeros: none).
    width, height : int
        Image size (px).
    R0 : (3, 3), x0 : (3,)
        Base -> camera optical frame: m = R0 X + x0.

    """

    name: str
    K: np.ndarray
    distortion: np.ndarray
    width: int
    height: int
    R0: np.ndarray
    x0: np.ndarray
    has_distortion: bool = field(init=False)

    def __post_init__(self) -> None:
        """Check and freeze the arrays; raise ValueError naming what is wrong."""
        def put(attr, value):
            object.__setattr__(self, attr, value)

        reason = check_camera_name(self.name)
        if reason:
            raise ValueError(f'camera name: {reason}')
        try:
            width, height = int(self.width), int(self.height)
        except (TypeError, ValueError):
            raise ValueError(f'camera {self.name}: image size must be integers') from None
        if not (0 < width <= 100000 and 0 < height <= 100000):
            raise ValueError(f'camera {self.name}: image size must be positive, got '
                             f'{width}x{height}')
        put('width', width)
        put('height', height)
        K = np.array(self.K, dtype=float)
        if K.size != 9:
            raise ValueError(f'camera {self.name}: camera_matrix must have 9 values, got '
                             f'{K.size}')
        K = K.reshape(3, 3)
        reason = check_intrinsics(K, width, height)
        if reason:
            raise ValueError(f'camera {self.name}: camera_matrix {reason}')
        d = np.array(self.distortion, dtype=float).reshape(-1)
        reason = check_distortion(d)
        if reason:
            raise ValueError(f'camera {self.name}: distortion {reason}')
        R0 = np.array(self.R0, dtype=float)
        if R0.size != 9:
            raise ValueError(f'camera {self.name}: rotation must have 9 values, got '
                             f'{R0.size}')
        R0 = R0.reshape(3, 3)
        reason = check_rotation(R0)
        if reason:
            raise ValueError(f'camera {self.name}: rotation {reason}')
        x0 = np.array(self.x0, dtype=float).reshape(-1)
        if x0.size != 3 or not np.all(np.isfinite(x0)):
            raise ValueError(f'camera {self.name}: translation must be 3 finite values')
        for a in (K, d, R0, x0):
            a.setflags(write=False)
        put('K', K)
        put('distortion', d)
        put('R0', R0)
        put('x0', x0)
        put('has_distortion', bool(np.any(d != 0.0)))

    # ------------------------------------------------------------ construction
    @classmethod
    def looking_at(cls, name: str, K, width: int, height: int, eye: Sequence[float],
                   target: Sequence[float], up: Sequence[float] = (0.0, 0.0, 1.0),
                   distortion=None) -> 'CameraModel':
        """Return a camera at ``eye`` (base frame, m) whose optical axis meets ``target``."""
        R0, x0 = look_at(eye, target, up)
        return cls(name, K, np.zeros(5) if distortion is None else distortion, width,
                   height, R0, x0)

    def replace(self, **changes) -> 'CameraModel':
        """Return a copy with some attributes changed (validated again)."""
        values = {'name': self.name, 'K': self.K, 'distortion': self.distortion,
                  'width': self.width, 'height': self.height, 'R0': self.R0, 'x0': self.x0}
        values.update(changes)
        return CameraModel(**values)

    def scaled(self, factor: float) -> 'CameraModel':
        """Return the same camera at ``factor`` times the resolution (K rows 1-2 scaled)."""
        K = self.K.copy()
        K[:2] *= float(factor)
        return self.replace(K=K, width=int(round(self.width * factor)),
                            height=int(round(self.height * factor)))

    @property
    def frame_id(self) -> str:
        """
        Return the optical frame id: ``<name>_optical``.

        The single camera of a one-camera setup, named ``camera`` (topics
        ``camera/image_raw``), keeps DESIGN.md's frame ``trunk_camera_optical``.
        """
        return 'trunk_camera_optical' if self.name == LEGACY_CAMERA_NAME else \
            self.name + '_optical'

    @property
    def position(self) -> np.ndarray:
        """Return the camera centre in the base frame, (3,): -R0^T x0."""
        return -self.R0.T @ self.x0

    # ------------------------------------------------------------ geometry
    def to_camera(self, points) -> np.ndarray:
        """Return base-frame points (..., 3) in the camera frame, (..., 3)."""
        p = np.asarray(points, dtype=float)
        return p @ self.R0.T + self.x0

    def distort_normalised(self, xn: np.ndarray) -> np.ndarray:
        """Apply plumb_bob to normalised image coordinates (..., 2)."""
        xn = np.asarray(xn, dtype=float)
        if not self.has_distortion:
            return xn
        out = _kernels.distort_points(np.ascontiguousarray(xn.reshape(-1, 2)),
                                      self.distortion)
        return out.reshape(xn.shape)

    def pixels_of_normalised(self, xn: np.ndarray) -> np.ndarray:
        """Return pixels (..., 2) of normalised coordinates (..., 2) through K (skew too)."""
        K = self.K
        xn = np.asarray(xn, dtype=float)
        out = np.empty(xn.shape[:-1] + (2,))  # filled in place: np.stack costs as much
        out[..., 0] = K[0, 0] * xn[..., 0] + K[0, 1] * xn[..., 1] + K[0, 2]
        out[..., 1] = K[1, 1] * xn[..., 1] + K[1, 2]
        return out

    def normalised_of_pixels(self, px: np.ndarray) -> np.ndarray:
        """Return normalised coordinates (..., 2) of ideal (undistorted) pixels (..., 2)."""
        K = self.K
        y = (px[..., 1] - K[1, 2]) / K[1, 1]
        x = (px[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
        return np.stack([x, y], axis=-1)

    def project_camera(self, points_camera, distort: bool = True) -> np.ndarray:
        """
        Return the pixels (..., 2) of camera-frame points (..., 3); z must be > 0.

        With ``distort`` False the ideal pinhole pixels (what ``undistort_pixels``
        returns for the distorted ones).
        """
        m = np.asarray(points_camera, dtype=float)
        xn = m[..., :2] / m[..., 2:3]
        if distort:
            xn = self.distort_normalised(xn)
        return self.pixels_of_normalised(xn)

    def project(self, points, distort: bool = True) -> np.ndarray:
        """
        Return the pixel coordinates of base-frame points.

        Parameters
        ----------
        points : (..., 3)
            Points in ``trunk_base`` (m), in front of the camera.
        distort : bool
            Apply the lens distortion (the pixels of the raw image); False gives the
            ideal pinhole pixels.

        Returns
        -------
        (..., 2)
            (u, v) pixels, OpenCV's convention (pixel centres at integers).

        """
        return self.project_camera(self.to_camera(points), distort)

    def depth(self, points) -> np.ndarray:
        """Return the camera z (depth, m) of base-frame points (..., 3)."""
        p = np.asarray(points, dtype=float)
        return p @ self.R0[2] + self.x0[2]

    def undistort_pixels(self, px, iterations: int = 20) -> np.ndarray:
        """
        Return the ideal pinhole pixels (..., 2) of raw (distorted) pixels (..., 2).

        The inverse of ``project``'s distortion (skew included, which OpenCV's
        undistortPoints ignores), by Newton's method on the normalised coordinates,
        to about 1e-14. Non-finite input, points that map far outside the image and
        points where the lens model folds over (no convergence) come back as NaN.
        """
        p = np.asarray(px, dtype=float)
        if not self.has_distortion:
            return p.copy()
        shape = p.shape
        # per point in one compiled call (numpy's Newton steps over the array had cost
        # ~0.36 ms for one marker's four corners, most of them running all iterations)
        x, good = _kernels.undistort_normalised(
            np.ascontiguousarray(self.normalised_of_pixels(p.reshape(-1, 2))),
            self.distortion, int(iterations), _MAX_NORMALISED)
        out = self.pixels_of_normalised(x)
        out[~good] = np.nan
        return out.reshape(shape)

    def in_image(self, px, margin: float = 0.0) -> np.ndarray:
        """Tell per pixel (..., 2) whether it lies inside the image, ``margin`` px in."""
        p = np.asarray(px, dtype=float)
        return ((p[..., 0] >= margin) & (p[..., 1] >= margin)
                & (p[..., 0] <= self.width - 1 - margin)
                & (p[..., 1] <= self.height - 1 - margin))
