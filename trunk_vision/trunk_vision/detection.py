"""
Fiducial detection with subpixel edge refinement; ROS-free (OpenCV, numpy).

``cv2.aruco.ArucoDetector`` (DICT_4X4_50, one adaptive-threshold pass, no OpenCV
corner refinement) finds the markers; ids 1..N map to sections, unknown ids,
duplicates and malformed quads (not convex, too small, off the image) are rejected.
In tracking mode the detector runs on a window around the last frame's plates and
falls back to the full frame when a plate is missing.

Corner refinement (as AprilTag's edge refinement): along each of the four sides of
the quad, intensity profiles are sampled across the edge (bilinear, cv2.remap); each profile
gives a subpixel edge point (the centroid of the intensity step's derivative); a
line is fitted to each side's points (total least squares); the corners are the
intersections of adjacent lines. Two passes.
"""

from dataclasses import dataclass, field
import enum
from typing import Dict, Optional, Tuple

import cv2
import numpy as np


class DetectionStatus(enum.Enum):
    """Outcome of detecting one image."""

    OK = 'ok'
    NO_MARKERS = 'no markers found'
    BAD_IMAGE = 'image is not a 2-D uint8 array'


@dataclass
class Detection:
    """Markers of one image."""

    corners: Dict[int, np.ndarray]
    """Section -> (4, 2) refined corners (px), OpenCV's order."""
    raw_corners: Dict[int, np.ndarray]
    """Section -> (4, 2) corners as ArUco returned them."""
    rejected: Dict[str, int] = field(default_factory=dict)
    """Reason -> count of refused candidates."""
    full_frame: bool = True
    status: DetectionStatus = DetectionStatus.OK


def _quad_ok(c: np.ndarray, width: int, height: int, min_side: float) -> Optional[str]:
    """Return why a quad is malformed, or None."""
    if c.shape != (4, 2) or not np.all(np.isfinite(c)):
        return 'malformed quad'
    sides = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    if sides.min() < min_side:
        return 'quad too small'
    e1 = np.roll(c, -1, axis=0) - c
    e2 = np.roll(e1, -1, axis=0)
    cross = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    if not (np.all(cross > 0) or np.all(cross < 0)):
        return 'quad not convex'
    if c[:, 0].min() < 0 or c[:, 1].min() < 0 or c[:, 0].max() > width - 1 or \
            c[:, 1].max() > height - 1:
        return 'quad off the image'
    return None


def refine_corners(img: np.ndarray, corners: np.ndarray, passes: int = 2,
                   half_width: float = 1.75, step: float = 0.25,
                   end_margin: float = 1.5, samples: int = 12) -> Tuple[np.ndarray, np.ndarray]:
    """
    Refine markers' corners by line fits to subpixel edge points (all at once).

    Parameters
    ----------
    img : (H, W) uint8 or float
        The grey image.
    corners : (4, 2) or (M, 4, 2)
        Initial corners (within about a pixel), in order around each quad.
    passes : int
        Sample-fit-intersect passes.
    half_width : float
        Profiles span +- this across the edge (px).
    step : float
        Profile sample spacing (px).
    end_margin : float
        Samples keep this far from the corners (px).
    samples : int
        Profiles per side.

    Returns
    -------
    corners : like the input, refined (a quad whose refinement fails keeps its input)
    ok : (M,) bool, or a bool for one quad

    """
    f = img if img.dtype == np.float32 else img.astype(np.float32)
    c_in = np.asarray(corners, dtype=float)
    single = c_in.ndim == 2
    c = c_in.reshape(-1, 4, 2).copy()
    ok = np.ones(c.shape[0], bool)
    offsets = np.arange(-half_width, half_width + 1e-9, step)
    mid = 0.5 * (offsets[1:] + offsets[:-1])
    u = np.linspace(0.0, 1.0, samples)
    for _ in range(passes):
        a = c
        b = np.roll(c, -1, axis=1)
        d = b - a                                                   # (M, 4, 2)
        length = np.linalg.norm(d, axis=2)                          # (M, 4)
        ok &= np.all(length > 2 * end_margin + 2, axis=1)
        t = d / np.maximum(length, 1e-9)[..., None]
        nrm = np.stack([-t[..., 1], t[..., 0]], axis=-1)
        centre = c.mean(axis=1, keepdims=True)
        flip = np.einsum('msk,msk->ms', centre - a, nrm) > 0       # point outwards
        nrm[flip] *= -1.0
        sl = end_margin + u[None, None, :] * (length[..., None] - 2 * end_margin)
        base = a[:, :, None, :] + sl[..., None] * t[:, :, None, :]     # (M, 4, k, 2)
        pts = base[:, :, :, None, :] + offsets[None, None, None, :, None] * \
            nrm[:, :, None, None, :]                                    # (M, 4, k, m, 2)
        shape = pts.shape[:-1]
        mx = np.ascontiguousarray(pts[..., 0].reshape(-1, shape[-1]), dtype=np.float32)
        my = np.ascontiguousarray(pts[..., 1].reshape(-1, shape[-1]), dtype=np.float32)
        prof = cv2.remap(f, mx, my, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE).reshape(shape)
        der = np.diff(prof, axis=-1)
        wgt = np.clip(der, 0.0, None)
        tot = wgt.sum(axis=-1)                                       # (M, 4, k)
        good = tot > 5.0
        off = (wgt * mid).sum(axis=-1) / np.maximum(tot, 1e-9)
        edge = base + off[..., None] * nrm[:, :, None, :]               # (M, 4, k, 2)
        w = np.where(good, tot, 0.0)
        ok &= np.all(good.sum(axis=2) >= 3, axis=1)
        wsum = np.maximum(w.sum(axis=2), 1e-9)
        mu = (edge * w[..., None]).sum(axis=2) / wsum[..., None]       # (M, 4, 2)
        e = edge - mu[:, :, None, :]
        sxx = (w * e[..., 0] ** 2).sum(axis=2)
        syy = (w * e[..., 1] ** 2).sum(axis=2)
        sxy = (w * e[..., 0] * e[..., 1]).sum(axis=2)
        # direction of the fitted line: major axis of the 2x2 scatter
        ang = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
        n_line = np.stack([-np.sin(ang), np.cos(ang)], axis=-1)         # (M, 4, 2)
        dist = np.einsum('msk,msk->ms', n_line, mu)
        n1, d1 = np.roll(n_line, 1, axis=1), np.roll(dist, 1, axis=1)   # side ending at i
        n2, d2 = n_line, dist                                           # side starting at i
        det = n1[..., 0] * n2[..., 1] - n1[..., 1] * n2[..., 0]
        ok &= np.all(np.abs(det) > 1e-6, axis=1)
        det = np.where(np.abs(det) > 1e-6, det, 1.0)
        x = (d1 * n2[..., 1] - n1[..., 1] * d2) / det
        y = (n1[..., 0] * d2 - d1 * n2[..., 0]) / det
        new = np.stack([x, y], axis=-1)
        ok &= np.all(np.abs(new - c) <= 3.0, axis=(1, 2))
        c = np.where(ok[:, None, None], new, c)
    c = np.where(ok[:, None, None], c, c_in.reshape(-1, 4, 2))
    if single:
        return c[0], bool(ok[0])
    return c, ok


class MarkerDetector:
    """
    Detect the plates' ArUco markers in 8-bit grey images.

    Parameters
    ----------
    n_sections : int
        Marker ids 1..n_sections are plates; others are rejected.
    refine : bool
        Subpixel edge refinement (else ArUco's corners as they are).
    tracking : bool
        Search windows around the last frame's plates, full-frame fallback.
    window_margin : int
        Margin around the last plates' bounding box (px).
    min_side : float
        Quads with a shorter side are rejected (px).

    """

    def __init__(self, n_sections: int, refine: bool = True, tracking: bool = True,
                 window_margin: int = 12, min_side: float = 6.0) -> None:
        self.n_sections = int(n_sections)
        self.refine = bool(refine)
        self.tracking = bool(tracking)
        self.window_margin = int(window_margin)
        self.min_side = float(min_side)
        params = cv2.aruco.DetectorParameters()
        params.adaptiveThreshWinSizeMin = 7
        params.adaptiveThreshWinSizeMax = 7
        params.adaptiveThreshWinSizeStep = 10
        params.minMarkerPerimeterRate = 0.05
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
        self.detector = cv2.aruco.ArucoDetector(dictionary, params)
        self.last: Dict[int, np.ndarray] = {}

    def reset(self) -> None:
        """Forget the tracked plates."""
        self.last = {}

    def _detect_raw(self, img: np.ndarray, x0: int = 0, y0: int = 0):
        corners, ids, _ = self.detector.detectMarkers(img)
        out = []
        if ids is None:
            return out
        for c, i in zip(corners, ids.reshape(-1)):
            out.append((int(i), c.reshape(4, 2).astype(float) + [x0, y0]))
        return out

    def detect(self, img: np.ndarray) -> Detection:
        """Return the plates' corners in one image (see Detection)."""
        if not isinstance(img, np.ndarray) or img.ndim != 2 or img.dtype != np.uint8 or \
                img.size == 0:
            return Detection({}, {}, {}, True, DetectionStatus.BAD_IMAGE)
        h, w = img.shape
        raw = None
        full = True
        # Windowed search only while every plate is tracked: a plate lost once (noise,
        # a passing occlusion) would otherwise never be looked for again outside the
        # window of the others.
        if self.tracking and len(self.last) == self.n_sections:
            pts = np.concatenate(list(self.last.values()))
            xa = max(int(pts[:, 0].min()) - self.window_margin, 0)
            ya = max(int(pts[:, 1].min()) - self.window_margin, 0)
            xb = min(int(pts[:, 0].max()) + self.window_margin + 1, w)
            yb = min(int(pts[:, 1].max()) + self.window_margin + 1, h)
            if xb - xa > 16 and yb - ya > 16 and (xb - xa) * (yb - ya) < 0.8 * w * h:
                raw = self._detect_raw(np.ascontiguousarray(img[ya:yb, xa:xb]), xa, ya)
                ids = {i for i, _ in raw}
                if not set(self.last).issubset(ids):
                    raw = None
                else:
                    full = False
        if raw is None:
            raw = self._detect_raw(img)
        rejected: Dict[str, int] = {}
        by_id: Dict[int, list] = {}
        for i, c in raw:
            if not 1 <= i <= self.n_sections:
                rejected['unknown id'] = rejected.get('unknown id', 0) + 1
                continue
            by_id.setdefault(i, []).append(c)
        corners, raw_corners = {}, {}
        for i, cs in by_id.items():
            if len(cs) > 1:
                rejected['duplicate id'] = rejected.get('duplicate id', 0) + len(cs)
                continue
            c = cs[0]
            why = _quad_ok(c, w, h, self.min_side)
            if why is not None:
                rejected[why] = rejected.get(why, 0) + 1
                continue
            raw_corners[i] = c
        if self.refine and raw_corners:
            ids = list(raw_corners)
            refined, _ = refine_corners(img, np.stack([raw_corners[i] for i in ids]))
            corners = {i: refined[k] for k, i in enumerate(ids)}
        else:
            corners = dict(raw_corners)
        self.last = dict(corners)
        status = DetectionStatus.OK if corners else DetectionStatus.NO_MARKERS
        return Detection(corners, raw_corners, rejected, full, status)
