"""
Benchmark: median time of one SetpointController.velocity() call, N = 4 and 16.

Usage:  source .venv/bin/activate && python src/bench_controller.py [--repeat 2000]

Cases per N (sections of 0.84 / N m, |kappa l| <= 0.6 rad): a regular random q; the
straight home pose (singular: filtered inverse and escape term); velocity and
curvature limits active; one and three obstacle spheres near the body (clearance
penalty over 5 backbone points per section). Prints a markdown table of median and
p90 per call (us).
"""

import argparse

import numpy as np

from trunk_controller import SetpointController
from trunk_kinematics import TrunkModel
from trunk_system.bench_kinematics import time_calls


def main() -> int:
    parser = argparse.ArgumentParser(description='SetpointController.velocity() timing')
    parser.add_argument('--repeat', type=int, default=2000)
    parser.add_argument('--sections', type=int, nargs='*', default=[4, 16])
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print('| N | case | median (us) | p90 (us) |')
    print('| --- | --- | --- | --- |')
    for n in args.sections:
        model = TrunkModel(np.full(n, 0.84 / n), max_bend=1.2)
        q = model.sample_q(rng, bend=0.6)
        p_d = model.task_pose(model.sample_q(rng, bend=0.6))
        points = model.backbone(q, 5)
        near = [(points[i] + np.array([0.0, 0.08, 0.0]), 0.04)
                for i in (points.shape[0] // 3, points.shape[0] // 2, -1)]
        plain = SetpointController(model, beta=1.0)
        limited = SetpointController(model, beta=1.0, velocity_limits=(0.05, 0.2),
                                     bend_margin=0.1)
        q_limit = q.copy()
        q_limit[1::2] = np.sign(q[1::2]) * 1.09 / model.section_lengths
        cases = [
            ('regular q', lambda: plain.velocity(q, p_d)),
            ('home (singular)', lambda: plain.velocity(np.zeros(model.n_joints), p_d)),
            ('limits active', lambda: limited.velocity(q_limit, p_d)),
            ('1 obstacle', lambda: plain.velocity(q, p_d, near[:1])),
            ('3 obstacles', lambda: plain.velocity(q, p_d, near)),
        ]
        for name, fn in cases:
            for _ in range(20):
                fn()
            s = time_calls(fn, args.repeat) * 1e6
            print(f'| {n} | {name} | {np.median(s):.0f} | {np.percentile(s, 90):.0f} |')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
