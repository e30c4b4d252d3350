"""
The simulated fixed camera: projects the trunk and renders 8-bit grayscale images.

ROS-free (numpy and OpenCV only). The camera is a pinhole with intrinsics ``K`` (skew
allowed, paper [17]) and optional plumb_bob distortion ``(k1, k2, p1, p2, k3)``; it
sits at ``R0, x0`` (``m = R0 X + x0``, X in ``trunk_base``). An image shows, on a plain
background, the trunk's body as a shaded tube along the backbone, obstacle spheres, and
at the end of each section s a white plate carrying the ArUco ``DICT_4X4_50`` marker
id s, warped in perspective onto its projected quad. The marker square (its black
border's outer corners) has side ``marker_size``, centred at ``marker_offset`` in the
section's end frame (trunk_kinematics.marker_corners_local); a quiet white border of
``quiet_zone`` marker cells surrounds it on the plate. Nearer things are painted over
farther ones (painter's order by depth); plates facing away are not drawn.

With distortion the scene is rendered in the ideal (undistorted) pinhole image and
then remapped through precomputed maps, so the geometry of the distorted image is
``project()``'s. Effects, applied in this order after the geometry: brightness (a
gain), Gaussian blur (sigma in px), Gaussian pixel noise (sigma in grey levels, drawn
from a bank precomputed from the seeded generator, offset at random each frame). The
same seed gives the same images, bit for bit.
"""

from dataclasses import dataclass
import enum
from typing import Dict, Optional, Sequence, Tuple

import cv2
import numpy as np
from trunk_kinematics import marker_corners_local, TrunkModel

ARUCO_DICTIONARY = cv2.aruco.DICT_4X4_50
MARKER_CELLS = 6
"""Cells along a 4x4 marker's side, its one-cell black border included."""

_SHIFT = 4
_SCALE = float(1 << _SHIFT)
_NEAR = 1e-3  # m: points nearer the camera plane than this are not drawn
_TUBE, _TUBE_LIGHT = 105, 150
_SPHERE, _SPHERE_LIGHT = 80, 120
_LABEL_TUBE, _LABEL_SPHERE = 255, 254


class PlateView(enum.Enum):
    """How the camera sees one plate."""

    SEEN = 'facing the camera, inside the image, not covered'
    HIDDEN = 'facing the camera, inside the image, partly covered by nearer things'
    OUTSIDE = 'facing the camera, plate not wholly inside the image'
    FACING_AWAY = 'facing away from the camera (not drawn)'
    OBLIQUE = 'facing the camera too obliquely to be read (drawn)'
    TOO_SMALL = 'facing the camera, but its marker too small in the image to be read (drawn)'
    BEHIND = 'behind the camera'


@dataclass
class RenderResult:
    """
    One rendered frame and its ground truth.

    Attributes
    ----------
    image : (height, width) uint8
    corners : dict section (1..N) -> (4, 2) float
        True pixel corners of each plate's marker square in the image (distortion
        applied), OpenCV's order (top-left, top-right, bottom-right, bottom-left of
        the marker), for every section whether seen or not.
    visible : dict section -> bool
        The marker faces the camera no more obliquely than the camera's
        ``min_facing_cos`` (cosine between the plate's normal and the line of sight)
        and its plate (quiet border included) lies wholly inside the image, at least
        ``border_margin`` px from its edges.
    unhidden : dict section -> bool
        No nearer tube, plate or obstacle covers the marker square or the inner
        ``occlusion_margin`` (default half) of its quiet border (False where not
        ``visible``).
    view : dict section -> PlateView

    """

    image: np.ndarray
    corners: Dict[int, np.ndarray]
    visible: Dict[int, bool]
    unhidden: Dict[int, bool]
    view: Dict[int, PlateView]

    def seen(self) -> Dict[int, bool]:
        """Return, per section, whether its marker is visible and unhidden."""
        return {s: self.visible[s] and self.unhidden[s] for s in self.visible}


def marker_pattern(marker_id: int, cell_px: int, quiet_zone: float = 1.0,
                   black: int = 20, white: int = 235) -> Tuple[np.ndarray, float]:
    """
    Return the plate image of one ArUco DICT_4X4_50 marker and its border width.

    Returns
    -------
    plate : (T, T) uint8
        The marker (side ``6 * cell_px`` px) on a white border ``b`` px wide,
        T = 6 * cell_px + 2 b.
    b : float
        Border width (px); the marker square spans [b - 0.5, b + 6 cell_px - 0.5] in
        pixel-centre coordinates.

    """
    dictionary = cv2.aruco.getPredefinedDictionary(ARUCO_DICTIONARY)
    side = MARKER_CELLS * int(cell_px)
    marker = cv2.aruco.generateImageMarker(dictionary, int(marker_id), side, borderBits=1)
    b = int(round(quiet_zone * cell_px))
    plate = np.full((side + 2 * b, side + 2 * b), white, np.uint8)
    plate[b:b + side, b:b + side] = np.where(marker > 127, white, black).astype(np.uint8)
    return plate, float(b)


def _paint_order(depths, extents, pads, planes) -> list:
    """
    Return the indices of the items in painting order (farthest first).

    Depth (descending) decides, except where a plate's plane separates two things:
    whatever lies wholly on the camera's side of a drawn plate is painted after it,
    whatever lies wholly behind it before it (exact for the tube sections that end
    or start at the plate). The other items go in depth order; each plate, nearest
    last, is inserted at its depth's place moved just enough to meet its plane's
    constraints (and those of the plates already placed); where they contradict
    each other, depth decides.

    Parameters
    ----------
    depths : list of float, (n,)
        Depth of each item (m, camera z).
    extents : (n, 4, 3)
        Points bounding each item (camera frame).
    pads : (n,)
        Margin around each item's points (m): a sphere's radius.
    planes : list of (item index, normal (3,), point (3,))
        The drawn plates' planes, normals towards the camera.

    """
    n = len(depths)
    order = sorted(range(n), key=lambda k: -depths[k])
    if not planes:
        return order
    idx = [p[0] for p in planes]
    normals = np.array([p[1] for p in planes])
    offsets = np.einsum('pc,pc->p', normals, np.array([p[2] for p in planes]))
    d = (extents.reshape(-1, 3) @ normals.T - offsets).reshape(n, 4, -1)   # (n, 4, P)
    a, b, c, e = d[:, 0], d[:, 1], d[:, 2], d[:, 3]
    pad = pads[:, None]
    front_np = np.minimum(np.minimum(a, b), np.minimum(c, e)) - pad >= -1e-9
    behind_np = (np.maximum(np.maximum(a, b), np.maximum(c, e)) + pad <= 1e-9) & ~front_np
    front, behind = front_np.T.tolist(), behind_np.T.tolist()
    plates = set(idx)
    result = [k for k in order if k not in plates]
    inserted = []  # (row, item) of the plates placed so far
    for row, item in sorted(enumerate(idx), key=lambda x: -depths[x[1]]):
        lo, hi = 0, len(result)
        f_row, b_row = front[row], behind[row]
        for pos, k in enumerate(result):
            if b_row[k]:
                lo = pos + 1          # k lies behind this plate: paint it first
            elif f_row[k] and hi == len(result):
                hi = pos              # k lies in front: paint it after
        for other_row, other in inserted:
            pos = result.index(other)
            if front[other_row][item]:
                lo = max(lo, pos + 1)
            elif behind[other_row][item]:
                hi = min(hi, pos)
        at = next((pos for pos, k in enumerate(result) if depths[k] < depths[item]),
                  len(result))
        if lo <= hi:
            at = min(max(at, lo), hi)
        result.insert(at, item)       # (contradictory constraints: depth decides)
        inserted.append((row, item))
    return result


class TrunkCamera:
    """
    A fixed camera that renders the trunk and projects points of ``trunk_base``.

    Parameters
    ----------
    model : TrunkModel
    K : (3, 3)
        Intrinsics (px), upper triangular, skew ``K[0, 1]`` allowed.
    width, height : int
        Image size (px).
    R0 : (3, 3), x0 : (3,)
        Base -> camera optical frame: m = R0 X + x0.
    marker_size : float
        Side of the marker square (m).
    marker_offset : (2,)
        Marker centre (o_x, o_y) in the section end frame (m).
    distortion : (5,), optional
        plumb_bob k1, k2, p1, p2, k3; None or zeros for none.
    body_radius : float
        Tube radius (m).
    noise_sigma : float
        Gaussian pixel noise (grey levels); 0 for none.
    blur : float
        Gaussian blur sigma (px); 0 for none.
    brightness : float
        Gain on the scene's grey levels (1 nominal).
    seed : int, optional
        Seed of the noise generator.
    points_per_section : int
        Tube segments per section.
    quiet_zone : float
        White border around each marker on its plate, in marker cells.
    occlusion_margin : float
        Share of the quiet border that must be uncovered, besides the marker square,
        for a plate to count as unhidden (0: the marker square only).
    background : int
        Background grey level.
    min_facing_cos : float
        A plate seen more obliquely (cosine of the angle between its normal and the
        line of sight below this) is drawn but not reported visible.
    border_margin : float
        A plate nearer the image edge than this (px) is not reported visible.
    min_marker_px : float
        A marker whose shortest side in the image is below this (px) is drawn but not
        reported visible: a 4x4 ArUco pattern (6 cells across with its black border)
        below about 14 px, 2.3 px a cell, is not read reliably.

    """

    def __init__(self, model: TrunkModel, K, width: int, height: int, R0, x0,
                 marker_size: float, marker_offset=(0.0, 0.0), *,
                 distortion=None, body_radius: float = 0.03, noise_sigma: float = 0.0,
                 blur: float = 0.0, brightness: float = 1.0, seed: Optional[int] = None,
                 points_per_section: int = 5, quiet_zone: float = 1.0,
                 occlusion_margin: float = 0.5,
                 background: int = 60, min_facing_cos: float = 0.3,
                 border_margin: float = 3.0, min_marker_px: float = 14.0) -> None:
        self.model = model
        self.K = np.array(K, dtype=float).reshape(3, 3)
        if self.K[2, 2] != 1.0 or self.K[1, 0] != 0 or self.K[2, 0] != 0 or \
                self.K[2, 1] != 0 or self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            raise ValueError('K must be upper triangular with fx, fy > 0 and K[2, 2] = 1')
        self.width, self.height = int(width), int(height)
        if self.width <= 0 or self.height <= 0:
            raise ValueError('image size must be positive')
        self.R0 = np.array(R0, dtype=float).reshape(3, 3)
        self.x0 = np.array(x0, dtype=float).reshape(3)
        self.marker_size = float(marker_size)
        if not self.marker_size > 0:
            raise ValueError('marker_size must be positive')
        self.marker_offset = np.array(marker_offset, dtype=float).reshape(2)
        d = np.zeros(5) if distortion is None else np.array(distortion, dtype=float)
        if d.size != 5 or not np.all(np.isfinite(d)):
            raise ValueError('distortion must be 5 finite plumb_bob coefficients')
        self.distortion = d
        self.body_radius = float(body_radius)
        self.points_per_section = int(points_per_section)
        if self.points_per_section < 1:
            raise ValueError('points_per_section must be >= 1')
        self.quiet_zone = float(quiet_zone)
        self.background = int(background)
        self.min_facing_cos = float(min_facing_cos)
        self.border_margin = float(border_margin)
        self.min_marker_px = float(min_marker_px)
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        self.brightness = 1.0
        self.blur = 0.0
        self.noise_sigma = 0.0
        self._noise_bank = None
        self.set_effects(noise_sigma=noise_sigma, blur=blur, brightness=brightness)
        # plate geometry: marker corners and plate (border) corners in the end frame
        self.corners_local = marker_corners_local(self.marker_size, self.marker_offset)
        cell = self.marker_size / MARKER_CELLS
        grow = self.quiet_zone * cell
        c = self.marker_offset
        h = 0.5 * self.marker_size
        self._plate_local = self._square(c, h + grow)
        self.occlusion_margin = float(occlusion_margin)
        self._check_local = self._square(c, h + self.occlusion_margin * grow)
        self._centre_local = np.array([c[0], c[1], 0.0])
        self._plate_points = np.vstack([self.corners_local, self._plate_local,
                                        self._check_local, self._centre_local])
        # marker patterns, a mip level per cell size
        self._levels = (1, 2, 4, 8, 16, 32, 64)
        self._patterns = {}
        # backbone arc fractions
        self._frac = np.arange(1, self.points_per_section + 1) / self.points_per_section
        self._maps = self._distortion_maps() if np.any(self.distortion != 0) else None

    # -------------------------------------------------------------- construction
    @classmethod
    def from_config(cls, config, **options) -> 'TrunkCamera':
        """
        Build the camera a RobotConfig describes; ``options`` as the constructor's.

        ``scale`` (an option of this method only) multiplies the image size and the
        first two rows of K (the same camera at a finer resolution).
        """
        scale = float(options.pop('scale', 1.0))
        K = np.array(config.K, dtype=float)
        K[:2] *= scale
        options.setdefault('distortion', config.distortion)
        options.setdefault('body_radius', config.body_radius)
        return cls(config.model(), K, int(round(config.image_width * scale)),
                   int(round(config.image_height * scale)), config.R0, config.x0,
                   config.marker_size, config.marker_offset, **options)

    def set_effects(self, noise_sigma: Optional[float] = None, blur: Optional[float] = None,
                    brightness: Optional[float] = None) -> None:
        """Change the image effects (None keeps a value); redraws the noise bank."""
        if brightness is not None:
            if not (np.isfinite(brightness) and brightness >= 0):
                raise ValueError('brightness must be finite and >= 0')
            self.brightness = float(brightness)
        if blur is not None:
            if not (np.isfinite(blur) and blur >= 0):
                raise ValueError('blur must be finite and >= 0')
            self.blur = float(blur)
        if noise_sigma is not None:
            if not (np.isfinite(noise_sigma) and noise_sigma >= 0):
                raise ValueError('noise_sigma must be finite and >= 0')
            self.noise_sigma = float(noise_sigma)
            self._noise_bank = self._draw_noise_bank() if self.noise_sigma > 0 else None

    def _draw_noise_bank(self) -> np.ndarray:
        pad = 32
        frames = int(max(1, min(8, 4_000_000 // (self.width * self.height))))
        noise = self._rng.normal(0.0, self.noise_sigma,
                                 (frames, self.height + pad, self.width + pad))
        noise = np.rint(noise)
        up = np.clip(noise, 0, 255).astype(np.uint8)
        down = np.clip(-noise, 0, 255).astype(np.uint8)
        return up, down

    @staticmethod
    def _square(centre, half) -> np.ndarray:
        ox, oy = centre
        return np.array([[ox - half, oy + half, 0.0], [ox + half, oy + half, 0.0],
                         [ox + half, oy - half, 0.0], [ox - half, oy - half, 0.0]])

    def _pattern(self, section: int, side_px: float) -> Tuple[np.ndarray, float, int]:
        """Return the mip level of a plate pattern for a marker ``side_px`` px wide."""
        for cell in self._levels:
            if MARKER_CELLS * cell >= side_px or cell == self._levels[-1]:
                break
        key = (section, cell)
        if key not in self._patterns:
            self._patterns[key] = marker_pattern(section, cell, self.quiet_zone)
        plate, b = self._patterns[key]
        return plate, b, cell

    def _distortion_maps(self) -> Tuple[np.ndarray, np.ndarray]:
        """Return remap maps: for each distorted pixel, where it lies in the ideal image."""
        u, v = np.meshgrid(np.arange(self.width, dtype=float),
                           np.arange(self.height, dtype=float))
        pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
        xd = np.linalg.solve(self.K, pix)[:2].T.reshape(-1, 1, 2)
        criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        xu = cv2.undistortPoints(xd, np.eye(3), self.distortion, criteria=criteria)
        xu = xu.reshape(-1, 2)
        ideal = self.K[:2, :2] @ xu.T + self.K[:2, 2:3]
        mapx = ideal[0].reshape(self.height, self.width).astype(np.float32)
        mapy = ideal[1].reshape(self.height, self.width).astype(np.float32)
        return cv2.convertMaps(mapx, mapy, cv2.CV_16SC2)

    # -------------------------------------------------------------- geometry
    def to_camera(self, points) -> np.ndarray:
        """Return base-frame points (M, 3) in the camera frame, (M, 3)."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        return p @ self.R0.T + self.x0

    def _distort(self, xn: np.ndarray) -> np.ndarray:
        """Apply plumb_bob to normalised coordinates (M, 2)."""
        k1, k2, p1, p2, k3 = self.distortion
        x, y = xn[:, 0], xn[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def _pixels(self, xn: np.ndarray) -> np.ndarray:
        K = self.K
        u = K[0, 0] * xn[:, 0] + K[0, 1] * xn[:, 1] + K[0, 2]
        v = K[1, 1] * xn[:, 1] + K[1, 2]
        return np.stack([u, v], axis=1)

    def project_camera(self, points_camera, distort: bool = True) -> np.ndarray:
        """Return the pixels (M, 2) of camera-frame points (M, 3); z must be > 0."""
        m = np.asarray(points_camera, dtype=float).reshape(-1, 3)
        xn = m[:, :2] / m[:, 2:3]
        if distort and self._maps is not None:
            xn = self._distort(xn)
        return self._pixels(xn)

    def project(self, points) -> np.ndarray:
        """
        Return the pixel coordinates of base-frame points, distortion applied.

        Parameters
        ----------
        points : (M, 3)
            Points in ``trunk_base`` (m), in front of the camera.

        Returns
        -------
        (M, 2)
            (u, v) pixels, OpenCV's convention (pixel centres at integers).

        """
        return self.project_camera(self.to_camera(points))

    def plate_corners(self, q) -> Dict[int, np.ndarray]:
        """Return the true pixel corners of every marker, section -> (4, 2)."""
        frames = self.model.frames(q)
        return {s: self.project(self.corners_local @ frames[s, :3, :3].T + frames[s, :3, 3])
                for s in range(1, self.model.n_sections + 1)}

    def _backbone(self, frames: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Return backbone points (1 + N pps, 3) from frames (as model.backbone)."""
        lengths = self.model.section_lengths
        phi, kappa = q[0::2], q[1::2]
        arc = lengths[:, None] * self._frac[None, :]                   # (N, pps)
        theta = kappa[:, None] * arc
        half = 0.5 * theta
        f = -np.sin(half) * np.sinc(half / np.pi)
        g = np.sinc(theta / np.pi)
        local = np.stack([np.cos(phi)[:, None] * arc * f,
                          np.sin(phi)[:, None] * arc * f, arc * g], axis=2)
        R = frames[:-1, :3, :3]
        t = frames[:-1, :3, 3]
        pts = np.einsum('sij,spj->spi', R, local) + t[:, None, :]
        return np.vstack([frames[0, :3, 3][None], pts.reshape(-1, 3)])

    # -------------------------------------------------------------- rendering
    def render(self, q, obstacles: Sequence[Tuple[np.ndarray, float]] = ()) -> np.ndarray:
        """
        Render the image of configuration q.

        Parameters
        ----------
        q : (2N,)
            Joint vector phi1, kappa1, ...
        obstacles : sequence of (centre (3,), radius)
            Spheres in ``trunk_base`` (m).

        Returns
        -------
        (height, width) uint8

        """
        return self._render(q, obstacles, labels=False).image

    def render_frame(self, q, obstacles: Sequence[Tuple[np.ndarray, float]] = ()
                     ) -> RenderResult:
        """Render q and return the image with each plate's true corners and visibility."""
        return self._render(q, obstacles, labels=True)

    def _render(self, q, obstacles, labels: bool) -> RenderResult:
        q = self.model.check_q(q)
        n = self.model.n_sections
        frames = self.model.frames(q)
        R_cam = np.einsum('ij,sjk->sik', self.R0, frames[:, :3, :3])       # (N+1, 3, 3)
        t_cam = frames[:, :3, 3] @ self.R0.T + self.x0                      # (N+1, 3)
        img = np.full((self.height, self.width), self.background, np.uint8)
        lab = np.zeros((self.height, self.width), np.uint8) if labels else None
        items = []  # (depth, kind, payload)
        planes = []  # per drawn plate: (item index, normal, point), normal towards camera

        # tube segments: endpoints in 1/16 px and thickness, as Python ints at once
        back = self._backbone(frames, q) @ self.R0.T + self.x0
        z = back[:, 2]
        ok = z > _NEAR
        safe = np.where(ok, z, 1.0)
        ends = np.rint(self._pixels(back[:, :2] / safe[:, None]) * _SCALE).astype(np.int64)
        rad = self.K[0, 0] * self.body_radius / safe
        r_seg = 0.5 * (rad[1:] + rad[:-1])
        outer = np.maximum(1, np.rint(2.0 * r_seg)).astype(np.int64).tolist()
        inner = np.maximum(1, np.rint(0.9 * r_seg)).astype(np.int64).tolist()
        depth = (0.5 * (z[1:] + z[:-1])).tolist()
        ends = ends.tolist()
        seg = np.flatnonzero(ok[1:] & ok[:-1])
        for i in seg.tolist():
            items.append((depth[i], 0, (tuple(ends[i]), tuple(ends[i + 1]), outer[i],
                                        inner[i])))
        extent = [back[np.stack([seg, seg + 1, seg + 1, seg + 1], axis=1)]]
        pads = [np.zeros(seg.size)]

        # plates: marker, plate and check-region corners of all sections in one go
        R = R_cam[1:]
        t = t_cam[1:]
        local = self._plate_points                                           # (13, 3)
        pts = np.einsum('sij,pj->spi', R, local) + t[:, None, :]            # (N, 13, 3)
        pz = pts[..., 2]
        front = np.all(pz[:, 4:8] > _NEAR, axis=1)
        pz_safe = np.where(pz > _NEAR, pz, 1.0)
        xn = (pts[..., :2] / pz_safe[..., None]).reshape(-1, 2)
        ideal = self._pixels(xn).reshape(n, -1, 2)
        if self._maps is not None:
            marker_px = self._pixels(self._distort(xn)).reshape(n, -1, 2)[:, :4]
        else:
            marker_px = ideal[:, :4]
        centre = pts[:, 12]
        cos_view = -np.einsum('si,si->s', R[:, :, 2], centre) / np.linalg.norm(centre, axis=1)
        facing = cos_view > 0.0
        readable = cos_view >= self.min_facing_cos
        sides = np.linalg.norm(marker_px - np.roll(marker_px, 1, axis=1), axis=2).min(axis=1)
        large = sides >= self.min_marker_px
        if self._maps is not None:
            plate_px = self._pixels(self._distort(xn)).reshape(n, -1, 2)[:, 4:8]
        else:
            plate_px = ideal[:, 4:8]
        lo = np.array([self.border_margin, self.border_margin])
        hi = np.array([self.width - 1.0, self.height - 1.0]) - self.border_margin
        inside = np.all((plate_px >= lo) & (plate_px <= hi), axis=(1, 2))
        corners, view, check = {}, {}, {}
        for k in range(n):
            s = k + 1
            corners[s] = marker_px[k].copy()
            if not front[k]:
                view[s] = PlateView.BEHIND
            elif not facing[k]:
                view[s] = PlateView.FACING_AWAY
            else:
                if not readable[k]:
                    view[s] = PlateView.OBLIQUE
                elif not large[k]:
                    view[s] = PlateView.TOO_SMALL
                else:
                    view[s] = PlateView.SEEN if inside[k] else PlateView.OUTSIDE
                check[s] = ideal[k, 8:12]
                planes.append((len(items), R[k][:, 2], t[k]))
                items.append((float(centre[k, 2]), 1, (s, R[k], t[k], ideal[k, :4],
                                                       ideal[k, 4:8])))
                extent.append(pts[k, 4:8][None])
                pads.append(np.zeros(1))

        # obstacles
        for c, r in obstacles:
            mc = self.R0 @ np.asarray(c, dtype=float).reshape(3) + self.x0
            if mc[2] - float(r) > _NEAR:
                items.append((float(mc[2]), 2, (mc, float(r))))
                extent.append(np.broadcast_to(mc, (1, 4, 3)))
                pads.append(np.array([float(r)]))

        order = _paint_order([it[0] for it in items], np.concatenate(extent),
                             np.concatenate(pads), planes)
        for index in order:
            _, kind, payload = items[index]
            if kind == 0:
                a, b, thick, thin = payload
                cv2.line(img, a, b, _TUBE, thick, cv2.LINE_8, _SHIFT)
                cv2.line(img, a, b, _TUBE_LIGHT, thin, cv2.LINE_8, _SHIFT)
                if labels:
                    cv2.line(lab, a, b, _LABEL_TUBE, thick, cv2.LINE_8, _SHIFT)
            elif kind == 1:
                self._draw_plate(img, lab, *payload)
            else:
                self._draw_sphere(img, lab, *payload)

        unhidden = {}
        for s in range(1, n + 1):
            unhidden[s] = False
            if view[s] is PlateView.SEEN:
                unhidden[s] = self._uncovered(lab, check[s], s) if labels else True
                if not unhidden[s]:
                    view[s] = PlateView.HIDDEN
        img = self._effects(img)
        visible = {s: view[s] in (PlateView.SEEN, PlateView.HIDDEN) for s in range(1, n + 1)}
        return RenderResult(image=img, corners=corners, visible=visible, unhidden=unhidden,
                            view=view)

    def _draw_plate(self, img, lab, s, R, t, marker_px, plate_px) -> None:
        side = max(float(np.max(np.abs(marker_px[[1, 2, 3, 0]] - marker_px))), 1.0)
        pattern, b, cell = self._pattern(s, side)
        # texture px -> plate plane (x, y, 1) -> ideal image: H = K [r1 r2 t] A
        step = self.marker_size / (MARKER_CELLS * cell)
        x_tl = self.corners_local[0, 0] - (b - 0.5) * step
        y_tl = self.corners_local[0, 1] + (b - 0.5) * step
        A = np.array([[step, 0.0, x_tl], [0.0, -step, y_tl], [0.0, 0.0, 1.0]])
        P = np.column_stack([R[:, 0], R[:, 1], t])
        x0 = max(int(np.floor(plate_px[:, 0].min())) - 1, 0)
        y0 = max(int(np.floor(plate_px[:, 1].min())) - 1, 0)
        x1 = min(int(np.ceil(plate_px[:, 0].max())) + 2, self.width)
        y1 = min(int(np.ceil(plate_px[:, 1].max())) + 2, self.height)
        if x1 <= x0 or y1 <= y0:
            return
        K = self.K.copy()
        K[0, 2] -= x0
        K[1, 2] -= y0
        H = K @ P @ A
        roi = img[y0:y1, x0:x1]
        cv2.warpPerspective(pattern, H, (x1 - x0, y1 - y0), dst=roi,
                            flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)
        if lab is not None:
            quad = np.rint(plate_px * _SCALE).astype(np.int32)
            cv2.fillConvexPoly(lab, quad, s, cv2.LINE_8, _SHIFT)

    def _draw_sphere(self, img, lab, centre_cam, radius) -> None:
        uv = self._pixels(centre_cam[None, :2] / centre_cam[2])[0]
        r_px = self.K[0, 0] * radius / np.sqrt(max(
            centre_cam @ centre_cam - radius * radius, 1e-12))
        c = tuple(int(round(v * _SCALE)) for v in uv)
        r = int(round(r_px * _SCALE))
        cv2.circle(img, c, r, _SPHERE, -1, cv2.LINE_8, _SHIFT)
        hc = (c[0] - r // 4, c[1] - r // 4)
        cv2.circle(img, hc, r // 2, _SPHERE_LIGHT, -1, cv2.LINE_8, _SHIFT)
        if lab is not None:
            cv2.circle(lab, c, r, _LABEL_SPHERE, -1, cv2.LINE_8, _SHIFT)

    def _uncovered(self, lab, quad, s) -> bool:
        x0 = max(int(np.floor(quad[:, 0].min())) - 1, 0)
        y0 = max(int(np.floor(quad[:, 1].min())) - 1, 0)
        x1 = min(int(np.ceil(quad[:, 0].max())) + 2, self.width)
        y1 = min(int(np.ceil(quad[:, 1].max())) + 2, self.height)
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        local = np.rint((quad - [x0, y0]) * _SCALE).astype(np.int32)
        cv2.fillConvexPoly(mask, local, 1, cv2.LINE_8, _SHIFT)
        region = lab[y0:y1, x0:x1]
        return not np.any((mask > 0) & (region != s) & (region != 0))

    def _effects(self, img: np.ndarray) -> np.ndarray:
        if self._maps is not None:
            img = cv2.remap(img, self._maps[0], self._maps[1], cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=self.background)
        if self.brightness != 1.0:
            img = cv2.convertScaleAbs(img, alpha=self.brightness)
        if self.blur > 0.0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur)
        if self._noise_bank is not None:
            up, down = self._noise_bank
            k, dy, dx = self._rng.integers(0, [up.shape[0], up.shape[1] - self.height + 1,
                                               up.shape[2] - self.width + 1])
            window = (k, slice(dy, dy + self.height), slice(dx, dx + self.width))
            img = cv2.subtract(cv2.add(img, up[window]), down[window])
        return img
