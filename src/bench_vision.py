#!/usr/bin/env python3
"""
Time per frame of trunk_vision (detection + estimate) at 256 x 256.

Renders a smooth trajectory with trunk_sim's default camera (noise 1 grey level) and
then times, per frame, the detector (tracking mode: MarkerDetector.track from the last
frame's corners, a full-frame detect when a plate was lost) and the estimator
(warm-started from the previous frame). Prints median and p99 of each part and of the
total, for both methods; and, for reference, the untracked full-frame detector and a
cold start.

Usage: python src/bench_vision.py [--frames 500]
"""

import argparse
import time

import numpy as np
from trunk_kinematics import RobotConfig
from trunk_sim.camera import TrunkCamera
from trunk_vision import ShapeEstimator
from trunk_vision.detection import MarkerDetector


def _stats(name, ms):
    ms = np.asarray(ms)
    print(f'| {name} | {np.median(ms):.3f} | {np.percentile(ms, 99):.3f} |')


def main() -> None:
    """Render, then time detection and estimation per frame."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--frames', type=int, default=500)
    args = parser.parse_args()
    cfg = RobotConfig.from_yaml()
    model = cfg.model()
    cam = TrunkCamera.from_config(cfg, noise_sigma=1.0, seed=3)
    # a slow smooth motion about a near-straight shape whose four plates are all seen
    # (the default camera sees few plates of strongly bent shapes), and a second run
    # through bent shapes where plates hide each other
    rng = np.random.default_rng(4)
    probe = MarkerDetector(ids=range(1, model.n_sections + 1))
    for _ in range(500):
        q_c = model.sample_q(rng, 0.25)
        if len(probe.detect(cam.render(q_c)).corners) == model.n_sections:
            break
    t = np.linspace(0.0, 2.0 * np.pi, args.frames)
    d_a = np.array([0.05, 0.2, -0.05, 0.2, 0.05, -0.2, 0.05, 0.3])
    d_b = np.array([0.02, -0.1, 0.03, 0.2, -0.02, 0.2, 0.05, -0.2])
    images = [cam.render(q_c + np.sin(ti) * d_a + (1 - np.cos(ti)) * d_b) for ti in t]
    print(f'{args.frames} frames 256x256, noise 1 grey level')
    for method in ('refined', 'homography'):
        est = ShapeEstimator(model, cfg.K, cfg.R0, cfg.x0, cfg.marker_size,
                             cfg.marker_offset, q_ref=cfg.q_ref, method=method)
        det = MarkerDetector(ids=range(1, model.n_sections + 1))
        t_det, t_est, t_all, plates, iters = [], [], [], [], []
        last = {}
        for img in images:
            t0 = time.perf_counter()
            d = det.track(img, last) if len(last) == model.n_sections else det.detect(img)
            last = d.corners
            t1 = time.perf_counter()
            r = est.estimate_full(d.corners)
            t2 = time.perf_counter()
            t_det.append((t1 - t0) * 1e3)
            t_est.append((t2 - t1) * 1e3)
            t_all.append((t2 - t0) * 1e3)
            plates.append(len(d.corners))
            iters.append(r.iterations)
        print(f'\n### method {method} (tracking, warm start); plates/frame '
              f'{np.mean(plates):.2f}, evaluations/frame {np.mean(iters):.1f}\n')
        print('| part | median (ms) | p99 (ms) |')
        print('|---|---|---|')
        _stats('detection (ArUco + edge refinement)', t_det)
        _stats('estimate', t_est)
        _stats('total', t_all)
    det = MarkerDetector(ids=range(1, model.n_sections + 1))
    raw = MarkerDetector(ids=range(1, model.n_sections + 1), refine=False)
    est = ShapeEstimator(model, cfg.K, cfg.R0, cfg.x0, cfg.marker_size, cfg.marker_offset,
                         q_ref=cfg.q_ref)
    full, aruco, cold = [], [], []
    for img in images[::5]:
        t0 = time.perf_counter()
        d = det.detect(img)
        t1 = time.perf_counter()
        raw.detect(img)
        t2 = time.perf_counter()
        est.reset()
        est.estimate_full(d.corners)
        t3 = time.perf_counter()
        full.append((t1 - t0) * 1e3)
        aruco.append((t2 - t1) * 1e3)
        cold.append((t3 - t2) * 1e3)
    print('\n### for reference\n')
    print('| part | median (ms) | p99 (ms) |')
    print('|---|---|---|')
    _stats('full-frame detection with refinement', full)
    _stats('full-frame ArUco only', aruco)
    _stats('refined estimate, cold start (grid search)', cold)


if __name__ == '__main__':
    main()
