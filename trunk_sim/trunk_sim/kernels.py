"""
Compiled kernels of the renderer (numba, ROS-free).

The painting order of a frame's items (``paint_order``): a few dozen items and a few
plates, whose nested loops cost more in Python than the drawing itself at the
camera's rate. ``warm_up()`` runs each kernel once (the machine code is cached,
``cache=True``, see trunk_kinematics.kernels).
"""

from numba import njit
import numpy as np


@njit(cache=True)
def paint_order(depths, extents, pads, plate_items, normals, points):
    """
    Return the items' indices in painting order (farthest first), (n,) int64.

    Depth (descending, stable) decides, except where a drawn plate's plane separates
    two things: an item wholly on the camera's side of a plate (all its bounding
    points, padded, at >= -1e-9 m from the plane) is painted after the plate, one
    wholly behind it (<= 1e-9 m) before it. The non-plate items go in depth order;
    each plate, nearest last, is inserted at its depth's place, moved just enough to
    meet its plane's constraints and those of the plates already placed; where they
    contradict each other, depth decides.

    Parameters
    ----------
    depths : (n,)
        Depth of each item (m, camera z).
    extents : (n, 4, 3)
        Points bounding each item (camera frame).
    pads : (n,)
        Margin around each item's points (m): a sphere's radius.
    plate_items : (P,) int64
        The item index of each drawn plate.
    normals, points : (P, 3)
        Each plate's plane: its normal (towards the camera) and a point on it.

    """
    n = depths.shape[0]
    order = np.argsort(-depths, kind='mergesort')
    n_plates = plate_items.shape[0]
    if n_plates == 0:
        return order
    front = np.zeros((n_plates, n), np.bool_)
    behind = np.zeros((n_plates, n), np.bool_)
    for p in range(n_plates):
        offset = normals[p, 0] * points[p, 0] + normals[p, 1] * points[p, 1] + \
            normals[p, 2] * points[p, 2]
        for i in range(n):
            lo, hi = np.inf, -np.inf
            for c in range(4):
                d = extents[i, c, 0] * normals[p, 0] + extents[i, c, 1] * normals[p, 1] + \
                    extents[i, c, 2] * normals[p, 2] - offset
                lo = min(lo, d)
                hi = max(hi, d)
            front[p, i] = lo - pads[i] >= -1e-9
            behind[p, i] = hi + pads[i] <= 1e-9 and not front[p, i]
    is_plate = np.zeros(n, np.bool_)
    for p in range(n_plates):
        is_plate[plate_items[p]] = True
    result = np.empty(n, np.int64)
    m = 0
    for k in order:
        if not is_plate[k]:
            result[m] = k
            m += 1
    rows = np.argsort(-depths[plate_items], kind='mergesort')
    placed = np.empty(n_plates, np.int64)          # rows of the plates placed so far
    for r in range(n_plates):
        row = rows[r]
        item = plate_items[row]
        lo, hi = 0, m
        for pos in range(m):
            k = result[pos]
            if behind[row, k]:
                lo = pos + 1                       # k lies behind this plate: paint it first
            elif front[row, k] and hi == m:
                hi = pos                           # k lies in front: paint it after
        for j in range(r):
            other_row = placed[j]
            other = plate_items[other_row]
            pos = 0
            while result[pos] != other:
                pos += 1
            if front[other_row, item]:
                lo = max(lo, pos + 1)
            elif behind[other_row, item]:
                hi = min(hi, pos)
        at = m
        for pos in range(m):
            if depths[result[pos]] < depths[item]:
                at = pos
                break
        if lo <= hi:
            at = min(max(at, lo), hi)
        for pos in range(m, at, -1):               # (contradictory constraints: depth decides)
            result[pos] = result[pos - 1]
        result[at] = item
        m += 1
        placed[r] = row
    return result


def warm_up() -> None:
    """Run every kernel of this module once (compiled, or loaded from the cache)."""
    extents = np.zeros((3, 4, 3))
    extents[:, :, 2] = [[1.0], [2.0], [3.0]]
    paint_order(np.array([1.0, 2.0, 3.0]), extents, np.zeros(3), np.array([1], np.int64),
                np.array([[0.0, 0.0, -1.0]]), np.array([[0.0, 0.0, 2.0]]))
    paint_order(np.array([1.0]), extents[:1], np.zeros(1), np.zeros(0, np.int64),
                np.zeros((0, 3)), np.zeros((0, 3)))
