"""
Compiled kernels of the renderer (numba, ROS-free).

The painting order of a frame's items (``paint_order``) and the painting itself
(``paint``): a few dozen items and a few plates, whose loops, and the per-item OpenCV
calls, cost more in Python than the drawing itself at the camera's rate.
``warm_up()`` runs each kernel once (the machine code is cached, ``cache=True``, see
trunk_kinematics.kernels).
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
def _f32(x):
    """Return x as float32 (OpenCV's warps compute in float32)."""
    return np.float32(x)


@njit(cache=True)
def _quad_of(H, lo, hi):
    """
    Return the image (4, 2) of the texture square [lo, hi]^2 under ``H``.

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
def _tap(atlas, offset, side, x, y, own):
    """Return texel (x, y) of the texture at ``offset``, or ``own`` off the texture."""
    if x >= 0 and y >= 0 and x < side and y < side:
        return np.float32(atlas[offset + y * side + x])
    return own


@njit(cache=True)
def _plate(img, lab, H, box, quad, label, atlas, offset, side):
    """
    Warp one plate's texture into ``img`` (and its label into ``lab``).

    As cv2.warpPerspective (OpenCV 5) with INTER_LINEAR and BORDER_TRANSPARENT does:
    ``H`` maps texture px to image px; each pixel of ``box`` (x0, y0, x1, y1, ends
    excluded) whose source point H^-1 (x, y) (float32, as OpenCV's) lies within 1 px of
    the texture takes the bilinear sample there, rounded, the taps off the texture
    reading the pixel's own value.
    """
    a, b, c = H[0, 0], H[0, 1], H[0, 2]
    d, e, f = H[1, 0], H[1, 1], H[1, 2]
    g, h, k = H[2, 0], H[2, 1], H[2, 2]
    det = a * (e * k - f * h) - b * (d * k - f * g) + c * (d * h - e * g)
    if det == 0.0 or not np.isfinite(det):
        return
    # H^-1 in float32 scalars (the adjugate over the determinant)
    r = 1.0 / det
    m0, m1, m2 = _f32((e * k - f * h) * r), _f32((c * h - b * k) * r), _f32((b * f - c * e) * r)
    m3, m4, m5 = _f32((f * g - d * k) * r), _f32((a * k - c * g) * r), _f32((c * d - a * f) * r)
    m6, m7, m8 = _f32((d * h - e * g) * r), _f32((b * g - a * h) * r), _f32((a * e - b * d) * r)
    top = np.float32(side)
    # the image of the texture square grown by 1 px bounds the pixels drawn: each row
    # is only visited across it (a pixel of margin either side; the test below decides)
    span = _quad_of(H, -1.0, float(side))
    for y in range(box[1], box[3]):
        fy = np.float32(y)
        xa, xb = _row_span(span, y, box[0], box[2], 0.0)
        for x in range(xa, xb):
            fx = np.float32(x)
            wz = m6 * fx + m7 * fy + m8
            u = (m0 * fx + m1 * fy + m2) / wz
            v = (m3 * fx + m4 * fy + m5) / wz
            if not (u > -1.0 and u < top and v > -1.0 and v < top):
                continue                                  # (also NaN)
            sx, sy = int(np.floor(u)), int(np.floor(v))
            ax, ay = u - sx, v - sy
            if 0 <= sx < side - 1 and 0 <= sy < side - 1:     # the 2 x 2 taps inside
                at = offset + sy * side + sx
                t00, t01 = np.float32(atlas[at]), np.float32(atlas[at + 1])
                t10, t11 = np.float32(atlas[at + side]), np.float32(atlas[at + side + 1])
            else:
                own = np.float32(img[y, x])
                t00 = _tap(atlas, offset, side, sx, sy, own)
                t01 = _tap(atlas, offset, side, sx + 1, sy, own)
                t10 = _tap(atlas, offset, side, sx, sy + 1, own)
                t11 = _tap(atlas, offset, side, sx + 1, sy + 1, own)
            value = (1 - ay) * ((1 - ax) * t00 + ax * t01) + ay * ((1 - ax) * t10 + ax * t11)
            img[y, x] = int(np.rint(value))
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
          atlas, textures, spheres, shades, labels):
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
        Homography texture px -> image px of each plate.
    boxes : (P, 4) int64
        Image region x0, y0, x1, y1 (ends excluded) each plate is warped into.
    quads : (P, 4, 2)
        Each plate's corners (px), its label's shape.
    plate_labels : (P,) int64
        Each plate's label value.
    atlas : (A,) uint8
        The textures, square, row-major, one after another.
    textures : (P, 2) int64
        Each plate's texture: its offset in ``atlas`` and its side (px).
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
            _plate(img, lab, plate_h[p], boxes[p], quads[p], plate_labels[p], atlas,
                   textures[p, 0], textures[p, 1])
        else:
            cx, cy, r = spheres[item - n_seg - n_plates]
            _disc(img, cx, cy, r, shades[2])
            # the highlight: half the radius, a quarter of it up and left
            _disc(img, cx - 0.25 * r, cy - 0.25 * r, 0.5 * r, shades[3])
            if with_labels:
                _disc(lab, cx, cy, r, labels[1])


@njit(cache=True)
def plate_warps(K, R, t, ideal, drawn, sizes, cell_px, textures, width, height):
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
    cell_px : (L,) int64
        A marker's side in texture px at each texture level (cells times px a cell).
    textures : (M, L, 3) int64
        Per marker and level: texture offset in the atlas, side, border (side 0: not
        made yet).
    width, height : int
        Image size.

    Returns
    -------
    level : (P,) int64
        The texture level: the finest whose marker side is no smaller than the
        marker's in the image (its largest coordinate extent along a side).
    plate_h : (P, 3, 3)
        Homography texture px -> image px: K [r1 r2 t] A, A texture px -> marker plane.
    boxes : (P, 4) int64
        Image region x0, y0, x1, y1 (ends excluded): the plate's corners' box, a pixel
        wider (two past the ends), within the image; empty off it or where non-finite.
    quads : (P, 4, 2)
        The plate's corners (px, within +-1e6), its label's shape.
    tex : (P, 2) int64
        Texture offset and side; side 0 where that level's texture is not made yet
        (then make it and call again).

    """
    n = drawn.shape[0]
    n_levels = cell_px.shape[0]
    level = np.empty(n, np.int64)
    plate_h = np.zeros((n, 3, 3))
    boxes = np.zeros((n, 4), np.int64)
    quads = np.empty((n, 4, 2))
    tex = np.empty((n, 2), np.int64)
    limits = (width, height)
    for j in range(n):
        m = drawn[j]
        side = 1.0
        for i in range(4):
            for c in range(2):
                d = abs(ideal[m, (i + 1) % 4, c] - ideal[m, i, c])
                side = np.nan if np.isnan(d) or np.isnan(side) else max(side, d)
        lv = 0
        while lv < n_levels - 1 and not cell_px[lv] >= side:   # (NaN: the coarsest)
            lv += 1
        level[j] = lv
        offset, tside, border = textures[m, lv, 0], textures[m, lv, 1], textures[m, lv, 2]
        tex[j, 0], tex[j, 1] = offset, tside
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
        # texture px (x, y) -> marker plane (step x - off, off - step y, 1)
        step = sizes[m] / cell_px[lv]
        off = 0.5 * sizes[m] + (border - 0.5) * step
        for r in range(3):
            # row r of K [r1 r2 t]
            p0 = K[r, 0] * R[m, 0, 0] + K[r, 1] * R[m, 1, 0] + K[r, 2] * R[m, 2, 0]
            p1 = K[r, 0] * R[m, 0, 1] + K[r, 1] * R[m, 1, 1] + K[r, 2] * R[m, 2, 1]
            p2 = K[r, 0] * t[m, 0] + K[r, 1] * t[m, 1] + K[r, 2] * t[m, 2]
            plate_h[j, r, 0] = p0 * step
            plate_h[j, r, 1] = -p1 * step
            plate_h[j, r, 2] = -p0 * off + p1 * off + p2
    return level, plate_h, boxes, quads, tex


def warm_up() -> None:
    """Run every kernel of this module once (compiled, or loaded from the cache)."""
    extents = np.zeros((3, 4, 3))
    extents[:, :, 2] = [[1.0], [2.0], [3.0]]
    paint_order(np.array([1.0, 2.0, 3.0]), extents, np.zeros(3), np.array([1], np.int64),
                np.array([[0.0, 0.0, -1.0]]), np.array([[0.0, 0.0, 2.0]]))
    paint_order(np.array([1.0]), extents[:1], np.zeros(1), np.zeros(0, np.int64),
                np.zeros((0, 3)), np.zeros((0, 3)))
    textures = np.zeros((1, 2, 3), np.int64)
    textures[0, 0] = 0, 4, 1
    fixed = np.eye(3)
    fixed.flags.writeable = False       # a CameraModel's K is read-only
    for K in (np.eye(3), fixed):
        plate_warps(K, np.eye(3).reshape(1, 3, 3), np.array([[0.0, 0.0, 1.0]]),
                    np.zeros((1, 8, 2)), np.zeros(1, np.int64), np.ones(1),
                    np.array([6, 12], np.int64), textures, 8, 8)
    img = np.zeros((8, 8), np.uint8)
    h = np.eye(3).reshape(1, 3, 3)
    for lab in (np.zeros((8, 8), np.uint16), np.zeros((0, 0), np.uint16)):
        paint(img, lab, np.arange(3, dtype=np.int64), np.array([[1.0, 1.0, 6.0, 5.0]]),
              np.array([[3, 1]], np.int64), h, np.array([[0, 0, 4, 4]], np.int64),
              np.array([[[0.0, 0.0], [3.0, 0.0], [3.0, 3.0], [0.0, 3.0]]]),
              np.array([1], np.int64), np.full(16, 200, np.uint8),
              np.array([[0, 4]], np.int64), np.array([[4.0, 4.0, 2.0]]),
              np.array([1, 2, 3, 4], np.int64), np.array([5, 6], np.int64))
