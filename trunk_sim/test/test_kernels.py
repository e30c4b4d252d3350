"""The renderer's compiled kernels: the painting order (depth, plates' planes), painting."""

import cv2
import numpy as np
from numpy.testing import assert_array_equal
from trunk_sim.kernels import paint, paint_order, warm_up


def _boxes(zs):
    """Return (n, 4, 3) bounding points: a small square at each depth z."""
    out = np.zeros((len(zs), 4, 3))
    out[:, :, 0] = [-0.01, 0.01, 0.01, -0.01]
    out[:, :, 1] = [-0.01, -0.01, 0.01, 0.01]
    out[:, :, 2] = np.asarray(zs, float)[:, None]
    return out


def test_without_plates_the_order_is_by_depth_farthest_first_ties_kept():
    warm_up()
    depths = np.array([1.0, 3.0, 2.0, 3.0, 0.5])
    order = paint_order(depths, _boxes(depths), np.zeros(5), np.zeros(0, np.int64),
                        np.zeros((0, 3)), np.zeros((0, 3)))
    assert_array_equal(order, [1, 3, 2, 0, 4])


def _order(depths, zs, pads, plates, plane_zs):
    normals = np.tile([0.0, 0.0, -1.0], (len(plates), 1))   # facing the camera
    points = np.zeros((len(plates), 3))
    points[:, 2] = plane_zs
    return paint_order(np.asarray(depths, float), _boxes(zs), np.asarray(pads, float),
                       np.asarray(plates, np.int64), normals, points).tolist()


def test_a_plates_plane_overrides_depth_for_what_lies_wholly_on_one_side():
    # item 0 is a plate at z = 2; item 1 lies wholly in front of it (z = 1.5) but is
    # listed farther (depth 3, as a long tube segment's mean can be): the plate is
    # painted first. Without the plane, depth alone puts item 1 first.
    assert _order([2.0, 3.0, 1.0], [2.0, 1.5, 1.0], [0, 0, 0], [], []) == [1, 0, 2]
    assert _order([2.0, 3.0, 1.0], [2.0, 1.5, 1.0], [0, 0, 0], [0], [2.0]) == [0, 1, 2]
    # item 2 lies wholly behind it (z = 2.5) but is listed nearer (depth 1): painted
    # before the plate
    assert _order([2.0, 3.0, 1.0], [2.0, 3.0, 2.5], [0, 0, 0], [0], [2.0]) == [1, 2, 0]
    # a sphere (radius 0.8) across the plane is not moved: depth decides
    assert _order([2.0, 3.0, 1.5], [2.0, 3.0, 1.5], [0, 0, 0.8], [0], [2.0]) == [1, 0, 2]


def test_contradictory_constraints_leave_depth_to_decide():
    # in front but farther, and behind but nearer: no place meets both
    assert _order([2.0, 3.0, 1.0], [2.0, 1.5, 2.5], [0, 0, 0], [0], [2.0]) == [1, 0, 2]


def test_two_plates_keep_each_others_sides():
    # plates 0 (z = 2) and 1 (z = 3), both facing the camera; plate 1 lies wholly
    # behind plate 0, so it is painted first even though its listed depth is nearer
    depths = np.array([2.0, 1.0, 4.0])
    extents = _boxes([2.0, 3.0, 4.0])
    order = paint_order(depths, extents, np.zeros(3), np.array([0, 1]),
                        np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]]),
                        np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 3.0]])).tolist()
    assert order == [2, 1, 0]


def _paint(img, segments=(), thickness=(), spheres=(), plate=None):
    """Paint with kernels.paint: segments, then the plate (H, grid, quiet), then spheres."""
    n_seg, n_sph = len(segments), len(spheres)
    h, grids, quiet = (np.zeros((0, 3, 3)), np.zeros((0, 8, 8)), 1.0) if plate is None else \
        (plate[0][None], plate[1][None], plate[2])
    n_plates = h.shape[0]
    box = np.array([[0, 0, img.shape[1], img.shape[0]]] * n_plates, np.int64).reshape(-1, 4)
    paint(img, np.zeros((0, 0), np.uint16), np.arange(n_seg + n_plates + n_sph),
          np.array(segments, float).reshape(-1, 4),
          np.array(thickness, np.int64).reshape(-1, 2), h, box,
          np.zeros((n_plates, 4, 2)), np.ones(n_plates, np.int64), grids,
          np.zeros(n_plates, np.int64), quiet, np.array(spheres, float).reshape(-1, 3),
          np.array([105, 150, 80, 120]), np.array([65535, 65534]))


def _area_mean(H, grid, quiet, background, shape, sub=32):
    """Return each pixel's mean of the plate over its square, from sub x sub points."""
    cells = grid.shape[0] - 2
    Hi = np.linalg.inv(H)
    o = (np.arange(sub) + 0.5) / sub - 0.5
    out = np.empty(shape)
    xs = np.arange(shape[1], dtype=float)
    for y in range(shape[0]):
        X = np.broadcast_to(xs[:, None, None] + o[None, None, :], (shape[1], sub, sub))
        Y = np.broadcast_to(y + o[None, :, None], (shape[1], sub, sub))
        w = Hi[2, 0] * X + Hi[2, 1] * Y + Hi[2, 2]
        u = (Hi[0, 0] * X + Hi[0, 1] * Y + Hi[0, 2]) / w
        v = (Hi[1, 0] * X + Hi[1, 1] * Y + Hi[1, 2]) / w
        on = (u >= -quiet) & (u < cells + quiet) & (v >= -quiet) & (v < cells + quiet)
        iu = np.clip(np.floor(u).astype(int) + 1, 0, cells + 1)
        iv = np.clip(np.floor(v).astype(int) + 1, 0, cells + 1)
        out[y] = np.where(on, grid[iv, iu], background).mean(axis=(1, 2))
    return out


def test_a_plate_pixel_is_the_mean_of_the_plate_over_its_square():
    # a marker-like grid (black border, random cells, white quiet ring) turned by 30
    # degrees, 4.3 px a cell, in perspective, on a background of 60
    warm_up()
    rng = np.random.default_rng(1)
    cells, quiet = 6, 1.0
    grid = np.full((cells + 2, cells + 2), 235.0)
    grid[1:-1, 1:-1] = np.where(rng.random((cells, cells)) < 0.5, 20.0, 235.0)
    grid[1:-1, [1, -2]] = grid[[1, -2], 1:-1] = 20.0
    c, s = 4.3 * np.cos(np.deg2rad(30.0)), 4.3 * np.sin(np.deg2rad(30.0))
    H = np.array([[c, -s, 26.0], [s, c, 12.0], [0.004, -0.003, 1.0]])
    img = np.full((64, 64), 60, np.uint8)
    _paint(img, plate=(H, grid, quiet))
    expected = _area_mean(H, grid, quiet, 60.0, img.shape)
    plate = expected != 60.0
    diff = np.abs(img - expected)
    assert plate.sum() > 1000
    # the rounding, and the shares of the cells taken as products where a pixel holds
    # a corner of cells: a few grey levels there, on a 215-level step
    assert diff[plate].mean() < 0.5
    assert np.percentile(diff[plate], 99) < 3.5
    assert diff.max() < 16.0
    # sampling the plate at the pixel centres instead is off by most of the step at
    # its edges
    centres = _area_mean(H, grid, quiet, 60.0, img.shape, sub=1)
    assert np.abs(centres - expected)[plate].mean() > 5.0


def test_a_plate_with_its_square_past_every_cell_takes_every_share():
    # 0.9 px a cell: each pixel reaches across several cells (the general path)
    warm_up()
    rng = np.random.default_rng(2)
    grid = np.where(rng.random((8, 8)) < 0.5, 20.0, 235.0)
    H = np.array([[0.9, 0.2, 10.0], [-0.1, 0.8, 9.0], [0.0, 0.0, 1.0]])
    img = np.full((24, 24), 60, np.uint8)
    _paint(img, plate=(H, grid, 0.5))
    expected = _area_mean(H, grid, 0.5, 60.0, img.shape)
    diff = np.abs(img - expected)
    assert diff.mean() < 1.0 and diff.max() < 16.0


def test_tube_segments_and_spheres_are_opencvs_shapes_but_at_their_edges():
    warm_up()
    ends = [20.3125, 18.75, 41.0625, 47.5]
    img = np.full((64, 64), 60, np.uint8)
    _paint(img, [ends], [[11, 5]], [[30.0, 30.0, 9.5]])
    expected = np.full((64, 64), 60, np.uint8)
    a, b = (325, 300), (657, 760)          # the ends in 1/16 px
    cv2.line(expected, a, b, 105, 11, cv2.LINE_8, 4)
    cv2.line(expected, a, b, 150, 5, cv2.LINE_8, 4)
    cv2.circle(expected, (480, 480), 152, 80, -1, cv2.LINE_8, 4)
    cv2.circle(expected, (442, 442), 76, 120, -1, cv2.LINE_8, 4)
    differ = img != expected
    assert differ.mean() < 0.03
    # every pixel that differs lies on an edge of OpenCV's shapes
    kernel = np.ones((3, 3), np.uint8)
    edges = cv2.dilate(expected, kernel) != cv2.erode(expected, kernel)
    assert not np.any(differ & ~edges)


def test_after_warm_up_the_simulator_s_frames_compile_nothing():
    # the simulator node warms up at start: a kind of array warm_up() missed (a
    # CameraModel's read-only K, R0 and x0, say) is compiled in the first frames, each
    # for seconds, while the camera's clock runs (checked in a fresh interpreter, where
    # no earlier test has compiled that kind)
    from trunk_kinematics.testing import in_fresh_interpreter
    assert not in_fresh_interpreter(_new_signatures_of_the_simulator_s_frames)


def _new_signatures_of_the_simulator_s_frames():
    from trunk_kinematics import one_camera_config_path, RobotConfig
    from trunk_kinematics.testing import compiled_signatures, new_signatures
    from trunk_sim import kernels
    from trunk_sim.camera import CameraRig
    warm_up()
    before = compiled_signatures(kernels)
    for path in (None, one_camera_config_path()):
        config = RobotConfig.from_yaml(path)
        rig = CameraRig.from_config(config, noise_sigma=1.0, seed=3)
        q = config.model().sample_q(np.random.default_rng(3), bend=0.3)
        for labels in (False, True):
            rig.render_all(q, obstacles=[(np.array([0.0, 0.05, 0.3]), 0.03)], labels=labels)
            rig.render_all(q, labels=labels)
    return new_signatures(before, compiled_signatures(kernels))


def test_the_frame_geometry_is_the_camera_models_projection():
    # the kernels project the tube and the markers as CameraModel does (skew too),
    # points nearer the camera plane than `near` as if straight ahead
    from trunk_kinematics import CameraModel
    from trunk_sim.kernels import marker_points_in_camera, tube_segments, view_codes
    rng = np.random.default_rng(5)
    K = np.array([[300.0, 2.0, 120.0], [0.0, 310.0, 130.0], [0.0, 0.0, 1.0]])
    a = 0.3
    R0 = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])
    x0 = np.array([0.01, -0.02, 0.5])
    cam = CameraModel('c', K, np.zeros(5), 256, 256, R0, x0)
    back = rng.uniform(-0.2, 0.2, (12, 3))
    back[5] = np.linalg.solve(R0, -x0)                   # on the camera's centre: no segment
    segments, thickness, depth, extent = tube_segments(back, cam.R0, cam.x0, cam.K, 0.02,
                                                       1e-3, 16.0)
    m = cam.to_camera(back)
    ok = m[:, 2] > 1e-3
    keep = np.flatnonzero(ok[1:] & ok[:-1])
    px = np.rint(cam.project_camera(m[ok], distort=False) * 16.0) / 16.0
    ends = np.full((12, 2), np.nan)
    ends[ok] = px
    assert_array_equal(segments, np.hstack([ends[keep], ends[keep + 1]]))
    assert np.allclose(depth, 0.5 * (m[keep, 2] + m[keep + 1, 2]))
    assert np.allclose(extent[:, 0], m[keep]) and np.allclose(extent[:, 3], m[keep + 1])
    r = 0.5 * 300.0 * 0.02 * (1.0 / m[keep, 2] + 1.0 / m[keep + 1, 2])
    assert_array_equal(thickness, np.maximum(1, np.rint(np.stack([2.0 * r, 0.9 * r], 1))))
    # markers: one in front, one with a plate corner behind the camera plane
    R_bm = np.stack([np.eye(3), np.eye(3)])
    t_bm = np.stack([np.linalg.solve(R0, [0.0, 0.0, 0.4] - x0),
                     np.linalg.solve(R0, [0.0, 0.0, 0.005] - x0)])
    local = rng.uniform(-0.01, 0.01, (2, 13, 3))
    local[1, 5, 2] = -0.01                               # behind the camera plane
    R, t, pts, ideal, front, cos_view = marker_points_in_camera(
        cam.R0, cam.x0, cam.K, R_bm, t_bm, local, 1e-3)
    assert np.allclose(R, R0 @ R_bm) and np.allclose(t, cam.to_camera(t_bm))
    assert np.allclose(pts, cam.to_camera(np.einsum('mij,mqj->mqi', R_bm, local) + t_bm[:, None]))
    assert np.allclose(ideal[0], cam.project_camera(pts[0], distort=False))
    assert np.allclose(ideal[1, 5], K[:2, 2]) and front.tolist() == [True, False]
    assert np.allclose(cos_view, -(R[:, :, 2] * t).sum(axis=1) / np.linalg.norm(t, axis=1))
    # views, the first reason that holds in the order behind, facing away, oblique,
    # too small, outside (codes 5 .. 1), else seen (0)
    square = np.array([[100.0, 100.0], [120.0, 100.0], [120.0, 120.0], [100.0, 120.0]])
    raw = np.tile(np.vstack([square, square + [[-2, -2], [2, -2], [2, 2], [-2, 2]]]),
                  (7, 1, 1))
    raw[4, :4] = square[0] + 0.6 * (square - square[0])  # sides of 12 px
    raw[5, 6] = [254.5, 140.0]                           # a plate corner 0.5 px from the edge
    raw[6, 5] = np.nan                                   # a plate corner not finite
    front = np.array([False, True, True, True, True, True, True])
    cos_view = np.array([0.9, -0.1, 0.1, 0.9, 0.9, 0.9, 0.9])
    codes = view_codes(raw, front, cos_view, 256, 256, 1.0, 14.0, 0.2,
                       np.arange(6, dtype=np.int64))
    assert codes.tolist() == [5, 4, 3, 0, 2, 1, 1]
