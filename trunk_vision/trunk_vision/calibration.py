"""
Extrinsic calibration of the fixed cameras from the robot itself; ROS-free.

With the robot held at a known configuration ``q_ref`` (the reference configuration
of the paper's Section 3), every marker's corners are known in ``trunk_base``
(``MarkerSet.corners_base(model.frames(q_ref))``). Each camera (its intrinsics and
lens known, its pose ``R0, x0`` guessed or unknown) sees some of them; this module
measures each camera's pose instead of assuming it, as the paper does.

Two stages:

1. Per camera, PnP over all the markers it sees: the raw pixel corners are undistorted
   through the ``CameraModel`` and taken to normalised image coordinates (skew
   included), then ``cv2.solvePnP`` (SQPNP, and IPPE per marker as further seeds; the
   seed of least reprojection error over all of the camera's corners wins), polished
   by ``cv2.solvePnPRefineLM``. Its RMS (``pnp_rms_px``) measures how well the rig at
   ``q_ref`` as given explains that camera's view.
2. One joint Levenberg-Marquardt refinement of all reprojection residuals of all the
   accepted cameras, whose unknowns are every camera's pose (a rotation increment and
   a translation per camera) and a small correction ``dq`` of the robot's
   configuration around ``q_ref`` with a Gaussian prior (``q_sigma``): the cameras
   share the robot, so they must agree on one robot pose. Residuals are in ideal
   (undistorted) pixels, analytic Jacobian.

What is and is not observable. The markers sit at the section ends, so every marker
rides on section 1's end frame: any change of ``(phi_1, kappa_1)`` moves all markers by
one rigid motion, which every camera's pose can absorb exactly. Section 1's joints are
therefore not observable from the images (a gauge freedom): only their prior fixes
them, and an error in ``q_ref`` of section 1 becomes a common rigid error of all the
calibrated poses in ``trunk_base``, invisible in the residual. The shape beyond
section 1 (``phi_s, kappa_s``, s >= 2: the sections' poses relative to section 1) is
observable from any camera that sees markers on both sides of a section, and the
cameras' poses relative to the robot are observable from their own corners. An error
of ``q_ref`` there shows up as a large ``pnp_rms_px`` and as a correction ``dq`` beyond
its prior (``q_mismatch``); with ``estimate_q=False`` it stays in the residual.

A camera is refused, with a status and a reason, when it sees fewer than
``min_markers`` markers, when PnP finds no pose in front of the camera, when the
posterior uncertainty of its pose in the joint fit (Gauss-Newton covariance,
``corner_sigma`` px per corner) exceeds ``max_position_std`` (its optical centre, m)
or ``max_rotation_std`` (rad), or when its corners stay off by more than
``max_rms_px`` after the fit. Refused cameras take no part in the joint fit.

``write_parameters`` writes the result as a complete parameters file: the input
file's robot and rig, every camera's group (intrinsics as given, the calibrated pose)
and the input's node sections, loadable by ``RobotConfig.from_yaml``.
"""

from dataclasses import dataclass, field
import enum
import math
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import cv2
import numpy as np
from trunk_kinematics import CameraModel, MarkerSet, skew, TrunkModel
from trunk_kinematics.config import CAMERA_FIELDS, flatten, LEGACY_CAMERA_FIELDS
import yaml

from .estimator import points_jacobian

RawCorners = Mapping[int, np.ndarray]
"""Marker id -> (4, 2) raw (distorted) pixels, OpenCV's corner order."""


class CalibrationStatus(enum.Enum):
    """Outcome of calibrating one camera."""

    OK = 'calibrated'
    TOO_FEW_MARKERS = 'sees too few markers'
    PNP_FAILED = 'PnP found no pose'
    ILL_CONDITIONED = 'pose not determined by the corners'
    HIGH_RESIDUAL = 'corners disagree with the robot at q_ref'


@dataclass
class CameraCalibration:
    """The calibration of one camera."""

    name: str
    status: CalibrationStatus
    reason: str
    """Why it is refused ('' when OK), with the figures."""
    R0: np.ndarray
    """(3, 3) base -> camera optical frame; the given guess when refused."""
    x0: np.ndarray
    """(3,) m = R0 X + x0; the given guess when refused."""
    markers_used: Tuple[int, ...] = ()
    """Ids of the markers whose corners entered the fit."""
    corners_used: int = 0
    pnp_rms_px: float = math.inf
    """RMS corner error of the per-camera PnP with the rig at q_ref as given (px)."""
    rms_px: float = math.inf
    """RMS corner error after the joint refinement (px)."""
    position_std: float = math.inf
    """Posterior std of the optical centre relative to the robot, largest axis (m)."""
    rotation_std: float = math.inf
    """Posterior std of the rotation relative to the robot, largest axis (rad)."""
    moved_from_guess: Tuple[float, float] = (math.nan, math.nan)
    """Distance (m) and angle (rad) between the calibrated and the given pose."""

    @property
    def ok(self) -> bool:
        """Tell whether the camera was calibrated."""
        return self.status == CalibrationStatus.OK


@dataclass
class CalibrationResult:
    """Every camera's calibration and the robot pose the cameras agree on."""

    cameras: Dict[str, CameraCalibration]
    q: np.ndarray
    """(2N,) the robot's configuration of the joint fit: q_ref + dq."""
    dq: np.ndarray
    """(2N,) the correction of q_ref."""
    dq_sigmas: float
    """Largest |dq| in units of its prior std: beyond ~3, the robot was not at q_ref."""
    rms_px: float
    """RMS corner error over every accepted camera after the joint fit (px)."""
    iterations: int = 0
    converged: bool = False
    covariance: Optional[np.ndarray] = field(default=None, repr=False)
    """Posterior covariance of the joint fit's unknowns (6 per accepted camera, then dq),
    section 1's gauge included (its prior)."""

    @property
    def q_mismatch(self) -> bool:
        """Tell whether the fit moved q beyond 3 prior stds: q_ref was not the pose held."""
        return bool(self.dq_sigmas > 3.0)

    def calibrated_cameras(self, cameras: Sequence[CameraModel]) -> List[CameraModel]:
        """Return ``cameras`` with the calibrated poses (refused ones as given)."""
        out = []
        for cam in cameras:
            cal = self.cameras.get(cam.name)
            out.append(cam.replace(R0=cal.R0, x0=cal.x0) if cal is not None and cal.ok
                       else cam)
        return out


def _rotation(rvec: np.ndarray) -> np.ndarray:
    """Return the rotation matrix of a rotation vector (OpenCV's Rodrigues), (3, 3)."""
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=float).reshape(3, 1))
    return R


def _angle_between(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Return the angle (rad) of the rotation Ra^T Rb."""
    c = 0.5 * (np.trace(Ra.T @ Rb) - 1.0)
    return float(math.acos(min(1.0, max(-1.0, c))))


def _normalised(camera: CameraModel, raw_px: np.ndarray) -> np.ndarray:
    """Return normalised image coordinates (..., 2) of raw pixels (undistorted, skew out)."""
    return camera.normalised_of_pixels(camera.undistort_pixels(raw_px))


class ExtrinsicCalibrator:
    """
    Estimate every camera's pose from its view of the markers with the robot at q_ref.

    Parameters
    ----------
    model : TrunkModel
    markers : MarkerSet
    q_ref : (2N,)
        The configuration the robot is held at.
    min_markers : int
        A camera that sees fewer markers is refused.
    corner_sigma : float
        Corner noise (px) assumed for the posterior covariance.
    q_sigma : float
        Prior std of the correction of q_ref: of each phi (rad) and of each bend
        kappa l (rad).
    max_position_std : float
        A camera whose optical centre's posterior std exceeds this (m) is refused.
    max_rotation_std : float
        A camera whose rotation's posterior std exceeds this (rad) is refused. The
        defaults, at corner_sigma 0.3 px, pass a camera of the default set that sees two
        markers (31-44 mm, 1.6-2.1 deg) and refuse one marker alone (49-108 mm,
        2.4-5.3 deg); six markers give 14 mm, 0.7 deg.
    max_rms_px : float
        A camera whose RMS corner error after the joint fit exceeds this (px) is refused.
    estimate_q : bool
        False: q stays at q_ref (cameras only).
    max_iterations : int
        Levenberg-Marquardt iterations of the joint fit at most.

    """

    def __init__(self, model: TrunkModel, markers: MarkerSet, q_ref=None,
                 min_markers: int = 2, corner_sigma: float = 0.3, q_sigma: float = 0.02,
                 max_position_std: float = 0.05, max_rotation_std: float = 0.04,
                 max_rms_px: float = 2.0, estimate_q: bool = True,
                 max_iterations: int = 50) -> None:
        if markers.n_sections != model.n_sections:
            raise ValueError('the markers are of a robot with another number of sections')
        self.model = model
        self.markers = markers
        n = model.n_sections
        self.q_ref = np.zeros(2 * n) if q_ref is None else model.check_q(q_ref).copy()
        if int(min_markers) < 1:
            raise ValueError('min_markers must be at least 1')
        for name, value in (('corner_sigma', corner_sigma), ('q_sigma', q_sigma),
                            ('max_position_std', max_position_std),
                            ('max_rotation_std', max_rotation_std),
                            ('max_rms_px', max_rms_px)):
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} must be positive, got {value}')
        self.min_markers = int(min_markers)
        self.corner_sigma = float(corner_sigma)
        self.max_position_std = float(max_position_std)
        self.max_rotation_std = float(max_rotation_std)
        self.max_rms_px = float(max_rms_px)
        self.estimate_q = bool(estimate_q)
        self.max_iterations = int(max_iterations)
        # prior std of each joint: phi in rad, kappa as the bend kappa l
        self.q_std = np.full(2 * n, float(q_sigma))
        self.q_std[1::2] = float(q_sigma) / model.section_lengths

    # ------------------------------------------------------------ observations
    def _usable(self, camera: CameraModel, corners: Optional[RawCorners]
                ) -> Tuple[List[int], np.ndarray]:
        """Return the usable marker ids (known, 4 finite corners) and their (V, 4, 2) px."""
        ids, px = [], []
        for mid, c in (corners or {}).items():
            try:
                mid = int(mid)
                c = np.asarray(c, dtype=float)
            except (TypeError, ValueError):
                continue
            if mid not in self.markers.index or c.shape != (4, 2):
                continue
            c = camera.undistort_pixels(c)
            if np.all(np.isfinite(c)):
                ids.append(mid)
                px.append(c)
        return ids, np.array(px).reshape(-1, 4, 2)

    # ------------------------------------------------------------ stage 1: PnP
    def solve_pnp(self, camera: CameraModel, object_points: np.ndarray,
                  ideal_px: np.ndarray) -> Optional[Tuple[np.ndarray, np.ndarray, float]]:
        """
        Return the pose (R0, x0) of one camera from its markers, and its RMS (px).

        Parameters
        ----------
        camera : CameraModel
            Its intrinsics (the pose is not used).
        object_points : (V, 4, 3)
            The markers' corners in base (m).
        ideal_px : (V, 4, 2)
            Their undistorted pixels.

        Returns
        -------
        (R0 (3, 3), x0 (3,), rms_px) or None when no pose puts the markers in front.

        """
        obj = object_points.reshape(-1, 3).astype(np.float64)
        xn = camera.normalised_of_pixels(ideal_px.reshape(-1, 2)).astype(np.float64)
        eye, no_dist = np.eye(3), np.zeros(5)
        seeds = []
        if obj.shape[0] >= 4:
            ok, rvec, tvec = cv2.solvePnP(obj, xn, eye, no_dist, flags=cv2.SOLVEPNP_SQPNP)
            if ok:
                seeds.append((rvec, tvec))
        # IPPE on each marker alone (four coplanar corners in its own frame)
        for v in range(object_points.shape[0]):
            X = object_points[v]
            origin = X.mean(axis=0)
            e1 = X[1] - X[0]
            e2 = X[0] - X[3]
            ex = e1 / np.linalg.norm(e1)
            ez = np.cross(ex, e2)
            ez /= np.linalg.norm(ez)
            ey = np.cross(ez, ex)
            R_base_marker = np.stack([ex, ey, ez], axis=1)
            local = (X - origin) @ R_base_marker
            local[:, 2] = 0.0
            ok, rvecs, tvecs, _ = cv2.solvePnPGeneric(
                local, xn[4 * v:4 * v + 4], eye, no_dist, flags=cv2.SOLVEPNP_IPPE)
            for rv, tv in zip(rvecs if ok else (), tvecs if ok else ()):
                R_cam_marker = _rotation(rv)
                R = R_cam_marker @ R_base_marker.T
                t = tv.reshape(3) - R @ origin
                seeds.append((cv2.Rodrigues(R)[0], t.reshape(3, 1)))
        best = None
        for rvec, tvec in seeds:
            rvec, tvec = cv2.solvePnPRefineLM(obj, xn, eye, no_dist, rvec.copy(),
                                              tvec.reshape(3, 1).astype(np.float64).copy())
            R, x = _rotation(rvec), tvec.reshape(3)
            m = obj @ R.T + x
            if np.any(m[:, 2] <= 1e-6):
                continue
            px = camera.project_camera(m, distort=False)
            rms = float(np.sqrt(np.mean(np.sum((px - ideal_px.reshape(-1, 2)) ** 2, axis=1))))
            if best is None or rms < best[2]:
                best = (R, x, rms)
        return best

    # ------------------------------------------------------------ stage 2: joint fit
    def _residuals(self, cams: List[CameraModel], poses, q, obs):
        """
        Return the whitened residuals and their Jacobian.

        ``obs`` per camera: (sections (P,), local (P, 3), ideal px (P, 2)). The unknowns
        are 6 per camera (rotation increment on the left of R0, translation) and then
        dq (2N, when estimated). Corner residuals are divided by corner_sigma, the
        prior's by q_std.
        """
        n_q = self.model.n_joints if self.estimate_q else 0
        n_x = 6 * len(cams) + n_q
        rows_r, rows_j = [], []
        frames = self.model.frames(q)
        for c, (cam, (R, x), (secs, local, meas)) in enumerate(zip(cams, poses, obs)):
            _, X, JX = points_jacobian(self.model, q, secs, local, self.estimate_q, frames)
            m = X @ R.T + x                                          # (P, 3)
            uv = cam.project_camera(m, distort=False)
            r = (uv - meas) / self.corner_sigma
            z = m[:, 2]
            xn = m[:, :2] / z[:, None]
            # d uv / d m = [fx skew; 0 fy] [[1/z, 0, -x/z], [0, 1/z, -y/z]]
            dxn_dm = np.zeros((m.shape[0], 2, 3))
            dxn_dm[:, 0, 0] = 1.0 / z
            dxn_dm[:, 1, 1] = 1.0 / z
            dxn_dm[:, :, 2] = -xn / z[:, None]
            duv_dm = np.einsum('ij,pjk->pik', cam.K[:2, :2], dxn_dm) / self.corner_sigma
            J = np.zeros((m.shape[0], 2, n_x))
            # m' = exp(w) (R X + x) + t: dm/dw = -[m]x, dm/dt = I
            dm_dw = -np.stack([skew(p) for p in m])
            J[:, :, 6 * c:6 * c + 3] = np.einsum('pij,pjk->pik', duv_dm, dm_dw)
            J[:, :, 6 * c + 3:6 * c + 6] = duv_dm
            if self.estimate_q:
                dm_dq = np.einsum('ij,pjn->pin', R, JX)
                J[:, :, 6 * len(cams):] = np.einsum('pij,pjn->pin', duv_dm, dm_dq)
            rows_r.append(r.reshape(-1))
            rows_j.append(J.reshape(-1, n_x))
        if self.estimate_q:
            rows_r.append((q - self.q_ref) / self.q_std)
            Jp = np.zeros((n_q, n_x))
            Jp[:, 6 * len(cams):] = np.diag(1.0 / self.q_std)
            rows_j.append(Jp)
        return np.concatenate(rows_r), np.concatenate(rows_j)

    @staticmethod
    def _step(cams, poses, q, delta, estimate_q):
        """Return the poses and q moved by ``delta`` (the fit's unknowns)."""
        new = []
        for c, (R, x) in enumerate(poses):
            dR = _rotation(delta[6 * c:6 * c + 3])
            new.append((dR @ R, dR @ x + delta[6 * c + 3:6 * c + 6]))
        q_new = q + delta[6 * len(cams):] if estimate_q else q
        return new, q_new

    def _joint_fit(self, cams, poses, obs):
        """Return (poses, q, iterations, converged, covariance, J^T J) of the joint LM fit."""
        q = self.q_ref.copy()
        r, J = self._residuals(cams, poses, q, obs)
        cost = float(r @ r)
        lam = 1e-3
        converged = False
        it = 0
        for it in range(1, self.max_iterations + 1):
            A = J.T @ J
            g = J.T @ r
            improved = False
            while lam < 1e12:
                try:
                    delta = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
                except np.linalg.LinAlgError:
                    lam *= 10.0
                    continue
                new_poses, new_q = self._step(cams, poses, q, delta, self.estimate_q)
                r_new, J_new = self._residuals(cams, new_poses, new_q, obs)
                cost_new = float(r_new @ r_new)
                if cost_new <= cost:
                    improved = True
                    small = np.linalg.norm(delta) < 1e-12 * (1.0 + np.linalg.norm(
                        np.concatenate([p[1] for p in poses]))) or \
                        cost - cost_new <= 1e-12 * max(cost, 1e-300)
                    poses, q, r, J, cost = new_poses, new_q, r_new, J_new, cost_new
                    lam = max(lam / 10.0, 1e-12)
                    break
                lam *= 10.0
            if not improved or small:
                converged = True
                break
        A = J.T @ J
        try:
            cov = np.linalg.inv(A)
        except np.linalg.LinAlgError:
            cov = np.full(A.shape, np.inf)
        return poses, q, it, converged, cov, A

    def _assess(self, cal: CameraCalibration, cam: CameraModel, secs, local, meas, q,
                C: np.ndarray) -> None:
        """
        Set a camera's residual, posterior stds and status after a joint fit.

        ``C`` (6, 6) is the posterior covariance of the camera's pose increments (the
        rotation, then the translation) relative to the robot: the joint fit's, with
        section 1's joints held (the shared gauge, common to all cameras, is left out).
        """
        _, X, _ = points_jacobian(self.model, q, secs, local, False)
        uv = cam.project_camera(X @ cal.R0.T + cal.x0, distort=False)
        cal.rms_px = float(np.sqrt(np.mean(np.sum((uv - meas) ** 2, axis=1))))
        if np.all(np.isfinite(C)) and np.all(np.linalg.eigvalsh(C) > -1e-12):
            # optical centre c = -R^T x; after R' = exp(w) R, x' = exp(w) x + t it is
            # c - R^T t to first order: only t moves it
            Jc = -cal.R0.T
            cal.position_std = float(np.sqrt(max(np.linalg.eigvalsh(
                Jc @ C[3:, 3:] @ Jc.T).max(), 0.0)))
            cal.rotation_std = float(np.sqrt(max(np.linalg.eigvalsh(C[:3, :3]).max(), 0.0)))
        else:
            cal.position_std = cal.rotation_std = math.inf
        if not (cal.position_std <= self.max_position_std
                and cal.rotation_std <= self.max_rotation_std):
            cal.status = CalibrationStatus.ILL_CONDITIONED
            cal.reason = (f'posterior std {1e3 * cal.position_std:.3g} mm (limit '
                          f'{1e3 * self.max_position_std:.3g}), '
                          f'{math.degrees(cal.rotation_std):.3g} deg (limit '
                          f'{math.degrees(self.max_rotation_std):.3g}) from '
                          f'{len(cal.markers_used)} markers')
        elif not cal.rms_px <= self.max_rms_px:
            cal.status = CalibrationStatus.HIGH_RESIDUAL
            cal.reason = (f'RMS {cal.rms_px:.3g} px after the joint fit (limit '
                          f'{self.max_rms_px:.3g}); PnP at q_ref {cal.pnp_rms_px:.3g} px')
        else:
            cal.status = CalibrationStatus.OK
            cal.reason = ''

    # ------------------------------------------------------------ public API
    def calibrate(self, cameras: Sequence[CameraModel],
                  corners: Mapping[str, RawCorners]) -> CalibrationResult:
        """
        Calibrate every camera's pose.

        Parameters
        ----------
        cameras : sequence of CameraModel
            Intrinsics, distortion and image size as known; the pose a guess (only
            reported against).
        corners : dict camera name -> (dict marker id -> (4, 2) raw pixels)
            What each camera sees with the robot at q_ref (e.g. the median over
            several frames).

        Returns
        -------
        CalibrationResult

        """
        X_ref = self.markers.corners_base(self.model.frames(self.q_ref))     # (M, 4, 3)
        results: Dict[str, CameraCalibration] = {}
        active: List[Tuple[CameraModel, Tuple[np.ndarray, np.ndarray], tuple]] = []
        for cam in cameras:
            ids, px = self._usable(cam, corners.get(cam.name))
            refused = CameraCalibration(cam.name, CalibrationStatus.TOO_FEW_MARKERS, '',
                                        cam.R0.copy(), cam.x0.copy(), tuple(ids), 4 * len(ids))
            if len(ids) < self.min_markers:
                refused.reason = (f'sees {len(ids)} marker(s) {sorted(ids)}, needs at least '
                                  f'{self.min_markers}')
                results[cam.name] = refused
                continue
            k = [self.markers.index[i] for i in ids]
            pnp = self.solve_pnp(cam, X_ref[k], px)
            if pnp is None:
                refused.status = CalibrationStatus.PNP_FAILED
                refused.reason = 'no pose puts the markers in front of the camera'
                results[cam.name] = refused
                continue
            R, x, rms = pnp
            refused.pnp_rms_px = rms
            results[cam.name] = refused
            secs = np.repeat(self.markers.sections[k], 4)
            local = self.markers.corners_local[k].reshape(-1, 3)
            active.append((cam, (R, x), (secs, local, px.reshape(-1, 2))))
        n = self.model.n_joints
        q, cov, it, converged = self.q_ref.copy(), None, 0, False
        # the joint fit; cameras it cannot determine are refused, and of those whose
        # corners disagree the worst one (one bad camera can pull the others off); then
        # the fit is repeated without them
        while active:
            poses, q, it, converged, cov, A = self._joint_fit(
                [a[0] for a in active], [a[1] for a in active], [a[2] for a in active])
            # the cameras' covariance relative to the robot: the joint posterior with
            # section 1's joints (the gauge, see the module docstring) held
            keep = np.ones(A.shape[0], bool)
            if self.estimate_q:
                keep[6 * len(active):6 * len(active) + 2] = False
            try:
                cov_rel = np.linalg.inv(A[np.ix_(keep, keep)])
            except np.linalg.LinAlgError:
                cov_rel = np.full((keep.sum(), keep.sum()), np.inf)
            ill, high = [], []
            for c, (cam, _, (secs, local, meas)) in enumerate(active):
                cal = results[cam.name]
                cal.R0, cal.x0 = poses[c][0].copy(), poses[c][1].copy()
                self._assess(cal, cam, secs, local, meas, q,
                             cov_rel[6 * c:6 * c + 6, 6 * c:6 * c + 6])
                if cal.status == CalibrationStatus.ILL_CONDITIONED:
                    ill.append(c)
                elif cal.status == CalibrationStatus.HIGH_RESIDUAL:
                    high.append(c)
            if ill:
                drop = set(ill)
                for c in high:      # judged again without the ill-conditioned ones
                    results[active[c][0].name].status = CalibrationStatus.OK
            elif high:
                drop = {max(high, key=lambda c: results[active[c][0].name].rms_px)}
                for c in set(high) - drop:
                    results[active[c][0].name].status = CalibrationStatus.OK
            else:
                break
            for c in drop:
                cam = active[c][0]
                results[cam.name].R0, results[cam.name].x0 = cam.R0.copy(), cam.x0.copy()
            active = [a for c, a in enumerate(active) if c not in drop]
        for cam in cameras:
            cal = results[cam.name]
            cal.moved_from_guess = (float(np.linalg.norm(cam.position - (-cal.R0.T @ cal.x0))),
                                    _angle_between(cam.R0, cal.R0))
        dq = q - self.q_ref
        ok = [results[a[0].name] for a in active]
        total = sum(c.corners_used for c in ok)
        rms = math.sqrt(sum(c.rms_px ** 2 * c.corners_used for c in ok) / total) if total \
            else math.inf
        return CalibrationResult(results, q, dq, float(np.max(np.abs(dq) / self.q_std))
                                 if n else 0.0, rms, it, converged, cov)


# ---------------------------------------------------------------- the parameters file
def _camera_group(camera: CameraModel) -> Dict[str, object]:
    """Return a camera's parameter group (CAMERA_FIELDS) as plain Python values."""
    values = {
        'camera_matrix': camera.K.reshape(-1), 'distortion': camera.distortion,
        'image_width': camera.width, 'image_height': camera.height,
        'rotation': camera.R0.reshape(-1), 'translation': camera.x0,
    }
    out: Dict[str, object] = {}
    for name in CAMERA_FIELDS:
        v = values[name]
        out[name] = int(v) if isinstance(v, int) else [float(x) for x in v]
    return out


def _nest(flat: Mapping[str, object]) -> Dict[str, object]:
    """Return dotted parameter names as nested maps (the inverse of ``flatten``)."""
    out: Dict[str, object] = {}
    for key, value in flat.items():
        node = out
        *groups, leaf = key.split('.')
        for g in groups:
            node = node.setdefault(g, {})
        node[leaf] = value
    return out


def parameters_document(document: Mapping, cameras: Sequence[CameraModel]) -> Dict:
    """
    Return a parameters document with the cameras replaced by ``cameras``.

    Parameters
    ----------
    document : dict
        A parameters file as ``yaml.safe_load`` reads it (the input description).
    cameras : sequence of CameraModel
        Every camera, in order, as it is to be written.

    Returns
    -------
    dict
        The same document whose ``/**`` section has ``camera_names`` and one group per
        camera with all of CAMERA_FIELDS; the robot, the rig and the node sections are
        kept; a one-camera (legacy) description becomes one named group.

    """
    out = {k: v for k, v in document.items() if k != '/**'}
    shared = flatten(((document.get('/**') or {}).get('ros__parameters') or {}))
    legacy = set(LEGACY_CAMERA_FIELDS.values())
    kept = {k: v for k, v in shared.items()
            if k != 'camera_names' and k not in legacy
            and k.partition('.')[2] not in CAMERA_FIELDS}
    params = _nest(kept)
    params['camera_names'] = [c.name for c in cameras]
    for cam in cameras:
        params[cam.name] = _camera_group(cam)
    return {'/**': {'ros__parameters': params}, **out}


def write_parameters(path: str, document: Mapping, cameras: Sequence[CameraModel],
                     header: str = '') -> None:
    """
    Write ``parameters_document(document, cameras)`` to ``path`` (YAML).

    ``header`` is written first as comment lines (what was calibrated, the residuals).
    """
    text = yaml.safe_dump(parameters_document(document, cameras), sort_keys=False,
                          default_flow_style=None, width=99)
    comment = ''.join(f'# {line}'.rstrip() + '\n' for line in header.splitlines())
    with open(path, 'w', encoding='utf-8') as stream:
        stream.write(comment + text)


def summary_lines(result: CalibrationResult) -> List[str]:
    """Return a human-readable table of the result: one line per camera, then the robot."""
    lines = []
    for cal in result.cameras.values():
        head = (f'{cal.name}: {cal.status.name}  markers {list(cal.markers_used)} '
                f'({cal.corners_used} corners)  PnP {cal.pnp_rms_px:.3f} px')
        if cal.ok:
            lines.append(f'{head}  joint fit {cal.rms_px:.3f} px  std '
                         f'{1e3 * cal.position_std:.2f} mm, '
                         f'{math.degrees(cal.rotation_std):.3f} deg  moved '
                         f'{1e3 * cal.moved_from_guess[0]:.1f} mm, '
                         f'{math.degrees(cal.moved_from_guess[1]):.2f} deg from the guess')
        else:
            lines.append(f'{head}  REFUSED: {cal.reason}')
    lines.append(f'joint fit: RMS {result.rms_px:.3f} px, {result.iterations} iterations'
                 f'{"" if result.converged else " (NOT converged)"}; q correction '
                 f'{np.array2string(result.dq, precision=4)} (largest '
                 f'{result.dq_sigmas:.2f} prior std'
                 f'{"; the robot was NOT at q_ref" if result.q_mismatch else ""})')
    return lines
