"""
Evaluate the setpoint controller on the model alone (q integrated from qdot, RK4).

Usage:  source .venv/bin/activate && python src/eval_controller.py [--goals 200]
        [--dt 0.25] [--seed 0]

Prints, in units of 1/lambda (lambda = min beta):
1. random starts -> random reachable goals: rate of runs with ||e|| <= 1e-6 ||e(0)||
   and the median time to get there (the ideal law needs ln(1e6) = 13.8);
2. the straight home pose (singular) -> random reachable goals: the same for this
   controller beside the bare pseudoinverse -J^+ beta e on the same goals;
3. the envelope ||e(t)|| <= ||e(0)|| exp(-lambda t): the largest ratio seen on runs
   that stay away from singularities (fine step);
4. the obstacle scenario (a sphere beside the body's path): minimum clearance over
   the run with and without the obstacle subtask, and the final error.
Goals are task poses of model.sample_q(rng, bend=workspace_bend) (the shared YAML).
"""

import argparse
import time

import numpy as np

from trunk_controller import ControllerStatus, SetpointController
from trunk_controller.simulation import (bare_pseudoinverse_law, obstacle_scenario,
                                         simulate)
from trunk_kinematics import RobotConfig

RATIO = 1e-6


def _summary(times: np.ndarray, lam: float) -> str:
    ok = np.isfinite(times)
    if not ok.any():
        return f'{ok.mean() * 100:6.1f} % | - | - | -'
    t = times[ok] * lam
    return (f'{ok.mean() * 100:6.1f} % | {np.median(t):6.2f} | '
            f'{np.percentile(t, 90):6.2f} | {t.max():6.2f}')


def main() -> int:
    parser = argparse.ArgumentParser(description='setpoint controller evaluation')
    parser.add_argument('--goals', type=int, default=200)
    parser.add_argument('--dt', type=float, default=0.25, help='RK4 step (1/lambda)')
    parser.add_argument('--t-end', type=float, default=40.0, help='run length (1/lambda)')
    parser.add_argument('--seed', type=int, default=0)
    args = parser.parse_args()
    cfg = RobotConfig.from_yaml()
    model = cfg.model()
    beta = 1.0
    controller = SetpointController(model, beta=beta, body_radius=cfg.body_radius)
    lam = controller.lam
    dt, t_end = args.dt / lam, args.t_end / lam
    rng = np.random.default_rng(args.seed)
    bend = cfg.workspace_bend
    print(f'# trunk_controller evaluation: N = {model.n_sections}, workspace |kappa l| <= '
          f'{bend} rad, beta = {beta}, RK4 dt = {args.dt}/lambda, '
          f'converged: ||e|| <= {RATIO:g} ||e(0)||\n')

    t0 = time.perf_counter()
    starts, goals_r = [], []
    for _ in range(args.goals):
        starts.append(model.sample_q(rng, bend=bend))
        goals_r.append(model.task_pose(model.sample_q(rng, bend=bend)))
    random_times = np.array([simulate(controller, q0, p_d, dt, t_end, stop_ratio=RATIO)
                             .converged_at for q0, p_d in zip(starts, goals_r)])
    goals_h = [model.task_pose(model.sample_q(rng, bend=bend)) for _ in range(args.goals)]
    home = np.zeros(model.n_joints)
    home_times = np.array([simulate(controller, home, p_d, dt, t_end, stop_ratio=RATIO)
                           .converged_at for p_d in goals_h])
    bare_times = []
    bare_blowups = 0
    for p_d in goals_h:
        run = simulate(controller, home, p_d, dt, t_end, stop_ratio=RATIO,
                       law=bare_pseudoinverse_law(model, beta, p_d))
        bare_times.append(run.converged_at)
        bare_blowups += int(not np.all(np.isfinite(run.q)) or np.abs(run.qdot).max() > 1e3)
    bare_times = np.array(bare_times)
    print('| runs (count) | converged | median t (1/lambda) | p90 | max |')
    print('| --- | --- | --- | --- | --- |')
    print(f'| random start -> random goal ({args.goals}), this controller | '
          f'{_summary(random_times, lam)} |')
    print(f'| home -> random goal ({args.goals}), this controller | '
          f'{_summary(home_times, lam)} |')
    print(f'| home -> same goals, bare pseudoinverse | {_summary(bare_times, lam)} |')
    print(f'\nbare pseudoinverse from home: {bare_blowups} of {args.goals} runs commanded '
          f'|qdot| > 1e3 or diverged; ideal law: ln(1e6) = {np.log(1e6):.2f} / lambda')

    # envelope on runs away from singularities, fine step
    worst, runs = 0.0, 0
    while runs < 20:
        q0 = model.sample_q(rng, bend=bend)
        p_d = model.task_pose(q0 + rng.normal(scale=0.15, size=q0.size))
        run = simulate(controller, q0, p_d, 0.02 / lam, 3.0 / lam)
        if any(s is ControllerStatus.NEAR_SINGULARITY for s in run.status):
            continue
        runs += 1
        worst = max(worst, float(np.max(run.error_norm
                                        / (run.error_norm[0] * np.exp(-lam * run.t)))))
    print(f'\nenvelope, {runs} regular runs, RK4 dt = 0.02/lambda, t <= 3/lambda: '
          f'max ||e(t)|| / (||e(0)|| exp(-lambda t)) = {worst:.6f}')

    margin = 0.02
    q0, p_d, obstacles = obstacle_scenario(model, cfg.body_radius)
    centre, radius = obstacles[0]
    print(f'\nobstacle scenario: sphere r = {radius} m at '
          f'{np.array2string(centre, precision=3)}, body radius {cfg.body_radius} m, '
          f'clearance margin {margin} m, RK4 dt = 0.1/lambda, 20/lambda')
    print('| subtask | min clearance (m) | final ||e|| / ||e(0)|| |')
    print('| --- | --- | --- |')
    for mode in ('none', 'obstacles'):
        c = SetpointController(model, beta=beta, subtask=mode, body_radius=cfg.body_radius,
                               clearance_margin=margin)
        run = simulate(c, q0, p_d, 0.1 / lam, 20.0 / lam, obstacles=obstacles)
        print(f'| {mode} | {run.min_clearance.min():.4f} | '
              f'{run.error_norm[-1] / run.error_norm[0]:.2e} |')
    print(f'\n({time.perf_counter() - t0:.1f} s)')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
