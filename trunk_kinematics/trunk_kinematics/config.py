"""
The shared robot-and-cameras description, read from a ROS 2 parameters YAML file.

ROS-free: the nodes declare the same names as ROS parameters (the ``/**`` section of
the ``--params-file``); scripts, benchmarks and tests read the file through this module.

What the ``/**`` section holds (every name is a ROS 2 parameter; groups are nested YAML
maps, i.e. dotted parameter names such as ``cam0.camera_matrix``):

- the robot: ``section_lengths``, ``max_bend``, ``workspace_bend``, ``body_radius``,
  ``q_ref``;
- the cameras: ``camera_names: [cam0, cam1, ...]`` and, per camera ``<c>``,
  ``<c>.camera_matrix`` (9, row-major, skew allowed), ``<c>.distortion`` (plumb_bob, 5),
  ``<c>.image_width``, ``<c>.image_height``, ``<c>.rotation`` (R0, 9, row-major) and
  ``<c>.translation`` (x0, 3), with ``m = R0 X + x0``. Without ``camera_names`` (a
  one-camera file, as the first design had) the single camera is named ``camera`` and
  described by ``camera_matrix``, ``distortion``, ``image_width``, ``image_height``,
  ``camera_rotation`` and ``camera_translation``;
- the markers: ``aruco_dictionary`` (default ``DICT_4X4_50``) and ``rig``:
  ``flag`` (one flag per section, id s: ``marker_size``, ``marker_offset``),
  ``collar`` (``marker_size``, ``collar_faces``, ``collar_radius``, ``collar_along``,
  ``collar_twist``, ``marker_first_id``) or ``custom`` (``marker_ids``,
  ``marker_sections``, ``marker_sizes`` and ``marker_poses``: 6 values per marker,
  the centre x y z (m) and a rotation vector (rad) of the marker frame in its end
  frame). Without ``rig`` a file is read as ``flag``.

A description comes whole from one file: ``robot_values`` takes the default file's
``/**`` section only when the given parameters describe no robot at all.
"""

import array
from dataclasses import dataclass, field
import math
import os
from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np
import yaml

from .camera import CameraModel, check_camera_name, LEGACY_CAMERA_NAME
from .markers import (ARUCO_DICTIONARIES, collar_rig, flag_marker, flag_rig, Marker,
                      MarkerSet)
from .model import TrunkModel

PACKAGE = 'trunk_kinematics'
DEFAULT_CONFIG_NAME = 'elephant_trunk.yaml'
ONE_CAMERA_CONFIG_NAME = 'one_camera.yaml'

RIGS = ('flag', 'collar', 'custom')
CAMERA_FIELDS = ('camera_matrix', 'distortion', 'image_width', 'image_height', 'rotation',
                 'translation')
"""The parameters of each camera's group ``<camera>.<field>``."""
LEGACY_CAMERA_FIELDS = {'camera_matrix': 'camera_matrix', 'distortion': 'distortion',
                        'image_width': 'image_width', 'image_height': 'image_height',
                        'rotation': 'camera_rotation', 'translation': 'camera_translation'}
"""A one-camera file's top-level names for the camera group's fields."""


class ConfigError(ValueError):
    """A parameter of the robot description is missing or wrong; names the parameter."""

    def __init__(self, name: str, reason: str) -> None:
        """Keep the parameter's name and the reason."""
        super().__init__(f'parameter {name}: {reason}')
        self.name = name
        self.reason = reason


def _config_file(name: str) -> str:
    """Return the path of one of the package's YAML files (installed, else the source)."""
    try:
        from ament_index_python.packages import get_package_share_directory
        path = os.path.join(get_package_share_directory(PACKAGE), 'config', name)
        if os.path.isfile(path):
            return path
    except Exception:  # noqa: B902 - not installed: fall back to the source tree
        pass
    here = os.path.dirname(os.path.abspath(__file__))
    path = os.path.join(os.path.dirname(here), 'config', name)
    if not os.path.isfile(path):
        raise FileNotFoundError(f'cannot find {name} (looked in {path})')
    return path


def default_config_path() -> str:
    """Return the path of the default YAML (the simulated Elephant Trunk)."""
    return _config_file(DEFAULT_CONFIG_NAME)


def one_camera_config_path() -> str:
    """Return the path of the first design's YAML: one camera, one flag per section."""
    return _config_file(ONE_CAMERA_CONFIG_NAME)


def flatten(params: Mapping[str, Any], prefix: str = '') -> Dict[str, Any]:
    """Return nested parameter maps as dotted names, as ROS 2 reads a params file."""
    out: Dict[str, Any] = {}
    for key, value in params.items():
        name = f'{prefix}{key}'
        if isinstance(value, Mapping):
            out.update(flatten(value, name + '.'))
        else:
            out[name] = value
    return out


def load_parameters(path: Optional[str] = None, node: Optional[str] = None) -> Dict[str, Any]:
    """
    Read the ros__parameters of a file: the ``/**`` section, then ``node``'s.

    Nested maps become dotted names (``cam0.camera_matrix``), as ROS 2 reads them.

    Parameters
    ----------
    path : str, optional
        YAML file; the default Elephant Trunk file when None.
    node : str, optional
        A node name whose section overrides the shared one (``name`` or ``/name``).

    Raises
    ------
    ValueError
        When the file cannot be read or is not a parameters file.

    """
    path = path or default_config_path()
    try:
        with open(path, 'r', encoding='utf-8') as stream:
            doc = yaml.safe_load(stream) or {}
    except OSError as err:
        raise ValueError(f'cannot read parameters file {path}: {err.strerror}') from None
    except yaml.YAMLError as err:
        raise ValueError(f'parameters file {path} is not valid YAML: '
                         f'{str(err).splitlines()[0]}') from None
    if not isinstance(doc, dict):
        raise ValueError(f'{path}: not a ROS 2 parameters file')
    params: Dict[str, Any] = {}
    sections = ['/**']
    if node:
        sections += [node.lstrip('/'), '/' + node.lstrip('/')]
    for key in sections:
        section = doc.get(key)
        if isinstance(section, dict):
            params.update(flatten(section.get('ros__parameters', {}) or {}))
    return params


def robot_values(overrides: Mapping[str, Any]) -> Dict[str, Any]:
    """
    Return the robot description's parameter values for a node's overrides.

    A description comes whole from one file: when the overrides describe a robot
    (they give ``section_lengths``) they are taken alone; otherwise the default
    file's ``/**`` section, with the overrides on top.
    """
    if 'section_lengths' in overrides:
        return dict(overrides)
    values = load_parameters()
    values.update(overrides)
    return values


SHARED_DESCRIPTIONS = {
    'section_lengths': 'Arc length of each section l_s (m); the number of entries is N.',
    'max_bend': 'Mechanical limit of |kappa_s l_s| per section (rad), in (0, pi].',
    'workspace_bend': 'Default workspace: |kappa_s l_s| <= this (rad), for random goals '
                      'and tests.',
    'body_radius': 'Radius of the trunk body (m), for drawing and clearance.',
    'q_ref': 'Reference configuration of the reference image, q (rad, 1/m).',
    'aruco_dictionary': 'ArUco dictionary of the markers (OpenCV name).',
    'rig': "Markers at each section end: 'flag' (one per section, id s), 'collar' or "
           "'custom'.",
    'marker_size': "Side of each marker's black square (m) (flag and collar rigs).",
    'marker_offset': 'Flag rig: centre (o_x, o_y) of the marker in its section end frame '
                     '(m).',
    'collar_faces': 'Collar rig: markers around each section end.',
    'collar_radius': "Collar rig: distance of each face's centre from the backbone (m).",
    'collar_along': 'Collar rig: offset of the markers along the tangent (m).',
    'collar_twist': "Collar rig: angle between neighbouring sections' collars (rad).",
    'marker_first_id': 'Collar rig: id of the first face of section 1; face k of section '
                       's has first + faces (s - 1) + k.',
    'marker_ids': 'Custom rig: the ids.',
    'marker_sections': 'Custom rig: the section (1..N) of each id.',
    'marker_sizes': 'Custom rig: the side of each marker (m), or one for all.',
    'marker_poses': 'Custom rig: x y z (m) and rotation vector (rad) of each marker frame '
                    'in its end frame, 6 values per marker.',
    'camera_names': 'The cameras (topic namespaces); each has a parameter group '
                    '<name>.camera_matrix, .distortion, .image_width, .image_height, '
                    '.rotation, .translation. Empty: one camera, "camera", with the '
                    'top-level camera_* names.',
}
"""Descriptions of the shared parameters (the /** section), for the nodes' declarations."""

CAMERA_DESCRIPTIONS = {
    'camera_matrix': 'Intrinsics K, row-major 3x3 (px), skew allowed (paper [17]).',
    'distortion': 'plumb_bob distortion k1 k2 p1 p2 k3.',
    'image_width': 'Image width (px).',
    'image_height': 'Image height (px).',
    'rotation': 'R0, row-major 3x3: base -> camera optical frame, m = R0 X + x0.',
    'translation': 'x0 (m): base origin in the camera frame.',
}
"""Descriptions of each camera's parameters."""


def shared_parameter_names(values: Mapping[str, Any]) -> List[str]:
    """
    Return the names of the shared description that ``values`` uses, for declaring.

    Raises ConfigError for a camera group (``<x>.<field>``) whose camera is not in
    ``camera_names``: most likely a misspelt name.
    """
    values = flatten(values)
    names, legacy = camera_names(values)
    used = [n for n in SHARED_DESCRIPTIONS if n in values]
    if legacy:
        used += [LEGACY_CAMERA_FIELDS[f] for f in CAMERA_FIELDS
                 if LEGACY_CAMERA_FIELDS[f] in values]
    else:
        used += [f'{c}.{f}' for c in names for f in CAMERA_FIELDS if f'{c}.{f}' in values]
        for key in values:
            group, _, rest = key.partition('.')
            if rest in CAMERA_FIELDS and group not in names:
                raise ConfigError(key, f'camera {group!r} is not in camera_names {names}')
    return used


def describe_shared(name: str) -> str:
    """Return the description of a shared parameter (a camera group's too)."""
    if name in SHARED_DESCRIPTIONS:
        return SHARED_DESCRIPTIONS[name]
    for field_name, legacy_name in LEGACY_CAMERA_FIELDS.items():
        if name == legacy_name:
            return CAMERA_DESCRIPTIONS[field_name] + ' (the one camera)'
    camera, _, field_name = name.partition('.')
    return f'Camera {camera}: {CAMERA_DESCRIPTIONS.get(field_name, field_name)}'


# ------------------------------------------------------------------ parsing
def _get(p: Mapping[str, Any], name: str, default: Any = None, required: bool = True) -> Any:
    if name in p and p[name] is not None:
        value = p[name]
        # rclpy gives number arrays as array.array
        return list(value) if isinstance(value, array.array) else value
    if required and default is None:
        raise ConfigError(name, 'missing')
    return default


def _floats(p: Mapping[str, Any], name: str, size: Optional[int] = None,
            default: Any = None, sizes: Tuple[int, ...] = ()) -> np.ndarray:
    value = _get(p, name, default)
    if isinstance(value, (bool, str)) or (isinstance(value, (list, tuple)) and any(
            isinstance(v, (bool, str)) for v in value)):
        raise ConfigError(name, f'must be numbers, got {value!r}')
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ConfigError(name, f'must be numbers, got {value!r}') from None
    if size is not None and arr.size != size:
        raise ConfigError(name, f'must have {size} values, got {arr.size}')
    if sizes and arr.size not in sizes:
        raise ConfigError(name, f'must have {" or ".join(map(str, sizes))} values, got '
                          f'{arr.size}')
    if not np.all(np.isfinite(arr)):
        raise ConfigError(name, f'must be finite, got {value!r}')
    return arr


def _float(p: Mapping[str, Any], name: str, default: Any = None,
           low: float = -math.inf, high: float = math.inf, open_low: bool = False) -> float:
    value = _get(p, name, default)
    if isinstance(value, (bool, str, list, tuple, dict)):
        raise ConfigError(name, f'must be a number, got {value!r}')
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ConfigError(name, f'must be a number, got {value!r}') from None
    if not math.isfinite(x):
        raise ConfigError(name, f'must be finite, got {value!r}')
    if x < low or x > high or (open_low and x == low):
        bracket = '(' if open_low else '['
        raise ConfigError(name, f'must lie in {bracket}{low:g}, {high:g}], got {x:g}')
    return x


def _int(p: Mapping[str, Any], name: str, default: Any = None, low: int = -2 ** 31,
         high: int = 2 ** 31 - 1) -> int:
    value = _get(p, name, default)
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ConfigError(name, f'must be an integer, got {value!r}')
    if not low <= int(value) <= high:
        raise ConfigError(name, f'must lie in [{low}, {high}], got {value}')
    return int(value)


def _ints(p: Mapping[str, Any], name: str) -> List[int]:
    value = _get(p, name)
    if not isinstance(value, (list, tuple)) or any(
            isinstance(v, bool) or not isinstance(v, (int, np.integer)) for v in value):
        raise ConfigError(name, f'must be a list of integers, got {value!r}')
    return [int(v) for v in value]


def _str(p: Mapping[str, Any], name: str, default: Any = None,
         choices: Optional[Tuple[str, ...]] = None) -> str:
    value = _get(p, name, default)
    if not isinstance(value, str):
        raise ConfigError(name, f'must be a string, got {value!r}')
    if choices is not None and value not in choices:
        raise ConfigError(name, f'must be one of {", ".join(choices)}, got {value!r}')
    return value


def camera_parameter(camera: str, field_name: str, legacy: bool) -> str:
    """Return the parameter name of a camera's field (a one-camera file's or a group's)."""
    return LEGACY_CAMERA_FIELDS[field_name] if legacy else f'{camera}.{field_name}'


def camera_names(p: Mapping[str, Any]) -> Tuple[List[str], bool]:
    """Return the camera names and whether the file is a one-camera (legacy) file."""
    names = _get(p, 'camera_names', required=False)
    if names is None or (isinstance(names, (list, tuple)) and len(names) == 0):
        return [LEGACY_CAMERA_NAME], True
    if not isinstance(names, (list, tuple)) or any(not isinstance(n, str) for n in names):
        raise ConfigError('camera_names', f'must be a list of names, got {names!r}')
    for n in names:
        reason = check_camera_name(n)
        if reason:
            raise ConfigError('camera_names', reason)
    if len(set(names)) != len(names):
        raise ConfigError('camera_names', f'names must be distinct, got {list(names)}')
    return list(names), False


def parse_camera(p: Mapping[str, Any], name: str, legacy: bool) -> CameraModel:
    """Return the CameraModel of camera ``name``; ConfigError names the parameter."""
    def pname(f):
        return camera_parameter(name, f, legacy)

    K = _floats(p, pname('camera_matrix'), 9)
    d = _floats(p, pname('distortion'), default=[0.0] * 5)
    if d.size == 0:
        d = np.zeros(5)
    if d.size != 5:
        raise ConfigError(pname('distortion'), 'plumb_bob takes 5 coefficients (k1 k2 p1 '
                          f'p2 k3), got {d.size}')
    # a one-camera file of the first design could leave the size at 256 x 256
    size = 256 if legacy else None
    width = _int(p, pname('image_width'), size, low=1, high=100000)
    height = _int(p, pname('image_height'), size, low=1, high=100000)
    R0 = _floats(p, pname('rotation'), 9)
    x0 = _floats(p, pname('translation'), 3)
    try:
        return CameraModel(name, K.reshape(3, 3), d, width, height, R0.reshape(3, 3), x0)
    except ValueError as err:
        # the model's message names the field; map it back to the parameter
        text = str(err)
        for f in CAMERA_FIELDS:
            key = {'camera_matrix': 'camera_matrix', 'distortion': 'distortion',
                   'rotation': 'rotation', 'translation': 'translation',
                   'image_width': 'image size', 'image_height': 'image size'}[f]
            if f': {key}' in text:
                raise ConfigError(pname(f), text.split(f': {key}', 1)[1].strip()) from None
        raise ConfigError(pname('camera_matrix'), text) from None


def _rotation_from_vector(r: np.ndarray) -> np.ndarray:
    """Return the rotation matrix of a rotation vector (axis times angle), (3, 3)."""
    angle = float(np.linalg.norm(r))
    if angle < 1e-15:
        return np.eye(3)
    k = r / angle
    Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * Kx + (1.0 - math.cos(angle)) * Kx @ Kx


def parse_markers(p: Mapping[str, Any], n_sections: int) -> MarkerSet:
    """Return the robot's MarkerSet from the rig parameters; ConfigError names the parameter."""
    dictionary = _str(p, 'aruco_dictionary', 'DICT_4X4_50', tuple(sorted(ARUCO_DICTIONARIES)))
    rig = _str(p, 'rig', 'flag', RIGS)
    markers: List[Marker]
    if rig == 'flag':
        size = _float(p, 'marker_size', low=0.0, high=10.0, open_low=True)
        offset = _floats(p, 'marker_offset', 2, default=[0.0, 0.0])
        markers = flag_rig(n_sections, size, offset)
    elif rig == 'collar':
        size = _float(p, 'marker_size', low=0.0, high=10.0, open_low=True)
        faces = _int(p, 'collar_faces', 4, low=1, high=64)
        radius = _float(p, 'collar_radius', low=0.0, high=10.0, open_low=True)
        along = _float(p, 'collar_along', 0.0, low=-10.0, high=10.0)
        twist = _float(p, 'collar_twist', 0.0, low=-2 * math.pi, high=2 * math.pi)
        first = _int(p, 'marker_first_id', 1, low=0, high=100000)
        try:
            markers = collar_rig(n_sections, size, radius, faces, along, twist, first)
        except ValueError as err:
            raise ConfigError('marker_size', str(err)) from None
    else:
        ids = _ints(p, 'marker_ids')
        sections = _ints(p, 'marker_sections')
        sizes = _floats(p, 'marker_sizes')
        poses = _floats(p, 'marker_poses')
        m = len(ids)
        if len(sections) != m:
            raise ConfigError('marker_sections', f'{len(sections)} values for {m} marker_ids')
        if sizes.size == 1:
            sizes = np.full(m, sizes[0])
        if sizes.size != m:
            raise ConfigError('marker_sizes', f'{sizes.size} values for {m} marker_ids')
        if poses.size != 6 * m:
            raise ConfigError('marker_poses', f'6 values per marker (x y z rx ry rz), got '
                              f'{poses.size} for {m} markers')
        markers = []
        for i in range(m):
            T = np.eye(4)
            T[:3, 3] = poses[6 * i:6 * i + 3]
            T[:3, :3] = _rotation_from_vector(poses[6 * i + 3:6 * i + 6])
            try:
                markers.append(Marker(ids[i], sections[i], float(sizes[i]), T))
            except ValueError as err:
                raise ConfigError('marker_sizes', str(err)) from None
    try:
        return MarkerSet(markers, n_sections, dictionary)
    except ValueError as err:
        # the ids come from marker_ids, or from marker_first_id, or are 1..N
        name = {'custom': 'marker_ids', 'collar': 'marker_first_id'}.get(rig,
                                                                         'aruco_dictionary')
        raise ConfigError(name, str(err)) from None


@dataclass
class RobotConfig:
    """
    A robot, its markers and its cameras as the shared YAML describes them.

    ``cameras[0]``'s attributes are also reachable as ``K``, ``R0``, ``x0``,
    ``distortion``, ``image_width`` and ``image_height`` (the one camera of a one-camera
    setup); ``marker_size`` and ``marker_offset`` are those of the flag rig (the
    collar's size and (0, 0) otherwise).
    """

    section_lengths: np.ndarray
    max_bend: np.ndarray
    workspace_bend: float
    body_radius: float
    q_ref: np.ndarray
    cameras: Tuple[CameraModel, ...]
    markers: MarkerSet
    rig: str = 'flag'
    legacy_camera: bool = False
    """True when the file described one camera with the first design's top-level names."""
    extra: Dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_parameters(cls, p: Mapping[str, Any]) -> 'RobotConfig':
        """Build from a parameter dict (names of the shared YAML); ConfigError names it."""
        p = flatten(p)
        lengths = _floats(p, 'section_lengths')
        n = lengths.size
        if n < 1:
            raise ConfigError('section_lengths', 'needs at least one section')
        if np.any(lengths <= 0.0) or np.any(lengths > 100.0):
            raise ConfigError('section_lengths', f'must lie in (0, 100] m, got {lengths}')
        bend = _floats(p, 'max_bend', default=[math.pi], sizes=(1, n))
        if np.any(bend <= 0.0) or np.any(bend > math.pi):
            raise ConfigError('max_bend', f'must lie in (0, pi] rad, got {bend}')
        q_ref = _floats(p, 'q_ref', 2 * n, default=[0.0] * (2 * n))
        names, legacy = camera_names(p)
        cameras = tuple(parse_camera(p, c, legacy) for c in names)
        cfg = cls(
            section_lengths=lengths,
            max_bend=np.broadcast_to(bend, (n,)).copy(),
            workspace_bend=_float(p, 'workspace_bend', 0.6, low=0.0, high=math.pi,
                                  open_low=True),
            body_radius=_float(p, 'body_radius', 0.03, low=0.0, high=10.0),
            q_ref=q_ref,
            cameras=cameras,
            markers=parse_markers(p, n),
            rig=_str(p, 'rig', 'flag', RIGS),
            legacy_camera=legacy,
            extra=dict(p),
        )
        return cfg

    @classmethod
    def from_yaml(cls, path: Optional[str] = None, node: Optional[str] = None
                  ) -> 'RobotConfig':
        """Load the ``/**`` (and ``node``) sections of a parameters file."""
        return cls.from_parameters(load_parameters(path, node))

    def model(self) -> TrunkModel:
        """Return the TrunkModel of this robot."""
        return TrunkModel(self.section_lengths, self.max_bend)

    def camera(self, name: str) -> CameraModel:
        """Return the camera called ``name`` (KeyError with the known names if none)."""
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f'no camera {name!r}; cameras: {[c.name for c in self.cameras]}')

    @property
    def camera_names(self) -> List[str]:
        """Return the cameras' names, in order."""
        return [c.name for c in self.cameras]

    # the one camera of a one-camera setup (cameras[0])
    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the paper's and OpenCV's name
        """Return cameras[0].K."""
        return self.cameras[0].K

    @property
    def R0(self) -> np.ndarray:  # noqa: N802
        """Return cameras[0].R0."""
        return self.cameras[0].R0

    @property
    def x0(self) -> np.ndarray:
        """Return cameras[0].x0."""
        return self.cameras[0].x0

    @property
    def distortion(self) -> np.ndarray:
        """Return cameras[0].distortion."""
        return self.cameras[0].distortion

    @property
    def image_width(self) -> int:
        """Return cameras[0].width."""
        return self.cameras[0].width

    @property
    def image_height(self) -> int:
        """Return cameras[0].height."""
        return self.cameras[0].height

    @property
    def marker_size(self) -> float:
        """Return the side of the first marker (m)."""
        return self.markers.markers[0].size

    @property
    def marker_offset(self) -> np.ndarray:
        """Return the flag rig's marker centre (o_x, o_y), or (0, 0) for other rigs."""
        if self.rig != 'flag':
            return np.zeros(2)
        return self.markers.markers[0].centre[:2]

    def marker_corners_local(self) -> np.ndarray:
        """Return the flag marker's corners in its end frame, OpenCV order, (4, 3)."""
        return marker_corners_local(self.marker_size, self.marker_offset)


def marker_corners_local(marker_size: float, marker_offset=(0.0, 0.0)) -> np.ndarray:
    """
    Return a flag marker's corners in the end frame, OpenCV's order (top-left first).

    (o_x - h, o_y + h, 0), (o_x + h, o_y + h, 0), (o_x + h, o_y - h, 0),
    (o_x - h, o_y - h, 0), h = marker_size / 2; shape (4, 3).
    """
    return flag_marker(0, 1, marker_size, marker_offset).corners_local()
