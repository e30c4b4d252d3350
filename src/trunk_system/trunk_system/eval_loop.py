"""
Evaluate the closed loop from images, in-process and in lockstep: random goals from home.

Usage (in the workspace environment: ``source src/bootstrap.sh`` first)::

    python src/eval_loop.py [--goals 50] [--seed 0] [--rate 60] [--noise 1]
                            [--corners images|exact] [--no-filter] [--goal-time 20]

For each of ``--goals`` random reachable goals (the tip pose of
``model.sample_q(rng, workspace_bend)``, redrawn while the goal shape comes within
the clearance margin + 10 mm of the obstacle) the trunk starts straight at home and
the loop runs without DDS, stepped in lockstep at ``--rate`` frames per second of
simulated time: the simulator's robot (``trunk_sim.robot.TrunkRobot``) at the
robot's q renders every camera of the default YAML
(``trunk_sim.camera.CameraRig.render_all``, the obstacle drawn); the vision
pipeline does what the shape estimator node does (``MarkerDetector.track`` at the
corners predicted from the state filter's prior, ``detect`` when there is none,
undistortion through each camera's model, ``MultiCameraEstimator.estimate_full``
warm from the prior with each marker's corner noise, a cold start when the warm fit
does not converge, the state filter ``trunk_vision.state_filter.StateFilter`` fed
with every command); the
controller core (``SetpointController.step``, the node's parameters from the YAML)
answers each valid estimate; without one the robot keeps the last command for the
simulator's command timeout (0.1 s), then stops. ``--corners exact`` replaces
rendering and detection by the exact projected corners of the markers that face a
camera (no occlusion): a check of everything but the images.

A goal converges when the true tip error is <= 1 mm and 0.5 deg and stays so for
0.2 s. Printed: the fraction converged, the time to converge in units of 1/lambda,
the final error, the estimation error (estimate against the truth of the same
frame), the minimum clearance and the frames without a valid estimate.
"""

import argparse
from dataclasses import dataclass
import math
import sys
import time
from typing import Dict, List, Sequence

import numpy as np
from trunk_controller.controller import ControllerStatus, task_error
from trunk_kinematics import RobotConfig

from trunk_system.scenario import make_controller
from trunk_vision.estimator import RESTART_PX
from trunk_vision.pipeline import VisionPipeline

COMMAND_TIMEOUT = 0.1
"""The simulator's command timeout: an older command counts as zero (s)."""


class ExactCorners:
    """Observations without images: the exact projection of the markers facing a camera."""

    def __init__(self, pipeline: VisionPipeline) -> None:
        """Project with the pipeline's estimator (its cameras and markers)."""
        self.pipeline = pipeline

    def __call__(self, q: np.ndarray, obstacles) -> Dict[str, Dict[int, np.ndarray]]:
        """Return per camera the distorted px of the markers facing it at q, in view."""
        return self.pipeline.expected(q)


class RigImages:
    """Images of every camera of the default set: the simulator's renderer."""

    def __init__(self, config: RobotConfig, seed: int, noise: float) -> None:
        """Build the camera set of the config (``trunk_sim.camera.CameraRig``)."""
        from trunk_sim.camera import CameraRig

        self.rig = CameraRig.from_config(config, seed=seed)
        self.rig.set_effects(noise_sigma=noise)

    def __call__(self, q: np.ndarray, obstacles) -> Dict[str, np.ndarray]:
        """Return camera name -> (H, W) uint8 image of the trunk at q and the obstacles."""
        return {name: r.image
                for name, r in self.rig.render_all(q, obstacles, labels=False).items()}


@dataclass
class GoalResult:
    """One goal of the evaluation."""

    p_d: np.ndarray
    converged: bool
    time_to_converge: float
    """From the start to the first instant of the held tolerance (s); nan if never."""
    final_position_error: float
    final_direction_error: float
    estimation_errors: np.ndarray
    """Tip position error of each published estimate against the truth (m), (E,)."""
    min_clearance: float
    frames: int
    frames_without_estimate: int
    unreachable: bool
    wall: float


def draw_goals(config: RobotConfig, rng: np.random.Generator, count: int, obstacles,
               room: float) -> np.ndarray:
    """
    Return ``count`` random reachable goals (count, 5) of the default workspace.

    Each is the tip pose of ``model.sample_q(rng, workspace_bend)``; a shape that
    comes within ``room`` (m) of an obstacle is redrawn (its goal would ask the body
    into the obstacle).
    """
    from trunk_system.report import clearance

    model = config.model()
    goals = []
    while len(goals) < count:
        q = model.sample_q(rng, bend=config.workspace_bend)
        if clearance(model, q, obstacles, config.body_radius) >= room:
            goals.append(model.task_pose(q))
    return np.array(goals)


def run_goal(config: RobotConfig, controller, pipeline: VisionPipeline, observe, p_d,
             obstacles, rate: float, time_limit: float, position_tol: float = 1e-3,
             angle_tol: float = math.radians(0.5), hold: float = 0.2,
             render=None) -> GoalResult:
    """
    Run the lockstep loop from home to one goal; return its figures.

    ``observe(q_true, obstacles)`` gives per camera the raw (distorted) corners
    without images (ExactCorners); ``render(q_true, obstacles)`` per camera the
    image: exactly one of them is given.
    """
    from trunk_sim.robot import TrunkRobot
    from trunk_system.report import clearance

    model = config.model()
    robot = TrunkRobot(model)
    pipeline.reset()
    controller.reset()
    dt = 1.0 / rate
    n_frames = int(math.ceil(time_limit * rate))
    command, command_t = np.zeros(model.n_joints), -math.inf
    est_err, min_clear, missing = [], math.inf, 0
    ok_since, converged_at, unreachable = None, math.nan, False
    start = time.perf_counter()
    t = 0.0
    k = 0
    for k in range(n_frames + 1):
        t = k * dt
        q_true = robot.q.copy()
        min_clear = min(min_clear, clearance(model, q_true, obstacles, config.body_radius))
        e = task_error(model.task_pose(q_true), p_d)
        if np.linalg.norm(e[:3]) <= position_tol and np.linalg.norm(e[3:]) <= angle_tol:
            ok_since = t if ok_since is None else ok_since
            if t - ok_since >= hold - 1e-9:
                converged_at = ok_since
                break
        else:
            ok_since = None
        if render is not None:
            frame = pipeline.step(t, images=render(q_true, obstacles))
        else:
            frame = pipeline.step(t, corners=observe(q_true, obstacles))
        if frame.q is None:
            missing += 1
        else:
            est_err.append(np.linalg.norm(model.tip_frame(frame.q)[:3, 3]
                                          - model.tip_frame(q_true)[:3, 3]))
            out = controller.step(frame.q, p_d, obstacles, t=t)
            unreachable |= out.status is ControllerStatus.GOAL_UNREACHABLE
            command, command_t = out.qdot, t
            pipeline.add_command(t, command)
        applied = command if t - command_t <= COMMAND_TIMEOUT + 1e-12 else np.zeros_like(command)
        robot.step(applied, dt)
    e = task_error(model.task_pose(robot.q), p_d)
    return GoalResult(
        p_d=np.asarray(p_d, float), converged=math.isfinite(converged_at),
        time_to_converge=converged_at, final_position_error=float(np.linalg.norm(e[:3])),
        final_direction_error=float(np.linalg.norm(e[3:])),
        estimation_errors=np.array(est_err), min_clearance=float(min_clear), frames=k + 1,
        frames_without_estimate=missing, unreachable=unreachable,
        wall=time.perf_counter() - start)


def table(results: Sequence[GoalResult], lam: float, margin: float) -> List[str]:
    """Return the evaluation's figures as Markdown lines."""
    conv = [r for r in results if r.converged]
    tc = np.array([r.time_to_converge * lam for r in conv])
    pos = np.array([r.final_position_error * 1e3 for r in results])
    ang = np.array([math.degrees(r.final_direction_error) for r in results])
    est = np.concatenate([r.estimation_errors for r in results] or [np.zeros(0)]) * 1e3
    clear = np.array([r.min_clearance for r in results])
    frames = sum(r.frames for r in results)
    missing = sum(r.frames_without_estimate for r in results)

    def stats(a: np.ndarray, fmt: str = '.3f') -> str:
        if a.size == 0:
            return '- | - | -'
        values = (np.median(a), np.percentile(a, 90), a.max())
        return ' | '.join(format(v, fmt) for v in values)
    lines = [
        '| figure | median | p90 | max |',
        '| --- | --- | --- | --- |',
        f'| time to converge (1/lambda), converged goals | {stats(tc, ".2f")} |',
        f'| final tip position error (mm) | {stats(pos)} |',
        f'| final tip direction error (deg) | {stats(ang)} |',
        f'| estimation tip error, every frame (mm) | {stats(est)} |',
        '',
        f'converged: {len(conv)} / {len(results)} = '
        f'{100.0 * len(conv) / max(len(results), 1):.1f} % (goal >= 95 %); '
        f'GOAL_UNREACHABLE reported on {sum(r.unreachable for r in results)} goal(s)',
        f'minimum clearance over all runs: {clear.min() * 1e3:.1f} mm (margin '
        f'{margin * 1e3:.0f} mm); goals below the margin: {int((clear < margin).sum())}'
        if np.isfinite(clear).any() else 'no obstacle',
        f'frames without a valid estimate: {missing} of {frames} '
        f'({100.0 * missing / max(frames, 1):.2f} %)',
    ]
    return lines


def parse_args(argv=None) -> argparse.Namespace:
    """Parse the evaluation's options."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0].strip())
    p.add_argument('--goals', type=int, default=50, help='number of random goals')
    p.add_argument('--seed', type=int, default=0, help='seed of the goals and the noise')
    p.add_argument('--rate', type=float, default=60.0,
                   help='frames per second of simulated time (lockstep)')
    p.add_argument('--noise', type=float, default=1.0, help='pixel noise sigma (grey levels)')
    p.add_argument('--goal-time', type=float, default=20.0,
                   help='time limit of each goal (s of simulated time)')
    p.add_argument('--corners', choices=['images', 'exact'], default='images',
                   help='images: render and detect; exact: projected corners, no images')
    p.add_argument('--no-filter', action='store_true',
                   help="publish the fit itself, not the state filter's estimate")
    p.add_argument('--restart-px', type=float, default=RESTART_PX,
                   help=f"the estimator's restart_px (px; the node's default {RESTART_PX:g})")
    p.add_argument('--no-obstacle', action='store_true',
                   help="leave out the main job's default obstacle")
    p.add_argument('--params', default=None, help='parameters YAML (default: the trunk)')
    p.add_argument('--strict', action='store_true',
                   help='exit 1 when fewer than 95 %% of the goals converge (the goal)')
    return p.parse_args(argv)


def main(argv=None) -> int:
    """Run the evaluation and print its table (exit 1 below 95 % with --strict)."""
    from trunk_system.demo import DEFAULT_OBSTACLE

    args = parse_args(argv)
    config = RobotConfig.from_yaml(args.params)
    controller = make_controller(args.params)
    lam, margin = controller.lam, controller.clearance_margin
    obstacles = [] if args.no_obstacle else [(np.array(DEFAULT_OBSTACLE[:3]),
                                              DEFAULT_OBSTACLE[3])]
    rng = np.random.default_rng(args.seed)
    goals = draw_goals(config, rng, args.goals, obstacles, margin + 0.01)
    pipeline = VisionPipeline.from_config(config, use_filter=not args.no_filter,
                                          restart_px=args.restart_px)
    observe, render = None, None
    if args.corners == 'exact':
        observe = ExactCorners(pipeline)
    else:
        render = RigImages(config, args.seed, args.noise)
    print(f'# closed loop from {args.corners} ({len(config.cameras)} cameras), lockstep '
          f'{args.rate:g} Hz, {args.goals} random goals from home (seed {args.seed}, '
          f'|kappa l| <= {config.workspace_bend} rad), lambda = {lam:g} 1/s, filter '
          f'{"off" if args.no_filter else "on"}, restart_px {args.restart_px:g}, '
          f'noise {args.noise:g}, obstacles '
          f'{[[*np.round(c, 4).tolist(), r] for c, r in obstacles] or "none"}\n')
    start = time.perf_counter()
    results = []
    for i, p_d in enumerate(goals):
        results.append(run_goal(config, controller, pipeline, observe, p_d, obstacles,
                                args.rate, args.goal_time, render=render))
        r = results[-1]
        print(f'goal {i:2d}: {"converged" if r.converged else "NOT converged"} '
              f't = {r.time_to_converge:.2f} s, final {r.final_position_error * 1e3:.3f} mm, '
              f'{r.frames_without_estimate} frames without estimate, wall {r.wall:.1f} s',
              file=sys.stderr, flush=True)
    wall = time.perf_counter() - start
    for line in table(results, lam, margin):
        print(line)
    print(f'wall time {wall:.0f} s')
    rate = sum(r.converged for r in results) / max(len(results), 1)
    return 1 if args.strict and rate < 0.95 else 0


if __name__ == '__main__':
    sys.exit(main())
