"""
Benchmark: median time of task pose + Jacobian (one call) for N = 4 ... 64 sections.

Usage:  source .venv/bin/activate && python src/bench_kinematics.py [--repeat 2000]

Prints a markdown table: N, median and p90 per call (us), the time per section (us),
and the ratio to N = 4, which should grow about linearly in N (the chain is walked
once forward; every joint's column is a cross product, no recomputation of the chain).
"""

import argparse
import sys
import time

import numpy as np

from trunk_kinematics import TrunkModel


def time_calls(fn, repeat: int) -> np.ndarray:
    """Return the wall time (s) of each of ``repeat`` calls of ``fn()``, (repeat,)."""
    samples = np.empty(repeat)
    for i in range(repeat):
        t0 = time.perf_counter()
        fn()
        samples[i] = time.perf_counter() - t0
    return samples


def main() -> int:
    parser = argparse.ArgumentParser(description='task pose + Jacobian timing')
    parser.add_argument('--repeat', type=int, default=2000)
    parser.add_argument('--sections', type=int, nargs='*', default=[4, 8, 16, 32, 64])
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    rows = []
    for n in args.sections:
        model = TrunkModel(np.full(n, 0.84 / n), max_bend=1.2)
        qs = [model.sample_q(rng, bend=0.6) for _ in range(64)]
        k = [0]

        def call(model=model, qs=qs, k=k):
            k[0] = (k[0] + 1) % len(qs)
            model.task_pose_and_jacobian(qs[k[0]])

        time_calls(call, 50)  # warm up
        s = time_calls(call, args.repeat) * 1e6
        rows.append((n, np.median(s), np.percentile(s, 90)))
    base = rows[0][1]
    print(f'task pose + Jacobian per call, median of {args.repeat} (python '
          f'{sys.version.split()[0]}, numpy {np.__version__})')
    print('| N | median (us) | p90 (us) | per section (us) | ratio to N=%d |' % rows[0][0])
    print('|---|---|---|---|---|')
    for n, med, p90 in rows:
        print(f'| {n} | {med:.1f} | {p90:.1f} | {med / n:.2f} | {med / base:.2f} |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
