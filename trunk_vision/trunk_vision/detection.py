"""
Fiducial detection, subpixel edge refinement and tracking; ROS-free (OpenCV, numpy).

Markers are ArUco markers of one dictionary (a parameter, ``DICT_4X4_50`` by
default), identified by their id; the ids that belong to the robot are a parameter
too, other ids are rejected and counted. Which section a marker belongs to is the
estimator's business.

Full-frame detection (``MarkerDetector.detect``) runs ``cv2.aruco.ArucoDetector`` with
OpenCV's default parameters (adaptive-threshold windows 3, 13 and 23 px), so it finds
every marker that OpenCV's default detector finds, then a second pass with windows 7
and 17 px for the markers the first one missed (small markers and noisy images, where
the default windows lose some). Duplicated ids and malformed quads are rejected.

Corner refinement (``refine_corners``, as AprilTag's edge refinement): along each of
the four sides of a quad, intensity profiles are sampled across the edge (bilinear, from
the image as it is: the cost grows with the number of markers, not with the image);
each profile gives a subpixel edge point (the centroid of the intensity step's
derivative); a line is fitted to each side's points (total least squares); the corners
are the intersections of adjacent lines. The fit is then checked, with thresholds
relative to the quad's own contrast: each side must show a dark-to-bright step of at
least half the quad's contrast, complete within the profile (a step wider than the
profile, as under motion blur, biases the centroid), and the profiles must agree with
their side's mean profile (residual); the edge points must lie on their lines.
A quad that fails keeps its input corners and is reported not ok.

Tracking (``MarkerDetector.track``) does no ArUco search: each predicted marker is
pulled in by one pass of wide profiles, refined as above, and confirmed only if its
refinement passes the checks and its cells, sampled through the homography of the
refined corners, still read as its id. A marker that is not confirmed is reported
lost; ``detect`` finds it again.
"""

from dataclasses import dataclass, field
import enum
import inspect
from typing import Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import cv2
import numpy as np

from . import kernels as _kernels


DICTIONARY_NAMES = tuple(sorted(n for n in dir(cv2.aruco) if n.startswith('DICT_')))
"""The dictionary names of cv2.aruco that MarkerDetector accepts."""


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """Return cv2.aruco's predefined dictionary of this name (ValueError if unknown)."""
    if name not in DICTIONARY_NAMES:
        raise ValueError(f'unknown ArUco dictionary {name!r}; valid names: '
                         f'{", ".join(DICTIONARY_NAMES)}')
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


class DetectionStatus(enum.Enum):
    """Outcome of detecting (or tracking) the markers of one image."""

    OK = 'ok'
    SOME_LOST = 'some predicted markers were not confirmed'
    NO_MARKERS = 'no markers found'
    BAD_IMAGE = 'image is not a 2-D uint8 array'


class RefineStatus(enum.Enum):
    """Outcome of refining one quad's corners."""

    OK = 'ok'
    TOO_SMALL = 'sides too short for the profiles'
    LOW_CONTRAST = 'contrast below min_contrast'
    WEAK_SIDE = 'a side shows no clear dark-to-bright step'
    INCOMPLETE_EDGE = 'an edge is wider than the profile (blur)'
    NOISY_PROFILES = 'profiles disagree with their side (residual)'
    CROOKED_SIDE = 'edge points off their line (residual)'
    MOVED_TOO_FAR = 'corners moved more than max_shift'
    DEGENERATE = 'adjacent sides parallel'


LOST_PREFIX = 'lost: '
"""Prefix of the ``Detection.rejected`` keys that say why tracking lost a marker."""


@dataclass
class Detection:
    """Markers of one image, by ArUco id."""

    corners: Dict[int, np.ndarray]
    """Id -> (4, 2) best corners (px, OpenCV's order): refined, or raw where refinement
    failed."""
    raw_corners: Dict[int, np.ndarray]
    """Id -> (4, 2) corners before refinement: ArUco's (detect) or predicted (track)."""
    refined: Dict[int, bool] = field(default_factory=dict)
    """Id -> the refinement passed its checks."""
    lost: Tuple[int, ...] = ()
    """(track) Ids predicted but not confirmed."""
    rejected: Dict[str, int] = field(default_factory=dict)
    """Reason -> count of refused candidates (and, in track, of lost markers: the keys
    that start with LOST_PREFIX)."""
    full_frame: bool = True
    """A full-frame search (detect) rather than tracking."""
    status: DetectionStatus = DetectionStatus.OK


@dataclass
class CornerRefinement:
    """Refined corners of M quads and the figures their checks used."""

    corners: np.ndarray
    """(M, 4, 2) refined corners, or the input corners where the refinement failed."""
    status: List[RefineStatus]
    """(M,) outcome per quad."""
    contrast: np.ndarray
    """(M,) median dark-to-bright step across the quad's edges (grey levels)."""
    dark: np.ndarray
    """(M,) grey level just inside the quad's edges."""
    bright: np.ndarray
    """(M,) grey level just outside the quad's edges."""
    profile_residual: np.ndarray
    """(M,) RMS of the profiles about their side's mean profile, over the contrast."""
    line_residual: np.ndarray
    """(M,) RMS distance of the edge points from their side's line (px)."""
    last_move: np.ndarray
    """(M,) how far the last pass moved the quad's corners (px, the largest): small once
    the passes have settled."""

    @property
    def ok(self) -> np.ndarray:
        """(M,) bool: the refinement passed its checks."""
        return np.array([s is RefineStatus.OK for s in self.status], bool)


_QUAD_PROBLEMS = (None, 'malformed quad', 'quad too small', 'quad not convex',
                  'quad off the image')
_REFINE_OUTCOMES = (RefineStatus.OK, RefineStatus.TOO_SMALL, RefineStatus.LOW_CONTRAST,
                    RefineStatus.WEAK_SIDE, RefineStatus.INCOMPLETE_EDGE,
                    RefineStatus.NOISY_PROFILES, RefineStatus.CROOKED_SIDE,
                    RefineStatus.DEGENERATE, RefineStatus.MOVED_TOO_FAR)
"""Outcome of kernels.quad_checks' failed check (0: passed)."""


def _quad_ok(c: np.ndarray, width: int, height: int, min_side: float) -> Optional[str]:
    """Return why a quad is malformed, or None."""
    if c.shape != (4, 2):
        return 'malformed quad'
    return _QUAD_PROBLEMS[_kernels.quad_problem(np.ascontiguousarray(c, dtype=float),
                                                int(width), int(height), float(min_side))]


def sample_bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """
    Sample an image bilinearly at subpixel points, reading only the pixels needed.

    Parameters
    ----------
    img : (H, W) array (uint8 or float), H, W >= 2
        The image.
    x, y : arrays of one shape
        Pixel coordinates (pixel centres at integers); points outside the image take
        the nearest border value.

    Returns
    -------
    values : float32 array of the shape of ``x``

    """
    x = np.asarray(x, dtype=float)
    y = np.broadcast_to(np.asarray(y, dtype=float), x.shape)
    values = _kernels.sample_bilinear(np.ascontiguousarray(img),
                                      np.ascontiguousarray(x).ravel(),
                                      np.ascontiguousarray(y).ravel())
    return values.reshape(x.shape)


def refine_quads(img: np.ndarray, corners: np.ndarray, passes: int = 2,
                 half_width: float = 1.75, step: float = 0.25, end_margin: float = 1.5,
                 samples: int = 12, *, pull_in: float = 0.0, max_shift: float = 3.0,
                 min_contrast: float = 10.0, min_side_step: float = 0.5,
                 max_end_slope: float = 0.6, max_profile_residual: float = 0.15,
                 max_line_residual: float = 0.5) -> CornerRefinement:
    """
    Refine quads' corners by line fits to subpixel edge points, and check the fits.

    Parameters
    ----------
    img : (H, W) uint8 or float
        The grey image (sampled where the profiles lie, never converted as a whole).
    corners : (M, 4, 2)
        Initial corners (within about a pixel, or ``pull_in`` px), in order around each
        quad.
    passes : int
        Sample-fit-intersect passes with profiles of +- ``half_width``.
    half_width, step : float
        Profiles span +- half_width across the edge, samples step apart (px).
    end_margin : float
        Samples keep this far from the corners (px).
    samples : int
        Profiles per side.
    pull_in : float
        If > 0, one first pass with profiles of +- pull_in px (step 0.5, half as many
        per side) brings corners that are off by up to about pull_in / 2 px within reach
        of the fine passes.
    max_shift : float
        Corners moving farther than this from the input fail (px).
    min_contrast : float
        The quad's median dark-to-bright step across its edges (grey levels) below which
        it fails.
    min_side_step : float
        Each side's mean profile must step by at least this fraction of the contrast.
    max_end_slope : float
        A side's mean profile must be flatter at its two ends than this fraction of its
        steepest slope: the step lies within the profile.
    max_profile_residual : float
        RMS of the profiles about their side's mean profile at most this fraction of
        the contrast.
    max_line_residual : float
        RMS distance of the edge points from their side's line at most this (px).

    Returns
    -------
    CornerRefinement
        Refined corners (input corners where a quad fails) and the figures of the checks.

    """
    c_in = np.ascontiguousarray(np.asarray(corners, dtype=float).reshape(-1, 4, 2))
    # the pull-in pass only has to bring the corners within reach (half the profiles);
    # the checks are on the last (fine) pass's profiles (kernels.quad_checks): the
    # first failed one names the outcome, in _REFINE_OUTCOMES' order
    out, failed, contrast, dark, bright, prof_res, line_res, last_move = _kernels.refine(
        np.ascontiguousarray(img), c_in, float(pull_in), int(passes), float(half_width),
        float(step), float(end_margin), int(samples), float(min_contrast),
        float(min_side_step), float(max_end_slope), float(max_profile_residual),
        float(max_line_residual), float(max_shift))
    status = [_REFINE_OUTCOMES[f] for f in failed]
    return CornerRefinement(out, status, contrast, dark, bright, prof_res, line_res,
                            last_move)


def refine_corners(img: np.ndarray, corners: np.ndarray, passes: int = 2,
                   half_width: float = 1.75, step: float = 0.25,
                   end_margin: float = 1.5, samples: int = 12, **checks):
    """
    Refine markers' corners by line fits to subpixel edge points (see refine_quads).

    Parameters
    ----------
    img : (H, W) uint8 or float
        The grey image.
    corners : (4, 2) or (M, 4, 2)
        Initial corners (within about a pixel), in order around each quad.
    passes, half_width, step, end_margin, samples, **checks
        As refine_quads.

    Returns
    -------
    corners : like the input, refined (a quad whose refinement fails keeps its input)
    ok : (M,) bool, or a bool for one quad: the refinement passed its checks

    """
    c_in = np.asarray(corners, dtype=float)
    r = refine_quads(img, c_in.reshape(-1, 4, 2), passes, half_width, step, end_margin,
                     samples, **checks)
    if c_in.ndim == 2:
        return r.corners[0], bool(r.ok[0])
    return r.corners, r.ok


class MarkerDetector:
    """
    Detect and track ArUco markers in 8-bit grey images.

    Parameters
    ----------
    dictionary : str
        Name of a cv2.aruco predefined dictionary (``DICT_4X4_50``, ``DICT_6X6_250``,
        ...); an unknown name raises ValueError listing the valid ones.
    ids : iterable of int, optional
        The ids that belong to the robot; others are rejected and counted. None: every
        id of the dictionary.
    refine : bool
        Subpixel edge refinement (else ArUco's corners as they are).
    second_pass : bool
        Search again, with adaptive-threshold windows of 7 and 17 px, for markers that
        OpenCV's default windows missed.
    min_side : float
        Quads with a shorter side are rejected (px).
    track_pull_in : float
        Half-width of track()'s wide first profiles (px): how far off a predicted
        corner may be.
    max_bit_errors : int
        Cells (border included) that may read wrong in track()'s id check.

    """

    def __init__(self, dictionary: str = 'DICT_4X4_50', ids: Optional[Iterable[int]] = None,
                 refine: bool = True, second_pass: bool = True, min_side: float = 6.0,
                 track_pull_in: float = 4.0, max_bit_errors: int = 1) -> None:
        self.dictionary_name = str(dictionary)
        self.dictionary = aruco_dictionary(self.dictionary_name)
        n_ids = int(self.dictionary.bytesList.shape[0])
        if ids is None:
            self.ids = frozenset(range(n_ids))
        else:
            self.ids = frozenset(int(i) for i in ids)
            bad = sorted(i for i in self.ids if not 0 <= i < n_ids)
            if bad:
                raise ValueError(f'ids {bad} are not in {self.dictionary_name} '
                                 f'(ids 0..{n_ids - 1})')
        self.refine = bool(refine)
        self.min_side = float(min_side)
        self.track_pull_in = float(track_pull_in)
        self.max_bit_errors = int(max_bit_errors)
        self.cells = int(self.dictionary.markerSize) + 2          # with the black border
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
        self._detectors = [cv2.aruco.ArucoDetector(self.dictionary, params)]
        if second_pass:
            extra = cv2.aruco.DetectorParameters()
            extra.adaptiveThreshWinSizeMin = 7
            extra.adaptiveThreshWinSizeMax = 17
            extra.adaptiveThreshWinSizeStep = 10
            extra.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
            self._detectors.append(cv2.aruco.ArucoDetector(self.dictionary, extra))
        self._bits: Dict[int, np.ndarray] = {}
        # the stacked cells of the id lists track() was given: a camera's list changes
        # only when a marker comes or goes, and stacking them costs a tenth of the
        # compiled tracking of four markers
        self._stacked_bits: Dict[Tuple[int, ...], np.ndarray] = {}
        # cell centres of the marker in the unit square, row by row: (cells^2, 2)
        g = (np.arange(self.cells) + 0.5) / self.cells
        gx, gy = np.meshgrid(g, g)
        self._cell_uv = np.stack([gx.ravel(), gy.ravel()], axis=1)

    @staticmethod
    def _image_ok(img) -> bool:
        return isinstance(img, np.ndarray) and img.ndim == 2 and img.dtype == np.uint8 \
            and img.shape[0] >= 2 and img.shape[1] >= 2

    def _expected_bits(self, marker_id: int) -> np.ndarray:
        """Return the id's cells (border included) as a flat bool array (white = True)."""
        bits = self._bits.get(marker_id)
        if bits is None:
            img = cv2.aruco.generateImageMarker(self.dictionary, marker_id, self.cells,
                                                borderBits=1)
            bits = img.ravel() > 127
            self._bits[marker_id] = bits
        return bits

    def detect(self, img: np.ndarray) -> Detection:
        """
        Search the whole image for the robot's markers.

        Parameters
        ----------
        img : (H, W) uint8
            The grey image.

        Returns
        -------
        Detection
            ``corners`` refined where the refinement passed its checks (``refined``),
            ArUco's corners elsewhere.

        """
        if not self._image_ok(img):
            return Detection({}, {}, status=DetectionStatus.BAD_IMAGE)
        h, w = img.shape
        rejected: Dict[str, int] = {}

        def reject(why: str, n: int = 1) -> None:
            rejected[why] = rejected.get(why, 0) + n

        raw_corners: Dict[int, np.ndarray] = {}
        seen = set()
        for detector in self._detectors:
            corners, ids, _ = detector.detectMarkers(img)
            if ids is None:
                continue
            by_id: Dict[int, list] = {}
            for c, i in zip(corners, ids.reshape(-1)):
                i = int(i)
                if i in seen:               # found by an earlier pass: that one counts
                    continue
                if i not in self.ids:
                    reject('unknown id')
                    continue
                by_id.setdefault(i, []).append(c.reshape(4, 2).astype(float))
            for i, cs in by_id.items():
                seen.add(i)
                if len(cs) > 1:
                    reject('duplicate id', len(cs))
                    continue
                why = _quad_ok(cs[0], w, h, self.min_side)
                if why is not None:
                    reject(why)
                    continue
                raw_corners[i] = cs[0]
        corners = dict(raw_corners)
        refined = dict.fromkeys(raw_corners, False)
        if self.refine and raw_corners:
            ids = sorted(raw_corners)
            r = refine_quads(img, np.stack([raw_corners[i] for i in ids]))
            for k, i in enumerate(ids):
                corners[i] = r.corners[k]
                refined[i] = r.status[k] is RefineStatus.OK
        status = DetectionStatus.OK if corners else DetectionStatus.NO_MARKERS
        return Detection(corners, raw_corners, refined, (), rejected, True, status)

    def _bits_of(self, marker_ids: Sequence[int]) -> np.ndarray:
        """Return the ids' cells stacked, (M, cells^2) bool (cached per id list)."""
        key = tuple(marker_ids)
        bits = self._stacked_bits.get(key)
        if bits is None:
            if len(self._stacked_bits) >= 256:       # bounded: id lists seen long ago go
                self._stacked_bits.clear()
            bits = np.stack([self._expected_bits(i) for i in key])
            self._stacked_bits[key] = bits
        return bits

    def read_errors(self, img: np.ndarray, marker_ids: Iterable[int], corners: np.ndarray,
                    dark: np.ndarray, bright: np.ndarray) -> np.ndarray:
        """
        Count, for each of M markers, the cells that do not read as its id.

        Parameters
        ----------
        img : (H, W) uint8
            The grey image.
        marker_ids : M ints
            The ids the cells should read as.
        corners : (M, 4, 2)
            The markers' corners (OpenCV's order: each marker image's top-left first).
        dark, bright : (M,)
            Grey levels of each marker's black and white; cells are read against their
            midpoint.

        Returns
        -------
        (M,) int
            Cells, of the (n + 2)^2 with the border, that read the other colour.

        """
        marker_ids = list(marker_ids)
        corners = np.ascontiguousarray(corners, dtype=float).reshape(-1, 4, 2)
        mid = 0.5 * (np.asarray(dark, float) + np.asarray(bright, float))
        return _kernels.read_errors(np.ascontiguousarray(img), corners, self._cell_uv,
                                    np.ascontiguousarray(mid), self._bits_of(marker_ids))

    def track(self, img: np.ndarray, predicted: Mapping[int, np.ndarray],
              held: Optional[Iterable[int]] = None) -> Detection:
        """
        Confirm and refine predicted markers without an ArUco search.

        Parameters
        ----------
        img : (H, W) uint8
            The grey image.
        predicted : mapping id -> (4, 2)
            Predicted corners of each marker (OpenCV's order), within about
            ``track_pull_in`` / 2 px.
        held : iterable of int, optional
            The markers held in the camera's last image (None: all), whose
            predictions are close: refined by the fine passes first, and tried again
            with the wide first pass where those fail. The others start with the
            wide pass.

        Returns
        -------
        Detection
            ``corners`` of the confirmed markers (refined, passed the refinement's checks
            and read as their ids), ``raw_corners`` their predictions, ``lost`` the ids
            not confirmed (the reasons counted in ``rejected``); ``full_frame`` False.

        """
        if not self._image_ok(img):
            return Detection({}, {}, full_frame=False, status=DetectionStatus.BAD_IMAGE)
        rejected: Dict[str, int] = {}
        lost: List[int] = []
        ids, quads = [], []
        for i, c in predicted.items():
            i = int(i)
            c = np.asarray(c, dtype=float)
            if i not in self.ids:
                rejected['unknown id'] = rejected.get('unknown id', 0) + 1
            elif c.size != 8:
                why = LOST_PREFIX + 'malformed quad'
                rejected[why] = rejected.get(why, 0) + 1
                lost.append(i)
            else:
                ids.append(i)
                quads.append(c.reshape(4, 2))
        corners: Dict[int, np.ndarray] = {}
        raw: Dict[int, np.ndarray] = {}
        refined: Dict[int, bool] = {}
        if quads:
            # a held marker's refinement starts with the fine passes (its prediction
            # is within a few tenths of a pixel, mostly); one that fails them, or
            # that they have not settled, is tried again with the wide first pass
            # (within track_pull_in / 2), with which the others start. Starting wide
            # moved good predictions by 0.7 px for the fine passes to bring back, and
            # confirmed fewer markers. One compiled call per image.
            quads_in = np.stack(quads)
            if held is None:
                near = np.ones(len(ids), bool)
            else:
                held = set(held)
                near = np.array([i in held for i in ids], bool)
            d = _REFINE_DEFAULTS
            out, codes = _kernels.track_quads(
                np.ascontiguousarray(img), quads_in, near, self._bits_of(ids), self._cell_uv,
                self.min_side, self.track_pull_in, d['half_width'], d['step'],
                d['end_margin'], d['samples'], d['min_contrast'], d['min_side_step'],
                d['max_end_slope'], d['max_profile_residual'], d['max_line_residual'],
                TRACK_SETTLED_PX, self.max_bit_errors)
            rows = list(out)
            for k, (i, code) in enumerate(zip(ids, codes.tolist())):
                if code == 0:
                    corners[i] = rows[k]
                    raw[i] = quads[k]
                    refined[i] = True
                    continue
                why = _TRACK_OUTCOMES[code]
                rejected[LOST_PREFIX + why] = rejected.get(LOST_PREFIX + why, 0) + 1
                lost.append(i)
        if not corners:
            status = DetectionStatus.NO_MARKERS
        elif lost:
            status = DetectionStatus.SOME_LOST
        else:
            status = DetectionStatus.OK
        return Detection(corners, raw, refined, tuple(lost), rejected, False, status)


_REFINE_DEFAULTS = {name: p.default
                    for name, p in inspect.signature(refine_quads).parameters.items()
                    if p.default is not inspect.Parameter.empty}
"""refine_quads' defaults, which track() refines with too."""
_TRACK_OUTCOMES = _QUAD_PROBLEMS[:5] + tuple(s.value for s in _REFINE_OUTCOMES[1:]) + (
    'cells do not read as the id',)
"""Why kernels.track_quads lost a quad, by its outcome code."""

TRACK_SETTLED_PX = 0.05
"""A tracked quad whose last fine pass moved a corner farther (px) has not settled: its
prediction was too far off for the fine profiles alone. From good predictions, 1 % of
the quads the fine passes confirm move more (bench_vision's motion at 955 Hz)."""

UNREFINED_SIGMA = 1.0
"""Corner noise (px) of a marker whose refinement failed: ArUco's own corners (their
error against the true corners is about 0.7 px median on the simulator's images, above
1 px for markers under 14 px), for weighting them in a fit."""


def corner_sigmas(detection: Detection, refined_sigma: float,
                  unrefined_sigma: float = UNREFINED_SIGMA) -> Dict[int, float]:
    """Return id -> corner noise (px) of a detection: refined or ArUco's own corners."""
    return {m: refined_sigma if detection.refined.get(m, False) else unrefined_sigma
            for m in detection.corners}
