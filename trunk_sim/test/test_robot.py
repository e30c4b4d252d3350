"""TrunkRobot: exact integration, clipping with a status, lag, noise, seeding."""

import numpy as np
from numpy.testing import assert_allclose, assert_array_equal
import pytest
from trunk_kinematics import RobotConfig
from trunk_sim import Clip, TrunkRobot


@pytest.fixture(scope='module')
def model():
    return RobotConfig.from_yaml().model()


def test_constant_command_integrates_exactly(model):
    q0 = model.sample_q(np.random.default_rng(0), bend=0.3)
    robot = TrunkRobot(model, q0)
    qdot = np.linspace(-0.5, 0.5, model.n_joints)
    dt = 1.0 / 955.0
    for _ in range(100):
        result = robot.step(qdot, dt)
        assert result.status is Clip.NONE
        assert_allclose(result.qdot, qdot, rtol=0, atol=1e-9)
    assert_allclose(robot.q, q0 + 100 * dt * qdot, rtol=0, atol=1e-12)


def test_velocity_limit_clips_and_reports(model):
    robot = TrunkRobot(model, max_joint_velocity=0.2)
    qdot = np.zeros(model.n_joints)
    qdot[0], qdot[3] = 1.0, -0.5
    result = robot.step(qdot, 0.01)
    assert result.status == Clip.VELOCITY
    expected = np.zeros(model.n_joints)
    expected[0], expected[3] = 0.2, -0.2
    assert_allclose(result.qdot, expected, atol=1e-12)
    assert_allclose(robot.q, 0.01 * expected, atol=1e-15)


def test_curvature_limit_stops_the_section(model):
    robot = TrunkRobot(model)
    qdot = np.zeros(model.n_joints)
    qdot[1] = 10.0                                     # kappa1 towards its limit
    kmax = model.kappa_limits[0]
    statuses = [robot.step(qdot, 0.01).status for _ in range(200)]
    assert statuses[0] is Clip.NONE and statuses[-1] is Clip.CURVATURE
    assert robot.q[1] == pytest.approx(kmax, abs=1e-12)
    assert model.within_limits(robot.q)
    robot2 = TrunkRobot(model, robot.q, max_joint_velocity=1.0)
    both = robot2.step(qdot, 0.01)
    assert both.status == Clip.VELOCITY | Clip.CURVATURE
    assert both.qdot[1] == 0.0


def test_first_order_lag(model):
    tau = 0.05
    robot = TrunkRobot(model, time_constant=tau)
    qdot = np.full(model.n_joints, 0.1)
    dt = 0.001
    for _ in range(50):
        robot.step(qdot, dt)
    t = 50 * dt
    # v(t) = c (1 - exp(-t / tau)); q(t) = c (t - tau (1 - exp(-t / tau)))
    assert_allclose(robot.velocity, 0.1 * (1 - np.exp(-t / tau)), rtol=1e-12)
    assert_allclose(robot.q, 0.1 * (t - tau * (1 - np.exp(-t / tau))), rtol=1e-9)


def test_velocity_noise_is_seeded(model):
    a = TrunkRobot(model, velocity_noise=0.01, seed=5)
    b = TrunkRobot(model, velocity_noise=0.01, seed=5)
    c = TrunkRobot(model, velocity_noise=0.01, seed=6)
    qdot = np.zeros(model.n_joints)
    steps = [(a.step(qdot, 0.01).qdot, b.step(qdot, 0.01).qdot, c.step(qdot, 0.01).qdot)
             for _ in range(2000)]
    va, vb, vc = (np.array(x) for x in zip(*steps))
    assert_array_equal(va, vb)
    assert not np.array_equal(va, vc)
    assert_allclose(va.std(axis=0), 0.01, rtol=0.1)
    assert_allclose(va.mean(axis=0), 0.0, atol=0.002)


def test_bad_input_is_refused(model):
    robot = TrunkRobot(model)
    with pytest.raises(ValueError):
        robot.step(np.zeros(model.n_joints - 1), 0.01)
    with pytest.raises(ValueError):
        robot.step(np.full(model.n_joints, np.nan), 0.01)
    with pytest.raises(ValueError):
        robot.step(np.zeros(model.n_joints), 0.0)
    with pytest.raises(ValueError):
        TrunkRobot(model, max_joint_velocity=0.0)
    assert_array_equal(robot.q, np.zeros(model.n_joints))
    # a start outside the limits is clipped into them
    q0 = np.zeros(model.n_joints)
    q0[1] = 100.0
    assert TrunkRobot(model, q0).q[1] == pytest.approx(model.kappa_limits[0])
