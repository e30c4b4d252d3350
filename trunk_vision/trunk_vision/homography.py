"""
Plane rotation from a homography (paper Section 3.2, [18]-[25]); ROS-free.

The projective homography G of a plate's four corners (reference image -> current
image, [25]) is estimated by a normalised DLT in float64 (cv2.findHomography rounds
its points to float32, which alone costs about 1e-5 in the rotation). The Euclidean
homography ``H = K^-1 G K`` is scaled so that its middle singular value is 1 and its
sign makes the depth ratios positive, then decomposed (Faugeras' SVD method, as in
Ma, Soatto, Kosecka and Sastry, An Invitation to 3-D Vision, Sec. 5.3.3) into its
four solutions ``H = Rbar + t n*^T``. The one physical solution is chosen by the
known reference normal (the plate axis ``R_ref e_z`` with the sign that makes
``d* = n*^T m*`` positive), points in front of the camera and a reprojection check.
Then ``R_s = Rbar_s R_s*`` [22].
"""

from dataclasses import dataclass
import enum
from typing import Optional

import numpy as np


class PlaneStatus(enum.Enum):
    """How a plate rotation was found."""

    OK = 'ok'
    PURE_ROTATION = 'pure rotation: H is a rotation, any normal fits'
    PRIOR_FALLBACK = 'decomposition ill-conditioned: rotation from the known normal'
    DEGENERATE_POINTS = 'corners degenerate (collinear or coincident)'
    NO_PHYSICAL_SOLUTION = 'no decomposition with the plane in front of the camera'


@dataclass
class PlaneRotation:
    """The result of ``plane_rotation_full``."""

    R: Optional[np.ndarray]
    """Plate rotation in the camera frame R_s = Rbar R_ref, (3, 3), or None."""
    R_bar: Optional[np.ndarray]
    """Rotation between reference and current plate, (3, 3), or None."""
    normal: Optional[np.ndarray]
    """Reference plane normal n* of the chosen solution, camera frame, (3,)."""
    t_over_d: Optional[np.ndarray]
    """Translation over the reference distance, xbar / d*, (3,)."""
    normal_angle: float
    """Angle between the chosen normal and the prior normal (rad)."""
    reprojection_px: float
    """RMS of G p* - p over the corners (px)."""
    status: PlaneStatus


def homography_dlt(src: np.ndarray, dst: np.ndarray) -> Optional[np.ndarray]:
    """
    Estimate G with dst ~ G src by the normalised DLT in float64.

    Parameters
    ----------
    src, dst : (M, 2), M >= 4
        Corresponding pixel points.

    Returns
    -------
    (3, 3) with G[2, 2] scaled to 1 when possible (Frobenius norm 1 otherwise), or
    None for degenerate points.

    """
    src = np.asarray(src, dtype=float).reshape(-1, 2)
    dst = np.asarray(dst, dtype=float).reshape(-1, 2)
    if src.shape[0] < 4 or src.shape != dst.shape:
        return None
    Ts, a = _normaliser(src)
    Td, b = _normaliser(dst)
    if Ts is None or Td is None:
        return None
    m = a.shape[0]
    A = np.zeros((2 * m, 9))
    x, y = a[:, 0], a[:, 1]
    u, v = b[:, 0], b[:, 1]
    A[0::2, 0] = x
    A[0::2, 1] = y
    A[0::2, 2] = 1.0
    A[0::2, 6] = -u * x
    A[0::2, 7] = -u * y
    A[0::2, 8] = -u
    A[1::2, 3] = x
    A[1::2, 4] = y
    A[1::2, 5] = 1.0
    A[1::2, 6] = -v * x
    A[1::2, 7] = -v * y
    A[1::2, 8] = -v
    _, sv, vt = np.linalg.svd(A)
    if m == 4 and sv[7] < 1e-12 * sv[0]:
        return None  # three collinear points: no unique homography
    Gn = vt[-1].reshape(3, 3)
    G = np.linalg.solve(Td, Gn @ Ts)
    scale = G[2, 2] if abs(G[2, 2]) > 1e-12 * np.abs(G).max() else np.linalg.norm(G)
    return G / scale


def _normaliser(p: np.ndarray):
    """Return Hartley's similarity T (centroid 0, mean distance sqrt 2) and T p."""
    c = p.mean(axis=0)
    d = np.sqrt(((p - c) ** 2).sum(axis=1)).mean()
    if not np.isfinite(d) or d < 1e-12:
        return None, None
    s = np.sqrt(2.0) / d
    T = np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])
    return T, (p - c) * s


def decompose_homography(H: np.ndarray, tol: float = 1e-12):
    """
    Decompose a Euclidean homography into its (up to four) solutions.

    ``H`` must already be scaled (middle singular value 1, positive depth ratios).
    Returns a list of ``(R_bar, t_over_d, normal)``; an empty list when H is a
    rotation (sigma_1 = sigma_3), whose normal is arbitrary.
    """
    HtH = H.T @ H
    w, V = np.linalg.eigh(HtH)          # ascending
    w = w[::-1]
    V = V[:, ::-1]
    if np.linalg.det(V) < 0:
        V = -V
    s1, s3 = w[0], w[2]
    if s1 - s3 < tol:
        return []
    v1, v2, v3 = V[:, 0], V[:, 1], V[:, 2]
    a = np.sqrt(max(1.0 - s3, 0.0))
    b = np.sqrt(max(s1 - 1.0, 0.0))
    c = np.sqrt(s1 - s3)
    out = []
    Hv2 = H @ v2
    for sign in (1.0, -1.0):
        u = (a * v1 + sign * b * v3) / c
        U = np.column_stack([v2, u, np.cross(v2, u)])
        Hu = H @ u
        W = np.column_stack([Hv2, Hu, np.cross(Hv2, Hu)])
        R = W @ U.T
        n = np.cross(v2, u)
        t = (H - R) @ n
        out.append((R, t, n))
        out.append((R, -t, -n))
    return out


def rotation_from_known_normal(H: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """
    Return the rotation R nearest to H on the plane orthogonal to ``normal``.

    ``H = R + t n^T`` gives ``H P = R P`` with ``P = I - n n^T``; R is the
    orthogonal Procrustes solution (det +1) of that, well conditioned even when the
    plate barely moved.
    """
    n = normal / np.linalg.norm(normal)
    P = np.eye(3) - np.outer(n, n)
    U, _, Vt = np.linalg.svd(H @ P)
    D = np.diag([1.0, 1.0, np.linalg.det(U @ Vt)])
    return U @ D @ Vt


def plane_rotation_full(ref_px: np.ndarray, cur_px: np.ndarray, K: np.ndarray,
                        R_ref: np.ndarray, max_normal_angle: float = 0.35,
                        max_reprojection_px: float = 2.0) -> PlaneRotation:
    """
    Compute a plate's rotation from its reference and current corners, with a status.

    Parameters
    ----------
    ref_px, cur_px : (M, 2), M >= 4
        Undistorted pixel corners in the reference and current image.
    K : (3, 3)
        Camera intrinsics.
    R_ref : (3, 3)
        The reference plate's rotation in the camera frame, R_s*; its z axis is the
        plane normal up to sign.
    max_normal_angle : float
        A solution whose normal is farther than this from the prior (rad) is not
        physical.
    max_reprojection_px : float
        A homography that does not map the corners within this RMS (px) is refused.

    """
    ref_px = np.asarray(ref_px, dtype=float).reshape(-1, 2)
    cur_px = np.asarray(cur_px, dtype=float).reshape(-1, 2)
    K = np.asarray(K, dtype=float)
    R_ref = np.asarray(R_ref, dtype=float)
    bad = PlaneRotation(None, None, None, None, np.inf, np.inf,
                        PlaneStatus.DEGENERATE_POINTS)
    G = homography_dlt(ref_px, cur_px)
    if G is None:
        return bad
    proj = np.column_stack([ref_px, np.ones(len(ref_px))]) @ G.T
    if np.any(np.abs(proj[:, 2]) < 1e-12):
        return bad
    reproj = float(np.sqrt(np.mean(np.sum((proj[:, :2] / proj[:, 2:] - cur_px) ** 2,
                                          axis=1))))
    Kinv = np.linalg.inv(K)
    H = Kinv @ G @ K
    H = H / np.linalg.svd(H, compute_uv=False)[1]
    m_ref = np.column_stack([ref_px, np.ones(len(ref_px))]) @ Kinv.T
    m_cur = np.column_stack([cur_px, np.ones(len(cur_px))]) @ Kinv.T
    # depth ratios alpha_i = z*/z must be positive: m ~ alpha H m*, fix H's sign.
    if np.sum(np.einsum('ij,ij->i', m_cur, m_ref @ H.T)) < 0:
        H = -H
    # prior normal: the plate axis, signed so that d* = n*^T m* > 0.
    n_prior = R_ref[:, 2].copy()
    if np.mean(m_ref @ n_prior) < 0:
        n_prior = -n_prior
    if reproj > max_reprojection_px:
        return PlaneRotation(None, None, None, None, np.inf, reproj,
                             PlaneStatus.NO_PHYSICAL_SOLUTION)
    solutions = decompose_homography(H)
    if not solutions:
        U, _, Vt = np.linalg.svd(H)
        R_bar = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        return PlaneRotation(R_bar @ R_ref, R_bar, n_prior, np.zeros(3), 0.0, reproj,
                             PlaneStatus.PURE_ROTATION)
    best = None
    for R_bar, t, n in solutions:
        if np.linalg.det(R_bar) < 0.5:
            continue
        # points in front: the reference plane n^T m* = d* > 0 for every corner, and
        # the current depths (1 + n^T R_bar^T t ...) positive: n^T m* > 0 suffices
        # with alpha > 0 (checked by H's sign) for the current points.
        if np.any(m_ref @ n <= 0.0):
            continue
        cur_depth = 1.0 + (n @ R_bar.T @ t)   # d / d* = 1 + n*^T Rbar^T t
        if cur_depth <= 0.0:
            continue
        angle = float(np.arccos(np.clip(n @ n_prior, -1.0, 1.0)))
        if best is None or angle < best[0]:
            best = (angle, R_bar, t, n)
    if best is None or best[0] > max_normal_angle:
        angle = np.inf if best is None else best[0]
        R_bar = rotation_from_known_normal(H, n_prior)
        status = PlaneStatus.PRIOR_FALLBACK
        if best is None:
            return PlaneRotation(None, None, None, None, angle, reproj,
                                 PlaneStatus.NO_PHYSICAL_SOLUTION)
        return PlaneRotation(R_bar @ R_ref, R_bar, n_prior, (H - R_bar) @ n_prior, angle,
                             reproj, status)
    angle, R_bar, t, n = best
    return PlaneRotation(R_bar @ R_ref, R_bar, n, t, angle, reproj, PlaneStatus.OK)


def plane_rotation(ref_px: np.ndarray, cur_px: np.ndarray, K: np.ndarray,
                   R_ref: np.ndarray) -> np.ndarray:
    """
    Return the rotation R_s of a plate in the camera frame, (3, 3).

    From its four reference and current pixel corners: homography G, ``H = K^-1 G K``,
    decomposition, the solution chosen by the known plate axis ``R_ref e_z``; then
    ``R_s = Rbar R_ref``. Raises ValueError when no physical solution exists (use
    ``plane_rotation_full`` for a status instead).
    """
    result = plane_rotation_full(ref_px, cur_px, K, R_ref)
    if result.R is None:
        raise ValueError(f'plane_rotation: {result.status.value}')
    return result.R
