"""
Constant-curvature kinematics of an N-section continuum robot (ROS-free core).

Paper equations [3]-[10]. Section ``s`` with twist ``phi_s``, curvature ``kappa_s``
and arc length ``l_s`` maps its end frame into its start frame by::

    R_{s-1}^s = Rz(phi_s) Ry(-kappa_s l_s)
    t_{s-1}^s = Rz(phi_s) [l f(kappa_s l_s), 0, l g(kappa_s l_s)]^T

with ``f(theta) = (cos(theta) - 1) / theta`` and ``g(theta) = sin(theta) / theta``,
which equals the paper's [5] and stays finite and exact at ``kappa -> 0`` (both are
evaluated in forms with no 0/0, and their derivatives by series near zero).

Joint vector ``q = [phi_1, kappa_1, ..., phi_N, kappa_N]`` [9]; task pose
``p = [x, y, z, theta_x, theta_y]`` [8] with the tip tangent
``a = R_0^N e_z = Ry(theta_y) Rx(theta_x) e_z``.

Everything that walks the chain does so once forward and once backward, so the task
pose with its Jacobian costs O(N). The walks themselves are the compiled kernels of
``kernels.py`` (numba); this class checks its inputs and calls them.
"""

from dataclasses import dataclass
import enum
from typing import Optional, Sequence, Tuple, Union

import numpy as np

from . import kernels as _kernels

ArrayLike = Union[Sequence[float], np.ndarray]

# The section functions f, g and their derivatives (series near 0) are compiled
# ufuncs of kernels.py: scalars or arrays of any shape.
_f, _g, _df, _dg = _kernels.arc_f, _kernels.arc_g, _kernels.arc_df, _kernels.arc_dg


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return a x b over the last axis of (..., 3) arrays (np.cross costs 10x more)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


# Public names of the section functions above, for packages that differentiate
# through the model themselves (trunk_vision's projection Jacobians).
arc_f, arc_g, arc_df, arc_dg, cross3 = _f, _g, _df, _dg, _cross


def rot_x(angle: float) -> np.ndarray:
    """Return the rotation about x by ``angle`` (rad), (3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    """Return the rotation about y by ``angle`` (rad), (3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> np.ndarray:
    """Return the rotation about z by ``angle`` (rad), (3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def skew(v: ArrayLike) -> np.ndarray:
    """Return the cross-product matrix [v]x of a 3-vector, (3, 3)."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def tangent_angles(a: ArrayLike) -> Tuple[float, float]:
    """
    Return the angles (theta_x, theta_y) of a tangent ``a``.

    They satisfy ``a = Ry(theta_y) Rx(theta_x) e_z``; ``a`` need not be unit length.
    """
    ax, ay, az = np.asarray(a, dtype=float)
    return float(np.arctan2(-ay, np.hypot(ax, az))), float(np.arctan2(ax, az))


def tangent_from_angles(theta_x: float, theta_y: float) -> np.ndarray:
    """Return the unit tangent ``Ry(theta_y) Rx(theta_x) e_z``, (3,)."""
    return np.array([np.sin(theta_y) * np.cos(theta_x), -np.sin(theta_x),
                     np.cos(theta_y) * np.cos(theta_x)])


def task_pose_from_frame(T_base_tip: np.ndarray) -> np.ndarray:
    """Return the task pose p = [x, y, z, theta_x, theta_y] of a (4, 4) tip frame."""
    theta_x, theta_y = tangent_angles(T_base_tip[:3, 2])
    return np.array([*T_base_tip[:3, 3], theta_x, theta_y])


class JointFit(enum.Enum):
    """How ``section_joints_fit`` obtained a section's joints."""

    EXACT = 0
    """The rotation is of the model's form; closed-form full-range atan2."""
    LEAST_SQUARES = 1
    """Not of the model's form: the nearest model rotation (Frobenius norm)."""
    STRAIGHT = 2
    """The section is straight (|kappa l| tiny): phi comes from the twist Rz(phi)."""


@dataclass(frozen=True)
class SectionJoints:
    """Result of fitting (phi, kappa) of one section to a measured rotation."""

    phi: float
    kappa: float
    residual: float
    """Frobenius distance between the measured and the fitted model rotation."""
    status: JointFit


class TrunkModel:
    """
    The kinematic model of an N-section constant-curvature continuum robot.

    Parameters
    ----------
    section_lengths : sequence of float, (N,)
        Arc length l_s of each section (m), N >= 1, all positive.
    max_bend : float or sequence of float, optional
        Mechanical limit of |kappa_s l_s| per section (rad), in (0, pi]. Default pi.

    """

    def __init__(self, section_lengths: ArrayLike,
                 max_bend: Optional[Union[float, ArrayLike]] = None) -> None:
        lengths = np.asarray(section_lengths, dtype=float).reshape(-1)
        if lengths.size < 1:
            raise ValueError('a TrunkModel needs at least one section')
        if not np.all(np.isfinite(lengths)) or np.any(lengths <= 0.0):
            raise ValueError(f'section lengths must be finite and positive, got {lengths}')
        self.section_lengths = lengths
        bend = np.pi if max_bend is None else max_bend
        bend = np.broadcast_to(np.asarray(bend, dtype=float), lengths.shape).copy()
        if not np.all(np.isfinite(bend)) or np.any(bend <= 0.0) or np.any(bend > np.pi):
            raise ValueError(f'max_bend must lie in (0, pi] rad per section, got {bend}')
        self.max_bend = bend
        self._arc_cache: dict = {}

    # ------------------------------------------------------------------ basics
    @property
    def n_sections(self) -> int:
        """Return the number of sections N."""
        return int(self.section_lengths.size)

    @property
    def n_joints(self) -> int:
        """Return the length of q, 2N."""
        return 2 * self.n_sections

    @property
    def total_length(self) -> float:
        """Return the sum of the section lengths (m)."""
        return float(self.section_lengths.sum())

    @property
    def kappa_limits(self) -> np.ndarray:
        """Return the largest |kappa_s| per section (1/m), (N,): max_bend / l."""
        return self.max_bend / self.section_lengths

    def joint_names(self) -> list:
        """Return the joint names in q's order: phi1, kappa1, phi2, kappa2, ..."""
        names = []
        for s in range(1, self.n_sections + 1):
            names += [f'phi{s}', f'kappa{s}']
        return names

    def check_q(self, q: ArrayLike) -> np.ndarray:
        """Return q as a float (2N,) array, or raise ValueError for a wrong size."""
        q = np.ascontiguousarray(q, dtype=float).reshape(-1)
        if q.size != self.n_joints:
            raise ValueError(f'q must have {self.n_joints} entries, got {q.size}')
        return q

    def within_limits(self, q: ArrayLike, margin: float = 0.0) -> bool:
        """Tell whether every |kappa_s l_s| <= max_bend_s - margin (rad)."""
        q = self.check_q(q)
        return bool(np.all(np.abs(q[1::2] * self.section_lengths)
                           <= self.max_bend - margin + 1e-12))

    def clip_to_limits(self, q: ArrayLike, margin: float = 0.0) -> np.ndarray:
        """Return q with each kappa clipped to the curvature limit less ``margin`` rad."""
        q = self.check_q(q).copy()
        kmax = np.maximum(self.max_bend - margin, 0.0) / self.section_lengths
        q[1::2] = np.clip(q[1::2], -kmax, kmax)
        return q

    def sample_q(self, rng: np.random.Generator, bend: Optional[float] = None,
                 straight_fraction: float = 0.0) -> np.ndarray:
        """
        Draw a random q: phi uniform in [-pi, pi), kappa l uniform in +-bend.

        ``bend`` defaults to the model's limit; with ``straight_fraction`` > 0 that share
        of the sections is made exactly straight (kappa = 0).
        """
        bend_max = self.max_bend if bend is None else np.minimum(bend, self.max_bend)
        q = np.empty(self.n_joints)
        q[0::2] = rng.uniform(-np.pi, np.pi, self.n_sections)
        q[1::2] = rng.uniform(-1.0, 1.0, self.n_sections) * bend_max / self.section_lengths
        if straight_fraction > 0.0:
            straight = rng.random(self.n_sections) < straight_fraction
            q[1::2][straight] = 0.0
        return q

    # ------------------------------------------------------- one section [3]-[5]
    @staticmethod
    def section_rotation(phi: float, kappa: float, length: float) -> np.ndarray:
        """Return R_{s-1}^s = Rz(phi) Ry(-kappa l), (3, 3)."""
        cp, sp = np.cos(phi), np.sin(phi)
        theta = kappa * length
        c, s = np.cos(theta), np.sin(theta)
        return np.array([[cp * c, -sp, -cp * s],
                         [sp * c, cp, -sp * s],
                         [s, 0.0, c]])

    @staticmethod
    def section_translation(phi: float, kappa: float, length: float) -> np.ndarray:
        """Return t_{s-1}^s of [5], finite at kappa = 0, (3,)."""
        theta = kappa * length
        x = length * _f(theta)
        return np.array([np.cos(phi) * x, np.sin(phi) * x, length * _g(theta)])

    def section_transform(self, phi: float, kappa: float, length: float) -> np.ndarray:
        """Return A_s of [4]: the end frame of a section in its start frame, (4, 4)."""
        T = np.eye(4)
        T[:3, :3] = self.section_rotation(phi, kappa, length)
        T[:3, 3] = self.section_translation(phi, kappa, length)
        return T

    # ---------------------------------------------------------- the chain [7]
    def section_transforms(self, q: ArrayLike) -> np.ndarray:
        """Return every section's A_s at once, (N, 4, 4) (vectorised [4]-[5])."""
        return _kernels.section_transforms(self.check_q(q), self.section_lengths)

    def frames(self, q: ArrayLike) -> np.ndarray:
        """
        Return the section end frames in the base frame.

        Returns
        -------
        np.ndarray, (N+1, 4, 4)
            ``T_0^s`` for s = 0..N; the first is the identity.

        """
        return _kernels.chain_frames(self.check_q(q), self.section_lengths)

    def tip_frame(self, q: ArrayLike) -> np.ndarray:
        """Return T_0^N, the tip frame in the base frame, (4, 4)."""
        return self.frames(q)[-1]

    def task_pose(self, q: ArrayLike) -> np.ndarray:
        """Return the task pose p = f(q) = [x, y, z, theta_x, theta_y] of [8], (5,)."""
        return task_pose_from_frame(self.tip_frame(q))

    # ------------------------------------------------------- Jacobians [10]
    def tip_jacobian(self, q: ArrayLike) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Return the tip frame with the Jacobians of its position and tangent.

        Returns
        -------
        T_base_tip : (4, 4)
        J_position : (3, 2N), d(tip position)/dq in base
        J_tangent : (3, 2N), d(a = R_0^N e_z)/dq in base

        """
        T, J_pos, J_tan = _kernels.tip_jacobian(self.check_q(q), self.section_lengths)
        return T[-1], J_pos, J_tan

    def jacobian(self, q: ArrayLike) -> np.ndarray:
        """Return the analytic task Jacobian J = dp/dq of [10], (5, 2N)."""
        return self.task_pose_and_jacobian(q)[1]

    def task_pose_and_jacobian(self, q: ArrayLike) -> Tuple[np.ndarray, np.ndarray]:
        """Return the task pose (5,) and its Jacobian (5, 2N) from one walk of the chain."""
        return _kernels.task_pose_and_jacobian(self.check_q(q), self.section_lengths)

    # ------------------------------------------------------------- backbone
    def backbone_arc(self, points_per_section: int) -> Tuple[np.ndarray, np.ndarray]:
        """
        Tell where the backbone samples lie.

        Returns ``section (M,)``, the 0-based section index of each sample (the base
        point counts as section 0 at arc 0), and ``arc (M,)``, its arc length from that
        section's start (m); M = 1 + N * points_per_section. Both are computed once per
        ``points_per_section`` (the controller asks every step) and shared: do not
        modify them.
        """
        k = int(points_per_section)
        cached = self._arc_cache.get(k)
        if cached is not None:
            return cached
        if k < 1:
            raise ValueError('points_per_section must be >= 1')
        n = self.n_sections
        section = np.concatenate([[0], np.repeat(np.arange(n), k)]).astype(np.int64)
        frac = np.tile(np.arange(1, k + 1) / k, n)
        arc = np.concatenate([[0.0], frac * np.repeat(self.section_lengths, k)])
        self._arc_cache[k] = (section, arc)
        return section, arc

    def backbone(self, q: ArrayLike, points_per_section: int = 10,
                 frames: Optional[np.ndarray] = None) -> np.ndarray:
        """
        Return points along the backbone in the base frame.

        ``frames`` (N+1, 4, 4), when given, must be ``frames(q)`` (saves computing it).

        Returns
        -------
        np.ndarray, (M, 3)
            The base, then ``points_per_section`` points evenly spaced in arc length
            along each section (its end included); M = 1 + N * points_per_section.

        """
        return self.backbone_jacobians(q, points_per_section, with_jacobians=False,
                                       frames=frames)[0]

    def backbone_jacobians(self, q: ArrayLike, points_per_section: int = 10,
                           with_jacobians: bool = True, frames: Optional[np.ndarray] = None
                           ) -> Tuple[np.ndarray, Optional[np.ndarray]]:
        """
        Return backbone points and their Jacobians.

        Returns
        -------
        points : (M, 3)
            As ``backbone``.
        jacobians : (M, 3, 2N) or None
            d(point)/dq in base; a point in section s depends on joints of sections
            1..s only.

        """
        q = self.check_q(q)
        T = _kernels.chain_frames(q, self.section_lengths) if frames is None else \
            np.ascontiguousarray(frames, dtype=float)
        section, arc = self.backbone_arc(points_per_section)
        points, J = _kernels.backbone_jacobians(q, self.section_lengths, T, section, arc,
                                                with_jacobians)
        return points, (J if with_jacobians else None)

    # ---------------------------------------------- inverse of one section [27]
    def section_joints(self, R_rel: np.ndarray, length: float) -> Tuple[float, float]:
        """
        Return the full-range (phi, kappa) of a section from its rotation R_{s-1}^s.

        The paper's acos forms [27] lose both signs; this uses
        ``phi = atan2(-R12, R22)``, ``kappa l = atan2(R31, R33)`` and, when the rotation
        is not exactly of the model's form (a measured one never is), refines them to
        the nearest model rotation in the Frobenius norm. At kappa = 0, R = Rz(phi)
        and phi is still returned.
        """
        fit = section_joints_fit(R_rel, length)
        return fit.phi, fit.kappa


def section_joints_fit(R_rel: np.ndarray, length: float, tol: float = 1e-12,
                       max_iterations: int = 20) -> SectionJoints:
    """
    Fit (phi, kappa) of one section to a rotation: the nearest model rotation.

    Minimises ``|| Rz(phi) Ry(-kappa l) - R_rel ||_F`` by Gauss-Newton from the
    closed-form full-range estimate; exact model rotations return at once.

    Parameters
    ----------
    R_rel : (3, 3)
        Measured rotation of the section's end frame in its start frame.
    length : float
        Arc length of the section (m), > 0.
    tol : float
        Gauss-Newton stops when a step is below this (rad).
    max_iterations : int
        Gauss-Newton steps at most.

    """
    R = np.asarray(R_rel, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError('R_rel must be a finite (3, 3) matrix')
    if not length > 0.0:
        raise ValueError('length must be positive')
    phi = float(np.arctan2(-R[0, 1], R[1, 1]))
    theta = float(np.arctan2(R[2, 0], R[2, 2]))
    model = TrunkModel.section_rotation(phi, theta, 1.0)
    residual = float(np.linalg.norm(model - R))
    status = JointFit.EXACT
    if residual > 1e-10:
        status = JointFit.LEAST_SQUARES
        for _ in range(max_iterations):
            model = TrunkModel.section_rotation(phi, theta, 1.0)
            r = (model - R).reshape(-1)
            d_phi = (skew([0.0, 0.0, 1.0]) @ model).reshape(-1)
            d_theta = (-model @ skew([0.0, 1.0, 0.0])).reshape(-1)
            A = np.stack([d_phi, d_theta], axis=1)
            step, *_ = np.linalg.lstsq(A, -r, rcond=None)
            phi += step[0]
            theta += step[1]
            if np.max(np.abs(step)) < tol:
                break
        phi = float(np.arctan2(np.sin(phi), np.cos(phi)))
        theta = float(np.arctan2(np.sin(theta), np.cos(theta)))
        residual = float(np.linalg.norm(TrunkModel.section_rotation(phi, theta, 1.0) - R))
    if abs(theta) < 1e-12:
        status = JointFit.STRAIGHT if status == JointFit.EXACT else status
    return SectionJoints(phi=phi, kappa=theta / length, residual=residual, status=status)
