"""
The vision pipeline of the shape estimator, frame set by frame set; ROS-free.

One implementation for the node (which runs the cold start and the full-frame search
in threads of their own, off the tracking path) and for the in-process lockstep
evaluation (which runs them one after another, on the same frame set). Per frame set
at time t:

0. ``reacquire_if_lost(t)``: when no estimate has been published for
   ``reacquire_after`` s, start again as at the start (step 1 then gives None).
1. ``prior(t)``: q predicted at t by the state filter from the commanded q dot (or
   the last fit without the filter); None before the first successful cold start.
2. ``expected(prior)``: per camera, the raw corners of the markers it should see.
3. ``track(camera, image, expected)``: the markers refined from their predictions
   (no search); a lost one is looked for in a small window around its prediction in
   the same image; those the full-frame ``search`` found are tracked from there.
   Without a prior, a full-frame detection.
4. ``observations(detections)``: undistorted corners and each marker's corner noise.
5. ``fit(...)``: the warm-started joint fit of every camera's markers (no cold start).
6. ``publishable(t, fit)``: the filter corrected with the fit, and the estimate to
   publish, or the reason it is withheld.
7. ``cold(t, observations, sigmas)``: a cold start with an estimator of its own; on
   success it restarts the filter from that fit.

``step(t, images)`` runs them all at once (the lockstep evaluation).
"""

from dataclasses import dataclass
import math
from typing import Dict, Mapping, Optional, Sequence, Set, Tuple

import numpy as np
from trunk_kinematics import CameraModel, MarkerSet, TrunkModel

from .detection import (corner_sigmas, Detection, DetectionStatus, LOST_PREFIX,
                        MarkerDetector)
from .estimator import (EstimateStatus, Method, MultiCameraEstimator, RESTART_PX,
                        ShapeEstimate)
from .state_filter import FilteredState, StateFilter

FACING_COS = 0.2
"""Markers predicted to face a camera less than this (cosine) are not tracked."""
BORDER_PX = 2.0
"""Nor those predicted nearer the image edge than this (px)."""
RETRY_LOST_S = 0.01
"""A marker tracking has lost in two frame sets in a row is tried again by tracking at
most this often (s of the frames' stamps); the full-frame search keeps looking for it.
Most such markers are drawn too small or too oblique to be read (the simulator's
TOO_SMALL and OBLIQUE): at 955 Hz they were two of a camera's seven predictions and a
third of the tracking kernel's time on every frame. Below 100 Hz every frame set tries
them, as before."""
SEARCH_REST_S = (0.1, 0.8)
"""A lost marker that a full-frame search looked for and did not find refined (ArUco's
own corners only, which tracking cannot confirm, or not at all) is not looked for again
for the first of these times (s of the frames' stamps), doubled after each such search
up to the second; a camera whose lost markers all rest is not searched. A freshly lost
marker is looked for at once. Most lost markers are drawn a few pixels wide (ArUco
reads them, refinement does not) or are covered by another plate, for seconds at a
time, and each search is a full-frame detection of a millisecond or two: on
bench_vision's motion through the default set (1500 frame sets at 200 Hz), 2-4 % of
the searches found a marker that tracking could take on, and the rests cut the
searches from 585 to 206 (553 to 298 on another seed) with the same estimates.
Tracking's own tries (RETRY_LOST_S) go on while a marker rests."""
REACQUIRE_AFTER_S = 0.5
"""Default of ``reacquire_after`` (s of the frames' stamps): no estimate published for
this long, and the pipeline starts again from a full-frame detection and a cold start.
Tracking and the search look only for the markers the prior predicts, so a prior far
from the robot (it was moved while no camera saw it, or a simulation restarted with it
elsewhere) stays wrong, and without a new start no estimate would ever come again. The
controller halts after its input_timeout (0.1 s) without estimates, so a robot that is
lost for this long is standing still."""


@dataclass
class FrameEstimate:
    """What the pipeline made of one frame set."""

    q: Optional[np.ndarray]
    """The estimate to publish (2N,), None when withheld."""
    status: str
    """Why it is withheld, or the filter's / fit's status."""
    state: Optional[FilteredState] = None
    """The filter's output (with the tip covariance), when the filter is on."""


class VisionPipeline:
    """
    Track, undistort, fit and filter the frame sets of several cameras.

    Parameters
    ----------
    model : TrunkModel
    cameras : sequence of CameraModel
    markers : MarkerSet
    q_ref : (2N,), optional
        The reference configuration.
    references : dict camera -> (id -> (4, 2)), optional
        Reference corners (the homography method).
    method : str
        'refined' or 'homography'.
    use_filter : bool
        Publish the state filter's estimate; else the fit's (when every section is
        valid, or any with ``publish_partial``).
    publish_partial : bool
        Without the filter, publish fits in which some section is not valid.
    process_std, max_position_std, command_timeout
        The StateFilter's.
    corner_sigma, restart_px
        The MultiCameraEstimator's.
    reacquire_after : float
        Start again after this long without a published estimate (s of the stamps; 0:
        never), ``reacquire_if_lost``.

    """

    def __init__(self, model: TrunkModel, cameras: Sequence[CameraModel], markers: MarkerSet,
                 q_ref=None, references=None, method: str = 'refined', use_filter: bool = True,
                 publish_partial: bool = False, process_std=(0.02, 0.05),
                 max_position_std: float = 0.005, command_timeout: float = 0.1,
                 corner_sigma: float = 0.1, restart_px: float = RESTART_PX,
                 reacquire_after: float = REACQUIRE_AFTER_S) -> None:
        self.model = model
        self.markers = markers
        self.cameras: Dict[str, CameraModel] = {c.name: c for c in cameras}
        self.q_ref = np.zeros(model.n_joints) if q_ref is None else np.asarray(q_ref, float)
        self.references = references
        self.method = Method(method)
        self.use_filter = bool(use_filter)
        self.publish_partial = bool(publish_partial)
        self.corner_sigma = float(corner_sigma)
        self.restart_px = float(restart_px)
        self.detectors = {name: MarkerDetector(markers.dictionary, markers.ids)
                          for name in self.cameras}
        self.filter = StateFilter(model, process_std=process_std,
                                  max_position_std=max_position_std,
                                  command_timeout=command_timeout)
        self.estimator = self.make_estimator()
        self.reacquired: Dict[str, Dict[int, np.ndarray]] = {n: {} for n in self.cameras}
        """Camera -> markers the search found after tracking lost them (tracked next)."""
        self.lost: Dict[str, Tuple[int, ...]] = {n: () for n in self.cameras}
        """Camera -> the markers its last tracking lost (what the search looks for)."""
        self.weak: Dict[str, Set[int]] = {n: set() for n in self.cameras}
        """Camera -> markers its last window search found only as ArUco's own corners."""
        self.retry_at: Dict[str, Dict[int, float]] = {n: {} for n in self.cameras}
        """Camera -> markers lost in two frame sets in a row -> when tracking tries next."""
        self.search_rest: Dict[str, Dict[int, Tuple[int, float]]] = {
            n: {} for n in self.cameras}
        """Camera -> lost marker -> (fruitless searches in a row, stamp it rests until)."""
        self.searches: Dict[str, int] = dict.fromkeys(self.cameras, 0)
        """Camera -> full-frame searches run."""
        self._last_search: Dict[str, float] = {}
        self.reacquire_after = float(reacquire_after)
        self.reacquisitions = 0
        """Times the pipeline started again, lost (``reacquire_if_lost``)."""
        self._good_at: Optional[float] = None
        """Stamp of the last estimate published, or of the last (re)start."""

    @classmethod
    def from_config(cls, config, **options) -> 'VisionPipeline':
        """Build the pipeline of a RobotConfig (its cameras, markers and q_ref)."""
        return cls(config.model(), config.cameras, config.markers, config.q_ref, **options)

    def make_estimator(self) -> MultiCameraEstimator:
        """Return a new estimator of the pipeline's cameras and settings."""
        return MultiCameraEstimator(self.model, list(self.cameras.values()), self.markers,
                                    q_ref=self.q_ref, reference_corners=self.references,
                                    method=self.method, corner_sigma=self.corner_sigma,
                                    restart_px=self.restart_px)

    def set_camera(self, camera: CameraModel) -> None:
        """Replace a camera's model (new intrinsics from camera_info)."""
        self.cameras[camera.name] = camera
        q_prev = self.estimator.q_prev
        self.estimator = self.make_estimator()
        self.estimator.q_prev = q_prev

    def set_references(self, references) -> None:
        """Replace the reference corners (capture_reference)."""
        self.references = references
        q_prev = self.estimator.q_prev
        self.estimator = self.make_estimator()
        self.estimator.q_prev = q_prev

    def reset(self, keep_commands: bool = False) -> None:
        """
        Forget everything: the next frame set is searched and cold-started.

        With ``keep_commands`` the filter keeps the commanded q dot (a re-acquisition:
        the cold start's fit is predicted to the newest frame set with them).
        """
        self.estimator.reset()
        self.filter.reset(keep_commands=keep_commands)
        self._good_at = None
        self.reacquired = {n: {} for n in self.cameras}
        self.lost = {n: () for n in self.cameras}
        self.weak = {n: set() for n in self.cameras}
        self.retry_at = {n: {} for n in self.cameras}
        self.search_rest = {n: {} for n in self.cameras}
        self._last_search = {}

    # ------------------------------------------------------------ the steps
    def add_command(self, t: float, qdot: np.ndarray) -> None:
        """Give the filter the q dot commanded at t (trunk/velocity_command)."""
        self.filter.add_command(t, qdot)

    def reacquire_if_lost(self, t: float) -> bool:
        """
        Start again when no estimate has been published for ``reacquire_after`` (True).

        Measured in the frame sets' stamps from the last estimate published, or from
        the last start: a robot that cannot be estimated yet is tried again every
        ``reacquire_after``. Starting again forgets the filter's state and the
        tracking's (not the commands), so that ``prior`` gives None, the next frame
        set is detected full-frame and a cold start fits it, as at the very start.
        """
        if self.reacquire_after <= 0.0 or self._good_at is None:
            return False
        if t < self._good_at:
            self._good_at = t            # stamps that went back: measured from here
            return False
        if t - self._good_at <= self.reacquire_after:
            return False
        self.reset(keep_commands=True)
        self.reacquisitions += 1
        return True

    def prior(self, t: float) -> Optional[np.ndarray]:
        """Return q predicted at t for tracking: the filter's, or the last fit's."""
        if not self.use_filter:
            q = self.estimator.q_prev
            return None if q is None else q.copy()
        if not self.filter.initialised:
            return None
        if self.filter.time is not None and t < self.filter.time:
            return self.filter.current().q
        return self.filter.predict_q(t)

    def expected(self, q: np.ndarray) -> Dict[str, Dict[int, np.ndarray]]:
        """Return per camera the raw corners of the markers it should see at q."""
        return self.estimator.expected_markers(q, FACING_COS, BORDER_PX)

    def track(self, name: str, image: np.ndarray,
              expected: Optional[Mapping[int, np.ndarray]],
              t: Optional[float] = None) -> Detection:
        """
        Return the markers of one camera's image (raw px): tracked, or detected.

        With ``expected`` (that camera's predictions), each marker is refined from its
        prediction (MarkerDetector.track), or from where the full-frame search found it
        after tracking lost it (those, and the markers lost, start with tracking's wide
        pass; the markers held in the last frame set with its fine ones); a marker
        tracking loses that it held in
        the camera's previous frame set is looked for in a small window around its
        prediction in the same image (tracking needs a marker's quiet border, ArUco
        does not). One
        that stays lost (covered, say) is left to the full-frame search, so that its
        cost does not recur on every frame. So is one that the window gave only as
        ArUco's own corners last time (its refinement failed: a small or oblique
        marker, with a hundredth of a refined one's weight in the fit) while another
        marker of its section is tracked in this image: such markers were lost and
        found again on most frames, each window a millisecond. With the frame set's
        stamp ``t`` (s), a marker lost in the last two frame sets is tracked again
        only once ``RETRY_LOST_S`` has passed since tracking last tried it; until then
        it is reported lost without a try. Without ``expected``, a full-frame
        detection.
        """
        detector = self.detectors[name]
        if expected is None:
            det = detector.detect(image)
            self.lost[name] = ()
            self.weak[name] = set()
            return det
        wanted = dict(expected)
        found, self.reacquired[name] = self.reacquired[name], {}
        wanted.update(found)
        lost_before = self.lost[name]
        retry_at = self.retry_at[name]
        resting: Tuple[int, ...] = ()
        if t is not None and retry_at:
            resting = tuple(m for m in wanted if m not in found
                            and t < retry_at.get(m, t) <= t + RETRY_LOST_S)
            for m in resting:
                del wanted[m]
        # the markers held in the camera's last frame set start with the fine passes;
        # the lost ones, and those the search found (a frame set ago), with the wide one
        det = detector.track(image, wanted, held=[
            m for m in wanted if m not in found and m not in lost_before])
        fresh = [m for m in det.lost if m not in lost_before]
        weak, self.weak[name] = self.weak[name], set()
        if weak and fresh:
            held = {self.markers.section_of(m) for m in det.corners}
            fresh = [m for m in fresh
                     if m not in weak or self.markers.section_of(m) not in held]
        if fresh:
            self._recover(detector, image, det, wanted, fresh)
            self.weak[name] = {m for m in fresh
                               if m in det.corners and not det.refined.get(m, False)}
        if resting:
            det.lost = det.lost + resting
            det.rejected[LOST_PREFIX + 'not tried again yet'] = len(resting)
            if det.corners:
                det.status = DetectionStatus.SOME_LOST
        # markers lost again on a try rest until RETRY_LOST_S has passed; found ones,
        # and those no longer predicted, are forgotten
        self.retry_at[name] = {m: retry_at.get(m, 0.0) if m in resting
                               else t + RETRY_LOST_S
                               for m in det.lost
                               if t is not None and m in lost_before and m in expected}
        self.lost[name] = tuple(det.lost)
        return det

    @staticmethod
    def _recover(detector: MarkerDetector, image: np.ndarray, det: Detection,
                 wanted: Mapping[int, np.ndarray], markers: Sequence[int]) -> None:
        """Look for ``markers`` (lost by tracking) in windows around their predictions."""
        h, w = image.shape
        for m in markers:
            c = wanted[m]
            margin = max(6.0, 0.25 * float(np.ptp(c[:, 0]) + np.ptp(c[:, 1])))
            x0 = int(max(0, np.floor(c[:, 0].min() - margin)))
            y0 = int(max(0, np.floor(c[:, 1].min() - margin)))
            x1 = int(min(w, np.ceil(c[:, 0].max() + margin) + 1))
            y1 = int(min(h, np.ceil(c[:, 1].max() + margin) + 1))
            if x1 - x0 < 8 or y1 - y0 < 8:
                continue
            found = detector.detect(np.ascontiguousarray(image[y0:y1, x0:x1]))
            if m in found.corners:
                det.corners[m] = found.corners[m] + [x0, y0]
                det.refined[m] = found.refined.get(m, False)
                det.lost = tuple(i for i in det.lost if i != m)

    def search(self, name: str, image: np.ndarray, t: Optional[float] = None) -> int:
        """
        Search a camera's whole image for the markers its tracking lost.

        Those found are tracked from where they were found in that camera's next
        frame set. With the image's stamp ``t`` (s), lost markers rest between
        fruitless searches (SEARCH_REST_S), and the image is not searched while all
        of them rest; without it, every lost marker is looked for. Returns how many
        were found.
        """
        lost = set(self.lost.get(name, ()))
        first, longest = SEARCH_REST_S
        # a marker tracked again for a while starts afresh when it is lost again; one
        # that tracking confirms now and then (a borderline one) keeps its rests
        rest = {m: r for m, r in self.search_rest.get(name, {}).items()
                if m in lost or (t is not None and t <= r[1] + longest)}
        self.search_rest[name] = rest
        # a rest that ends more than the longest rest after t is of stamps that went
        # back (a replay started again, or an image searched after a reset): void
        due = lost if t is None else {m for m in lost if m not in rest
                                      or not t < rest[m][1] <= t + longest}
        if not due:
            return 0
        self.searches[name] = self.searches.get(name, 0) + 1
        det = self.detectors[name].detect(image)
        again = {m: c for m, c in det.corners.items() if m in lost}
        self.reacquired[name].update(again)
        if t is not None:
            # every lost marker was looked for: those not due rest afresh from now too,
            # so that the camera's lost markers come due together, not one after another
            for m in lost:
                if m in again and det.refined.get(m, False):
                    rest.pop(m, None)
                else:
                    misses = rest.get(m, (0, t))[0] + (m in due)
                    rest[m] = (misses, t + min(longest, first * 2.0 ** (misses - 1)))
        return len(again)

    def observations(self, detections: Mapping[str, Detection]
                     ) -> Tuple[Dict[str, Dict[int, np.ndarray]], Dict[str, Dict[int, float]]]:
        """Return per camera the undistorted corners and each marker's corner noise (px)."""
        obs, sigmas = {}, {}
        for name, det in detections.items():
            obs[name] = {}
            ids = list(det.corners)
            if ids:
                # every marker of the camera in one call; a marker with a corner that
                # has no inverse through the lens is left out
                u = self.cameras[name].undistort_pixels(np.stack([det.corners[m]
                                                                  for m in ids]))
                ok = np.isfinite(u).all(axis=(1, 2)).tolist()
                rows = list(u)
                obs[name] = {m: rows[k] for k, m in enumerate(ids) if ok[k]}
            sigmas[name] = corner_sigmas(det, self.corner_sigma)
        return obs, sigmas

    def fit(self, obs, sigmas, prior: Optional[np.ndarray], method=None) -> ShapeEstimate:
        """
        Return the warm-started fit of every camera's markers (no cold start).

        The prior follows the robot frame set by frame set, so the fit stays on its
        branch: no search for another solution around unobserved ends (the cold
        start makes it).
        """
        return self.estimator.estimate_full(obs, method=method, q_init=prior,
                                            allow_cold=False, sigmas=sigmas,
                                            check_ambiguity=prior is None)

    @staticmethod
    def needs_cold_start(fit: ShapeEstimate) -> bool:
        """Tell whether a fit should be retried from a cold start."""
        return fit.method is Method.REFINED and fit.status is EstimateStatus.NOT_CONVERGED

    def publishable(self, t: float, fit: Optional[ShapeEstimate]) -> FrameEstimate:
        """Correct the filter with the fit; return the estimate to publish at t, or why not."""
        if self.use_filter:
            if fit is not None and fit.status in (EstimateStatus.OK, EstimateStatus.PARTIAL) \
                    and fit.valid.any():
                self.filter.correct(t, fit)
            if not self.filter.initialised:
                return FrameEstimate(None, 'filter not initialised')
            # the correction leaves the filter at the later of t and its time
            out = self.filter.predict(t) if self.filter.time is None or \
                t > self.filter.time else self.filter.current()
            if out.valid:
                self._published(t)
            return FrameEstimate(out.q.copy() if out.valid else None, out.status.value, out)
        if fit is None:
            return FrameEstimate(None, 'no fit')
        ok = fit.status is EstimateStatus.OK or (
            fit.status is EstimateStatus.PARTIAL and self.publish_partial)
        if ok:
            self._published(t)
        return FrameEstimate(fit.q.copy() if ok else None, fit.status.value)

    def _published(self, t: float) -> None:
        """Note an estimate published at t (the re-acquisition's clock)."""
        self._good_at = t if self._good_at is None else max(self._good_at, t)

    def cold_fit(self, observations, sigmas) -> Optional[ShapeEstimate]:
        """
        Return a cold-start fit of these observations, or None when it determines nothing.

        An estimator of its own: the pipeline's state is not touched (the node runs
        this in a thread while tracking goes on).
        """
        if not any(observations.values()):
            return None
        fit = self.make_estimator().estimate_full(observations, allow_cold=True,
                                                  sigmas=sigmas)
        ok = fit.status in (EstimateStatus.OK, EstimateStatus.PARTIAL) and fit.valid.any()
        return fit if ok else None

    def restart_from(self, t: float, fit: ShapeEstimate) -> bool:
        """
        Restart the filter (and the next warm fit) from a cold start's fit at t.

        The commands are kept, so that the prediction from t to the newest frame set
        follows what the robot was told meanwhile (the node's cold start runs while
        frames keep coming). When the filter has been corrected after t (tracking
        came back on its own while the cold start ran) the older fit is not taken:
        returns False.
        """
        after = self.filter.corrected_at
        if after is not None and after > t:
            return False
        self.filter.reset(keep_commands=True)
        self.filter.correct(t, fit)
        self.estimator.q_prev = fit.q.copy()
        self._published(t)                # a start: lost from here if nothing follows
        return True

    def cold(self, t: float, observations, sigmas) -> bool:
        """Cold-start on these observations; on success restart from the fit (True)."""
        fit = self.cold_fit(observations, sigmas)
        if fit is None:
            return False
        return self.restart_from(t, fit)

    def step(self, t: float, images: Optional[Mapping[str, np.ndarray]] = None,
             corners: Optional[Mapping[str, Mapping[int, np.ndarray]]] = None,
             search_every: float = 0.05) -> FrameEstimate:
        """
        Run every step on one frame set at once (the lockstep evaluation).

        ``images`` (camera -> (H, W) uint8), or ``corners`` (camera -> id -> raw px:
        detections given, e.g. exact projections, refined quality). The search for lost
        markers runs on the same image, at most every ``search_every`` s of t per
        camera (and its lost markers rest between fruitless searches); a cold start
        runs at once, and that frame set's estimate is withheld (the node withholds it
        while its cold thread runs).
        """
        last = self._last_search
        self.reacquire_if_lost(t)
        prior = self.prior(t)
        dets = {}
        if corners is not None:
            dets = {n: Detection(dict(c), dict(c), dict.fromkeys(c, True))
                    for n, c in corners.items()}
        else:
            expected = None if prior is None else self.expected(prior)
            for name, img in images.items():
                dets[name] = self.track(name, img, None if expected is None
                                        else expected.get(name, {}), t)
                if self.lost[name] and t - last.get(name, -math.inf) >= search_every - 1e-9:
                    last[name] = t
                    self.search(name, img, t)
        obs, sigmas = self.observations(dets)
        if prior is None and self.method is Method.REFINED:
            self.cold(t, obs, sigmas)
            return FrameEstimate(None, 'cold start running')
        fit = self.fit(obs, sigmas, prior)
        out = self.publishable(t, fit)
        if self.needs_cold_start(fit):
            self.cold(t, obs, sigmas)
        return out
