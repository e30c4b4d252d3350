#!/usr/bin/env python3
"""
Accuracy of trunk_vision on images rendered by trunk_sim (the issue 4 table).

For >= 200 random q in the default workspace (|kappa l| <= workspace_bend), rendered
by the default 256 x 256 camera at pixel noise sigma 0, 0.5, 1 and 2 grey levels, and
for the true corners with 0.5 px Gaussian corner noise, both methods
(homography, refined): errors of q (phi in rad, kappa in 1/m, over valid sections),
tip position (mm and % of the robot's length) and tip direction (deg), over the
frames whose tip position is estimated valid (end_valid); plus the share of such
frames and the valid sections per frame. Also the
per-corner error of the detector (ours, ArUco's raw, cv2.cornerSubPix) against the
true corners of the plates the simulator reports seen. Prints markdown tables.

Usage: python src/eval_vision.py [--n 200] [--seed 1] [--bend RAD]
"""

import argparse
import sys
import time

import cv2
import numpy as np
from trunk_kinematics import RobotConfig
from trunk_sim.camera import TrunkCamera
from trunk_vision import ShapeEstimator
from trunk_vision.detection import MarkerDetector


def _angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


def main() -> None:
    """Render, detect, estimate and tabulate the errors."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--n', type=int, default=200)
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--bend', type=float, default=None,
                        help='|kappa l| bound of the random shapes (rad); default workspace')
    args = parser.parse_args()
    cfg = RobotConfig.from_yaml()
    model = cfg.model()
    length = model.total_length
    rng = np.random.default_rng(args.seed)
    bend = cfg.workspace_bend if args.bend is None else args.bend
    qs = [model.sample_q(rng, bend) for _ in range(args.n)]
    est = ShapeEstimator(model, cfg.K, cfg.R0, cfg.x0, cfg.marker_size, cfg.marker_offset,
                         q_ref=cfg.q_ref)
    detector = MarkerDetector(ids=range(1, model.n_sections + 1))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    rows = []
    corner_err = {'ours': [], 'aruco raw': [], 'cornerSubPix': []}
    conditions = [('image', 0.0), ('image', 0.5), ('image', 1.0), ('image', 2.0),
                  ('corners seen', 0.5), ('corners visible', 0.5)]
    t_start = time.time()
    for kind, sigma in conditions:
        cam = TrunkCamera.from_config(cfg, noise_sigma=sigma if kind == 'image' else 0.0,
                                      seed=args.seed)
        stats = {m: {'phi': [], 'kappa': [], 'tip': [], 'dir': [], 'valid': 0, 'all': 0,
                     'sections': 0}
                 for m in ('homography', 'refined')}
        plates_used = []
        for i, q in enumerate(qs):
            frame = cam.render_frame(q)
            if kind == 'image':
                det = detector.detect(frame.image)
                corners = det.corners
                if sigma == 1.0:
                    for s, c in det.corners.items():
                        if not frame.seen()[s]:
                            continue
                        t = frame.corners[s]
                        corner_err['ours'] += list(np.linalg.norm(c - t, axis=1))
                        corner_err['aruco raw'] += list(
                            np.linalg.norm(det.raw_corners[s] - t, axis=1))
                        sp = cv2.cornerSubPix(
                            frame.image, det.raw_corners[s].astype(np.float32).reshape(
                                -1, 1, 2), (3, 3), (-1, -1), crit).reshape(4, 2)
                        corner_err['cornerSubPix'] += list(np.linalg.norm(sp - t, axis=1))
            else:
                which = frame.seen() if kind == 'corners seen' else frame.visible
                corners = {s: c + rng.normal(0.0, sigma, c.shape)
                           for s, c in frame.corners.items() if which[s]}
            plates_used.append(len(corners))
            T_true = model.frames(q)
            for method in ('homography', 'refined'):
                est.reset()
                r = est.estimate_full(corners, method=method)
                st = stats[method]
                st['all'] += 1
                if r.valid.any():
                    ok = r.valid
                    dphi = np.abs(np.angle(np.exp(1j * (r.q[0::2] - q[0::2]))))[ok]
                    # twist of a straight section is not defined: only |kappa l| > 0.05
                    bent = np.abs(q[1::2] * model.section_lengths)[ok] > 0.05
                    st['phi'] += list(dphi[bent])
                    st['kappa'] += list(np.abs(r.q[1::2] - q[1::2])[ok])
                st['sections'] += int(r.valid.sum())
                if not r.end_valid[-1]:
                    continue
                st['valid'] += 1
                T = model.frames(r.q)
                st['tip'].append(np.linalg.norm(T[-1, :3, 3] - T_true[-1, :3, 3]))
                st['dir'].append(_angle_deg(T[-1, :3, 2], T_true[-1, :3, 2]))
            if (i + 1) % 50 == 0:
                print(f'  {kind} sigma {sigma}: {i + 1}/{len(qs)} '
                      f'({time.time() - t_start:.0f} s)', file=sys.stderr, flush=True)
        for method, st in stats.items():
            rows.append((kind, sigma, method, st, float(np.mean(plates_used))))

    print(f'\n## trunk_vision accuracy: {args.n} random q, |kappa l| <= '
          f'{bend} rad, 256x256 default camera, length {length:.2f} m\n')
    print('| input | noise | method | frames with tip valid | plates/frame | valid sections/frame '
          '| phi err med (rad) | kappa err med (1/m) | tip err med (mm) | tip err p90 (mm) '
          '| tip err med (% L) | tip dir med (deg) |')
    print('|---|---|---|---|---|---|---|---|---|---|---|---|')
    for kind, sigma, method, st, plates in rows:
        unit = 'grey' if kind == 'image' else 'px'
        tip = np.array(st['tip']) * 1e3
        med = (lambda a: float(np.median(a)) if len(a) else float('nan'))
        p90 = float(np.percentile(tip, 90)) if tip.size else float('nan')
        print(f"| {kind} | {sigma} {unit} | {method} | {st['valid']}/{st['all']} "
              f"| {plates:.2f} | {st['sections'] / st['all']:.2f} "
              f"| {med(st['phi']):.4f} | {med(st['kappa']):.4f} "
              f'| {med(tip):.2f} | {p90:.2f} | {med(tip) / (length * 1e3) * 100:.3f} '
              f"| {med(st['dir']):.2f} |")
    print('\n## per-corner error against the true corners (image noise 1 grey level, '
          'plates the simulator reports seen)\n')
    print('| corners | n | median (px) | p90 (px) |')
    print('|---|---|---|---|')
    for name, errs in corner_err.items():
        e = np.array(errs)
        if e.size:
            print(f'| {name} | {e.size} | {np.median(e):.3f} | {np.percentile(e, 90):.3f} |')


if __name__ == '__main__':
    main()
