"""
Coverage and accuracy of the shape estimate on rendered images, per camera set.

For N random shapes of the default workspace (|kappa l| <= workspace_bend, any
twist), rendered at 256 x 256 with pixel noise (default 1 grey level), every camera
set below detects its markers (full-frame ``MarkerDetector.detect``), undistorts them
and estimates q from a cold start (``MultiCameraEstimator``, refined): the share of
shapes whose every section end is determined (``end_valid``), and the tip error over
ALL shapes, a shape that is not determined counting as a miss (an infinite error), so
the median and the p95 are of every shape. Rows: the first design's single camera
with its flags (one_camera.yaml), each camera of the default set alone (with the
collars), and the default set. Also the per-corner error of the detector against the
true corners of the markers the simulator reports seen, for the default set.

Usage: python src/eval_vision.py [--n 1000] [--seed 1] [--noise 1.0]
"""

import argparse
import sys
import time
from typing import Dict, List

import numpy as np
from trunk_kinematics import one_camera_config_path, RobotConfig
from trunk_sim.camera import CameraRig
from trunk_vision import MultiCameraEstimator
from trunk_vision.detection import corner_sigmas, MarkerDetector


def _row(name: str, tips: List[float], determined: int, n: int, markers: float,
         length: float) -> str:
    tip = np.array(tips) * 1e3
    with np.errstate(invalid='ignore'):     # misses are inf: a percentile among them is inf
        med, p95 = (float(np.percentile(tip, p)) for p in (50, 95))
    med, p95 = (v if np.isfinite(v) else np.inf for v in (med, p95))
    pct = 100.0 / (length * 1e3)

    def fmt(v, scale=1.0, digits=3):
        return 'miss' if not np.isfinite(v) else f'{v * scale:.{digits}f}'
    return (f'| {name} | {100.0 * determined / n:.1f} % | {markers:.1f} | {fmt(med)} '
            f'| {fmt(p95)} | {fmt(med, pct, 4)} | {fmt(p95, pct, 4)} |')


def _evaluate(cfg: RobotConfig, qs, noise: float, seed: int, sets: Dict[str, List[str]],
              corner_errors=None, label: str = '') -> List[tuple]:
    """Render every shape once with all cameras; estimate with each camera set."""
    model = cfg.model()
    rig = CameraRig.from_config(cfg, noise_sigma=noise, seed=seed)
    detector = MarkerDetector(cfg.markers.dictionary, cfg.markers.ids)
    by_set = {name: MultiCameraEstimator(model, [cfg.camera(c) for c in cams], cfg.markers,
                                         cfg.q_ref) for name, cams in sets.items()}
    stats = {name: {'tips': [], 'determined': 0, 'markers': 0} for name in sets}
    by_set_sigma = next(iter(by_set.values())).corner_sigma
    t0 = time.time()
    for i, q in enumerate(qs):
        frames = rig.render_all(q)
        obs, sigmas = {}, {}
        for cam in cfg.cameras:
            det = detector.detect(frames[cam.name].image)
            obs[cam.name] = {m: cam.undistort_pixels(c) for m, c in det.corners.items()}
            sigmas[cam.name] = corner_sigmas(det, by_set_sigma)
            if corner_errors is not None:
                seen = frames[cam.name].seen()
                for m, c in det.corners.items():
                    if seen.get(m):
                        corner_errors.extend(np.linalg.norm(c - frames[cam.name].corners[m],
                                                            axis=1))
        tip_true = model.tip_frame(q)[:3, 3]
        for name, cams in sets.items():
            est = by_set[name]
            est.reset()
            sub = {c: obs[c] for c in cams}
            r = est.estimate_full(sub, sigmas=sigmas)
            st = stats[name]
            st['markers'] += sum(len(v) for v in sub.values())
            if r.end_valid.all():
                st['determined'] += 1
                st['tips'].append(float(np.linalg.norm(model.tip_frame(r.q)[:3, 3]
                                                       - tip_true)))
            else:
                st['tips'].append(np.inf)
        if (i + 1) % 100 == 0:
            print(f'  {label}{i + 1}/{len(qs)} shapes ({time.time() - t0:.0f} s)',
                  file=sys.stderr, flush=True)
    return [(name, st['tips'], st['determined'], len(qs), st['markers'] / len(qs))
            for name, st in stats.items()]


def main(argv=None) -> int:
    """Render, detect, estimate and tabulate coverage and accuracy per camera set."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0].strip())
    parser.add_argument('--n', type=int, default=1000, help='random shapes')
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--noise', type=float, default=1.0, help='pixel noise (grey levels)')
    args = parser.parse_args(argv)
    cfg = RobotConfig.from_yaml()
    one = RobotConfig.from_yaml(one_camera_config_path())
    model = cfg.model()
    rng = np.random.default_rng(args.seed)
    qs = [model.sample_q(rng, cfg.workspace_bend) for _ in range(args.n)]
    rows = _evaluate(one, qs, args.noise, args.seed,
                     {"first design's single camera, flags (one_camera.yaml)": ['camera']},
                     label='single camera: ')
    corner_errors: List[float] = []
    sets = {f'{c} alone, collars': [c] for c in cfg.camera_names}
    sets[f"default set ({', '.join(cfg.camera_names)}), collars"] = cfg.camera_names
    rows += _evaluate(cfg, qs, args.noise, args.seed, sets, corner_errors,
                      label='default cameras: ')
    length = model.total_length
    print(f'\n{args.n} random shapes, |kappa l| <= {cfg.workspace_bend} rad, any twist; '
          f'256 x 256 images, noise {args.noise:g} grey level; cold-start refined fit; '
          f'length {length:.2f} m; a shape not determined counts as a miss\n')
    print('| cameras | every section end determined | markers seen per shape '
          '| tip err median (mm) | tip err p95 (mm) | median (% length) | p95 (% length) |')
    print('|---|---|---|---|---|---|---|')
    for name, tips, determined, n, markers in rows:
        print(_row(name, tips, determined, n, markers, length))
    e = np.array(corner_errors)
    if e.size:
        print(f'\ncorner error of the detector against the true corners (default set, markers '
              f'the simulator reports seen): median {np.median(e):.3f} px, p90 '
              f'{np.percentile(e, 90):.3f} px over {e.size} corners')
    return 0


if __name__ == '__main__':
    sys.exit(main())
