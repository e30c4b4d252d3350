"""The shared YAML loads into a consistent description."""

import numpy as np
from numpy.testing import assert_allclose
import pytest
from trunk_kinematics import look_at, marker_corners_local, RobotConfig


def test_default_yaml_is_the_elephant_trunk():
    cfg = RobotConfig.from_yaml()
    model = cfg.model()
    assert model.n_sections == 4
    assert model.total_length == pytest.approx(0.84)
    R0, x0 = look_at((0.8, 0.0, 1.4), (0.0, 0.0, 0.42), up=(1.0, 0.0, 0.0))
    assert_allclose(cfg.R0, R0, atol=1e-11)
    assert_allclose(cfg.x0, x0, atol=1e-11)
    # the straight trunk's tip lies in front of the camera, inside the image
    tip = cfg.R0 @ model.tip_frame(cfg.q_ref)[:3, 3] + cfg.x0
    uv = cfg.K @ (tip / tip[2])
    assert tip[2] > 0 and 0 < uv[0] < cfg.image_width and 0 < uv[1] < cfg.image_height


def test_marker_corner_order():
    c = marker_corners_local(0.1, (0.0, 0.09))
    assert_allclose(c, [[-0.05, 0.14, 0], [0.05, 0.14, 0], [0.05, 0.04, 0], [-0.05, 0.04, 0]])


def test_inconsistent_description_is_refused(tmp_path):
    path = tmp_path / 'bad.yaml'
    path.write_text('/**:\n  ros__parameters:\n    section_lengths: [0.2, 0.2]\n'
                    '    camera_rotation: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n'
                    '    camera_translation: [0, 0, 1]\n'
                    '    camera_matrix: [200, 0, 100, 0, 200, 100, 0, 0, 1]\n'
                    '    marker_size: 0.05\n    q_ref: [0, 0, 0]\n')
    with pytest.raises(ValueError, match='q_ref'):
        RobotConfig.from_yaml(str(path))
    assert np.isfinite(RobotConfig.from_yaml().K).all()
