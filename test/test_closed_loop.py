"""
The closed loop over DDS: simulator, shape estimator and controller as processes.

The main job's node set (trunk_sim/simulator in lockstep with pixel noise,
trunk_vision/shape_estimator, trunk_controller/controller, the default YAML) runs
beside a LoopMonitor in the test process, which publishes the main job's default goal
and obstacle and records the ground truth (for evaluation only).

- From the straight pose, the true tip reaches the goal (1 mm, 0.5 deg, held 0.2 s of
  sim time) from camera images alone, log ||e|| falls at the rate beta sets (the fitted
  slope over the exponential phase within 20 % of -lambda), and the estimates' tip
  error against the truth of the same stamp stays small.
- The same with the estimator and the controller in one process (trunk_system's
  estimator_controller): it converges, every frame estimated and answered.
- Killing the estimator mid-run: no non-zero command answers anything after the last
  estimate, the watchdog's zero commands start input_timeout after it, the simulated
  robot stops once its command_timeout has passed too; restarting the estimator
  resumes the convergence.
"""

import math
import signal
import time

from conftest import (closed_loop_nodes, dds_domain, log_tails, LoopWatch, NotConverged,
                      wait_until)
import numpy as np
from rclpy.node import NodeNameNonExistentError
from trunk_controller import ControllerConfig
from trunk_controller.controller import task_error
from trunk_kinematics import default_config_path, RobotConfig
from trunk_system.demo import DEFAULT_GOAL_Q, DEFAULT_OBSTACLE
from trunk_system.report import fit_log_slope

FRAME_RATE = 240.0           # Hz of the lockstep loop: dt = 1/240 s (fewer frames per sim s)
POSITION_TOL = 1e-3          # m: the main job's convergence criterion ...
ANGLE_TOL = math.radians(0.5)
HOLD = 0.2                   # ... held this long (s of sim time)
SIM_LIMIT = 6.0              # s of sim time after the first estimate (needs ~2.5 s)
WALL_LIMIT = 150.0           # s of wall time for any phase of a test
START_LIMIT = 60.0           # s of wall time for the nodes to come up


def _scenario():
    params = default_config_path()
    cfg = RobotConfig.from_yaml(params)
    model = cfg.model()
    p_d = model.task_pose(np.array(DEFAULT_GOAL_Q, dtype=float))
    obstacles = [(DEFAULT_OBSTACLE[:3], DEFAULT_OBSTACLE[3])]
    beta = ControllerConfig.from_yaml(params).beta   # the table's default under the file's
    lam = float(np.min(np.atleast_1d(np.asarray(beta, dtype=float))))
    return params, cfg, model, p_d, obstacles, lam


def _check_alive(nodes, ignore=()):
    for name, child in nodes.children.items():
        if name not in ignore and child.process is not None and not child.running:
            raise AssertionError(f'{name} exited with {child.returncode}\n' + log_tails(nodes))


def _wait(nodes, condition, timeout, what, ignore=()):
    """Wait for ``condition`` while every child (but ``ignore``) runs; fail on time-out."""
    deadline = time.monotonic() + timeout
    while not condition():
        _check_alive(nodes, ignore)
        if time.monotonic() > deadline:
            raise AssertionError(f'timed out ({timeout:g} s) waiting for {what}\n'
                                 + log_tails(nodes))
        time.sleep(0.02)


class _Held:
    """How long the true tip has held the tolerance, from the truth received so far."""

    def __init__(self, watch, model, p_d) -> None:
        self.watch, self.model, self.p_d = watch, model, p_d
        self.seen, self.start, self.t_last = 0, None, None

    def __call__(self):
        # only the samples new since the last call: the test's thread must leave the
        # executor's thread time to take every message
        monitor = self.watch.monitor
        with monitor.lock:
            new = monitor.truth[self.seen:]
        self.seen += len(new)
        for t, q in new:
            e = task_error(self.model.task_pose(q), self.p_d)
            if np.linalg.norm(e[:3]) < POSITION_TOL and np.linalg.norm(e[3:]) < ANGLE_TOL:
                self.start = t if self.start is None else self.start
            else:
                self.start = None
            self.t_last = t
        return None if self.start is None else self.t_last - self.start


def _run_until_converged(watch, nodes, since, held):
    """Wait until the true tip holds the tolerance for HOLD; return when it got there."""
    deadline = time.monotonic() + WALL_LIMIT
    while True:
        _check_alive(nodes)
        h = held()
        t = watch.sim_time()
        if h is not None and h >= HOLD:
            return held.start - since
        err = watch.monitor.true_error()
        where = 'none' if err is None else (
            f'sim t = {t - since:.3f} s, tip error {err[1] * 1e3:.2f} mm, '
            f'{math.degrees(err[2]):.2f} deg, counts {watch.monitor.counts()}')
        if t is not None and t - since > SIM_LIMIT:
            raise NotConverged(f'not converged within {SIM_LIMIT:g} s of sim time ({where})\n'
                               + log_tails(nodes))
        if time.monotonic() > deadline:
            raise NotConverged(f'not converged within {WALL_LIMIT:g} s wall ({where})\n'
                               + log_tails(nodes))
        time.sleep(0.1)


def _first_estimate_time(watch, nodes, after=-math.inf):
    def got():
        t, _ = watch.series('estimates')
        return bool(np.any(t > after))
    _wait(nodes, got, START_LIMIT, 'the first estimate')
    t, _ = watch.series('estimates')
    return float(t[t > after].min())


def _estimation_tip_errors(model, watch):
    """Return the tip position error of every estimate against the truth of its stamp."""
    t_true, q_true = watch.truth()
    truth = dict(zip(t_true, q_true))
    t_est, q_est = watch.series('estimates')
    errors = [np.linalg.norm(model.tip_frame(q)[:3, 3] - model.tip_frame(truth[t])[:3, 3])
              for t, q in zip(t_est, q_est) if t in truth]
    # the true states published before the monitor's reader was matched to the
    # simulator's writer never come (volatile): count the estimates from the first
    # true state on, so that only a state lost afterwards is missed
    first = min(t_true) if len(t_true) else math.inf
    return np.array(errors), int(sum(t >= first for t in t_est))


def _controller_subscriptions(watch) -> dict:
    """Return the controller node's subscribed topics (empty until it is discovered)."""
    try:
        return dict(watch.probe.get_subscriber_names_and_types_by_node(
            'trunk_controller', '/'))
    except NodeNameNonExistentError:  # not discovered yet
        return {}


def _controller_sees_no_ground_truth(watch, nodes):
    """Check the controller's command line and the ROS graph: it reads only estimates."""
    command = nodes.children['controller'].command
    assert not any('joint_states_true' in arg for arg in command), command
    assert not any(arg.startswith('trunk/joint_states:=') or
                   arg.startswith('/trunk/joint_states:=') for arg in command), command

    def subscribed():
        return _controller_subscriptions(watch)

    assert wait_until(lambda: '/trunk/joint_states' in subscribed(), 20.0), subscribed()
    topics = subscribed()
    assert '/trunk/joint_states_true' not in topics, topics

    def publishers():
        return {i.node_name for i in watch.probe.get_publishers_info_by_topic(
            '/trunk/joint_states')}

    # (a node's name may show as _NODE_NAME_UNKNOWN_ until discovery completes)
    assert wait_until(lambda: publishers() == {'shape_estimator'}, 20.0), publishers()


def test_lockstep_loop_converges_at_the_rate_beta_sets(tmp_path, measure):
    env = dds_domain('closed loop: converges')
    domain = int(env['ROS_DOMAIN_ID'])
    params, cfg, model, p_d, obstacles, lam = _scenario()
    nodes = closed_loop_nodes(str(tmp_path / 'logs'), domain, FRAME_RATE, params)
    wall0 = time.monotonic()
    with LoopWatch(domain, cfg, p_d, obstacles, watch_images=False) as watch, nodes:
        t_first = _first_estimate_time(watch, nodes)
        _controller_sees_no_ground_truth(watch, nodes)
        try:
            time_to_converge = _run_until_converged(watch, nodes, t_first,
                                                    _Held(watch, model, p_d))
            converged = None
        except NotConverged as err:
            converged = err
        measure('wall_s', time.monotonic() - wall0)
        measure('counts', watch.monitor.counts())
    # estimation: every estimate against the truth of the same stamp
    errors, n_est = _estimation_tip_errors(model, watch)
    measure('estimates_without_truth', n_est - errors.size)
    assert n_est > 100 and errors.size >= n_est - 5, (n_est, errors.size)
    measure('estimation_tip_error_mm_median', float(np.median(errors) * 1e3))
    assert np.median(errors) < 0.0036 * model.total_length
    if converged is not None:
        raise converged
    measure('time_to_converge_s', time_to_converge)
    t_true, q_true = watch.truth()
    e_norm = np.linalg.norm(task_error(np.array([model.task_pose(q) for q in q_true]), p_d),
                            axis=1)
    slope = fit_log_slope(t_true - t_true[0], e_norm)
    measure('log_error_slope', slope)
    measure('lambda', lam)
    assert slope is not None
    assert 0.8 * lam <= -slope <= 1.2 * lam, (slope, lam)


def test_the_loop_converges_with_estimator_and_controller_in_one_process(tmp_path, measure):
    env = dds_domain('closed loop: one process')
    domain = int(env['ROS_DOMAIN_ID'])
    params, cfg, model, p_d, obstacles, lam = _scenario()
    nodes = closed_loop_nodes(str(tmp_path / 'logs'), domain, FRAME_RATE, params,
                              one_process=True)
    with LoopWatch(domain, cfg, p_d, obstacles, watch_images=False) as watch, nodes:
        t_first = _first_estimate_time(watch, nodes)

        def subscribed():
            return _controller_subscriptions(watch)

        # the controller answers the estimates handed over in the process, and takes
        # its goal and obstacles from the middleware
        assert wait_until(lambda: '/trunk/goal_pose' in subscribed(), 20.0), subscribed()
        assert '/trunk/joint_states' not in subscribed(), subscribed()
        time_to_converge = _run_until_converged(watch, nodes, t_first,
                                                _Held(watch, model, p_d))
        measure('time_to_converge_s', time_to_converge)
        measure('counts', watch.monitor.counts())
        counts = watch.monitor.counts()
    # lockstep: every frame estimated and answered
    assert counts['estimates'] > 100 and counts['commands'] >= counts['estimates'] - 5, counts
    errors, n_est = _estimation_tip_errors(model, watch)
    assert np.median(errors) < 0.0036 * model.total_length


def test_killing_the_estimator_stops_the_robot_and_restart_resumes(tmp_path, measure):
    env = dds_domain('closed loop: kill the estimator')
    domain = int(env['ROS_DOMAIN_ID'])
    params, cfg, model, p_d, obstacles, lam = _scenario()
    nodes = closed_loop_nodes(str(tmp_path / 'logs'), domain, FRAME_RATE, params)
    wall0 = time.monotonic()
    with LoopWatch(domain, cfg, p_d, obstacles, watch_images=False) as watch, nodes:
        ctrl = watch.parameters('trunk_controller',
                                ['input_timeout', 'watchdog_period', 'use_sim_time'])
        sim = watch.parameters('trunk_sim', ['command_timeout', 'frame_rate', 'clock_mode'])
        assert ctrl['use_sim_time'] is True and sim['clock_mode'] == 'lockstep'
        dt = 1.0 / sim['frame_rate']
        input_timeout, watchdog = ctrl['input_timeout'], ctrl['watchdog_period']
        command_timeout = sim['command_timeout']
        _first_estimate_time(watch, nodes)
        # the monitor takes the true states in batches of its own thread: the first may
        # come after the probe's first estimate (seen so on a loaded machine)
        _wait(nodes, lambda: watch.monitor.true_error() is not None, START_LIMIT,
              'the first true state')
        e_start = watch.monitor.true_error()[1]

        # the loop is moving: the true tip error has fallen by 30 %
        _wait(nodes, lambda: watch.monitor.true_error()[1] < 0.7 * e_start, WALL_LIMIT,
              'the true error to fall by 30 %')
        nodes.stop_child('shape_estimator', first_signal=signal.SIGKILL)
        assert nodes.children['shape_estimator'].returncode == -signal.SIGKILL

        # watch the halt: until the sim clock is well past both time-outs
        horizon = max(command_timeout, input_timeout + watchdog) + 0.2
        t_est, _ = watch.series('estimates')
        t_kill = float(t_est.max())
        _wait(nodes, lambda: watch.sim_time() > t_kill + horizon, WALL_LIMIT,
              'sim time to pass the time-outs', ignore=('shape_estimator',))
        t_est, _ = watch.series('estimates')
        t_last = float(t_est.max())          # the last estimate's stamp
        t_cmd, v_cmd = watch.series('commands')
        t_true, q_true = watch.truth()

        # restart; the loop resumes and converges
        nodes.start(['shape_estimator'])
        t_resume = _first_estimate_time(watch, nodes, after=t_last)
        try:
            time_to_converge = _run_until_converged(watch, nodes, t_resume,
                                                    _Held(watch, model, p_d))
            converged = None
        except NotConverged as err:
            converged = err
        t_cmd_all, v_cmd_all = watch.series('commands')
        measure('wall_s', time.monotonic() - wall0)

    # An estimate published just before the kill can reach the controller and not the
    # watch (a reliable writer killed before it resends to a reader that was held up,
    # on a loaded machine): the controller's answer to it is then one
    # non-zero command stamped one frame after the last estimate the watch saw (lockstep
    # has one estimate in flight). That estimate is the last one.
    moving_cmd = np.any(v_cmd != 0.0, axis=1)
    near = np.abs(t_cmd - t_last) < 4.5 * dt
    frames = [(round((t - t_last) / dt, 3), bool(m))
              for t, m in zip(t_cmd[near], moving_cmd[near])]
    around = (f'last estimate seen {t_last:.6f}; the commands within 4 frames of it '
              f'(frames after it, moving): {frames}')
    late = (t_cmd > t_last) & moving_cmd
    if late.any():
        assert late.sum() == 1, around
        assert abs(float(t_cmd[late][0]) - (t_last + dt)) < 1e-6, around
        t_last = float(t_cmd[late][0])

    # after the last estimate: zero commands only, the first input_timeout after it
    after = t_cmd > t_last
    assert after.sum() >= 3, around
    np.testing.assert_array_equal(v_cmd[after], 0.0, err_msg=around)
    first_zero = float(t_cmd[after].min()) - t_last
    measure('first_zero_command_after_last_estimate_s', first_zero)
    assert input_timeout < first_zero <= input_timeout + watchdog + 2 * dt + 1e-9, around
    answer = np.isclose(t_cmd, t_last, rtol=0.0, atol=1e-9)
    assert answer.any() and np.abs(v_cmd[answer]).max() > 0.0, around  # it was moving

    # the robot: moving up to the last estimate, still once command_timeout also passed
    dq = np.abs(np.diff(q_true, axis=0)).max(axis=1)     # per frame, dq[k]: k -> k + 1
    before = (t_true[:-1] > t_last - 10 * dt) & (t_true[:-1] <= t_last)
    assert before.sum() >= 5 and dq[before].min() > 1e-7
    still_from = t_last + max(command_timeout, input_timeout + watchdog) + 2 * dt
    still = t_true[:-1] >= still_from
    assert still.sum() >= 10
    assert dq[still].max() < 1e-9
    moving = np.nonzero(dq > 0.0)[0]
    halted_at = t_true[moving[moving < np.argmax(still)].max() + 1] if still.any() else None
    measure('robot_stopped_after_last_estimate_s', float(halted_at - t_last))
    measure('sim_gap_kill_to_resume_s', t_resume - t_last)

    # after the restart the commands move the robot again
    resumed = t_cmd_all >= t_resume
    assert np.abs(v_cmd_all[resumed]).max() > 0.0
    if converged is not None:
        raise converged
    measure('time_to_converge_after_restart_s', time_to_converge)
