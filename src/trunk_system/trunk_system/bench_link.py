"""
Benchmark: the closed loop in real time with vision and control on two "hosts".

Usage (after `source src/bootstrap.sh`; the veth case needs root and iproute2)::

    python src/bench_link.py [--rate 955] [--duration 10] [--warmup 3]
                             [--cases one-host-shm one-host-udp veth-udp]

Each case runs the simulator (real-time clock at --rate, 256 x 256), the shape
estimator and the controller, and a monitor (trunk_system.watch) beside the simulator
that sees every image, estimate and command arrive on one clock:

- ``one-host-shm``: every process on this host, the shared-memory profile (the
  workspace's default);
- ``one-host-udp``: the same over the UDP-only profile (what the link case uses), all
  in one network namespace: rmw_fastrtps replaces a profile's transports (shared
  memory again) under ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, so UDP needs SUBNET,
  and the namespace keeps that discovery away from other processes of the host;
- ``veth-udp``: simulator, estimator and monitor in one network namespace, the
  controller in another, joined by a veth pair (trunk_tools.netns), UDP only: the
  estimates and the commands cross the link, the images stay by the estimator.

It prints one table: images seen per second, estimates and commands in the measured
window and the drops at each stage, the latency from an image's arrival to the arrival
of the command answering it (median, p99) and the bytes that crossed the link.
Figures only; no asserts.
"""

import argparse
import json
import os
import random
import sys
from typing import Dict, List, Optional

from trunk_kinematics import default_config_path
from trunk_system.nodesets import build
from trunk_system.workspace import workspace_root
from trunk_tools.launch import NodeSet
from trunk_tools.netns import unavailable_reason, VethLink

# The default four cameras, and a goal across the workspace they follow the whole way
# (the workspace loop test's: the tip 0.38 m from home's).
PARAMS_FILE = default_config_path()
GOAL_Q = [0.343, 1.075, -2.741, -0.661, 2.059, 2.353, 0.827, 2.184]
CASES = ('one-host-shm', 'one-host-udp', 'veth-udp')
IN_FLIGHT = 5   # the last images of the window may still be in flight: not drops


def watch_command(out: str, params: str, warmup: float, duration: float,
                  wall_limit: float) -> List[str]:
    """Return the command of the monitor child (images watched, latency window)."""
    return [sys.executable, '-m', 'trunk_system.watch', '--out', out, '--params', params,
            '--goal-q', *map(str, GOAL_Q), '--warmup', str(warmup),
            '--duration', str(duration), '--wall-limit', str(wall_limit)]


def run_case(case: str, args, out: str, domain: int) -> Dict[str, object]:
    """Run one case; return the monitor's result plus the bytes over the link."""
    link: Optional[VethLink] = None
    transport = 'shm' if case == 'one-host-shm' else 'udp'
    discovery = 'LOCALHOST' if case == 'one-host-shm' else 'SUBNET'
    if case != 'one-host-shm':
        link = VethLink(f'trkb{os.getpid() % 100000}').create()
    try:
        vision = link.prefix('a') if link else []
        control = link.prefix('b' if case == 'veth-udp' else 'a') if link else []
        nodes = NodeSet(os.path.join(out, case), domain_id=domain, localhost=False,
                        transport=transport)
        result_path = os.path.join(out, case, 'watch.json')
        watch = nodes.add('watch', watch_command(result_path, PARAMS_FILE, args.warmup,
                                                 args.duration, args.duration + 90.0),
                          env={'ROS_AUTOMATIC_DISCOVERY_RANGE': discovery}, prefix=vision,
                          required=False)
        camera = {'simulator': {'frame_rate': args.rate, 'pixel_noise': args.noise}}
        build('vision-host', PARAMS_FILE, {}, '', sim=True, node_parameters=camera,
              discovery_range=discovery, prefix=vision, nodes=nodes)
        build('control-host', PARAMS_FILE, {}, '', discovery_range=discovery,
              prefix=control, nodes=nodes)
        rx0 = {s: link.rx_bytes(s) for s in ('a', 'b')} if link else {}
        with nodes:
            dead = nodes.wait(timeout=args.duration + 120.0, until=lambda: not watch.running)
            rx1 = {s: link.rx_bytes(s) for s in ('a', 'b')} if link else {}
        if dead is not None:
            raise RuntimeError(f'{case}: {dead.describe()}')
        if watch.returncode != 0 or not os.path.exists(result_path):
            raise RuntimeError(f'{case}: the monitor ended with {watch.returncode} '
                               f'(logs in {os.path.join(out, case)})')
        with open(result_path, encoding='utf-8') as f:
            result = json.load(f)
        result['link_bytes'] = sum(rx1[s] - rx0[s] for s in rx1) if link else None
        return result
    finally:
        if link is not None:
            link.delete()


def _row(case: str, r: Dict[str, object], rate: float) -> str:
    lat = r['latency']
    span = r['span_s']
    images = lat['images']
    est, cmd = lat.get('estimated', 0), lat.get('commanded', 0)
    nan = float('nan')
    link = r.get('link_bytes')
    # the link bytes count the whole run (start-up included): per second of the run
    link_text = '-' if link is None else f'{link / 1e6:.1f}'
    return (f'| {case} | {images / span:.1f} | {rate - images / span:.1f} | {est} | '
            f'{max(0, images - est - IN_FLIGHT)} | {cmd} | {max(0, est - cmd - IN_FLIGHT)} | '
            f'{lat.get("latency_ms_median", nan):.2f} | {lat.get("latency_ms_p99", nan):.2f} | '
            f'{lat.get("image_to_estimate_ms_median", nan):.2f} | {link_text} |')


def main(argv=None) -> int:
    """Run the cases and print the table."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--rate', type=float, default=955.0, help='camera frame rate (Hz)')
    p.add_argument('--duration', type=float, default=10.0, help='measured seconds per case')
    p.add_argument('--warmup', type=float, default=3.0, help='seconds before measuring')
    p.add_argument('--noise', type=float, default=1.0, help='pixel noise (grey levels)')
    p.add_argument('--cases', nargs='+', choices=CASES, default=list(CASES))
    p.add_argument('--out', default=None, help='folder for the logs')
    args = p.parse_args(argv)
    if set(args.cases) - {'one-host-shm'}:
        reason = unavailable_reason()
        if reason is not None:
            print(f'cannot run the namespace cases: {reason}', file=sys.stderr)
            return 2
    out = args.out or os.path.join(workspace_root(), 'log', 'bench_link')
    results = {}
    for case in args.cases:
        try:
            results[case] = run_case(case, args, out, random.randint(1, 100))
        except (RuntimeError, OSError) as err:
            print(f'{err}', file=sys.stderr)
            return 2
        if not results[case].get('finished'):
            print(f'{case}: no command within the time limit; logs in {out}/{case}',
                  file=sys.stderr)
            return 2
    print(f'closed loop in real time at {args.rate:g} Hz, 256 x 256 mono8, noise '
          f'{args.noise:g}, {os.path.basename(PARAMS_FILE)}; each case {args.duration:g} s '
          f'measured after {args.warmup:g} s warm-up; the monitor sits by the simulator')
    print('| case | images/s seen | short of the rate | estimated | images without '
          'estimate | commanded | estimates without command | latency image -> command '
          'median (ms) | p99 (ms) | image -> estimate median (ms) | bytes over the link '
          '(MB, whole run) |')
    print('|---|---|---|---|---|---|---|---|---|---|---|')
    for case, r in results.items():
        print(_row(case, r, args.rate))
    return 0


if __name__ == '__main__':
    sys.exit(main())
