"""
The README's main-job command, run as a newcomer runs it: exit 0, a bag, plots, summary.

``src/run_demo`` from the repository root, with only an output folder, a domain of the
test's own and, to keep CI short, ``--no-images-in-bag`` (every other option at its
default: the default sequence of goals and the obstacle). It must exit 0 and leave a
rosbag2 bag (metadata.yaml + an .mcap file), the run report's PNG plots and a
summary.json that says every goal converged (final position error below 1 mm), and
that log ||e|| fell at the rate lambda = min(beta) on the first goal (slope / -lambda
in [0.8, 1.2]).

The clearance check can fail: the summary's model-only run of the same scenario
without the obstacle subtask must come within the controller's clearance margin (the
obstacle is in the way), while the live run, with the subtask, keeps at least the
margin. A live run with the subtask off (``MAIN_JOB_EXTRA_ARGS='--controller-param
subtask:=none'``, for checking that this test fails) comes within the margin too.
The controller's clearance margin and beta are read from the node itself, built
in-process with the default YAML's parameters (the YAML's value or the declared
default).

The bag holds the whole run: the ground truth of every frame from frame 0 (the
simulator starts paused until the recorder has subscribed), and at least as many
estimates as the estimator's last /diagnostics counted published.
"""

import glob
import json
import os
import shlex
import subprocess

from conftest import dds_domain, ROOT
import numpy as np
from trunk_controller.controller_node import ControllerNode
from trunk_kinematics import default_config_path, load_parameters, RobotConfig
from trunk_kinematics.testing import RosHarness
from trunk_sim.simulator_node import LOCKSTEP_START_NS
from trunk_system.monitor import SIM_MISSED
from trunk_system.report import load_run

TIMEOUT = 2100.0  # s; the bound of a stuck run (run_demo's wall limit + 5 min), not timing
PLOTS = ['error_norm.png', 'task_pose.png', 'joints.png', 'estimation_error.png',
         'backbone_3d.png', 'clearance.png']
PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'


def _controller_parameters(domain, names):
    """Return the controller node's effective parameters (default YAML over defaults)."""
    overrides = load_parameters(default_config_path(), node='trunk_controller')
    from rclpy.parameter import Parameter
    with RosHarness(domain) as ros:
        node = ros.add(ControllerNode(
            context=ros.context,
            parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()]))
        return {n: node.get_parameter(n).value for n in names}


def test_readme_main_job_exits_0_and_leaves_bag_plots_summary(tmp_path, measure):
    env = dds_domain('main job: README command')
    domain = int(env['ROS_DOMAIN_ID'])
    out = tmp_path / 'run'
    command = ['src/run_demo', '--out', str(out), '--domain-id', str(domain),
               '--no-images-in-bag'] + shlex.split(os.environ.get('MAIN_JOB_EXTRA_ARGS', ''))
    proc = subprocess.run(command, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, timeout=TIMEOUT)
    tail = '\n'.join(proc.stdout.splitlines()[-30:])
    assert proc.returncode == 0, tail

    bag = out / 'bag'
    assert (bag / 'metadata.yaml').is_file(), tail
    mcaps = glob.glob(str(bag / '*.mcap'))
    assert len(mcaps) == 1 and os.path.getsize(mcaps[0]) > 0, mcaps
    for name in PLOTS:
        path = out / name
        assert path.is_file(), name
        with open(path, 'rb') as f:
            head = f.read(len(PNG_SIGNATURE))
        assert head == PNG_SIGNATURE and path.stat().st_size > 1000, name

    with open(out / 'summary.json', encoding='utf-8') as f:
        summary = json.load(f)
    run = load_run(str(bag), RobotConfig.from_yaml(default_config_path()).model()
                   .joint_names())
    frames = np.round((run.t_true - run.t_true[0]) * summary['frame_rate_set_hz']).astype(int)
    assert run.t_true[0] == LOCKSTEP_START_NS * 1e-9, run.t_true[:5]
    assert np.array_equal(frames, np.arange(len(frames))), 'frames missing from the bag'
    published = summary['frames_by_stage']['estimator estimates published']
    assert len(run.t_est) >= published, (len(run.t_est), published)
    # the summary counts what the bag holds (not what run_demo's own monitor took in
    # time), and leaves out real time's row of missed periods
    row = next(line for line in proc.stdout.splitlines()
               if 'frames / estimates / commands' in line)
    assert row.split()[-5::2] == [str(len(a)) for a in (run.t_true, run.t_est, run.t_cmd)], row
    assert SIM_MISSED not in summary['frames_by_stage'], summary['frames_by_stage']
    without = summary['model_only']['without_subtask']
    for key in ('time_to_converge_s', 'final_position_error_mm', 'min_clearance_m',
                'log_error_slope_over_minus_lambda', 'wall_time_s',
                'frames_without_estimate'):
        measure(key, summary.get(key))
    measure('model_only_clearance_without_subtask_m', without['min_clearance_m'])
    params = _controller_parameters(domain, ['clearance_margin', 'beta'])
    lam = float(np.min(params['beta']))
    margin = params['clearance_margin']
    goals = summary['goals']
    assert len(goals) >= 3, summary['why']
    assert summary['converged'] is True and summary['all_goals_converged'] is True, \
        summary['why']
    assert all(g['converged'] and g['final_position_error_mm'] < 1.0 for g in goals), goals
    assert summary['final_position_error_mm'] < 1.0
    # the obstacle matters: without the subtask the body comes within the margin ...
    assert without['subtask'] == 'none'
    assert without['min_clearance_m'] < margin, without
    # ... and the live run, with it, keeps the margin (fails with subtask:=none)
    assert summary['min_clearance_m'] >= margin, (summary['min_clearance_m'], margin)
    assert summary['lambda'] == lam
    assert 0.8 <= summary['log_error_slope_over_minus_lambda'] <= 1.2
