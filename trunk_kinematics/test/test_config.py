"""The shared YAML loads into a consistent description; bad ones fail naming the parameter."""

import numpy as np
from numpy.testing import assert_allclose
import pytest
from trunk_kinematics import ConfigError, look_at, marker_corners_local, RobotConfig
from trunk_kinematics.config import default_config_path, load_parameters, one_camera_config_path
import yaml

ONE_CAMERA = one_camera_config_path()


def _write(tmp_path, shared: dict) -> str:
    path = tmp_path / 'p.yaml'
    path.write_text(yaml.safe_dump({'/**': {'ros__parameters': shared}}))
    return str(path)


def _default_shared() -> dict:
    with open(default_config_path(), encoding='utf-8') as f:
        return yaml.safe_load(f)['/**']['ros__parameters']


def test_default_yaml_is_the_elephant_trunk_with_four_cameras_and_collars():
    cfg = RobotConfig.from_yaml()
    model = cfg.model()
    assert model.n_sections == 4
    assert model.total_length == pytest.approx(0.84)
    assert cfg.camera_names == ['cam0', 'cam1', 'cam2', 'cam3']
    assert cfg.rig == 'collar' and len(cfg.markers) == 16
    assert sorted(cfg.markers.ids) == list(range(1, 17))
    for k, cam in enumerate(cfg.cameras):
        a = k * np.pi / 2
        R0, x0 = look_at((1.2 * np.cos(a), 1.2 * np.sin(a), 0.5), (0.0, 0.0, 0.4))
        assert_allclose(cam.R0, R0, atol=1e-11)
        assert_allclose(cam.x0, x0, atol=1e-11)
        # the straight trunk's tip lies in front of each camera, inside its image
        tip = model.tip_frame(cfg.q_ref)[:3, 3]
        assert cam.depth(tip) > 0 and cam.in_image(cam.project(tip))
        assert cam.frame_id == f'cam{k}_optical'


def test_one_camera_file_keeps_working():
    cfg = RobotConfig.from_yaml(ONE_CAMERA)
    assert cfg.camera_names == ['camera'] and cfg.legacy_camera
    assert cfg.cameras[0].frame_id == 'trunk_camera_optical'
    R0, x0 = look_at((0.8, 0.0, 1.4), (0.0, 0.0, 0.42), up=(1.0, 0.0, 0.0))
    assert_allclose(cfg.R0, R0, atol=1e-11)
    assert cfg.rig == 'flag' and cfg.markers.ids == (1, 2, 3, 4)
    assert_allclose(cfg.marker_offset, [0.0, 0.14])
    assert_allclose(cfg.markers.by_id[2].corners_local(), marker_corners_local(0.1, (0, 0.14)))


def test_marker_corner_order():
    c = marker_corners_local(0.1, (0.0, 0.09))
    assert_allclose(c, [[-0.05, 0.14, 0], [0.05, 0.14, 0], [0.05, 0.04, 0], [-0.05, 0.04, 0]])


def test_nested_groups_are_dotted_names():
    p = load_parameters()
    assert p['cam2.image_width'] == 256 and len(p['cam2.rotation']) == 9


@pytest.mark.parametrize('change, parameter', [
    ({'q_ref': [0, 0, 0]}, 'q_ref'),
    ({'section_lengths': []}, 'section_lengths'),
    ({'marker_size': 'big'}, 'marker_size'),
    ({'camera_names': ['cam0', 'cam0']}, 'camera_names'),
    ({'camera_names': ['cam0', '1cam']}, 'camera_names'),
    ({'camera_names': ['cam0', 'bad/name']}, 'camera_names'),
    ({'camera_names': ['cam0', 'cam1']}, 'cam2.camera_matrix'),   # group of no camera
    ({'rig': 'plate'}, 'rig'),
    ({'aruco_dictionary': 'DICT_9X9_1'}, 'aruco_dictionary'),
    ({'collar_faces': 20}, 'marker_size'),                        # markers do not fit
    ({'marker_first_id': 40}, 'marker_first_id'),                 # ids beyond DICT_4X4_50
])
def test_bad_description_names_the_parameter(tmp_path, change, parameter):
    shared = _default_shared()
    shared.update(change)
    with pytest.raises(ConfigError) as info:
        cfg = RobotConfig.from_yaml(_write(tmp_path, shared))
        from trunk_kinematics.config import shared_parameter_names
        shared_parameter_names(cfg.extra)
    assert info.value.name == parameter, str(info.value)
    assert str(info.value).startswith(f'parameter {parameter}:')


@pytest.mark.parametrize('field, value, words', [
    ('rotation', [1, 0, 0, 0, 1, 0, 0, 0, -1], 'rotation'),
    ('rotation', [1, 0, 0, 0, 1, 0, 0, 0], '9 values'),
    ('camera_matrix', [240, 0, 127, 0, float('nan'), 127, 0, 0, 1], 'finite'),
    ('camera_matrix', [240, 0, 127, 3, 240, 127, 0, 0, 1], 'upper triangular'),
    ('camera_matrix', [1e300, 0, 127, 0, 240, 127, 0, 0, 1], 'fx'),
    ('distortion', [0.01, 0, 0], '5 coefficients'),
    ('translation', [0, float('inf'), 1], 'finite'),
    ('image_width', 256.5, 'integer'),
])
def test_bad_camera_names_the_camera_parameter(tmp_path, field, value, words):
    shared = _default_shared()
    shared['cam1'] = dict(shared['cam1'], **{field: value})
    with pytest.raises(ConfigError) as info:
        RobotConfig.from_yaml(_write(tmp_path, shared))
    assert info.value.name == f'cam1.{field}', str(info.value)
    assert words in str(info.value)


def test_legacy_rotation_of_eight_entries_names_the_parameter(tmp_path):
    with open(ONE_CAMERA, encoding='utf-8') as f:
        shared = yaml.safe_load(f)['/**']['ros__parameters']
    shared['camera_rotation'] = shared['camera_rotation'][:8]
    with pytest.raises(ConfigError, match='parameter camera_rotation: must have 9 values'):
        RobotConfig.from_yaml(_write(tmp_path, shared))


def test_custom_rig_round_trip(tmp_path):
    shared = _default_shared()
    shared.update({'rig': 'custom', 'marker_ids': [7, 3], 'marker_sections': [2, 4],
                   'marker_sizes': [0.05, 0.06],
                   'marker_poses': [0.0, 0.1, 0.0, 0.0, 0.0, 0.0,
                                    0.07, 0.0, 0.0, 0.0, np.pi / 2, 0.0]})
    cfg = RobotConfig.from_yaml(_write(tmp_path, shared))
    m = cfg.markers.by_id[3]
    assert m.section == 4 and m.size == 0.06
    assert_allclose(m.normal, [1.0, 0.0, 0.0], atol=1e-12)   # z turned to x
    assert_allclose(m.centre, [0.07, 0.0, 0.0])
    shared['marker_ids'] = [7, 7]
    with pytest.raises(ConfigError, match='used twice'):
        RobotConfig.from_yaml(_write(tmp_path, shared))
