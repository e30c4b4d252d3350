"""
Compiled kernels of the control law (numba, ROS-free).

The law's step (control_law: the task error, the inverses of the task Jacobian from
one SVD, the subtasks' and the singularity escape's projections, the curvature and
velocity limits; regulate: the task pose and Jacobian it starts from, control_law, and
the figures of the step, which SetpointController.compute calls after its input
checks and the subtasks' gradient, and to which it adds the status), the inverses
alone, and the clearance penalty over the backbone with its gradient. They walk the chain with
trunk_kinematics' kernels; ``warm_up()`` runs each once (the machine code is cached,
``cache=True``, see trunk_kinematics.kernels).
"""

import math

from numba import njit
import numpy as np
from trunk_kinematics import kernels as _kin


@njit(cache=True)
def inputs_ok(q, p_d, centres, radii):
    """
    Tell whether q, p_d and the spheres (centres (K, 3), radii (K,)) are finite, radii >= 0.

    One call for the checks of the law's input (numpy's own took five, ~9 us).
    """
    for v in q:
        if not math.isfinite(v):
            return False
    for v in p_d:
        if not math.isfinite(v):
            return False
    for k in range(centres.shape[0]):
        for j in range(centres.shape[1]):
            if not math.isfinite(centres[k, j]):
                return False
    for r in radii:
        if not (math.isfinite(r) and r >= 0.0):
            return False
    return True


@njit(cache=True)
def pseudoinverses(J, threshold, damping, least_squares, rcond):
    """
    Return the law's inverse of J, J's exact pseudoinverse and sigma, from one SVD.

    Parameters
    ----------
    J : (m, n), m <= n
        The task Jacobian.
    threshold, damping : float
        The filtered inverse: ``h = 1 / sigma`` for sigma >= threshold, else
        ``sigma / (sigma^2 + damping^2 (1 - (sigma / threshold)^2))``.
    least_squares : bool
        True: the damped least-squares inverse ``h = sigma / (sigma^2 + damping^2)``
        instead of the filtered one.
    rcond : float
        The exact pseudoinverse drops singular values below rcond * sigma_max (as
        ``np.linalg.pinv``).

    Returns
    -------
    J_inv : (n, m)
    J_exact : (n, m)
    sigma : (m,), descending

    """
    U, sigma, Vt = np.linalg.svd(J, full_matrices=False)
    k = sigma.shape[0]
    h = np.empty(k)
    h_exact = np.zeros(k)
    cutoff = rcond * sigma[0] if k else 0.0
    d2 = damping * damping
    for i in range(k):
        s = sigma[i]
        if least_squares:
            h[i] = s / (s * s + d2)
        elif s >= threshold:
            h[i] = 1.0 / s
        else:
            h[i] = s / (s * s + d2 * (1.0 - (s / threshold) ** 2))
        if s > cutoff:
            h_exact[i] = 1.0 / s
    n, m = Vt.shape[1], U.shape[0]
    J_inv = np.zeros((n, m))
    J_exact = np.zeros((n, m))
    for a in range(n):
        for b in range(m):
            acc = 0.0
            acc_exact = 0.0
            for i in range(k):
                vu = Vt[i, a] * U[b, i]
                acc += vu * h[i]
                acc_exact += vu * h_exact[i]
            J_inv[a, b] = acc
            J_exact[a, b] = acc_exact
    return J_inv, J_exact, sigma


@njit(cache=True)
def clearance_penalty(q, lengths, section, arc, centres, radii, body_radius, activation):
    """
    Return the clearance penalty over backbone samples, its gradient and the clearance.

    ``P = 1/2 sum_{i,k} max(0, activation - d_ik)^2``, d_ik the distance from the body
    surface around sample i (``section``, ``arc`` as TrunkModel.backbone_arc) to the
    surface of sphere k; ``dP/dq = -sum (activation - d)_+ n_ik^T J_i``. Returns
    ``(penalty, gradient (2N,), min d_ik)``; the backbone Jacobians are computed only
    when some sample is within ``activation``.
    """
    n_j = q.shape[0]
    T = _kin.chain_frames(q, lengths)
    points, _ = _kin.backbone_jacobians(q, lengths, T, section, arc, False)
    m = points.shape[0]
    kk = centres.shape[0]
    penalty = 0.0
    d_min = math.inf
    # depth-weighted outward normals per sample: sum_k depth_ik n_ik
    weighted = np.zeros((m, 3))
    for i in range(m):
        for k in range(kk):
            d0 = points[i, 0] - centres[k, 0]
            d1 = points[i, 1] - centres[k, 1]
            d2 = points[i, 2] - centres[k, 2]
            dist = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            d = dist - radii[k] - body_radius
            d_min = min(d_min, d)
            depth = activation - d
            if depth > 0.0:
                penalty += 0.5 * depth * depth
                inv = depth / max(dist, 1e-12)
                weighted[i, 0] += inv * d0
                weighted[i, 1] += inv * d1
                weighted[i, 2] += inv * d2
    gradient = np.zeros(n_j)
    if penalty == 0.0:
        return 0.0, gradient, d_min
    _, J = _kin.backbone_jacobians(q, lengths, T, section, arc, True)
    for i in range(m):
        for a in range(3):
            w = weighted[i, a]
            if w != 0.0:
                for j in range(n_j):
                    gradient[j] -= w * J[i, a, j]
    return penalty, gradient, d_min


@njit(cache=True)
def _columns(J, keep):
    """Return the columns of J where ``keep`` is True, contiguous."""
    m = J.shape[0]
    n = 0
    for j in range(keep.shape[0]):
        if keep[j]:
            n += 1
    out = np.empty((m, n))
    c = 0
    for j in range(keep.shape[0]):
        if keep[j]:
            for i in range(m):
                out[i, c] = J[i, j]
            c += 1
    return out


@njit(cache=True)
def _times(A, x):
    """Return A @ x for a small matrix and vector (loops: no BLAS call overhead)."""
    m, n = A.shape
    out = np.zeros(m)
    for i in range(m):
        acc = 0.0
        for j in range(n):
            acc += A[i, j] * x[j]
        out[i] = acc
    return out


@njit(cache=True)
def _project(J, J_inv, g):
    """Return g - J_inv @ (J @ g): g through the projector I - J_inv J."""
    return g - _times(J_inv, _times(J, g))


@njit(cache=True)
def _inverse(J, least_squares, threshold, damping, unreachable_damping, rcond):
    """Return the law's inverse of J: filtered, or damped least squares."""
    if least_squares:
        return pseudoinverses(J, 1.0, unreachable_damping, True, rcond)[0]
    return pseudoinverses(J, threshold, damping, False, rcond)[0]


@njit(cache=True)
def _escape(q, e, sigma_min, lengths, threshold, escape_gain, escape_bend):
    """
    Return the escape term for the straight-pose singularity (before projection).

    The sections from the tip back to the last bent one form a straight tail
    (|kappa l| < escape_bend). Their twists move nothing, so they are free: the
    first straight section's twist turns so that its bending plane contains the
    horizontal direction, in the frame at the tail's start, of the tip's position
    error, the later ones' twists turn to 0 (their planes then coincide; a plane
    turned by pi is as good, since kappa's sign is free). Their curvatures are
    drawn towards a small alternating bend (+-escape_bend), which the null-space
    projection turns into a bend that does not move the tip at first order (an S
    shape): it makes the lost directions of J reappear even when the error lies
    wholly in them (a goal straight above, nearer the base). The rate fades as the
    smallest singular value rises to the threshold.
    """
    n_sec = lengths.shape[0]
    g = np.zeros(q.shape[0])
    first = n_sec
    while first > 0 and abs(q[2 * first - 1] * lengths[first - 1]) < escape_bend:
        first -= 1
    if first == n_sec:
        return g
    weight = escape_gain * max(0.0, 1.0 - sigma_min / threshold)
    # the error's direction in the frame at the tail's start: -(R_start^T e_xyz)[:2]
    d0 = -e[0]
    d1 = -e[1]
    if first > 0:
        R = _kin.chain_frames(q, lengths)[first]
        d0 = -(R[0, 0] * e[0] + R[1, 0] * e[1] + R[2, 0] * e[2])
        d1 = -(R[0, 1] * e[0] + R[1, 1] * e[1] + R[2, 1] * e[2])
    has_direction = math.hypot(d0, d1) > 1e-9
    psi = math.atan2(d1, d0) if has_direction else 0.0
    sign = 1.0
    for s in range(first, n_sec):
        if has_direction:
            target = psi if s == first else 0.0
            delta = _kin.wrap_scalar(target - q[2 * s])
            if abs(delta) > 0.5 * np.pi:
                delta = _kin.wrap_scalar(delta - np.pi)
            g[2 * s] = weight * delta
        g[2 * s + 1] = weight * (sign * escape_bend - q[2 * s + 1] * lengths[s]) / lengths[s]
        sign = -sign
    return g


@njit(cache=True)
def control_law(q, p, p_d, J, beta, g, lengths, kappa_max, velocity_limits, threshold,
                damping, unreachable_damping, least_squares, escape, escape_gain,
                escape_bend, limit_gain, rcond):
    """
    Return one step of the regulation law: qdot and what it found on the way.

    ``qdot = -J# beta e + (I - J^+ J) g + (I - J# J) g_escape``: J# the filtered
    inverse (the damped least-squares one with ``least_squares``), from one SVD with
    the exact J^+ of the subtasks' projector; g_escape the straight-pose escape
    (_escape), only with ``escape`` and while sigma_min < threshold. The subtasks go
    through the exact projector: with J# in its place, J (I - J# J) g is not 0 in the
    filtered directions, and a strong obstacle gradient then holds the tip off the
    goal (2.6 mm at threshold 0.02 in the default scenario). The escape goes through
    the filtered one: it is meant to act where J is singular, and its filtered
    projection lets it bend the straight sections out of the singularity. Then the
    curvature limits: an outward kappa rate above ``limit_gain`` times the room left
    to +-kappa_max is fixed at that rate, and the task is solved again on the free
    joints (the subtasks through their projectors), until no joint exceeds. Last,
    the whole vector is scaled down to ``velocity_limits`` (empty: none).

    Returns
    -------
    e : (5,)
        The task error p - p_d, angles wrapped (as controller.task_error).
    qdot : (2N,)
    sigma : (5,), descending
    limited : (2N,) bool
        The joints a curvature limit capped.
    scale : float
        The uniform scaling for the velocity limits (1: none).
    finite : bool
        False when qdot is not finite (then it is not scaled).

    """
    n = q.shape[0]
    m = p.shape[0]
    e = p - p_d
    for i in range(3, m):
        e[i] = _kin.wrap_scalar(e[i])
    task = -(beta * e)
    J_inv, J_exact, sigma = pseudoinverses(J, threshold, unreachable_damping if least_squares
                                           else damping, least_squares, rcond)
    qdot = _times(J_inv, task)
    has_g = False
    for j in range(n):
        if g[j] != 0.0:
            has_g = True
    if has_g:
        qdot += _project(J, J_exact, g)
    g_escape = np.zeros(n)
    if escape and sigma[m - 1] < threshold and escape_gain > 0.0:
        g_escape = _escape(q, e, sigma[m - 1], lengths, threshold, escape_gain, escape_bend)
        qdot += _project(J, J_inv, g_escape)

    # the curvature limits
    n_sec = n // 2
    upper = np.empty(n_sec)
    lower = np.empty(n_sec)
    for s in range(n_sec):
        upper[s] = limit_gain * (kappa_max[s] - q[2 * s + 1])
        lower[s] = limit_gain * (-kappa_max[s] - q[2 * s + 1])
    fixed = np.zeros(n, dtype=np.bool_)
    fixed_rate = np.zeros(n)
    for _ in range(n_sec):
        over = False
        for s in range(n_sec):
            j = 2 * s + 1
            if not fixed[j] and (qdot[j] > upper[s] or qdot[j] < lower[s]):
                fixed[j] = True
                fixed_rate[j] = min(max(qdot[j], lower[s]), upper[s])
                over = True
        if not over:
            break
        free = ~fixed
        Jf = _columns(J, free)
        task_rate = task - _times(J, fixed_rate)
        Jf_inv = _inverse(Jf, least_squares, threshold, damping, unreachable_damping, rcond)
        sub = _times(Jf_inv, task_rate)
        gf = g[free]
        has_gf = False
        for j in range(gf.shape[0]):
            if gf[j] != 0.0:
                has_gf = True
        if has_gf:
            Jf_exact = pseudoinverses(Jf, 1.0, 1.0, True, rcond)[1]
            sub += _project(Jf, Jf_exact, gf)
        sub += _project(Jf, Jf_inv, g_escape[free])
        qdot = fixed_rate.copy()
        qdot[free] = sub

    finite = True
    for j in range(n):
        if not math.isfinite(qdot[j]):
            finite = False
    scale = 1.0
    if finite and velocity_limits.shape[0] == n:
        ratio = 0.0
        for j in range(n):
            ratio = max(ratio, abs(qdot[j]) / velocity_limits[j])
        if ratio > 1.0:
            scale = 1.0 / ratio
            # the clip only removes the rounding of the division: never beyond a limit
            for j in range(n):
                qdot[j] = min(max(qdot[j] * scale, -velocity_limits[j]), velocity_limits[j])
    return e, qdot, sigma, fixed, scale, finite


@njit(cache=True)
def regulate(q, p_d, lengths, beta, g, kappa_max, velocity_limits, threshold, damping,
             unreachable_damping, least_squares, escape, escape_gain, escape_bend,
             limit_gain, rcond):
    """
    Return one step of the law at q with the figures SetpointController.compute reports.

    The task pose and its Jacobian at q (trunk_kinematics), control_law's step, then
    ||e||, the predicted decay rate -(e^T J qdot) / ||e||^2 (nan at e = 0) and how many
    joints a curvature limit capped: one call where numpy's took a dozen (about 10 us
    of a step of 40).

    Returns
    -------
    e, qdot, sigma, limited, scale, finite
        As control_law.
    e_norm : float
    progress : float
    n_limited : int

    """
    p, J = _kin.task_pose_and_jacobian(q, lengths)
    e, qdot, sigma, limited, scale, finite = control_law(
        q, p, p_d, J, beta, g, lengths, kappa_max, velocity_limits, threshold, damping,
        unreachable_damping, least_squares, escape, escape_gain, escape_bend, limit_gain,
        rcond)
    e2 = 0.0
    for i in range(e.shape[0]):
        e2 += e[i] * e[i]
    e_norm = math.sqrt(e2)
    progress = math.nan
    if e_norm > 0.0:
        rate = 0.0
        Jq = _times(J, qdot)
        for i in range(e.shape[0]):
            rate += e[i] * Jq[i]
        progress = -rate / e2
    n_limited = 0
    for j in range(limited.shape[0]):
        if limited[j]:
            n_limited += 1
    return e, qdot, sigma, limited, scale, finite, e_norm, progress, n_limited


def warm_up() -> None:
    """Run every kernel of this module (and trunk_kinematics') once."""
    _kin.warm_up()
    inputs_ok(np.zeros(4), np.zeros(5), np.zeros((0, 3)), np.zeros(0))
    inputs_ok(np.zeros(4), np.zeros(5), np.ones((2, 3)), np.ones(2))
    J = np.array([[1.0, 0.0, 0.5], [0.0, 1.0e-3, 0.0]])
    pseudoinverses(J, 0.02, 0.02, False, 1e-10)
    q = np.array([0.3, 1.0, -0.2, 0.0])
    lengths = np.array([0.2, 0.2])
    section = np.array([0, 0, 1])
    arc = np.array([0.0, 0.2, 0.1])
    clearance_penalty(q, lengths, section, arc, np.array([[0.0, 0.05, 0.2]]), np.array([0.03]),
                      0.02, 0.05)
    J = np.array([[1.0, 0.0, 0.5, 0.1], [0.0, 1.0e-3, 0.0, 0.2], [0.1, 0.2, 0.3, 0.4],
                  [0.0, 0.1, 0.0, 0.1], [0.2, 0.0, 0.1, 0.0]])
    for least_squares in (False, True):
        regulate(np.array([0.3, 10.0, -0.2, 0.0]), np.zeros(5), lengths, np.full(5, 2.0),
                 np.array([0.0, 0.1, 0.0, 0.0]), np.array([5.0, 5.0]), np.full(4, 1.0), 0.02,
                 0.02, 0.01, least_squares, True, 1.0, 0.05, 5.0, 1e-10)
        control_law(np.array([0.3, 10.0, -0.2, 0.0]), np.array([0.1, 0.0, 0.3, 4.0, 0.1]),
                    np.zeros(5), J, np.full(5, 2.0), np.array([0.0, 0.1, 0.0, 0.0]), lengths,
                    np.array([5.0, 5.0]), np.full(4, 1.0), 0.02, 0.02, 0.01, least_squares,
                    True, 1.0, 0.05, 5.0, 1e-10)
