"""
Run report: plots and summary.json from a recorded closed-loop run (a rosbag2 bag).

Usage (in the workspace environment, e.g. after `source src/bootstrap.sh`)::

    python -m trunk_system.report BAG [--out DIR] [--params YAML] [--beta B]

It reads the bag's raw messages through rclpy.serialization (no ROS graph needed) and
writes into DIR (default: the bag's parent folder):

- error_norm.png: ||e(t)|| on a log axis, true and as estimated, with the paper's
  envelope ||e(0)|| exp(-lambda t) [37];
- task_pose.png: p(t) against p_d;
- joints.png: q estimated against true;
- estimation_error.png: tip position (mm) and direction (deg) error over time;
- backbone_3d.png: the backbone at a few instants, with the obstacles and the camera;
- clearance.png: the body's minimum clearance to the obstacles over time;
- run_video.mp4: the estimator's debug images (vision/debug_image: every camera's tile
  with the detected corners and the fitted model) at 30 frames per second of the run's
  time, with the true tip error underneath (trunk_system.video; none when the bag has
  no debug images, and summary.json says so);
- backbone_3d.gif: the true backbone animated, with the goals and the obstacles;
- summary.json: the figures.
"""

import argparse
from dataclasses import dataclass, field
import json
import math
import os
import sys
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from trunk_controller.controller import clearances, obstacle_array, task_error

TOPICS = {
    'estimate': '/trunk/joint_states',
    'truth': '/trunk/joint_states_true',
    'goal': '/trunk/goal_pose',
    'obstacles': '/trunk/obstacles',
    'command': '/trunk/velocity_command',
    'image': '<camera>/image_raw',
}
VIDEO_FPS = 30.0
"""Frames of run_video.mp4 per second of the run's time."""


@dataclass
class RunData:
    """Arrays of one run, times in seconds of the messages' header stamps."""

    t_est: np.ndarray
    q_est: np.ndarray
    t_true: np.ndarray
    q_true: np.ndarray
    t_cmd: np.ndarray
    qdot_cmd: np.ndarray
    goals: List[Tuple[float, np.ndarray]]
    """(time, p_d (5,)) of every goal received."""
    obstacles: List[Tuple[np.ndarray, float]]
    """The last obstacle set of the run: (centre (3,), radius) pairs."""
    image_count: int
    counts: Dict[str, int] = field(default_factory=dict)


def load_run(bag_path: str, names: Sequence[str]) -> RunData:
    """Read a run's topics from a rosbag2 bag (any storage rosbags reads)."""
    from geometry_msgs.msg import PoseStamped
    from rclpy.serialization import deserialize_message
    from rosbags.rosbag2 import Reader
    from sensor_msgs.msg import JointState
    from trunk_controller.controller import goal_from_pose
    from trunk_kinematics.ros_interface import (joint_state_vector, spheres_from_markers,
                                                stamp_to_seconds)
    from visualization_msgs.msg import MarkerArray

    est_t, est_q, true_t, true_q, cmd_t, cmd_v, goals = [], [], [], [], [], [], []
    obstacles: List[Tuple[np.ndarray, float]] = []
    counts: Dict[str, int] = {}
    image_count = 0
    with Reader(bag_path) as reader:
        for conn, _, raw in reader.messages():
            topic = conn.topic if conn.topic.startswith('/') else '/' + conn.topic
            counts[topic] = counts.get(topic, 0) + 1
            if topic.endswith('/image_raw'):  # every camera's
                image_count += 1
            elif topic in (TOPICS['estimate'], TOPICS['truth']):
                msg = deserialize_message(bytes(raw), JointState)
                q, problem = joint_state_vector(msg, names)
                if problem is None:
                    estimate = topic == TOPICS['estimate']
                    (est_t if estimate else true_t).append(stamp_to_seconds(msg.header.stamp))
                    (est_q if estimate else true_q).append(q)
            elif topic == TOPICS['command']:
                msg = deserialize_message(bytes(raw), JointState)
                v, problem = joint_state_vector(msg, names, 'velocity')
                if problem is None:
                    cmd_t.append(stamp_to_seconds(msg.header.stamp))
                    cmd_v.append(v)
            elif topic == TOPICS['goal']:
                msg = deserialize_message(bytes(raw), PoseStamped)
                p, o = msg.pose.position, msg.pose.orientation
                p_d, _ = goal_from_pose([p.x, p.y, p.z], [o.x, o.y, o.z, o.w])
                if p_d is not None:
                    goals.append((stamp_to_seconds(msg.header.stamp), p_d))
            elif topic == TOPICS['obstacles']:
                msg = deserialize_message(bytes(raw), MarkerArray)
                obstacles, _ = spheres_from_markers(msg)
    n = len(names)

    def arr(values, width):
        return np.asarray(values, dtype=float).reshape(-1, width)

    order_e = np.argsort(est_t, kind='stable')
    order_t = np.argsort(true_t, kind='stable')
    return RunData(
        t_est=np.asarray(est_t, float)[order_e], q_est=arr(est_q, n)[order_e],
        t_true=np.asarray(true_t, float)[order_t], q_true=arr(true_q, n)[order_t],
        t_cmd=np.asarray(cmd_t, float), qdot_cmd=arr(cmd_v, n), goals=goals,
        obstacles=obstacles, image_count=image_count, counts=counts)


def goal_at(goals: List[Tuple[float, np.ndarray]], t: np.ndarray) -> np.ndarray:
    """Return p_d in force at each time (the last goal received before it), (T, 5)."""
    out = np.full((len(t), 5), np.nan)
    if not goals:
        return out
    times = np.array([g[0] for g in goals])
    values = np.array([g[1] for g in goals])
    idx = np.searchsorted(times, t, side='right') - 1
    # A goal stamped slightly after the first states still applies from the start.
    idx = np.clip(idx, 0, None)
    out[:] = values[idx]
    return out


def clearance(model, q: np.ndarray, obstacles, body_radius: float,
              points_per_section: int = 10) -> float:
    """Return the body's minimum clearance to the obstacle spheres (m); inf if none."""
    if not obstacles:
        return math.inf
    centres, radii = obstacle_array(obstacles)
    return float(clearances(model.backbone(q, points_per_section), centres, radii,
                            body_radius).min())


def fit_log_slope(t: np.ndarray, e: np.ndarray, high: float = 0.5, low: float = 1e-2
                  ) -> Optional[float]:
    """
    Fit the slope of log ||e|| over the exponential phase.

    The phase runs from where ||e|| first falls below ``high * ||e(0)||`` to where it
    first falls below ``low * ||e(0)||`` (before the noise floor takes over).
    """
    if len(e) < 3 or not e[0] > 0:
        return None
    start = np.argmax(e < high * e[0])
    below = np.nonzero(e < low * e[0])[0]
    end = below[0] if below.size else len(e) - 1
    if end - start < 3:
        return None
    slope, _ = np.polyfit(t[start:end + 1], np.log(e[start:end + 1]), 1)
    return float(slope)


def converge_time(t: np.ndarray, ok: np.ndarray) -> Optional[float]:
    """Return the first time after which ``ok`` holds to the end, or None."""
    if len(ok) == 0 or not ok[-1]:
        return None
    bad = np.nonzero(~ok)[0]
    first = 0 if bad.size == 0 else bad[-1] + 1
    return float(t[first])


def analyse(run: RunData, cfg, lam: float, position_tol: float = 1e-3,
            angle_tol: float = math.radians(0.5), margin: float = 0.0) -> dict:
    """Compute the run's figures (a JSON-ready dict)."""
    model = cfg.model()
    out: dict = {'message_counts': run.counts, 'images': run.image_count,
                 'estimates': int(len(run.t_est)), 'commands': int(len(run.t_cmd)),
                 'lambda': lam, 'robot_length_m': model.total_length}
    if len(run.t_true) == 0 or not run.goals:
        out['error'] = 'the bag has no ground truth or no goal'
        return out
    t0 = run.t_true[0]
    p_true = np.array([model.task_pose(q) for q in run.q_true])
    pd_true = goal_at(run.goals, run.t_true)
    e_true = task_error(p_true, pd_true)
    en = np.linalg.norm(e_true, axis=1)
    pos_err = np.linalg.norm(e_true[:, :3], axis=1)
    ang_err = np.linalg.norm(e_true[:, 3:], axis=1)
    ok = (pos_err < position_tol) & (ang_err < angle_tol)
    tc = converge_time(run.t_true, ok)
    slope = fit_log_slope(run.t_true - t0, en)
    out.update({
        'goal': run.goals[-1][1].tolist(),
        'duration_s': float(run.t_true[-1] - t0),
        'initial_error_norm': float(en[0]),
        'final_error_norm': float(en[-1]),
        'final_position_error_mm': float(pos_err[-1] * 1e3),
        'final_direction_error_deg': float(math.degrees(ang_err[-1])),
        'converged': tc is not None,
        'time_to_converge_s': None if tc is None else float(tc - t0),
        'position_tol_mm': position_tol * 1e3,
        'angle_tol_deg': math.degrees(angle_tol),
        'log_error_slope': slope,
        'log_error_slope_over_minus_lambda': None if slope is None else -slope / lam,
    })
    if len(run.t_est):
        # estimation error: each estimate against the truth with the same stamp
        idx = np.searchsorted(run.t_true, run.t_est)
        idx = np.clip(idx, 0, len(run.t_true) - 1)
        same = np.abs(run.t_true[idx] - run.t_est) < 1e-6
        if same.any():
            tip_err, dir_err = [], []
            for qe, qt in zip(run.q_est[same], run.q_true[idx[same]]):
                Te, Tt = model.tip_frame(qe), model.tip_frame(qt)
                tip_err.append(np.linalg.norm(Te[:3, 3] - Tt[:3, 3]))
                dir_err.append(math.degrees(math.acos(np.clip(Te[:3, 2] @ Tt[:3, 2], -1, 1))))
            tip_err = np.array(tip_err)
            out.update({
                'estimates_matched_to_truth': int(same.sum()),
                'estimation_tip_error_mm_median': float(np.median(tip_err) * 1e3),
                'estimation_tip_error_mm_p95': float(np.percentile(tip_err, 95) * 1e3),
                'estimation_tip_error_percent_length_median':
                    float(np.median(tip_err) / model.total_length * 100),
                'estimation_direction_error_deg_median': float(np.median(dir_err)),
            })
    if run.obstacles:
        cl = np.array([clearance(model, q, run.obstacles, cfg.body_radius)
                       for q in run.q_true])
        out.update({'obstacles': [[*c.tolist(), r] for c, r in run.obstacles],
                    'min_clearance_m': float(cl.min()), 'clearance_margin_m': margin})
    return out


def make_plots(run: RunData, cfg, lam: float, summary: dict, out_dir: str,
               margin: float = 0.0) -> List[str]:
    """Write the PNG plots into ``out_dir``; return their paths."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    model = cfg.model()
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    if len(run.t_true) == 0 or not run.goals:
        return paths
    t0 = run.t_true[0]
    tt = run.t_true - t0
    p_true = np.array([model.task_pose(q) for q in run.q_true])
    pd = goal_at(run.goals, run.t_true)
    e_true = np.linalg.norm(task_error(p_true, pd), axis=1)
    te = run.t_est - t0
    p_est = np.array([model.task_pose(q) for q in run.q_est]) if len(te) else np.zeros((0, 5))
    e_est = (np.linalg.norm(task_error(p_est, goal_at(run.goals, run.t_est)), axis=1)
             if len(te) else np.zeros(0))

    def save(fig, name):
        path = os.path.join(out_dir, name)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.semilogy(tt, np.maximum(e_true, 1e-9), label='||e|| true')
    if len(te):
        ax.semilogy(te, np.maximum(e_est, 1e-9), label='||e|| estimated', alpha=0.7)
    ax.semilogy(tt, e_true[0] * np.exp(-lam * tt), 'k--',
                label=f'envelope ||e(0)|| exp(-{lam:g} t)')
    ax.set_xlabel('t (s)')
    ax.set_ylabel('||e|| (m, rad)')
    ax.set_ylim(max(1e-6, float(np.min(np.maximum(e_true, 1e-9))) / 3), e_true[0] * 3)
    ax.grid(True, which='both', alpha=0.3)
    ax.legend()
    ax.set_title('Task-space error [28] and the envelope [37]')
    save(fig, 'error_norm.png')

    labels = ['x (m)', 'y (m)', 'z (m)', 'theta_x (rad)', 'theta_y (rad)']
    fig, axes = plt.subplots(5, 1, figsize=(7, 9), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(tt, p_true[:, i], label='p true')
        if len(te):
            ax.plot(te, p_est[:, i], label='p estimated', alpha=0.7)
        ax.plot(tt, pd[:, i], 'k--', label='p_d')
        ax.set_ylabel(labels[i])
        ax.grid(alpha=0.3)
    axes[0].legend(loc='best', fontsize=8)
    axes[-1].set_xlabel('t (s)')
    save(fig, 'task_pose.png')

    n = model.n_joints
    names = model.joint_names()
    fig, axes = plt.subplots(n // 2, 2, figsize=(9, 2 * n // 2 + 1), sharex=True)
    axes = np.atleast_2d(axes)
    for j in range(n):
        ax = axes[j // 2, j % 2]
        ax.plot(tt, run.q_true[:, j], label='true')
        if len(te):
            ax.plot(te, run.q_est[:, j], label='estimated', alpha=0.7)
        ax.set_ylabel(names[j] + (' (rad)' if j % 2 == 0 else ' (1/m)'))
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    save(fig, 'joints.png')

    if len(te):
        idx = np.clip(np.searchsorted(run.t_true, run.t_est), 0, len(run.t_true) - 1)
        tip_e, dir_e = [], []
        for qe, qt in zip(run.q_est, run.q_true[idx]):
            Te, Tt = model.tip_frame(qe), model.tip_frame(qt)
            tip_e.append(np.linalg.norm(Te[:3, 3] - Tt[:3, 3]) * 1e3)
            dir_e.append(math.degrees(math.acos(np.clip(Te[:3, 2] @ Tt[:3, 2], -1, 1))))
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
        a1.plot(te, tip_e)
        a1.set_ylabel('tip position error (mm)')
        a1.grid(alpha=0.3)
        a2.plot(te, dir_e)
        a2.set_ylabel('tip direction error (deg)')
        a2.set_xlabel('t (s)')
        a2.grid(alpha=0.3)
        a1.set_title('Estimation error against ground truth')
        save(fig, 'estimation_error.png')

    fig = plt.figure(figsize=(7, 7))
    ax = fig.add_subplot(projection='3d')
    picks = np.unique(np.linspace(0, len(run.q_true) - 1, 5).astype(int))
    for k in picks:
        pts = model.backbone(run.q_true[k], 20)
        ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], lw=3, alpha=0.4 + 0.6 * k / picks[-1],
                label=f't = {tt[k]:.2f} s')
    goal = run.goals[-1][1]
    ax.scatter(*goal[:3], c='k', marker='*', s=120, label='goal')
    u, v = np.mgrid[0:2 * np.pi:16j, 0:np.pi:8j]
    for centre, radius in run.obstacles:
        ax.plot_surface(centre[0] + radius * np.cos(u) * np.sin(v),
                        centre[1] + radius * np.sin(u) * np.sin(v),
                        centre[2] + radius * np.cos(v), color='r', alpha=0.3)
    cam = -cfg.R0.T @ cfg.x0
    view = cfg.R0.T @ np.array([0.0, 0.0, 0.25])
    ax.scatter(*cam, c='b', marker='^', s=80, label='camera')
    ax.quiver(*cam, *view, color='b')
    ax.set_xlabel('x (m)')
    ax.set_ylabel('y (m)')
    ax.set_zlabel('z (m)')
    span = np.array([*[model.backbone(q, 5) for q in run.q_true[picks]]]).reshape(-1, 3)
    span = np.vstack([span, cam[None]])
    mid, half = span.mean(0), (span.max(0) - span.min(0)).max() / 2
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.legend(fontsize=8, loc='upper left')
    ax.set_title('Backbone (ground truth) in trunk_base')
    save(fig, 'backbone_3d.png')

    if run.obstacles:
        cl = np.array([clearance(model, q, run.obstacles, cfg.body_radius)
                       for q in run.q_true])
        fig, ax = plt.subplots(figsize=(7, 3.5))
        ax.plot(tt, cl * 1e3, label='minimum clearance')
        ax.axhline(margin * 1e3, color='k', ls='--', label='margin')
        ax.axhline(0.0, color='r', lw=0.8)
        ax.set_xlabel('t (s)')
        ax.set_ylabel('clearance (mm)')
        ax.grid(alpha=0.3)
        ax.legend()
        save(fig, 'clearance.png')
    return paths


def goal_windows(run: RunData, records: Optional[Sequence] = None) -> List[dict]:
    """
    Return each goal's time window in the run: index, p_d, start, end (s), outcome.

    From the main job's goal records (``trunk_system.monitor.GoalRecord``) when given;
    else from the goals in the bag, each lasting until the next one (the first from
    the run's first true state, the last to its end).
    """
    if len(run.t_true) == 0:
        return []
    t_first, t_last = float(run.t_true[0]), float(run.t_true[-1])
    if records:
        return [{'index': r.index, 'p_d': np.asarray(r.p_d, float), 'start': float(r.start),
                 'end': t_last if not math.isfinite(r.end) else float(r.end),
                 'outcome': None if r.outcome is None else r.outcome.value}
                for r in records]
    out = []
    for k, (t, p_d) in enumerate(run.goals):
        if k + 1 < len(run.goals) and np.array_equal(run.goals[k + 1][1], p_d):
            continue  # a republished goal
        out.append({'index': len(out), 'p_d': np.asarray(p_d, float),
                    'start': max(float(t), t_first) if out else t_first, 'outcome': None})
    for k, w in enumerate(out):
        w['end'] = out[k + 1]['start'] if k + 1 < len(out) else t_last
    return out


def frames_without_estimate(run: RunData, start: float = -math.inf,
                            end: float = math.inf) -> int:
    """Count the frames (true states) in [start, end) whose stamp got no estimate."""
    t = run.t_true[(run.t_true >= start) & (run.t_true < end)]
    if len(run.t_est) == 0:
        return int(len(t))
    idx = np.clip(np.searchsorted(run.t_est, t), 0, len(run.t_est) - 1)
    idx_lo = np.clip(idx - 1, 0, len(run.t_est) - 1)
    matched = (np.abs(run.t_est[idx] - t) < 1e-6) | (np.abs(run.t_est[idx_lo] - t) < 1e-6)
    return int((~matched).sum())


def estimation_errors(model, run: RunData, start: float = -math.inf,
                      end: float = math.inf) -> np.ndarray:
    """
    Return the tip position error (m) of each estimate in [start, end) against the truth.

    Each estimate is compared with the true state of the same stamp; estimates without
    one are left out. Shape (E,).
    """
    keep = (run.t_est >= start) & (run.t_est < end)
    t_est, q_est = run.t_est[keep], run.q_est[keep]
    if len(t_est) == 0 or len(run.t_true) == 0:
        return np.zeros(0)
    idx = np.clip(np.searchsorted(run.t_true, t_est), 0, len(run.t_true) - 1)
    same = np.abs(run.t_true[idx] - t_est) < 1e-6
    return np.array([np.linalg.norm(model.tip_frame(qe)[:3, 3] - model.tip_frame(qt)[:3, 3])
                     for qe, qt in zip(q_est[same], run.q_true[idx[same]])])


def analyse_goals(run: RunData, cfg, windows: List[dict], lam: float,
                  position_tol: float = 1e-3, angle_tol: float = math.radians(0.5),
                  hold: float = 0.2) -> List[dict]:
    """
    Compute the figures of each goal of a run (JSON-ready dicts, one per window).

    Per goal: the time to converge (from the goal's start to the first instant after
    which the true tip stays within tolerance for ``hold`` s, to the window's end),
    the final error (the last true state of the window), the estimation error (median
    and p95 of the tip position error, estimate against the truth of the same stamp),
    the minimum clearance, the frames without a valid estimate, the log-error slope.
    """
    model = cfg.model()
    out = []
    for k, w in enumerate(windows):
        # a window holds its start, not its end (the next goal's start), but the last
        # one holds the run's last state
        last = k + 1 == len(windows)
        sel = (run.t_true >= w['start']) & (
            (run.t_true <= w['end']) if last else (run.t_true < w['end']))
        t, q = run.t_true[sel], run.q_true[sel]
        row = {'index': w['index'], 'goal': w['p_d'].tolist(), 'outcome': w['outcome'],
               'start_s': w['start'], 'duration_s': w['end'] - w['start'],
               'frames': int(sel.sum()),
               'frames_without_estimate': frames_without_estimate(
                   run, w['start'], w['end'] + (1e-9 if last else 0.0))}
        if len(t) == 0:
            out.append(row)
            continue
        e = task_error(np.array([model.task_pose(x) for x in q]), w['p_d'])
        pos, ang = np.linalg.norm(e[:, :3], axis=1), np.linalg.norm(e[:, 3:], axis=1)
        ok = (pos < position_tol) & (ang < angle_tol)
        tc = converge_time(t, ok)
        # held until the window's end (the next goal's start: the sequencer moved on
        # once the hold time was reached there)
        held = tc is not None and max(t[-1], w['end']) - tc >= hold - 1e-9
        slope = fit_log_slope(t - t[0], np.linalg.norm(e, axis=1))
        row.update({
            'converged': bool(held),
            'time_to_converge_s': float(tc - w['start']) if held else None,
            'time_to_converge_over_lambda': float((tc - w['start']) * lam) if held else None,
            'final_position_error_mm': float(pos[-1] * 1e3),
            'final_direction_error_deg': float(math.degrees(ang[-1])),
            'log_error_slope_over_minus_lambda': None if slope is None else -slope / lam,
        })
        est = estimation_errors(model, run, w['start'],
                                w['end'] + (1e-9 if last else 0.0))
        if est.size:
            row.update({'estimation_tip_error_mm_median': float(np.median(est) * 1e3),
                        'estimation_tip_error_mm_p95': float(np.percentile(est, 95) * 1e3)})
        if run.obstacles:
            row['min_clearance_m'] = float(min(
                clearance(model, x, run.obstacles, cfg.body_radius) for x in q))
        out.append(row)
    return out


def goal_summary(run: RunData, cfg, lam: float, windows: List[dict], position_tol: float,
                 angle_tol: float, hold: float) -> dict:
    """
    Return the per-goal part of the summary, and the whole run's figures it implies.

    'goals' holds analyse_goals' rows; 'converged' is true when every goal converged;
    'time_to_converge_s' is the first goal's and the log-error slope is fitted on the
    first goal's window (the later goals start where the earlier ones ended).
    """
    rows = analyse_goals(run, cfg, windows, lam, position_tol, angle_tol, hold)
    if not rows:
        return {'goals': []}
    out = {'goals': rows, 'goal_count': len(rows),
           'converged': all(r.get('converged', False) for r in rows),
           'goals_converged': int(sum(bool(r.get('converged')) for r in rows)),
           'time_to_converge_s': rows[0].get('time_to_converge_s'),
           'log_error_slope_over_minus_lambda':
               rows[0].get('log_error_slope_over_minus_lambda'),
           'frames_without_estimate': frames_without_estimate(run)}
    return out


def write_movies(bag_path: str, run: RunData, cfg, out_dir: str,
                 video_fps: float = VIDEO_FPS) -> dict:
    """Write run_video.mp4 and backbone_3d.gif; return their summary entries."""
    from trunk_system.video import write_animation, write_video

    video = write_video(bag_path, run, cfg.model(), os.path.join(out_dir, 'run_video.mp4'),
                        fps=video_fps)
    out = {'video': None if video.path is None else os.path.basename(video.path),
           'video_frames': video.frames, 'video_fps': video.fps,
           'video_size': [video.width, video.height],
           'video_debug_images': video.debug_images}
    if video.path is None:
        out['video_note'] = video.reason
    gif = os.path.join(out_dir, 'backbone_3d.gif')
    frames = write_animation(run, cfg, gif)
    out['animation'] = os.path.basename(gif) if frames else None
    out['animation_frames'] = frames
    return out


def write_report(bag_path: str, out_dir: Optional[str] = None, params: Optional[str] = None,
                 beta: float = 1.0, margin: float = 0.0, extra: Optional[dict] = None,
                 position_tol: float = 1e-3, angle_tol: float = math.radians(0.5),
                 goal_records: Optional[Sequence] = None, hold: float = 0.2,
                 model_check: Optional[Tuple[Sequence[np.ndarray], Sequence, float]] = None
                 ) -> dict:
    """
    Analyse a bag, write the plots and summary.json; return the summary.

    ``goal_records`` (the main job's sequence) set the goals' windows; without them
    the bag's goals do. ``model_check`` = (goals, obstacles, time limit per goal)
    also runs the scenario on the model alone with and without the obstacle subtask
    (``trunk_system.scenario.subtask_comparison``) into ``model_only``.
    """
    from trunk_kinematics import RobotConfig

    cfg = RobotConfig.from_yaml(params)
    out_dir = out_dir or os.path.dirname(os.path.abspath(bag_path))
    run = load_run(bag_path, cfg.model().joint_names())
    summary = analyse(run, cfg, beta, position_tol=position_tol, angle_tol=angle_tol,
                      margin=margin)
    summary.update(goal_summary(run, cfg, beta, goal_windows(run, goal_records),
                                position_tol, angle_tol, hold))
    if model_check is not None:
        from trunk_system.scenario import subtask_comparison

        goals, obstacles, time_limit = model_check
        summary['model_only'] = subtask_comparison(
            params, goals, obstacles, time_limit, position_tol=position_tol,
            angle_tol=angle_tol, hold=hold)
    if extra:
        summary.update(extra)
    summary['plots'] = [os.path.basename(p)
                        for p in make_plots(run, cfg, beta, summary, out_dir, margin)]
    summary.update(write_movies(bag_path, run, cfg, out_dir))
    summary['bag'] = os.path.abspath(bag_path)
    with open(os.path.join(out_dir, 'summary.json'), 'w', encoding='utf-8') as f:
        json.dump(summary, f, indent=2, sort_keys=True)
    return summary


def main(argv=None) -> int:
    """Command line: write the report of one bag."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('bag', help='rosbag2 folder')
    parser.add_argument('--out', help='output folder (default: beside the bag)')
    parser.add_argument('--params', help='parameters YAML (default: the Elephant Trunk)')
    parser.add_argument('--beta', type=float, default=1.0,
                        help='the controller gain lambda = min(beta) for the envelope')
    parser.add_argument('--margin', type=float, default=0.0,
                        help='clearance margin of the controller (m), for the plot')
    args = parser.parse_args(argv)
    if not os.path.exists(args.bag):
        print(f'no such bag: {args.bag}', file=sys.stderr)
        return 2
    summary = write_report(args.bag, args.out, args.params, args.beta, args.margin)
    print(json.dumps({k: v for k, v in summary.items() if not isinstance(v, (list, dict))},
                     indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
