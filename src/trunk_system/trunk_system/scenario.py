"""
Goal sequences run on the model alone (ROS-free): the main job's scenario, checked.

The main job regulates the tip to several goals one after another, with obstacles
beside the way. This module runs the same sequence with the controller core
(``SetpointController.step``, the node's parameters: the YAML's controller section
over the parameter table's defaults) integrated on the model
(``trunk_controller.simulation.simulate``, q taken to do exactly what it is told),
with the obstacle subtask and without it (``subtask='none'``), so that the run
report can state what the subtask buys: the body's clearance without it, next to
the live clearance with it. It also draws random reachable goal sequences and
searches for a scenario whose obstacle matters (``search_scenario``; how the main
job's default was chosen).
"""

from dataclasses import dataclass
import enum
import math
from typing import List, Optional, Sequence, Tuple

import numpy as np
from trunk_controller.controller import (ControllerConfig, ControllerStatus,
                                         SetpointController, task_error)
from trunk_controller.simulation import simulate
from trunk_kinematics import RobotConfig, TrunkModel

Obstacles = Sequence[Tuple[Sequence[float], float]]

MODEL_DT = 0.01
"""RK4 step of the model-only runs (s); the loop's frame period is far shorter, and
with lambda = 2 1/s the step is 1/50 of the time constant."""


class GoalOutcome(enum.Enum):
    """How one goal of a sequence ended."""

    CONVERGED = 0
    """The tip stayed within tolerance for the hold time."""
    TIMED_OUT = 1
    """The goal's time limit passed first."""
    UNREACHABLE = 2
    """The controller reported GOAL_UNREACHABLE (its stall watch)."""


def make_controller(params: Optional[str] = None, **changes) -> SetpointController:
    """
    Return the core controller the node builds from ``params``, with ``changes`` applied.

    The node's way: the YAML's trunk_controller section over the parameter table's
    defaults (``ControllerConfig.from_yaml``), q_r defaulting to the robot's q_ref,
    the robot's body radius. ``changes`` are parameter names (e.g. ``subtask='none'``).
    """
    config = RobotConfig.from_yaml(params)
    core = ControllerConfig.from_yaml(params)
    if core.q_r is None:
        core = core.replaced(q_r=tuple(float(v) for v in config.q_ref))
    if changes:
        core = core.replaced(**changes)
    return SetpointController.from_config(config.model(), core, config.body_radius)


@dataclass
class GoalRun:
    """One goal of a model-only sequence."""

    p_d: np.ndarray
    """The goal (5,)."""
    outcome: GoalOutcome
    time_to_converge: float
    """Time from the goal's start to the start of the held tolerance (s; nan if not)."""
    final_position_error: float
    """Tip position error at the goal's end (m)."""
    final_direction_error: float
    """Tip direction error at the goal's end (rad)."""
    min_clearance: float
    """Smallest body-obstacle clearance during the goal (m; inf without obstacles)."""
    q_end: np.ndarray
    """The joint vector at the goal's end (2N,)."""


def within_tolerance(model: TrunkModel, q: np.ndarray, p_d: np.ndarray,
                     position_tol: float, angle_tol: float) -> np.ndarray:
    """
    Tell, per joint vector, whether the tip is within tolerance of p_d.

    Parameters
    ----------
    model : TrunkModel
        The robot.
    q : (K, 2N)
        Joint vectors.
    p_d : (5,)
        The goal.
    position_tol : float
        Tip position tolerance (m).
    angle_tol : float
        Tip direction tolerance (rad).

    Returns
    -------
    (K,) bool

    """
    e = task_error(np.array([model.task_pose(x) for x in q]), p_d)
    return (np.linalg.norm(e[:, :3], axis=1) < position_tol) & \
        (np.linalg.norm(e[:, 3:], axis=1) < angle_tol)


def run_goal(controller: SetpointController, q0: np.ndarray, p_d: np.ndarray,
             obstacles: Obstacles, time_limit: float, position_tol: float = 1e-3,
             angle_tol: float = math.radians(0.5), hold: float = 0.2,
             dt: float = MODEL_DT) -> GoalRun:
    """
    Regulate to one goal on the model as the main job does; stop as its monitor does.

    The run stops when the tip has been within tolerance for ``hold`` (s), when the
    controller reports GOAL_UNREACHABLE, or at ``time_limit`` (s).
    """
    model = controller.model
    run = simulate(controller, q0, p_d, dt, time_limit, obstacles, stateful=True)
    ok = within_tolerance(model, run.q, p_d, position_tol, angle_tol)
    unreachable = [k for k, s in enumerate(run.status)
                   if s is ControllerStatus.GOAL_UNREACHABLE]
    # the first sample at which the tolerance has held for `hold`
    end, start = len(run.t) - 1, None
    outcome = GoalOutcome.TIMED_OUT
    for k in range(len(run.t)):
        if unreachable and k >= unreachable[0]:
            end, outcome = k, GoalOutcome.UNREACHABLE
            break
        if ok[k]:
            start = k if start is None else start
            if run.t[k] - run.t[start] >= hold - 1e-9:
                end, outcome = k, GoalOutcome.CONVERGED
                break
        else:
            start = None
    e = task_error(model.task_pose(run.q[end]), p_d)
    return GoalRun(
        p_d=np.asarray(p_d, dtype=float).copy(), outcome=outcome,
        time_to_converge=(float(run.t[start]) if outcome is GoalOutcome.CONVERGED
                          else math.nan),
        final_position_error=float(np.linalg.norm(e[:3])),
        final_direction_error=float(np.linalg.norm(e[3:])),
        min_clearance=float(np.min(run.min_clearance[:end + 1])),
        q_end=run.q[end].copy())


def run_sequence(controller: SetpointController, q0: np.ndarray,
                 goals: Sequence[np.ndarray], obstacles: Obstacles, time_limit: float,
                 **options) -> List[GoalRun]:
    """Run the goals one after another from q0, each from where the last one ended."""
    runs, q = [], np.asarray(q0, dtype=float)
    for p_d in goals:
        runs.append(run_goal(controller, q, p_d, obstacles, time_limit, **options))
        q = runs[-1].q_end
    return runs


def subtask_comparison(params: Optional[str], goals: Sequence[np.ndarray],
                       obstacles: Obstacles, time_limit: float,
                       q0: Optional[np.ndarray] = None, **options) -> dict:
    """
    Run a goal sequence on the model with the node's subtask and without any.

    Returns a JSON-ready dict: per mode ('with_subtask': the node's parameters,
    'without_subtask': the same with subtask 'none') the minimum clearance over the
    whole sequence (m), the number of goals converged and each goal's clearance.
    """
    config = RobotConfig.from_yaml(params)
    q0 = np.zeros(config.model().n_joints) if q0 is None else np.asarray(q0, float)
    out = {'dt_s': options.get('dt', MODEL_DT), 'time_limit_s': time_limit}
    for name, changes in (('with_subtask', {}), ('without_subtask', {'subtask': 'none'})):
        controller = make_controller(params, **changes)
        runs = run_sequence(controller, q0, goals, obstacles, time_limit, **options)
        out[name] = {
            'subtask': controller.subtask,
            'min_clearance_m': float(min(r.min_clearance for r in runs)),
            'goals_converged': int(sum(r.outcome is GoalOutcome.CONVERGED for r in runs)),
            'per_goal_min_clearance_m': [r.min_clearance for r in runs],
            'per_goal_outcome': [r.outcome.name for r in runs],
        }
    return out


def random_reachable_goals(model: TrunkModel, rng: np.random.Generator, count: int,
                           bend: float) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return ``count`` random joint vectors (|kappa l| <= bend) and their tip poses.

    Returns
    -------
    q : (count, 2N), p_d : (count, 5)

    """
    qs = np.array([model.sample_q(rng, bend=bend) for _ in range(count)])
    return qs, np.array([model.task_pose(q) for q in qs])


def search_scenario(params: Optional[str], rng: np.random.Generator, n_goals: int = 3,
                    bend: float = 0.5, min_step: float = 0.25, radius: float = 0.04,
                    graze: float = 0.005, time_limit: float = 10.0, tries: int = 200
                    ) -> Optional[dict]:
    """
    Search goals and a sphere for which the obstacle subtask matters.

    Draws sequences of ``n_goals`` random shapes (|kappa l| <= bend, consecutive tip
    positions at least ``min_step`` apart) from home. For each, runs it on the model
    without the subtask, then puts a sphere of ``radius`` beside the body at the point
    of the free run's path farthest (in that goal's time) from both that goal's start
    and end shapes, ``graze`` from the body's surface, across the body's motion; keeps
    the first scenario whose free run comes within the clearance margin while the run
    with the node's subtask keeps at least the margin and converges on every goal.

    Returns
    -------
    dict or None
        'goals_q' (n_goals, 2N), 'obstacle' [x, y, z, r] and the comparison.

    """
    config = RobotConfig.from_yaml(params)
    model = config.model()
    free = make_controller(params, subtask='none')
    margin = free.clearance_margin
    pps = free.points_per_section
    home = np.zeros(model.n_joints)
    for _ in range(tries):
        qs, goals = random_reachable_goals(model, rng, n_goals, bend)
        tips = np.vstack([model.task_pose(home)[None, :3], goals[:, :3]])
        if np.min(np.linalg.norm(np.diff(tips, axis=0), axis=1)) < min_step:
            continue
        runs = run_sequence(free, home, goals, (), time_limit)
        if any(r.outcome is not GoalOutcome.CONVERGED for r in runs):
            continue
        k = int(rng.integers(n_goals))
        q_start = home if k == 0 else runs[k - 1].q_end
        path = simulate(free, q_start, goals[k], MODEL_DT, runs[k].time_to_converge,
                        stateful=True).q
        # a point of the body's sweep well away from both ends of this goal
        i = len(path) // 3
        P0, P1 = model.backbone(path[i], pps), model.backbone(path[i + 1], pps)
        Pe = [model.backbone(q, pps) for q in (q_start, runs[k].q_end)]
        j = int(np.argmax([min(np.linalg.norm(P0[m] - e[m]) for e in Pe)
                           for m in range(len(P0))]))
        tangent = P0[min(j + 1, len(P0) - 1)] - P0[max(j - 1, 0)]
        across = np.cross(P1[j] - P0[j], tangent)
        if np.linalg.norm(across) < 1e-9:
            continue
        across /= np.linalg.norm(across)
        for side in (1.0, -1.0):
            centre = P0[j] + side * across * (radius + config.body_radius + graze)
            obstacles = [(centre, radius)]
            cmp = subtask_comparison(params, goals, obstacles, time_limit)
            if cmp['without_subtask']['min_clearance_m'] < margin and \
                    cmp['with_subtask']['min_clearance_m'] >= margin and \
                    cmp['with_subtask']['goals_converged'] == n_goals:
                return {'goals_q': qs, 'obstacle': [*centre.tolist(), radius],
                        'comparison': cmp}
    return None
