"""
The main job: the simulated closed loop of the paper's Section 5, recorded and reported.

Starts, as separate processes over DDS (as a launch file would), the simulator
(trunk_sim/simulator: robot + camera), the shape estimator (trunk_vision/
shape_estimator: q from images alone), the controller (trunk_controller/controller)
and the recorder; publishes a goal pose and obstacles; shows progress; stops
everything cleanly when the tip has converged (or at the time limit); writes the run
report (plots and summary.json) from the bag; prints a summary.

Exit status: 0 when the tip converged, 1 when it did not within the time limit, 2 when
a node died or the set-up failed, 130 on Ctrl-C.

Run it as ``src/run_demo [options]`` (which sets the workspace up first).
"""

import argparse
import json
import math
import os
import random
import sys
import threading
import time
from typing import List, Optional

import numpy as np

from trunk_system.workspace import workspace_root
from trunk_tools.dds import apply_dds_environment
from trunk_tools.launch import Launcher, NodeSet, Reason

# The default scenario: reach the tip pose of DEFAULT_GOAL_Q from the straight home
# pose (87 mm and 12 deg away) with a sphere beside the way. Chosen so that the one
# camera sees all four plates along the whole path, the obstacle drawn (model-only
# check): a path that hides a plate stalls the loop, since the estimator then
# withholds its estimate. The sphere stays 56 mm from the body, just outside the
# obstacle subtask's reach (margin 20 mm + influence 30 mm); the subtask's effect is
# shown by the controller's tests and src/eval_controller.py.
DEFAULT_GOAL_Q = [-0.747, 0.738, 0.551, -0.201, 0.068, -0.487, -0.18, -0.357]
DEFAULT_OBSTACLE = [-0.165, 0.056, 0.449, 0.04]


def parse_args(argv: Optional[List[str]] = None) -> argparse.Namespace:
    """Parse the main job's options."""
    p = argparse.ArgumentParser(
        prog='src/run_demo', description=__doc__.split('\n\n')[1].replace('\n', ' '),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument('--goal', type=float, nargs='+', metavar='V',
                   help='goal p_d = X Y Z [THETA_X THETA_Y] (m, rad) in trunk_base; '
                        'default: the tip pose of q = %s' % DEFAULT_GOAL_Q)
    p.add_argument('--goal-q', type=float, nargs='+', metavar='Q',
                   help='goal as the tip pose of this joint vector (2N values)')
    p.add_argument('--obstacle', type=float, nargs=4, action='append',
                   metavar=('X', 'Y', 'Z', 'R'),
                   help='an obstacle sphere (m), repeatable; default: %s' % DEFAULT_OBSTACLE)
    p.add_argument('--no-obstacles', action='store_true', help='no obstacle at all')
    p.add_argument('--noise', type=float, default=1.0,
                   help='camera pixel noise sigma (grey levels)')
    p.add_argument('--mode', choices=['lockstep', 'realtime'], default='lockstep',
                   help="lockstep: the simulator waits for each frame's command (sim "
                        'time, deterministic); realtime: wall-clock frames at --rate')
    p.add_argument('--rate', type=float, default=955.0, help='camera frame rate (Hz)')
    p.add_argument('--method', choices=['refined', 'homography'], default='refined',
                   help='shape estimation method')
    p.add_argument('--duration', type=float, default=20.0,
                   help="time limit (s of the loop's clock: sim time in lockstep)")
    p.add_argument('--wall-limit', type=float, default=600.0,
                   help="wall-clock limit (s) whatever the loop's clock says")
    p.add_argument('--position-tol', type=float, default=1e-3,
                   help='converged: true tip position error below this (m) ...')
    p.add_argument('--angle-tol', type=float, default=0.5,
                   help='... and tip direction error below this (deg) ...')
    p.add_argument('--hold', type=float, default=0.2,
                   help="... for this long (s of the loop's clock)")
    p.add_argument('--out', default=None,
                   help='output folder (default: runs/<date-time>)')
    p.add_argument('--params', default=None,
                   help='parameters YAML (default: the simulated Elephant Trunk)')
    p.add_argument('--no-images-in-bag', action='store_true',
                   help='do not record camera/image_raw (a much smaller bag)')
    p.add_argument('--domain-id', type=int, default=None,
                   help='ROS_DOMAIN_ID for the run (default: a random one in 1..100)')
    p.add_argument('--quiet', action='store_true', help='no progress lines')
    return p.parse_args(argv)


def resolve_goal(args, model) -> np.ndarray:
    """Return p_d (5,) from the options."""
    if args.goal is not None and args.goal_q is not None:
        raise SystemExit('give --goal or --goal-q, not both')
    if args.goal is not None:
        if len(args.goal) not in (3, 5):
            raise SystemExit('--goal takes X Y Z or X Y Z THETA_X THETA_Y')
        if len(args.goal) == 3:
            return np.array([*args.goal, 0.0, 0.0])
        return np.array(args.goal, dtype=float)
    q = np.array(args.goal_q if args.goal_q is not None else DEFAULT_GOAL_Q, dtype=float)
    if q.size != model.n_joints:
        raise SystemExit(f'--goal-q needs {model.n_joints} values')
    return model.task_pose(q)


def main(argv: Optional[List[str]] = None) -> int:
    """Run the main job."""
    args = parse_args(argv)
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from trunk_kinematics import default_config_path, RobotConfig

    from trunk_system.monitor import LoopMonitor
    from trunk_system.report import VIDEO_FPS, write_report
    from trunk_system.video import DEBUG_IMAGE_TOPIC

    params = os.path.abspath(args.params or default_config_path())
    cfg = RobotConfig.from_yaml(params)
    model = cfg.model()
    p_d = resolve_goal(args, model)
    obstacles = [] if args.no_obstacles else [
        (o[:3], o[3]) for o in (args.obstacle or [DEFAULT_OBSTACLE])]
    out = os.path.abspath(args.out or os.path.join(
        workspace_root(), 'runs', time.strftime('%Y%m%d-%H%M%S')))
    os.makedirs(out, exist_ok=True)
    bag = os.path.join(out, 'bag')
    if os.path.exists(bag):
        print(f'{bag} exists already: choose another --out', file=sys.stderr)
        return 2
    domain = args.domain_id if args.domain_id is not None else random.randint(1, 100)
    apply_dds_environment(domain)
    lockstep = args.mode == 'lockstep'
    sim_params = {'frame_rate': args.rate, 'clock_mode': args.mode,
                  'pixel_noise': args.noise}
    common = {'use_sim_time': lockstep}
    nodes = NodeSet(os.path.join(out, 'logs'), domain_id=domain)
    nodes.add_node('simulator', 'trunk_sim', 'simulator', params_file=params,
                   parameters=sim_params)
    nodes.add_node('shape_estimator', 'trunk_vision', 'shape_estimator', params_file=params,
                   parameters={**common, 'method': args.method, 'diagnostics_period': 0.01,
                               # One debug image per video frame of the report's video.
                               'debug_period': 1.0 / VIDEO_FPS})
    nodes.add_node('controller', 'trunk_controller', 'controller', params_file=params,
                   parameters=common)
    topics = ['/camera/image_raw', '/camera/camera_info', '/trunk/joint_states',
              '/trunk/joint_states_true', '/trunk/velocity_command', '/trunk/goal_pose',
              '/trunk/obstacles', '/trunk/tip_pose', '/trunk/section_poses', '/diagnostics',
              DEBUG_IMAGE_TOPIC]
    if args.no_images_in_bag:
        topics.remove('/camera/image_raw')
    nodes.add('recorder', [sys.executable, '-m', 'trunk_tools.recorder', '-o', bag] + topics)

    rclpy.init(domain_id=domain)
    monitor = LoopMonitor(cfg, p_d, obstacles)
    executor = SingleThreadedExecutor()
    executor.add_node(monitor)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    wall_start = time.monotonic()
    print(f'[run_demo] output: {out}  (ROS_DOMAIN_ID={domain}, {args.mode}, '
          f'{args.rate:g} Hz, noise {args.noise:g}, method {args.method})', flush=True)
    print(f'[run_demo] goal p_d = {np.array2string(p_d, precision=4)}; obstacles: '
          f'{[[*c, r] for c, r in obstacles] or "none"}', flush=True)

    angle_tol = math.radians(args.angle_tol)
    state = {'t0': None}

    def sim_elapsed() -> Optional[float]:
        err = monitor.true_error()
        if err is None:
            return None
        if state['t0'] is None:
            state['t0'] = err[0]
        return err[0] - state['t0']

    def done() -> bool:
        now = time.monotonic()
        held = monitor.converged_since(args.position_tol, angle_tol)
        if held is not None and held >= args.hold:
            return True
        t = sim_elapsed()
        if t is not None and t >= args.duration:
            state['timed_out'] = True
            return True
        return now - wall_start > args.wall_limit

    def progress(elapsed: float) -> None:
        if args.quiet:
            return
        err = monitor.true_error()
        c = monitor.counts()
        t = sim_elapsed()
        if err is None:
            print(f'[run_demo] {elapsed:5.1f} s wall: waiting for the simulator '
                  f'(images {c["images"]})', flush=True)
            return
        print(f'[run_demo] t = {t:6.3f} s ({elapsed:5.1f} s wall)  tip error '
              f'{err[1] * 1e3:7.2f} mm {math.degrees(err[2]):6.2f} deg  frames '
              f'{c["images"]}  estimates {c["estimates"]}  commands {c["commands"]}',
              flush=True)

    try:
        outcome = Launcher(nodes).run(until=done, timeout=args.wall_limit + 60.0,
                                      progress=progress)
    finally:
        executor.shutdown(timeout_sec=1.0)
        spin.join(timeout=2.0)
        monitor_latency = monitor.latency_stats(skip_first=10)
        monitor_counts = monitor.counts()
        monitor.destroy_node()
        rclpy.try_shutdown()
    wall = time.monotonic() - wall_start
    print(f'[run_demo] {outcome.describe()}', flush=True)
    if outcome.reason == Reason.SIGNAL:
        return 130
    if outcome.reason == Reason.CHILD_EXITED:
        return 2
    if not os.path.isdir(bag):
        print('[run_demo] the recorder left no bag; see ' + nodes.log_path('recorder'),
              file=sys.stderr)
        return 2
    t = sim_elapsed() or 0.0
    extra = {'mode': args.mode, 'frame_rate_set_hz': args.rate, 'pixel_noise': args.noise,
             'method': args.method, 'wall_time_s': wall,
             'loop_time_s': t, 'loop_rate_hz': monitor_counts['images'] / max(wall, 1e-9),
             'monitor': {**monitor_latency, **monitor_counts}}
    beta = _controller_lambda(params)
    summary = write_report(bag, out, params, beta=beta,
                           margin=_controller_margin(params), extra=extra,
                           position_tol=args.position_tol, angle_tol=angle_tol)
    converged = bool(summary.get('converged')) and not state.get('timed_out')
    print('[run_demo] summary:')
    rows = [
        ('converged', converged),
        ('time to converge (s)', summary.get('time_to_converge_s')),
        ('final tip error (mm)', summary.get('final_position_error_mm')),
        ('final direction error (deg)', summary.get('final_direction_error_deg')),
        ('log ||e|| slope / -lambda', summary.get('log_error_slope_over_minus_lambda')),
        ('estimation tip error median (mm)', summary.get('estimation_tip_error_mm_median')),
        ('estimation tip error median (% length)',
         summary.get('estimation_tip_error_percent_length_median')),
        ('minimum clearance (mm)', None if 'min_clearance_m' not in summary
         else summary['min_clearance_m'] * 1e3),
        ('frames / estimates / commands', f'{monitor_counts["images"]} / '
         f'{monitor_counts["estimates"]} / {monitor_counts["commands"]}'),
        ('frame rate achieved (Hz, wall)', extra['loop_rate_hz']),
        ('latency image -> command (ms, median / p99)',
         f'{monitor_latency.get("latency_ms_median", float("nan")):.2f} / '
         f'{monitor_latency.get("latency_ms_p99", float("nan")):.2f}'),
        ('video', summary.get('video') or summary.get('video_note')),
        ('report', out),
    ]
    for name, value in rows:
        if isinstance(value, float):
            value = f'{value:.4g}'
        print(f'  {name:44s} {value}')
    with open(os.path.join(out, 'summary.json'), 'r', encoding='utf-8') as f:
        json.load(f)  # written and readable
    return 0 if converged else 1


def _controller_parameters(params: str) -> dict:
    """Return the controller's core parameters: its table's defaults under the file's."""
    import dataclasses
    from trunk_controller import ControllerConfig
    return dataclasses.asdict(ControllerConfig.from_yaml(params))


def _controller_lambda(params: str) -> float:
    """Return lambda = min(beta) of the controller's parameters (the envelope's rate)."""
    beta = _controller_parameters(params).get('beta', 1.0)
    return float(np.min(np.atleast_1d(np.asarray(beta, dtype=float))))


def _controller_margin(params: str) -> float:
    return float(_controller_parameters(params).get('clearance_margin', 0.0))


if __name__ == '__main__':
    sys.exit(main())
