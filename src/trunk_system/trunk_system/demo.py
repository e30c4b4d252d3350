"""
The main job: the simulated closed loop of the paper's Section 5, recorded and reported.

Starts, as separate processes over DDS (as a launch file would), the simulator
(trunk_sim/simulator: robot + camera), the shape estimator (trunk_vision/
shape_estimator: q from images alone), the controller (trunk_controller/controller)
and the recorder (with ``--one-process`` the estimator and the controller as one
process: trunk_system/estimator_controller); publishes a goal pose and obstacles;
shows progress; stops everything cleanly when the tip has converged (or at the time
limit); writes the run report (plots and summary.json) from the bag; prints a summary.

The goals come one after another: the next when the true tip has converged (1 mm and
0.5 deg held 0.2 s of the loop's clock) or that goal's time limit has passed. The run
stops early when the controller reports GOAL_UNREACHABLE, or when the cameras lose the
robot (no valid estimate, the controller HALTED_STALE_INPUT, for longer than a bound);
the summary says why.

Exit status: 0 when every goal converged, 1 when one did not (time limit, unreachable,
robot lost; summary.json's 'why' says which), 2 when a node died or the set-up failed,
130 on Ctrl-C.

Run it as ``src/run_demo [options]`` (which sets the workspace up first).
"""

import argparse
import math
import os
import random
import sys
import threading
import time
from typing import List, Optional

import numpy as np

from trunk_system.nodesets import estimator_cpus, ESTIMATOR_CPUS_HELP, other_cpus
from trunk_system.workspace import workspace_root
from trunk_tools.dds import apply_dds_environment
from trunk_tools.launch import Launcher, NodeSet, Reason

# The default scenario: three goals across the workspace, from the straight home pose,
# with a sphere beside the way. Each goal is the tip pose of a shape with |kappa l| <=
# 0.5 rad; consecutive tip positions are 0.25 m or more apart. Chosen by a model-only
# search (trunk_system.scenario.search_scenario(None, np.random.default_rng(1),
# tries=30): the controller core with the node's parameters from the default YAML,
# RK4 at 0.01 s, each goal run as the main job runs it): the sphere sits 5 mm from the
# body's path under the law without a subtask during the first goal, across the body's
# motion; there the free body comes within the clearance margin (20 mm), while with the
# obstacle subtask the clearance stays above the margin and every goal converges. The
# report checks both again (scenario.subtask_comparison) on every run.
DEFAULT_GOALS_Q = [
    [-1.424, -1.734, -0.985, -0.84, 3.101, 1.098, 2.865, -2.582],
    [-2.916, -0.755, -2.86, 1.333, 2.315, -0.907, -1.045, 1.325],
    [-0.821, -1.771, -1.272, 1.687, -0.709, 1.842, -2.086, -0.218],
]
DEFAULT_OBSTACLE = [0.094, -0.1815, 0.4143, 0.04]
DEFAULT_GOAL_Q = DEFAULT_GOALS_Q[0]
"""One goal for the single-goal runs (bench_loop, the workspace tests): the first of the
sequence, 0.41 m from home with |kappa l| up to 0.46 rad, the obstacle beside its way."""
RECORDER_WAIT_S = 60.0
"""Longest wall time (s) the paused simulator waits for the recorder's subscriptions."""
REALTIME_DEBUG_PERIOD = 0.1
"""Least time (s) between two debug images in real time (the report's video repeats
frames between them)."""


def parse_args(argv: Optional[List[str]] = None) -> argparse.Namespace:
    """Parse the main job's options."""
    p = argparse.ArgumentParser(
        prog='src/run_demo', description=__doc__.split('\n\n')[1].replace('\n', ' '),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument('--goal', type=float, nargs='+', metavar='V',
                   help='one goal p_d = X Y Z [THETA_X THETA_Y] (m, rad) in trunk_base; '
                        'default: the sequence of the tip poses of DEFAULT_GOALS_Q')
    p.add_argument('--goal-q', type=float, nargs='+', metavar='Q',
                   help='one goal: the tip pose of this joint vector (2N values)')
    p.add_argument('--goals-random', type=int, default=None, metavar='N',
                   help='N goals, each the tip pose of a random shape of the workspace '
                        "(model.sample_q with the YAML's workspace_bend)")
    p.add_argument('--seed', type=int, default=0, help='random seed of --goals-random')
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
    p.add_argument('--one-process', action='store_true',
                   help='the estimator and the controller in one process '
                        '(estimator_controller: estimates and commands handed over in '
                        'memory; a --controller-param both nodes declare goes to both)')
    p.add_argument('--estimator-cpus', default='auto', metavar='auto|none|N[,N...]',
                   help=ESTIMATOR_CPUS_HELP + ' In real time only (lockstep waits for each '
                   'frame, and leaves it to the system).')
    p.add_argument('--method', choices=['refined', 'homography'], default='refined',
                   help='shape estimation method')
    p.add_argument('--duration', type=float, default=10.0,
                   help="time limit of each goal (s of the loop's clock: sim time in "
                        'lockstep); then the next goal follows')
    p.add_argument('--stale-limit', type=float, default=2.0,
                   help='stop when the controller has had no valid estimate (it reports '
                        "HALTED_STALE_INPUT) for this long (s of the loop's clock) ...")
    p.add_argument('--stale-wall-limit', type=float, default=20.0,
                   help='... or for this long of the wall clock (s): in lockstep the '
                        "loop's clock slows down when nothing answers the frames")
    p.add_argument('--controller-param', action='append', default=[], metavar='NAME:=VALUE',
                   help='override a controller parameter (repeatable), e.g. '
                        "subtask:=none; the model-only comparison keeps the YAML's")
    p.add_argument('--wall-limit', type=float, default=1800.0,
                   help="wall-clock limit (s) whatever the loop's clock says: the bound "
                        'of a stuck run, not of a slow machine (in lockstep the loop only '
                        'takes longer there)')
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
                   help="do not record the cameras' image_raw (a much smaller bag)")
    p.add_argument('--domain-id', type=int, default=None,
                   help='ROS_DOMAIN_ID for the run (default: a random one in 1..100)')
    p.add_argument('--quiet', action='store_true', help='no progress lines')
    return p.parse_args(argv)


def resolve_goals(args, config) -> np.ndarray:
    """Return the goal sequence p_d (G, 5) from the options."""
    from trunk_system.scenario import random_reachable_goals

    model = config.model()
    given = [name for name, value in (('--goal', args.goal), ('--goal-q', args.goal_q),
                                      ('--goals-random', args.goals_random))
             if value is not None]
    if len(given) > 1:
        raise SystemExit(f'give one of --goal, --goal-q, --goals-random, not {given}')
    if args.goal is not None:
        if len(args.goal) not in (3, 5):
            raise SystemExit('--goal takes X Y Z or X Y Z THETA_X THETA_Y')
        if len(args.goal) == 3:
            return np.array([[*args.goal, 0.0, 0.0]])
        return np.array([args.goal], dtype=float)
    if args.goals_random is not None:
        if args.goals_random < 1:
            raise SystemExit('--goals-random needs N >= 1')
        _, goals = random_reachable_goals(model, np.random.default_rng(args.seed),
                                          args.goals_random, config.workspace_bend)
        return goals
    qs = [args.goal_q] if args.goal_q is not None else DEFAULT_GOALS_Q
    for q in qs:
        if len(q) != model.n_joints:
            raise SystemExit(f'--goal-q needs {model.n_joints} values')
    return np.array([model.task_pose(np.asarray(q, dtype=float)) for q in qs])


def controller_overrides(items: List[str]) -> dict:
    """Parse ``NAME:=VALUE`` items (VALUE in YAML, as ``-p`` takes it)."""
    import yaml

    out = {}
    for item in items:
        name, sep, value = item.partition(':=')
        if not sep or not name:
            raise SystemExit(f'--controller-param takes NAME:=VALUE, got {item!r}')
        out[name] = yaml.safe_load(value)
    return out


def main(argv: Optional[List[str]] = None) -> int:
    """Run the main job."""
    args = parse_args(argv)
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from trunk_kinematics import default_config_path, RobotConfig

    from trunk_system.monitor import GoalSequencer, LoopMonitor, SIM_MISSED, SIM_TIMEOUTS
    from trunk_system.nodesets import add_estimator_and_controller
    from trunk_system.report import VIDEO_FPS, write_report
    from trunk_system.video import DEBUG_IMAGE_TOPIC

    params = os.path.abspath(args.params or default_config_path())
    cfg = RobotConfig.from_yaml(params)
    goals = resolve_goals(args, cfg)
    overrides = controller_overrides(args.controller_param)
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
    try:
        cpus = [] if lockstep else estimator_cpus(args.estimator_cpus)
    except ValueError as err:
        raise SystemExit(str(err)) from None
    # frequent diagnostics of every node: the summary counts the frames at each stage
    # paused until the recorder has subscribed to everything (RecorderGate)
    sim_params = {'frame_rate': args.rate, 'clock_mode': args.mode,
                  'pixel_noise': args.noise, 'diagnostics_period': 0.05, 'paused': True}
    others = other_cpus(cpus)
    if others:
        # the estimator's core is reserved for it: the camera's stand-in keeps off it
        sim_params['cpu_affinity'] = others
    common = {'use_sim_time': lockstep}
    nodes = NodeSet(os.path.join(out, 'logs'), domain_id=domain)
    nodes.add_node('simulator', 'trunk_sim', 'simulator', params_file=params,
                   parameters=sim_params)
    # Diagnostics every 0.05 s like the other nodes': at 0.01 s the estimator's (some 45
    # values and the percentiles of its frame times) and their decoding by the recorder
    # and the monitor starved the real-time loop of a 2-core machine (30 Hz: 0 of 3
    # runs converged, 3 of 3 at 0.05 s). A debug image per video frame in lockstep; in
    # real time at most REALTIME_DEBUG_PERIOD apart (the video repeats frames), since
    # the image costs the estimator's worker and the recorder a 786 KB copy each.
    debug_period = 1.0 / VIDEO_FPS
    if not lockstep:
        debug_period = max(debug_period, REALTIME_DEBUG_PERIOD)
    # frequent controller diagnostics: the sequencer watches its status
    estimator = {**common, 'method': args.method, 'diagnostics_period': 0.05,
                 'debug_period': debug_period}
    if cpus:
        estimator['cpu_affinity'] = cpus
    add_estimator_and_controller(
        nodes, params, estimator,
        {**common, 'diagnostics_period': 0.05, **overrides}, one_process=args.one_process)
    topics = [f'/{c}/camera_info' for c in cfg.camera_names] + [
        '/trunk/joint_states', '/trunk/joint_states_true', '/trunk/velocity_command',
        '/trunk/goal_pose', '/trunk/obstacles', '/trunk/tip_pose', '/trunk/section_poses',
        '/diagnostics', DEBUG_IMAGE_TOPIC]
    if not args.no_images_in_bag:
        topics += [f'/{c}/image_raw' for c in cfg.camera_names]
    nodes.add('recorder', [sys.executable, '-m', 'trunk_tools.recorder', '-o', bag] + topics)

    rclpy.init(domain_id=domain)
    monitor = LoopMonitor(cfg, goals[0], obstacles)
    executor = SingleThreadedExecutor()
    executor.add_node(monitor)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    gate = RecorderGate(monitor, topics)
    wall_start = time.monotonic()
    angle_tol = math.radians(args.angle_tol)
    sequencer = GoalSequencer(goals, args.duration, args.hold, args.stale_limit,
                              args.stale_wall_limit, args.wall_limit)
    print(f'[run_demo] output: {out}  (ROS_DOMAIN_ID={domain}, {args.mode}, '
          f'{args.rate:g} Hz, noise {args.noise:g}, method {args.method}'
          + (f", estimator on CPU {', '.join(map(str, cpus))}, simulator on "
             f"{', '.join(map(str, others)) or 'the same'}" if cpus else '') + ')',
          flush=True)
    for k, p_d in enumerate(goals):
        print(f'[run_demo] goal {k}: p_d = {np.array2string(p_d, precision=4)}', flush=True)
    print(f'[run_demo] obstacles: {[[*c, r] for c, r in obstacles] or "none"}'
          + (f'; controller overrides {overrides}' if overrides else ''), flush=True)

    seen = {'statuses': 0}

    def done() -> bool:
        now = time.monotonic()
        if not gate.poll():
            return now - wall_start > args.wall_limit
        err = monitor.true_error()
        t = None if err is None else err[0]
        if not sequencer.records:
            if t is None:
                return now - wall_start > args.wall_limit
            sequencer.start(t, now)
        held = monitor.converged_since(args.position_tol, angle_tol)
        # the goal ends at the state held was measured to, not at a later one that
        # came in between (the report judges the same window from the bag)
        t = monitor.judged_until if monitor.judged_until is not None else t
        with monitor.lock:
            statuses = monitor.controller_status[seen['statuses']:]
            seen['statuses'] += len(statuses)
            last_estimate = monitor.estimate_times[-1] if monitor.estimate_times else None
        before = sequencer.current
        nxt = sequencer.update(t, held, statuses, last_estimate, now)
        if before is not None and before.outcome is not None and not args.quiet:
            print(f'[run_demo] goal {before.index}: {before.outcome.value} at t = '
                  f'{before.end - sequencer.records[0].start:.3f} s', flush=True)
        if nxt is not None:
            monitor.set_goal(nxt)
        return sequencer.finished

    def progress(elapsed: float) -> None:
        if args.quiet:
            return
        err = monitor.true_error()
        c = monitor.counts()
        goal = sequencer.current
        if not gate.resumed:
            print(f'[run_demo] {elapsed:5.1f} s wall: waiting for the recorder to subscribe '
                  f'({len(gate.topics) - len(gate.missing())} of {len(gate.topics)} '
                  'topics)', flush=True)
            return
        if err is None or goal is None:
            print(f'[run_demo] {elapsed:5.1f} s wall: waiting for the simulator '
                  f'(images {c["images"]})', flush=True)
            return
        print(f'[run_demo] goal {goal.index} t = {err[0] - goal.start:6.3f} s ({elapsed:5.1f}'
              f' s wall)  tip error {err[1] * 1e3:7.2f} mm {math.degrees(err[2]):6.2f} deg  '
              f'frames {c["images"]}  estimates {c["estimates"]}  commands {c["commands"]}',
              flush=True)

    try:
        outcome = Launcher(nodes).run(until=done, timeout=args.wall_limit + 60.0,
                                      progress=progress)
    finally:
        executor.shutdown(timeout_sec=1.0)
        spin.join(timeout=2.0)
        monitor_latency = monitor.latency_stats(skip_first=10)
        monitor_counts = monitor.counts()
        stages = monitor.stage_counts()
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
    records = sequencer.records
    t = (records[-1].end - records[0].start) if records and sequencer.finished else 0.0
    stop = sequencer.stop_reason()
    converged = sequencer.all_converged()
    extra = {'mode': args.mode, 'frame_rate_set_hz': args.rate, 'pixel_noise': args.noise,
             'method': args.method, 'wall_time_s': wall,
             'loop_time_s': t, 'loop_rate_hz': loop_rate(args, stages, monitor_counts, wall),
             'monitor': {**monitor_latency, **monitor_counts},
             # each mode's own stage: lockstep misses no period, real time waits for
             # no answer (both rows read 0 in the other mode)
             'frames_by_stage': {k: v for k, v in stages.items() if k != (
                 SIM_MISSED if lockstep else SIM_TIMEOUTS)},
             'controller_overrides': overrides,
             'all_goals_converged': converged,
             'stop_reason': None if stop is None else stop.value,
             'why': goal_sequence_account(sequencer, len(goals))}
    if not args.quiet:
        print('[run_demo] model-only check of the scenario, with and without the obstacle '
              'subtask ...', flush=True)
    beta = _controller_lambda(params)
    summary = write_report(bag, out, params, beta=beta,
                           margin=_controller_margin(params), extra=extra,
                           position_tol=args.position_tol, angle_tol=angle_tol,
                           goal_records=records, hold=args.hold,
                           model_check=(goals, obstacles, args.duration))
    print_summary(summary, monitor_latency, extra, out)
    return 0 if converged else 1


class RecorderGate:
    """
    Hold the simulator (started ``paused``) until the recorder has subscribed.

    The recorder subscribes to a topic once it has seen its publishers, and the loop does
    not wait for it: started together, the first frames could go unrecorded, and the
    report would count them as frames without an estimate. Once the recorder has
    subscribed to every topic it records the simulator is resumed, and frame 0 and the
    first estimates go into the bag. ``poll`` is called from the launcher's loop; after
    ``limit`` s of wall time the simulator is resumed anyway, with a warning naming the
    topics missing.
    """

    def __init__(self, node, topics, recorder: str = 'trunk_recorder',
                 simulator: str = 'trunk_sim', limit: float = RECORDER_WAIT_S) -> None:
        from trunk_kinematics.ros_interface import RemoteParameters
        self.node = node
        self.topics = list(topics)
        self.recorder = recorder
        self.limit = limit
        self.remote = RemoteParameters(node, simulator)
        self.started = time.monotonic()
        self.future = None
        self.resumed = False
        self.gave_up = False

    def missing(self) -> List[str]:
        """Return the topics the recorder has not subscribed to yet."""
        return [t for t in self.topics
                if not any(info.node_name == self.recorder
                           for info in self.node.get_subscriptions_info_by_topic(t))]

    def poll(self) -> bool:
        """Resume the simulator once the recorder is ready; return whether it runs."""
        from rclpy.parameter import Parameter
        if self.resumed:
            return True
        if self.future is None:
            missing = [] if self.gave_up else self.missing()
            if missing:
                if time.monotonic() - self.started < self.limit:
                    return False
                print(f'[run_demo] the recorder has not subscribed to {missing} after '
                      f'{self.limit:g} s: starting without them', file=sys.stderr, flush=True)
                self.gave_up = True
            self.future = self.remote.request([Parameter('paused', value=False)])
            return False
        if not self.future.done():
            return False
        refused = self.remote.refusals(self.future)
        if refused:
            raise RuntimeError(f'the simulator refused to resume: {refused}')
        self.resumed = True
        self.remote.destroy()
        return True


def loop_rate(args, stages: dict, counts: dict, wall: float) -> float:
    """
    Return the frame rate the loop achieved (Hz).

    In real time, the set rate times the share of its periods in which the simulator
    published a frame set (its own counts); in lockstep, frame sets per second of wall
    time (what this process saw).
    """
    from trunk_system.monitor import SIM_MISSED, SIM_PUBLISHED

    published = stages.get(SIM_PUBLISHED, math.nan)
    missed = stages.get(SIM_MISSED, math.nan)
    if args.mode == 'realtime' and published + missed > 0:
        return args.rate * published / (published + missed)
    return counts['images'] / max(wall, 1e-9)


def goal_sequence_account(sequencer, n_goals: int) -> str:
    """Return one sentence on how the goal sequence ended (the summary's 'why')."""
    from trunk_system.monitor import GoalOutcome

    records = sequencer.records
    if not records:
        return 'no ground truth arrived: the loop never ran'
    stop = sequencer.stop_reason()
    done = sum(r.outcome is GoalOutcome.CONVERGED for r in records)
    if stop is GoalOutcome.UNREACHABLE:
        return (f'goal {records[-1].index} was reported GOAL_UNREACHABLE by the controller '
                '(its error stopped falling): stopped early')
    if stop is GoalOutcome.ROBOT_LOST:
        return (f'during goal {records[-1].index} the cameras lost the robot: no valid '
                'estimate and the controller HALTED_STALE_INPUT for longer than the bound')
    if stop is GoalOutcome.WALL_LIMIT:
        return f'the wall-clock limit passed during goal {records[-1].index}'
    late = [r.index for r in records if r.outcome is GoalOutcome.TIME_LIMIT]
    if late:
        return f'goal(s) {late} did not converge within the time limit'
    return f'all {n_goals} goals converged' if done == n_goals else 'the run was cut short'


def print_summary(summary: dict, latency: dict, extra: dict, out: str) -> None:
    """Print the run's summary: the whole run, then one line per goal."""
    from trunk_system.report import TOPICS

    without = summary.get('model_only', {}).get('without_subtask', {})
    recorded = summary.get('message_counts', {})
    rows = [
        ('converged (every goal)', extra['all_goals_converged']),
        ('why', extra['why']),
        ('final tip error (mm)', summary.get('final_position_error_mm')),
        ('final direction error (deg)', summary.get('final_direction_error_deg')),
        ('log ||e|| slope / -lambda (goal 0)',
         summary.get('log_error_slope_over_minus_lambda')),
        ('estimation tip error median (mm)', summary.get('estimation_tip_error_mm_median')),
        ('estimation tip error median (% length)',
         summary.get('estimation_tip_error_percent_length_median')),
        ('minimum clearance (mm)', None if 'min_clearance_m' not in summary
         else summary['min_clearance_m'] * 1e3),
        ('model-only clearance without subtask (mm)',
         None if 'min_clearance_m' not in without else without['min_clearance_m'] * 1e3),
        ('clearance margin (mm)', summary.get('clearance_margin_m', 0.0) * 1e3),
        ('frames without a valid estimate', summary.get('frames_without_estimate')),
        # the bag's, as every figure above: this process's monitor can be behind it
        # on a loaded host (81 of 2290 estimates short at the end, beside a sampler)
        ('frames / estimates / commands', ' / '.join(
            str(recorded.get(TOPICS[k], 0)) for k in ('truth', 'estimate', 'command'))),
        ('frame rate achieved (Hz)', extra['loop_rate_hz']),
        *((f'  {name}', value) for name, value in extra.get('frames_by_stage', {}).items()),
        ('latency image -> command (ms, median / p99)',
         f'{latency.get("latency_ms_median", float("nan")):.2f} / '
         f'{latency.get("latency_ms_p99", float("nan")):.2f}'),
        ('video', summary.get('video') or summary.get('video_note')),
        ('report', out),
    ]
    print('[run_demo] summary:')
    for name, value in rows:
        if isinstance(value, float):
            value = f'{value:.4g}'
        print(f'  {name:50s} {value}')
    print('  goal  outcome           t conv (s)  final (mm / deg)  est. (mm)  '
          'clear. (mm)  no-est. frames')
    for g in summary.get('goals', []):
        def f(v, scale=1.0, fmt='.3f'):
            return '-' if v is None else format(v * scale, fmt)
        print(f'  {g["index"]:4d}  {g.get("outcome") or "-":16s}  '
              f'{f(g.get("time_to_converge_s")):>10s}  '
              f'{f(g.get("final_position_error_mm"), fmt=".3f"):>7s} / '
              f'{f(g.get("final_direction_error_deg"), fmt=".3f"):<6s}  '
              f'{f(g.get("estimation_tip_error_mm_median"), fmt=".3f"):>9s}  '
              f'{f(g.get("min_clearance_m"), 1e3, ".2f"):>11s}  '
              f'{g.get("frames_without_estimate", "-"):>14}')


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
