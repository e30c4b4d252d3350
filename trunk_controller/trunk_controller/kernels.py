"""
Compiled kernels of the control law (numba, ROS-free).

The inverses of the task Jacobian from one SVD (the filtered or damped inverse the
law uses and the exact pseudoinverse of the null-space projector), and the clearance
penalty over the backbone with its gradient. They walk the chain with
trunk_kinematics' kernels; ``warm_up()`` runs each once (the machine code is cached,
``cache=True``, see trunk_kinematics.kernels).
"""

import math

from numba import njit
import numpy as np
from trunk_kinematics import kernels as _kin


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


def warm_up() -> None:
    """Run every kernel of this module (and trunk_kinematics') once."""
    _kin.warm_up()
    J = np.array([[1.0, 0.0, 0.5], [0.0, 1.0e-3, 0.0]])
    pseudoinverses(J, 0.02, 0.02, False, 1e-10)
    q = np.array([0.3, 1.0, -0.2, 0.0])
    lengths = np.array([0.2, 0.2])
    section = np.array([0, 0, 1])
    arc = np.array([0.0, 0.2, 0.1])
    clearance_penalty(q, lengths, section, arc, np.array([[0.0, 0.05, 0.2]]), np.array([0.03]),
                      0.02, 0.05)
