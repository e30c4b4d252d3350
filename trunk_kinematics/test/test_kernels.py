"""The compiled section functions against their closed forms and their series at 0."""

import numpy as np
from numpy.testing import assert_allclose
from trunk_kinematics import kernels, TrunkModel, warm_up


def test_section_functions_match_closed_forms_and_derivatives():
    theta = np.concatenate([np.linspace(-3.0, -0.05, 40), np.linspace(0.05, 3.0, 40)])
    assert_allclose(kernels.arc_f(theta), (np.cos(theta) - 1.0) / theta, atol=1e-15)
    assert_allclose(kernels.arc_g(theta), np.sin(theta) / theta, atol=1e-15)
    # derivatives on both sides of the series switch, against central differences
    theta = np.array([-1.3, -0.021, -0.019, -1e-4, 0.0, 1e-9, 0.019, 0.021, 0.7, 2.9])
    h = 1e-6
    assert_allclose(kernels.arc_df(theta),
                    (kernels.arc_f(theta + h) - kernels.arc_f(theta - h)) / (2 * h), atol=1e-9)
    assert_allclose(kernels.arc_dg(theta),
                    (kernels.arc_g(theta + h) - kernels.arc_g(theta - h)) / (2 * h), atol=1e-9)


def test_section_functions_are_exact_at_zero():
    assert kernels.arc_f(0.0) == 0.0
    assert kernels.arc_g(0.0) == 1.0
    assert kernels.arc_df(0.0) == -0.5
    assert kernels.arc_dg(0.0) == 0.0
    assert_allclose(kernels.arc_f(1e-12), -5e-13, rtol=1e-12)


def test_warm_up_runs_and_the_kernels_give_the_model_frames():
    warm_up()
    model = TrunkModel([0.2, 0.25, 0.3])
    q = np.array([0.4, 2.0, -1.0, 0.0, 2.5, -1.5])
    T = model.frames(q)
    A = kernels.section_transforms(q, model.section_lengths)
    assert_allclose(T[3], A[0] @ A[1] @ A[2], atol=1e-15)
    assert_allclose(A[1, :3, 3], [0.0, 0.0, 0.25], atol=1e-15)
