"""
The shared robot-and-camera description, read from a ROS 2 parameters YAML file.

ROS-free: the nodes declare the same names as ROS parameters (``/**`` section of the
``--params-file``); scripts, benchmarks and tests read the file through this module.
"""

from dataclasses import dataclass, field
import os
from typing import Any, Dict, Optional

import numpy as np
import yaml

from .model import TrunkModel

PACKAGE = 'trunk_kinematics'
DEFAULT_CONFIG_NAME = 'elephant_trunk.yaml'


def default_config_path() -> str:
    """Return the path of the default YAML (the simulated Elephant Trunk)."""
    try:
        from ament_index_python.packages import get_package_share_directory
        path = os.path.join(get_package_share_directory(PACKAGE), 'config',
                            DEFAULT_CONFIG_NAME)
        if os.path.isfile(path):
            return path
    except Exception:  # noqa: B902 - not installed: fall back to the source tree
        pass
    here = os.path.dirname(os.path.abspath(__file__))
    path = os.path.join(os.path.dirname(here), 'config', DEFAULT_CONFIG_NAME)
    if not os.path.isfile(path):
        raise FileNotFoundError(f'cannot find {DEFAULT_CONFIG_NAME} (looked in {path})')
    return path


def load_parameters(path: Optional[str] = None, node: Optional[str] = None) -> Dict[str, Any]:
    """
    Read the ros__parameters of a file: the ``/**`` section, then ``node``'s.

    Parameters
    ----------
    path : str, optional
        YAML file; the default Elephant Trunk file when None.
    node : str, optional
        A node name whose section overrides the shared one (``name`` or ``/name``).

    """
    path = path or default_config_path()
    with open(path, 'r', encoding='utf-8') as stream:
        doc = yaml.safe_load(stream) or {}
    if not isinstance(doc, dict):
        raise ValueError(f'{path}: not a ROS 2 parameters file')
    params: Dict[str, Any] = {}
    sections = ['/**']
    if node:
        sections += [node.lstrip('/'), '/' + node.lstrip('/')]
    for key in sections:
        section = doc.get(key)
        if isinstance(section, dict):
            params.update(section.get('ros__parameters', {}) or {})
    return params


@dataclass
class RobotConfig:
    """A robot and its camera as the shared YAML describes them."""

    section_lengths: np.ndarray
    max_bend: np.ndarray
    workspace_bend: float
    body_radius: float
    q_ref: np.ndarray
    R0: np.ndarray
    """Base -> camera rotation: m = R0 X + x0, (3, 3)."""
    x0: np.ndarray
    image_width: int
    image_height: int
    K: np.ndarray
    distortion: np.ndarray
    marker_size: float
    marker_offset: np.ndarray
    extra: Dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_parameters(cls, p: Dict[str, Any]) -> 'RobotConfig':
        """Build from a parameter dict (the names of the shared YAML); validates."""
        try:
            lengths = np.asarray(p['section_lengths'], dtype=float).reshape(-1)
            n = lengths.size
            bend = np.asarray(p.get('max_bend', np.pi), dtype=float).reshape(-1)
            if bend.size not in (1, n):
                raise ValueError(f'max_bend has {bend.size} entries for {n} sections')
            cfg = cls(
                section_lengths=lengths,
                max_bend=np.broadcast_to(bend, (n,)).copy(),
                workspace_bend=float(p.get('workspace_bend', 0.6)),
                body_radius=float(p.get('body_radius', 0.03)),
                q_ref=np.asarray(p.get('q_ref', [0.0] * (2 * n)), dtype=float),
                R0=np.asarray(p['camera_rotation'], dtype=float).reshape(3, 3),
                x0=np.asarray(p['camera_translation'], dtype=float).reshape(3),
                image_width=int(p.get('image_width', 256)),
                image_height=int(p.get('image_height', 256)),
                K=np.asarray(p['camera_matrix'], dtype=float).reshape(3, 3),
                distortion=np.asarray(p.get('distortion', [0.0] * 5), dtype=float),
                marker_size=float(p['marker_size']),
                marker_offset=np.asarray(p.get('marker_offset', [0.0, 0.0]),
                                         dtype=float).reshape(2),
                extra=dict(p),
            )
        except KeyError as err:
            raise ValueError(f'robot description lacks parameter {err}') from None
        cfg.validate()
        return cfg

    @classmethod
    def from_yaml(cls, path: Optional[str] = None, node: Optional[str] = None
                  ) -> 'RobotConfig':
        """Load the ``/**`` (and ``node``) sections of a parameters file."""
        return cls.from_parameters(load_parameters(path, node))

    def validate(self) -> None:
        """Raise ValueError with a reason when the description is inconsistent."""
        n = self.section_lengths.size
        if self.q_ref.size != 2 * n:
            raise ValueError(f'q_ref has {self.q_ref.size} entries, expected {2 * n}')
        if not np.allclose(self.R0 @ self.R0.T, np.eye(3), atol=1e-6) or \
                np.linalg.det(self.R0) < 0:
            raise ValueError('camera_rotation is not a rotation matrix')
        if self.K[2, 2] != 1.0 or self.K[0, 0] <= 0 or self.K[1, 1] <= 0 or \
                self.K[1, 0] != 0 or self.K[2, 0] != 0 or self.K[2, 1] != 0:
            raise ValueError('camera_matrix must be upper triangular with fx, fy > 0')
        if self.image_width <= 0 or self.image_height <= 0:
            raise ValueError('image size must be positive')
        if not self.marker_size > 0:
            raise ValueError('marker_size must be positive')
        if not 0 < self.workspace_bend <= np.pi:
            raise ValueError('workspace_bend must lie in (0, pi]')
        TrunkModel(self.section_lengths, self.max_bend)  # validates lengths and limits

    def model(self) -> TrunkModel:
        """Return the TrunkModel of this robot."""
        return TrunkModel(self.section_lengths, self.max_bend)

    def marker_corners_local(self) -> np.ndarray:
        """Return the marker corners in the section end frame, OpenCV order, (4, 3)."""
        return marker_corners_local(self.marker_size, self.marker_offset)


def marker_corners_local(marker_size: float, marker_offset=(0.0, 0.0)) -> np.ndarray:
    """
    Return the marker corners in the end frame, OpenCV's order (top-left first).

    (o_x - h, o_y + h, 0), (o_x + h, o_y + h, 0), (o_x + h, o_y - h, 0),
    (o_x - h, o_y - h, 0), h = marker_size / 2; shape (4, 3).
    """
    h = 0.5 * float(marker_size)
    ox, oy = (float(v) for v in marker_offset)
    return np.array([[ox - h, oy + h, 0.0], [ox + h, oy + h, 0.0],
                     [ox + h, oy - h, 0.0], [ox - h, oy - h, 0.0]])
