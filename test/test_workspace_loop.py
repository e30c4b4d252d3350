"""
The closed loop across the workspace, from the images of the default four cameras.

The simulator (lockstep, pixel noise), the shape estimator and the controller run as
processes with the default parameters file; a LoopMonitor in the test process publishes
the goal and records the ground truth (for evaluation only).

- From home, the loop reaches a goal 0.38 m away whose shape bends a section by more
  than 0.4 rad, and which the first design's single camera cannot follow (at the goal
  it sees one plate of four): checked on ``trunk/joint_states_true``.
- The same goal with one camera blanked for 0.5 s of sim time in the middle of the run
  (the simulator's ``blank_cameras``, set at run time): the state filter rides through
  and the loop still converges.
"""

import math
import time

from conftest import (closed_loop_nodes, dds_domain, log_tails, LoopWatch, NotConverged,
                      wait_until)
import numpy as np
from rclpy.parameter import Parameter
from trunk_controller.controller import task_error
from trunk_kinematics import default_config_path, one_camera_config_path, RobotConfig
from trunk_kinematics.ros_interface import RemoteParameters
from trunk_sim.camera import TrunkCamera

FRAME_RATE = 240.0
POSITION_TOL = 1e-3
ANGLE_TOL = math.radians(0.5)
HOLD = 0.2
SIM_LIMIT = 12.0           # s of sim time after the first estimate
WALL_LIMIT = 420.0         # s of wall time
# found by a model-only search: |kappa l| up to 0.47 rad, the tip 0.377 m from home's,
# every section end seen by some default camera along the controller's path
GOAL_Q = [0.343, 1.075, -2.741, -0.661, 2.059, 2.353, 0.827, 2.184]


def _setup():
    params = default_config_path()
    cfg = RobotConfig.from_yaml(params)
    model = cfg.model()
    q_goal = np.array(GOAL_Q)
    return params, cfg, model, q_goal, model.task_pose(q_goal)


def _held(watch, model, p_d, state):
    """Return how long (sim s) the true tip has held the tolerance, from new samples."""
    monitor = watch.monitor
    with monitor.lock:
        new = monitor.truth[state['seen']:]
    state['seen'] += len(new)
    for t, q in new:
        e = task_error(model.task_pose(q), p_d)
        if np.linalg.norm(e[:3]) < POSITION_TOL and np.linalg.norm(e[3:]) < ANGLE_TOL:
            state['start'] = t if state.get('start') is None else state['start']
        else:
            state['start'] = None
        state['last'] = t
    return None if state.get('start') is None else state['last'] - state['start']


def _run(watch, nodes, model, p_d, on_time=None):
    """Spin until converged (held HOLD); call ``on_time(t)`` with each new sim time."""
    state = {'seen': 0}
    deadline = time.monotonic() + WALL_LIMIT
    t0 = None
    while True:
        for name, child in nodes.children.items():
            if child.process is not None and not child.running:
                raise AssertionError(f'{name} exited\n' + log_tails(nodes))
        held = _held(watch, model, p_d, state)
        t = watch.sim_time()
        if t is not None:
            t0 = t if t0 is None else t0
            if on_time is not None:
                on_time(t - t0)
        if held is not None and held >= HOLD:
            return state['start'] - t0
        err = watch.monitor.true_error()
        where = 'none' if err is None else (
            f'sim t = {t - t0:.3f} s, tip error {err[1] * 1e3:.2f} mm, '
            f'{math.degrees(err[2]):.2f} deg, counts {watch.monitor.counts()}')
        if t is not None and t - t0 > SIM_LIMIT or time.monotonic() > deadline:
            raise NotConverged(f'not converged ({where})\n' + log_tails(nodes))
        time.sleep(0.05)


def _set_cameras(watch, node_name, name, value, timeout=10.0):
    """Set a running node's string-list parameter through its set_parameters service."""
    remote = RemoteParameters(watch.probe, node_name)
    try:
        assert remote.client.wait_for_service(timeout_sec=timeout), node_name
        future = remote.request([Parameter(name, Parameter.Type.STRING_ARRAY, list(value))])
        assert wait_until(future.done, timeout), f'{node_name}/set_parameters'
        assert RemoteParameters.refusals(future) == []
    finally:
        remote.destroy()


def test_the_single_camera_cannot_follow_this_goal():
    one = RobotConfig.from_yaml(one_camera_config_path())
    _, cfg, model, q_goal, _ = _setup()
    seen = TrunkCamera.from_config(one).render_frame(q_goal).seen()
    assert sum(seen.values()) <= 1, seen
    assert np.max(np.abs(q_goal[1::2] * model.section_lengths)) >= 0.4
    home = model.tip_frame(np.zeros(8))[:3, 3]
    assert np.linalg.norm(model.tip_frame(q_goal)[:3, 3] - home) >= 0.25
    del cfg


def test_default_cameras_reach_a_goal_across_the_workspace(tmp_path, measure):
    env = dds_domain('workspace loop: far goal')
    domain = int(env['ROS_DOMAIN_ID'])
    params, cfg, model, q_goal, p_d = _setup()
    nodes = closed_loop_nodes(str(tmp_path / 'logs'), domain, FRAME_RATE, params)
    wall0 = time.monotonic()
    with LoopWatch(domain, cfg, p_d, (), watch_images=False) as watch, nodes:
        t_converged = _run(watch, nodes, model, p_d)
        measure('time_to_converge_s', t_converged)
        measure('wall_s', time.monotonic() - wall0)
        t_true, q_true = watch.truth()
        t_est, q_est = watch.series('estimates')
    truth = dict(zip(t_true, q_true))
    errors = [np.linalg.norm(model.tip_frame(q)[:3, 3] - model.tip_frame(truth[t])[:3, 3])
              for t, q in zip(t_est, q_est) if t in truth]
    measure('estimation_tip_error_mm_median', float(np.median(errors) * 1e3))
    # the estimates followed the robot across the workspace: sub-mm at the median
    assert len(errors) > 100 and np.median(errors) < 1e-3
    # frames whose stamp got no estimate, from the first estimate on (the frames before
    # it wait for the nodes to start and for the cold start)
    first = min(t_est)
    after = [t for t in t_true if t >= first]
    missing = len(set(after) - set(t_est))
    measure('frames_without_estimate', missing)
    measure('frames_before_the_first_estimate', len(t_true) - len(after))
    assert missing < 0.05 * len(after), (missing, len(after))


def test_a_camera_blanked_mid_run_does_not_stop_the_loop(tmp_path, measure):
    env = dds_domain('workspace loop: blank camera')
    domain = int(env['ROS_DOMAIN_ID'])
    params, cfg, model, q_goal, p_d = _setup()
    nodes = closed_loop_nodes(str(tmp_path / 'logs'), domain, FRAME_RATE, params)
    phases = {}

    with LoopWatch(domain, cfg, p_d, (), watch_images=False) as watch, nodes:
        def on_time(t):
            if 'on' not in phases and t >= 1.0:
                _set_cameras(watch, 'trunk_sim', 'blank_cameras', ['cam0'])
                phases['on'] = t
            elif 'on' in phases and 'off' not in phases and t >= phases['on'] + 0.5:
                _set_cameras(watch, 'trunk_sim', 'blank_cameras', [])
                phases['off'] = t
        t_converged = _run(watch, nodes, model, p_d, on_time)
        measure('time_to_converge_s', t_converged)
        measure('blanked_s', phases.get('off', math.nan) - phases.get('on', math.nan))
    # cam0 went black for 0.5 s (at least: lockstep sim time passes no faster) while the
    # tip was on its way, and the loop still converged
    assert 'on' in phases and 'off' in phases
    assert phases['off'] - phases['on'] >= 0.5
    assert t_converged > phases['on']
