"""
Compiled kernels of the shape fit and the state filter (numba, ROS-free).

The corner residuals with their Jacobian through the model and the cameras, and the
whole Levenberg-Marquardt fit of ``MultiCameraEstimator`` as one compiled function
over the packed observations (the arrays of ``estimator._Pack``). They walk the chain
with trunk_kinematics' kernels. ``warm_up()`` runs each once (see
trunk_kinematics.kernels: the machine code is cached, ``cache=True``).

Packed observations of V markers: ``sections (V,)`` (1..N), ``local (V, 4, 3)`` the
corners in their end frames, ``meas (V, 4, 2)`` undistorted pixels, ``KR (V, 3, 3)``
and ``Kx (V, 3)``: K R0 and K x0 of each marker's camera (``p = KR X + Kx``),
``weight (V,)``: corner_sigma over the marker's own corner sigma.

The state filter's correction (``kalman_update``) and its published uncertainty
(``filter_output``) are here too: a frame set's filter work is a few small matrix
products, whose numpy calls cost more than the arithmetic.
"""

import math

from numba import njit
import numpy as np
from trunk_kinematics import kernels as _kin


@njit(cache=True)
def residuals_jacobian(q, lengths, sections, local, meas, KR, Kx, weight, n_cols,
                       with_jacobian):
    """
    Return the weighted corner residuals (8 V,) and their Jacobian (8 V, n_cols) at q.

    Residual 2 (4 v + i) + (0, 1) is corner i of marker v's projection minus its
    measurement (px) times weight[v]; the Jacobian holds the first ``n_cols`` joints'
    columns (shape (0, n_cols) without it).
    """
    V = sections.shape[0]
    T = _kin.chain_frames(q, lengths)
    secs = np.empty(4 * V, np.int64)
    for v in range(V):
        for i in range(4):
            secs[4 * v + i] = sections[v]
    X, JX = _kin.points_jacobian(q, lengths, T, secs, local.reshape(4 * V, 3),
                                 with_jacobian)
    r = np.empty(8 * V)
    J = np.zeros((8 * V if with_jacobian else 0, n_cols))
    for v in range(V):
        for i in range(4):
            k = 4 * v + i
            p0 = Kx[v, 0] + KR[v, 0, 0] * X[k, 0] + KR[v, 0, 1] * X[k, 1] + KR[v, 0, 2] * X[k, 2]
            p1 = Kx[v, 1] + KR[v, 1, 0] * X[k, 0] + KR[v, 1, 1] * X[k, 1] + KR[v, 1, 2] * X[k, 2]
            w = Kx[v, 2] + KR[v, 2, 0] * X[k, 0] + KR[v, 2, 1] * X[k, 1] + KR[v, 2, 2] * X[k, 2]
            u = p0 / w
            vv = p1 / w
            wt = weight[v]
            r[2 * k] = (u - meas[v, i, 0]) * wt
            r[2 * k + 1] = (vv - meas[v, i, 1]) * wt
            if with_jacobian:
                # d(u, v) = (dp_xy - (u, v) dp_z) / w, dp = KR dX
                for j in range(min(n_cols, 2 * secs[k])):
                    d0 = KR[v, 0, 0] * JX[k, 0, j] + KR[v, 0, 1] * JX[k, 1, j] + \
                        KR[v, 0, 2] * JX[k, 2, j]
                    d1 = KR[v, 1, 0] * JX[k, 0, j] + KR[v, 1, 1] * JX[k, 1, j] + \
                        KR[v, 1, 2] * JX[k, 2, j]
                    d2 = KR[v, 2, 0] * JX[k, 0, j] + KR[v, 2, 1] * JX[k, 1, j] + \
                        KR[v, 2, 2] * JX[k, 2, j]
                    J[2 * k, j] = (d0 - u * d2) * wt / w
                    J[2 * k + 1, j] = (d1 - vv * d2) * wt / w
    return r, J


@njit(cache=True)
def posterior(q, lengths, sections, local, meas, KR, Kx, weight, na, prior, var,
              n_active):
    """
    Return a fit's figures at q: its RMS, each marker's, the covariance, the stds.

    The pack's arrays as residuals_jacobian takes them. Returns the RMS corner error
    (px, unweighted), each marker's weighted RMS (V,), the covariance of the first
    ``na`` joints, var (J^T J + diag(prior^2))^-1 with J the weighted residuals'
    Jacobian, whether it exists and is finite, and then (else inf) the section ends'
    position and chord stds (n_active,) (section_stds).
    """
    r, J = residuals_jacobian(q, lengths, sections, local, meas, KR, Kx, weight, na, True)
    V = sections.shape[0]
    marker = np.empty(V)
    total = 0.0
    for v in range(V):
        acc = 0.0
        for k in range(8 * v, 8 * v + 8):
            acc += r[k] * r[k]
        marker[v] = math.sqrt(acc / 4.0)
        total += acc / (weight[v] * weight[v])
    rms = math.sqrt(total / (4.0 * V))
    JtJ = np.zeros((na, na))
    for i in range(na):
        JtJ[i, i] = prior[i] * prior[i]
        for j in range(i, na):
            acc = 0.0
            for k in range(J.shape[0]):
                acc += J[k, i] * J[k, j]
            JtJ[i, j] += acc
            JtJ[j, i] = JtJ[i, j]
    cov = np.empty((na, na))
    ok = True
    unit = np.zeros(na)
    for j in range(na):
        unit[:] = 0.0
        unit[j] = 1.0
        col, solved = _solve(JtJ, unit)
        ok = ok and solved
        for i in range(na):
            cov[i, j] = col[i] * var
            ok = ok and math.isfinite(cov[i, j])
    pos_std = np.full(n_active, np.inf)
    chord_std = np.full(n_active, np.inf)
    if ok:
        pos_std, chord_std = section_stds(q, lengths, cov, n_active)
    return rms, marker, cov, ok, pos_std, chord_std


@njit(cache=True)
def _huber_cost(r, x, x_prior, P2, fs):
    """Return the Huber cost (scale fs px per corner) plus the weak prior's."""
    cost = 0.0
    for k in range(r.shape[0] // 2):
        e2 = r[2 * k] * r[2 * k] + r[2 * k + 1] * r[2 * k + 1]
        e = math.sqrt(e2)
        cost += e2 if e <= fs else 2.0 * fs * e - fs * fs
    for j in range(x.shape[0]):
        d = x[j] - x_prior[j]
        cost += P2[j] * d * d
    return cost


@njit(cache=True)
def _solve(A, b):
    """Return x of A x = b (Gaussian elimination, partial pivoting); ok False if singular."""
    n = b.shape[0]
    M = A.copy()
    x = b.copy()
    scale = 0.0
    for i in range(n):
        for j in range(n):
            scale = max(scale, abs(M[i, j]))
    for c in range(n):
        p = c
        for i in range(c + 1, n):
            if abs(M[i, c]) > abs(M[p, c]):
                p = i
        if not abs(M[p, c]) > 1e-300 + 1e-15 * scale:
            return x, False
        if p != c:
            for j in range(n):
                M[c, j], M[p, j] = M[p, j], M[c, j]
            x[c], x[p] = x[p], x[c]
        for i in range(c + 1, n):
            f = M[i, c] / M[c, c]
            if f != 0.0:
                for j in range(c, n):
                    M[i, j] -= f * M[c, j]
                x[i] -= f * x[c]
    for c in range(n - 1, -1, -1):
        acc = x[c]
        for j in range(c + 1, n):
            acc -= M[c, j] * x[j]
        x[c] = acc / M[c, c]
    return x, True


@njit(cache=True)
def levenberg_marquardt(x0, q_work, lengths, sections, local, meas, KR, Kx, weight, lo, hi,
                        prior_scale, x_prior, fs, min_drop, max_iterations):
    """
    Minimise the Huber-weighted corner error over the first x0.size joints of q.

    Iteratively reweighted normal equations (Huber of scale ``fs`` px per corner), the
    weak prior ``prior_scale`` (px per unit of x) about ``x_prior``, bounds lo..hi;
    the other joints keep their values in ``q_work``. Converged when a step lowers the
    cost (px^2) by less than 1e-10 of it or by less than ``min_drop``, or moves x by
    less than 1e-10 (rad, and kappa l), or when no step lowers it at all (a stationary
    point); not converged when the iterations run out. Returns ``(x, iterations,
    converged)``; ``q_work`` holds x.
    """
    na = x0.shape[0]
    P2 = prior_scale * prior_scale
    x = x0.copy()
    q_work[:na] = x
    r, J = residuals_jacobian(q_work, lengths, sections, local, meas, KR, Kx, weight,
                              na, True)
    cost = _huber_cost(r, x, x_prior, P2, fs)
    lam = 1e-4
    converged = False
    it = 0
    m = r.shape[0]
    A = np.empty((na, na))
    g = np.empty(na)
    for it in range(1, max_iterations + 1):
        # Huber weights per corner, the normal equations J^T W J + P2, J^T W r + prior
        A[:, :] = 0.0
        for j in range(na):
            A[j, j] = P2[j]
            g[j] = P2[j] * (x[j] - x_prior[j])
        for k in range(m // 2):
            e = math.sqrt(r[2 * k] * r[2 * k] + r[2 * k + 1] * r[2 * k + 1])
            w = 1.0 if e <= fs else fs / max(e, 1e-12)
            for row in range(2 * k, 2 * k + 2):
                for a in range(na):
                    wa = w * J[row, a]
                    if wa != 0.0:
                        g[a] += wa * r[row]
                        for b in range(na):
                            A[a, b] += wa * J[row, b]
        improved = False
        x_new = x
        r_new, J_new, c_new = r, J, cost
        for _ in range(8):
            D = A.copy()
            for j in range(na):
                D[j, j] += lam * (A[j, j] + 1e-12)
            step, ok = _solve(D, -g)
            if not ok:
                lam *= 10.0
                continue
            x_new = np.minimum(np.maximum(x + step, lo), hi)
            q_work[:na] = x_new
            r_new, J_new = residuals_jacobian(q_work, lengths, sections, local, meas, KR,
                                              Kx, weight, na, True)
            c_new = _huber_cost(r_new, x_new, x_prior, P2, fs)
            if c_new <= cost:
                improved = True
                break
            lam *= 10.0
        if not improved:
            q_work[:na] = x
            # no step lowers the cost, however damped: a stationary point (whether it
            # is the right one is for the data to tell: the markers' RMS)
            converged = True
            break
        moved = np.max(np.abs((x_new - x) * prior_scale / prior_scale[0]))
        drop = cost - c_new
        x, cost, r, J = x_new, c_new, r_new, J_new
        lam = max(lam * 0.1, 1e-12)
        if moved < 1e-10 or drop <= 1e-10 * max(cost, 1e-300) or drop <= min_drop or \
                cost < 1e-18:
            converged = True
            break
    q_work[:na] = x
    return x, it, converged


@njit(cache=True)
def section_stds(q, lengths, cov, n_active):
    """
    Return the posterior std of each section end's position and of its own chord.

    ``cov (na, na)`` is the covariance of q's first na joints. Returns ``pos_std
    (n_active,)``: sqrt(trace(J cov J^T)) of the end position in base (m), and
    ``chord_std (n_active,)``: the same of the section's chord in its start frame, a
    function of (phi_s, kappa_s) alone: its own shape.
    """
    na = cov.shape[0]
    T = _kin.chain_frames(q, lengths)
    sections = np.arange(1, n_active + 1)
    _, Jo = _kin.points_jacobian(q, lengths, T, sections, np.zeros((n_active, 3)), True)
    pos_std = np.empty(n_active)
    chord_std = np.empty(n_active)
    Jc = np.zeros((3, 2))
    for s in range(n_active):
        acc = 0.0
        for a in range(3):
            for i in range(min(na, 2 * s + 2)):
                for j in range(min(na, 2 * s + 2)):
                    acc += Jo[s, a, i] * cov[i, j] * Jo[s, a, j]
        pos_std[s] = math.sqrt(max(acc, 0.0))
        chord = np.zeros(3)
        for a in range(3):
            for b in range(3):
                chord[a] += T[s, b, a] * (T[s + 1, b, 3] - T[s, b, 3])
        length = lengths[s]
        theta = q[2 * s + 1] * length
        phi = q[2 * s]
        dx = length * length * _kin.df_scalar(theta)
        # d chord / d phi_s (a turn about the start frame's z) and d chord / d kappa_s
        Jc[0, 0], Jc[1, 0], Jc[2, 0] = -chord[1], chord[0], 0.0
        Jc[0, 1], Jc[1, 1] = math.cos(phi) * dx, math.sin(phi) * dx
        Jc[2, 1] = length * length * _kin.dg_scalar(theta)
        acc = 0.0
        for a in range(3):
            for i in range(2):
                for j in range(2):
                    acc += Jc[a, i] * cov[2 * s + i, 2 * s + j] * Jc[a, j]
        chord_std[s] = math.sqrt(max(acc, 0.0))
    return pos_std, chord_std


# ------------------------------------------------------------------ detection
_NEXT = (1, 2, 3, 0)
_PREV = (3, 0, 1, 2)


@njit(cache=True, inline='always')
def _interpolate(img, x0, y0, fx, fy):
    """Return the bilinear value between pixels (x0, y0) and (x0 + 1, y0 + 1) at fx, fy."""
    a = float(img[y0, x0])
    b = float(img[y0, x0 + 1])
    c = float(img[y0 + 1, x0])
    d = float(img[y0 + 1, x0 + 1])
    top = a + fx * (b - a)
    return top + fy * (c + fx * (d - c) - top)


@njit(cache=True, inline='always')
def _bilinear(img, x, y, h, w):
    """Return the (H, W) image bilinearly at (x, y), clamped to the border (see below)."""
    xc = min(max(x, 0.0), w - 1.0)
    yc = min(max(y, 0.0), h - 1.0)
    # the top-left pixel of the 2 x 2 neighbourhood, one short of the last row and
    # column so that its right and lower neighbours exist
    x0 = min(int(xc), w - 2)
    y0 = min(int(yc), h - 2)
    return _interpolate(img, x0, y0, xc - x0, yc - y0)


@njit(cache=True, inline='always')
def _bilinear_inside(img, x, y):
    """
    Return _bilinear's value at (x, y) within 0 <= x < W - 1, 0 <= y < H - 1.

    Without the clamps, which are identities there.
    """
    x0 = int(x)
    y0 = int(y)
    return _interpolate(img, x0, y0, x - x0, y - y0)


@njit(cache=True)
def sample_bilinear(img, x, y):
    """
    Sample an image bilinearly at points ``x, y`` (1-D, pixel centres at integers).

    Points outside the image take the nearest border value; returns float32 (P,).
    """
    h, w = img.shape
    out = np.empty(x.shape[0], np.float32)
    for i in range(x.shape[0]):
        out[i] = _bilinear(img, x[i], y[i], h, w)
    return out


@njit(cache=True)
def _median(a):
    """Return the median of a 1-D array (the mean of the two middle values)."""
    s = np.sort(a)
    n = s.shape[0]
    return 0.5 * (s[(n - 1) // 2] + s[n // 2])


@njit(cache=True)
def edge_pass(img, c, half_width, step, end_margin, samples):
    """
    Sample edge profiles around quads and fit lines: one sample-fit-intersect pass.

    ``c (M, 4, 2)`` corners in order around each quad. Along each side, ``samples``
    profiles of +- ``half_width`` px every ``step`` px across the edge (outwards),
    ``end_margin`` px clear of the corners; each profile's edge point is the centroid
    of its positive steps; the profiles whose step is at least a quarter of the quad's
    median step carry a weighted line fit per side (major axis of the scatter); the
    new corners are the intersections of adjacent lines.

    Returns the new corners (M, 4, 2), the profiles (M, 4, k, m) (inside to outside,
    float32), the edge points' distances from their lines (M, 4, k) with their weights
    (M, 4, k), the side lengths (M, 4) and the line intersections' determinants (M, 4).
    """
    offsets = np.arange(-half_width, half_width + 1e-9, step)
    n_off = offsets.shape[0]
    mid = 0.5 * (offsets[1:] + offsets[:-1])
    k = samples
    M = c.shape[0]
    prof = np.empty((M, 4, k, n_off), np.float32)
    off_line = np.zeros((M, 4, k))
    wts = np.zeros((M, 4, k))
    length = np.empty((M, 4))
    det = np.empty((M, 4))
    out = np.empty((M, 4, 2))
    h, w = img.shape
    tot = np.empty((4, k))
    base = np.empty((4, k, 2))
    nrm = np.empty((4, 2))
    edge_off = np.empty((4, k))
    n_line = np.empty((4, 2))
    dist = np.empty(4)
    for q in range(M):
        cx = 0.25 * (c[q, 0, 0] + c[q, 1, 0] + c[q, 2, 0] + c[q, 3, 0])
        cy = 0.25 * (c[q, 0, 1] + c[q, 1, 1] + c[q, 2, 1] + c[q, 3, 1])
        for i in range(4):
            ax, ay = c[q, i, 0], c[q, i, 1]
            dx, dy = c[q, _NEXT[i], 0] - ax, c[q, _NEXT[i], 1] - ay
            ln = math.sqrt(dx * dx + dy * dy)
            length[q, i] = ln
            tx, ty = dx / max(ln, 1e-9), dy / max(ln, 1e-9)
            nx, ny = -ty, tx
            # normals point outwards
            if (cx - ax) * nx + (cy - ay) * ny > 0.0:
                nx, ny = -nx, -ny
            nrm[i, 0], nrm[i, 1] = nx, ny
            for j in range(k):
                u = j / (k - 1) if k > 1 else 0.0
                sl = end_margin + u * (ln - 2.0 * end_margin)
                bx, by = ax + sl * tx, ay + sl * ty
                base[i, j, 0], base[i, j, 1] = bx, by
                # sampled in place (a sample costs more than its arithmetic when the
                # profile goes through an array and a call); a profile whose two ends
                # lie inside the image is sampled without _bilinear's clamps, which
                # change nothing there (a fifth of the pass)
                xa, ya = bx + offsets[0] * nx, by + offsets[0] * ny
                xb, yb = bx + offsets[n_off - 1] * nx, by + offsets[n_off - 1] * ny
                inside = (0.0 <= xa < w - 1.0 and 0.0 <= xb < w - 1.0 and
                          0.0 <= ya < h - 1.0 and 0.0 <= yb < h - 1.0)
                acc = 0.0
                acc_mid = 0.0
                prev = 0.0
                for o in range(n_off):
                    xs = bx + offsets[o] * nx
                    ys = by + offsets[o] * ny
                    if inside:
                        raw = _bilinear_inside(img, xs, ys)
                    else:
                        raw = _bilinear(img, xs, ys, h, w)
                    val = float(np.float32(raw))
                    prof[q, i, j, o] = val
                    if o > 0:
                        step_up = max(val - prev, 0.0)
                        acc += step_up
                        acc_mid += step_up * mid[o - 1]
                    prev = val
                tot[i, j] = acc
                edge_off[i, j] = acc_mid / max(acc, 1e-9)
        # profiles with a step of at least a quarter of the quad's median step carry
        # the fit (a threshold relative to the quad's contrast)
        level = _median(tot.reshape(4 * k))
        for i in range(4):
            wsum = 0.0
            mx = 0.0
            my = 0.0
            for j in range(k):
                t = tot[i, j]
                wj = t if (t > 0.25 * level and t > 0.0) else 0.0
                wts[q, i, j] = wj
                ex = base[i, j, 0] + edge_off[i, j] * nrm[i, 0]
                ey = base[i, j, 1] + edge_off[i, j] * nrm[i, 1]
                wsum += wj
                mx += wj * ex
                my += wj * ey
            wsum = max(wsum, 1e-9)
            mx /= wsum
            my /= wsum
            sxx = 0.0
            syy = 0.0
            sxy = 0.0
            for j in range(k):
                ex = base[i, j, 0] + edge_off[i, j] * nrm[i, 0] - mx
                ey = base[i, j, 1] + edge_off[i, j] * nrm[i, 1] - my
                wj = wts[q, i, j]
                sxx += wj * ex * ex
                syy += wj * ey * ey
                sxy += wj * ex * ey
            # direction of the fitted line: major axis of the 2 x 2 scatter
            ang = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
            lx, ly = -math.sin(ang), math.cos(ang)
            n_line[i, 0], n_line[i, 1] = lx, ly
            for j in range(k):
                ex = base[i, j, 0] + edge_off[i, j] * nrm[i, 0] - mx
                ey = base[i, j, 1] + edge_off[i, j] * nrm[i, 1] - my
                off_line[q, i, j] = ex * lx + ey * ly
            dist[i] = lx * mx + ly * my
        for i in range(4):
            p = _PREV[i]                      # the side ending at corner i, and its own
            n1x, n1y, d1 = n_line[p, 0], n_line[p, 1], dist[p]
            n2x, n2y, d2 = n_line[i, 0], n_line[i, 1], dist[i]
            dt = n1x * n2y - n1y * n2x
            det[q, i] = dt
            safe = dt if abs(dt) > 1e-6 else 1.0
            out[q, i, 0] = (d1 * n2y - n1y * d2) / safe
            out[q, i, 1] = (n1x * d2 - d1 * n2x) / safe
    return out, prof, off_line, wts, length, det


@njit(cache=True)
def quad_checks(prof, off_line, w, length, det, c, c_in, end_margin, min_contrast,
                min_side_step, max_end_slope, max_profile_residual, max_line_residual,
                max_shift):
    """
    Check the last edge pass of M quads (see detection.refine_quads for the limits).

    Per quad, from the profiles ``prof (M, 4, k, m)``: its contrast (median step of
    the profiles), dark and bright (medians of the side means' ends), the RMS of the
    profiles about their side's mean over the contrast, and the RMS distance of the
    edge points from their lines (worst side). Returns ``failed (M,)``: the first
    failed check, 1-based in refine_quads' order (0: passed), and those figures.
    """
    M, _, k, m = prof.shape
    failed = np.zeros(M, np.int64)
    contrast = np.empty(M)
    dark = np.empty(M)
    bright = np.empty(M)
    prof_res = np.empty(M)
    line_res = np.empty(M)
    side = np.empty((4, m))
    steps = np.empty(4 * k)
    ends = np.empty((2, 4))
    for q in range(M):
        for i in range(4):
            for o in range(m):
                acc = 0.0
                for j in range(k):
                    acc += prof[q, i, j, o]
                side[i, o] = acc / k
            for j in range(k):
                steps[i * k + j] = float(prof[q, i, j, m - 1]) - float(prof[q, i, j, 0])
            ends[0, i], ends[1, i] = side[i, 0], side[i, m - 1]
        contrast[q] = _median(steps)
        dark[q] = _median(ends[0])
        bright[q] = _median(ends[1])
        scale = max(contrast[q], 1e-9)
        acc = 0.0
        for i in range(4):
            for j in range(k):
                for o in range(m):
                    d = prof[q, i, j, o] - side[i, o]
                    acc += d * d
        prof_res[q] = math.sqrt(acc / (4 * k * m)) / scale
        worst = 0.0
        for i in range(4):
            wsum = 0.0
            acc = 0.0
            for j in range(k):
                wsum += w[q, i, j]
                acc += w[q, i, j] * off_line[q, i, j] ** 2
            worst = max(worst, acc / max(wsum, 1e-9))
        line_res[q] = math.sqrt(worst)
        too_small = weak = incomplete = degenerate = False
        for i in range(4):
            too_small |= length[q, i] <= 2.0 * end_margin + 2.0
            weak |= side[i, m - 1] - side[i, 0] < min_side_step * contrast[q]
            peak = -math.inf
            for o in range(m - 1):
                peak = max(peak, side[i, o + 1] - side[i, o])
            peak = max(peak, 1e-9)
            end_slope = max(side[i, 1] - side[i, 0], side[i, m - 1] - side[i, m - 2]) / peak
            incomplete |= end_slope > max_end_slope
            degenerate |= abs(det[q, i]) <= 1e-6
            degenerate |= not (math.isfinite(c[q, i, 0]) and math.isfinite(c[q, i, 1]))
        shift = 0.0
        for i in range(4):
            for a in range(2):
                shift = max(shift, abs(c[q, i, a] - c_in[q, i, a]))
        checks = (too_small, not contrast[q] >= min_contrast, weak, incomplete,
                  not prof_res[q] <= max_profile_residual,
                  not line_res[q] <= max_line_residual, degenerate, shift > max_shift)
        for n_check in range(8):
            if checks[n_check]:
                failed[q] = n_check + 1
                break
    return failed, contrast, dark, bright, prof_res, line_res


@njit(cache=True)
def refine(img, c_in, pull_in, passes, half_width, step, end_margin, samples,
           min_contrast, min_side_step, max_end_slope, max_profile_residual,
           max_line_residual, max_shift):
    """
    Refine M quads (M, 4, 2) by edge passes and check the last (detection.refine_quads).

    With ``pull_in`` > 0 a first pass of +- pull_in px profiles (step 0.5, half as many
    per side), then ``passes`` fine ones. Returns the corners (the input's where a quad
    failed), the failed check per quad (0: passed; quad_checks), its contrast, dark,
    bright, profile and line residuals, and how far the last pass moved its corners
    (px, the largest).
    """
    c = c_in.copy()
    c_last = c
    if pull_in > 0.0:
        c, prof, off_line, w, length, det = edge_pass(img, c, pull_in, 0.5, end_margin,
                                                      max(samples // 2, 3))
    for _ in range(max(passes, 1)):
        c_last = c
        c, prof, off_line, w, length, det = edge_pass(img, c, half_width, step,
                                                      end_margin, samples)
    M = c.shape[0]
    last_move = np.zeros(M)
    for q in range(M):
        for i in range(4):
            for a in range(2):
                last_move[q] = max(last_move[q], abs(c[q, i, a] - c_last[q, i, a]))
    failed, contrast, dark, bright, prof_res, line_res = quad_checks(
        prof, off_line, w, length, det, c, c_in, end_margin, min_contrast, min_side_step,
        max_end_slope, max_profile_residual, max_line_residual, max_shift)
    for q in range(M):
        if failed[q] != 0:
            c[q] = c_in[q]
    return c, failed, contrast, dark, bright, prof_res, line_res, last_move


@njit(cache=True)
def _take(quads, idx, n):
    """Return the quads (n, 4, 2) of the first n indices of ``idx``, copied."""
    out = np.empty((n, 4, 2))
    for k in range(n):
        out[k] = quads[idx[k]]
    return out


@njit(cache=True)
def track_quads(img, quads, held, expected, cell_uv, min_side, pull_in, half_width,
                step, end_margin, samples, min_contrast, min_side_step, max_end_slope,
                max_profile_residual, max_line_residual, settled, max_bit_errors):
    """
    Confirm and refine M predicted quads (MarkerDetector.track): corners and outcomes.

    Each quad is checked (quad_problem). One with ``held[m]`` is refined by the fine
    passes from its prediction and, where those fail or moved a corner more than
    ``settled`` px in their last pass, again with the wide first pass (``pull_in``);
    one without starts with the wide pass. Then its cells are read against
    ``expected (M, n)``. Returns the corners (M, 4, 2) and per quad its outcome: 0
    confirmed, 1-4 quad_problem's code, 5-12 the failed check of the refinement
    (quad_checks' 1-8, plus 4), 13 more than ``max_bit_errors`` cells misread.
    """
    h, w = img.shape
    M = quads.shape[0]
    code = np.zeros(M, np.int64)
    out = quads.copy()
    rows = np.empty(M, np.int64)
    n = 0
    for q in range(M):
        code[q] = quad_problem(quads[q], w, h, min_side)
        if code[q] == 0:
            rows[n] = q
            n += 1
    if n == 0:
        return out, code
    rows = rows[:n]
    c_in = _take(quads, rows, n)
    c = c_in.copy()
    failed = np.zeros(n, np.int64)
    dark = np.zeros(n)
    bright = np.zeros(n)
    wide = np.empty(n, np.int64)
    n_wide = 0
    fine = np.empty(n, np.int64)
    n_fine = 0
    for k in range(n):
        if held[rows[k]]:
            fine[n_fine] = k
            n_fine += 1
        else:
            wide[n_wide] = k
            n_wide += 1
    if n_fine:
        c1, failed1, _, dark1, bright1, _, _, move = refine(
            img, _take(c_in, fine, n_fine), 0.0, 2, half_width, step, end_margin, samples,
            min_contrast, min_side_step, max_end_slope, max_profile_residual,
            max_line_residual, pull_in)
        for a in range(n_fine):
            k = fine[a]
            c[k] = c1[a]
            failed[k] = failed1[a]
            dark[k] = dark1[a]
            bright[k] = bright1[a]
            if failed1[a] != 0 or move[a] > settled:
                wide[n_wide] = k
                n_wide += 1
    if n_wide:
        c2, failed2, _, dark2, bright2, _, _, _ = refine(
            img, _take(c_in, wide, n_wide), pull_in, 2, half_width, step, end_margin, samples,
            min_contrast, min_side_step, max_end_slope, max_profile_residual,
            max_line_residual, pull_in)
        for a in range(n_wide):
            k = wide[a]
            # a held quad keeps its fine result unless the retry passed
            if failed2[a] == 0 or not held[rows[k]]:
                c[k] = c2[a]
                failed[k] = failed2[a]
                dark[k] = dark2[a]
                bright[k] = bright2[a]
    # the cells of the refined quads only
    good = np.flatnonzero(failed == 0)
    mid = np.empty(good.shape[0])
    bits = np.empty((good.shape[0], expected.shape[1]), np.bool_)
    c_good = np.empty((good.shape[0], 4, 2))
    for g in range(good.shape[0]):
        k = good[g]
        mid[g] = 0.5 * (dark[k] + bright[k])
        bits[g] = expected[rows[k]]
        c_good[g] = c[k]
    errors = read_errors(img, c_good, cell_uv, mid, bits)
    for k in range(n):
        q = rows[k]
        out[q] = c[k]
        if failed[k] != 0:
            code[q] = 4 + failed[k]
    for g in range(good.shape[0]):
        if errors[g] > max_bit_errors:
            code[rows[good[g]]] = 13
    return out, code


@njit(cache=True)
def read_errors(img, corners, cell_uv, mid, expected):
    """
    Count, for each of M markers, the cells that do not read as expected.

    ``corners (M, 4, 2)`` map the unit square's (0, 0), (1, 0), (1, 1), (0, 1) (the
    projective square-to-quad map); ``cell_uv (n, 2)`` are the cell centres in the
    unit square, ``mid (M,)`` the grey level between black and white, ``expected
    (M, n)`` bool the white cells. Returns (M,) counts.
    """
    M = corners.shape[0]
    n = cell_uv.shape[0]
    errors = np.zeros(M, np.int64)
    px = np.empty(n)
    py = np.empty(n)
    for q in range(M):
        x0, y0 = corners[q, 0, 0], corners[q, 0, 1]
        x1, y1 = corners[q, 1, 0], corners[q, 1, 1]
        x2, y2 = corners[q, 2, 0], corners[q, 2, 1]
        x3, y3 = corners[q, 3, 0], corners[q, 3, 1]
        dx1, dx2, dx3 = x1 - x2, x3 - x2, x0 - x1 + x2 - x3
        dy1, dy2, dy3 = y1 - y2, y3 - y2, y0 - y1 + y2 - y3
        den = dx1 * dy2 - dx2 * dy1
        g = (dx3 * dy2 - dx2 * dy3) / den if den != 0.0 else 0.0
        h = (dx1 * dy3 - dx3 * dy1) / den if den != 0.0 else 0.0
        a, b, c = x1 - x0 + g * x1, x3 - x0 + h * x3, x0
        d, e, f = y1 - y0 + g * y1, y3 - y0 + h * y3, y0
        for i in range(n):
            u, v = cell_uv[i, 0], cell_uv[i, 1]
            wz = g * u + h * v + 1.0
            px[i] = (a * u + b * v + c) / wz
            py[i] = (d * u + e * v + f) / wz
        values = sample_bilinear(img, px, py)
        for i in range(n):
            if (values[i] > mid[q]) != expected[q, i]:
                errors[q] += 1
    return errors


@njit(cache=True)
def quad_problem(c, width, height, min_side):
    """
    Return why a (4, 2) quad is malformed as a code, 0 when it is not.

    1: not finite, 2: a side shorter than min_side, 3: not convex, 4: off the image.
    """
    for i in range(4):
        if not (math.isfinite(c[i, 0]) and math.isfinite(c[i, 1])):
            return 1
    sign = 0
    for i in range(4):
        j = _NEXT[i]
        ex, ey = c[j, 0] - c[i, 0], c[j, 1] - c[i, 1]
        if ex * ex + ey * ey < min_side * min_side:
            return 2
    for i in range(4):
        j = _NEXT[i]
        kk = _NEXT[j]
        e1x, e1y = c[j, 0] - c[i, 0], c[j, 1] - c[i, 1]
        e2x, e2y = c[kk, 0] - c[j, 0], c[kk, 1] - c[j, 1]
        cross = e1x * e2y - e1y * e2x
        s = 1 if cross > 0 else (-1 if cross < 0 else 0)
        if s == 0 or (sign != 0 and s != sign):
            return 3
        sign = s
    for i in range(4):
        if c[i, 0] < 0 or c[i, 1] < 0 or c[i, 0] > width - 1 or c[i, 1] > height - 1:
            return 4
    return 0


@njit(cache=True)
def propagate(q, P, commands, dts, kappa_max, process_var, slip2):
    """
    Return (q, P) predicted over intervals of constant commanded q dot (new arrays).

    Interval m lasts ``dts[m]`` s under ``commands[m]`` (M, 2N); one of dt <= 0 is
    skipped. Each moves q by c dt and clips the curvatures to +-kappa_max (N,); the
    variances (process_var + slip2 c^2) dt (2N,) are summed and added to P's diagonal,
    and the twists wrapped, at the end (StateFilter._propagate's steps, in one call).
    """
    n = q.size
    q = q.copy()
    var = np.zeros(n)
    for m in range(dts.size):
        dt = dts[m]
        if dt <= 0.0:
            continue
        for j in range(n):
            c = commands[m, j]
            q[j] += c * dt
            var[j] += (process_var[j] + slip2[j] * c * c) * dt
        for s in range(n // 2):
            k = 2 * s + 1
            if q[k] > kappa_max[s]:
                q[k] = kappa_max[s]
            elif q[k] < -kappa_max[s]:
                q[k] = -kappa_max[s]
    for s in range(n // 2):
        q[2 * s] = _kin.wrap_scalar(q[2 * s])
    P = P.copy()
    for j in range(n):
        P[j, j] += var[j]
    return q, P


@njit(cache=True)
def kalman_update(q_p, P_p, idx, z, R, phi_rows):
    """
    Return the Kalman correction of (q_p, P_p) by z, a measurement of q_p[idx].

    ``R`` is z's covariance, ``phi_rows`` marks the rows of z that are twists (their
    innovation wrapped). Returns ``(q_c, P_c, d2, ok)``: the corrected state (every
    twist of q_c wrapped, P_c in Joseph form, symmetric), the squared Mahalanobis
    distance of the innovation, and False (with q_p, P_p, nan) when the innovation
    covariance is not positive definite.
    """
    m = idx.size
    n = q_p.size
    S = np.empty((m, m))
    for i in range(m):
        for j in range(m):
            S[i, j] = 0.5 * (P_p[idx[i], idx[j]] + P_p[idx[j], idx[i]]) + R[i, j]
    L = np.zeros((m, m))
    for j in range(m):
        d = S[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return q_p.copy(), P_p.copy(), np.nan, False
        L[j, j] = math.sqrt(d)
        for i in range(j + 1, m):
            v = S[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            L[i, j] = v / L[j, j]
    nu = np.empty(m)
    for i in range(m):
        nu[i] = z[i] - q_p[idx[i]]
        if phi_rows[i]:
            nu[i] = _kin.wrap_scalar(nu[i])
    # w = L^-1 nu; d2 = |w|^2
    w = np.empty(m)
    for i in range(m):
        v = nu[i]
        for k in range(i):
            v -= L[i, k] * w[k]
        w[i] = v / L[i, i]
    d2 = 0.0
    for i in range(m):
        d2 += w[i] * w[i]
    # K = P H^T S^-1, from S X = H P (X = K^T, m x n) by the two triangular solves
    X = np.empty((m, n))
    for c in range(n):
        for i in range(m):
            v = P_p[c, idx[i]]
            for k in range(i):
                v -= L[i, k] * X[k, c]
            X[i, c] = v / L[i, i]
        for i in range(m - 1, -1, -1):
            v = X[i, c]
            for k in range(i + 1, m):
                v -= L[k, i] * X[k, c]
            X[i, c] = v / L[i, i]
    K = X.T.copy()
    q_c = q_p + K @ nu
    for j in range(0, n, 2):
        q_c[j] = _kin.wrap_scalar(q_c[j])
    A = np.eye(n)
    for i in range(m):
        for r in range(n):
            A[r, idx[i]] -= K[r, i]
    P_c = A @ P_p @ A.T + K @ R @ K.T
    return q_c, 0.5 * (P_c + P_c.T), d2, True


@njit(cache=True)
def expected_corners(q, lengths, sections, local, normals, R0, x0, K, distortion, size,
                     min_cos, margin):
    """
    Return every marker's raw corners per camera (C, M, 4, 2) and which are expected (C, M).

    Marker m sits at the end of section ``sections[m]`` with corners ``local[m]`` and
    normal ``normals[m]`` in that end frame. Camera c maps base points by
    m = R0[c] X + x0[c], then plumb_bob ``distortion[c]`` (k1 k2 p1 p2 k3) and K[c];
    its image is ``size[c]`` = (width, height). A marker is expected when all its
    corners lie in front (depth > 1e-3 m), the cosine between its normal and the line
    of sight from its centre exceeds ``min_cos``, and all its corners lie ``margin`` px
    inside the image; corners of markers not expected are left unset.
    """
    T = _kin.chain_frames(q, lengths)
    C = R0.shape[0]
    M = sections.shape[0]
    px = np.zeros((C, M, 4, 2))
    ok = np.zeros((C, M), np.bool_)
    X = np.empty((4, 3))
    centre = np.empty(3)
    nrm = np.empty(3)
    # the camera centres -R0^T x0
    eye = np.empty((C, 3))
    for c in range(C):
        for i in range(3):
            eye[c, i] = -(R0[c, 0, i] * x0[c, 0] + R0[c, 1, i] * x0[c, 1] +
                          R0[c, 2, i] * x0[c, 2])
    for m in range(M):
        s = sections[m]
        for i in range(3):
            nrm[i] = T[s, i, 0] * normals[m, 0] + T[s, i, 1] * normals[m, 1] + \
                T[s, i, 2] * normals[m, 2]
            centre[i] = 0.0
            for p in range(4):
                X[p, i] = T[s, i, 3] + T[s, i, 0] * local[m, p, 0] + \
                    T[s, i, 1] * local[m, p, 1] + T[s, i, 2] * local[m, p, 2]
                centre[i] += 0.25 * X[p, i]
        for c in range(C):
            v0 = eye[c, 0] - centre[0]
            v1 = eye[c, 1] - centre[1]
            v2 = eye[c, 2] - centre[2]
            dist = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
            cos = (nrm[0] * v0 + nrm[1] * v1 + nrm[2] * v2) / dist
            if not cos > min_cos:
                continue
            dist = distortion[c]
            w_max = size[c, 0] - 1.0 - margin
            h_max = size[c, 1] - 1.0 - margin
            inside = True
            for p in range(4):
                m0 = x0[c, 0] + R0[c, 0, 0] * X[p, 0] + R0[c, 0, 1] * X[p, 1] + \
                    R0[c, 0, 2] * X[p, 2]
                m1 = x0[c, 1] + R0[c, 1, 0] * X[p, 0] + R0[c, 1, 1] * X[p, 1] + \
                    R0[c, 1, 2] * X[p, 2]
                m2 = x0[c, 2] + R0[c, 2, 0] * X[p, 0] + R0[c, 2, 1] * X[p, 1] + \
                    R0[c, 2, 2] * X[p, 2]
                if not m2 > 1e-3:
                    inside = False
                    break
                x = m0 / m2
                y = m1 / m2
                xd, yd = _kin.distort_scalar(dist, x, y)
                u, v = _kin.pixel_of_normalised(K[c], xd, yd)
                px[c, m, p, 0] = u
                px[c, m, p, 1] = v
                if not (u >= margin and v >= margin and u <= w_max and v <= h_max):
                    inside = False
            ok[c, m] = inside
    return px, ok


@njit(cache=True)
def filter_output(q, lengths, sections, local, P, n):
    """
    Return the tip frame (4, 4), each section end's position std (n,), the tip's (6, 6).

    ``sections``, ``local`` (n + 3): the n end frame origins, then the tip frame's unit
    axes (points 1 m along x, y, z of the tip frame), whose Jacobians J are taken at q.
    The tip's angular Jacobian is 1/2 sum_i r_i x dr_i/dq (r_i its axes), exact for
    any infinitesimal rotation; the covariance is in position, then rotation about the
    base axes (geometry_msgs/PoseWithCovariance).
    """
    T = _kin.chain_frames(q, lengths)
    _, J = _kin.points_jacobian(q, lengths, T, sections, local, True)
    R_tip = T[n, :3, :3]
    m = P.shape[0]
    pos_std = np.empty(n)
    for s in range(n):
        JP = J[s] @ P
        tr = 0.0
        for i in range(3):
            for k in range(m):
                tr += JP[i, k] * J[s, i, k]
        pos_std[s] = math.sqrt(max(tr, 0.0))
    J_pose = np.zeros((6, m))
    for i in range(3):
        for k in range(m):
            J_pose[i, k] = J[n - 1, i, k]
    for a in range(3):
        r0, r1, r2 = R_tip[0, a], R_tip[1, a], R_tip[2, a]
        for k in range(m):
            d0 = J[n + a, 0, k] - J[n - 1, 0, k]
            d1 = J[n + a, 1, k] - J[n - 1, 1, k]
            d2 = J[n + a, 2, k] - J[n - 1, 2, k]
            J_pose[3, k] += 0.5 * (r1 * d2 - r2 * d1)
            J_pose[4, k] += 0.5 * (r2 * d0 - r0 * d2)
            J_pose[5, k] += 0.5 * (r0 * d1 - r1 * d0)
    C = J_pose @ P @ J_pose.T
    return T[n].copy(), pos_std, 0.5 * (C + C.T)


@njit(cache=True, nogil=True)
def grid_cost(T0, A1, A2, local, KR, Kx, meas):
    """
    Return (C1, C2): the squared corner error of V markers at end frames T0 A1[a] A2[b].

    The cold start's grid search: ``T0`` (4, 4) the frame the candidates start from,
    ``A1`` (C1, 4, 4) and ``A2`` (C2, 4, 4) the candidate section transforms (one
    identity for a single section; all rigid), ``local``, ``KR``, ``Kx``, ``meas`` the
    markers' rows of the pack. inf where a corner is not in front of its camera (z <= 1e-3).
    Without the GIL, and without the (C1, C2, V, 4, 3) temporaries of numpy: the cold
    start runs it in its thread while the worker tracks, which waited for the
    interpreter while numpy built them.
    """
    c1, c2, v = A1.shape[0], A2.shape[0], local.shape[0]
    out = np.empty((c1, c2))
    M = np.empty((4, 4))
    T = np.empty((4, 4))
    for a in range(c1):
        _kin.compose_rigid(T0, A1[a], M)
        for b in range(c2):
            _kin.compose_rigid(M, A2[b], T)
            cost = 0.0
            for m in range(v):
                for p in range(4):
                    x0 = local[m, p, 0]
                    x1 = local[m, p, 1]
                    x2 = local[m, p, 2]
                    X0 = T[0, 0] * x0 + T[0, 1] * x1 + T[0, 2] * x2 + T[0, 3]
                    X1 = T[1, 0] * x0 + T[1, 1] * x1 + T[1, 2] * x2 + T[1, 3]
                    X2 = T[2, 0] * x0 + T[2, 1] * x1 + T[2, 2] * x2 + T[2, 3]
                    z = KR[m, 2, 0] * X0 + KR[m, 2, 1] * X1 + KR[m, 2, 2] * X2 + Kx[m, 2]
                    if not z > 1e-3:
                        cost = np.inf
                        break
                    u = (KR[m, 0, 0] * X0 + KR[m, 0, 1] * X1 + KR[m, 0, 2] * X2
                         + Kx[m, 0]) / z - meas[m, p, 0]
                    w = (KR[m, 1, 0] * X0 + KR[m, 1, 1] * X1 + KR[m, 1, 2] * X2
                         + Kx[m, 1]) / z - meas[m, p, 1]
                    cost += u * u + w * w
                if cost == np.inf:
                    break
            out[a, b] = cost
    return out


def warm_up() -> None:
    """Run every kernel of this module (and trunk_kinematics') once."""
    _kin.warm_up()
    lengths = np.array([0.2, 0.2])
    q = np.array([0.1, 0.5, -0.2, 0.3])
    sections = np.array([1, 2])
    local = np.zeros((2, 4, 3))
    local[:, :, 0] = [[-0.01, 0.01, 0.01, -0.01]] * 2
    local[:, :, 1] = [[0.01, 0.01, -0.01, -0.01]] * 2
    KR = np.tile(np.diag([500.0, 500.0, 1.0]), (2, 1, 1))
    Kx = np.tile(np.array([128.0, 128.0, 1.0]), (2, 1))
    meas = np.full((2, 4, 2), 128.0)
    weight = np.ones(2)
    residuals_jacobian(q, lengths, sections, local, meas, KR, Kx, weight, 4, False)
    posterior(q, lengths, sections, local, meas, KR, Kx, weight, 4, np.full(4, 1e-3), 0.25,
              2)
    section_stds(q, lengths, np.eye(4), 2)
    kalman_update(q, np.eye(4), np.array([0, 1], np.int64), q[:2].copy(), np.eye(2),
                  np.array([True, False]))
    propagate(q, np.eye(4), np.zeros((1, 4)), np.array([0.01]), np.array([5.0, 5.0]),
              np.full(4, 1e-4), np.zeros(4))
    filter_output(q, lengths, np.array([1, 2, 2, 2, 2]),
                  np.vstack([np.zeros((2, 3)), np.eye(3)]), np.eye(4), 2)
    # the estimator passes its MarkerSet's corners, which are read-only
    shared = local.copy()
    shared.flags.writeable = False
    expected_corners(q, lengths, sections, shared, np.tile([0.0, 0.0, 1.0], (2, 1)),
                     np.eye(3)[None], np.array([[0.0, 0.0, 1.0]]),
                     np.array([[[500.0, 0.0, 128.0], [0.0, 500.0, 128.0], [0.0, 0.0, 1.0]]]),
                     np.zeros((1, 5)), np.array([[256, 256]], np.int64), 0.2, 2.0)
    img = np.zeros((32, 32), np.uint8)
    img[8:24, 8:24] = 200
    quad = np.array([[[8.0, 8.0], [23.0, 8.0], [23.0, 23.0], [8.0, 23.0]]])
    # an image taken from a ROS message is a read-only view of its bytes, one rendered
    # in-process is writable: numba compiles each kind apart, so both now
    read_only = img.copy()
    read_only.setflags(write=False)
    for image in (img, read_only):
        c, prof, off_line, w, length, det = edge_pass(image, quad, 1.75, 0.25, 1.5, 12)
        read_errors(image, quad, np.full((4, 2), 0.5), np.array([100.0]),
                    np.ones((1, 4), np.bool_))
        sample_bilinear(image, np.array([8.5, 20.25]), np.array([9.0, 15.5]))
        refine(image, quad, 4.0, 2, 1.75, 0.25, 1.5, 12, 10.0, 0.5, 0.6, 0.15, 0.5, 3.0)
        track_quads(image, quad, np.ones(1, np.bool_), np.ones((1, 4), np.bool_),
                    np.full((4, 2), 0.5), 6.0, 4.0, 1.75, 0.25, 1.5, 12, 10.0, 0.5, 0.6,
                    0.15, 0.5, 0.05, 1)
    quad_checks(prof, off_line, w, length, det, c, quad, 1.5, 10.0, 0.5, 0.6, 0.15, 0.5, 3.0)
    quad_problem(quad[0], 32, 32, 6.0)
    grid_cost(np.eye(4), np.tile(np.eye(4), (2, 1, 1)), np.eye(4)[None], local, KR, Kx, meas)
    x0 = q.copy()
    levenberg_marquardt(x0, q.copy(), lengths, sections, local, meas, KR, Kx, weight,
                        np.full(4, -np.inf), np.full(4, np.inf), np.full(4, 1e-3), x0, 1.0,
                        1e-6, 3)
