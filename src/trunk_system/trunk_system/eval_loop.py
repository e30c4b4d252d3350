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
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from trunk_controller.controller import ControllerStatus, task_error
from trunk_kinematics import RobotConfig

from trunk_system.scenario import make_controller

FACING_COS = 0.2
"""Markers predicted to face a camera less than this are not tracked (as the node)."""
BORDER_PX = 2.0
"""Markers predicted closer than this to the image border are not tracked (px)."""
COMMAND_TIMEOUT = 0.1
"""The simulator's command timeout: an older command counts as zero (s)."""


@dataclass
class FrameEstimate:
    """What the vision pipeline made of one frame set."""

    q: Optional[np.ndarray]
    """The published estimate (2N,), None when withheld."""
    status: str
    cold_start: bool = False


class VisionPipeline:
    """
    The shape estimator node's per-frame work, without ROS: track, undistort, fit, filter.

    It follows ``trunk_vision.shape_estimator_node`` step by step; where the node
    works in other threads (the cold start, the search for lost markers), the lockstep
    loop does that work at once, on the same frame.

    Parameters
    ----------
    config : RobotConfig
    use_filter : bool
        Publish the state filter's estimate (the node's use_filter); else the fit's,
        when every section is valid.
    process_std, max_position_std, command_timeout : float
        The filter's settings (the node's parameters of the same names).
    restart_px, corner_sigma : float
        The estimator's settings (the node's parameters of the same names).
    search_period : float
        A camera's image is searched for its lost markers at most this often (s of
        the loop's clock; the node's search_period, there of the wall clock).

    """

    def __init__(self, config: RobotConfig, use_filter: bool = True,
                 process_std: Tuple[float, float] = (0.02, 0.05),
                 max_position_std: float = 0.005, command_timeout: float = COMMAND_TIMEOUT,
                 restart_px: float = 0.3, corner_sigma: float = 0.1,
                 search_period: float = 0.05) -> None:
        from trunk_vision.detection import MarkerDetector
        from trunk_vision.state_filter import StateFilter

        self.config = config
        self.model = config.model()
        self.cameras = {c.name: c for c in config.cameras}
        self.restart_px, self.corner_sigma = float(restart_px), float(corner_sigma)
        self.estimator = self._make_estimator()
        self.detectors = {name: MarkerDetector(config.markers.dictionary, config.markers.ids)
                          for name in self.cameras}
        self.use_filter = use_filter
        self.filter = StateFilter(self.model, process_std=process_std,
                                  max_position_std=max_position_std,
                                  command_timeout=command_timeout)
        self.reacquired: Dict[str, Dict[int, np.ndarray]] = {}
        """Camera -> markers the search found after tracking lost them (tracked next)."""
        self.search_period = float(search_period)
        self.last_search: Dict[str, float] = {}

    def _make_estimator(self):
        from trunk_vision.estimator import MultiCameraEstimator

        return MultiCameraEstimator(self.model, list(self.config.cameras),
                                    self.config.markers, q_ref=self.config.q_ref,
                                    corner_sigma=self.corner_sigma,
                                    restart_px=self.restart_px)

    def reset(self) -> None:
        """Forget everything (a new run: the next frame is searched and cold-started)."""
        self.estimator.reset()
        self.filter.reset()
        self.reacquired = {}
        self.last_search = {}

    def add_command(self, t: float, qdot: np.ndarray) -> None:
        """Give the filter the command sent at t (the node's trunk/velocity_command)."""
        self.filter.add_command(t, qdot)

    def prior(self, t: float) -> Optional[np.ndarray]:
        """Return q predicted at t for tracking: the filter's, or the last fit's."""
        if not self.use_filter:
            q = self.estimator.q_prev
            return None if q is None else q.copy()
        if not self.filter.initialised:
            return None
        if self.filter.time is not None and t < self.filter.time:
            return self.filter.current().q
        return self.filter.predict(t).q

    def wanted(self, q: np.ndarray) -> Dict[str, Dict[int, np.ndarray]]:
        """Return per camera the markers to track at q: their predicted (distorted) px."""
        predicted = self.estimator.predict_all(q, undistorted=False)
        facing = self.estimator.facing(q, FACING_COS)
        return {name: {m: c for m, c in predicted[name].items()
                       if facing[name][m] and cam.in_image(c, BORDER_PX).all()}
                for name, cam in self.cameras.items()}

    def corners_from_images(self, t: float, images: Dict[str, np.ndarray],
                            prior: Optional[np.ndarray]
                            ) -> Tuple[Dict[str, Dict[int, np.ndarray]],
                                       Dict[str, Dict[int, float]]]:
        """
        Return per camera the markers found (distorted px) and their corner noise (px).

        With a prior, each camera's markers are tracked from their predicted corners;
        markers lost are searched for in the same image, at most every search_period
        (the node searches off the tracking path), and those found are tracked from
        where they were found in the next frame. Without a prior, a full search.
        """
        from trunk_vision.detection import corner_sigmas

        wanted = None if prior is None else self.wanted(prior)
        raw, sigmas = {}, {}
        for name, img in images.items():
            detector = self.detectors[name]
            if wanted is None:
                det = detector.detect(img)
            else:
                wanted[name].update(self.reacquired.pop(name, {}))
                det = detector.track(img, wanted[name])
                if det.lost and t - self.last_search.get(name, -math.inf) >= \
                        self.search_period - 1e-9:
                    self.last_search[name] = t
                    found = detector.detect(img).corners
                    self.reacquired[name] = {m: c for m, c in found.items() if m in det.lost}
            raw[name] = dict(det.corners)
            sigmas[name] = corner_sigmas(det, self.corner_sigma)
        return raw, sigmas

    def estimate(self, t: float, raw: Dict[str, Dict[int, np.ndarray]],
                 prior: Optional[np.ndarray],
                 sigmas: Optional[Dict[str, Dict[int, float]]] = None) -> FrameEstimate:
        """Undistort, fit (warm, else cold), filter; return the estimate to publish."""
        from trunk_vision.estimator import EstimateStatus

        observations = {}
        for name, corners in raw.items():
            cam = self.cameras[name]
            observations[name] = {}
            for m, c in corners.items():
                u = cam.undistort_pixels(c)
                if np.all(np.isfinite(u)):
                    observations[name][m] = u
        if prior is None:
            # the node withholds this frame while a cold start runs in its own thread
            self._cold(t, observations, sigmas)
            return FrameEstimate(None, 'cold start running', True)
        fit = self.estimator.estimate_full(observations, q_init=prior, allow_cold=False,
                                           sigmas=sigmas)
        cold = False
        if fit.status is EstimateStatus.NOT_CONVERGED:
            # the node retries such a frame from a cold start in its cold thread and
            # publishes this frame's (filtered) estimate meanwhile
            self._cold(t, observations, sigmas)
            cold = True
        if self.use_filter:
            if fit.status in (EstimateStatus.OK, EstimateStatus.PARTIAL) and fit.valid.any():
                self.filter.correct(t, fit)
            if not self.filter.initialised:
                return FrameEstimate(None, 'filter not initialised', cold)
            out = self.filter.predict(t) if self.filter.time is None or \
                t >= self.filter.time else self.filter.current()
            return FrameEstimate(out.q.copy() if out.valid else None, out.status.value, cold)
        if fit.status is not EstimateStatus.OK:
            return FrameEstimate(None, fit.status.value, cold)
        return FrameEstimate(fit.q.copy(), fit.status.value, cold)

    def _cold(self, t: float, observations, sigmas) -> None:
        """Cold-start on these observations; on success restart the filter from the fit."""
        from trunk_vision.estimator import EstimateStatus

        if not any(observations.values()):
            return
        fit = self._make_estimator().estimate_full(observations, allow_cold=True,
                                                   sigmas=sigmas)
        if fit.status in (EstimateStatus.OK, EstimateStatus.PARTIAL) and fit.valid.any():
            self.filter.reset()
            self.filter.correct(t, fit)
            self.estimator.q_prev = fit.q.copy()


class ExactCorners:
    """Observations without images: the exact projection of the markers facing a camera."""

    def __init__(self, pipeline: VisionPipeline) -> None:
        """Project with the pipeline's estimator (its cameras and markers)."""
        self.pipeline = pipeline

    def __call__(self, q: np.ndarray, obstacles) -> Dict[str, Dict[int, np.ndarray]]:
        """Return per camera the distorted px of the markers facing it at q, in view."""
        return self.pipeline.wanted(q)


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
        prior = pipeline.prior(t)
        sigmas = None
        if render is not None:
            raw, sigmas = pipeline.corners_from_images(t, render(q_true, obstacles), prior)
        else:
            raw = observe(q_true, obstacles)
        frame = pipeline.estimate(t, raw, prior, sigmas)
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
    p.add_argument('--restart-px', type=float, default=0.3,
                   help="the estimator's restart_px (px; the node's default 0.3)")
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
    pipeline = VisionPipeline(config, use_filter=not args.no_filter,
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
