"""
Shape of the trunk from the plate corners of one image (paper Section 3); ROS-free.

Two methods:

``homography`` (the paper's path): per visible plate, ``R_s`` from the homography of
its reference and current corners (``plane_rotation``), then ``R_{s-1}^s =
R_{s-1}^T R_s`` from the known ``R0`` [26] and the model's full-range
``section_joints``. A section needs its own plate and the one before it.

``refined`` (the default): a robust nonlinear least-squares fit of q to all visible
corners through the model and the camera (``m = R0 X + x0``, ``p = K m``), with the
analytic Jacobian (frames, joint twists and the chain rule through the projection),
started from the previous estimate or the homography solution. It uses the plates'
positions as well as their rotations, and couples all sections, so a section whose
own plate is hidden is still estimated when plates beyond it are seen. Sections that
cannot be observed (beyond the last visible plate, or with a large posterior
uncertainty of their end frame) are reported not valid.
"""

from dataclasses import dataclass, field
import enum
from typing import Dict, Mapping, Optional, Tuple

import numpy as np
from scipy.optimize import least_squares
from trunk_kinematics import marker_corners_local, TrunkModel
from trunk_kinematics.model import arc_df as _df, arc_dg as _dg, arc_f as _f, arc_g as _g
from trunk_kinematics.model import cross3 as _cross

from .homography import plane_rotation_full, PlaneStatus

Corners = Mapping[int, np.ndarray]


class Method(enum.Enum):
    """Which estimator produced q."""

    HOMOGRAPHY = 'homography'
    REFINED = 'refined'


class EstimateStatus(enum.Enum):
    """Outcome of one estimate."""

    OK = 'ok'
    PARTIAL = 'some sections not observable'
    NO_PLATES = 'no usable plates'
    FAILED = 'no consistent solution'


@dataclass
class ShapeEstimate:
    """Everything one estimate yields."""

    q: np.ndarray
    """Joint vector (2N,); entries of sections not valid hold the prior guess."""
    valid: np.ndarray
    """Per section (N,) bool: its joints (phi_s, kappa_s) are determined."""
    reprojection_rms: float
    """RMS pixel error of the model's corners against the measured ones (px)."""
    method: Method
    status: EstimateStatus
    plates_used: Tuple[int, ...] = ()
    iterations: int = 0
    section_position_std: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Posterior std of each section end position in base (m); inf if unknown."""
    section_shape_std: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Posterior std of each section's chord in its start frame (m): its own shape."""
    end_valid: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    """Per section (N,): its end position in base is determined: every section up to
    it is valid and the position std is within the limit. (A seen plate alone does
    not fix its section's end: the end lies off the marker, and a small marker's
    rotation is nearly ambiguous.)"""


def plate_points_jacobian(model: TrunkModel, q: np.ndarray, local: np.ndarray,
                          n_active: Optional[int] = None, with_jacobian: bool = True):
    """
    Return points fixed in each section's end frame, in base, with dX/dq.

    Parameters
    ----------
    model : TrunkModel
        The robot.
    q : (2N,)
        Joint vector.
    local : (P, 3)
        Points in an end frame (the same for every section: the plate corners).
    n_active : int, optional
        Only sections 1..n_active (default all).
    with_jacobian : bool
        False: J is None.

    Returns
    -------
    frames : (N+1, 4, 4)
    X : (n_active, P, 3)
        The points of plate s (1-based) at X[s-1].
    J : (n_active, P, 3, 2N)
        dX/dq; plate s depends on the joints of sections 1..s only.

    """
    n = model.n_sections
    na = n if n_active is None else int(n_active)
    T = model.frames(q)
    R = T[:, :3, :3]
    o = T[:, :3, 3]
    X = np.einsum('sij,pj->spi', R[1:na + 1], local) + o[1:na + 1, None, :]
    if not with_jacobian:
        return T, X, None
    lengths = model.section_lengths
    phi = q[0::2]
    theta = q[1::2] * lengths
    dx = lengths * lengths * _df(theta)
    dt_local = np.stack([np.cos(phi) * dx, np.sin(phi) * dx, lengths * lengths * _dg(theta)],
                        axis=1)
    v_kappa = np.einsum('nij,nj->ni', R[:-1], dt_local)     # velocity of o_k per kappa_k
    w_kappa = -lengths[:, None] * R[1:, :, 1]               # rotation rate per kappa_k
    z_prev = R[:-1, :, 2]
    J = np.zeros((na, local.shape[0], 3, 2 * n))
    # plate s (rows) moves with the joints of every section k <= s (columns)
    d_start = X[:, None] - o[None, :na, None, :]                   # (s, k, P, 3)
    d_end = X[:, None] - o[None, 1:na + 1, None, :]
    j_phi = _cross(z_prev[None, :na, None, :], d_start)
    j_kappa = v_kappa[None, :na, None, :] + _cross(w_kappa[None, :na, None, :], d_end)
    lower = (np.arange(na)[:, None] >= np.arange(na)[None, :])[:, :, None, None]
    J[..., 0:2 * na:2] = np.moveaxis(np.where(lower, j_phi, 0.0), 1, -1)
    J[..., 1:2 * na:2] = np.moveaxis(np.where(lower, j_kappa, 0.0), 1, -1)
    return T, X, J


class ShapeEstimator:
    """
    Estimate q from the pixel corners of the plates.

    Parameters
    ----------
    model : TrunkModel
    K : (3, 3)
        Camera intrinsics (corners are undistorted pixels).
    R0, x0 : (3, 3), (3,)
        Base -> camera: m = R0 X + x0.
    marker_size : float
        Marker side (m).
    marker_offset : (2,)
        Marker centre in the end frame (m).
    q_ref : (2N,), optional
        Configuration of the reference image (default straight).
    reference_corners : dict section -> (4, 2), optional
        Corners of the reference image; predicted from the model at q_ref when None.
    method : str or Method
        'refined' (default) or 'homography'.
    loss : str
        Robust loss of the refinement (scipy's names), scale ``f_scale`` px.
    max_nfev : int
        Function evaluations per refinement at most.
    corner_sigma : float
        Assumed corner noise (px) for the posterior uncertainty.
    max_position_std : float
        A section end whose position std in base exceeds this (m) is not end_valid.
    max_chord_std : float
        A section whose own chord std exceeds this (m) is not valid; nor is one that
        does not lie between two seen anchors (base or plates) with at most one hidden
        plate between them.

    """

    def __init__(self, model: TrunkModel, K: np.ndarray, R0: np.ndarray, x0: np.ndarray,
                 marker_size: float, marker_offset=(0.0, 0.0), q_ref=None,
                 reference_corners: Optional[Corners] = None, method='refined',
                 loss: str = 'huber', f_scale: float = 1.0, max_nfev: int = 20,
                 corner_sigma: float = 0.2, max_position_std: float = 0.01,
                 max_chord_std: float = 0.005,
                 max_rms_px: float = 3.0) -> None:
        self.model = model
        self.K = np.asarray(K, dtype=float).reshape(3, 3)
        self.R0 = np.asarray(R0, dtype=float).reshape(3, 3)
        self.x0 = np.asarray(x0, dtype=float).reshape(3)
        self.local = marker_corners_local(marker_size, marker_offset)
        n = model.n_sections
        self.q_ref = np.zeros(2 * n) if q_ref is None else model.check_q(q_ref)
        self.method = Method(method)
        self.loss = loss
        self.f_scale = float(f_scale)
        self.max_nfev = int(max_nfev)
        self.corner_sigma = float(corner_sigma)
        self.max_position_std = float(max_position_std)
        self.max_chord_std = float(max_chord_std)
        self.max_rms_px = float(max_rms_px)
        T_ref = model.frames(self.q_ref)
        self.R_ref = np.einsum('ij,sjk->sik', self.R0, T_ref[1:, :3, :3])
        if reference_corners is None:
            reference_corners = self.predict_corners(self.q_ref)
        self.reference_corners = {int(s): np.asarray(c, dtype=float).reshape(4, 2)
                                  for s, c in reference_corners.items()}
        self.q_prev: Optional[np.ndarray] = None
        self._local_origin = np.vstack([self.local, np.zeros((1, 3))])
        self._origin_jacobian = None
        self._ambiguity_cache = None
        self._scale = np.ones(2 * n)
        self._scale[1::2] = model.section_lengths

    # ------------------------------------------------------------ projection
    def project_camera(self, m: np.ndarray) -> np.ndarray:
        """Return pixels of camera-frame points, (..., 3) -> (..., 2)."""
        p = m @ self.K.T
        return p[..., :2] / p[..., 2:3]

    def predict_corners(self, q) -> Dict[int, np.ndarray]:
        """Return every plate's corners projected at q: section -> (4, 2)."""
        q = self.model.check_q(q)
        T = self.model.frames(q)
        X = np.einsum('sij,pj->spi', T[1:, :3, :3], self.local) + T[1:, None, :3, 3]
        px = self.project_camera(X @ self.R0.T + self.x0)
        return {s + 1: px[s] for s in range(self.model.n_sections)}

    def plate_depths(self, q) -> np.ndarray:
        """Return the camera depth of every plate corner at q, (N, 4) (m)."""
        T = self.model.frames(self.model.check_q(q))
        X = np.einsum('sij,pj->spi', T[1:, :3, :3], self.local) + T[1:, None, :3, 3]
        return (X @ self.R0.T + self.x0)[..., 2]

    def facing(self, q) -> np.ndarray:
        """Tell per plate (N,) whether its face is towards the camera at q."""
        T = self.model.frames(self.model.check_q(q))
        centre = np.einsum('sij,j->si', T[1:, :3, :3], self.local.mean(axis=0)) + T[1:, :3, 3]
        m = centre @ self.R0.T + self.x0
        axis = T[1:, :3, 2] @ self.R0.T
        return np.einsum('si,si->s', axis, m) < 0.0

    def reset(self) -> None:
        """Forget the previous estimate (the next refinement starts from a grid search)."""
        self.q_prev = None
        self._ambiguity_cache = None

    # ------------------------------------------------------------ public API
    def estimate(self, corners: Corners) -> Tuple[np.ndarray, np.ndarray]:
        """
        Return (q (2N,), valid (N,) bool) from the corners of the current image.

        ``corners`` maps section (1..N) -> (4, 2) undistorted pixels.
        """
        result = self.estimate_full(corners)
        return result.q, result.valid

    def estimate_full(self, corners: Corners, method=None,
                      q_init: Optional[np.ndarray] = None) -> ShapeEstimate:
        """Estimate with every detail (see ShapeEstimate); ``method`` overrides."""
        method = self.method if method is None else Method(method)
        n = self.model.n_sections
        obs = {}
        for s, c in corners.items():
            s = int(s)
            c = np.asarray(c, dtype=float)
            if 1 <= s <= n and c.shape == (4, 2) and np.all(np.isfinite(c)):
                obs[s] = c
        if not obs:
            q = self.q_prev.copy() if self.q_prev is not None else self.q_ref.copy()
            return ShapeEstimate(q, np.zeros(n, bool), np.inf, method,
                                 EstimateStatus.NO_PLATES, (), 0, np.full(n, np.inf),
                                 np.full(n, np.inf), np.zeros(n, bool))
        if method == Method.HOMOGRAPHY:
            q_h, valid_h, _ = self._homography(obs)
            rms = self._rms(q_h, obs)
            status = EstimateStatus.OK if valid_h.all() else (
                EstimateStatus.PARTIAL if valid_h.any() else EstimateStatus.FAILED)
            if valid_h.any():
                self.q_prev = q_h.copy()
            return ShapeEstimate(q_h, valid_h, rms, method, status, tuple(sorted(obs)), 0,
                                 np.full(n, np.inf), np.full(n, np.inf),
                                 np.logical_and.accumulate(valid_h))
        starts = []
        if q_init is not None:
            starts.append((lambda: self.model.check_q(q_init), True))
        elif self.q_prev is not None:
            starts.append((lambda: self.q_prev, True))
        starts.append((lambda: self._grid_init(obs, self._homography(obs)[0]), False))
        best = None
        warm = False
        for start, fast in starts:
            result = self._refine(obs, start(), fast)
            if best is None or result.reprojection_rms < best.reprojection_rms:
                best = result
                warm = fast
            if result.reprojection_rms <= self.max_rms_px:
                break
        # while tracking (warm start, same plates seen) the ambiguity verdict of the
        # previous frame stands; otherwise it is checked by restarts
        key = tuple(sorted(obs))
        if warm and self._ambiguity_cache is not None and self._ambiguity_cache[0] == key:
            flagged = self._ambiguity_cache[1]
        else:
            flagged = self._ambiguous_sections(obs, best)
        self._ambiguity_cache = (key, flagged)
        for s in flagged:
            best.valid[s - 1] = False
        best.end_valid &= np.logical_and.accumulate(best.valid)
        best.status = EstimateStatus.OK if best.valid.all() else (
            EstimateStatus.PARTIAL if best.valid.any() else EstimateStatus.FAILED)
        if best.reprojection_rms > self.max_rms_px:
            best.valid[:] = False
            best.end_valid[:] = False
            best.status = EstimateStatus.FAILED
        elif best.valid.any():
            self.q_prev = best.q.copy()
        return best

    # ------------------------------------------------------------ homography
    def _homography(self, obs: Dict[int, np.ndarray]):
        """Return q from plane rotations and chaining, valid per section, rotations."""
        n = self.model.n_sections
        base = self.q_prev if self.q_prev is not None else self.q_ref
        q = base.copy()
        valid = np.zeros(n, bool)
        R_cam = {0: self.R0}
        for s, cur in obs.items():
            ref = self.reference_corners.get(s)
            if ref is None:
                continue
            res = plane_rotation_full(ref, cur, self.K, self.R_ref[s - 1])
            if res.R is not None and res.status in (PlaneStatus.OK, PlaneStatus.PURE_ROTATION,
                                                    PlaneStatus.PRIOR_FALLBACK):
                R_cam[s] = res.R
        lengths = self.model.section_lengths
        for s in range(1, n + 1):
            if s in R_cam and (s - 1) in R_cam:
                R_rel = R_cam[s - 1].T @ R_cam[s]
                phi, kappa = self.model.section_joints(R_rel, lengths[s - 1])
                q[2 * s - 2], q[2 * s - 1] = phi, kappa
                valid[s - 1] = True
            elif s in R_cam and (s - 1) not in R_cam:
                # plate s-1 hidden: let sections s-1 and s share the rotation between
                # the last known plate and this one (a start for the refinement).
                k = max(j for j in R_cam if j < s)
                R_rel = R_cam[k].T @ R_cam[s]
                phi, kappa = self.model.section_joints(R_rel, lengths[k:s].sum())
                for j in range(k + 1, s + 1):
                    q[2 * j - 2] = phi if j == k + 1 else 0.0
                    q[2 * j - 1] = kappa
        return q, valid, R_cam

    # ------------------------------------------------------------ start values
    def _candidates(self, s: int, n_phi: int, n_theta: int):
        """Return (C, 4, 4) section transforms of section s on a (phi, kappa l) grid."""
        length = self.model.section_lengths[s - 1]
        bend = self.model.max_bend[s - 1]
        phi, theta = np.meshgrid(np.linspace(-np.pi, np.pi, n_phi, endpoint=False),
                                 np.linspace(-bend, bend, n_theta), indexing='ij')
        phi = phi.reshape(-1)
        theta = theta.reshape(-1)
        cp, sp, c, sn = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta)
        A = np.zeros((phi.size, 4, 4))
        A[:, 0, 0], A[:, 0, 1], A[:, 0, 2] = cp * c, -sp, -cp * sn
        A[:, 1, 0], A[:, 1, 1], A[:, 1, 2] = sp * c, cp, -sp * sn
        A[:, 2, 0], A[:, 2, 2] = sn, c
        x = length * _f(theta)
        A[:, 0, 3], A[:, 1, 3], A[:, 2, 3] = cp * x, sp * x, length * _g(theta)
        A[:, 3, 3] = 1.0
        return A, np.stack([phi, theta / length], axis=1)

    def _plate_cost(self, T: np.ndarray, meas: np.ndarray) -> np.ndarray:
        """Return the squared corner error of plates at end frames T (..., 4, 4)."""
        X = np.einsum('...ij,pj->...pi', T[..., :3, :3], self.local) + T[..., None, :3, 3]
        m = X @ self.R0.T + self.x0
        z = m[..., 2]
        px = self.project_camera(m)
        cost = np.sum((px - meas) ** 2, axis=(-1, -2))
        return np.where(np.all(z > 1e-3, axis=-1), cost, np.inf)

    def _grid_init(self, obs: Dict[int, np.ndarray], q_base: np.ndarray) -> np.ndarray:
        """
        Return a start for the refinement, robust to noisy plate rotations.

        Section by section along the chain: a grid search of (phi, kappa) of the
        section ending at each visible plate (of the two sections ending at it when
        the plate before it is hidden), each followed by a few Gauss-Newton steps on
        those joints; sections of longer hidden runs keep ``q_base``.
        """
        q = q_base.copy()
        n_last = max(obs)
        for s in range(1, n_last + 1):
            if s not in obs:
                continue
            T_prev = self.model.frames(q)
            pair = s >= 2 and (s - 1) not in obs and (s - 2 == 0 or (s - 2) in obs)
            if pair:
                A1, c1 = self._candidates(s - 1, 12, 9)
                A2, c2 = self._candidates(s, 24, 13)
                T = np.einsum('ij,ajk,bkl->abil', T_prev[s - 2], A1, A2)
                cost = self._plate_cost(T, obs[s]).reshape(-1)
                cand = [np.concatenate([c1[k // len(c2)], c2[k % len(c2)]])
                        for k in np.argsort(cost)[:8]]
                cols = [2 * s - 4, 2 * s - 3, 2 * s - 2, 2 * s - 1]
            else:
                A, c = self._candidates(s, 24, 13)
                T = np.einsum('ij,ajk->aik', T_prev[s - 1], A)
                cost = self._plate_cost(T, obs[s])
                cand = [c[k] for k in np.argsort(cost)[:2]]
                cols = [2 * s - 2, 2 * s - 1]
            plates = np.array([s])
            meas = obs[s][None]
            best = None
            for x in cand:
                qc = q.copy()
                qc[cols] = x
                for _ in range(8):
                    r, Jr = self._residuals_jacobian(qc, plates, meas, s, True)
                    step = np.linalg.lstsq(Jr[:, cols], -r, rcond=None)[0]
                    step *= min(1.0, 0.3 / max(np.max(np.abs(step * self._scale[cols])),
                                               1e-12))
                    qc[cols] += step
                    qc = self.model.clip_to_limits(qc)
                    if np.max(np.abs(step)) < 1e-6:
                        break
                r, _ = self._residuals_jacobian(qc, plates, meas, s, False)
                c2sum = float(r @ r)
                if best is None or c2sum < best[0]:
                    best = (c2sum, qc)
            q = best[1]
        return q

    def _chords(self, q: np.ndarray) -> np.ndarray:
        """Return each section's chord in its start frame, (N, 3)."""
        T = self.model.frames(q)
        return np.einsum('sji,sj->si', T[:-1, :3, :3], T[1:, :3, 3] - T[:-1, :3, 3])

    def _ambiguous_sections(self, obs: Dict[int, np.ndarray], best: ShapeEstimate,
                            tolerance_px: float = 0.1, starts: int = 6) -> set:
        """
        Return the sections around hidden plates whose shape the image does not fix.

        A small plate's rotation is nearly ambiguous (the two-fold planar pose
        ambiguity), so two sections that share one plate's pose may have another
        solution that fits the corners as well. The refinement is restarted from the
        best grid candidates of the pair; when a solution within ``tolerance_px`` of
        the best RMS gives a different shape (chord farther than max_chord_std),
        both sections are reported not valid.
        """
        flagged = set()
        q_sol = best.q
        chords = self._chords(q_sol)
        for s in range(1, max(obs)):
            if s in obs or (s + 1) not in obs or not (s == 1 or (s - 1) in obs):
                continue
            if not (best.valid[s - 1] or best.valid[s]):
                continue
            T = self.model.frames(q_sol)
            A1, c1 = self._candidates(s, 12, 9)
            A2, c2 = self._candidates(s + 1, 24, 13)
            Tc = np.einsum('ij,ajk,bkl->abil', T[s - 1], A1, A2)
            cost = self._plate_cost(Tc, obs[s + 1]).reshape(-1)
            for k in np.argsort(cost)[:starts]:
                qa = q_sol.copy()
                qa[2 * s - 2:2 * s] = c1[k // len(c2)]
                qa[2 * s:2 * s + 2] = c2[k % len(c2)]
                alt = self._refine(obs, qa, True)
                if alt.reprojection_rms > best.reprojection_rms + tolerance_px:
                    continue
                diff = np.linalg.norm(self._chords(alt.q)[s - 1:s + 1] - chords[s - 1:s + 1],
                                      axis=1)
                if np.any(diff > self.max_chord_std):
                    flagged |= {s, s + 1}
                    break
        return flagged

    # ------------------------------------------------------------ refinement
    def _rms(self, q: np.ndarray, obs: Dict[int, np.ndarray]) -> float:
        pred = self.predict_corners(q)
        err = np.concatenate([pred[s] - c for s, c in obs.items()])
        return float(np.sqrt(np.mean(np.sum(err * err, axis=1))))

    def _residuals_jacobian(self, q: np.ndarray, plates: np.ndarray, meas: np.ndarray,
                            n_active: int, with_jacobian: bool = True):
        """Return corner residuals (2 P,) and their Jacobian (2 P, 2 n_active)."""
        _, X, J = plate_points_jacobian(self.model, q, self._local_origin, n_active,
                                        with_jacobian)
        X = X[plates - 1, :4]                               # (V, 4, 3)
        m = X @ self.R0.T + self.x0
        p = m @ self.K.T
        w = p[..., 2:3]
        uv = p[..., :2] / w
        r = (uv - meas).reshape(-1)
        if not with_jacobian:
            return r, None
        self._origin_jacobian = J[:, 4, :, :2 * n_active]   # (n_active, 3, n)
        Jq = J[plates - 1, :4][..., :2 * n_active]          # (V, 4, 3, n)
        KR = self.K @ self.R0
        dp = np.einsum('ij,vpjn->vpin', KR, Jq)             # (V, 4, 3, n)
        duv = (dp[:, :, :2, :] - uv[..., None] * dp[:, :, 2:3, :]) / w[..., None]
        return r, duv.reshape(-1, 2 * n_active)

    def _refine(self, obs: Dict[int, np.ndarray], q0: np.ndarray,
                fast: bool = False) -> ShapeEstimate:
        n = self.model.n_sections
        plates = np.array(sorted(obs), dtype=int)
        meas = np.stack([obs[s] for s in plates])
        n_active = int(plates.max())
        na = 2 * n_active
        q_full = q0.copy()
        lengths = self.model.section_lengths[:n_active]
        # a weak prior keeps twist of straight unseen sections determined (px per rad).
        prior_w = 1e-3
        scale = np.ones(na)
        scale[1::2] = lengths
        x_prior = q0[:na].copy()

        def fun(x):
            q_full[:na] = x
            r, _ = self._residuals_jacobian(q_full, plates, meas, n_active, False)
            return np.concatenate([r, prior_w * scale * (x - x_prior)])

        def jac(x):
            q_full[:na] = x
            _, Jr = self._residuals_jacobian(q_full, plates, meas, n_active, True)
            return np.vstack([Jr, prior_w * np.diag(scale)])

        kmax = 1.05 * self.model.kappa_limits[:n_active]
        lo = np.full(na, -np.inf)
        hi = np.full(na, np.inf)
        lo[1::2], hi[1::2] = -kmax, kmax
        x_start = np.clip(x_prior, lo + 1e-9, hi - 1e-9)
        if fast:
            x, nfev = self._levenberg_marquardt(x_start, plates, meas, n_active, lo, hi,
                                                prior_w * scale, x_prior)
        else:
            sol = least_squares(fun, x_start, jac=jac, method='trf', loss=self.loss,
                                f_scale=self.f_scale, max_nfev=self.max_nfev,
                                x_scale='jac', bounds=(lo, hi))
            x, nfev = sol.x, sol.nfev
        q = q0.copy()
        q[:na] = x
        q[0:na:2] = np.arctan2(np.sin(q[0:na:2]), np.cos(q[0:na:2]))
        r, Jr = self._residuals_jacobian(q, plates, meas, n_active, True)
        rms = float(np.sqrt(np.mean(r.reshape(-1, 2) ** 2) * 2.0))
        # posterior std of each section end position from the Gauss-Newton covariance.
        pos_std = np.full(n, np.inf)
        chord_std = np.full(n, np.inf)
        valid = np.zeros(n, bool)
        JtJ = Jr.T @ Jr + (prior_w * np.diag(scale)) ** 2
        try:
            cov = np.linalg.inv(JtJ) * self.corner_sigma ** 2
        except np.linalg.LinAlgError:
            cov = None
        end_valid = np.zeros(n, bool)
        if cov is not None:
            Jo = self._origin_jacobian
            T = self.model.frames(q)
            for s in range(n_active):
                Js = Jo[s]
                pos_std[s] = float(np.sqrt(max(np.trace(Js @ cov @ Js.T), 0.0)))
                # the section's own shape: its chord t_{s-1}^s in its start frame as a
                # function of (phi_s, kappa_s) alone
                R_prev = T[s, :3, :3]
                chord = R_prev.T @ (T[s + 1, :3, 3] - T[s, :3, 3])
                length = self.model.section_lengths[s]
                theta = q[2 * s + 1] * length
                phi = q[2 * s]
                dx = length * length * _df(theta)
                Jc = np.column_stack([
                    [-chord[1], chord[0], 0.0],
                    [np.cos(phi) * dx, np.sin(phi) * dx, length * length * _dg(theta)]])
                C = cov[2 * s:2 * s + 2, 2 * s:2 * s + 2]
                chord_std[s] = float(np.sqrt(max(np.trace(Jc @ C @ Jc.T), 0.0)))
            # structurally observable: the section lies between two seen anchors (the
            # base or plates) with at most one hidden plate between them
            anchors = [0] + sorted(obs)
            for s in range(1, n_active + 1):
                a = max(k for k in anchors if k < s)
                b = min((k for k in anchors if k >= s), default=None)
                valid[s - 1] = b is not None and b - a <= 2 and \
                    chord_std[s - 1] <= self.max_chord_std
            end_valid[:] = np.logical_and.accumulate(valid) & (pos_std <= self.max_position_std)
        status = EstimateStatus.OK if valid.all() else (
            EstimateStatus.PARTIAL if valid.any() else EstimateStatus.FAILED)
        return ShapeEstimate(q, valid, rms, Method.REFINED, status, tuple(int(s) for s in plates),
                             int(nfev), pos_std, chord_std, end_valid)

    def _levenberg_marquardt(self, x0, plates, meas, n_active, lo, hi, prior_scale, x_prior,
                             max_iterations: int = 12):
        """
        Minimise the Huber-weighted corner error by Levenberg-Marquardt (warm starts).

        The same problem as the scipy path (corners through model and camera, analytic
        Jacobian, weak prior, curvature bounds, Huber loss of scale ``f_scale`` px per
        corner by iteratively reweighted normal equations), written out in numpy
        because a warm start needs a few iterations and scipy's overhead per call is
        larger than the whole solve. Returns ``(x, evaluations)``.
        """
        na = 2 * n_active
        q = np.array(self.q_ref if self.q_prev is None else self.q_prev, dtype=float)
        q[:na] = x0
        P2 = prior_scale * prior_scale

        def cost_of(r, x):
            e = np.sqrt((r.reshape(-1, 2) ** 2).sum(axis=1))
            fs = self.f_scale
            rho = np.where(e <= fs, e * e, 2.0 * fs * e - fs * fs)
            return float(rho.sum() + (P2 * (x - x_prior) ** 2).sum())

        x = x0.copy()
        r, J = self._residuals_jacobian(q, plates, meas, n_active, True)
        cost = cost_of(r, x)
        lam = 1e-4
        evals = 1
        for _ in range(max_iterations):
            e = np.sqrt((r.reshape(-1, 2) ** 2).sum(axis=1))
            w = np.repeat(np.where(e <= self.f_scale, 1.0, self.f_scale / np.maximum(e, 1e-12)),
                          2)
            Jw = J * w[:, None]
            A = Jw.T @ J + np.diag(P2)
            g = Jw.T @ r + P2 * (x - x_prior)
            improved = False
            for _ in range(6):
                step = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), -g)
                x_new = np.clip(x + step, lo, hi)
                q[:na] = x_new
                r_new, J_new = self._residuals_jacobian(q, plates, meas, n_active, True)
                evals += 1
                c_new = cost_of(r_new, x_new)
                if c_new <= cost:
                    improved = True
                    break
                lam *= 10.0
            if not improved:
                q[:na] = x
                break
            x = x_new
            lam = max(lam * 0.1, 1e-9)
            small = np.max(np.abs(step * prior_scale)) < 1e-9 or \
                cost - c_new < 1e-6 * max(cost, 1e-30)
            cost = c_new
            r, J = r_new, J_new
            if small:
                break
        return x, evals
