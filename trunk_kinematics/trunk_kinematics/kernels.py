"""
Compiled kernels of the constant-curvature chain (numba, ROS-free).

These are the one implementation of the section functions and of the chain walk
(frames, joint twists, task pose with its Jacobian, points fixed in end frames and
backbone points with their Jacobians); ``TrunkModel`` and the packages that
differentiate through the model (trunk_vision, trunk_controller) call them.

Every function is compiled with ``cache=True``: the machine code is written once to
numba's cache (next to this module, or under ``NUMBA_CACHE_DIR``) and loaded from it by
later processes. ``warm_up()`` runs each kernel once on a small input so that a node
that calls it in its constructor never compiles (or loads) a kernel in its first frames.

Shapes follow ``TrunkModel``: ``q (2N,)`` as ``[phi_1, kappa_1, ...]``, ``lengths (N,)``,
frames ``T (N+1, 4, 4)`` with ``T[0]`` the identity.
"""

import math

from numba import float64, njit, vectorize
import numpy as np

# Below this |theta| = |kappa l| the derivative series are used (error < 1e-15).
SERIES_THETA = 2e-2


@njit(cache=True)
def wrap_scalar(a: float) -> float:
    """Wrap one angle to (-pi, pi]: transforms.wrap_angle's formula, for compiled callers."""
    if -np.pi < a <= np.pi:
        return a
    return np.pi - (np.pi - a) % (2.0 * np.pi)


@vectorize([float64(float64)], cache=True)
def wrap_angles(a):
    """wrap_scalar elementwise (one ufunc call: transforms.wrap_angle's)."""
    return wrap_scalar(a)


@njit(cache=True)
def pixel_of_normalised(K, xn, yn):
    """
    Return the pixel (u, v) of normalised image coordinates through K (3, 3), skew too.

    CameraModel.pixels_of_normalised's formula, for one point in compiled callers (the
    renderer's geometry, the estimator's predicted corners).
    """
    return K[0, 0] * xn + K[0, 1] * yn + K[0, 2], K[1, 1] * yn + K[1, 2]


@njit(cache=True, inline='always')
def distort_scalar(dist, x, y):
    """
    Apply plumb_bob ``dist`` (k1, k2, p1, p2, k3) to one normalised point (x, y).

    The one plumb_bob of the workspace: CameraModel.distort_normalised (through
    distort_points), the estimator's predicted corners and the undistortion below.
    """
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return (x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y)


@njit(cache=True)
def distort_points(xn, dist):
    """Apply plumb_bob ``dist`` to normalised points ``xn (P, 2)``; returns (P, 2)."""
    out = np.empty_like(xn)
    for i in range(xn.shape[0]):
        out[i, 0], out[i, 1] = distort_scalar(dist, xn[i, 0], xn[i, 1])
    return out


@njit(cache=True)
def undistort_normalised(xd, dist, iterations, max_normalised):
    """
    Invert plumb_bob at normalised points ``xd (P, 2)``: Newton's method, per point.

    CameraModel.undistort_pixels' method, compiled: from x = xd, Newton steps with
    the distortion's analytic Jacobian (a step where its determinant is below 1e-12
    gives NaN) until a step starts from a residual below 1e-15 in both coordinates,
    at most ``iterations``. Returns x (P, 2) and good (P,): finite input within
    ``max_normalised`` whose result is finite, within it and reproduces xd to 1e-9.
    """
    P = xd.shape[0]
    out = np.empty((P, 2))
    good = np.zeros(P, np.bool_)
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    for i in range(P):
        ux, uy = xd[i, 0], xd[i, 1]
        if not (abs(ux) < max_normalised and abs(uy) < max_normalised):
            out[i, 0] = out[i, 1] = np.nan        # also NaN input
            continue
        x, y = ux, uy
        for _ in range(iterations):
            dx_, dy_ = distort_scalar(dist, x, y)
            rx, ry = dx_ - ux, dy_ - uy
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            d_radial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)      # d radial / d r2
            j00 = radial + 2.0 * x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x
            j01 = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
            j11 = radial + 2.0 * y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x
            det = j00 * j11 - j01 * j01
            if not abs(det) > 1e-12:
                x = y = np.nan
                break
            x, y = x - (j11 * rx - j01 * ry) / det, y - (j00 * ry - j01 * rx) / det
            if abs(rx) < 1e-15 and abs(ry) < 1e-15:
                break
        dx_, dy_ = distort_scalar(dist, x, y)
        good[i] = (abs(x) < max_normalised and abs(y) < max_normalised
                   and max(abs(dx_ - ux), abs(dy_ - uy)) < 1e-9)
        out[i, 0], out[i, 1] = x, y
    return out, good


@njit(cache=True)
def f_scalar(theta: float) -> float:
    """(cos(theta) - 1) / theta, exact at 0: -sin(theta/2)^2 / (theta/2)."""
    half = 0.5 * theta
    if half == 0.0:
        return 0.0
    s = math.sin(half)
    return -s * (s / half)


@njit(cache=True)
def g_scalar(theta: float) -> float:
    """sin(theta) / theta, exact at 0."""
    if theta == 0.0:
        return 1.0
    return math.sin(theta) / theta


@njit(cache=True)
def df_scalar(theta: float) -> float:
    """Return d/dtheta of f: (1 - cos(theta) - theta sin(theta)) / theta^2 (series near 0)."""
    t2 = theta * theta
    if abs(theta) < SERIES_THETA:
        return -0.5 + t2 / 8.0 - t2 * t2 / 144.0 + 7.0 * t2 * t2 * t2 / 40320.0
    return (1.0 - math.cos(theta) - theta * math.sin(theta)) / t2


@njit(cache=True)
def dg_scalar(theta: float) -> float:
    """Return d/dtheta of g: (theta cos(theta) - sin(theta)) / theta^2 (series near 0)."""
    t2 = theta * theta
    if abs(theta) < SERIES_THETA:
        return theta * (-1.0 / 3.0 + t2 / 30.0 - t2 * t2 / 840.0 + t2 * t2 * t2 / 45360.0)
    return (theta * math.cos(theta) - math.sin(theta)) / t2


# The same functions as numpy ufuncs (scalars or arrays of any shape).
@vectorize([float64(float64)], cache=True)
def arc_f(theta):
    """(cos(theta) - 1) / theta elementwise, exact at 0."""
    return f_scalar(theta)


@vectorize([float64(float64)], cache=True)
def arc_g(theta):
    """sin(theta) / theta elementwise, exact at 0."""
    return g_scalar(theta)


@vectorize([float64(float64)], cache=True)
def arc_df(theta):
    """Return d/dtheta of arc_f elementwise."""
    return df_scalar(theta)


@vectorize([float64(float64)], cache=True)
def arc_dg(theta):
    """Return d/dtheta of arc_g elementwise."""
    return dg_scalar(theta)


# ------------------------------------------------------------------ the chain
@njit(cache=True)
def section_transforms(q: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Return every section's A_s (N, 4, 4): Rz(phi) Ry(-kappa l) and t of [5]."""
    n = lengths.shape[0]
    A = np.zeros((n, 4, 4))
    for s in range(n):
        length = lengths[s]
        phi = q[2 * s]
        theta = q[2 * s + 1] * length
        cp, sp = math.cos(phi), math.sin(phi)
        c, si = math.cos(theta), math.sin(theta)
        x = length * f_scalar(theta)
        A[s, 0, 0] = cp * c
        A[s, 0, 1] = -sp
        A[s, 0, 2] = -cp * si
        A[s, 1, 0] = sp * c
        A[s, 1, 1] = cp
        A[s, 1, 2] = -sp * si
        A[s, 2, 0] = si
        A[s, 2, 2] = c
        A[s, 0, 3] = cp * x
        A[s, 1, 3] = sp * x
        A[s, 2, 3] = length * g_scalar(theta)
        A[s, 3, 3] = 1.0
    return A


@njit(cache=True, inline='always')
def compose_rigid(A, B, out):
    """Write the rigid transform A B into ``out`` (4, 4): A and B rigid, last row 0 0 0 1."""
    for i in range(3):
        for j in range(4):
            acc = 0.0
            for k in range(3):
                acc += A[i, k] * B[k, j]
            if j == 3:
                acc += A[i, 3]
            out[i, j] = acc
    out[3, 0] = 0.0
    out[3, 1] = 0.0
    out[3, 2] = 0.0
    out[3, 3] = 1.0


@njit(cache=True)
def chain_frames(q: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Return T_0^s for s = 0..N, (N+1, 4, 4), the first the identity [7]."""
    n = lengths.shape[0]
    A = section_transforms(q, lengths)
    T = np.zeros((n + 1, 4, 4))
    for i in range(4):
        T[0, i, i] = 1.0
    for s in range(n):
        compose_rigid(T[s], A[s], T[s + 1])
    return T


@njit(cache=True)
def joint_twists(q: np.ndarray, lengths: np.ndarray, T: np.ndarray):
    """
    Return each joint's angular axis and the velocity of its section's end.

    A change dq_j of a joint of section s (0-based) turns every frame beyond the
    section's start about ``omega_j`` (in base) and moves the origin of T_0^{s+1} at
    ``v_end_j``: phi turns about the start frame's z axis through its origin; kappa
    turns the end frame about its own -y by l per unit kappa and moves its origin
    along d t / d kappa. Returns ``omega (2N, 3)`` and ``v_end (2N, 3)``.
    """
    n = lengths.shape[0]
    omega = np.empty((2 * n, 3))
    v_end = np.empty((2 * n, 3))
    for s in range(n):
        length = lengths[s]
        phi = q[2 * s]
        theta = q[2 * s + 1] * length
        z0, z1, z2 = T[s, 0, 2], T[s, 1, 2], T[s, 2, 2]
        d0 = T[s + 1, 0, 3] - T[s, 0, 3]
        d1 = T[s + 1, 1, 3] - T[s, 1, 3]
        d2 = T[s + 1, 2, 3] - T[s, 2, 3]
        omega[2 * s, 0], omega[2 * s, 1], omega[2 * s, 2] = z0, z1, z2
        v_end[2 * s, 0] = z1 * d2 - z2 * d1
        v_end[2 * s, 1] = z2 * d0 - z0 * d2
        v_end[2 * s, 2] = z0 * d1 - z1 * d0
        dx = length * length * df_scalar(theta)
        t0 = math.cos(phi) * dx
        t1 = math.sin(phi) * dx
        t2 = length * length * dg_scalar(theta)
        for i in range(3):
            omega[2 * s + 1, i] = -length * T[s + 1, i, 1]
            v_end[2 * s + 1, i] = T[s, i, 0] * t0 + T[s, i, 1] * t1 + T[s, i, 2] * t2
    return omega, v_end


@njit(cache=True)
def tip_jacobian(q: np.ndarray, lengths: np.ndarray):
    """
    Return the frames, with the Jacobians of the tip position and tangent.

    Returns ``T (N+1, 4, 4)``, ``J_position (3, 2N)`` and ``J_tangent (3, 2N)``
    (d(a = R_0^N e_z)/dq), both in base.
    """
    n = lengths.shape[0]
    T = chain_frames(q, lengths)
    omega, v_end = joint_twists(q, lengths, T)
    J_pos = np.empty((3, 2 * n))
    J_tan = np.empty((3, 2 * n))
    p0, p1, p2 = T[n, 0, 3], T[n, 1, 3], T[n, 2, 3]
    a0, a1, a2 = T[n, 0, 2], T[n, 1, 2], T[n, 2, 2]
    for j in range(2 * n):
        e = j // 2 + 1
        # the tip moves by v_end + omega x (p_tip - o_end) for a joint of section e
        r0, r1, r2 = p0 - T[e, 0, 3], p1 - T[e, 1, 3], p2 - T[e, 2, 3]
        w0, w1, w2 = omega[j, 0], omega[j, 1], omega[j, 2]
        J_pos[0, j] = v_end[j, 0] + w1 * r2 - w2 * r1
        J_pos[1, j] = v_end[j, 1] + w2 * r0 - w0 * r2
        J_pos[2, j] = v_end[j, 2] + w0 * r1 - w1 * r0
        J_tan[0, j] = w1 * a2 - w2 * a1
        J_tan[1, j] = w2 * a0 - w0 * a2
        J_tan[2, j] = w0 * a1 - w1 * a0
    return T, J_pos, J_tan


@njit(cache=True)
def task_pose_and_jacobian(q: np.ndarray, lengths: np.ndarray):
    """Return the task pose p (5,) of [8] and its Jacobian (5, 2N) of [10]."""
    n = lengths.shape[0]
    T, J_pos, J_tan = tip_jacobian(q, lengths)
    ax, ay, az = T[n, 0, 2], T[n, 1, 2], T[n, 2, 2]
    h2 = ax * ax + az * az
    h = math.sqrt(h2)
    p = np.empty(5)
    p[0], p[1], p[2] = T[n, 0, 3], T[n, 1, 3], T[n, 2, 3]
    p[3] = math.atan2(-ay, h)
    p[4] = math.atan2(ax, az)
    J = np.empty((5, 2 * n))
    for j in range(2 * n):
        J[0, j], J[1, j], J[2, j] = J_pos[0, j], J_pos[1, j], J_pos[2, j]
        dax, day, daz = J_tan[0, j], J_tan[1, j], J_tan[2, j]
        # theta_y = atan2(ax, az); theta_x = atan2(-ay, h), |a| = 1
        J[4, j] = (az * dax - ax * daz) / h2
        dh = (ax * dax + az * daz) / h
        J[3, j] = (-h * day + ay * dh) / (ay * ay + h2)
    return p, J


@njit(cache=True)
def points_jacobian(q: np.ndarray, lengths: np.ndarray, T: np.ndarray,
                    sections: np.ndarray, local: np.ndarray, with_jacobian: bool):
    """
    Return points fixed in section end frames, in base, with dX/dq.

    ``sections (P,)`` (1..N) holds the end frame of each point, ``local (P, 3)`` the
    point in it. Returns ``X (P, 3)`` and ``J (P, 3, 2N)`` (zeros of shape (0, 3, 2N)
    without the Jacobian): a point of section s depends on sections 1..s only.
    """
    n = lengths.shape[0]
    m = sections.shape[0]
    X = np.empty((m, 3))
    for i in range(m):
        s = sections[i]
        for a in range(3):
            X[i, a] = (T[s, a, 0] * local[i, 0] + T[s, a, 1] * local[i, 1]
                       + T[s, a, 2] * local[i, 2] + T[s, a, 3])
    if not with_jacobian:
        return X, np.zeros((0, 3, 2 * n))
    omega, v_end = joint_twists(q, lengths, T)
    J = np.zeros((m, 3, 2 * n))
    for i in range(m):
        for j in range(2 * sections[i]):
            e = j // 2 + 1
            # every joint up to the point's section moves it rigidly about that
            # joint's section end: v_end + omega x (X - o_end)
            r0, r1, r2 = X[i, 0] - T[e, 0, 3], X[i, 1] - T[e, 1, 3], X[i, 2] - T[e, 2, 3]
            w0, w1, w2 = omega[j, 0], omega[j, 1], omega[j, 2]
            J[i, 0, j] = v_end[j, 0] + w1 * r2 - w2 * r1
            J[i, 1, j] = v_end[j, 1] + w2 * r0 - w0 * r2
            J[i, 2, j] = v_end[j, 2] + w0 * r1 - w1 * r0
    return X, J


@njit(cache=True)
def backbone_jacobians(q: np.ndarray, lengths: np.ndarray, T: np.ndarray,
                       section: np.ndarray, arc: np.ndarray, with_jacobian: bool):
    """
    Return backbone points in base, with their Jacobians, from the frames T at q.

    Sample i lies in section ``section[i]`` (0-based) at arc length ``arc[i]`` from
    its start. Returns ``points (M, 3)`` and ``J (M, 3, 2N)`` (shape (0, 3, 2N)
    without the Jacobian).
    """
    n = lengths.shape[0]
    m = section.shape[0]
    points = np.empty((m, 3))
    for i in range(m):
        s = section[i]
        u = arc[i]
        phi = q[2 * s]
        theta = q[2 * s + 1] * u
        x = u * f_scalar(theta)
        l0, l1, l2 = math.cos(phi) * x, math.sin(phi) * x, u * g_scalar(theta)
        for a in range(3):
            points[i, a] = T[s, a, 0] * l0 + T[s, a, 1] * l1 + T[s, a, 2] * l2 + T[s, a, 3]
    if not with_jacobian:
        return points, np.zeros((0, 3, 2 * n))
    omega, v_end = joint_twists(q, lengths, T)
    J = np.zeros((m, 3, 2 * n))
    for i in range(m):
        s = section[i]
        # joints of earlier sections move the point rigidly about their section's end
        for j in range(2 * s):
            e = j // 2 + 1
            r0, r1, r2 = (points[i, 0] - T[e, 0, 3], points[i, 1] - T[e, 1, 3],
                          points[i, 2] - T[e, 2, 3])
            w0, w1, w2 = omega[j, 0], omega[j, 1], omega[j, 2]
            J[i, 0, j] = v_end[j, 0] + w1 * r2 - w2 * r1
            J[i, 1, j] = v_end[j, 1] + w2 * r0 - w0 * r2
            J[i, 2, j] = v_end[j, 2] + w0 * r1 - w1 * r0
        # its own section: phi turns it about the start frame's z axis; kappa moves it
        # along d t(u) / d kappa at its partial arc length u
        z0, z1, z2 = T[s, 0, 2], T[s, 1, 2], T[s, 2, 2]
        d0, d1, d2 = (points[i, 0] - T[s, 0, 3], points[i, 1] - T[s, 1, 3],
                      points[i, 2] - T[s, 2, 3])
        J[i, 0, 2 * s] = z1 * d2 - z2 * d1
        J[i, 1, 2 * s] = z2 * d0 - z0 * d2
        J[i, 2, 2 * s] = z0 * d1 - z1 * d0
        u = arc[i]
        phi = q[2 * s]
        theta = q[2 * s + 1] * u
        dx = u * u * df_scalar(theta)
        t0, t1, t2 = math.cos(phi) * dx, math.sin(phi) * dx, u * u * dg_scalar(theta)
        for a in range(3):
            J[i, a, 2 * s + 1] = T[s, a, 0] * t0 + T[s, a, 1] * t1 + T[s, a, 2] * t2
    return points, J


def warm_up() -> None:
    """Run every kernel of this module once, so that none compiles or loads later."""
    q = np.array([0.3, 1.0, -0.2, 0.0])
    lengths = np.array([0.2, 0.2])
    wrap_scalar(4.0)
    wrap_angles(q)
    # a CameraModel's distortion is read-only, which numba compiles apart
    lens = np.array([-0.2, 0.05, 1e-3, -1e-3, 0.0])
    lens.setflags(write=False)
    undistort_normalised(np.array([[0.1, -0.2], [np.nan, 0.0]]), lens, 20, 10.0)
    distort_points(np.array([[0.1, -0.2]]), lens)
    arc_f(q), arc_g(q), arc_df(q), arc_dg(q)
    section_transforms(q, lengths)             # called from Python too (the cold start)
    T = chain_frames(q, lengths)
    task_pose_and_jacobian(q, lengths)
    sections = np.array([1, 2])
    local = np.zeros((2, 3))
    points_jacobian(q, lengths, T, sections, local, True)
    points_jacobian(q, lengths, T, sections, local, False)
    section = np.array([0, 0, 1])
    arc = np.array([0.0, 0.2, 0.1])
    backbone_jacobians(q, lengths, T, section, arc, True)
    backbone_jacobians(q, lengths, T, section, arc, False)
