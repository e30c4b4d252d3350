"""
Task-space setpoint regulation of a continuum robot (ROS-free core), paper Section 4.

The law is the paper's [34]::

    qdot = -J# beta e + (I - J# J) g,       e = p - p_d                    [28]

with what a real servo needs on top:

* ``J#`` is a singular-value-filtered pseudoinverse: every singular value of J at or
  above ``singular_threshold`` is inverted exactly, so away from singularities
  ``J# = J^+ = J^T (J J^T)^-1`` [31] and the closed loop is ``edot = -beta e`` [36]
  with the envelope ``||e(t)|| <= ||e(0)|| exp(-lambda t)`` [37]. Below the threshold
  the inverse gain ``1 / sigma`` is replaced by ``sigma / (sigma^2 + d^2 (1 -
  (sigma / eps)^2))`` (continuous at the threshold, zero at sigma = 0), so that qdot
  stays bounded however close J comes to losing rank.
* The straight pose (the trunk's home) is singular: with every section straight the
  twist columns of J vanish, and the tip can only move in the plane the twists
  select. There, those twists are free (moving them does not move anything), and an
  escape term turns the straight distal sections' twists, in the null space, so that
  their bending plane contains the tip's error, and draws their curvatures towards a
  small alternating (S) bend, which the projection keeps from moving the tip at
  first order; the lost directions of J reappear and the loop bends out of the
  singularity instead of freezing (even for a goal straight above the base). The
  escape acts only while the smallest singular value is below the threshold.
* A goal that stops making progress (step(): ||e|| not falling for stall_time) is
  reported GOAL_UNREACHABLE; from then on, for that goal, a damped least-squares
  inverse (always a descent direction for ||e||) replaces J# and the escape is off,
  so the robot settles at the nearest reachable pose (a local minimum of ||e||).
* g is the paper's posture term ``gamma (q_r - q)`` [35], and/or the negative
  gradient of a clearance penalty over backbone points (spheres of a given radius,
  the body's radius and a margin), projected into the null space, so that the tip
  task is not disturbed while the body keeps clear.
* Curvature limits ``|kappa_s l_s| <= max_bend_s - margin``: near a limit the
  outward curvature rate is capped (a first-order barrier, so the bound is never
  crossed in continuous time) and the task is re-solved with the capped joints
  fixed; per-joint velocity limits scale the whole vector (its direction is kept).
* Non-finite input gives a zero output and ``HALTED_INVALID_INPUT``.
"""

import dataclasses
from dataclasses import dataclass, field
import enum
import math
from typing import Any, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
from trunk_kinematics import (load_parameters, matrix_from_quaternion, tangent_angles,
                              TrunkModel, unit_quaternion, wrap_angle)
from trunk_kinematics.params import ParamSpec, ParamTable, ParamType

from . import kernels as _kernels

ArrayLike = Union[Sequence[float], np.ndarray]
Obstacles = Sequence[Tuple[ArrayLike, float]]

SUBTASK_MODES = ('posture', 'obstacles', 'both', 'none')
_PINV_RCOND = 1e-10
"""The exact pseudoinverse J^+ drops singular values below this times the largest."""
_NO_LIMITS = np.zeros(0)
"""kernels.control_law's velocity_limits when there are none."""
NODE_NAME = 'trunk_controller'
"""The controller node's default name: its section of the parameters file."""


class ControllerStatus(enum.Enum):
    """What the controller did in one step (the most important condition wins)."""

    CONVERGING = 0
    """The error decreases under the law."""
    CONVERGED = 1
    """||e|| is at or below the convergence tolerance."""
    NEAR_SINGULARITY = 2
    """A singular value of J is below the threshold: that direction is damped."""
    AT_LIMIT = 3
    """A curvature limit capped a joint rate; the task was re-solved without it."""
    GOAL_UNREACHABLE = 4
    """The error has stopped decreasing while not converged (nearest reachable pose)."""
    HALTED_STALE_INPUT = 5
    """No recent estimate (set by the node's watchdog): zero output."""
    HALTED_INVALID_INPUT = 6
    """Non-finite or malformed q, goal or obstacle: zero output."""
    NO_GOAL = 7
    """No goal has been given yet (set by the node): zero output."""


class GoalStatus(enum.Enum):
    """Whether a goal pose could be turned into a task setpoint."""

    OK = 0
    NOT_FINITE = 1
    ZERO_QUATERNION = 2


@dataclass
class ControllerOutput:
    """The command of one step and its diagnostics."""

    qdot: np.ndarray
    """Joint velocity command (2N,) (rad/s and 1/(m s))."""
    status: ControllerStatus
    error: np.ndarray = field(default_factory=lambda: np.full(5, np.nan))
    """e = p - p_d with wrapped angles (5,)."""
    error_norm: float = math.nan
    condition_number: float = math.nan
    """sigma_max / sigma_min of J (inf when J has lost rank)."""
    sigma_min: float = math.nan
    min_clearance: float = math.inf
    """Smallest distance between the body surface and an obstacle surface (m)."""
    scale: float = 1.0
    """Uniform velocity scaling applied for the per-joint limits (1: none)."""
    limited_joints: Tuple[int, ...] = ()
    """Joints whose rate a curvature limit capped."""
    progress_rate: float = math.nan
    """-(e^T J qdot) / ||e||^2: the error's predicted exponential decay rate (1/s)."""


# ------------------------------------------------------------------ pure functions
def task_error(p: ArrayLike, p_d: ArrayLike) -> np.ndarray:
    """Return e = p - p_d [28] with the angle entries (theta_x, theta_y) wrapped, (..., 5)."""
    e = np.asarray(p, dtype=float) - np.asarray(p_d, dtype=float)
    e[..., 3:] = wrap_angle(e[..., 3:])
    return e


def goal_from_pose(position: ArrayLike, quaternion_xyzw: ArrayLike
                   ) -> Tuple[Optional[np.ndarray], GoalStatus]:
    """
    Map a goal pose to the task setpoint p_d = [x, y, z, theta_x, theta_y].

    The position is taken as is; the angles are those of the z axis of the
    orientation (``tangent_angles(R[:, 2])``); the rotation about that axis is not
    controlled. The quaternion is normalised; a zero or non-finite one is refused.

    Returns
    -------
    p_d : (5,) or None
    status : GoalStatus

    """
    x = np.asarray(position, dtype=float).reshape(-1)
    quat = np.asarray(quaternion_xyzw, dtype=float).reshape(-1)
    if x.size != 3 or quat.size != 4 or not (np.all(np.isfinite(x))
                                             and np.all(np.isfinite(quat))):
        return None, GoalStatus.NOT_FINITE
    try:
        # scaled before the norm: a component of 1e200 does not overflow it
        unit = unit_quaternion(quat, min_norm=1e-9)
    except ValueError:
        return None, GoalStatus.ZERO_QUATERNION
    R = matrix_from_quaternion(unit)
    theta_x, theta_y = tangent_angles(R[:, 2])
    return np.array([x[0], x[1], x[2], theta_x, theta_y]), GoalStatus.OK


def filtered_pseudoinverse(J: np.ndarray, threshold: float, damping: float
                           ) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return the singular-value-filtered pseudoinverse of J and J's singular values.

    ``J# = V diag(h(sigma)) U^T`` with ``h = 1 / sigma`` for sigma >= threshold (so J#
    equals J^+ there) and ``h = sigma / (sigma^2 + damping^2 (1 - (sigma /
    threshold)^2))`` below it: continuous, 0 at sigma = 0, and at most about
    ``1 / threshold`` when ``damping >= threshold``.

    Parameters
    ----------
    J : (m, n)
        The Jacobian, m <= n.
    threshold : float
        Singular values at or above it are inverted exactly (> 0).
    damping : float
        Damping below the threshold (> 0).

    Returns
    -------
    J_pinv : (n, m)
    sigma : (m,), descending

    """
    J_pinv, _, sigma = _kernels.pseudoinverses(_as_matrix(J), float(threshold),
                                               float(damping), False, _PINV_RCOND)
    return J_pinv, sigma


def _as_matrix(J: np.ndarray) -> np.ndarray:
    """Return J as a contiguous float64 matrix (what the kernels take; J[:, free] is not)."""
    return np.ascontiguousarray(J, dtype=float)


def zero_output(n_joints: int, status: ControllerStatus) -> ControllerOutput:
    """Return a zero command of ``status`` (input refused, stale, no goal)."""
    return ControllerOutput(np.zeros(n_joints), status)


def obstacle_array(obstacles: Obstacles) -> Tuple[np.ndarray, np.ndarray]:
    """Return obstacle centres (K, 3) and radii (K,) of (centre, radius) pairs."""
    obstacles = list(obstacles)
    if not obstacles:
        return np.zeros((0, 3)), np.zeros(0)
    centres = np.array([np.asarray(c, dtype=float).reshape(3) for c, _ in obstacles])
    radii = np.array([float(r) for _, r in obstacles])
    return centres, radii


def clearances(points: np.ndarray, centres: np.ndarray, radii: np.ndarray,
               body_radius: float) -> np.ndarray:
    """Return the surface distances (M, K) of body points to spheres (m)."""
    diff = points[:, None, :] - centres[None, :, :]
    return np.linalg.norm(diff, axis=2) - radii[None, :] - body_radius


def clearance_penalty(model: TrunkModel, q: ArrayLike, centres: np.ndarray,
                      radii: np.ndarray, body_radius: float, activation: float,
                      points_per_section: int = 5
                      ) -> Tuple[float, np.ndarray, float]:
    """
    Return a clearance penalty over the backbone, its gradient in q, and the clearance.

    ``P(q) = 1/2 sum_{i,k} max(0, activation - d_ik(q))^2``, d_ik the distance from
    the body surface around backbone point i to the surface of sphere k; points come
    from ``model.backbone_jacobians``, so ``dP/dq = -sum (activation - d)_+ n^T J_i``.

    Parameters
    ----------
    model : TrunkModel
        The robot.
    q : (2N,)
        Joint vector.
    centres : (K, 3)
        Obstacle sphere centres in trunk_base (m).
    radii : (K,)
        Their radii (m).
    body_radius : float
        Radius of the trunk's body (m).
    activation : float
        Clearance below which the penalty acts (m).
    points_per_section : int
        Backbone samples per section.

    Returns
    -------
    penalty : float
    gradient : (2N,)
    min_clearance : float
        Smallest d_ik (inf without obstacles).

    """
    q = model.check_q(q)
    if centres.shape[0] == 0:
        return 0.0, np.zeros(model.n_joints), math.inf
    section, arc = model.backbone_arc(points_per_section)
    penalty, gradient, d_min = _kernels.clearance_penalty(
        q, model.section_lengths, section, arc, np.ascontiguousarray(centres, dtype=float),
        np.ascontiguousarray(radii, dtype=float), float(body_radius), float(activation))
    return float(penalty), gradient, float(d_min)


def _as_limits(value, n_joints: int, what: str) -> Optional[np.ndarray]:
    """Return per-joint limits (2N,) from None, a scalar, (2,) phi/kappa or (2N,)."""
    if value is None:
        return None
    v = np.asarray(value, dtype=float).reshape(-1)
    if v.size == 1:
        v = np.full(n_joints, v[0])
    elif v.size == 2:
        v = np.tile(v, n_joints // 2)
    if v.size != n_joints or not np.all(np.isfinite(v)) or np.any(v <= 0.0):
        raise ValueError(f'{what} must be > 0: a scalar, (phi, kappa) or {n_joints} values, '
                         f'got {value}')
    return v


# ------------------------------------------------------------------ parameters
def _not_empty(value) -> Optional[str]:
    return None if len(value) >= 1 else 'must have 1, 2 or 2N entries'


CONTROLLER_PARAMETERS = ParamTable([
    ParamSpec('beta', ParamType.FLOAT_LIST, (2.0,),
              'Task gain beta (1/s): 1 value or the 5 diagonal entries; lambda = min(beta) '
              'sets the envelope [37].', range=(1e-6, 1e3), length=(1, 5)),
    ParamSpec('gamma', ParamType.FLOAT, 0.5,
              'Posture subtask gain gamma of g = gamma (q_r - q) [35] (1/s).',
              range=(0.0, 1e3)),
    ParamSpec('q_r', ParamType.FLOAT_LIST, None,
              "Posture of the posture subtask, q (rad, 1/m); the node's default is the "
              "robot's q_ref."),
    ParamSpec('subtask', ParamType.STR, 'obstacles',
              'Null-space subtask: which terms make g.', choices=SUBTASK_MODES),
    ParamSpec('clearance_margin', ParamType.FLOAT, 0.02,
              'Clearance kept between body and obstacle surfaces (m).', range=(0.0, 10.0)),
    ParamSpec('obstacle_influence', ParamType.FLOAT, 0.03,
              'The clearance penalty acts below clearance_margin + this (m).',
              range=(0.0, 10.0)),
    ParamSpec('obstacle_gain', ParamType.FLOAT, 2e4,
              "Gain of the clearance penalty gradient in g (1/(m^2 s) in q's units squared).",
              range=(0.0, 1e9)),
    ParamSpec('points_per_section', ParamType.INT, 5,
              'Backbone samples per section for the clearance.', range=(1, 100)),
    ParamSpec('velocity_limits', ParamType.FLOAT_LIST, (2.0, 10.0),
              'Joint velocity limits (phi rad/s, kappa 1/(m s)): 1 value, (phi, kappa) or 2N '
              'values; the whole vector is scaled to respect them.', range=(1e-9, 1e6),
              check=_not_empty),
    ParamSpec('bend_margin', ParamType.FLOAT, 0.1,
              'Curvature limit margin: |kappa l| <= max_bend - this (rad).',
              range=(0.0, math.pi)),
    ParamSpec('limit_gain', ParamType.FLOAT, 5.0,
              'Outward curvature rate near a limit <= this times the room left (1/s).',
              range=(1e-6, 1e6)),
    ParamSpec('singular_threshold', ParamType.FLOAT, 0.005,
              'Singular values of J below this are filtered; above, J# = J^+. It keeps the '
              "estimate's noise near the straight pose from being inverted into large twist "
              'rates; with the fused, filtered estimate of several cameras 0.005 suffices '
              '(0.02 made goals near a singular shape converge 2-5 times slower).',
              range=(1e-12, 1e3)),
    ParamSpec('damping', ParamType.FLOAT, 0.005,
              'Damping of the filtered singular values.', range=(1e-12, 1e3)),
    ParamSpec('escape_gain', ParamType.FLOAT, 1.0,
              'Rate of the straight-pose singularity escape (1/s).', range=(0.0, 1e3)),
    ParamSpec('escape_bend', ParamType.FLOAT, 0.05,
              'A section counts as straight for the escape below |kappa l| = this (rad).',
              range=(0.0, math.pi)),
    ParamSpec('tolerance', ParamType.FLOAT, 5e-3,
              "||e|| at or below this counts as converged; above the estimate's noise, or "
              'a noisy plateau reads as GOAL_UNREACHABLE.', range=(1e-12, 10.0)),
    ParamSpec('stall_time', ParamType.FLOAT, 2.0,
              'GOAL_UNREACHABLE when ||e|| has not fallen by stall_fraction for this long '
              '(s).', range=(1e-6, 1e6)),
    ParamSpec('stall_fraction', ParamType.FLOAT, 1e-3,
              'Relative decrease of ||e|| that counts as progress over stall_time.',
              range=(1e-9, 1.0)),
    ParamSpec('unreachable_damping', ParamType.FLOAT, 0.01,
              'Damping of the least-squares inverse used once a goal is unreachable.',
              range=(1e-9, 1e3)),
])
"""The controller core's parameters: the one source of their defaults."""

_D = {k: tuple(v) if isinstance(v, list) else v
      for k, v in CONTROLLER_PARAMETERS.defaults().items()}


@dataclass(frozen=True)
class ControllerConfig:
    """The settings of a SetpointController (the names of CONTROLLER_PARAMETERS)."""

    beta: Union[float, ArrayLike] = _D['beta']
    gamma: float = _D['gamma']
    q_r: Optional[ArrayLike] = None
    subtask: str = _D['subtask']
    clearance_margin: float = _D['clearance_margin']
    obstacle_influence: float = _D['obstacle_influence']
    obstacle_gain: float = _D['obstacle_gain']
    points_per_section: int = _D['points_per_section']
    velocity_limits: Optional[ArrayLike] = _D['velocity_limits']
    bend_margin: float = _D['bend_margin']
    limit_gain: float = _D['limit_gain']
    singular_threshold: float = _D['singular_threshold']
    damping: float = _D['damping']
    escape_gain: float = _D['escape_gain']
    escape_bend: float = _D['escape_bend']
    tolerance: float = _D['tolerance']
    stall_time: float = _D['stall_time']
    stall_fraction: float = _D['stall_fraction']
    unreachable_damping: float = _D['unreachable_damping']

    def __post_init__(self) -> None:
        """Hold the vector settings as tuples, so that configs compare by value."""
        for name in ('beta', 'q_r', 'velocity_limits'):
            value = getattr(self, name)
            if value is not None and not isinstance(value, (int, float)):
                object.__setattr__(self, name,
                                   tuple(float(v) for v in np.asarray(value).reshape(-1)))

    @classmethod
    def from_values(cls, values: Mapping[str, Any]) -> 'ControllerConfig':
        """
        Build from parameter values (the table's names), coerced and checked.

        Names not given take the table's defaults; q_r, which has none, stays None
        (no posture term) unless given.

        Raises
        ------
        ParamError
            Naming the first unknown or refused parameter.

        """
        return cls(**CONTROLLER_PARAMETERS.resolve(values))

    @classmethod
    def from_yaml(cls, path: Optional[str] = None) -> 'ControllerConfig':
        """Read the trunk_controller section of a parameters file (default: the installed)."""
        section = load_parameters(path, NODE_NAME)
        return cls.from_values({k: v for k, v in section.items()
                                if k in CONTROLLER_PARAMETERS})

    def replaced(self, **changes: Any) -> 'ControllerConfig':
        """Return a copy with some fields changed."""
        return dataclasses.replace(self, **changes)


# ------------------------------------------------------------------ controller
class SetpointController:
    """
    The setpoint regulation law [34] with filtered pseudoinverse, subtasks and limits.

    The defaults of the keywords are those of CONTROLLER_PARAMETERS (the node's
    defaults too); ``configure`` changes them later without losing step()'s history.

    Parameters
    ----------
    model : TrunkModel
    beta : float or (5,)
        Diagonal task gain (1/s), > 0; lambda = min(beta) sets the envelope [37].
    gamma : float
        Gain of the posture subtask g = gamma (q_r - q) [35] (1/s), >= 0.
    q_r : (2N,), optional
        Posture of the subtask; None leaves the posture term out.
    subtask : str
        'posture', 'obstacles', 'both' or 'none': which terms make g.
    body_radius : float
        Radius of the trunk's body (m), for clearances.
    clearance_margin : float
        Clearance the obstacle subtask keeps (m).
    obstacle_influence : float
        The penalty acts below clearance_margin + this (m).
    obstacle_gain : float
        Gain k of the obstacle term g = -k dP/dq (P in m^2; 1/(m^2 s) times q's units
        squared). It is large because the null space moves a body point by only
        about 0.02 m per unit of q.
    points_per_section : int
        Backbone samples per section for the clearance.
    velocity_limits : None, float, (phi, kappa) or (2N,)
        |qdot_j| limits (rad/s, 1/(m s)); the whole vector is scaled to respect them.
    bend_margin : float
        Curvature limit margin (rad): |kappa_s l_s| is kept <= max_bend_s - margin.
    limit_gain : float
        Outward curvature rate near a limit is capped at limit_gain times the room
        left (1/s), so the bound is approached exponentially and never crossed.
    singular_threshold : float
        Singular values of J below this are filtered (J's units: m and rad per rad
        and 1/m); above it J# = J^+.
    damping : float
        Damping of the filtered singular values (same units); None: the threshold.
    escape_gain : float
        Rate (1/s) at which the twists of straight distal sections turn towards the
        tip error's direction while J is near the straight-pose singularity.
    escape_bend : float
        A section counts as straight for the escape term below |kappa l| = this (rad).
    tolerance : float
        ||e|| at or below this is CONVERGED.
    stall_time : float
        step(): GOAL_UNREACHABLE when ||e|| has not fallen by stall_fraction over this
        long (s).
    stall_fraction : float
        Relative decrease of ||e|| that counts as progress over stall_time.
    unreachable_damping : float
        Damping of the least-squares inverse used once a goal is found unreachable.

    """

    def __init__(self, model: TrunkModel, beta: Union[float, ArrayLike] = _D['beta'],
                 gamma: float = _D['gamma'], q_r: Optional[ArrayLike] = None,
                 subtask: str = _D['subtask'], body_radius: float = 0.03,
                 clearance_margin: float = _D['clearance_margin'],
                 obstacle_influence: float = _D['obstacle_influence'],
                 obstacle_gain: float = _D['obstacle_gain'],
                 points_per_section: int = _D['points_per_section'],
                 velocity_limits=_D['velocity_limits'],
                 bend_margin: float = _D['bend_margin'],
                 limit_gain: float = _D['limit_gain'],
                 singular_threshold: float = _D['singular_threshold'],
                 damping: Optional[float] = _D['damping'],
                 escape_gain: float = _D['escape_gain'],
                 escape_bend: float = _D['escape_bend'],
                 tolerance: float = _D['tolerance'], stall_time: float = _D['stall_time'],
                 stall_fraction: float = _D['stall_fraction'],
                 unreachable_damping: float = _D['unreachable_damping']) -> None:
        self.model = model
        if not (math.isfinite(body_radius) and body_radius >= 0.0):
            raise ValueError(f'body_radius must be finite and >= 0, got {body_radius}')
        self.body_radius = float(body_radius)
        self.config = ControllerConfig(
            beta=beta, gamma=gamma, q_r=q_r, subtask=subtask,
            clearance_margin=clearance_margin, obstacle_influence=obstacle_influence,
            obstacle_gain=obstacle_gain, points_per_section=points_per_section,
            velocity_limits=velocity_limits, bend_margin=bend_margin,
            limit_gain=limit_gain, singular_threshold=singular_threshold,
            damping=singular_threshold if damping is None else damping,
            escape_gain=escape_gain, escape_bend=escape_bend, tolerance=tolerance,
            stall_time=stall_time, stall_fraction=stall_fraction,
            unreachable_damping=unreachable_damping)
        self.configure(self.config)
        self.reset()

    @classmethod
    def from_config(cls, model: TrunkModel, config: 'ControllerConfig',
                    body_radius: float = 0.03) -> 'SetpointController':
        """Make a controller from a ControllerConfig (e.g. ``ControllerConfig.from_values``)."""
        return cls(model, body_radius=body_radius, **dataclasses.asdict(config))

    def check(self, config: 'ControllerConfig') -> Optional[str]:
        """Return why ``config`` cannot be applied to this robot, or None when it can."""
        try:
            self._checked(config)
        except (TypeError, ValueError) as err:
            return str(err)
        return None

    def configure(self, config: 'ControllerConfig') -> None:
        """
        Apply new gains and settings, keeping step()'s progress (stall) history.

        Raises
        ------
        ValueError
            With the reason; the controller is then unchanged.

        """
        values = self._checked(config)
        for name, value in values.items():
            setattr(self, name, value)
        self.config = config

    def _checked(self, c: 'ControllerConfig') -> dict:
        """Return the attributes of a config, checked against the model (ValueError)."""
        model = self.model
        n = model.n_joints
        beta = np.asarray(c.beta, dtype=float).reshape(-1)
        if beta.size not in (1, 5):
            raise ValueError(f'beta must be a scalar or 5 values, got {c.beta}')
        beta = np.broadcast_to(beta, (5,)).copy()
        if not (np.all(np.isfinite(beta)) and np.all(beta > 0.0)):
            raise ValueError(f'beta must be finite and > 0, got {c.beta}')
        if not (math.isfinite(c.gamma) and c.gamma >= 0.0):
            raise ValueError(f'gamma must be finite and >= 0, got {c.gamma}')
        q_r = None
        if c.q_r is not None:
            q_r = np.asarray(c.q_r, dtype=float).reshape(-1)
            if q_r.size != n:
                raise ValueError(f'q_r must have {n} values, got {q_r.size}')
            if not np.all(np.isfinite(q_r)):
                raise ValueError('q_r must be finite')
        if c.subtask not in SUBTASK_MODES:
            raise ValueError(f'subtask must be one of {SUBTASK_MODES}, got {c.subtask!r}')
        for name in ('clearance_margin', 'obstacle_influence', 'obstacle_gain',
                     'bend_margin', 'escape_gain', 'escape_bend'):
            value = getattr(c, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f'{name} must be finite and >= 0, got {value}')
        for name in ('limit_gain', 'tolerance', 'stall_time', 'stall_fraction',
                     'singular_threshold', 'damping', 'unreachable_damping'):
            value = getattr(c, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} must be finite and > 0, got {value}')
        if np.any(c.bend_margin >= model.max_bend):
            raise ValueError(f'bend_margin {c.bend_margin} leaves no range below max_bend '
                             f'{model.max_bend}')
        if int(c.points_per_section) < 1:
            raise ValueError('points_per_section must be >= 1')
        return {
            'beta': beta, 'gamma': float(c.gamma), 'q_r': q_r, 'subtask': c.subtask,
            'clearance_margin': float(c.clearance_margin),
            'obstacle_influence': float(c.obstacle_influence),
            'obstacle_gain': float(c.obstacle_gain),
            'points_per_section': int(c.points_per_section),
            'velocity_limits': _as_limits(c.velocity_limits, n, 'velocity_limits'),
            'bend_margin': float(c.bend_margin), 'limit_gain': float(c.limit_gain),
            'singular_threshold': float(c.singular_threshold), 'damping': float(c.damping),
            'unreachable_damping': float(c.unreachable_damping),
            'escape_gain': float(c.escape_gain), 'escape_bend': float(c.escape_bend),
            'tolerance': float(c.tolerance), 'stall_time': float(c.stall_time),
            'stall_fraction': float(c.stall_fraction),
            'kappa_max': (model.max_bend - float(c.bend_margin)) / model.section_lengths}

    @property
    def lam(self) -> float:
        """Return lambda, the smallest task gain (1/s) of the envelope [37]."""
        return float(self.beta.min())

    @property
    def given_up(self) -> bool:
        """Tell whether step() has found the current goal unreachable."""
        return self._given_up

    def reset(self) -> None:
        """Forget the progress history of step() (call on a new goal)."""
        self._goal = None
        self._t = 0.0
        self._ref_time = 0.0
        self._ref_norm = math.inf
        self._stalled = False
        self._given_up = False

    def restart_progress_window(self, t: float) -> None:
        """
        Start step()'s stall window afresh at ``t`` (s), keeping the best ||e|| so far.

        For a caller whose robot was held still for lack of input (no fresh estimate):
        the error could not fall then, which says nothing about the goal. A goal
        already found unreachable stays so.
        """
        if self._goal is not None:
            self._ref_time = float(t)
            self._t = float(t)

    # ------------------------------------------------------------- the law
    def velocity(self, q: ArrayLike, p_d: ArrayLike, obstacles: Obstacles = ()
                 ) -> np.ndarray:
        """Return the commanded joint velocity qdot (2N,) for estimate q and goal p_d."""
        return self.compute(q, p_d, obstacles).qdot

    def compute(self, q: ArrayLike, p_d: ArrayLike, obstacles: Obstacles = (),
                escape: bool = True, least_squares: bool = False) -> ControllerOutput:
        """
        Compute qdot and the diagnostics of one step (stateless).

        Parameters
        ----------
        q : (2N,)
            Joint estimate.
        p_d : (5,)
            Task setpoint [x, y, z, theta_x, theta_y] in trunk_base.
        obstacles : sequence of (centre (3,), radius)
            Spheres in trunk_base (m).
        escape : bool
            Whether the singularity escape term may act (step() turns it off once
            the goal is found unreachable).
        least_squares : bool
            Use the damped least-squares inverse instead of J# (step() does once the
            goal is found unreachable): the robot then settles where ||e|| is least.

        Returns
        -------
        ControllerOutput

        """
        n = self.model.n_joints
        try:
            # contiguous float arrays: the kernels' types (another layout would compile
            # a new machine code in the loop)
            q = np.ascontiguousarray(q, dtype=float).reshape(-1)
            p_d = np.ascontiguousarray(p_d, dtype=float).reshape(-1)
            centres, radii = obstacle_array(obstacles)
        except (TypeError, ValueError):
            return zero_output(n, ControllerStatus.HALTED_INVALID_INPUT)
        if q.size != n or p_d.size != 5 or not _kernels.inputs_ok(q, p_d, centres, radii):
            return zero_output(n, ControllerStatus.HALTED_INVALID_INPUT)

        g = np.zeros(n)
        if self.subtask in ('posture', 'both') and self.q_r is not None and self.gamma > 0:
            g += self.gamma * self._posture_error(q)
        min_clearance = math.inf
        if self.subtask in ('obstacles', 'both') and centres.shape[0]:
            _, grad, min_clearance = clearance_penalty(
                self.model, q, centres, radii, self.body_radius,
                self.clearance_margin + self.obstacle_influence, self.points_per_section)
            g -= self.obstacle_gain * grad
        elif centres.shape[0]:
            points = self.model.backbone(q, self.points_per_section)
            min_clearance = float(clearances(points, centres, radii, self.body_radius).min())
        # the law itself, compiled with the task pose and Jacobian it starts from: the
        # inverses, the subtasks' and the escape's projections, the curvature and the
        # velocity limits, then ||e|| and the decay rate (kernels.regulate)
        e, qdot, sigma, limited_mask, scale, finite, e_norm, progress, n_limited = \
            _kernels.regulate(
                q, p_d, self.model.section_lengths, self.beta, g, self.kappa_max,
                _NO_LIMITS if self.velocity_limits is None else self.velocity_limits,
                self.singular_threshold, self.damping, self.unreachable_damping,
                bool(least_squares), bool(escape), self.escape_gain, self.escape_bend,
                self.limit_gain, _PINV_RCOND)
        if not finite:
            return zero_output(n, ControllerStatus.HALTED_INVALID_INPUT)
        limited = tuple(np.flatnonzero(limited_mask).tolist()) if n_limited else ()
        sigma_min = float(sigma[-1])
        near_singular = sigma_min < self.singular_threshold

        if e_norm <= self.tolerance:
            status = ControllerStatus.CONVERGED
        elif limited:
            status = ControllerStatus.AT_LIMIT
        elif near_singular:
            status = ControllerStatus.NEAR_SINGULARITY
        else:
            status = ControllerStatus.CONVERGING
        cond = math.inf if sigma_min <= 0.0 else float(sigma[0]) / sigma_min
        return ControllerOutput(qdot=qdot, status=status, error=e, error_norm=e_norm,
                                condition_number=cond, sigma_min=sigma_min,
                                min_clearance=min_clearance, scale=scale,
                                limited_joints=limited, progress_rate=progress)

    def step(self, q: ArrayLike, p_d: ArrayLike, obstacles: Obstacles = (),
             t: Optional[float] = None) -> ControllerOutput:
        """
        Compute like compute() and watch progress: GOAL_UNREACHABLE when it stalls.

        ``t`` (s) is the time of the estimate (default: 0.01 s after the last call).
        When ||e|| has not fallen by ``stall_fraction`` within ``stall_time`` while not
        converged, the status becomes GOAL_UNREACHABLE, and the singularity escape
        term is turned off and the damped least-squares inverse replaces J# until the
        goal changes: the robot then settles at the nearest reachable pose (a local
        minimum of ||e||; it may be the singular straight pose, which escaping would
        only make worse). A new goal resets this.
        """
        goal = np.asarray(p_d, dtype=float).reshape(-1)
        new_goal = self._goal is None or goal.shape != self._goal.shape or \
            not (goal == self._goal).all()
        given_up = self._given_up and not new_goal
        out = self.compute(q, p_d, obstacles, escape=not given_up, least_squares=given_up)
        if new_goal:
            self.reset()
            self._goal = goal.copy()
            self._t = 0.0 if t is None else float(t)
            self._ref_time = self._t
        else:
            self._t = self._t + 0.01 if t is None else float(t)
        if out.status in (ControllerStatus.HALTED_INVALID_INPUT, ControllerStatus.CONVERGED):
            self._ref_time, self._ref_norm, self._stalled = self._t, math.inf, False
            return out
        if out.error_norm < self._ref_norm * (1.0 - self.stall_fraction):
            self._ref_norm = out.error_norm
            self._ref_time = self._t
            self._stalled = False
        elif self._t - self._ref_time >= self.stall_time:
            self._stalled = True
            self._given_up = True
        if self._stalled or self._given_up:
            out.status = ControllerStatus.GOAL_UNREACHABLE
        return out

    # ------------------------------------------------------------- pieces
    def _posture_error(self, q: np.ndarray) -> np.ndarray:
        """Return q_r - q with the twist entries wrapped, (2N,)."""
        d = self.q_r - q
        d[0::2] = wrap_angle(d[0::2])
        return d
