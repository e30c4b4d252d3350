"""
The main job in real time at a modest rate: a goal across the workspace converges.

``src/run_demo --mode realtime --rate 30`` from the repository root, on the default
camera set, with the goal of the workspace loop test (the tip 0.38 m from home's) and
no obstacle, images left out of the bag to keep CI short. The simulator runs on the
wall clock: nothing waits for the estimator, frames the estimator cannot take are
dropped, and the estimator's cold starts run beside the tracking. The run must exit 0
with the goal converged (final tip error below 1 mm), and its summary must account for
the frames at each stage: what the simulator published, what the estimator received,
dropped, estimated and published, and what the controller answered, each stage no
more than the one before it. No timing is asserted: the share of frames estimated on a
loaded machine is a figure (``src/bench_loop.py``), not a test.

The rate is one that a slow 2-core machine carries with a CPU-bound process beside
the tests. On the slowest machine seen here (2026-12-17: 3.5 times the render time of
2026-12-15 for the same code) the simulator rendered each camera's frame in about
2.3 ms, four per frame set, and the estimator took 13 ms per frame set in the node
(bench_loop at 30 Hz), so 100 Hz asked for more than the two cores. Starved, the
estimates arrived older than the controller's input_timeout and were refused, the
robot stood still and the controller reported GOAL_UNREACHABLE (safe, but no test of
convergence). bench_loop found 30 Hz the highest rate held at 99 % on that machine.

The main job at 30 Hz uses about the two cores (the recorder and the monitor beside
the loop), so a starved run still converges, but slower: estimates older than
input_timeout are refused and the robot waits for a fresh one. On that machine, with
a CPU-bound process beside it, this test's goal converged in 5.3 s and in 21.9 s of
loop time, and CI's run of cbde45f was at 69 mm and closing when a 20 s bound stopped
it. DURATION is the bound of a goal that does not converge, not a timing requirement.
"""

import json
import subprocess

from conftest import dds_domain, ROOT
import pytest
from trunk_kinematics import RobotConfig
from trunk_system.bench_link import GOAL_Q
from trunk_system.monitor import SIM_TIMEOUTS

RATE = 30.0
DURATION = 60.0  # s of loop time for the goal
TIMEOUT = 600.0  # s; the bound of a stuck run, not a timing assertion


@pytest.fixture(scope='module')
def run(tmp_path_factory):
    env = dds_domain('realtime main job')
    out = tmp_path_factory.mktemp('realtime') / 'run'
    command = ['src/run_demo', '--mode', 'realtime', '--rate', str(RATE), '--out', str(out),
               '--domain-id', env['ROS_DOMAIN_ID'], '--no-images-in-bag', '--no-obstacles',
               '--goal-q', *map(str, GOAL_Q), '--duration', str(DURATION)]
    proc = subprocess.run(command, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, timeout=TIMEOUT)
    with open(out / 'summary.json', encoding='utf-8') as f:
        summary = json.load(f)
    return proc, summary


def test_realtime_main_job_converges(run):
    proc, summary = run
    tail = '\n'.join(proc.stdout.splitlines()[-40:])
    assert proc.returncode == 0, tail
    assert summary['mode'] == 'realtime' and summary['frame_rate_set_hz'] == RATE
    assert summary['all_goals_converged'] is True, summary['why']
    assert len(summary['goals']) == 1
    assert summary['final_position_error_mm'] < 1.0, summary['final_position_error_mm']
    assert 'frame rate achieved' in proc.stdout and 'estimator images dropped' in proc.stdout


def test_realtime_summary_accounts_for_every_stage(run):
    stages = run[1]['frames_by_stage']
    cameras = len(RobotConfig.from_yaml().cameras)
    # each node's counts are from its last /diagnostics, which the main job asks for
    # every 0.05 s or faster: a later stage may have counted up to this many frame sets
    # that the stage before it had not reported yet
    slack = 0.2 * RATE
    published = stages['simulator frame sets published']
    received = stages['estimator images received']
    dropped = stages['estimator images dropped (replaced before use)']
    estimated = stages['estimator frame sets estimated']
    estimates = stages['estimator estimates published']
    answered = stages['controller commands answering estimates']
    assert published > RATE, stages            # the loop ran for more than a second
    assert stages['simulator frames missed (behind the set rate)'] >= 0, stages
    assert SIM_TIMEOUTS not in stages, stages    # lockstep's row
    assert 0 < received <= cameras * (published + slack), stages
    assert 0 <= dropped <= received, stages
    # every frame set the worker took was estimated, from images received and kept
    assert 0 < estimated <= received - dropped, stages
    assert 0 < estimates <= estimated, stages
    assert 0 < stages['controller estimates received'] <= estimates + slack, stages
    assert 0 < answered <= stages['controller estimates received'], stages
