"""
Compiled kernels of the shape fit (numba, ROS-free).

The corner residuals with their Jacobian through the model and the cameras, and the
whole Levenberg-Marquardt fit of ``MultiCameraEstimator`` as one compiled function
over the packed observations (the arrays of ``estimator._Pack``). They walk the chain
with trunk_kinematics' kernels. ``warm_up()`` runs each once (see
trunk_kinematics.kernels: the machine code is cached, ``cache=True``).

Packed observations of V markers: ``sections (V,)`` (1..N), ``local (V, 4, 3)`` the
corners in their end frames, ``meas (V, 4, 2)`` undistorted pixels, ``KR (V, 3, 3)``
and ``Kx (V, 3)``: K R0 and K x0 of each marker's camera (``p = KR X + Kx``),
``weight (V,)``: corner_sigma over the marker's own corner sigma.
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
                        prior_scale, x_prior, fs, max_iterations):
    """
    Minimise the Huber-weighted corner error over the first x0.size joints of q.

    Iteratively reweighted normal equations (Huber of scale ``fs`` px per corner), the
    weak prior ``prior_scale`` (px per unit of x) about ``x_prior``, bounds lo..hi;
    the other joints keep their values in ``q_work``. Converged when a step lowers the
    cost by less than 1e-10 of it or moves x by less than 1e-10 (rad, and kappa l), or
    when no step lowers it at all (a stationary point); not converged when the
    iterations run out. Returns ``(x, iterations, converged)``; ``q_work`` holds x.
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
        if moved < 1e-10 or drop <= 1e-10 * max(cost, 1e-300) or cost < 1e-18:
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
    section_stds(q, lengths, np.eye(4), 2)
    x0 = q.copy()
    levenberg_marquardt(x0, q.copy(), lengths, sections, local, meas, KR, Kx, weight,
                        np.full(4, -np.inf), np.full(4, np.inf), np.full(4, 1e-3), x0, 1.0, 3)
