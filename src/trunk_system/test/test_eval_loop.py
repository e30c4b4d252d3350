"""The in-process lockstep loop of eval_loop: the vision pipeline and one goal from home."""
import math

import numpy as np
import pytest
from trunk_kinematics import RobotConfig
from trunk_system.eval_loop import draw_goals, ExactCorners, run_goal, table
from trunk_system.report import clearance
from trunk_system.scenario import make_controller
from trunk_vision.pipeline import VisionPipeline


@pytest.fixture(scope='module')
def config():
    return RobotConfig.from_yaml()


def test_goals_keep_room_from_the_obstacle(config):
    model = config.model()
    obstacle = [(np.array([0.0, 0.08, 0.5]), 0.04)]
    goals = draw_goals(config, np.random.default_rng(3), 20, obstacle, 0.03)
    assert goals.shape == (20, 5)
    # each goal is the tip pose of some shape: redo the draws to get the shapes back
    rng = np.random.default_rng(3)
    kept = []
    while len(kept) < 20:
        q = model.sample_q(rng, bend=config.workspace_bend)
        if clearance(model, q, obstacle, config.body_radius) >= 0.03:
            kept.append(q)
    np.testing.assert_allclose(goals, [model.task_pose(q) for q in kept])


def test_one_goal_from_home_converges_on_exact_corners(config):
    model = config.model()
    controller = make_controller(None)
    pipeline = VisionPipeline.from_config(config)
    q_goal = model.sample_q(np.random.default_rng(12), bend=config.workspace_bend)
    p_d = model.task_pose(q_goal)
    result = run_goal(config, controller, pipeline, ExactCorners(pipeline), p_d, [],
                      rate=60.0, time_limit=10.0)
    assert result.converged
    assert result.final_position_error <= 1e-3
    assert result.final_direction_error <= math.radians(0.5)
    # the first frame is the cold start's; every later one has an estimate
    assert result.frames_without_estimate == 1
    assert result.estimation_errors.max() < 1e-6          # exact corners
    assert 0.0 < result.time_to_converge < 10.0
    lines = table([result], controller.lam, controller.clearance_margin)
    assert any('converged: 1 / 1 = 100.0 %' in line for line in lines)
