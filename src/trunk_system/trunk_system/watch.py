"""
The LoopMonitor in a process of its own, its result written as JSON.

Usage (the two-host test and the link benchmark start it as a child, e.g. inside a
network namespace with ``ip netns exec``, where the parent's rclpy cannot go)::

    python -m trunk_system.watch --out result.json [--params YAML] [--goal-q Q...]
        [--obstacle X Y Z R] [--no-images]
        [--converge POS_TOL ANG_TOL HOLD --sim-limit S]     # lockstep: until converged
        [--warmup S --duration S]                           # real time: latency window
        [--wall-limit S]

On the domain of its environment (ROS_DOMAIN_ID) it publishes the goal and the
obstacles and watches the loop (trunk_system.monitor.LoopMonitor). With --converge it
stops when the true tip has held the tolerances for HOLD s of sim time (or
--sim-limit s of sim time after the first estimate passed); else it waits for the
first command, --warmup s, then measures for --duration s. The JSON holds the counts,
the latency figures of the measured window, the last /diagnostics of every node and,
with --converge, whether and when the tip converged and the fitted slope of
log ||e||. It exits 0 when it finished its run (converged or not: read the JSON), 1
when the wall-time limit passed first, 2 on bad arguments.
"""

import argparse
import json
import math
import os
import sys
import threading
import time
from typing import Dict, Optional


def _fit_slope(monitor) -> Optional[float]:
    import numpy as np
    from trunk_controller.controller import task_error
    from trunk_system.report import fit_log_slope
    with monitor.lock:
        data = sorted(monitor.truth, key=lambda s: s[0])
    if len(data) < 3:
        return None
    t = np.array([s[0] for s in data])
    e = np.linalg.norm(task_error(np.array([monitor.model.task_pose(q) for _, q in data]),
                                  monitor.p_d), axis=1)
    slope = fit_log_slope(t - t[0], e)
    return None if slope is None else float(slope)


def _first_estimate_stamp(monitor) -> Optional[float]:
    with monitor.lock:
        keys = list(monitor.estimate_wall)
    return min(s + ns * 1e-9 for s, ns in keys) if keys else None


def run(args) -> Dict[str, object]:
    """Run the monitor as the arguments say; return the result (JSON-ready)."""
    import numpy as np
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from trunk_kinematics import RobotConfig
    from trunk_system.monitor import LoopMonitor

    cfg = RobotConfig.from_yaml(args.params)
    model = cfg.model()
    p_d = model.task_pose(np.array(args.goal_q, dtype=float))
    obstacles = [(o[:3], o[3]) for o in args.obstacle]
    rclpy.init()
    monitor = LoopMonitor(cfg, p_d, obstacles, watch_images=not args.no_images)
    executor = SingleThreadedExecutor()
    executor.add_node(monitor)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    result: Dict[str, object] = {'finished': False, 'pid': os.getpid(),
                                 'domain': os.environ.get('ROS_DOMAIN_ID')}
    deadline = time.monotonic() + args.wall_limit
    try:
        if args.converge is not None:
            pos_tol, ang_tol, hold = args.converge
            result.update(converged=False, time_to_converge_s=None)
            while time.monotonic() < deadline:
                held = monitor.converged_since(pos_tol, ang_tol)
                first = _first_estimate_stamp(monitor)
                now = monitor.true_error()
                if held is not None and held >= hold and first is not None:
                    # held is measured to judged_until (now may be a later state)
                    result.update(converged=True,
                                  time_to_converge_s=monitor.judged_until - held - first)
                    break
                if first is not None and now is not None and now[0] - first > args.sim_limit:
                    break
                time.sleep(0.1)
            else:
                result['wall_limit_passed'] = True
            result['finished'] = not result.get('wall_limit_passed', False)
            err = monitor.true_error()
            if err is not None:
                result.update(sim_time_s=err[0], final_tip_error_m=err[1],
                              final_direction_error_rad=err[2])
            result['first_estimate_stamp_s'] = _first_estimate_stamp(monitor)
            result['log_error_slope'] = _fit_slope(monitor)
        else:
            # closed once an estimate has come (watchdog zeros come before that)
            while monitor.counts()['estimates'] == 0 and time.monotonic() < deadline:
                time.sleep(0.05)
            if monitor.counts()['estimates'] == 0:
                result['wall_limit_passed'] = True
            else:
                time.sleep(args.warmup)
                with monitor.lock:
                    skip = len(monitor.image_wall)
                t0 = time.monotonic()
                time.sleep(args.duration)
                result['span_s'] = time.monotonic() - t0
                result['latency'] = monitor.latency_stats(skip_first=skip)
                result['finished'] = True
        result['counts'] = monitor.counts()
        with monitor.lock:
            result['diagnostics'] = dict(monitor.diagnostics)
    finally:
        executor.shutdown(timeout_sec=1.0)
        spin.join(timeout=2.0)
        monitor.destroy_node()
        rclpy.try_shutdown()
    return result


def main(argv=None) -> int:
    """Parse the arguments, run, write the JSON."""
    from trunk_kinematics import default_config_path
    from trunk_system.demo import DEFAULT_GOAL_Q

    p = argparse.ArgumentParser(prog='python -m trunk_system.watch',
                                description=__doc__.split('\n\n')[0].strip())
    p.add_argument('--out', required=True, help='JSON file of the result')
    p.add_argument('--params', default=default_config_path(), help='parameters YAML')
    p.add_argument('--goal-q', type=float, nargs='+', default=DEFAULT_GOAL_Q,
                   help="goal: the tip pose of this q (default: the main job's)")
    p.add_argument('--obstacle', type=float, nargs=4, action='append', default=[],
                   metavar=('X', 'Y', 'Z', 'R'), help='an obstacle sphere (m), repeatable')
    p.add_argument('--no-images', action='store_true', help='do not watch the images')
    p.add_argument('--converge', type=float, nargs=3, default=None,
                   metavar=('POS_TOL', 'ANG_TOL', 'HOLD'),
                   help='run until the true tip holds these (m, rad) for HOLD s sim time')
    p.add_argument('--sim-limit', type=float, default=10.0,
                   help='with --converge: give up this many sim s after the first estimate')
    p.add_argument('--warmup', type=float, default=3.0, help='s after the first command')
    p.add_argument('--duration', type=float, default=10.0, help='measured seconds')
    p.add_argument('--wall-limit', type=float, default=150.0, help='wall-time limit (s)')
    args = p.parse_args(argv)
    if not math.isfinite(args.wall_limit) or args.wall_limit <= 0:
        p.error('--wall-limit must be > 0')
    result = run(args)
    tmp = args.out + '.tmp'
    with open(tmp, 'w', encoding='utf-8') as f:
        json.dump(result, f, indent=1, default=str)
    os.replace(tmp, args.out)   # the parent never reads a half-written file
    return 0 if result.get('finished') else 1


if __name__ == '__main__':
    sys.exit(main())
