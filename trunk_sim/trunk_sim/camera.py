"""
The simulated fixed cameras: they render the trunk and its markers as 8-bit grey images.

ROS-free (numpy, OpenCV and the compiled kernels of ``kernels``). A camera is a
trunk_kinematics ``CameraModel`` (intrinsics with skew, plumb_bob distortion, image
size, pose ``m = R0 X + x0``); the markers are a trunk_kinematics ``MarkerSet`` (any
rig: flags, collars, custom). Every projection goes through the CameraModel, every
marker pose through ``TrunkModel.frames`` and the MarkerSet: nothing here re-derives
them.

An image shows, on a plain background, the trunk's body as a shaded tube along the
backbone (``TrunkModel.backbone``), obstacle spheres, and every marker that faces the
camera: a white plate (the marker square and a quiet border of ``quiet_zone`` cells)
carrying the marker's ArUco pattern from the MarkerSet's dictionary, seen in
perspective from the marker's own pose. Each pixel of a plate takes the mean of the
plate over the pixel's square, as a camera's pixel integrates the light that falls on
it (``kernels._plate``): an edge's grey levels then place it to hundredths of a pixel,
where sampling at the pixel centres would leave tenths. A collar is drawn as its
plates only: the faces turned away from the camera are not drawn, and the front faces
of a convex collar hide its back ones anyway. Nearer things are painted over farther
ones (painter's order by depth, corrected by the drawn plates' planes, see
``kernels.paint_order``).

With distortion the scene is rendered in the ideal (undistorted) pinhole image and
then remapped through maps precomputed with ``CameraModel.undistort_pixels``, so the
geometry of the distorted image is ``CameraModel.project``'s. Effects, applied in this
order after the geometry: brightness (a gain), Gaussian blur (sigma in px), Gaussian
pixel noise (sigma in grey levels, drawn from a bank precomputed from the seeded
generator, offset at random each frame). The same seed gives the same images, bit for
bit.

Obstacles that cannot appear in the image are skipped before drawing: non-finite or
non-positive ones, spheres not wholly in front of the camera, spheres whose image
would lie outside the picture, and spheres whose image radius is below
``MIN_SPHERE_PX`` or above ``MAX_SPHERE_IMAGES`` image sizes. Huge or non-finite
values never raise.
"""

from dataclasses import dataclass
import enum
import functools
from typing import Dict, Iterator, Optional, Sequence, Tuple, Union

import cv2
import numpy as np
from trunk_kinematics import CameraModel, flag_rig, MarkerSet, square_corners, TrunkModel
from trunk_kinematics.markers import dictionary_cells

from . import kernels

_SHIFT = 4
_SCALE = float(1 << _SHIFT)
_NEAR = 1e-3  # m: points nearer the camera plane than this are not drawn
_SHADES = np.array([105, 150, 80, 120], np.int64)    # tube, highlight; sphere, highlight
_LABELS = np.array([65535, 65534], np.int64)         # tube, sphere; marker i: i + 1
_NO_LABELS = np.zeros((0, 0), np.uint16)            # kernels.paint's "no label image"
_AHEAD = np.array([0.0, 0.0, 1.0])         # stands in for points behind the camera
MAX_SPHERE_IMAGES = 64.0
"""A sphere whose image radius exceeds this many image sizes is not drawn."""
MIN_SPHERE_PX = 0.5
"""A sphere whose image radius is below this (px) is not drawn."""


class PlateView(enum.Enum):
    """How the camera sees one marker."""

    SEEN = 'facing the camera, inside the image, not covered'
    HIDDEN = 'facing the camera, inside the image, partly covered by nearer things'
    OUTSIDE = 'facing the camera, plate not wholly inside the image'
    FACING_AWAY = 'facing away from the camera (not drawn)'
    OBLIQUE = 'facing the camera too obliquely to be read (drawn)'
    TOO_SMALL = 'facing the camera, but its marker too small in the image to be read (drawn)'
    BEHIND = 'behind the camera'


_VIEWS = tuple(PlateView)
_SEEN, _HIDDEN, _OUTSIDE, _FACING_AWAY, _OBLIQUE, _TOO_SMALL, _BEHIND = range(len(_VIEWS))
# kernels.view_codes' order of the views (the first reason that holds wins, last first)
_CODES = np.array([_SEEN, _OUTSIDE, _TOO_SMALL, _OBLIQUE, _FACING_AWAY, _BEHIND], np.int64)


@dataclass
class RenderResult:
    """
    One rendered frame of one camera and its ground truth.

    Every dict is keyed by marker id (for the flag rig the id is the section).

    Attributes
    ----------
    image : (height, width) uint8
    corners : dict id -> (4, 2) float
        True pixel corners of each marker square in the image (distortion applied),
        OpenCV's order (top-left, top-right, bottom-right, bottom-left of the marker),
        for every marker whether seen or not.
    visible : dict id -> bool
        The marker faces the camera no more obliquely than ``min_facing_cos`` (cosine
        between its normal and the line of sight), is at least ``min_marker_px`` wide,
        and its plate (quiet border included) lies wholly inside the image, at least
        ``border_margin`` px from its edges.
    unhidden : dict id -> bool
        No nearer tube, plate or obstacle covers the marker square or the inner
        ``occlusion_margin`` (default half) of its quiet border (False where not
        ``visible``).
    view : dict id -> PlateView

    """

    image: np.ndarray
    corners: Dict[int, np.ndarray]
    visible: Dict[int, bool]
    unhidden: Dict[int, bool]
    view: Dict[int, PlateView]

    def seen(self) -> Dict[int, bool]:
        """Return, per marker id, whether it is visible and unhidden."""
        return {i: self.visible[i] and self.unhidden[i] for i in self.visible}


@dataclass(frozen=True)
class Spheres:
    """Obstacle spheres stacked: centres (K, 3) and radii (K,) in ``trunk_base`` (m)."""

    centres: np.ndarray
    radii: np.ndarray

    @classmethod
    def of(cls, obstacles: Union['Spheres', Sequence[Tuple[np.ndarray, float]]]
           ) -> 'Spheres':
        """Stack a sequence of pairs: centre (3,) and radius; a Spheres is returned as is."""
        if isinstance(obstacles, Spheres):
            return obstacles
        k = len(obstacles)
        centres = np.empty((k, 3))
        radii = np.empty(k)
        for i, (c, r) in enumerate(obstacles):
            centres[i] = c
            radii[i] = r
        return cls(centres, radii)

    def __len__(self) -> int:
        """Return the number of spheres."""
        return int(self.radii.size)


@dataclass(frozen=True)
class Scene:
    """What every camera of a frame shares: the shape of q in ``trunk_base``."""

    q: np.ndarray
    backbone: np.ndarray        # (1 + N pps, 3)
    R_base_marker: np.ndarray   # (M, 3, 3)
    t_base_marker: np.ndarray   # (M, 3)


@functools.lru_cache(maxsize=None)
def _aruco_dictionary(name: str):
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def marker_grid(marker_id: int, black: int = 20, white: int = 235,
                dictionary: str = 'DICT_4X4_50') -> np.ndarray:
    """
    Return the grey levels of one ArUco marker's plate, one per cell.

    A (C + 2, C + 2) uint8 array: the marker's C x C cells (C from
    ``dictionary_cells``, its black border included) and a white ring around them, the
    plate's quiet border (whatever its width: ``TrunkCamera``'s ``quiet_zone``).
    """
    cells = dictionary_cells(dictionary)
    marker = cv2.aruco.generateImageMarker(_aruco_dictionary(dictionary), int(marker_id),
                                           cells, borderBits=1)
    grid = np.full((cells + 2, cells + 2), white, np.uint8)
    grid[1:-1, 1:-1] = np.where(marker > 127, white, black).astype(np.uint8)
    return grid


def one_camera(K, width: int, height: int, R0, x0, marker_size: float,
               marker_offset=(0.0, 0.0), distortion=None, n_sections: int = 4
               ) -> Tuple[CameraModel, MarkerSet]:
    """Return the first design's camera (named 'camera') and flag rig (DESIGN.md's form)."""
    camera = CameraModel('camera', K, np.zeros(5) if distortion is None else distortion,
                         width, height, R0, x0)
    return camera, MarkerSet(flag_rig(n_sections, marker_size, marker_offset), n_sections)


def make_scene(model: TrunkModel, markers: MarkerSet, q, points_per_section: int) -> Scene:
    """Return the shape of q that the cameras share (backbone, marker poses in base)."""
    q = model.check_q(q)
    frames = model.frames(q)
    T = np.matmul(frames[markers.sections], _marker_poses(markers))
    return Scene(q, model.backbone(q, points_per_section, frames=frames), T[:, :3, :3],
                 T[:, :3, 3])


@functools.lru_cache(maxsize=16)
def _marker_poses(markers: MarkerSet) -> np.ndarray:
    """Return every marker's T_end_marker stacked, (M, 4, 4) (cached per MarkerSet)."""
    return np.stack([m.T_end_marker for m in markers.markers])


class TrunkCamera:
    """
    A fixed camera that renders the trunk and its markers.

    Two forms::

        TrunkCamera(model, camera, markers, **options)             # general
        TrunkCamera(model, K, width, height, R0, x0, marker_size,  # DESIGN.md's
                    marker_offset=(0, 0), distortion=None, **options)

    The second builds a CameraModel named ``camera`` and the flag rig (``one_camera``).

    Parameters
    ----------
    model : TrunkModel
    camera : CameraModel
    markers : MarkerSet
        Its ``n_sections`` must be the model's.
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
        for a marker to count as unhidden (0: the marker square only).
    background : int
        Background grey level.
    min_facing_cos : float
        A marker seen more obliquely (cosine of the angle between its normal and the
        line of sight below this) is drawn but not reported visible.
    border_margin : float
        A plate nearer the image edge than this (px) is not reported visible.
    min_marker_px : float
        A marker whose shortest side in the image is below this (px) is drawn but not
        reported visible: a 4x4 ArUco pattern (6 cells across with its black border)
        below about 14 px, 2.3 px a cell, is not read reliably.

    """

    def __init__(self, model: TrunkModel, camera, *args, markers: Optional[MarkerSet] = None,
                 marker_offset=None, distortion=None, body_radius: float = 0.03,
                 noise_sigma: float = 0.0, blur: float = 0.0, brightness: float = 1.0,
                 seed: Optional[int] = None, points_per_section: int = 5,
                 quiet_zone: float = 1.0, occlusion_margin: float = 0.5,
                 background: int = 60, min_facing_cos: float = 0.3,
                 border_margin: float = 3.0, min_marker_px: float = 14.0) -> None:
        if isinstance(camera, CameraModel):
            if len(args) > 1 or (args and markers is not None):
                raise TypeError('TrunkCamera(model, camera, markers, **options)')
            markers = args[0] if args else markers
            if not isinstance(markers, MarkerSet):
                raise TypeError('the general form takes a MarkerSet after the CameraModel')
            if distortion is not None or marker_offset is not None:
                raise TypeError('with a CameraModel, distortion and marker_offset belong to '
                                'the camera and the markers')
        else:
            if not 5 <= len(args) <= 6 or (len(args) == 6 and marker_offset is not None):
                raise TypeError('TrunkCamera(model, K, width, height, R0, x0, marker_size, '
                                'marker_offset=(0, 0), distortion=None, **options)')
            offset = args[5] if len(args) == 6 else \
                (marker_offset if marker_offset is not None else (0.0, 0.0))
            camera, markers = one_camera(camera, *args[:5], marker_offset=offset,
                                         distortion=distortion, n_sections=model.n_sections)
        if markers.n_sections != model.n_sections:
            raise ValueError(f'the markers are for {markers.n_sections} sections, the model '
                             f'has {model.n_sections}')
        self.model = model
        self.camera = camera
        self.markers = markers
        self.body_radius = float(body_radius)
        self.points_per_section = int(points_per_section)
        if self.points_per_section < 1:
            raise ValueError('points_per_section must be >= 1')
        self.quiet_zone = float(quiet_zone)
        self.occlusion_margin = float(occlusion_margin)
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
        # Per marker, in its own frame: marker corners (0-3), plate corners (4-7), the
        # corners of the region that must be uncovered (8-11) and the centre (12).
        self._cells = dictionary_cells(markers.dictionary)
        self._sizes = np.array([m.size for m in markers.markers])
        grow = self.quiet_zone * self._sizes / self._cells
        self._marker_points = np.stack([np.vstack([
            square_corners(size), square_corners(size + 2.0 * g),
            square_corners(size + 2.0 * self.occlusion_margin * g), np.zeros((1, 3))])
            for size, g in zip(self._sizes, grow)])                        # (M, 13, 3)
        # every marker's plate grid (kernels.paint's grids, in the markers' order)
        self._grids = np.stack([marker_grid(m.id, dictionary=markers.dictionary)
                                for m in markers.markers]).astype(np.float64)
        self._maps = self._distortion_maps() if camera.has_distortion else None

    # -------------------------------------------------------------- construction
    @classmethod
    def from_config(cls, config, camera_name: Optional[str] = None, **options
                    ) -> 'TrunkCamera':
        """
        Build a camera a RobotConfig describes (the first when ``camera_name`` is None).

        ``options`` as the constructor's, plus ``scale`` (the same camera at ``scale``
        times the resolution, CameraModel.scaled) and ``distortion`` (replaces the
        camera's). ``body_radius`` defaults to the config's.
        """
        camera = config.cameras[0] if camera_name is None else config.camera(camera_name)
        camera = _adjusted(camera, options)
        options.setdefault('body_radius', config.body_radius)
        return cls(config.model(), camera, config.markers, **options)

    # the camera's description (DESIGN.md's one-camera names)
    @property
    def name(self) -> str:
        """Return the camera's name, its topic namespace."""
        return self.camera.name

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the paper's and OpenCV's name
        """Return the intrinsics (3, 3)."""
        return self.camera.K

    @property
    def R0(self) -> np.ndarray:  # noqa: N802
        """Return the base -> camera rotation (3, 3)."""
        return self.camera.R0

    @property
    def x0(self) -> np.ndarray:
        """Return the base origin in the camera frame (3,)."""
        return self.camera.x0

    @property
    def distortion(self) -> np.ndarray:
        """Return the plumb_bob coefficients (5,)."""
        return self.camera.distortion

    @property
    def width(self) -> int:
        """Return the image width in px."""
        return self.camera.width

    @property
    def height(self) -> int:
        """Return the image height in px."""
        return self.camera.height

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

    def _draw_noise_bank(self) -> Tuple[np.ndarray, np.ndarray]:
        pad = 32
        frames = int(max(1, min(8, 4_000_000 // (self.width * self.height))))
        noise = self._rng.normal(0.0, self.noise_sigma,
                                 (frames, self.height + pad, self.width + pad))
        noise = np.rint(noise)
        up = np.clip(noise, 0, 255).astype(np.uint8)
        down = np.clip(-noise, 0, 255).astype(np.uint8)
        return up, down

    def _distortion_maps(self) -> Tuple[np.ndarray, np.ndarray]:
        """Return remap maps: for each distorted pixel, where it lies in the ideal image."""
        u, v = np.meshgrid(np.arange(self.width, dtype=float),
                           np.arange(self.height, dtype=float))
        ideal = self.camera.undistort_pixels(np.stack([u, v], axis=-1))
        # pixels where the lens model has no inverse show the background
        ideal = np.where(np.isfinite(ideal), ideal, -1e4).astype(np.float32)
        return cv2.convertMaps(ideal[..., 0], ideal[..., 1], cv2.CV_16SC2)

    # -------------------------------------------------------------- geometry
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
            (u, v) pixels, OpenCV's convention (pixel centres at integers):
            ``CameraModel.project``.

        """
        return self.camera.project(np.asarray(points, dtype=float).reshape(-1, 3))

    def plate_corners(self, q) -> Dict[int, np.ndarray]:
        """Return the true pixel corners of every marker, id -> (4, 2), distortion applied."""
        corners = self.camera.project(self.markers.corners_base(self.model.frames(q)))
        return {i: corners[k] for k, i in enumerate(self.markers.ids)}

    # -------------------------------------------------------------- rendering
    def scene(self, q) -> Scene:
        """Return the frame's shape (what every camera of a rig shares)."""
        return make_scene(self.model, self.markers, q, self.points_per_section)

    def render(self, q, obstacles: Union[Spheres, Sequence[Tuple[np.ndarray, float]]] = ()
               ) -> np.ndarray:
        """
        Render the image of configuration q.

        Parameters
        ----------
        q : (2N,)
            Joint vector phi1, kappa1, ...
        obstacles : sequence of (centre (3,), radius), or Spheres
            Spheres in ``trunk_base`` (m).

        Returns
        -------
        (height, width) uint8

        """
        return self._effects(self._draw(self.scene(q), Spheres.of(obstacles), False)[0])

    def render_frame(self, q,
                     obstacles: Union[Spheres, Sequence[Tuple[np.ndarray, float]]] = ()
                     ) -> RenderResult:
        """Render q; return the image with each marker's true corners and visibility."""
        return self.render_scene(self.scene(q), Spheres.of(obstacles), labels=True)

    def render_scene(self, scene: Scene, spheres: Spheres, labels: bool = True
                     ) -> RenderResult:
        """
        Render a scene (``make_scene``) with obstacles; return image and ground truth.

        With ``labels`` False the occlusion bookkeeping (a label image) is skipped:
        ``unhidden`` then says True for every visible marker, and no view is HIDDEN.
        """
        img, lab, codes, marker_px, check_px = self._draw(scene, spheres, labels)
        corners, visible, unhidden, views = {}, {}, {}, {}
        for k, i in enumerate(self.markers.ids):
            corners[i] = marker_px[k]
            v = _VIEWS[codes[k]]
            if v is PlateView.SEEN and labels and not self._uncovered(lab, check_px[k], k + 1):
                v = PlateView.HIDDEN
            views[i] = v
            visible[i] = v is PlateView.SEEN or v is PlateView.HIDDEN
            unhidden[i] = v is PlateView.SEEN
        return RenderResult(image=self._effects(img), corners=corners, visible=visible,
                            unhidden=unhidden, view=views)

    def _spheres_in_view(self, spheres: Spheres):
        """Return camera-frame centres (K, 3), radii and image radii of drawable spheres."""
        if len(spheres) == 0:
            return np.empty((0, 3)), np.empty(0), np.empty(0)
        cam = self.camera
        with np.errstate(all='ignore'):
            mc = cam.to_camera(spheres.centres)
            r = spheres.radii
            ok = np.all(np.isfinite(mc), axis=1) & np.isfinite(r) & (r > 0.0)
            ok &= mc[:, 2] - r > _NEAR                  # wholly in front of the camera
            z = np.where(ok, mc[:, 2], 1.0)
            r_px = cam.K[0, 0] * r / np.sqrt(np.maximum(
                np.einsum('ki,ki->k', mc, mc) - r * r, 1e-12))
            uv = cam.pixels_of_normalised(mc[:, :2] / z[:, None])
            ok &= np.isfinite(r_px) & (r_px >= MIN_SPHERE_PX) & \
                (r_px <= MAX_SPHERE_IMAGES * max(cam.width, cam.height))
            ok &= np.all(np.isfinite(uv), axis=1)
            ok &= (uv[:, 0] + r_px >= 0.0) & (uv[:, 0] - r_px <= cam.width) & \
                (uv[:, 1] + r_px >= 0.0) & (uv[:, 1] - r_px <= cam.height)
        return mc[ok], r[ok], r_px[ok]

    def _draw(self, scene: Scene, spheres: Spheres, labels: bool):
        """
        Paint the scene (before the effects).

        Returns the image, the label image (or None), each marker's view code (index
        into _VIEWS, before occlusion), its raw pixel corners (M, 4, 2) and its ideal
        pixel occlusion-check quad (M, 4, 2).

        The items, in ``kernels.paint_order``'s order, are painted by ``kernels.paint``
        as OpenCV's LINE_8 shapes with 1/16 px ends would be: each tube segment a thick
        line with round ends (``_SHADES``) and a thinner highlight along it, each
        sphere a disc with a highlight; each plate its grid of cells (``marker_grid``)
        in perspective, area-sampled; in the label image the tube, the spheres and each
        plate's quad.
        """
        cam = self.camera
        K = cam.K
        W, H = cam.width, cam.height
        img = np.full((H, W), self.background, np.uint8)
        lab = np.zeros((H, W), np.uint16) if labels else None

        # tube segments: ends (px, rounded to 1/16 px) and thicknesses
        # (the scene's arrays may be views: contiguous copies, one kind for the kernels)
        segments, thickness, seg_depth, seg_extent = kernels.tube_segments(
            np.ascontiguousarray(scene.backbone), cam.R0, cam.x0, K, self.body_radius,
            _NEAR, _SCALE)
        depths = [seg_depth]
        extent = [seg_extent]
        pads = [np.zeros(segments.shape[0])]

        # markers: every marker's 13 points at once, camera frame
        R, t, pts, ideal, front, cos_view = kernels.marker_points_in_camera(
            cam.R0, cam.x0, K, np.ascontiguousarray(scene.R_base_marker),
            np.ascontiguousarray(scene.t_base_marker), self._marker_points, _NEAR)
        if cam.has_distortion:
            pts_safe = np.where((pts[:, :8, 2] > _NEAR)[..., None], pts[:, :8], _AHEAD)
            raw = cam.project_camera(pts_safe)
        else:
            raw = np.ascontiguousarray(ideal[:, :8])
        marker_px = raw[:, :4]
        normal = R[:, :, 2]
        codes = kernels.view_codes(raw, front, cos_view, W, H, self.border_margin,
                                   self.min_marker_px, self.min_facing_cos, _CODES)
        facing = front & (cos_view > 0.0)
        drawn = np.flatnonzero(facing)
        depths.append(t[drawn, 2])
        extent.append(pts[drawn, 4:8])
        pads.append(np.zeros(drawn.size))
        plate_h, boxes, quads = kernels.plate_warps(K, R, t, ideal, drawn, self._sizes,
                                                    self._cells, W, H)

        # obstacles that can appear in the image: centre and radius (px, to 1/16 px)
        mc, radii, r_px = self._spheres_in_view(spheres)
        depths.append(mc[:, 2])
        extent.append(np.repeat(mc[:, None, :], 4, axis=1))
        pads.append(radii)
        disc = np.empty((radii.size, 3))
        if radii.size:
            disc[:, :2] = cam.pixels_of_normalised(mc[:, :2] / mc[:, 2:])
        disc[:, 2] = r_px
        disc = np.rint(disc * _SCALE) / _SCALE

        # the plates' planes (normal towards the camera, a point) order them, see
        # kernels.paint_order; the plates are the items after the segments
        order = kernels.paint_order(np.concatenate(depths), np.concatenate(extent),
                                    np.concatenate(pads),
                                    segments.shape[0] + np.arange(drawn.size),
                                    normal[drawn], t[drawn])
        kernels.paint(img, _NO_LABELS if lab is None else lab, order, segments, thickness,
                      plate_h, boxes, quads, drawn + 1, self._grids, drawn,
                      self.quiet_zone, disc, _SHADES, _LABELS)
        return img, lab, codes.tolist(), marker_px, ideal[:, 8:12]

    def _uncovered(self, lab, quad, label) -> bool:
        x0 = max(int(np.floor(quad[:, 0].min())) - 1, 0)
        y0 = max(int(np.floor(quad[:, 1].min())) - 1, 0)
        x1 = min(int(np.ceil(quad[:, 0].max())) + 2, self.width)
        y1 = min(int(np.ceil(quad[:, 1].max())) + 2, self.height)
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        local = np.rint((quad - [x0, y0]) * _SCALE).astype(np.int32)
        cv2.fillConvexPoly(mask, local, 1, cv2.LINE_8, _SHIFT)
        region = lab[y0:y1, x0:x1]
        return not np.any((mask > 0) & (region != label) & (region != 0))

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


def _adjusted(camera: CameraModel, options: dict) -> CameraModel:
    """Apply the ``scale`` and ``distortion`` options (popped) to a camera."""
    distortion = options.pop('distortion', None)
    if distortion is not None:
        camera = camera.replace(distortion=distortion)
    scale = float(options.pop('scale', 1.0))
    return camera if scale == 1.0 else camera.scaled(scale)


class CameraRig:
    """
    A set of fixed cameras watching one trunk: one scene per frame, every camera rendered.

    Parameters
    ----------
    model : TrunkModel
    cameras : sequence of CameraModel
        Distinct names.
    markers : MarkerSet
    seed : int, optional
        Camera i's noise is seeded with ``seed + i``.
    options
        TrunkCamera's (effects, body radius, visibility rules), the same for all.

    """

    def __init__(self, model: TrunkModel, cameras: Sequence[CameraModel], markers: MarkerSet,
                 *, seed: Optional[int] = None, **options) -> None:
        cameras = list(cameras)
        if not cameras:
            raise ValueError('a camera rig needs at least one camera')
        names = [c.name for c in cameras]
        if len(set(names)) != len(names):
            raise ValueError(f'camera names must be distinct, got {names}')
        self.model = model
        self.markers = markers
        self.cameras: Tuple[TrunkCamera, ...] = tuple(
            TrunkCamera(model, c, markers, seed=None if seed is None else int(seed) + i,
                        **options) for i, c in enumerate(cameras))
        self.names: Tuple[str, ...] = tuple(names)
        self._by_name = dict(zip(self.names, self.cameras))

    @classmethod
    def from_config(cls, config, camera_names: Optional[Sequence[str]] = None, **options
                    ) -> 'CameraRig':
        """
        Build the rig of a RobotConfig (all its cameras, or those named).

        ``options`` as the constructor's, plus ``scale`` and ``distortion`` as
        ``TrunkCamera.from_config``'s (applied to every camera).
        """
        names = config.camera_names if camera_names is None else list(camera_names)
        scale = options.pop('scale', 1.0)
        distortion = options.pop('distortion', None)
        cameras = [_adjusted(config.camera(n), {'scale': scale, 'distortion': distortion})
                   for n in names]
        options.setdefault('body_radius', config.body_radius)
        return cls(config.model(), cameras, config.markers, **options)

    def __len__(self) -> int:
        """Return the number of cameras."""
        return len(self.cameras)

    def __iter__(self) -> Iterator[TrunkCamera]:
        """Iterate over the cameras."""
        return iter(self.cameras)

    def __getitem__(self, name: str) -> TrunkCamera:
        """Return the camera called ``name``."""
        return self._by_name[name]

    def set_effects(self, **effects) -> None:
        """Change every camera's image effects (TrunkCamera.set_effects)."""
        for camera in self.cameras:
            camera.set_effects(**effects)

    def scene(self, q) -> Scene:
        """Return the frame's shape, shared by the cameras."""
        return self.cameras[0].scene(q)

    def render_all(self, q,
                   obstacles: Union[Spheres, Sequence[Tuple[np.ndarray, float]]] = (),
                   labels: bool = True) -> Dict[str, RenderResult]:
        """
        Render q in every camera.

        Returns a dict camera name -> RenderResult, in the rig's order; with ``labels``
        False the occlusion bookkeeping is skipped (see TrunkCamera.render_scene).
        """
        scene = self.scene(q)
        spheres = Spheres.of(obstacles)
        return {c.name: c.render_scene(scene, spheres, labels) for c in self.cameras}
