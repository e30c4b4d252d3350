"""
End-to-end benchmark: the closed loop in real time, as separate processes over DDS.

Usage (after `source src/bootstrap.sh`)::

    python src/bench_loop.py [--rate 955] [--duration 10] [--executor events]

Starts the simulator (real-time clock at --rate, 256 x 256), the shape estimator and
the controller, lets them run for --duration seconds after a warm-up, and prints:
frames published, estimated and commanded (the drops at each stage), the latency from
an image's arrival to the arrival of the command that answers it (median, p99; both
seen by one watching process, so they share a clock), and the CPU each process used
(from /proc, user + system, as % of one core). Figures only; no asserts.
"""

import argparse
import os
import random
import sys
import threading
import time

from trunk_system.workspace import workspace_root
from trunk_tools.dds import apply_dds_environment
from trunk_tools.launch import NodeSet


def cpu_seconds(pid: int) -> float:
    """Return user + system CPU seconds of a process and its threads so far."""
    with open(f'/proc/{pid}/stat', 'r') as f:
        fields = f.read().rsplit(')', 1)[1].split()
    ticks = os.sysconf(os.sysconf_names['SC_CLK_TCK'])
    return (int(fields[11]) + int(fields[12])) / ticks


def main() -> int:
    """Run the benchmark and print its figures."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--rate', type=float, default=955.0, help='camera frame rate (Hz)')
    p.add_argument('--duration', type=float, default=10.0, help='measured seconds')
    p.add_argument('--warmup', type=float, default=3.0, help='seconds before measuring')
    p.add_argument('--noise', type=float, default=1.0, help='pixel noise (grey levels)')
    p.add_argument('--method', default='refined', choices=['refined', 'homography'])
    p.add_argument('--out', default=None, help='folder for the logs')
    args = p.parse_args()

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from trunk_kinematics import default_config_path, RobotConfig
    from trunk_system.demo import DEFAULT_GOAL_Q
    from trunk_system.monitor import LoopMonitor

    params = default_config_path()
    cfg = RobotConfig.from_yaml(params)
    domain = random.randint(1, 100)
    apply_dds_environment(domain)
    out = args.out or os.path.join(workspace_root(), 'log', 'bench_loop')
    nodes = NodeSet(out, domain_id=domain)
    nodes.add_node('simulator', 'trunk_sim', 'simulator', params_file=params,
                   parameters={'frame_rate': args.rate, 'clock_mode': 'realtime',
                               'pixel_noise': args.noise})
    nodes.add_node('shape_estimator', 'trunk_vision', 'shape_estimator', params_file=params,
                   parameters={'method': args.method})
    nodes.add_node('controller', 'trunk_controller', 'controller', params_file=params)
    rclpy.init(domain_id=domain)
    monitor = LoopMonitor(cfg, cfg.model().task_pose(DEFAULT_GOAL_Q))
    executor = SingleThreadedExecutor()
    executor.add_node(monitor)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    try:
        nodes.start()
        deadline = time.monotonic() + 30.0
        while monitor.counts()['commands'] == 0 and time.monotonic() < deadline:
            dead = nodes.poll()
            if dead is not None:
                print(dead.describe(), file=sys.stderr)
                return 2
            time.sleep(0.1)
        if monitor.counts()['commands'] == 0:
            print('no command within 30 s; logs in ' + out, file=sys.stderr)
            return 2
        time.sleep(args.warmup)
        with monitor.lock:
            skip = len(monitor.image_wall)
        pids = {name: c.pid for name, c in nodes.children.items()}
        cpu0 = {name: cpu_seconds(pid) for name, pid in pids.items()}
        cpu0['monitor'] = cpu_seconds(os.getpid())
        t0 = time.monotonic()
        time.sleep(args.duration)
        span = time.monotonic() - t0
        cpu1 = {name: cpu_seconds(pid) for name, pid in pids.items()}
        cpu1['monitor'] = cpu_seconds(os.getpid())
        with monitor.lock:
            total = len(monitor.image_wall)
        stats = monitor.latency_stats(skip_first=skip)
        with monitor.lock:
            diagnostics = dict(monitor.diagnostics)
        # the last few images may still be in flight: do not count them as drops
        in_flight = 5
    finally:
        nodes.stop()
        executor.shutdown(timeout_sec=1.0)
        spin.join(timeout=2.0)
        monitor.destroy_node()
        rclpy.try_shutdown()
    measured = total - skip
    print(f'closed loop in real time at {args.rate:g} Hz, 256 x 256, noise {args.noise:g}, '
          f'method {args.method}, {span:.1f} s measured after {args.warmup:g} s warm-up')
    print('| stage | count | per second | dropped vs images |')
    print('|---|---|---|---|')
    print(f'| images seen | {measured} | {measured / span:.1f} | - |')
    for key in ('estimated', 'commanded'):
        n = stats.get(key, 0)
        print(f'| {key} | {n} | {n / span:.1f} | {max(0, measured - n - in_flight)} |')
    print()
    print('| latency image -> command (ms) | median | p99 | max |')
    print('|---|---|---|---|')
    print(f'| measured in one process | {stats.get("latency_ms_median", float("nan")):.2f} | '
          f'{stats.get("latency_ms_p99", float("nan")):.2f} | '
          f'{stats.get("latency_ms_max", float("nan")):.2f} |')
    print(f'| image -> estimate | {stats.get("image_to_estimate_ms_median", float("nan")):.2f}'
          f' | {stats.get("image_to_estimate_ms_p99", float("nan")):.2f} | |')
    print()
    print('| node | what its /diagnostics said last |')
    print('|---|---|')
    keys = ('message', 'frame rate achieved (Hz)', 'render time median (ms)', 'received',
            'published', 'time per frame median (ms)', 'time per frame p99 (ms)',
            'lockstep timeouts', 'status')
    for name, values in sorted(diagnostics.items()):
        said = '; '.join(f'{k}: {v}' for k, v in values.items()
                         if k in keys or k.startswith('no estimate'))
        print(f'| {name} | {said} |')
    print()
    print('| process | CPU (% of one core) |')
    print('|---|---|')
    for name in cpu1:
        print(f'| {name} | {100 * (cpu1[name] - cpu0[name]) / span:.0f} |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
