"""The run report's arithmetic: clearance, the goal in force, the batched task error."""
import math

import numpy as np
import pytest
from trunk_controller.controller import task_error
from trunk_kinematics import RobotConfig
from trunk_system.report import clearance, goal_at


@pytest.fixture(scope='module')
def model():
    return RobotConfig.from_yaml().model()


def test_clearance_of_the_straight_pose(model):
    q = np.zeros(len(model.joint_names()))
    # straight: the backbone runs up the z axis from the base (0, 0, 0)
    beside_base = (np.array([0.1, 0.0, 0.0]), 0.02)
    assert clearance(model, q, [beside_base], 0.01) == pytest.approx(0.07, abs=1e-12)
    above_tip = (np.array([0.0, 0.0, model.total_length + 0.05]), 0.01)
    assert clearance(model, q, [beside_base, above_tip], 0.01) == pytest.approx(0.03, abs=1e-12)
    assert clearance(model, q, [], 0.01) == math.inf


def test_goal_in_force():
    goals = [(1.0, np.arange(5.0)), (2.0, np.arange(5.0) + 10)]
    got = goal_at(goals, np.array([0.5, 1.5, 2.0, 2.5]))
    np.testing.assert_array_equal(got[:, 0], [0.0, 0.0, 10.0, 10.0])
    assert np.isnan(goal_at([], np.array([1.0]))).all()


def test_task_error_over_a_batch_wraps_each_row():
    p = np.array([[0.1, 0.0, 0.5, 3.1, 0.0], [0.0, 0.2, 0.5, 0.0, -3.1]])
    p_d = np.array([0.0, 0.0, 0.5, -3.1, 3.1])
    e = task_error(p, p_d)
    assert e.shape == (2, 5)
    np.testing.assert_allclose(e[0], [0.1, 0.0, 0.0, 6.2 - 2 * math.pi, -3.1])
    np.testing.assert_allclose(e[1], [0.0, 0.2, 0.0, 3.1, 2 * math.pi - 6.2])
