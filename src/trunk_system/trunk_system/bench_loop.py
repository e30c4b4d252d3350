"""
End-to-end benchmark: the closed loop in real time, as separate processes over DDS.

Usage (after `source src/bootstrap.sh`)::

    python src/bench_loop.py [--duration 10] [--cases one timer default]
                             [--estimator-cpus auto|none|N[,N...]] [--repeats 3]

Starts the simulator (a real-time clock), the shape estimator and the controller as
processes, with a light watcher (raw subscriptions: only header stamps are read; a
frame's arrival is that of its camera_info, published with the image), and
after a warm-up (the robot holding its start pose) gives the goal and measures, so that
the measured window holds the whole motion and the settling, per case: the images
published (the first camera's), the
share estimated and commanded, the latency from an image's arrival to the arrival of
the command answering it (median, p99; one watching process, one clock), whether the
true tip reached the goal (1 mm, 0.5 deg) by the end, the CPU of every process
(user + system from /proc, % of one core), and of each process's busiest thread its
CPU and how often the scheduler took its core from it (involuntary context switches,
per frame published). Cases:

- ``one``: the first design's single camera (one_camera.yaml) at --rate (955 Hz, the
  paper's camera), the controller answering each estimate at once;
- ``one-process``: the same with the estimator and the controller in one process
  (trunk_system's estimator_controller: the estimate and the command handed over in
  memory, still published), run --repeats times (issue 11's headline case: one run
  says little on a shared machine), with the estimator's ``cpu_by_stage`` on: where its
  worker thread's CPU goes per frame set over the measured windows (the controller's
  answer is its "listeners" stage), a table of its own;
- ``one-process-unpinned``: the same with the estimator's process left to the system
  (no ``cpu_affinity``; run only where --estimator-cpus pins it);
- ``timer``: the same with the controller's command timer at the camera rate
  (``command_mode: timer``), which answers the newest estimate on each tick;
- ``one-search``: the single camera, the estimator and the controller in one process,
  at rates from --rate down until >= 99 % of the frames are estimated and commanded:
  the highest such rate (how far the one camera is from its target, in Hz);
- ``default``: the default four cameras, at rates from --rate down until >= 99 % of
  the frame sets are fused and commanded: the highest such rate;
- ``default-one-process``: the same search with the estimator and the controller in
  one process.

With ``--estimator-cpus auto`` (the default) the estimator's process (the one process,
where the estimator and the controller share one) runs on the last CPU, and the
simulator and the watcher on the others: the estimator's core is reserved, as a
real-time host would reserve it (``cpu_affinity``). The controller of the separate
processes is left to the system.

Every case also times ``speed_probe``'s fixed workload on the estimator's CPU just
before and just after it (the last column, in us; lower is faster): these machines'
cores switch between speeds every few seconds, whatever runs on them. The probe gives
the speed at those two instants only, so it marks the hour of a table rather than of
each row.

Figures only; no asserts.
"""

import argparse
import math
import os
import random
import sys
import threading
import time
from typing import Dict, Optional, Sequence, Tuple

from trunk_kinematics import diagnostic_names
from trunk_kinematics.affinity import available_cpus, pin_process
from trunk_kinematics.cpu_by_stage import parse_means, window_means
from trunk_system import bench_link
from trunk_system.nodesets import (add_estimator_and_controller, estimator_cpus,
                                   ESTIMATOR_CPUS_HELP, other_cpus)
from trunk_system.proc_stats import busiest_threads, cpu_seconds, thread_counts
from trunk_system.speed_probe import probe_us
from trunk_system.workspace import workspace_root
from trunk_tools.dds import apply_dds_environment
from trunk_tools.launch import NodeSet, wait_until

# The goals (the tip pose of these q). For the first design's single camera, one whose
# path from home keeps its four flags in view and uncovered (checked along the
# model-only path with the simulator's occlusion truth): the tip 0.22 m from home's.
# Most of the workspace is not like that (eval_vision: one camera determines 11.5 % of
# random shapes); the single camera stops the loop when a flag stays covered.
ONE_CAMERA_GOAL_Q = [-2.22, 1.624, 2.327, 2.034, 0.033, -1.586, 2.867, 1.859]
# For the default set, the workspace goal of the link benchmark and the workspace loop
# test: the tip 0.38 m from home's.
DEFAULT_SET_GOAL_Q = bench_link.GOAL_Q
SEARCH_RATES = (955.0, 700.0, 600.0, 500.0, 400.0, 300.0, 200.0, 100.0, 50.0, 30.0)
TARGET = 0.99


def run_case(params: str, goal_q, rate: float, duration: float, warmup: float, noise: float,
             command_mode: str = 'estimate', out: Optional[str] = None,
             domain: Optional[int] = None, one_process: bool = False,
             cpu_by_stage: bool = False, estimator_cpus: Sequence[int] = ()
             ) -> Dict[str, object]:
    """
    Run the loop in real time at ``rate`` and return its figures (see the module doc).

    ``estimator_cpus``: the estimator's process's ``cpu_affinity`` (empty: left to the
    system); the simulator and this watcher then run on the other CPUs, where there
    are any (the estimator's core is reserved, as a real-time host would reserve it).

    With ``cpu_by_stage``, the estimator charges its worker's CPU to its stages, and
    ``result['cpu_by_stage']`` is (frame sets, stage -> us per frame set) between the
    estimator's last /diagnostics before the window and its last one in it.
    """
    import numpy as np
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from trunk_kinematics import RobotConfig
    from trunk_system.monitor import LoopMonitor

    cfg = RobotConfig.from_yaml(params)
    model = cfg.model()
    p_d = model.task_pose(np.array(goal_q, dtype=float))
    # the simulator starts at q_ref (its initial_q's default): held until measuring
    p_start = model.task_pose(np.array(cfg.q_ref, dtype=float))
    domain = random.randint(1, 100) if domain is None else domain
    apply_dds_environment(domain)
    out = out or os.path.join(workspace_root(), 'log', 'bench_loop')
    nodes = NodeSet(out, domain_id=domain)
    others = other_cpus(estimator_cpus)
    simulator = {'frame_rate': rate, 'clock_mode': 'realtime', 'pixel_noise': noise}
    estimator = {'debug_period': 0.0, 'cpu_by_stage': bool(cpu_by_stage)}
    if estimator_cpus:
        estimator['cpu_affinity'] = list(estimator_cpus)
    if others:
        simulator['cpu_affinity'] = others
    nodes.add_node('simulator', 'trunk_sim', 'simulator', params_file=params,
                   parameters=simulator)
    add_estimator_and_controller(nodes, params, estimator,
                                 {'command_mode': command_mode, 'command_rate': rate},
                                 one_process=one_process)
    context = rclpy.Context()
    rclpy.init(domain_id=domain, context=context)
    # no parameter services or rosout: fewer entities make each executor wake-up cheaper
    monitor = LoopMonitor(cfg, p_start, light=True, context=context,
                          start_parameter_services=False, enable_rosout=False)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(monitor)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    watcher_cpus = available_cpus()
    result: Dict[str, object] = {'rate': rate, 'cameras': len(cfg.cameras),
                                 'command_mode': command_mode, 'one_process': one_process,
                                 'estimator_cpus': list(estimator_cpus)}
    # the machine's speed on the estimator's CPU just before and after the case: the
    # hour's share of the figures (speed_probe)
    result['probe_us'] = (probe_us(estimator_cpus), math.nan)
    try:
        nodes.start()
        if others:
            pin_process(others)     # after the start: the children keep the machine's CPUs
        # the loop is closed once an estimate has come (the controller's watchdog
        # publishes zero commands before that)
        deadline = time.monotonic() + 60.0
        while monitor.counts()['estimates'] == 0 and time.monotonic() < deadline:
            dead = nodes.poll()
            if dead is not None:
                result['error'] = dead.describe()
                return result
            time.sleep(0.1)
        if monitor.counts()['estimates'] == 0:
            result['error'] = 'no estimate within 60 s; logs in ' + out
            with monitor.lock:
                # the estimator's last word goes to the table below: why it withheld
                result['estimator'] = dict(monitor.diagnostics.get(
                    diagnostic_names.ESTIMATOR, {diagnostic_names.STATUS: 'no /diagnostics came'}))
            return result
        time.sleep(warmup)
        with monitor.lock:
            skip = len(monitor.image_wall)
            stages0 = _stage_reading(monitor.diagnostics.get(diagnostic_names.ESTIMATOR, {}))
        pids = {name: c.pid for name, c in nodes.children.items()}
        cpu0 = {name: cpu_seconds(pid) for name, pid in pids.items()}
        cpu0['watcher'] = cpu_seconds(os.getpid())
        threads0 = {name: thread_counts(pid) for name, pid in pids.items()}
        monitor.set_goal(p_d)
        t0 = time.monotonic()
        time.sleep(duration)
        span = time.monotonic() - t0
        cpu1 = {name: cpu_seconds(pid) for name, pid in pids.items()}
        cpu1['watcher'] = cpu_seconds(os.getpid())
        threads1 = {name: thread_counts(pid) for name, pid in pids.items()}
        time.sleep(0.2)          # the last images' estimates and commands in flight
        stats = monitor.latency_stats(skip_first=skip)
        with monitor.lock:
            measured = len(monitor.image_wall) - skip
            diagnostics = dict(monitor.diagnostics)
        # the true state only now (watching it at the frame rate would cost the watcher)
        monitor.watch_truth()
        wait_until(lambda: monitor.true_error() is not None, 5.0)
        err = monitor.true_error()
        result.update(stats)
        result.update({
            'span': span, 'images_measured': measured,
            'cpu': {n: 100.0 * (cpu1[n] - cpu0[n]) / span for n in cpu1},
            'busiest_threads': busiest_threads(threads0, threads1, span),
            'tip_error_mm': math.nan if err is None else err[1] * 1e3,
            'direction_error_deg': math.nan if err is None else math.degrees(err[2]),
            'estimator': diagnostics.get(diagnostic_names.ESTIMATOR, {}),
            'simulator': diagnostics.get(diagnostic_names.SIMULATOR, {}),
        })
        if cpu_by_stage:
            result['cpu_by_stage'] = window_means(stages0, _stage_reading(
                diagnostics.get(diagnostic_names.ESTIMATOR, {})))
        n = max(1, stats.get('images', 0))
        result['estimated_share'] = stats.get('estimated', 0) / n
        result['commanded_share'] = stats.get('commanded', 0) / n
        return result
    finally:
        nodes.stop()
        executor.shutdown(timeout_sec=1.0)
        spin.join(timeout=2.0)
        monitor.destroy_node()
        rclpy.try_shutdown(context=context)
        if others and watcher_cpus:
            pin_process(watcher_cpus)
        result['probe_us'] = (result['probe_us'][0], probe_us(estimator_cpus))


def _stage_reading(said: Dict[str, str]) -> Tuple[int, Dict[str, float]]:
    """Return (frame sets, stage -> us) of the estimator's /diagnostics (0, {} if none)."""
    try:
        return (int(said.get(diagnostic_names.EST_CPU_FRAME_SETS, 0)),
                parse_means(said.get(diagnostic_names.EST_CPU_BY_STAGE, '')))
    except ValueError:
        return 0, {}


def _probe(r: Dict[str, object]) -> str:
    before, after = r.get('probe_us', (math.nan, math.nan))
    return f'{before:.0f} / {after:.0f}'


def _row(label: str, r: Dict[str, object]) -> str:
    nan = float('nan')
    if 'error' in r:
        return f'| {label} | {r["rate"]:g} | failed: {r["error"]} | | | | | | {_probe(r)} |'
    converged = r['tip_error_mm'] < 1.0 and r['direction_error_deg'] < 0.5
    return (f"| {label} | {r['rate']:g} | {r.get('image_rate_hz', nan):.0f} "
            f"| {100 * r['estimated_share']:.1f} % | {100 * r['commanded_share']:.1f} % "
            f"| {r.get('latency_ms_median', nan):.2f} / {r.get('latency_ms_p99', nan):.2f} "
            f"| {r['tip_error_mm']:.2f} mm{' (converged)' if converged else ''} "
            f"| {', '.join(f'{k} {v:.0f}' for k, v in r['cpu'].items())} | {_probe(r)} |")


def _repeat_summary(repeated, rate: float) -> str:
    """Return the line on the repeated runs: their median share and latency, their range."""
    import numpy as np

    done = [r for _, r in repeated if 'error' not in r]
    line = (f'one camera, estimator and controller in one process at {rate:g} Hz, '
            f'{len(repeated)} runs')
    if not done:
        return line + ': every run failed'
    shares = [100 * min(r['estimated_share'], r['commanded_share']) for r in done]
    medians = [r.get('latency_ms_median', math.nan) for r in done]
    p99s = [r.get('latency_ms_p99', math.nan) for r in done]
    converged = sum(r['tip_error_mm'] < 1.0 and r['direction_error_deg'] < 0.5 for r in done)
    failed = len(repeated) - len(done)
    return (line + f': commanded {np.median(shares):.1f} % at the median '
            f'({min(shares):.1f}-{max(shares):.1f} %), latency median / p99 '
            f'{np.median(medians):.2f} / {np.median(p99s):.2f} ms at the median; '
            f'{sum(s >= 100 * TARGET for s in shares)} of {len(repeated)} at >= '
            f'{100 * TARGET:.0f} %, {converged} converged'
            + (f', {failed} failed' if failed else ''))


def main(argv=None) -> int:
    """Run the cases and print their figures."""
    from trunk_kinematics import default_config_path, one_camera_config_path

    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--rate', type=float, default=955.0, help='camera frame rate (Hz)')
    p.add_argument('--duration', type=float, default=10.0, help='measured seconds')
    p.add_argument('--search-duration', type=float, default=8.0,
                   help='measured seconds per rate of the searches')
    p.add_argument('--warmup', type=float, default=3.0, help='seconds before measuring')
    p.add_argument('--noise', type=float, default=1.0, help='pixel noise (grey levels)')
    cases = ['one', 'one-process', 'one-process-unpinned', 'timer', 'one-search', 'default',
             'default-one-process']
    p.add_argument('--cases', nargs='+', default=cases, choices=cases)
    p.add_argument('--estimator-cpus', default='auto', help=ESTIMATOR_CPUS_HELP)
    p.add_argument('--repeats', type=int, default=3,
                   help="runs of the one-process case (issue 11's headline): the table "
                        'gives each and their median')
    p.add_argument('--out', default=None, help='folder for the logs')
    p.add_argument('--domain-id', type=int, default=None,
                   help='ROS_DOMAIN_ID of the runs (default: a random one in 1..100 per case)')
    args = p.parse_args(argv)
    if args.repeats < 1:
        p.error('--repeats must be at least 1')
    try:
        cpus = estimator_cpus(args.estimator_cpus)
    except ValueError as err:
        p.error(str(err))
    default = default_config_path()
    one = one_camera_config_path()
    rows = []
    print(f'closed loop in real time, 256 x 256, noise {args.noise:g}; after {args.warmup:g} s '
          'of warm-up at home, a goal 0.22 m (one camera) or 0.38 m (the default set) '
          f'away, measured over the motion: {args.duration:g} s (one camera), '
          f'{args.search_duration:g} s per rate (the searches); converged: 1 mm, '
          "0.5 deg by the end; the estimator's process "
          + (f"on CPU {', '.join(map(str, cpus))}, the simulator and the watcher on "
             f"{', '.join(map(str, other_cpus(cpus))) or 'the same'}" if cpus
             else 'left to the system') + ' (--estimator-cpus)\n', flush=True)
    if 'one' in args.cases:
        rows.append(('one camera, a command per estimate',
                     run_case(one, ONE_CAMERA_GOAL_Q, args.rate, args.duration, args.warmup,
                              args.noise, 'estimate', args.out, args.domain_id,
                              estimator_cpus=cpus)))
    repeated = []
    if 'one-process' in args.cases:
        for k in range(args.repeats):
            label = 'one camera, estimator and controller in one process' + (
                f' (run {k + 1} of {args.repeats})' if args.repeats > 1 else '')
            repeated.append((label, run_case(
                one, ONE_CAMERA_GOAL_Q, args.rate, args.duration, args.warmup, args.noise,
                'estimate', args.out, args.domain_id, one_process=True, cpu_by_stage=True,
                estimator_cpus=cpus)))
        rows.extend(repeated)
    if 'one-process-unpinned' in args.cases and cpus:
        rows.append(('the same, its process left to the system (no cpu_affinity)',
                     run_case(one, ONE_CAMERA_GOAL_Q, args.rate, args.duration, args.warmup,
                              args.noise, 'estimate', args.out, args.domain_id,
                              one_process=True)))
    if 'timer' in args.cases:
        rows.append(('one camera, command timer at the camera rate',
                     run_case(one, ONE_CAMERA_GOAL_Q, args.rate, args.duration, args.warmup,
                              args.noise, 'timer', args.out, args.domain_id,
                              estimator_cpus=cpus)))
    best = {}
    searches = (
        ('one-search', one, ONE_CAMERA_GOAL_Q, True,
         'one camera, one estimator-controller process'),
        ('default', default, DEFAULT_SET_GOAL_Q, False, 'default set (4 cameras)'),
        ('default-one-process', default, DEFAULT_SET_GOAL_Q, True,
         'default set, one estimator-controller process'))
    for case, params, goal_q, one_process, label in searches:
        if case not in args.cases:
            continue
        best[label] = None
        for rate in [r for r in SEARCH_RATES if r <= args.rate]:
            r = run_case(params, goal_q, rate, args.search_duration, args.warmup,
                         args.noise, 'estimate', args.out, args.domain_id,
                         one_process=one_process, estimator_cpus=cpus)
            rows.append((f'{label} at {rate:g} Hz', r))
            if 'error' not in r and min(r['estimated_share'], r['commanded_share']) >= TARGET:
                best[label] = rate
                break
    print('| case | rate set (Hz) | images/s | estimated | commanded '
          '| latency image -> command median / p99 (ms) | tip error at the end '
          '| CPU (% of one core) | machine probe before / after (us) |')
    print('|---|---|---|---|---|---|---|---|---|')
    for label, r in rows:
        print(_row(label, r))
    for label, rate in best.items():
        print(f'\n{label}: highest rate with >= {100 * TARGET:.0f} % of frame sets '
              'fused and commanded: ' + (f'{rate:g} Hz' if rate else 'none of '
                                         + ', '.join(f'{r:g}' for r in SEARCH_RATES)))
    if len(repeated) > 1:
        print('\n' + _repeat_summary(repeated, args.rate))
    print("\n| case | what the estimator's /diagnostics said last |")
    print('|---|---|')
    keys = (diagnostic_names.EST_TIME_MEDIAN, diagnostic_names.EST_TIME_P99,
            diagnostic_names.STATUS, diagnostic_names.EST_COLD_STARTS,
            diagnostic_names.EST_SETS_INCOMPLETE)
    for label, r in rows:
        # a case that failed also says what the estimator withheld its estimates for
        said = '; '.join(f'{k}: {v}' for k, v in r.get('estimator', {}).items()
                         if k in keys or ('error' in r and (
                             k.startswith('no estimate') or k.startswith('cold starts')
                             or k.endswith('received'))))
        print(f'| {label} | {said} |')
    print('\n| case | busiest thread of each process: CPU (% of one core), times the '
          'scheduler took its core from it (per frame published) |')
    print('|---|---|')
    for label, r in rows:
        frames = r.get('image_rate_hz', 0.0)
        said = '; '.join(
            f'{proc}: {cpu:.0f} %, {invol / frames if frames else math.nan:.1f}'
            for proc, (_, cpu, invol) in r.get('busiest_threads', {}).items())
        print(f'| {label} | {said} |')
    staged = [r['cpu_by_stage'] for _, r in repeated if r.get('cpu_by_stage', (0, {}))[0]]
    if staged:
        units = sum(u for u, _ in staged)
        means = {stage: sum(u * m.get(stage, 0.0) for u, m in staged) / units
                 for stage in staged[0][1]}
        total = sum(means.values())
        runs = f'the {len(staged)} runs of ' if len(staged) > 1 else ''
        print(f'\n{runs}one camera, estimator and controller in one process: the '
              "estimator's worker thread, CPU per frame set by stage (cpu_by_stage, over "
              f'{units} frame sets of the measured windows; thread CPU time, not the time '
              'it stood preempted)\n')
        print('| stage | CPU per frame set (us) | share |')
        print('|---|---|---|')
        for stage, us in means.items():
            print(f'| {stage} | {us:.0f} | {100 * us / total:.0f} % |')
        print(f'| all | {total:.0f} | 100 % |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
