"""
Closed-loop runs of a controller on the model alone (ROS-free): q integrated from qdot.

Used by the tests, the evaluation script and the benchmark: the robot is taken to do
exactly what it is told (qdot integrated with a fixed step, RK4 or Euler), with no
camera in the loop.
"""

from dataclasses import dataclass
import math
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np

from .controller import ControllerStatus, Obstacles


@dataclass
class Run:
    """A closed-loop run sampled at every integration step."""

    t: np.ndarray
    """Times (K,) (s)."""
    q: np.ndarray
    """Joint vectors (K, 2N)."""
    error_norm: np.ndarray
    """||e|| (K,)."""
    min_clearance: np.ndarray
    """Smallest body-obstacle clearance (K,) (m; inf without obstacles)."""
    qdot: np.ndarray
    """Every command evaluated, RK4 stages included (S, 2N)."""
    status: List[ControllerStatus]
    """Status at each sample (K,)."""
    converged_at: float
    """First time ||e|| <= stop_ratio ||e(0)|| (s); nan when never."""


def simulate(controller, q0: np.ndarray, p_d: np.ndarray, dt: float, t_end: float,
             obstacles: Obstacles = (), method: str = 'rk4',
             stop_ratio: Optional[float] = None,
             law: Optional[Callable[[np.ndarray], np.ndarray]] = None,
             stateful: bool = False) -> Run:
    """
    Integrate qdot = controller(q) from q0 with a fixed step.

    Parameters
    ----------
    controller : SetpointController
        Its ``compute(q, p_d, obstacles)`` gives the command and the diagnostics.
    q0 : (2N,)
        Start.
    p_d : (5,)
        Goal task pose.
    dt : float
        Step (s).
    t_end : float
        Duration (s).
    obstacles : sequence of (centre, radius)
        Spheres in trunk_base (m).
    method : str
        'rk4' or 'euler'.
    stop_ratio : float, optional
        Stop once ||e|| <= stop_ratio ||e(0)||.
    law : callable, optional
        A replacement law q -> qdot (e.g. the bare pseudoinverse); the controller
        still supplies the diagnostics.
    stateful : bool
        Call ``controller.step`` (progress watch, GOAL_UNREACHABLE) once per step
        and ``compute`` for the RK4 stages; else ``compute`` throughout.

    """
    q = np.asarray(q0, dtype=float).copy()
    ts, qs, norms, clear, status, cmds = [], [], [], [], [], []
    converged_at = math.nan

    if stateful:
        controller.reset()

    def command(x: np.ndarray, t: Optional[float] = None):
        if stateful and t is not None:
            out = controller.step(x, p_d, obstacles, t=t)
        elif stateful:
            out = controller.compute(x, p_d, obstacles, escape=not controller.given_up,
                                     least_squares=controller.given_up)
        else:
            out = controller.compute(x, p_d, obstacles)
        qdot = out.qdot if law is None else law(x)
        cmds.append(qdot)
        return out, qdot

    n_steps = int(math.ceil(t_end / dt - 1e-9))
    e0 = None
    for k in range(n_steps + 1):
        t = k * dt
        out, k1 = command(q, t)
        ts.append(t)
        qs.append(q.copy())
        norms.append(out.error_norm)
        clear.append(out.min_clearance)
        status.append(out.status)
        if e0 is None:
            e0 = out.error_norm
        if stop_ratio is not None and out.error_norm <= stop_ratio * e0:
            converged_at = t
            break
        if k == n_steps or not np.all(np.isfinite(k1)):
            break
        if method == 'euler':
            q = q + dt * k1
        elif method == 'rk4':
            _, k2 = command(q + 0.5 * dt * k1)
            _, k3 = command(q + 0.5 * dt * k2)
            _, k4 = command(q + dt * k3)
            q = q + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        else:
            raise ValueError(f'unknown method {method!r}')
    return Run(t=np.array(ts), q=np.array(qs), error_norm=np.array(norms),
               min_clearance=np.array(clear), qdot=np.array(cmds), status=status,
               converged_at=converged_at)


def bare_pseudoinverse_law(model, beta: float, p_d: np.ndarray
                           ) -> Callable[[np.ndarray], np.ndarray]:
    """
    Return the paper's law with the bare pseudoinverse and no subtask: -J^+ beta e.

    ``J^+`` is numpy's SVD pseudoinverse (singular values below 1e-15 relative are
    dropped, as ``J^T (J J^T)^-1`` [31] cannot even be formed where J loses rank).
    """
    from .controller import task_error

    beta = np.broadcast_to(np.asarray(beta, dtype=float), (5,))

    def law(q: np.ndarray) -> np.ndarray:
        p, J = model.task_pose_and_jacobian(q)
        return -np.linalg.pinv(J) @ (beta * task_error(p, p_d))
    return law


def reachable_goals(model, rng: np.random.Generator, count: int, bend: float
                    ) -> Sequence[np.ndarray]:
    """Return ``count`` task poses of random joint vectors (|kappa l| <= bend)."""
    return [model.task_pose(model.sample_q(rng, bend=bend)) for _ in range(count)]


def obstacle_scenario(model, body_radius: float, radius: float = 0.04,
                      graze: float = 0.005, beta: float = 1.0
                      ) -> Tuple[np.ndarray, np.ndarray, List[Tuple[np.ndarray, float]]]:
    """
    Return a start, a goal and a sphere beside the body's path between them.

    The trunk moves from a planar bend to a twisted one under the law without any
    subtask; at t = 0.8 / beta the end of section 2 passes a sphere of ``radius``
    placed beside it (across its motion and its tangent, on the side that leaves
    the start and the goal shapes clearer), its surface ``graze`` from the body's
    surface: the free run grazes it, closer than any useful clearance margin.

    Returns
    -------
    q0 : (2N,), p_d : (5,), obstacles : [(centre (3,), radius)]

    """
    from .controller import clearances, SetpointController

    n_sec = model.n_sections
    lengths = model.section_lengths
    q0 = np.zeros(model.n_joints)
    q0[1::2] = 0.3 / lengths
    q_goal = np.zeros(model.n_joints)
    q_goal[0] = 1.6
    q_goal[1::2] = 0.4 / lengths
    q_goal[1] = 0.5 / lengths[0]
    p_d = model.task_pose(q_goal)
    # the unobstructed path of the exact model: fine filter, no velocity limits
    free = SetpointController(model, beta=beta, subtask='none', body_radius=body_radius,
                              velocity_limits=None, singular_threshold=2e-4, damping=2e-4)
    dt = 0.1 / beta
    run = simulate(free, q0, p_d, dt, 1.0 / beta)
    pps = 5
    i = 1 + pps * min(2, n_sec)  # end of section 2
    P0 = model.backbone(run.q[8], pps)
    P1 = model.backbone(run.q[9], pps)
    across = np.cross(P1[i] - P0[i], P0[i + 1 if i + 1 < P0.shape[0] else i] - P0[i - 1])
    across /= np.linalg.norm(across)
    best = None
    for side in (1.0, -1.0):
        centre = P0[i] + side * across * (radius + body_radius + graze)
        ends = min(clearances(model.backbone(q, pps), centre[None], np.array([radius]),
                              body_radius).min() for q in (q0, q_goal))
        if best is None or ends > best[0]:
            best = (ends, centre)
    return q0, p_d, [(best[1], float(radius))]
