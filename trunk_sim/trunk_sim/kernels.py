"""
Compiled kernels of the renderer and of the robot's step (numba, ROS-free).

A frame's geometry (``tube_segments``, ``marker_points_in_camera``, ``view_codes``),
the painting order of its items (``paint_order``) and the painting itself (``paint``):
a few dozen items and a few plates, whose loops, and the numpy and OpenCV calls per
item, cost more in Python than the arithmetic itself at the camera's rate. The
robot's step (``robot_step``) too: two dozen numpy calls on 2N values took 80 us of
the simulator's frame at 955 Hz. ``warm_up()`` runs each kernel once (the machine code
is cached, ``cache=True``, see trunk_kinematics.kernels).
"""

from numba import njit
import numpy as np
from trunk_kinematics.kernels import pixel_of_normalised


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


# The shapes are OpenCV's LINE_8 ones (cv2.line, cv2.circle, cv2.fillConvexPoly), which
# also fill each pixel their outline passes through: a pixel is painted where its
# centre lies within _GROW px of the shape, the closest fit to those outlines.
_GROW = 0.5


@njit(cache=True)
def _capsule(img, x0, y0, x1, y1, half, value):
    """Paint the pixels whose centre is within ``half`` + _GROW px of segment 0-1."""
    reach = half + _GROW
    h, w = img.shape
    ya = max(int(np.floor(min(y0, y1) - reach)), 0)
    yb = min(int(np.ceil(max(y0, y1) + reach)), h - 1)
    xa = max(int(np.floor(min(x0, x1) - reach)), 0)
    xb = min(int(np.ceil(max(x0, x1) + reach)), w - 1)
    dx, dy = x1 - x0, y1 - y0
    length2 = dx * dx + dy * dy
    scale = 1.0 / length2 if length2 > 0.0 else 0.0
    reach2 = reach * reach
    for y in range(ya, yb + 1):
        py = y - y0
        for x in range(xa, xb + 1):
            # branch-free (a select, not a jump), so that the row vectorises
            px = x - x0
            s = min(max((px * dx + py * dy) * scale, 0.0), 1.0)
            ex, ey = px - s * dx, py - s * dy
            img[y, x] = value if ex * ex + ey * ey <= reach2 else img[y, x]


@njit(cache=True)
def _line(img, x0, y0, x1, y1, thickness, value):
    """Paint cv2.line's shape: a 1 px line, or a thick one with round ends."""
    if thickness <= 1:
        _capsule(img, x0, y0, x1, y1, 0.7 - _GROW, value)   # within 0.7 px: unbroken
    else:
        _capsule(img, x0, y0, x1, y1, float((thickness + 1) // 2), value)


@njit(cache=True)
def _disc(img, cx, cy, r, value):
    """Paint the pixels whose centre is within ``r`` + _GROW px of (cx, cy)."""
    _capsule(img, cx, cy, cx, cy, r, value)


@njit(cache=True)
def _quad_of(H, lo, hi):
    """
    Return the image (4, 2) of the square [lo, hi]^2 (grid coordinates) under ``H``.

    Or a (0, 2) array where a corner is not in front (w <= 0): no bound then.
    """
    quad = np.empty((4, 2))
    for i in range(4):
        tx = hi if i == 1 or i == 2 else lo
        ty = hi if i >= 2 else lo
        w = H[2, 0] * tx + H[2, 1] * ty + H[2, 2]
        if not w > 0.0:
            return np.empty((0, 2))
        quad[i, 0] = (H[0, 0] * tx + H[0, 1] * ty + H[0, 2]) / w
        quad[i, 1] = (H[1, 0] * tx + H[1, 1] * ty + H[1, 2]) / w
    return quad


@njit(cache=True)
def _crossing(quad, y, lo, hi):
    """Return (lo, hi) widened by where row ``y`` crosses the convex ``quad``'s edges."""
    for i in range(quad.shape[0]):
        j = (i + 1) % quad.shape[0]
        ya, yb = quad[i, 1], quad[j, 1]
        if (ya <= y <= yb) or (yb <= y <= ya):
            if ya == yb:
                xs_a, xs_b = quad[i, 0], quad[j, 0]
            else:
                xs_a = xs_b = quad[i, 0] + (y - ya) * (quad[j, 0] - quad[i, 0]) / (yb - ya)
            lo = min(lo, xs_a, xs_b)
            hi = max(hi, xs_a, xs_b)
    return lo, hi


@njit(cache=True)
def _row_span(quad, y, x0, x1, reach):
    """
    Return the columns [xa, xb) of row ``y`` within [x0, x1) near the convex ``quad``.

    Those of the quad's points within ``reach`` px of the row, a pixel wider each
    side; all of [x0, x1) where ``quad`` is empty (no bound), none where the rows miss
    it.
    """
    if quad.shape[0] == 0:
        return x0, x1
    top, bottom = np.inf, -np.inf
    for i in range(quad.shape[0]):
        top, bottom = min(top, quad[i, 1]), max(bottom, quad[i, 1])
    if not (top <= y + reach and y - reach <= bottom):
        return x0, x0
    # a convex shape's points in a band of rows: its crossings with the band's edges and
    # its vertices inside the band
    lo, hi = _crossing(quad, max(y - reach, top), np.inf, -np.inf)
    lo, hi = _crossing(quad, min(y + reach, bottom), lo, hi)
    for i in range(quad.shape[0]):
        if y - reach <= quad[i, 1] <= y + reach:
            lo, hi = min(lo, quad[i, 0]), max(hi, quad[i, 0])
    if lo > hi:
        return x0, x0
    return max(x0, int(np.floor(lo)) - 1), min(x1, int(np.ceil(hi)) + 2)


@njit(cache=True)
def _edge(s, cells, quiet):
    """Return the lower edge of strip ``s`` of a plate's grid (cell units, see _plate)."""
    if s <= 0:
        return -quiet
    if s > cells + 1:
        return cells + quiet
    return float(s - 1)


@njit(cache=True)
def _strip(c, cells):
    """Return the strip of the plate's grid that coordinate ``c`` lies in (clamped)."""
    return min(max(int(np.floor(c)) + 1, 0), cells + 1)


@njit(cache=True)
def _strip_or_off(c, cells, quiet):
    """Return ``_strip``'s strip, or -1 / cells + 2 below / above the plate."""
    if c < -quiet:
        return -1
    if c >= cells + quiet:
        return cells + 2
    return _strip(c, cells)


@njit(cache=True)
def _spread(s, p, r):
    """
    Return P(X + Y <= s) for X, Y uniform on [-p/2, p/2], [-r/2, r/2], p >= r >= 0.

    The share of a pixel's square whose grid coordinate (locally affine, with
    derivatives p and r along the image axes) lies below the pixel centre's plus s.
    """
    a, b = 0.5 * (p - r), 0.5 * (p + r)
    if s <= -b:
        return 0.0
    if s >= b:
        return 1.0
    if s < -a:
        return (s + b) * (s + b) / (2.0 * p * r)
    if s > a:
        return 1.0 - (b - s) * (b - s) / (2.0 * p * r)
    return 0.5 + s / p


@njit(cache=True)
def _shares(c, p, r, s0, s1, cells, quiet, out):
    """
    Fill ``out[s0:s1 + 1]`` with the pixel's share in each of those strips, one axis.

    ``c`` is the pixel centre's coordinate, ``p`` >= ``r`` the magnitudes of its
    derivatives along the image's axes (``_spread``); the strips s0 .. s1 hold the
    pixel's whole extent there. Returns their total (below 1 where the pixel reaches
    off the plate).
    """
    total = 0.0
    below = _spread(_edge(s0, cells, quiet) - c, p, r)
    for s in range(s0, s1 + 1):
        above = _spread(_edge(s + 1, cells, quiet) - c, p, r)
        out[s] = above - below
        total += above - below
        below = above
    return total


@njit(cache=True)
def _plate(img, lab, H, box, quad, label, grid, quiet):
    """
    Paint one plate into ``img`` (and its label into ``lab``), area-sampled.

    The plate is a grid of uniform cells: ``grid`` (cells + 2 square, grey levels), the
    marker's cells in the middle and its quiet border as the outer ring. ``H`` maps
    grid coordinates (u, v) to image px; u, v in [0, cells] span the marker square,
    and the ring reaches ``quiet`` cells past it. Each pixel takes the mean of the
    plate over its own square (and the pixel's previous value where the square
    reaches off the plate), as a camera's pixel integrates the light over its area.
    The map is taken as affine across a pixel, with the plate centre's derivatives
    (the pixel's square spans the same extent of the grid everywhere on the plate),
    and the share of a cell as the product of the shares of its column and its row:
    exact along a cell's sides, and off by up to about ten grey levels (of a step of
    215) where a pixel holds a corner of cells.
    """
    a, b, c = H[0, 0], H[0, 1], H[0, 2]
    d, e, f = H[1, 0], H[1, 1], H[1, 2]
    g, h, k = H[2, 0], H[2, 1], H[2, 2]
    det = a * (e * k - f * h) - b * (d * k - f * g) + c * (d * h - e * g)
    if det == 0.0 or not np.isfinite(det):
        return
    r = 1.0 / det     # H^-1: the adjugate over the determinant
    m0, m1, m2 = (e * k - f * h) * r, (c * h - b * k) * r, (b * f - c * e) * r
    m3, m4, m5 = (f * g - d * k) * r, (a * k - c * g) * r, (c * d - a * f) * r
    m6, m7, m8 = (d * h - e * g) * r, (b * g - a * h) * r, (a * e - b * d) * r
    cells = grid.shape[0] - 2
    lo, hi = -quiet, cells + quiet
    # the derivatives of (u, v) along the image's x and y at the plate's centre, and
    # from them the extent of a pixel's square in the grid: along u, the sum of two
    # uniform spreads pu >= ru (_spread), reaching bu either side of its centre's u
    u = v = 0.5 * cells
    wz = g * u + h * v + k
    cx, cy = (a * u + b * v + c) / wz, (d * u + e * v + f) / wz
    iw = 1.0 / (m6 * cx + m7 * cy + m8)
    ux, uy = (m0 - u * m6) * iw, (m1 - u * m7) * iw
    vx, vy = (m3 - v * m6) * iw, (m4 - v * m7) * iw
    pu, ru = max(abs(ux), abs(uy)), min(abs(ux), abs(uy))
    pv, rv = max(abs(vx), abs(vy)), min(abs(vx), abs(vy))
    bu, bv = 0.5 * (pu + ru), 0.5 * (pv + rv)
    if not (np.isfinite(bu) and np.isfinite(bv)):
        return
    # where a pixel is narrower than every strip, it reaches across one edge at most
    # along each axis: four cells, of a grid ringed with -1 (off the plate: the
    # pixel's own value)
    narrow = min(1.0, quiet)
    four = 2.0 * bu < narrow and 2.0 * bv < narrow
    ringed = np.full((cells + 4, cells + 4), -1.0)
    ringed[1:-1, 1:-1] = grid
    share_u = np.zeros(cells + 2)
    share_v = np.zeros(cells + 2)
    # the pixels whose square can reach the plate: within a pixel of its image, each
    # row visited only across it (_row_span's pixel of margin either side)
    span = _quad_of(H, lo, hi)
    for y in range(box[1], box[3]):
        xa, xb = _row_span(span, y, box[0], box[2], 1.0)
        for x in range(xa, xb):
            wz = m6 * x + m7 * y + m8
            if not wz != 0.0:
                continue
            iw = 1.0 / wz
            u = (m0 * x + m1 * y + m2) * iw
            v = (m3 * x + m4 * y + m5) * iw
            if not (u + bu > lo and u - bu < hi and v + bv > lo and v - bv < hi):
                continue                                  # (also NaN)
            own = np.float64(img[y, x])
            if four:
                # the strips (ringed's index) the square's ends lie in, along u and v
                u0 = _strip_or_off(u - bu, cells, quiet) + 1
                u1 = _strip_or_off(u + bu, cells, quiet) + 1
                v0 = _strip_or_off(v - bv, cells, quiet) + 1
                v1 = _strip_or_off(v + bv, cells, quiet) + 1
                g00, g01 = ringed[v0, u0], ringed[v0, u1]
                g10, g11 = ringed[v1, u0], ringed[v1, u1]
                g00 = own if g00 < 0.0 else g00
                g01 = own if g01 < 0.0 else g01
                g10 = own if g10 < 0.0 else g10
                g11 = own if g11 < 0.0 else g11
                if g00 == g01 and g00 == g10 and g00 == g11:
                    img[y, x] = int(np.rint(g00))
                    continue
                # the shares past the edge above strip 0 (none where both are one)
                wu = 1.0 - _spread(_edge(u0, cells, quiet) - u, pu, ru)
                wv = 1.0 - _spread(_edge(v0, cells, quiet) - v, pv, rv)
                value = (1.0 - wv) * ((1.0 - wu) * g00 + wu * g01) + \
                    wv * ((1.0 - wu) * g10 + wu * g11)
                img[y, x] = int(np.rint(value))
                continue
            # every strip the square reaches into, each with its share
            u0, u1 = _strip(u - bu, cells), _strip(u + bu, cells)
            v0, v1 = _strip(v - bv, cells), _strip(v + bv, cells)
            tu = _shares(u, pu, ru, u0, u1, cells, quiet, share_u)
            tv = _shares(v, pv, rv, v0, v1, cells, quiet, share_v)
            value = (1.0 - tu * tv) * own
            for j in range(v0, v1 + 1):
                for i in range(u0, u1 + 1):
                    value += share_v[j] * share_u[i] * grid[j, i]
            img[y, x] = int(np.rint(min(max(value, 0.0), 255.0)))
    if lab.shape[0] == 0:
        return
    # the label: pixel centres inside the quad (either winding), grown by _GROW px;
    # per edge its unit normal pointing inside and offset
    area = 0.0
    for i in range(4):
        j = (i + 1) % 4
        area += quad[i, 0] * quad[j, 1] - quad[j, 0] * quad[i, 1]
    sign = 1.0 if area >= 0.0 else -1.0
    edges = np.zeros((4, 3))
    for i in range(4):
        j = (i + 1) % 4
        ex, ey = quad[j, 0] - quad[i, 0], quad[j, 1] - quad[i, 1]
        norm = np.sqrt(ex * ex + ey * ey)
        if norm > 0.0:        # (a degenerate edge tests nothing: 0 >= -_GROW)
            nx, ny = -sign * ey / norm, sign * ex / norm
            edges[i] = nx, ny, -(nx * quad[i, 0] + ny * quad[i, 1])
    for y in range(box[1], box[3]):
        xa, xb = _row_span(quad, y, box[0], box[2], 1.0)   # (_GROW, and then some)
        for x in range(xa, xb):
            inside = True
            for i in range(4):
                inside &= edges[i, 0] * x + edges[i, 1] * y + edges[i, 2] >= -_GROW
            lab[y, x] = label if inside else lab[y, x]


@njit(cache=True)
def paint(img, lab, order, segments, thickness, plate_h, boxes, quads, plate_labels,
          grids, plate_grids, quiet, spheres, shades, labels):
    """
    Paint a frame's items into ``img`` (and ``lab``) in ``order``.

    Items 0 .. S-1 are the tube segments, S .. S+P-1 the plates, the rest the spheres;
    every shape as ``camera.TrunkCamera._draw`` describes it.

    Parameters
    ----------
    img : (H, W) uint8
        The image, painted in place.
    lab : (H, W) uint16
        The label image, painted in place; (0, 0) for none.
    order : (n,) int64
        Item indices, farthest first (``paint_order``).
    segments : (S, 4)
        Each segment's ends x0, y0, x1, y1 (px).
    thickness : (S, 2) int64
        Each segment's outer and highlight thickness (px, as cv2.line's).
    plate_h : (P, 3, 3)
        Homography grid coordinates -> image px of each plate (``_plate``).
    boxes : (P, 4) int64
        Image region x0, y0, x1, y1 (ends excluded) each plate is warped into.
    quads : (P, 4, 2)
        Each plate's corners (px), its label's shape.
    plate_labels : (P,) int64
        Each plate's label value.
    grids : (G, C + 2, C + 2)
        Plate grids (``_plate``): grey levels of the C x C marker cells and the ring of
        the quiet border around them.
    plate_grids : (P,) int64
        Each plate's grid in ``grids``.
    quiet : float
        The quiet border's width (cells).
    spheres : (K, 3)
        Each sphere's image centre x, y and radius (px).
    shades : (4,) int64
        Grey levels: tube, tube highlight, sphere, sphere highlight.
    labels : (2,) int64
        Label values of the tube and of the spheres.

    """
    n_seg = segments.shape[0]
    n_plates = plate_h.shape[0]
    with_labels = lab.shape[0] > 0
    for item in order:
        if item < n_seg:
            x0, y0, x1, y1 = segments[item]
            outer, inner = thickness[item, 0], thickness[item, 1]
            _line(img, x0, y0, x1, y1, outer, shades[0])
            _line(img, x0, y0, x1, y1, inner, shades[1])
            if with_labels:
                _line(lab, x0, y0, x1, y1, outer, labels[0])
        elif item < n_seg + n_plates:
            p = item - n_seg
            _plate(img, lab, plate_h[p], boxes[p], quads[p], plate_labels[p],
                   grids[plate_grids[p]], quiet)
        else:
            cx, cy, r = spheres[item - n_seg - n_plates]
            _disc(img, cx, cy, r, shades[2])
            # the highlight: half the radius, a quarter of it up and left
            _disc(img, cx - 0.25 * r, cy - 0.25 * r, 0.5 * r, shades[3])
            if with_labels:
                _disc(lab, cx, cy, r, labels[1])


@njit(cache=True)
def plate_warps(K, R, t, ideal, drawn, sizes, cells, width, height):
    """
    Return, per drawn marker, what ``paint`` takes to draw its plate.

    Parameters
    ----------
    K : (3, 3)
        Intrinsics.
    R, t : (M, 3, 3), (M, 3)
        Every marker's pose in the camera frame.
    ideal : (M, >= 8, 2)
        Every marker's ideal pixels: marker corners (0-3), plate corners (4-7).
    drawn : (P,) int64
        The markers drawn.
    sizes : (M,)
        Marker sides (m).
    cells : int
        Cells along a marker's side.
    width, height : int
        Image size.

    Returns
    -------
    plate_h : (P, 3, 3)
        Homography grid coordinates -> image px: K [r1 r2 t] A, A the grid (u, v),
        u, v in [0, cells] over the marker square, to the marker plane.
    boxes : (P, 4) int64
        Image region x0, y0, x1, y1 (ends excluded): the plate's corners' box, a pixel
        wider (two past the ends), within the image; empty off it or where non-finite.
    quads : (P, 4, 2)
        The plate's corners (px, within +-1e6), its label's shape.

    """
    n = drawn.shape[0]
    plate_h = np.zeros((n, 3, 3))
    boxes = np.zeros((n, 4), np.int64)
    quads = np.empty((n, 4, 2))
    limits = (width, height)
    for j in range(n):
        m = drawn[j]
        for c in range(2):
            lo, hi = np.inf, -np.inf
            finite = True
            for i in range(4, 8):
                v = ideal[m, i, c]
                if np.isnan(v):
                    finite = False
                lo, hi = min(lo, v), max(hi, v)
                quads[j, i - 4, c] = min(max(v, -1e6), 1e6)
            if finite:
                boxes[j, c] = int(min(max(np.floor(lo) - 1.0, 0.0), limits[c]))
                boxes[j, c + 2] = int(min(max(np.ceil(hi) + 2.0, 0.0), limits[c]))
        boxes[j, 2] = max(boxes[j, 2], boxes[j, 0])
        boxes[j, 3] = max(boxes[j, 3], boxes[j, 1])
        # grid (u, v) -> marker plane (step u - half, half - step v, 1): u right and v
        # down from the marker's top-left corner (OpenCV's first)
        step = sizes[m] / cells
        half = 0.5 * sizes[m]
        for r in range(3):
            # row r of K [r1 r2 t]
            p0 = K[r, 0] * R[m, 0, 0] + K[r, 1] * R[m, 1, 0] + K[r, 2] * R[m, 2, 0]
            p1 = K[r, 0] * R[m, 0, 1] + K[r, 1] * R[m, 1, 1] + K[r, 2] * R[m, 2, 1]
            p2 = K[r, 0] * t[m, 0] + K[r, 1] * t[m, 1] + K[r, 2] * t[m, 2]
            plate_h[j, r, 0] = p0 * step
            plate_h[j, r, 1] = -p1 * step
            plate_h[j, r, 2] = -p0 * half + p1 * half + p2
    return plate_h, boxes, quads


@njit(cache=True)
def tube_segments(backbone, R0, x0, K, body_radius, near, scale):
    """
    Return the tube's segments as ``paint`` draws them, from its backbone points.

    Parameters
    ----------
    backbone : (P, 3)
        Backbone points in the base frame (m).
    R0, x0 : (3, 3), (3,)
        Base -> camera: m = R0 X + x0.
    K : (3, 3)
        Intrinsics (skew too); ideal pinhole pixels.
    body_radius : float
        The tube's radius (m).
    near : float
        Points nearer the camera plane (m) end no segment.
    scale : float
        Subpixel steps per pixel: the ends are rounded to 1 / scale px.

    Returns
    -------
    segments : (S, 4)
        Ends x0, y0, x1, y1 (px) of the segments whose two ends lie beyond ``near``.
    thickness : (S, 2) int64
        Outer and highlight thickness (px): the tube's diameter and 0.9 of its radius
        at the mean inverse depth of the ends, at least 1.
    depth : (S,)
        Mean depth of the ends (m).
    extent : (S, 4, 3)
        Bounding points (``paint_order``): the two ends, the second three times.

    """
    P = backbone.shape[0]
    back = np.empty((P, 3))
    ends = np.empty((P, 2))
    inv = np.empty(P)
    ok = np.empty(P, np.bool_)
    lim = 2.0 ** 30
    for i in range(P):
        for r in range(3):
            back[i, r] = R0[r, 0] * backbone[i, 0] + R0[r, 1] * backbone[i, 1] + \
                R0[r, 2] * backbone[i, 2] + x0[r]
        z = back[i, 2]
        ok[i] = z > near
        safe = z if ok[i] else 1.0
        inv[i] = 1.0 / safe
        u, v = pixel_of_normalised(K, back[i, 0] / safe, back[i, 1] / safe)
        u, v = np.rint(u * scale), np.rint(v * scale)
        ends[i, 0] = min(max(u, -lim), lim) / scale
        ends[i, 1] = min(max(v, -lim), lim) / scale
    n = 0
    for i in range(P - 1):
        n += ok[i] and ok[i + 1]
    segments = np.empty((n, 4))
    thickness = np.empty((n, 2), np.int64)
    depth = np.empty(n)
    extent = np.empty((n, 4, 3))
    k = 0
    for i in range(P - 1):
        if not (ok[i] and ok[i + 1]):
            continue
        segments[k, 0], segments[k, 1] = ends[i, 0], ends[i, 1]
        segments[k, 2], segments[k, 3] = ends[i + 1, 0], ends[i + 1, 1]
        r_seg = min(0.5 * K[0, 0] * body_radius * (inv[i + 1] + inv[i]), 1e5)
        thickness[k, 0] = max(1, int(np.rint(2.0 * r_seg)))
        thickness[k, 1] = max(1, int(np.rint(0.9 * r_seg)))
        depth[k] = 0.5 * (back[i + 1, 2] + back[i, 2])
        for c in range(3):
            extent[k, 0, c] = back[i, c]
            extent[k, 1, c] = back[i + 1, c]
            extent[k, 2, c] = back[i + 1, c]
            extent[k, 3, c] = back[i + 1, c]
        k += 1
    return segments, thickness, depth, extent


@njit(cache=True)
def marker_points_in_camera(R0, x0, K, R_base_marker, t_base_marker, points, near):
    """
    Return every marker's pose and points in the camera frame, and their ideal pixels.

    ``points (M, Q, 3)`` are each marker's points in its own frame. Returns R (M, 3, 3)
    and t (M, 3) (marker -> camera), the points (M, Q, 3) in the camera frame, their
    ideal pinhole pixels (M, Q, 2) (a point nearer the camera plane than ``near`` as if
    at (0, 0, 1)), whether points 4-7 (the plate's corners) all lie beyond ``near``
    (M,), and the cosine between each marker's normal and its line of sight (M,).
    """
    M, Q = points.shape[0], points.shape[1]
    R = np.empty((M, 3, 3))
    t = np.empty((M, 3))
    pts = np.empty((M, Q, 3))
    ideal = np.empty((M, Q, 2))
    front = np.empty(M, np.bool_)
    cos_view = np.empty(M)
    for m in range(M):
        for r in range(3):
            for c in range(3):
                R[m, r, c] = R0[r, 0] * R_base_marker[m, 0, c] + \
                    R0[r, 1] * R_base_marker[m, 1, c] + R0[r, 2] * R_base_marker[m, 2, c]
            t[m, r] = R0[r, 0] * t_base_marker[m, 0] + R0[r, 1] * t_base_marker[m, 1] + \
                R0[r, 2] * t_base_marker[m, 2] + x0[r]
        front[m] = True
        for j in range(Q):
            for r in range(3):
                pts[m, j, r] = R[m, r, 0] * points[m, j, 0] + R[m, r, 1] * points[m, j, 1] + \
                    R[m, r, 2] * points[m, j, 2] + t[m, r]
            z = pts[m, j, 2]
            if 4 <= j < 8 and not z > near:
                front[m] = False
            if z > near:
                xn, yn = pts[m, j, 0] / z, pts[m, j, 1] / z
            else:
                xn, yn = 0.0, 0.0
            ideal[m, j, 0], ideal[m, j, 1] = pixel_of_normalised(K, xn, yn)
        dot = R[m, 0, 2] * t[m, 0] + R[m, 1, 2] * t[m, 1] + R[m, 2, 2] * t[m, 2]
        cos_view[m] = -dot / np.sqrt(t[m, 0] ** 2 + t[m, 1] ** 2 + t[m, 2] ** 2)
    return R, t, pts, ideal, front, cos_view


@njit(cache=True)
def view_codes(raw, front, cos_view, width, height, border, min_side, min_cos, codes):
    """
    Return how each camera sees each marker: an index of ``codes`` per marker, (M,).

    ``raw (M, >= 8, 2)`` are the raw pixels of the marker corners (0-3) and the plate
    corners (4-7). ``codes`` gives the values of: seen, outside (a plate corner nearer
    the image edge than ``border`` px), too small (a marker side under ``min_side``
    px), oblique (``cos_view`` under ``min_cos``), facing away (cos_view <= 0 in front),
    behind (``front`` False); the last that holds wins.
    """
    M = raw.shape[0]
    out = np.empty(M, np.int64)
    for m in range(M):
        if not front[m]:
            out[m] = codes[5]
            continue
        if not cos_view[m] > 0.0:
            out[m] = codes[4]
            continue
        if cos_view[m] < min_cos:
            out[m] = codes[3]
            continue
        side = np.inf
        for i in range(4):
            p = (i + 3) % 4
            dx, dy = raw[m, i, 0] - raw[m, p, 0], raw[m, i, 1] - raw[m, p, 1]
            d = np.sqrt(dx * dx + dy * dy)
            if d < side or d != d:                 # a NaN side stays (never too small)
                side = d
        if side < min_side:
            out[m] = codes[2]
            continue
        inside = True
        for i in range(4, 8):
            inside &= raw[m, i, 0] >= border and raw[m, i, 1] >= border and \
                raw[m, i, 0] <= width - 1.0 - border and raw[m, i, 1] <= height - 1.0 - border
        out[m] = codes[0] if inside else codes[1]
    return out


@njit(cache=True)
def robot_step(command, velocity, q, max_velocity, lag, tau_dt, dv_noise, dt, kappa_max):
    """
    Integrate one step of ``trunk_sim.robot.TrunkRobot`` (its docstring has the model).

    The command is clipped to +-max_velocity. The lag takes the velocity from
    ``velocity`` towards the clipped command: ``lag`` is a = exp(-dt / tau) and
    ``tau_dt`` is tau / dt (the mean over the step has (tau / dt)(1 - a)); both 0: no
    lag. ``dv_noise`` is added to the mean velocity. q moves by the mean velocity
    times dt, and each kappa is clipped to +-kappa_max, a clipped joint's velocity
    set to zero.

    Returns (q after the step, the velocity at its end, the mean velocity applied,
    whether the command was clipped, whether a kappa was).
    """
    n = q.shape[0]
    q_new = np.empty(n)
    v_end = np.empty(n)
    applied = np.empty(n)
    clipped_velocity = False
    clipped_kappa = False
    for i in range(n):
        c = min(max(command[i], -max_velocity[i]), max_velocity[i])
        if c != command[i]:
            clipped_velocity = True
        v_end[i] = c + (velocity[i] - c) * lag
        mean = c + (velocity[i] - c) * tau_dt * (1.0 - lag) + dv_noise[i]
        free = q[i] + mean * dt
        limited = free
        if i % 2 == 1:
            k = kappa_max[i // 2]
            limited = min(max(free, -k), k)
        if limited != free:
            clipped_kappa = True
            v_end[i] = 0.0
        q_new[i] = limited
        applied[i] = (limited - q[i]) / dt
    return q_new, v_end, applied, clipped_velocity, clipped_kappa


def warm_up() -> None:
    """Run every kernel of this module once (compiled, or loaded from the cache)."""
    z = np.zeros(2)
    robot_step(z, z, z, np.ones(2), 0.0, 0.0, z, 1e-3, np.ones(1))
    extents = np.zeros((3, 4, 3))
    extents[:, :, 2] = [[1.0], [2.0], [3.0]]
    paint_order(np.array([1.0, 2.0, 3.0]), extents, np.zeros(3), np.array([1], np.int64),
                np.array([[0.0, 0.0, -1.0]]), np.array([[0.0, 0.0, 2.0]]))
    paint_order(np.array([1.0]), extents[:1], np.zeros(1), np.zeros(0, np.int64),
                np.zeros((0, 3)), np.zeros((0, 3)))
    fixed = np.eye(3)
    fixed.flags.writeable = False       # a CameraModel's K, R0 and x0 are read-only
    fixed_x = np.zeros(3)
    fixed_x.flags.writeable = False
    for K, x0 in ((np.eye(3), np.zeros(3)), (fixed, fixed_x)):
        plate_warps(K, np.eye(3).reshape(1, 3, 3), np.array([[0.0, 0.0, 1.0]]),
                    np.zeros((1, 8, 2)), np.zeros(1, np.int64), np.ones(1), 6, 8, 8)
        tube_segments(np.array([[0.0, 0.0, 1.0], [0.0, 0.1, 1.0]]), K, x0, K, 0.01, 1e-3,
                      16.0)
        R, t, pts, ideal, front, cos_view = marker_points_in_camera(
            K, x0, K, np.eye(3).reshape(1, 3, 3), np.array([[0.0, 0.0, 1.0]]),
            np.zeros((1, 13, 3)), 1e-3)
    view_codes(ideal[:, :8], front, cos_view, 8, 8, 1.0, 14.0, 0.2,
               np.arange(6, dtype=np.int64))
    img = np.zeros((8, 8), np.uint8)
    h = np.eye(3).reshape(1, 3, 3)
    for lab in (np.zeros((8, 8), np.uint16), np.zeros((0, 0), np.uint16)):
        paint(img, lab, np.arange(3, dtype=np.int64), np.array([[1.0, 1.0, 6.0, 5.0]]),
              np.array([[3, 1]], np.int64), h, np.array([[0, 0, 4, 4]], np.int64),
              np.array([[[0.0, 0.0], [3.0, 0.0], [3.0, 3.0], [0.0, 3.0]]]),
              np.array([1], np.int64), np.full((1, 4, 4), 200.0),
              np.zeros(1, np.int64), 1.0, np.array([[4.0, 4.0, 2.0]]),
              np.array([1, 2, 3, 4], np.int64), np.array([5, 6], np.int64))
