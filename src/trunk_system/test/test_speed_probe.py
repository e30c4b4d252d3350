"""The machine speed probe: its workload is what it says, and it leaves the CPUs as found."""

import math
import os

import numpy as np
from trunk_system import speed_probe


def test_the_workload_sums_the_positive_steps_of_bilinear_profiles():
    img, starts, dirs, steps = speed_probe._inputs()
    x = np.clip(starts[:, :1] + steps[None, :] * dirs[:, :1], 0.0, img.shape[1] - 1.0)
    y = np.clip(starts[:, 1:] + steps[None, :] * dirs[:, 1:], 0.0, img.shape[0] - 1.0)
    x0 = np.minimum(x.astype(int), img.shape[1] - 2)
    y0 = np.minimum(y.astype(int), img.shape[0] - 2)
    fx, fy = x - x0, y - y0
    f = img.astype(float)
    top = f[y0, x0] + fx * (f[y0, x0 + 1] - f[y0, x0])
    val = (top + fy * (f[y0 + 1, x0] + fx * (f[y0 + 1, x0 + 1] - f[y0 + 1, x0]) - top))
    val = val.astype(np.float32).astype(float)
    expected = np.maximum(np.diff(val, axis=1), 0.0).sum()
    assert expected > 1e4
    assert math.isclose(speed_probe._workload(img, starts, dirs, steps), expected,
                        rel_tol=1e-12)


def test_the_probe_times_on_the_cpus_given_and_restores_the_thread_s_own():
    before = os.sched_getaffinity(0)
    us = speed_probe.probe_us([min(before)], calls=20)
    assert math.isfinite(us) and us > 0.0
    assert os.sched_getaffinity(0) == before
    line = speed_probe.probe_line(31.6, 42.4)
    assert '32 before' in line and '42 after' in line
