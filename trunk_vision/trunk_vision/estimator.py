"""
Shape of the trunk from the marker corners seen by one or several cameras; ROS-free.

The general form, ``MultiCameraEstimator(model, cameras, markers)``, takes per camera
(``trunk_kinematics.CameraModel``) the undistorted pixel corners of every marker
(``trunk_kinematics.Marker``, identified by its ArUco id) it sees, and fits q to all of
them at once. The one-camera form of DESIGN.md, ``ShapeEstimator(model, K, R0, x0,
marker_size, marker_offset)``, is the same estimator with one camera named ``camera``
and the flag rig (marker id s on section s): its corners are keyed by section.

Two methods:

``homography`` (the paper's path, kept for comparison): per camera and per marker,
the marker's rotation from the homography of its reference and current corners
(``plane_rotation_full``), then the section end's rotation in base; the rotations of
one section end seen through several markers or cameras are averaged (chordal mean);
then ``R_{s-1}^s = R_{s-1}^T R_s`` [26] and the model's full-range ``section_joints``.
A section needs its own end and the one before it.

``refined`` (the default): one robust nonlinear least-squares fit of q to every corner
of every camera through the model and each camera (``m = R0 X + x0``, ``p = K m``),
the joint reprojection error, with the analytic Jacobian. It starts from the prior
(the previous estimate, or a prediction) and, when that fit does not reach the data
(it stops short, or some marker's corners stay off by more than ``restart_px``), from
a cold start: a search along the chain, section by section, of (phi, kappa) on a grid
against that section's markers, each followed by Gauss-Newton steps. A fit that still
does not converge is reported NOT_CONVERGED, never OK.

Validity: a section is valid when it lies between two observed anchors (the base or
section ends with a marker seen) with at most one unobserved end between them, and the
posterior uncertainty of its own shape (its chord) is small; ``end_valid`` also needs
the end position's posterior std within ``max_position_std``. The posterior covariance
of q (Gauss-Newton, ``corner_sigma`` px per corner) comes with each estimate.
"""

from dataclasses import dataclass, field
import enum
import math
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
from trunk_kinematics import CameraModel, flag_rig, LEGACY_CAMERA_NAME, MarkerSet, TrunkModel
from trunk_kinematics import kernels as _kin

from . import kernels as _kernels
from .homography import plane_rotation_full, PlaneStatus

Corners = Mapping[int, np.ndarray]
"""Marker id (or section, in the one-camera form) -> (4, 2) undistorted pixels."""
Observations = Mapping[str, Corners]
"""Camera name -> its corners."""

_IDENTITY_CANDIDATE = np.eye(4)[None]
"""The second section's one candidate of a single section's grid (kernels.grid_cost)."""

RESTART_PX = 1.0
"""
The default ``restart_px``: a warm fit that leaves some marker's corners off by more
than this RMS (px) is retried from a cold start. Correct fits of rendered shapes leave
their worst marker off by up to 0.76 px (the single camera) and 0.93 px (the default
set) at noise 1: markers whose corners the detector could not refine keep ArUco's
(a small plate seen obliquely, mostly). A camera's optics can leave a plate's corners
some tenths of a pixel off as well (test_pipeline has such a case). Warm fits on a
wrong branch leave markers off by pixels. A tighter bound sends correct fits to cold
starts that end NOT_CONVERGED as well, and the estimate is withheld for as long as the
plate is seen so.
"""


class Method(enum.Enum):
    """Which estimator produced q."""

    HOMOGRAPHY = 'homography'
    REFINED = 'refined'


class EstimateStatus(enum.Enum):
    """Outcome of one estimate."""

    OK = 'ok'
    PARTIAL = 'some sections not observable'
    NO_PLATES = 'no usable markers'
    FAILED = 'no consistent solution'
    NOT_CONVERGED = 'the fit did not converge'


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
    """Marker ids used (sections in the one-camera form)."""
    iterations: int = 0
    section_position_std: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Posterior std of each section end position in base (m); inf if unknown."""
    section_shape_std: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Posterior std of each section's chord in its start frame (m): its own shape."""
    end_valid: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    """Per section (N,): its end position in base is determined: every section up to
    it is valid and the position std is within the limit."""
    covariance: Optional[np.ndarray] = None
    """Posterior covariance of q (2N, 2N) (corner_sigma px per corner); rows and
    columns of sections beyond the last observed one are inf on the diagonal."""
    converged: bool = False
    """The least-squares fit met its convergence test (refined)."""
    marker_rms: Dict[Tuple[str, int], float] = field(default_factory=dict)
    """(camera, marker id) -> RMS corner error of the fit (px, weighted: in units of
    corner_sigma times that marker's sigma over corner_sigma)."""
    cold_start: bool = False
    """The fit came from a cold start (the prior's fit did not reach the data)."""
    outliers: Tuple[Tuple[str, int], ...] = ()
    """(camera, marker id) left out of the fit: their corners disagree with the rest
    (a marker partly covered, a misread); their marker_rms is at the final q."""


# ---------------------------------------------------------------- kinematics of points
def points_jacobian(model: TrunkModel, q: np.ndarray, sections: np.ndarray,
                    local: np.ndarray, with_jacobian: bool = True, frames=None):
    """
    Return points fixed in section end frames, in base, with dX/dq.

    Parameters
    ----------
    model : TrunkModel
        The robot.
    q : (2N,)
        Joint vector.
    sections : (P,) int
        The section (1..N) whose end frame holds each point.
    local : (P, 3)
        The points in their end frames.
    with_jacobian : bool
        False: J is None.
    frames : (N+1, 4, 4), optional
        ``model.frames(q)`` when already computed.

    Returns
    -------
    frames : (N+1, 4, 4)
    X : (P, 3)
    J : (P, 3, 2N)
        A point of section s depends on the joints of sections 1..s only.

    """
    q = model.check_q(q)
    with_jacobian = bool(with_jacobian)
    T = model.frames(q) if frames is None else np.ascontiguousarray(frames, dtype=float)
    X, J = _kin.points_jacobian(q, model.section_lengths, T,
                                np.ascontiguousarray(sections, dtype=np.int64),
                                np.ascontiguousarray(local, dtype=float), with_jacobian)
    return T, X, (J if with_jacobian else None)


def plate_points_jacobian(model: TrunkModel, q: np.ndarray, local: np.ndarray,
                          n_active: Optional[int] = None, with_jacobian: bool = True):
    """
    Return the same points of every section's end frame, in base, with dX/dq.

    The first design's plates: ``local`` (P, 3) in each end frame. Returns ``frames``,
    ``X (n_active, P, 3)`` and ``J (n_active, P, 3, 2N)`` (plate s at index s - 1).
    """
    n = model.n_sections
    na = n if n_active is None else int(n_active)
    p = local.shape[0]
    sections = np.repeat(np.arange(1, na + 1), p)
    pts = np.tile(local, (na, 1))
    T, X, J = points_jacobian(model, q, sections, pts, with_jacobian)
    X = X.reshape(na, p, 3)
    return T, X, None if J is None else J.reshape(na, p, 3, 2 * n)


@dataclass
class _Pack:
    """The observations of one estimate as arrays, in one fixed order."""

    keys: List[Tuple[str, int]]           # (camera, marker id) per observed marker, (V,)
    sections: np.ndarray                  # (V,)
    local: np.ndarray                     # (V, 4, 3) corners in the end frame
    meas: np.ndarray                      # (V, 4, 2) undistorted pixels
    KR: np.ndarray                        # (V, 3, 3): K R0 of the marker's camera
    Kx: np.ndarray                        # (V, 3): K x0
    n_active: int                         # last observed section
    weight: np.ndarray = None             # (V,): corner_sigma / the marker's sigma

    def subset(self, rows) -> '_Pack':
        """Return the pack of the observations ``rows`` (indices)."""
        rows = np.asarray(rows, dtype=int)
        return _Pack([self.keys[r] for r in rows], self.sections[rows], self.local[rows],
                     self.meas[rows], self.KR[rows], self.Kx[rows],
                     int(self.sections[rows].max()) if rows.size else 0, self.weight[rows])

    @property
    def anchors(self) -> List[int]:
        """Return the sections with at least one observed marker, ascending."""
        return sorted({int(s) for s in self.sections})


class MultiCameraEstimator:
    """
    Estimate q from the corners of the markers seen by several cameras.

    Parameters
    ----------
    model : TrunkModel
    cameras : sequence of CameraModel
        Corners are given in their undistorted (ideal pinhole) pixels.
    markers : MarkerSet
    q_ref : (2N,), optional
        Configuration of the reference image (default straight).
    reference_corners : dict camera -> (dict marker id -> (4, 2)), optional
        Corners of the reference images (the homography method); predicted from the
        model at q_ref where not given.
    method : str or Method
        'refined' (default) or 'homography'.
    f_scale : float
        Huber scale of the refinement (px per corner).
    max_iterations : int
        Levenberg-Marquardt iterations of a warm start at most (a cold start gets 4x).
    corner_sigma : float
        Assumed corner noise (px) for the posterior covariance.
    restart_px : float
        A warm fit any of whose markers keeps an RMS corner error above this (px) is
        retried from a cold start.
    max_rms_px : float
        A fit whose RMS exceeds this (px) is not consistent (FAILED).
    max_position_std : float
        A section end whose position std in base exceeds this (m) is not end_valid.
    max_chord_std : float
        A section whose own chord std exceeds this (m) is not valid.

    """

    def __init__(self, model: TrunkModel, cameras: Sequence[CameraModel], markers: MarkerSet,
                 q_ref=None, reference_corners: Optional[Mapping[str, Corners]] = None,
                 method='refined', f_scale: float = 1.0, max_iterations: int = 12,
                 corner_sigma: float = 0.1, restart_px: float = RESTART_PX,
                 max_rms_px: float = 3.0, max_position_std: float = 0.01,
                 max_chord_std: float = 0.005) -> None:
        self.model = model
        self.cameras = tuple(cameras)
        if not self.cameras:
            raise ValueError('the estimator needs at least one camera')
        self.camera_index = {c.name: i for i, c in enumerate(self.cameras)}
        if len(self.camera_index) != len(self.cameras):
            raise ValueError('camera names must be distinct')
        if markers.n_sections != model.n_sections:
            raise ValueError('the markers are of a robot with another number of sections')
        self.markers = markers
        n = model.n_sections
        self.q_ref = np.zeros(2 * n) if q_ref is None else model.check_q(q_ref).copy()
        self.method = Method(method)
        self.f_scale = float(f_scale)
        self.max_iterations = int(max_iterations)
        self.corner_sigma = float(corner_sigma)
        self.restart_px = float(restart_px)
        self.max_rms_px = float(max_rms_px)
        self.max_position_std = float(max_position_std)
        self.max_chord_std = float(max_chord_std)
        self._KR = np.stack([c.K @ c.R0 for c in self.cameras])
        self._Kx = np.stack([c.K @ c.x0 for c in self.cameras])
        # rotation of each marker frame in its end frame, and the end-frame origin
        self._R_end_marker = np.stack([m.T_end_marker[:3, :3] for m in markers])
        # the cameras and markers as the prediction kernel takes them
        self._cam_arrays = tuple(np.ascontiguousarray(np.stack(a), dtype=float) for a in (
            [c.R0 for c in self.cameras], [c.x0 for c in self.cameras],
            [c.K for c in self.cameras], [c.distortion for c in self.cameras])) + (
            np.array([[c.width, c.height] for c in self.cameras], dtype=np.int64),)
        self._marker_arrays = (np.ascontiguousarray(markers.sections, dtype=np.int64),
                               np.ascontiguousarray(markers.corners_local, dtype=float),
                               np.ascontiguousarray(self._R_end_marker[:, :, 2]))
        self._marker_ids = [m.id for m in markers]
        self.references: Dict[str, Dict[int, np.ndarray]] = {}
        """Camera -> marker id -> (4, 2) corners of the reference image (homography)."""
        predicted = self.predict_all(self.q_ref)
        for cam in self.cameras:
            given = (reference_corners or {}).get(cam.name, {})
            ref = dict(predicted[cam.name])
            ref.update({int(i): np.asarray(c, dtype=float).reshape(4, 2)
                        for i, c in given.items()})
            self.references[cam.name] = ref
        self.q_prev: Optional[np.ndarray] = None
        self._ambiguity_cache = None
        self._scale = np.ones(2 * n)
        self._scale[1::2] = model.section_lengths
        self._fit_bounds: Dict[int, Tuple[np.ndarray, ...]] = {}
        self._last_pack: Optional[Tuple[tuple, '_Pack']] = None   # (its markers, pack)
        self._bracketed_cache: Dict[bytes, np.ndarray] = {}

    # ------------------------------------------------------------ projection
    @property
    def reference_corners(self) -> Dict[str, Dict[int, np.ndarray]]:
        """Return the reference corners: camera -> marker id -> (4, 2)."""
        return self.references

    def predict_corners(self, q, undistorted: bool = True) -> Dict[str, Dict[int, np.ndarray]]:
        """Return every marker's corners projected at q: camera -> id -> (4, 2)."""
        return self.predict_all(q, undistorted)

    def predict_all(self, q, undistorted: bool = True) -> Dict[str, Dict[int, np.ndarray]]:
        """
        Return every marker's corners projected at q, per camera: name -> id -> (4, 2).

        Markers behind a camera are left out; with ``undistorted`` False, the raw
        (distorted) pixels.
        """
        q = self.model.check_q(q)
        X = self.markers.corners_base(self.model.frames(q))             # (M, 4, 3)
        out = {}
        for cam in self.cameras:
            z = cam.depth(X)
            ok = np.all(z > 1e-3, axis=1)
            px = cam.project(np.where(ok[:, None, None], X, cam.position + cam.R0[2]),
                             distort=not undistorted)
            out[cam.name] = {m.id: px[i] for i, m in enumerate(self.markers) if ok[i]}
        return out

    def facing(self, q, min_cos: float = 0.0) -> Dict[str, Dict[int, bool]]:
        """Tell per camera and marker whether its face is towards the camera at q."""
        T = self.model.frames(self.model.check_q(q))
        X = self.markers.corners_base(T).mean(axis=1)
        normals = np.einsum('mij,mjk->mik', T[self.markers.sections, :3, :3],
                            self._R_end_marker)[:, :, 2]
        out = {}
        for cam in self.cameras:
            view = cam.position - X
            cos = np.einsum('mi,mi->m', normals, view) / np.linalg.norm(view, axis=1)
            out[cam.name] = {m.id: bool(cos[i] > min_cos) for i, m in enumerate(self.markers)}
        return out

    def expected_markers(self, q, min_cos: float = 0.2, margin: float = 2.0
                         ) -> Dict[str, Dict[int, np.ndarray]]:
        """
        Return, per camera, the raw (distorted) corners of the markers it should see at q.

        A marker is expected when it lies in front of the camera, faces it (cosine
        between its normal and the line of sight above ``min_cos``) and all its
        corners lie ``margin`` px inside the image: the predictions a tracker refines.
        One walk of the chain for every camera, in one compiled kernel.
        """
        q = np.ascontiguousarray(self.model.check_q(q), dtype=float)
        px, ok = _kernels.expected_corners(q, self.model.section_lengths,
                                           *self._marker_arrays, *self._cam_arrays,
                                           float(min_cos), float(margin))
        # views made by iterating in C and a list of flags: half the cost of indexing
        ids = self._marker_ids
        out = {}
        for cam, rows, flags in zip(self.cameras, px, ok.tolist()):
            rows = list(rows)
            out[cam.name] = {ids[m]: rows[m] for m, o in enumerate(flags) if o}
        return out

    def reset(self) -> None:
        """Forget the previous estimate (the next refinement starts cold)."""
        self.q_prev = None
        self._ambiguity_cache = None

    # ------------------------------------------------------------ observations
    def _pack(self, observations: Observations,
              sigmas: Optional[Mapping[str, Mapping[int, float]]] = None) -> Optional[_Pack]:
        """Return the usable observations as arrays (None when there is none)."""
        keys, rows, cams, meas, weight = [], [], [], [], []
        for name, corners in observations.items():
            ci = self.camera_index.get(name)
            if ci is None or corners is None:
                continue
            cam_sigmas = (sigmas.get(name) or {}) if sigmas is not None else None
            for mid, c in corners.items():
                try:
                    mid = int(mid)
                    c = np.asarray(c, dtype=float)
                except (TypeError, ValueError):
                    continue
                k = self.markers.index.get(mid)
                if k is None or c.shape != (4, 2):
                    continue
                sigma = self.corner_sigma
                if cam_sigmas is not None:
                    sigma = float(cam_sigmas.get(mid, sigma))
                    if not (math.isfinite(sigma) and sigma > 0.0):
                        continue
                keys.append((name, mid))
                rows.append(k)
                cams.append(ci)
                meas.append(c)
                weight.append(self.corner_sigma / sigma)
        if not keys:
            return None
        # one finiteness check for all, then the arrays by fancy indexing: contiguous
        # float64 / int64, the types the compiled kernels take
        meas = np.array(meas, dtype=float)
        finite = np.isfinite(meas).all(axis=(1, 2))
        if not finite.all():
            keep = np.flatnonzero(finite)
            if keep.size == 0:
                return None
            keys = [keys[i] for i in keep]
            rows = [rows[i] for i in keep]
            cams = [cams[i] for i in keep]
            weight = [weight[i] for i in keep]
            meas = meas[keep]
        # the arrays of the markers' geometry come again while the same markers are
        # seen with the same sigmas (tracking, frame set after frame set): only the
        # measurements are new
        layout = (tuple(keys), tuple(weight))
        last = self._last_pack
        if last is not None and last[0] == layout:
            p = last[1]
            return _Pack(keys, p.sections, p.local, meas, p.KR, p.Kx, p.n_active, p.weight)
        sections = self.markers.sections[rows].astype(np.int64)
        pack = _Pack(keys, sections, self.markers.corners_local[rows].astype(float), meas,
                     self._KR[cams], self._Kx[cams], int(sections.max()),
                     np.array(weight, dtype=float))
        self._last_pack = (layout, pack)
        return pack

    def residuals_jacobian(self, q: np.ndarray, pack: _Pack, with_jacobian: bool = True):
        """
        Return the corner residuals (8 V,) and their Jacobian (8 V, 2N) at q.

        The residual of corner i of observation v is its projection minus its
        measurement (px), weighted by corner_sigma over that marker's sigma (so that
        every residual has the noise of corner_sigma), in the order of the pack.
        """
        r, J = _kernels.residuals_jacobian(
            self.model.check_q(q), self.model.section_lengths, pack.sections, pack.local,
            pack.meas, pack.KR, pack.Kx, pack.weight, self.model.n_joints, with_jacobian)
        return r, (J if with_jacobian else None)

    # ------------------------------------------------------------ public API
    def estimate(self, observations: Observations) -> Tuple[np.ndarray, np.ndarray]:
        """Return (q (2N,), valid (N,) bool) from the corners of every camera."""
        result = self.estimate_full(observations)
        return result.q, result.valid

    def estimate_full(self, observations: Observations, method=None,
                      q_init: Optional[np.ndarray] = None, allow_cold: bool = True,
                      sigmas: Optional[Mapping[str, Mapping[int, float]]] = None,
                      check_ambiguity: bool = True) -> ShapeEstimate:
        """
        Estimate with every detail (see ShapeEstimate).

        Parameters
        ----------
        observations : dict camera name -> (dict marker id -> (4, 2) undistorted px)
            The corners every camera saw.
        method : str or Method, optional
            Overrides the estimator's method.
        q_init : (2N,), optional
            The prior of the warm start (default: the previous estimate).
        allow_cold : bool
            False: no cold start; a warm fit that does not reach the data is reported
            NOT_CONVERGED (a real-time caller runs ``estimate_full`` with a cold start
            in a worker instead).
        sigmas : dict camera -> (dict marker id -> px), optional
            The corner noise of each marker where it is not ``corner_sigma``: e.g. a
            marker whose subpixel refinement failed has ArUco's coarser corners.
        check_ambiguity : bool
            Look for another solution of the sections around each unobserved end (a
            grid search: milliseconds) and report them not valid when there is one.
            A tracking caller whose prior follows the robot frame by frame passes
            False: the fit stays on the branch of the prior, which continuity chose,
            and the check would cost a frame's budget whenever an end goes unseen.
            The check is always made after a cold start.

        """
        method = self.method if method is None else Method(method)
        n = self.model.n_sections
        pack = self._pack(observations, sigmas)
        if pack is None:
            q = self.q_prev.copy() if self.q_prev is not None else self.q_ref.copy()
            return ShapeEstimate(q, np.zeros(n, bool), np.inf, method,
                                 EstimateStatus.NO_PLATES, (), 0, np.full(n, np.inf),
                                 np.full(n, np.inf), np.zeros(n, bool))
        if method == Method.HOMOGRAPHY:
            return self._homography_estimate(pack)
        prior = None
        if q_init is not None:
            prior = self.model.check_q(q_init)
        elif self.q_prev is not None:
            prior = self.q_prev
        best = None
        if prior is not None:
            best = self._refine_robust(pack, prior, self.max_iterations)
        if best is None or (allow_cold and not self._reaches_data(best)):
            if allow_cold:
                cold = self._refine_robust(pack, self._cold_start(pack, prior),
                                           4 * self.max_iterations)
                cold.cold_start = True
                if best is None or cold.reprojection_rms < best.reprojection_rms or \
                        (cold.converged and not best.converged):
                    best = cold
        inliers = pack.subset([v for v, k in enumerate(pack.keys)
                               if k not in best.outliers]) if best.outliers else pack
        key = tuple(inliers.anchors)
        if not (check_ambiguity or best.cold_start):
            flagged = set()
        elif best.cold_start or self._ambiguity_cache is None or \
                self._ambiguity_cache[0] != key:
            flagged = self._ambiguous_sections(inliers, best)
            self._ambiguity_cache = (key, flagged)
        else:
            flagged = self._ambiguity_cache[1]
        for s in flagged:
            best.valid[s - 1] = False
        best.end_valid &= np.logical_and.accumulate(best.valid)
        if not best.converged or not self._reaches_data(best):
            best.status = EstimateStatus.NOT_CONVERGED
            best.valid[:] = False
            best.end_valid[:] = False
        elif best.reprojection_rms > self.max_rms_px:
            best.status = EstimateStatus.FAILED
            best.valid[:] = False
            best.end_valid[:] = False
        else:
            best.status = EstimateStatus.OK if best.valid.all() else (
                EstimateStatus.PARTIAL if best.valid.any() else EstimateStatus.FAILED)
            if best.valid.any():
                self.q_prev = best.q.copy()
        return best

    def _reaches_data(self, est: ShapeEstimate) -> bool:
        """Tell whether every inlier marker's corners are fitted within restart_px (RMS)."""
        return est.converged and all(v <= self.restart_px for k, v in est.marker_rms.items()
                                     if k not in est.outliers)

    def _refine_robust(self, pack: _Pack, q0: np.ndarray, max_iterations: int,
                       max_outlier_share: float = 0.2) -> ShapeEstimate:
        """
        Fit, then leave out the markers that disagree with the rest, one at a time.

        While the fit does not reach the data, the marker with the largest RMS (above
        restart_px) is left out and the fit repeated from the last solution, for at
        most ``max_outlier_share`` of the markers and never the last of a section end:
        a partly covered or misread marker then does not spoil the rest, while a wrong
        solution (which leaves many markers off) still does not reach the data and
        goes to a cold start.
        """
        est = self._refine(pack, q0, max_iterations)
        keep = list(range(len(pack.keys)))
        budget = int(max_outlier_share * len(keep))
        dropped: List[Tuple[str, int]] = []
        while not self._reaches_data(est) and len(dropped) < budget:
            worst = max((v for v in keep), key=lambda v: est.marker_rms[pack.keys[v]])
            if est.marker_rms[pack.keys[worst]] <= self.restart_px:
                break
            # a section end is never left without a marker: when all of its markers
            # disagree, the solution is wrong, not the markers
            if sum(pack.sections[v] == pack.sections[worst] for v in keep) <= 1:
                break
            keep.remove(worst)
            dropped.append(pack.keys[worst])
            est = self._refine(pack.subset(keep), est.q, max_iterations)
            est.outliers = tuple(dropped)
        if dropped:
            # markers left out on the way that agree with the final solution (they
            # were off only while the fit was) come back, and the fit is repeated
            rms = self._marker_rms(est.q, pack)
            back = [v for v, k in enumerate(pack.keys)
                    if k in dropped and rms[k] <= self.restart_px]
            if back:
                keep = sorted(keep + back)
                dropped = [k for k in dropped if k not in {pack.keys[v] for v in back}]
                est = self._refine(pack.subset(keep), est.q, max_iterations)
            est.outliers = tuple(dropped)
            # every marker's RMS at the final q, the outliers' too
            est.marker_rms = self._marker_rms(est.q, pack)
        return est

    def _marker_rms(self, q: np.ndarray, pack: _Pack) -> Dict[Tuple[str, int], float]:
        """Return (camera, id) -> weighted RMS corner error at q."""
        r, _ = self.residuals_jacobian(q, pack, False)
        e2 = (r.reshape(-1, 4, 2) ** 2).sum(axis=2)
        return dict(zip(pack.keys, np.sqrt(e2.mean(axis=1)).tolist()))

    # ------------------------------------------------------------ homography
    def _end_rotations(self, pack: _Pack) -> Dict[int, np.ndarray]:
        """Return each observed section end's rotation in base from the homographies."""
        sums: Dict[int, np.ndarray] = {}
        q_ref_T = self.model.frames(self.q_ref)
        for v, (name, mid) in enumerate(pack.keys):
            cam = self.cameras[self.camera_index[name]]
            ref = self.references[name].get(mid)
            if ref is None:
                continue
            k = self.markers.index[mid]
            s = int(pack.sections[v])
            R_end_marker = self._R_end_marker[k]
            R_ref = cam.R0 @ q_ref_T[s, :3, :3] @ R_end_marker
            res = plane_rotation_full(ref, pack.meas[v], cam.K, R_ref)
            if res.R is None or res.status not in (PlaneStatus.OK, PlaneStatus.PURE_ROTATION,
                                                   PlaneStatus.PRIOR_FALLBACK):
                continue
            R_end = cam.R0.T @ res.R @ R_end_marker.T
            sums[s] = sums.get(s, np.zeros((3, 3))) + R_end
        out = {}
        for s, M in sums.items():
            U, _, Vt = np.linalg.svd(M)           # chordal mean of the rotations
            out[s] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        return out

    def _homography_q(self, pack: _Pack):
        """Return q from the end rotations and chaining, and valid per section."""
        n = self.model.n_sections
        base = self.q_prev if self.q_prev is not None else self.q_ref
        q = base.copy()
        valid = np.zeros(n, bool)
        R = {0: np.eye(3)}
        R.update(self._end_rotations(pack))
        lengths = self.model.section_lengths
        for s in range(1, n + 1):
            if s in R and (s - 1) in R:
                phi, kappa = self.model.section_joints(R[s - 1].T @ R[s], lengths[s - 1])
                q[2 * s - 2], q[2 * s - 1] = phi, kappa
                valid[s - 1] = True
            elif s in R:
                # end s-1 unseen: sections k+1..s share the rotation between the last
                # known end k and this one (a start for the refinement)
                k = max(j for j in R if j < s)
                phi, kappa = self.model.section_joints(R[k].T @ R[s], lengths[k:s].sum())
                for j in range(k + 1, s + 1):
                    q[2 * j - 2] = phi if j == k + 1 else 0.0
                    q[2 * j - 1] = kappa
        return q, valid

    def _homography_estimate(self, pack: _Pack) -> ShapeEstimate:
        n = self.model.n_sections
        q, valid = self._homography_q(pack)
        r, _ = self.residuals_jacobian(q, pack, False)
        e2 = (r.reshape(-1, 4, 2) ** 2).sum(axis=2) / pack.weight[:, None] ** 2
        rms = float(np.sqrt(e2.mean()))
        status = EstimateStatus.OK if valid.all() else (
            EstimateStatus.PARTIAL if valid.any() else EstimateStatus.FAILED)
        if valid.any():
            self.q_prev = q.copy()
        return ShapeEstimate(q, valid, rms, Method.HOMOGRAPHY, status,
                             tuple(sorted({k[1] for k in pack.keys})), 0,
                             np.full(n, np.inf), np.full(n, np.inf),
                             np.logical_and.accumulate(valid), converged=bool(valid.any()))

    # ------------------------------------------------------------ cold start
    def _candidates(self, s: int, n_phi: int, n_theta: int):
        """Return (C, 4, 4) section transforms of section s on a (phi, kappa l) grid."""
        length = self.model.section_lengths[s - 1]
        bend = self.model.max_bend[s - 1]
        phi, theta = np.meshgrid(np.linspace(-np.pi, np.pi, n_phi, endpoint=False),
                                 np.linspace(-bend, bend, n_theta), indexing='ij')
        q = np.stack([phi.reshape(-1), theta.reshape(-1) / length], axis=1)   # (C, 2)
        # the model's section transform for every candidate at once: a chain of C
        # sections of this length, evaluated section by section without chaining
        grid = TrunkModel(np.full(q.shape[0], length))
        return grid.section_transforms(q.reshape(-1)), q

    @staticmethod
    def _grid_cost(T0: np.ndarray, A1: np.ndarray, A2: Optional[np.ndarray], pack: _Pack,
                   rows: np.ndarray) -> np.ndarray:
        """
        Return the squared corner error of observations ``rows`` at end frames T0 A1 A2.

        (C1, C2) for two sections' candidates, (C1,) for one (``A2`` None): the
        compiled ``kernels.grid_cost``, on contiguous float copies (the types it was
        compiled for at warm-up).
        """
        single = A2 is None
        if single:
            A2 = _IDENTITY_CANDIDATE
        cost = _kernels.grid_cost(
            np.ascontiguousarray(T0, dtype=float), np.ascontiguousarray(A1, dtype=float),
            np.ascontiguousarray(A2, dtype=float),
            np.ascontiguousarray(pack.local[rows], dtype=float),
            np.ascontiguousarray(pack.KR[rows], dtype=float),
            np.ascontiguousarray(pack.Kx[rows], dtype=float),
            np.ascontiguousarray(pack.meas[rows], dtype=float))
        return cost[:, 0] if single else cost

    def _cold_start(self, pack: _Pack, q_base: Optional[np.ndarray]) -> np.ndarray:
        """
        Return a start for the refinement that needs no prior.

        Section by section along the chain: a grid search of (phi, kappa) of the
        section ending at each observed end (of the two sections ending at it when the
        end before it is unobserved), against that end's markers in every camera, then
        a few Gauss-Newton steps on those joints; longer unobserved runs keep
        ``q_base`` (the prior, or q_ref).
        """
        q = (self.q_ref if q_base is None else q_base).copy()
        anchors = set(pack.anchors)
        for s in range(1, pack.n_active + 1):
            if s not in anchors:
                continue
            rows = np.flatnonzero(pack.sections == s)
            T_prev = self.model.frames(q)
            pair = s >= 2 and (s - 1) not in anchors and (s - 2 == 0 or (s - 2) in anchors)
            if pair:
                A1, c1 = self._candidates(s - 1, 12, 9)
                A2, c2 = self._candidates(s, 24, 13)
                cost = self._grid_cost(T_prev[s - 2], A1, A2, pack, rows).reshape(-1)
                cand = [np.concatenate([c1[k // len(c2)], c2[k % len(c2)]])
                        for k in np.argsort(cost)[:6]]
                cols = [2 * s - 4, 2 * s - 3, 2 * s - 2, 2 * s - 1]
            else:
                A, c = self._candidates(s, 24, 13)
                cost = self._grid_cost(T_prev[s - 1], A, None, pack, rows)
                cand = [c[k] for k in np.argsort(cost)[:3]]
                cols = [2 * s - 2, 2 * s - 1]
            sub = pack.subset(rows)
            best = None
            for x in cand:
                qc = q.copy()
                qc[cols] = x
                for _ in range(10):
                    r, Jr = self.residuals_jacobian(qc, sub)
                    step = np.linalg.lstsq(Jr[:, cols], -r, rcond=None)[0]
                    step *= min(1.0, 0.3 / max(np.max(np.abs(step * self._scale[cols])),
                                               1e-12))
                    qc[cols] += step
                    qc = self.model.clip_to_limits(qc)
                    if np.max(np.abs(step)) < 1e-9:
                        break
                r, _ = self.residuals_jacobian(qc, sub, False)
                c2sum = float(r @ r)
                if best is None or c2sum < best[0]:
                    best = (c2sum, qc)
            q = best[1]
        return q

    # ------------------------------------------------------------ ambiguity
    def _chords(self, q: np.ndarray) -> np.ndarray:
        """Return each section's chord in its start frame, (N, 3)."""
        T = self.model.frames(q)
        return np.einsum('sji,sj->si', T[:-1, :3, :3], T[1:, :3, 3] - T[:-1, :3, 3])

    def _ambiguous_sections(self, pack: _Pack, best: ShapeEstimate,
                            tolerance_px: float = 0.1, starts: int = 6) -> set:
        """
        Return the sections around unobserved ends whose shape the images do not fix.

        Two sections that share one observed end (the end between them unseen) may
        have another solution that fits as well, above all when that end is seen
        through one small marker (the two-fold planar pose ambiguity). The refinement
        is restarted from the best grid candidates of the pair; when a solution
        within ``tolerance_px`` of the best RMS gives a different shape (chord farther
        than max_chord_std), both sections are reported not valid.
        """
        flagged = set()
        anchors = set(pack.anchors)
        q_sol = best.q
        chords = self._chords(q_sol)
        for s in range(1, pack.n_active):
            if s in anchors or (s + 1) not in anchors or not (s == 1 or (s - 1) in anchors):
                continue
            if not (best.valid[s - 1] or best.valid[s]):
                continue
            T = self.model.frames(q_sol)
            rows = np.flatnonzero(pack.sections == s + 1)
            A1, c1 = self._candidates(s, 12, 9)
            A2, c2 = self._candidates(s + 1, 24, 13)
            cost = self._grid_cost(T[s - 1], A1, A2, pack, rows).reshape(-1)
            for k in np.argsort(cost)[:starts]:
                qa = q_sol.copy()
                qa[2 * s - 2:2 * s] = c1[k // len(c2)]
                qa[2 * s:2 * s + 2] = c2[k % len(c2)]
                alt = self._refine(pack, qa, self.max_iterations)
                if alt.reprojection_rms > best.reprojection_rms + tolerance_px:
                    continue
                diff = np.linalg.norm(self._chords(alt.q)[s - 1:s + 1] - chords[s - 1:s + 1],
                                      axis=1)
                if np.any(diff > self.max_chord_std):
                    flagged |= {s, s + 1}
                    break
        return flagged

    # ------------------------------------------------------------ refinement
    def _bounds(self, n_active: int) -> Tuple[np.ndarray, ...]:
        """
        Return the fit's bounds of the joints up to section n_active, and its prior.

        ``(lo, hi, lo_in, hi_in, prior_scale)``: curvatures within 1.05 times their
        limits (lo_in, hi_in a hair inside, for the start), and a weak prior that keeps
        the twist of straight sections determined (1e-3 px per rad, per kappa l). Made
        once per active count (the arrays are only read).
        """
        bounds = self._fit_bounds.get(n_active)
        if bounds is None:
            na = 2 * n_active
            kmax = 1.05 * self.model.kappa_limits[:n_active]
            lo = np.full(na, -np.inf)
            hi = np.full(na, np.inf)
            lo[1::2], hi[1::2] = -kmax, kmax
            bounds = (lo, hi, lo + 1e-9, hi - 1e-9, 1e-3 * self._scale[:na])
            self._fit_bounds[n_active] = bounds
        return bounds

    def _refine(self, pack: _Pack, q0: np.ndarray, max_iterations: int) -> ShapeEstimate:
        """Fit q to the pack from q0 (Levenberg-Marquardt, Huber); posterior and validity."""
        n = self.model.n_sections
        n_active = pack.n_active
        na = 2 * n_active
        lo, hi, lo_in, hi_in, prior_scale = self._bounds(n_active)
        q_work = np.array(q0, dtype=float)
        x_prior = q_work[:na].copy()
        x, iterations, converged = self._levenberg_marquardt(
            np.minimum(np.maximum(x_prior, lo_in), hi_in), q_work, pack, lo, hi, prior_scale,
            x_prior, max_iterations)
        q = q_work.copy()
        q[:na] = x
        q[0:na:2] = np.arctan2(np.sin(q[0:na:2]), np.cos(q[0:na:2]))
        # the RMS, each marker's, the posterior covariance and the stds: one kernel
        rms, marker_e, cov, ok, stds_pos, stds_chord = _kernels.posterior(
            q, self.model.section_lengths, pack.sections, pack.local, pack.meas, pack.KR,
            pack.Kx, pack.weight, na, prior_scale, self.corner_sigma ** 2, n_active)
        marker_rms = dict(zip(pack.keys, marker_e.tolist()))
        pos_std = np.full(n, np.inf)
        chord_std = np.full(n, np.inf)
        valid = np.zeros(n, bool)
        end_valid = np.zeros(n, bool)
        cov_full = np.diag(np.full(2 * n, np.inf))
        if ok:
            cov_full[:na, :na] = cov
            pos_std[:n_active], chord_std[:n_active] = stds_pos, stds_chord
            valid[:n_active] = self._bracketed(pack) & (stds_chord <= self.max_chord_std)
            end_valid[:] = np.logical_and.accumulate(valid) & (pos_std <= self.max_position_std)
        status = EstimateStatus.OK if valid.all() else (
            EstimateStatus.PARTIAL if valid.any() else EstimateStatus.FAILED)
        return ShapeEstimate(q, valid, rms, Method.REFINED, status,
                             tuple(sorted({k[1] for k in pack.keys})), int(iterations),
                             pos_std, chord_std, end_valid, cov_full, bool(converged),
                             marker_rms)

    def _bracketed(self, pack: _Pack) -> np.ndarray:
        """
        Return which sections up to the pack's last are structurally observable (n_active,).

        A section is when it lies between two observed anchors (the base or section
        ends) with at most one unobserved end between them. Kept per the pack's
        sections (a few patterns while tracking; the loop ran at every fit).
        """
        key = pack.sections.tobytes()
        found = self._bracketed_cache.get(key)
        if found is None:
            observed = set(pack.sections.tolist())
            found = np.zeros(pack.n_active, bool)
            below = 0                              # the last anchor below s
            for s in range(1, pack.n_active + 1):
                above = next((k for k in range(s, pack.n_active + 1) if k in observed), None)
                found[s - 1] = above is not None and above - below <= 2
                if s in observed:
                    below = s
            if len(self._bracketed_cache) >= 256:
                self._bracketed_cache.clear()
            self._bracketed_cache[key] = found
        return found

    def _levenberg_marquardt(self, x0, q_work, pack, lo, hi, prior_scale, x_prior,
                             max_iterations: int):
        """
        Minimise the Huber-weighted corner error by Levenberg-Marquardt.

        Iteratively reweighted normal equations (Huber of scale ``f_scale`` px per
        corner), a weak prior, curvature bounds. Converged when a step lowers the cost
        by less than 1e-10 of it, or by less than (0.03 corner_sigma)^2 (a change of
        the fit's chi-square of 1e-3: where the data leave a valley of shapes almost
        undetermined, as under three sections with one end seen, the steps crawl along
        it at 1e-4 to 3e-4 a step, and every point of it fits as well), or moves q by less
        than 1e-10 (rad, and kappa l), or when no step lowers it at all (a stationary
        point); not converged when the iterations run out. Returns ``(x, iterations,
        converged)``. The whole fit is one compiled kernel (kernels.levenberg_marquardt).
        """
        x, iterations, converged = _kernels.levenberg_marquardt(
            np.ascontiguousarray(x0, dtype=float), q_work, self.model.section_lengths,
            pack.sections, pack.local, pack.meas, pack.KR, pack.Kx, pack.weight,
            np.ascontiguousarray(lo, dtype=float), np.ascontiguousarray(hi, dtype=float),
            np.ascontiguousarray(prior_scale, dtype=float),
            np.ascontiguousarray(x_prior, dtype=float), self.f_scale,
            (0.03 * self.corner_sigma) ** 2, int(max_iterations))
        return x, int(iterations), bool(converged)


class ShapeEstimator(MultiCameraEstimator):
    """
    The one-camera form: corners keyed by section, one flag marker per section.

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
    **options
        As MultiCameraEstimator's.

    """

    def __init__(self, model: TrunkModel, K: np.ndarray, R0: np.ndarray, x0: np.ndarray,
                 marker_size: float, marker_offset=(0.0, 0.0), q_ref=None,
                 reference_corners: Optional[Corners] = None, method='refined',
                 **options) -> None:
        K = np.asarray(K, dtype=float).reshape(3, 3)
        # the image size only bounds checks here: a size that holds the principal point
        width = max(1, int(np.ceil(2 * K[0, 2] + 1)))
        height = max(1, int(np.ceil(2 * K[1, 2] + 1)))
        camera = CameraModel(LEGACY_CAMERA_NAME, K, np.zeros(5), width, height, R0, x0)
        markers = MarkerSet(flag_rig(model.n_sections, marker_size, marker_offset),
                            model.n_sections, 'DICT_4X4_1000')
        refs = None if reference_corners is None else {LEGACY_CAMERA_NAME: reference_corners}
        super().__init__(model, [camera], markers, q_ref, refs, method, **options)
        self.K = camera.K
        self.R0 = camera.R0
        self.x0 = camera.x0

    @property
    def reference_corners(self) -> Dict[int, np.ndarray]:
        """Return the reference image's corners: section -> (4, 2)."""
        return self.references[LEGACY_CAMERA_NAME]

    def predict_corners(self, q, undistorted: bool = True) -> Dict[int, np.ndarray]:
        """Return every plate's corners projected at q: section -> (4, 2)."""
        return self.predict_all(q, undistorted)[LEGACY_CAMERA_NAME]

    @property
    def local(self) -> np.ndarray:
        """Return the plate corners in the end frame, (4, 3)."""
        return self.markers.corners_local[0]

    def estimate(self, corners: Corners) -> Tuple[np.ndarray, np.ndarray]:
        """Return (q (2N,), valid (N,) bool); ``corners``: section -> (4, 2) px."""
        result = self.estimate_full(corners)
        return result.q, result.valid

    def estimate_full(self, corners: Corners, method=None,
                      q_init: Optional[np.ndarray] = None, allow_cold: bool = True,
                      sigmas: Optional[Mapping[int, float]] = None) -> ShapeEstimate:
        """Estimate from corners (and sigmas) keyed by section (see MultiCameraEstimator)."""
        return super().estimate_full(
            {LEGACY_CAMERA_NAME: corners}, method, q_init, allow_cold,
            None if sigmas is None else {LEGACY_CAMERA_NAME: sigmas})
