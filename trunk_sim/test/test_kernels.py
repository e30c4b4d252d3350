"""The renderer's compiled painting order: depth, corrected by the plates' planes."""

import numpy as np
from numpy.testing import assert_array_equal
from trunk_sim.kernels import paint_order, warm_up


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
