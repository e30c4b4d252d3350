"""
A fixed compiled workload that tells how fast a core of this machine is right now.

The shared machines these benchmarks run on change speed within minutes: the same
tracking kernel, alone on a core, took 141 us and then 92 us a minute apart in one
process (2026-12-22), and the closed loop at the camera's rate follows such swings as
much as it follows the code. ``bench_loop`` times this workload on the estimator's
CPU before and after each case, so that a table says how fast the machine was when
each row was measured. The workload is this module's own and never changes with the
project's code: bilinear samples of a fixed image along fixed lines, with the
float32 rounding and the running sums of the tracker's edge profiles (memory reads,
branches and floating point, in about the tracker's proportions). It repeats the
arithmetic of ``trunk_vision.kernels``' bilinear sampling on purpose instead of
calling it, so that a change to the tracker never changes the probe.
"""

import time
from typing import Sequence

from numba import njit
import numpy as np

from trunk_kinematics.affinity import available_cpus, pin_thread

_IMAGE_SIDE = 256
_LINES = 200
_SAMPLES = 15


@njit(cache=True)
def _workload(img, starts, dirs, steps):
    """Sample every line bilinearly; return the sum of the profiles' positive steps."""
    h, w = img.shape
    total = 0.0
    for k in range(starts.shape[0]):
        prev = 0.0
        for o in range(steps.shape[0]):
            x = min(max(starts[k, 0] + steps[o] * dirs[k, 0], 0.0), w - 1.0)
            y = min(max(starts[k, 1] + steps[o] * dirs[k, 1], 0.0), h - 1.0)
            x0 = min(int(x), w - 2)
            y0 = min(int(y), h - 2)
            fx = x - x0
            fy = y - y0
            a = float(img[y0, x0])
            b = float(img[y0, x0 + 1])
            c = float(img[y0 + 1, x0])
            d = float(img[y0 + 1, x0 + 1])
            top = a + fx * (b - a)
            val = float(np.float32(top + fy * (c + fx * (d - c) - top)))
            if o > 0 and val > prev:
                total += val - prev
            prev = val
    return total


def _inputs():
    rng = np.random.default_rng(11)
    img = rng.integers(0, 256, (_IMAGE_SIDE, _IMAGE_SIDE)).astype(np.uint8)
    starts = rng.uniform(8.0, _IMAGE_SIDE - 8.0, (_LINES, 2))
    angle = rng.uniform(0.0, 2.0 * np.pi, _LINES)
    dirs = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    steps = np.linspace(-1.75, 1.75, _SAMPLES)
    return img, starts, dirs, steps


def probe_us(cpus: Sequence[int] = (), calls: int = 300) -> float:
    """
    Return the workload's median time per call (us) on ``cpus`` (empty: where it runs).

    The calling thread runs on ``cpus`` for the measurement and then on the CPUs it had.
    About ``calls`` times 30 us on this project's machines, after a first call that
    loads (or, the first time, compiles and caches) the machine code.
    """
    args = _inputs()
    before = available_cpus() if cpus else None
    if cpus:
        pin_thread(cpus)
    try:
        _workload(*args)
        times = np.empty(calls)
        for i in range(calls):
            t0 = time.perf_counter()
            _workload(*args)
            times[i] = time.perf_counter() - t0
    finally:
        if before:
            pin_thread(before)
    return float(np.median(times) * 1e6)


def probe_line(before_us: float, after_us: float) -> str:
    """Return the line a benchmark prints on the probe it timed before and after itself."""
    return (f'machine speed probe (trunk_system.speed_probe, us per call, lower is faster): '
            f'{before_us:.0f} before, {after_us:.0f} after')
