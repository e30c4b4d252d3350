"""The main job's goal sequence: the sequencer's decisions, the model-only scenario, per goal."""
import math

import numpy as np
import pytest
from trunk_kinematics import RobotConfig
from trunk_system.demo import DEFAULT_GOALS_Q, DEFAULT_OBSTACLE
from trunk_system.monitor import GoalOutcome, GoalSequencer
from trunk_system.report import analyse_goals, frames_without_estimate, goal_windows, RunData
from trunk_system.scenario import make_controller, run_goal, subtask_comparison

GOALS = [np.full(5, 1.0), np.full(5, 2.0), np.full(5, 3.0)]


def test_sequencer_moves_on_when_converged_and_at_the_time_limit():
    seq = GoalSequencer(GOALS, goal_time=5.0, hold=0.2)
    np.testing.assert_array_equal(seq.start(t=1.0, wall=0.0), GOALS[0])
    assert seq.update(1.1, 0.1, [], 1.1, 0.1) is None           # not held long enough
    nxt = seq.update(1.3, 0.2, [], 1.3, 0.2)                      # held 0.2 s: next goal
    np.testing.assert_array_equal(nxt, GOALS[1])
    assert seq.records[0].outcome is GoalOutcome.CONVERGED and seq.records[0].end == 1.3
    # goal 1 never converges: its time limit (5 s from 1.3) moves on to goal 2
    assert seq.update(6.2, None, [], 6.2, 1.0) is None
    np.testing.assert_array_equal(seq.update(6.3, None, [], 6.3, 1.1), GOALS[2])
    assert seq.records[1].outcome is GoalOutcome.TIME_LIMIT
    assert seq.update(6.6, 0.25, [], 6.6, 1.2) is None and seq.finished
    assert [r.outcome for r in seq.records] == [
        GoalOutcome.CONVERGED, GoalOutcome.TIME_LIMIT, GoalOutcome.CONVERGED]
    assert not seq.all_converged() and seq.stop_reason() is None


def test_sequencer_stops_on_goal_unreachable_of_the_current_goal_only():
    seq = GoalSequencer(GOALS, goal_time=50.0, hold=0.2)
    seq.start(t=10.0, wall=0.0)
    # a report stamped before the goal started is of an earlier goal: ignored
    assert seq.update(10.5, None, [(9.9, 'GOAL_UNREACHABLE')], 10.5, 0.5) is None
    assert not seq.finished
    # within tolerance, an UNREACHABLE (a plateau at the tolerance) does not stop it
    assert seq.update(10.6, 0.05, [(10.55, 'GOAL_UNREACHABLE')], 10.6, 0.6) is None
    assert not seq.finished
    assert seq.update(10.7, None, [(10.65, 'GOAL_UNREACHABLE')], 10.7, 0.7) is None
    assert seq.finished and seq.stop_reason() is GoalOutcome.UNREACHABLE
    assert len(seq.records) == 1 and not seq.all_converged()


def test_sequencer_stops_when_the_robot_is_lost_longer_than_the_bound():
    seq = GoalSequencer(GOALS, goal_time=50.0, hold=0.2, stale_limit=2.0, stale_wall=20.0)
    seq.start(t=0.0, wall=0.0)
    seq.update(1.0, None, [(1.0, 'CONVERGING')], 1.0, 1.0)
    seq.update(1.5, None, [(1.5, 'HALTED_STALE_INPUT')], 1.0, 1.5)
    assert seq.update(3.4, None, [(3.4, 'HALTED_STALE_INPUT')], 1.0, 3.4) is None
    assert not seq.finished                                       # 1.9 s since stale
    seq.update(3.6, None, [], 1.0, 3.6)
    assert seq.finished and seq.stop_reason() is GoalOutcome.ROBOT_LOST
    # estimates that come back clear the stale watch
    seq = GoalSequencer(GOALS, goal_time=50.0, hold=0.2, stale_limit=2.0)
    seq.start(t=0.0, wall=0.0)
    seq.update(1.0, None, [(1.0, 'HALTED_STALE_INPUT')], None, 1.0)
    seq.update(2.0, None, [(2.0, 'CONVERGING')], 2.0, 2.0)
    seq.update(4.0, None, [], 4.0, 4.0)
    assert not seq.finished
    # in lockstep the loop clock crawls when nothing answers: the wall bound stops it
    seq = GoalSequencer(GOALS, goal_time=50.0, hold=0.2, stale_limit=2.0, stale_wall=20.0)
    seq.start(t=0.0, wall=0.0)
    seq.update(0.1, None, [(0.1, 'HALTED_STALE_INPUT')], None, 1.0)
    seq.update(0.2, None, [], None, 21.5)
    assert seq.stop_reason() is GoalOutcome.ROBOT_LOST
    # before the first estimate (the estimator starting) the loop clock's bound waits;
    # a real-time clock runs on meanwhile, and only the wall bound ends the wait
    seq = GoalSequencer(GOALS, goal_time=50.0, hold=0.2, stale_limit=2.0, stale_wall=20.0)
    seq.start(t=0.0, wall=0.0)
    seq.update(0.1, None, [(0.1, 'HALTED_STALE_INPUT')], None, 0.1)
    seq.update(5.0, None, [(5.0, 'HALTED_STALE_INPUT')], None, 5.0)
    assert not seq.finished
    seq.update(6.0, None, [(6.0, 'CONVERGING')], 6.0, 6.0)
    seq.update(7.0, None, [(7.0, 'HALTED_STALE_INPUT')], 6.0, 7.0)
    seq.update(9.1, None, [], 6.0, 9.1)              # 2.1 s since it reported stale input
    assert seq.stop_reason() is GoalOutcome.ROBOT_LOST


@pytest.fixture(scope='module')
def config():
    return RobotConfig.from_yaml()


def test_default_goals_are_far_apart_and_of_moderate_bend(config):
    model = config.model()
    qs = np.array(DEFAULT_GOALS_Q)
    assert len(qs) >= 3
    assert np.abs(qs[:, 1::2] * model.section_lengths).max() <= 0.5
    tips = np.array([model.task_pose(q)[:3] for q in np.vstack([np.zeros(8), qs])])
    assert np.linalg.norm(np.diff(tips, axis=0), axis=1).min() >= 0.25


def test_default_obstacle_matters_on_the_model(config):
    """Without the subtask the body comes within the margin; with it it stays out."""
    model = config.model()
    goals = [model.task_pose(np.asarray(q)) for q in DEFAULT_GOALS_Q]
    obstacles = [(DEFAULT_OBSTACLE[:3], DEFAULT_OBSTACLE[3])]
    cmp = subtask_comparison(None, goals, obstacles, time_limit=10.0)
    margin = make_controller(None).clearance_margin
    assert cmp['with_subtask']['subtask'] == 'obstacles'
    assert cmp['without_subtask']['subtask'] == 'none'
    assert cmp['without_subtask']['min_clearance_m'] < margin
    assert cmp['with_subtask']['min_clearance_m'] >= margin
    assert cmp['with_subtask']['goals_converged'] == len(goals)


def test_model_goal_run_reports_unreachable(config):
    """A goal beyond the trunk's reach ends GOAL_UNREACHABLE, not at the time limit."""
    controller = make_controller(None)
    far = np.array([0.0, 0.0, 2.0, 0.0, 0.0])        # twice the robot's length up
    run = run_goal(controller, np.zeros(8) + [0, 0.5, 0, 0, 0, 0, 0, 0], far, (), 30.0)
    assert run.outcome.name == 'UNREACHABLE'
    assert run.final_position_error > 1.0


def _run(t_true, q_true, t_est, q_est, goals, obstacles=()):
    n = q_true.shape[1]
    return RunData(t_est=np.asarray(t_est, float), q_est=np.asarray(q_est, float).reshape(-1, n),
                   t_true=np.asarray(t_true, float), q_true=q_true, t_cmd=np.zeros(0),
                   qdot_cmd=np.zeros((0, n)), goals=goals, obstacles=list(obstacles),
                   image_count=len(t_true))


def test_per_goal_figures_from_a_synthetic_run(config):
    model = config.model()
    q_a = np.array(DEFAULT_GOALS_Q[0])
    q_b = np.array(DEFAULT_GOALS_Q[1])
    t = np.arange(0.0, 2.0, 0.1)
    # 0.0-0.9 s at q_a (goal 0 = q_a's pose), then 1.0-1.9 s at q_b (goal 1 = q_b's)
    q_true = np.array([q_a if ti < 0.95 else q_b for ti in t])
    goals = [(0.0, model.task_pose(q_a)), (1.0, model.task_pose(q_b))]
    # estimates: none at 0.3 and 1.5 s; 1 mm off along x elsewhere is not modelled
    keep = [k for k in range(len(t)) if k not in (3, 15)]
    run = _run(t, q_true, t[keep], q_true[keep], goals)
    windows = goal_windows(run)
    assert [(w['start'], w['end']) for w in windows] == [(0.0, 1.0), (1.0, t[-1])]
    rows = analyse_goals(run, config, windows, lam=2.0, hold=0.2)
    assert [r['converged'] for r in rows] == [True, True]
    assert rows[0]['time_to_converge_s'] == 0.0
    assert rows[0]['time_to_converge_over_lambda'] == 0.0
    assert rows[0]['final_position_error_mm'] == pytest.approx(0.0, abs=1e-9)
    assert rows[0]['estimation_tip_error_mm_median'] == pytest.approx(0.0, abs=1e-9)
    assert [r['frames_without_estimate'] for r in rows] == [1, 1]
    assert frames_without_estimate(run) == 2
    # goal 1 judged against goal 0's pose never converges
    wrong = [dict(windows[1], p_d=windows[0]['p_d'])]
    row = analyse_goals(run, config, wrong, lam=2.0)[0]
    assert not row['converged'] and row['time_to_converge_s'] is None
    assert row['final_position_error_mm'] > 100.0
    assert math.isfinite(row['final_direction_error_deg'])
