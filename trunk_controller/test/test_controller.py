"""The regulation law on the model alone: q integrated with the commanded qdot."""

import math

import numpy as np
from numpy.testing import assert_allclose, assert_array_equal
import pytest
from trunk_controller import (clearance_penalty, ControllerStatus, filtered_pseudoinverse,
                              goal_from_pose, GoalStatus, kernels, obstacle_array,
                              SetpointController, task_error, warm_up)
from trunk_controller.simulation import obstacle_scenario, simulate
from trunk_kinematics import kernels as kin
from trunk_kinematics import quaternion_from_matrix, RobotConfig, rot_x, rot_y, rot_z
from trunk_kinematics.testing import compiled_signatures, in_fresh_interpreter, new_signatures

CFG = RobotConfig.from_yaml()
MODEL = CFG.model()
BEND = CFG.workspace_bend


# The model-only tests run on exact q (no estimate noise), so they use a finer filter and
# tolerance than the node's defaults (CONTROLLER_PARAMETERS, tuned for vision estimates),
# and no velocity limits, so that the envelope [37] is the law's own.
MODEL_ONLY = {'beta': 1.0, 'gamma': 0.0, 'subtask': 'both', 'velocity_limits': None,
              'singular_threshold': 2e-4, 'damping': 2e-4, 'tolerance': 1e-5}


def _controller(**kwargs):
    for name, value in MODEL_ONLY.items():
        kwargs.setdefault(name, value)
    kwargs.setdefault('body_radius', CFG.body_radius)
    return SetpointController(MODEL, **kwargs)


# ------------------------------------------------------------------ pure functions
def test_goal_from_pose_uses_position_and_z_axis():
    R = rot_z(0.7) @ rot_y(-0.4) @ rot_x(0.3)
    quat = np.array(quaternion_from_matrix(R))
    p_d, status = goal_from_pose([0.1, -0.2, 0.6], 3.0 * quat)  # not normalised
    assert status is GoalStatus.OK
    a = R[:, 2]
    assert_allclose(p_d[:3], [0.1, -0.2, 0.6])
    assert_allclose(p_d[4], math.atan2(a[0], a[2]), atol=1e-12)
    assert_allclose(p_d[3], math.atan2(-a[1], math.hypot(a[0], a[2])), atol=1e-12)
    # a rotation about the goal's own z axis does not change p_d
    p_twist, _ = goal_from_pose([0.1, -0.2, 0.6], quaternion_from_matrix(R @ rot_z(1.1)))
    assert_allclose(p_twist, p_d, atol=1e-12)
    # the task pose of a model frame maps back to task_pose
    q = MODEL.sample_q(np.random.default_rng(4), bend=BEND)
    T = MODEL.tip_frame(q)
    p_model, _ = goal_from_pose(T[:3, 3], quaternion_from_matrix(T[:3, :3]))
    assert_allclose(p_model, MODEL.task_pose(q), atol=1e-12)


@pytest.mark.parametrize('position, quat, status', [
    ([0.0, 0.0, 0.5], [0.0, 0.0, 0.0, 0.0], GoalStatus.ZERO_QUATERNION),
    ([0.0, math.nan, 0.5], [0.0, 0.0, 0.0, 1.0], GoalStatus.NOT_FINITE),
    ([0.0, 0.0, 0.5], [0.0, math.inf, 0.0, 1.0], GoalStatus.NOT_FINITE),
])
def test_goal_from_pose_refuses_bad_goals(position, quat, status):
    p_d, got = goal_from_pose(position, quat)
    assert p_d is None and got is status


def test_task_error_wraps_angles():
    e = task_error([0.0, 0.0, 0.0, 0.1, 3.1], [0.0, 0.0, 0.0, -0.1, -3.1])
    assert_allclose(e, [0.0, 0.0, 0.0, 0.2, 6.2 - 2.0 * math.pi], atol=1e-12)


def test_the_law_s_error_is_task_error():
    # the compiled law computes e itself: it must be task_error's, wraps included (to
    # the last bit or so: kernels.wrap_scalar's modulo may round apart from np.mod's)
    controller = _controller()
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = rng.uniform(-3.0, 3.0, MODEL.n_joints) * np.tile([1.0, 0.5], MODEL.n_sections)
        p_d = MODEL.task_pose(q) + rng.uniform(-1.0, 1.0, 5) * [0.1, 0.1, 0.1, 4.0, 4.0]
        out = controller.compute(q, p_d)
        assert_allclose(out.error, task_error(MODEL.task_pose(q), p_d), rtol=0, atol=1e-15)


def test_filtered_pseudoinverse_is_exact_away_and_bounded_near_singularities():
    rng = np.random.default_rng(1)
    threshold = 1e-2
    for _ in range(50):
        U, _ = np.linalg.qr(rng.normal(size=(5, 5)))
        V, _ = np.linalg.qr(rng.normal(size=(8, 8)))
        sigma = np.sort(rng.uniform(2e-2, 1.0, 5))[::-1]
        J = U @ np.diag(sigma) @ V[:5]
        Jp, s = filtered_pseudoinverse(J, threshold, threshold)
        assert_allclose(Jp, np.linalg.pinv(J), atol=1e-10)
        assert_allclose(Jp, J.T @ np.linalg.inv(J @ J.T), atol=1e-8)
        assert_allclose(s, sigma, atol=1e-12)
        # shrink the last singular value towards 0: the norm stays <= 1/threshold,
        # is continuous at the threshold and vanishes at 0
        norms = []
        for small in (threshold, threshold * (1 - 1e-9), 0.5 * threshold, 1e-6, 0.0):
            sig = sigma.copy()
            sig[-1] = small
            Jp, _ = filtered_pseudoinverse(U @ np.diag(sig) @ V[:5], threshold, threshold)
            norms.append(np.linalg.norm(Jp @ U[:, -1]))
        assert max(norms) <= 1.0 / threshold + 1e-6
        assert_allclose(norms[0], norms[1], rtol=1e-6)
        assert norms[-1] < 1e-9


def test_clearance_penalty_gradient_matches_finite_differences():
    rng = np.random.default_rng(2)
    checked = 0
    for _ in range(20):
        q = MODEL.sample_q(rng, bend=BEND)
        points = MODEL.backbone(q, 5)
        # spheres near two body points, so several points are in the active zone
        obstacles = []
        for i in rng.choice(np.arange(3, points.shape[0]), 2, replace=False):
            direction = rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            obstacles.append((points[i] + direction * 0.08, 0.03))
        centres, radii = obstacle_array(obstacles)
        args = (centres, radii, CFG.body_radius, 0.06, 5)
        value, grad, _ = clearance_penalty(MODEL, q, *args)
        if value == 0.0:
            continue
        checked += 1
        h = 1e-6
        fd = np.empty(q.size)
        for j in range(q.size):
            dq = np.zeros(q.size)
            dq[j] = h
            fd[j] = (clearance_penalty(MODEL, q + dq, *args)[0]
                     - clearance_penalty(MODEL, q - dq, *args)[0]) / (2 * h)
        assert_allclose(grad, fd, rtol=1e-5, atol=1e-9 * max(1.0, np.abs(fd).max()))
    assert checked >= 15


# ------------------------------------------------------------------ convergence
def test_random_starts_converge_to_random_reachable_goals():
    rng = np.random.default_rng(10)
    controller = _controller()
    times = []
    for _ in range(200):
        q0 = MODEL.sample_q(rng, bend=BEND)
        p_d = MODEL.task_pose(MODEL.sample_q(rng, bend=BEND))
        run = simulate(controller, q0, p_d, 0.25, 40.0, stop_ratio=1e-6)
        times.append(run.converged_at)
    times = np.array(times)
    assert np.all(np.isfinite(times)), f'{np.sum(~np.isfinite(times))} of 200 did not converge'
    # the ideal law needs ln(1e6) / lambda = 13.8 / lambda
    assert np.median(times) <= 16.0


@pytest.mark.parametrize('beta', [1.0, [1.0, 2.0, 1.5, 3.0, 1.2]])
def test_envelope_holds_away_from_singularities(beta):
    rng = np.random.default_rng(11)
    controller = _controller(beta=beta)
    lam = controller.lam
    runs = 0
    while runs < 12:
        q0 = MODEL.sample_q(rng, bend=BEND)
        # a goal nearby along a straight joint path, so the run stays regular
        p_d = MODEL.task_pose(q0 + rng.normal(scale=0.15, size=q0.size))
        run = simulate(controller, q0, p_d, 0.02, 3.0 / lam)
        if any(s is ControllerStatus.NEAR_SINGULARITY for s in run.status):
            continue
        runs += 1
        envelope = run.error_norm[0] * np.exp(-lam * run.t)
        assert np.all(run.error_norm <= envelope * 1.01)
        if np.ndim(beta) == 0:
            # with a scalar gain the envelope is exact: J# is J^+ here
            assert_allclose(run.error_norm, envelope, rtol=1e-3)


def test_from_home_at_least_99_percent_of_goals_converge():
    rng = np.random.default_rng(12)
    controller = _controller()
    times = []
    for _ in range(200):
        p_d = MODEL.task_pose(MODEL.sample_q(rng, bend=BEND))
        run = simulate(controller, np.zeros(MODEL.n_joints), p_d, 0.25, 40.0,
                       stop_ratio=1e-6)
        times.append(run.converged_at)
    times = np.array(times)
    rate = np.mean(np.isfinite(times))
    assert rate >= 0.99, f'converged from home: {rate:.3f}'
    assert np.nanmedian(times) * controller.lam <= 20.0


@pytest.mark.parametrize('p_d', [
    [0.0, 0.0, 0.7, 0.0, 0.0],   # straight above, nearer: only an S bend reaches it
    [0.0, 0.25, 0.7, -0.6, 0.0],  # in the y-z plane: the home bend plane is x-z
])
def test_home_pose_symmetric_goals_converge(p_d):
    p_d = np.array(p_d)
    home = np.zeros(MODEL.n_joints)
    run = simulate(_controller(), home, p_d, 0.25, 40.0, stop_ratio=1e-6)
    assert np.isfinite(run.converged_at)
    assert run.converged_at * _controller().lam <= 20.0


def test_without_the_escape_the_filter_alone_freezes_at_home():
    p_d = np.array([0.0, 0.0, 0.7, 0.0, 0.0])
    home = np.zeros(MODEL.n_joints)
    frozen = simulate(_controller(escape_gain=0.0), home, p_d, 0.25, 10.0)
    assert_array_equal(frozen.q[-1], home)
    assert frozen.status[-1] is ControllerStatus.NEAR_SINGULARITY
    assert frozen.error_norm[-1] == pytest.approx(MODEL.total_length - 0.7)


# ------------------------------------------------------------------ subtasks
def test_posture_subtask_leaves_the_task_untouched():
    rng = np.random.default_rng(13)
    for _ in range(20):
        q = MODEL.sample_q(rng, bend=BEND)
        p_d = MODEL.task_pose(MODEL.sample_q(rng, bend=BEND))
        q_r = MODEL.sample_q(rng, bend=BEND)
        bare = _controller(subtask='none').compute(q, p_d)
        if bare.status is not ControllerStatus.CONVERGING:
            continue
        posture = _controller(gamma=2.0, q_r=q_r, subtask='posture').compute(q, p_d)
        J = MODEL.jacobian(q)
        assert_allclose(J @ posture.qdot, J @ bare.qdot, atol=1e-9)
        assert np.linalg.norm(posture.qdot - bare.qdot) > 1e-3  # it does move the body


def test_obstacle_subtask_keeps_the_margin_and_still_converges():
    margin = 0.02
    q0, p_d, obstacles = obstacle_scenario(MODEL, CFG.body_radius)
    free = simulate(_controller(subtask='none', clearance_margin=margin), q0, p_d, 0.1,
                    20.0, obstacles=obstacles)
    avoid = simulate(_controller(subtask='obstacles', clearance_margin=margin), q0, p_d,
                     0.1, 20.0, obstacles=obstacles)
    assert free.min_clearance.min() < margin   # the bare law grazes the sphere
    assert avoid.min_clearance.min() >= margin
    for run in (free, avoid):
        assert run.error_norm[-1] <= 1e-6 * run.error_norm[0]
    # and the same holds with a finer step
    fine = simulate(_controller(subtask='both', clearance_margin=margin), q0, p_d, 0.025,
                    8.0, obstacles=obstacles)
    assert fine.min_clearance.min() >= margin


# ------------------------------------------------------------------ limits, safety
def test_velocity_limits_scale_the_whole_vector():
    limits = np.array([0.5, 2.0] * MODEL.n_sections)
    rng = np.random.default_rng(14)
    limited = _controller(velocity_limits=(0.5, 2.0))
    free = _controller()
    scaled = 0
    for _ in range(10):
        q0 = MODEL.sample_q(rng, bend=BEND)
        p_d = MODEL.task_pose(MODEL.sample_q(rng, bend=BEND))
        run = simulate(limited, q0, p_d, 0.1, 10.0)
        assert np.all(np.abs(run.qdot) <= limits * (1 + 1e-12))
        out, ref = limited.compute(q0, p_d), free.compute(q0, p_d)
        if out.scale < 1.0:
            scaled += 1
            assert_allclose(out.qdot, out.scale * ref.qdot, rtol=1e-12, atol=1e-15)
            assert np.max(np.abs(out.qdot) / limits) == pytest.approx(1.0)
    assert scaled >= 5


def test_curvature_limits_are_never_exceeded_and_block_a_goal_beyond_them():
    margin = 0.1
    bound = MODEL.max_bend - margin
    q_beyond = np.zeros(MODEL.n_joints)
    q_beyond[0::2] = [0.3, 0.5, -0.2, 0.1]
    q_beyond[1::2] = (MODEL.max_bend - 0.05) / MODEL.section_lengths
    p_d = MODEL.task_pose(q_beyond)
    controller = _controller(bend_margin=margin, velocity_limits=(2.0, 10.0))
    rng = np.random.default_rng(15)
    for q0 in (np.zeros(MODEL.n_joints), MODEL.sample_q(rng, bend=BEND)):
        run = simulate(controller, q0, p_d, 0.05, 40.0, stateful=True)
        bends = np.abs(run.q[:, 1::2] * MODEL.section_lengths)
        assert np.all(bends <= bound + 1e-9)
        assert np.max(bends - bound) >= -1e-3   # it does go to the limit
        assert ControllerStatus.AT_LIMIT in run.status
        assert run.status[-1] is ControllerStatus.GOAL_UNREACHABLE
        assert np.all(np.abs(run.qdot) <= np.array([2.0, 10.0] * MODEL.n_sections) * (1 + 1e-12))


def test_unreachable_goal_settles_at_the_nearest_pose_and_says_so():
    # straight up, beyond the trunk's length: the nearest pose is the straight one
    p_d = np.array([0.0, 0.0, MODEL.total_length + 0.15, 0.0, 0.0])
    controller = _controller(velocity_limits=(2.0, 10.0))
    q0 = MODEL.sample_q(np.random.default_rng(16), bend=BEND)
    run = simulate(controller, q0, p_d, 0.05, 30.0, stateful=True)
    assert run.status[-1] is ControllerStatus.GOAL_UNREACHABLE
    assert_allclose(run.error_norm[-1], 0.15, atol=1e-5)
    assert_allclose(run.q[-1][1::2], 0.0, atol=1e-3)
    assert np.abs(run.qdot[-1]).max() < 1e-3


@pytest.mark.parametrize('bad', ['q', 'goal', 'obstacle', 'radius'])
@pytest.mark.parametrize('value', [math.nan, math.inf, -math.inf])
def test_non_finite_input_gives_zero_output(bad, value):
    controller = _controller()
    q = MODEL.sample_q(np.random.default_rng(17), bend=BEND)
    p_d = MODEL.task_pose(np.zeros(MODEL.n_joints)) - [0.1, 0.0, 0.1, 0.0, 0.2]
    obstacles = [(np.array([0.1, 0.1, 0.3]), 0.05)]
    if bad == 'q':
        q[3] = value
    elif bad == 'goal':
        p_d[4] = value
    elif bad == 'obstacle':
        obstacles = [(np.array([0.1, value, 0.3]), 0.05)]
    else:
        obstacles = [(np.array([0.1, 0.1, 0.3]), 0.05), (np.array([0.2, 0.1, 0.3]), value)]
    out = controller.step(q, p_d, obstacles)
    assert out.status is ControllerStatus.HALTED_INVALID_INPUT
    assert_array_equal(out.qdot, np.zeros(MODEL.n_joints))
    assert_array_equal(controller.velocity(q, p_d, obstacles), np.zeros(MODEL.n_joints))


def test_a_negative_radius_gives_zero_output():
    controller = _controller()
    q = MODEL.sample_q(np.random.default_rng(17), bend=BEND)
    p_d = MODEL.task_pose(np.zeros(MODEL.n_joints)) - [0.1, 0.0, 0.1, 0.0, 0.2]
    good = (np.array([0.1, 0.1, 0.3]), 0.05)
    assert controller.compute(q, p_d, [good, (np.array([0.2, 0.1, 0.3]), 0.0)]).status \
        is not ControllerStatus.HALTED_INVALID_INPUT           # a point is a sphere
    out = controller.compute(q, p_d, [good, (np.array([0.2, 0.1, 0.3]), -0.01)])
    assert out.status is ControllerStatus.HALTED_INVALID_INPUT
    assert_array_equal(out.qdot, np.zeros(MODEL.n_joints))


def test_wrong_sizes_give_zero_output():
    controller = _controller()
    out = controller.compute(np.zeros(5), np.zeros(5))
    assert out.status is ControllerStatus.HALTED_INVALID_INPUT
    assert_array_equal(out.qdot, np.zeros(MODEL.n_joints))
    out = controller.compute(np.zeros(MODEL.n_joints), np.zeros(3))
    assert out.status is ControllerStatus.HALTED_INVALID_INPUT


def test_status_and_diagnostics():
    controller = _controller()
    q = MODEL.sample_q(np.random.default_rng(18), bend=BEND)
    p = MODEL.task_pose(q)
    out = controller.compute(q, p)
    assert out.status is ControllerStatus.CONVERGED and out.error_norm == 0.0
    out = controller.compute(q, p + [0.01, 0.0, 0.0, 0.0, 0.0])
    assert out.status is ControllerStatus.CONVERGING
    sigma = np.linalg.svd(MODEL.jacobian(q), compute_uv=False)
    assert out.condition_number == pytest.approx(sigma[0] / sigma[-1])
    assert out.progress_rate == pytest.approx(1.0)   # edot = -beta e with beta = 1
    home = controller.compute(np.zeros(MODEL.n_joints), p)
    assert home.status is ControllerStatus.NEAR_SINGULARITY
    assert home.condition_number == math.inf
    assert np.all(np.isfinite(home.qdot)) and np.any(home.qdot != 0.0)


@pytest.mark.parametrize('kwargs', [
    {'beta': 0.0}, {'beta': [1.0, 1.0, -1.0, 1.0, 1.0]}, {'gamma': -1.0},
    {'subtask': 'sideways'}, {'velocity_limits': [1.0, 0.0]}, {'bend_margin': 2.0},
    {'singular_threshold': 0.0}, {'tolerance': math.nan}, {'q_r': np.zeros(3)},
])
def test_bad_settings_are_refused(kwargs):
    with pytest.raises(ValueError):
        _controller(**kwargs)


def test_subtasks_do_not_move_the_tip_at_the_curvature_limits():
    # joints capped at a curvature limit, the free joints' Jacobian near-singular (some
    # sections almost straight): the subtasks go through the exact projector there, so
    # J qdot is the same with and without them; the filtered one would leak (> 1e-3)
    node_filter = {'singular_threshold': 0.02, 'damping': 0.02, 'escape_gain': 0.0}
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(200):
        q = MODEL.sample_q(rng, bend=BEND)
        q[1::2] *= rng.choice([1.0, 0.02], MODEL.n_sections)
        s = int(rng.integers(0, MODEL.n_sections))
        q[2 * s + 1] = np.sign(rng.normal()) * (MODEL.max_bend[s] - 0.105) / \
            MODEL.section_lengths[s]
        q_goal = q.copy()
        q_goal[2 * s + 1] *= 1.3
        p_d = MODEL.task_pose(q_goal + rng.normal(0.0, 0.2, q.size))
        q_r = MODEL.sample_q(rng, bend=BEND)
        near = [(MODEL.backbone(q, 5)[7] + np.array([0.0, 0.0, 0.06]), 0.03)]
        bare = _controller(subtask='none', **node_filter).compute(q, p_d, near)
        sub = _controller(subtask='both', gamma=2.0, q_r=q_r, obstacle_gain=2e4,
                          **node_filter).compute(q, p_d, near)
        if not bare.limited_joints or bare.limited_joints != sub.limited_joints:
            continue
        free = np.ones(MODEL.n_joints, dtype=bool)
        free[list(bare.limited_joints)] = False
        J = MODEL.jacobian(q)
        Jf_filtered, _ = filtered_pseudoinverse(J[:, free], 0.02, 0.02)
        g = (sub.qdot - bare.qdot)[free]   # what the subtasks added on the free joints
        assert np.linalg.norm(g) > 1e-6
        assert_allclose(J @ sub.qdot, J @ bare.qdot, rtol=0.0, atol=1e-9)
        g_posture = 2.0 * (q_r - q)[free]
        leak = J[:, free] @ (g_posture - Jf_filtered @ (J[:, free] @ g_posture))
        checked += bool(np.abs(leak).max() > 1e-3)
    assert checked >= 3


def test_configure_changes_gains_and_keeps_the_stall_history():
    controller = _controller()
    q = MODEL.sample_q(np.random.default_rng(30), bend=BEND)
    p_d = MODEL.task_pose(MODEL.sample_q(np.random.default_rng(31), bend=BEND))
    for k in range(5):
        controller.step(q, p_d, t=0.1 * k)
    history = (controller._goal.copy(), controller._ref_time, controller._ref_norm)
    controller.configure(controller.config.replaced(beta=(3.0,), gamma=1.0))
    assert controller.lam == 3.0 and controller.gamma == 1.0
    assert_array_equal(controller._goal, history[0])
    assert (controller._ref_time, controller._ref_norm) == history[1:]
    # a bad config is refused whole: nothing changes
    before = controller.config
    with pytest.raises(ValueError, match='bend_margin'):
        controller.configure(before.replaced(beta=(5.0,), bend_margin=2.0))
    assert controller.config == before and controller.lam == 3.0
    assert 'q_r must have 8 values' in controller.check(before.replaced(q_r=(0.0,) * 3))


def test_the_table_is_the_one_source_of_the_defaults(tmp_path):
    from trunk_controller import CONTROLLER_PARAMETERS, ControllerConfig
    assert SetpointController(MODEL).config == ControllerConfig.from_values({})
    assert ControllerConfig().beta == tuple(CONTROLLER_PARAMETERS['beta'].default)
    assert SetpointController(MODEL).lam == 2.0   # the vision loop's beta
    # an empty parameters file gives the table's values, not other ones
    empty = tmp_path / 'empty.yaml'
    empty.write_text('')
    assert ControllerConfig.from_yaml(str(empty)) == ControllerConfig()
    # every name the default YAML gives the controller is in its table and passes
    from trunk_controller.controller_node import CONTROLLER_NODE_PARAMETERS
    from trunk_kinematics import default_config_path
    import yaml
    with open(default_config_path(), 'r', encoding='utf-8') as f:
        doc = yaml.safe_load(f)
    for section in ('trunk_controller', '/trunk_controller'):
        given = ((doc.get(section) or {}).get('ros__parameters')) or {}
        CONTROLLER_NODE_PARAMETERS.resolve(given)   # ParamError names a bad one
    # and a file that misspells one fails by name
    bad = tmp_path / 'bad.yaml'
    bad.write_text('trunk_controller:\n  ros__parameters:\n    gamma: 0.3\n    betta: [1.0]\n')
    from trunk_kinematics import load_parameters
    from trunk_kinematics.params import ParamError
    with pytest.raises(ParamError, match='betta'):
        CONTROLLER_NODE_PARAMETERS.resolve(load_parameters(str(bad), 'trunk_controller'))


def test_goal_from_pose_survives_huge_quaternions():
    p_d, status = goal_from_pose([0.1, 0.2, 0.5], [1e200, 0.0, 0.0, 0.0])
    ref, _ = goal_from_pose([0.1, 0.2, 0.5], [1.0, 0.0, 0.0, 0.0])
    assert status is GoalStatus.OK
    assert_allclose(p_d, ref, atol=1e-15)
    p_d, status = goal_from_pose([0.1, 0.2, 0.5], [1e-300, 0.0, 0.0, 0.0])
    assert p_d is None and status is GoalStatus.ZERO_QUATERNION


def test_after_warm_up_the_law_compiles_nothing():
    # the node warms up at start: no step of the law may then compile a new kind of
    # its kernels (seconds on a slow machine, in the loop), whatever form its input
    # takes (lists, strided views) and whichever branch it takes (checked in a fresh
    # interpreter, where no earlier test has compiled that kind)
    assert not in_fresh_interpreter(_new_signatures_of_the_law)


def _new_signatures_of_the_law():
    warm_up()
    before = compiled_signatures(kernels, kin)
    rng = np.random.default_rng(5)
    posture = _controller(subtask='both', q_r=np.zeros(MODEL.n_joints), gamma=0.5,
                          velocity_limits=(2.0, 10.0))
    for controller in (_controller(), posture):
        for k in range(6):
            q = MODEL.sample_q(rng, bend=BEND if k else 0.0)
            p_d = MODEL.task_pose(MODEL.sample_q(rng, bend=BEND))
            strided = np.repeat(q, 2)[::2]
            obstacles = [([0.1, 0.0, 0.4], 0.05)] if k % 2 else []
            controller.compute(strided, list(p_d), obstacles, escape=k < 3,
                               least_squares=k == 5)
            controller.step(q, p_d, obstacles, t=0.01 * k)
    return new_signatures(before, compiled_signatures(kernels, kin))
