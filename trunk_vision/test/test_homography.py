"""plane_rotation: OpenCV's decomposition regression case and random synthetic planes."""

import cv2
import numpy as np
from numpy.testing import assert_allclose
import pytest
from trunk_vision import (decompose_homography, homography_dlt, plane_rotation,
                          plane_rotation_full, PlaneStatus)

# opencv/opencv modules/calib3d/test/test_homography_decomp.cpp (CV_HomographyDecompTest,
# buildTestDataSet): K, the projective homography H, and the expected R and normal n.
CV_K = np.array([[640.0, 0.0, 320.0], [0.0, 640.0, 240.0], [0.0, 0.0, 1.0]])
CV_H = np.array([[2.649157564634028, 4.583875997496426, 70.694447785121326],
                 [-1.072756858861583, 3.533262150437228, 1513.656999614321649],
                 [0.001303887589576, 0.003042206876298, 1.000000000000000]])
CV_R = np.array([[0.43307983549125, 0.545749113549648, -0.717356090899523],
                 [-0.85630229674426, 0.497582023798831, -0.138414255706431],
                 [0.281404038139784, 0.67421809131173, 0.682818960388909]])
CV_T = np.array([1.826751712278038, 1.264718492450820, 0.195080809998819])
CV_N = np.array([0.244875830334816, 0.480857890778889, 0.841909446789566])


def _frame_with_z(n):
    """Return a rotation whose third column is n."""
    n = n / np.linalg.norm(n)
    a = np.cross(n, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    return np.column_stack([a, np.cross(n, a), n])


def _apply(G, px):
    p = np.column_stack([px, np.ones(len(px))]) @ G.T
    return p[:, :2] / p[:, 2:]


@pytest.mark.parametrize('flip', [1.0, -1.0])
def test_opencv_regression_case(flip):
    ref = np.array([[100.0, 100.0], [500.0, 120.0], [480.0, 400.0], [120.0, 380.0]])
    cur = _apply(CV_H, ref)
    # the prior is the plate axis up to sign: either sign must pick the same solution
    R_ref = _frame_with_z(flip * CV_N)
    res = plane_rotation_full(ref, cur, CV_K, R_ref)
    assert res.status == PlaneStatus.OK
    assert_allclose(res.R_bar, CV_R, atol=1e-9)
    assert_allclose(res.normal, CV_N, atol=1e-9)
    assert_allclose(res.t_over_d, CV_T, atol=1e-9)
    assert_allclose(plane_rotation(ref, cur, CV_K, R_ref), CV_R @ R_ref, atol=1e-9)
    # OpenCV's own decomposition contains the same motion
    _, Rs, _, _ = cv2.decomposeHomographyMat(CV_H, CV_K)
    assert min(np.abs(R - res.R_bar).max() for R in Rs) < 1e-6


def test_decomposition_has_four_solutions_one_matching():
    H = np.linalg.inv(CV_K) @ CV_H @ CV_K
    H /= np.linalg.svd(H, compute_uv=False)[1]
    sols = decompose_homography(H)
    assert len(sols) == 4
    for R, t, n in sols:
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-9)
        assert_allclose(R + np.outer(t, n), H, atol=1e-9)


def _random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_random_planes_exact_corners():
    rng = np.random.default_rng(7)
    K = np.array([[270.0, 0.3, 128.0], [0.0, 268.0, 120.0], [0.0, 0.0, 1.0]])
    h = 0.05
    square = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]])
    errors = []
    done = 0
    while done < 250:
        R_ref = _random_rotation(rng)
        R_cur = _random_rotation(rng)
        x_ref = np.array([*rng.uniform(-0.3, 0.3, 2), rng.uniform(1.0, 2.0)])
        x_cur = np.array([*rng.uniform(-0.3, 0.3, 2), rng.uniform(1.0, 2.0)])
        m_ref = square @ R_ref.T + x_ref
        m_cur = square @ R_cur.T + x_cur
        # both views see the plate's face, not too obliquely (>= 15 deg off the plane)
        ok = True
        for R, x in ((R_ref, x_ref), (R_cur, x_cur)):
            cos = -R[:, 2] @ x / np.linalg.norm(x)
            ok &= cos > np.sin(np.radians(15.0))
        if not ok:
            continue
        ref = m_ref @ K.T
        cur = m_cur @ K.T
        R = plane_rotation(ref[:, :2] / ref[:, 2:], cur[:, :2] / cur[:, 2:], K, R_ref)
        errors.append(np.abs(R - R_cur).max())
        done += 1
    assert max(errors) < 1e-6


def test_dlt_matches_points_and_rejects_degenerate():
    rng = np.random.default_rng(3)
    G = np.eye(3) + 0.1 * rng.normal(size=(3, 3))
    src = rng.uniform(0, 256, (4, 2))
    G_est = homography_dlt(src, _apply(G, src))
    assert_allclose(G_est, G / G[2, 2], atol=1e-9)
    line = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [5.0, 1.0]])
    assert homography_dlt(line, line) is None
    res = plane_rotation_full(np.zeros((4, 2)), np.zeros((4, 2)), CV_K, np.eye(3))
    assert res.status == PlaneStatus.DEGENERATE_POINTS and res.R is None
