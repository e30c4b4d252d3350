"""wrap_angle: the one angle wrap of the workspace."""

import numpy as np
from numpy.testing import assert_allclose, assert_array_equal
from trunk_kinematics import wrap_angle


def test_wrap_angle_range_and_exact_in_range_values():
    a = np.array([np.pi, -np.pi, 3 * np.pi + 0.1, -2.5 * np.pi, 0.2, 1e-17, 7.0])
    w = wrap_angle(a)
    assert_allclose(w, [np.pi, np.pi, -np.pi + 0.1, -0.5 * np.pi, 0.2, 1e-17,
                        7.0 - 2 * np.pi], atol=1e-12)
    assert np.all((w > -np.pi) & (w <= np.pi))
    # values already in (-pi, pi] come back bit for bit (no pi - mod(pi - a) rounding)
    inside = np.array([0.1, -3.0, 3.1, 1e-300, np.pi])
    assert_array_equal(wrap_angle(inside), inside)
    assert wrap_angle(4.0).shape == ()


def test_the_compiled_wrap_is_the_same_wrap():
    from trunk_kinematics.kernels import wrap_scalar
    rng = np.random.default_rng(0)
    a = np.concatenate([rng.uniform(-40.0, 40.0, 2000),
                        [np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 0.0, 1e-300, 2 * np.pi]])
    assert_array_equal([wrap_scalar(float(v)) for v in a], wrap_angle(a))
