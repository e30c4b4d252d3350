#!/usr/bin/env python3
"""
Time per frame set of the shape estimator's work (tracking + fit + filter), 256 x 256.

Renders a smooth trajectory through bent shapes of the default workspace with the
simulator's cameras (noise 1 grey level), then runs ``trunk_vision.pipeline.
VisionPipeline`` on each frame set as the shape estimator node does (after a cold
start on the first): the markers tracked from the filter's prediction in every
camera, undistorted, the warm-started joint fit, the filter's correction. Times
(medians and p99 over --frames frame sets) for the first design's single camera
(one_camera.yaml), the same through a real lens's distortion, and for one, two, three
and four cameras of the default set, so the cost of each extra camera shows. For
reference: a full-frame detection of one image and a cold start. Each row also gives
the machine's speed just before it (trunk_system.speed_probe).

Usage: python src/bench_vision.py [--frames 1000]
"""

import argparse
import dataclasses
import sys
import time

import numpy as np
from trunk_kinematics import one_camera_config_path, RobotConfig
from trunk_sim.camera import CameraRig
from trunk_system.speed_probe import probe_us
from trunk_vision.detection import MarkerDetector
from trunk_vision.pipeline import VisionPipeline

REAL_LENS = (0.12136925618707872, -1.0854664722560681, 1.1786843796668460e-04,
             -4.6240686046485508e-04, 2.9542589406810080)
"""A real camera's plumb_bob k1, k2, p1, p2, k3: OpenCV's tutorial camera
(trunk_vision/test/data/real_photos/tutorial_camera_charuco.yml), whose photographs the
detection tests use. The simulated cameras have none, and a real one always has some."""


def _trajectory(model, frames: int, rate: float, seed: int) -> np.ndarray:
    """Return q at each frame: a smooth sweep between random bent shapes, (F, 2N)."""
    rng = np.random.default_rng(seed)
    knots = [model.sample_q(rng, 0.5) for _ in range(4)]
    out = []
    per = max(1, frames // (len(knots) - 1))
    for a, b in zip(knots[:-1], knots[1:]):
        for u in np.linspace(0.0, 1.0, per, endpoint=False):
            w = 0.5 - 0.5 * np.cos(np.pi * u)
            out.append((1.0 - w) * a + w * b)
    while len(out) < frames:
        out.append(knots[-1])
    return np.array(out[:frames])


def _time_pipeline(cfg: RobotConfig, cameras, qs: np.ndarray, rate: float, seed: int):
    """Return per frame set the pipeline's time (ms) and how many were estimated."""
    sub = RobotConfig.from_parameters(dict(cfg.extra, camera_names=list(cameras))) \
        if not cfg.legacy_camera else cfg
    rig = CameraRig.from_config(sub, noise_sigma=1.0, seed=seed)
    images = [{n: r.image for n, r in rig.render_all(q, labels=False).items()} for q in qs]
    pipeline = VisionPipeline.from_config(sub)
    pipeline.step(0.0, images[0])                    # the cold start
    times, estimated = [], 0
    dt = 1.0 / rate
    for k in range(1, len(qs)):
        t = k * dt
        pipeline.add_command(t - dt, (qs[k] - qs[k - 1]) / dt)
        t0 = time.perf_counter()
        out = pipeline.step(t, images[k])
        times.append((time.perf_counter() - t0) * 1e3)
        estimated += out.q is not None
    return np.array(times), estimated


def main(argv=None) -> int:
    """Render, then time the pipeline per frame set for each camera count."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0].strip())
    parser.add_argument('--frames', type=int, default=1000)
    parser.add_argument('--rate', type=float, default=955.0,
                        help='frame rate of the trajectory (Hz)')
    parser.add_argument('--seed', type=int, default=4)
    args = parser.parse_args(argv)
    cfg = RobotConfig.from_yaml()
    one = RobotConfig.from_yaml(one_camera_config_path())
    model = cfg.model()
    print(f'{args.frames} frame sets of a smooth motion at {args.rate:g} Hz through bent '
          'shapes (|kappa l| <= 0.5 rad), 256 x 256, noise 1 grey level; per frame set: '
          'tracking in every camera, undistortion, the warm fit, the filter\n')
    print('| cameras | median (ms) | p99 (ms) | per extra camera (ms, median) '
          '| frame sets estimated | machine probe just before (us) |')
    print('|---|---|---|---|---|---|')
    # the first design's camera sees its four flags only in parts of the workspace: the
    # move from home to the goal of the real-time benchmark's single camera
    from trunk_system.bench_loop import ONE_CAMERA_GOAL_Q
    u = np.linspace(0.0, 1.0, args.frames)[:, None]
    qs_one = (0.5 - 0.5 * np.cos(np.pi * u)) * np.array(ONE_CAMERA_GOAL_Q)[None, :]
    probe = probe_us()
    t, n = _time_pipeline(one, ['camera'], qs_one, args.rate, args.seed)
    print(f'| the single camera of one_camera.yaml (flags; home to a goal 0.22 m away) '
          f'| {np.median(t):.3f} | {np.percentile(t, 99):.3f} | - '
          f'| {n} / {len(t)} | {probe:.0f} |', flush=True)
    lens = dataclasses.replace(one, cameras=tuple(c.replace(distortion=REAL_LENS)
                                                  for c in one.cameras))
    probe = probe_us()
    t, n = _time_pipeline(lens, ['camera'], qs_one, args.rate, args.seed)
    print(f"| the same through a real lens's distortion (REAL_LENS) "
          f'| {np.median(t):.3f} | {np.percentile(t, 99):.3f} | - '
          f'| {n} / {len(t)} | {probe:.0f} |', flush=True)
    qs = _trajectory(model, args.frames, args.rate, args.seed)
    base = None
    for k in range(1, len(cfg.cameras) + 1):
        names = cfg.camera_names[:k]
        probe = probe_us()
        t, n = _time_pipeline(cfg, names, qs, args.rate, args.seed)
        med = float(np.median(t))
        extra = '-' if base is None else f'{(med - base) / (k - 1):+.3f}'
        base = med if base is None else base
        print(f"| {', '.join(names)} (collars) | {med:.3f} | {np.percentile(t, 99):.3f} "
              f'| {extra} | {n} / {len(t)} | {probe:.0f} |', flush=True)
    # for reference
    rig = CameraRig.from_config(cfg, noise_sigma=1.0, seed=args.seed)
    frames = [rig.render_all(q, labels=False) for q in qs[:200]]
    detector = MarkerDetector(cfg.markers.dictionary, cfg.markers.ids)
    probe_full = probe_us()
    full = []
    for f in frames:
        t0 = time.perf_counter()
        detector.detect(f['cam0'].image)
        full.append((time.perf_counter() - t0) * 1e3)
    probe_cold = probe_us()
    cold = []
    for f in frames[:30]:
        pipeline = VisionPipeline.from_config(cfg)
        t0 = time.perf_counter()
        pipeline.step(0.0, {n: r.image for n, r in f.items()})
        cold.append((time.perf_counter() - t0) * 1e3)
    print('\n| for reference | median (ms) | p99 (ms) | machine probe just before (us) |')
    print('|---|---|---|---|')
    print(f'| full-frame detection of one image (the search for lost markers) '
          f'| {np.median(full):.3f} | {np.percentile(full, 99):.3f} | {probe_full:.0f} |')
    print(f'| a cold start, four cameras (detection + grid search + fit) '
          f'| {np.median(cold):.3f} | {np.percentile(cold, 99):.3f} | {probe_cold:.0f} |')
    print('\nThe probe (trunk_system.speed_probe) is a fixed workload timed on this '
          "process's CPU: the hour's speed, lower is faster.")
    return 0


if __name__ == '__main__':
    sys.exit(main())
