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
    """Paint with kernels.paint: segments, then the plate (H, texture), then spheres."""
    n_seg, n_sph = len(segments), len(spheres)
    h, atlas, side = (np.zeros((0, 3, 3)), np.zeros(0, np.uint8), 0) if plate is None else \
        (plate[0][None], plate[1].ravel(), plate[1].shape[0])
    n_plates = h.shape[0]
    box = np.array([[0, 0, img.shape[1], img.shape[0]]] * n_plates, np.int64).reshape(-1, 4)
    paint(img, np.zeros((0, 0), np.uint16), np.arange(n_seg + n_plates + n_sph),
          np.array(segments, float).reshape(-1, 4),
          np.array(thickness, np.int64).reshape(-1, 2), h, box,
          np.zeros((n_plates, 4, 2)), np.ones(n_plates, np.int64), atlas,
          np.array([[0, side]] * n_plates, np.int64).reshape(-1, 2),
          np.array(spheres, float).reshape(-1, 3), np.array([105, 150, 80, 120]),
          np.array([65535, 65534]))


def test_a_plate_is_warped_exactly_as_opencv_warps_it():
    warm_up()
    texture = np.random.default_rng(1).integers(0, 256, (24, 24)).astype(np.uint8)
    H = np.array([[1.1, 0.2, 20.0], [-0.1, 0.9, 25.0], [0.002, -0.001, 1.0]])
    expected = np.full((64, 64), 60, np.uint8)
    cv2.warpPerspective(texture, H, (64, 64), dst=expected, flags=cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_TRANSPARENT)
    img = np.full((64, 64), 60, np.uint8)
    _paint(img, plate=(H, texture))
    assert_array_equal(img, expected)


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
