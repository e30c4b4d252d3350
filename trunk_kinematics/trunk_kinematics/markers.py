"""
Fiducial markers on the trunk and the rigs that carry them (ROS-free).

A marker is a square ArUco marker of side ``size`` whose pose in its section's end
frame is a 4 x 4 transform ``T_end_marker``: the marker's own axes (OpenCV's: x right,
y up, z out of the face) and its centre. Its corners, in OpenCV's order (top-left,
top-right, bottom-right, bottom-left of the black square), are ``(-h, h, 0), (h, h, 0),
(h, -h, 0), (-h, -h, 0)`` in the marker frame, ``h = size / 2``. Every id is unique on
the robot.

Rigs (the markers at a section's end):

- ``flag_rig``: the first design, one flag per section, id ``s``, its face along the
  tangent (the marker axes are the end frame's), centre at ``(o_x, o_y, 0)``.
- ``collar_rig``: a collar of ``faces`` markers around the body at each section end,
  the default. A regular prism (a square tube for 4 faces) clamped round the trunk at
  the section's end plate: each face carries one marker, its centre at ``radius`` from
  the backbone in the end frame's x-y plane and ``along`` m along the tangent, its
  face looking radially outwards, its top (marker y) towards the tip. Face k of
  section s sits at the angle ``phase + 2 pi k / faces`` from the end frame's x axis
  (``phase`` of section s is ``twist * (s - 1)``, so neighbouring collars interleave)
  and has id ``first_id + faces (s - 1) + k``.
"""

from dataclasses import dataclass
from typing import Dict, Iterable, List, Sequence, Tuple

import numpy as np

ARUCO_DICTIONARIES = {
    'DICT_4X4_50': 50, 'DICT_4X4_100': 100, 'DICT_4X4_250': 250, 'DICT_4X4_1000': 1000,
    'DICT_5X5_50': 50, 'DICT_5X5_100': 100, 'DICT_5X5_250': 250, 'DICT_5X5_1000': 1000,
    'DICT_6X6_50': 50, 'DICT_6X6_100': 100, 'DICT_6X6_250': 250, 'DICT_6X6_1000': 1000,
    'DICT_7X7_50': 50, 'DICT_7X7_100': 100, 'DICT_7X7_250': 250, 'DICT_7X7_1000': 1000,
    'DICT_ARUCO_ORIGINAL': 1024,
}
"""OpenCV's ArUco dictionaries by name, with the number of ids each holds."""


def dictionary_cells(name: str) -> int:
    """Return the cells along a marker's side of dictionary ``name``, black border in."""
    if name not in ARUCO_DICTIONARIES:
        raise ValueError(f'unknown ArUco dictionary {name!r}; one of '
                         f'{", ".join(sorted(ARUCO_DICTIONARIES))}')
    if name == 'DICT_ARUCO_ORIGINAL':
        return 7
    return int(name[5]) + 2


def square_corners(size: float) -> np.ndarray:
    """Return a marker's corners in its own frame, OpenCV's order, (4, 3)."""
    h = 0.5 * float(size)
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True)
class Marker:
    """
    One square marker fixed to a section's end frame.

    Attributes
    ----------
    id : int
        ArUco id, unique on the robot.
    section : int
        The section (1..N) whose end frame carries it.
    size : float
        Side of the marker's black square (m).
    T_end_marker : (4, 4)
        The marker frame (x right, y up, z out of the face; origin at the centre) in
        the section's end frame.

    """

    id: int  # noqa: A003 - the ArUco id, as OpenCV names it
    section: int
    size: float
    T_end_marker: np.ndarray

    def __post_init__(self) -> None:
        """Check the values; raise ValueError with the marker's id."""
        object.__setattr__(self, 'id', int(self.id))
        object.__setattr__(self, 'section', int(self.section))
        size = float(self.size)
        if not (np.isfinite(size) and 0.0 < size < 10.0):
            raise ValueError(f'marker {self.id}: size must lie in (0, 10) m, got {size}')
        object.__setattr__(self, 'size', size)
        T = np.array(self.T_end_marker, dtype=float).reshape(4, 4)
        R = T[:3, :3]
        if not np.all(np.isfinite(T)) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) \
                or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
            raise ValueError(f'marker {self.id}: pose is not a rigid transform')
        T.setflags(write=False)
        object.__setattr__(self, 'T_end_marker', T)

    def corners_local(self) -> np.ndarray:
        """Return the corners in the section's end frame, OpenCV's order, (4, 3)."""
        T = self.T_end_marker
        return square_corners(self.size) @ T[:3, :3].T + T[:3, 3]

    @property
    def normal(self) -> np.ndarray:
        """Return the face's outward unit normal, the marker's z axis in the end frame."""
        return self.T_end_marker[:3, 2].copy()

    @property
    def centre(self) -> np.ndarray:
        """Return the marker centre in the end frame (m), (3,)."""
        return self.T_end_marker[:3, 3].copy()


def flag_marker(marker_id: int, section: int, size: float,
                offset: Sequence[float] = (0.0, 0.0)) -> Marker:
    """Return a flag: face along the tangent, centre at (o_x, o_y, 0) of the end frame."""
    T = np.eye(4)
    T[0, 3], T[1, 3] = (float(v) for v in offset)
    return Marker(marker_id, section, size, T)


def flag_rig(n_sections: int, size: float, offset: Sequence[float] = (0.0, 0.0)
             ) -> List[Marker]:
    """Return the first design's rig: marker id s on a flag at the end of section s."""
    return [flag_marker(s, s, size, offset) for s in range(1, int(n_sections) + 1)]


def collar_rig(n_sections: int, size: float, radius: float, faces: int = 4,
               along: float = 0.0, twist: float = 0.0, first_id: int = 1) -> List[Marker]:
    """
    Return collars of ``faces`` outward-looking markers around each section end.

    See the module docstring for the geometry; ``radius`` is the distance of each
    face's centre from the backbone (m), ``along`` its offset along the tangent (m),
    ``twist`` the angle between neighbouring sections' collars (rad).
    """
    faces = int(faces)
    if faces < 1:
        raise ValueError('a collar needs at least one face')
    if not radius > 0.0:
        raise ValueError('collar radius must be positive')
    if faces >= 3 and size > 2.0 * radius * np.tan(np.pi / faces) + 1e-12:
        raise ValueError(f'markers of {size} m do not fit on the {faces} faces of a '
                         f'collar of apothem {radius} m')
    markers = []
    for s in range(1, int(n_sections) + 1):
        phase = twist * (s - 1)
        for k in range(faces):
            a = phase + 2.0 * np.pi * k / faces
            d = np.array([np.cos(a), np.sin(a), 0.0])
            y = np.array([0.0, 0.0, 1.0])
            x = np.cross(y, d)
            T = np.eye(4)
            T[:3, 0], T[:3, 1], T[:3, 2] = x, y, d
            T[:3, 3] = radius * d + along * y
            markers.append(Marker(first_id + faces * (s - 1) + k, s, size, T))
    return markers


class MarkerSet:
    """
    The markers of a robot, checked: unique ids, sections 1..N, ids within the dictionary.

    Parameters
    ----------
    markers : iterable of Marker
    n_sections : int
    dictionary : str
        The ArUco dictionary name; every id must be one of its ids.

    """

    def __init__(self, markers: Iterable[Marker], n_sections: int,
                 dictionary: str = 'DICT_4X4_50') -> None:
        self.markers: Tuple[Marker, ...] = tuple(markers)
        self.n_sections = int(n_sections)
        self.dictionary = str(dictionary)
        capacity = ARUCO_DICTIONARIES.get(self.dictionary)
        if capacity is None:
            raise ValueError(f'unknown ArUco dictionary {self.dictionary!r}; one of '
                             f'{", ".join(sorted(ARUCO_DICTIONARIES))}')
        if not self.markers:
            raise ValueError('the robot carries no marker')
        seen: Dict[int, Marker] = {}
        for m in self.markers:
            if m.id in seen:
                raise ValueError(f'marker id {m.id} is used twice (sections '
                                 f'{seen[m.id].section} and {m.section}); ids must be '
                                 'unique on the robot')
            if not 0 <= m.id < capacity:
                raise ValueError(f'marker id {m.id} is not in {self.dictionary} (ids 0..'
                                 f'{capacity - 1}); choose a larger dictionary')
            if not 1 <= m.section <= self.n_sections:
                raise ValueError(f'marker {m.id}: section {m.section} is not in 1..'
                                 f'{self.n_sections}')
            seen[m.id] = m
        self.by_id: Dict[int, Marker] = seen
        self.ids: Tuple[int, ...] = tuple(m.id for m in self.markers)
        self.sections = np.array([m.section for m in self.markers], dtype=int)
        # every marker's corners in its end frame, stacked: (M, 4, 3)
        self.corners_local = np.stack([m.corners_local() for m in self.markers])
        self.corners_local.setflags(write=False)
        self.index = {m.id: i for i, m in enumerate(self.markers)}

    def __len__(self) -> int:
        """Return the number of markers."""
        return len(self.markers)

    def __iter__(self):
        """Iterate over the markers."""
        return iter(self.markers)

    def section_of(self, marker_id: int) -> int:
        """Return the section that carries marker ``marker_id``."""
        return self.by_id[int(marker_id)].section

    def of_section(self, section: int) -> List[Marker]:
        """Return the markers at the end of ``section``."""
        return [m for m in self.markers if m.section == int(section)]

    def corners_base(self, frames: np.ndarray) -> np.ndarray:
        """
        Return every marker's corners in the base frame.

        Parameters
        ----------
        frames : (N+1, 4, 4)
            Section end frames ``T_0^s`` (TrunkModel.frames).

        Returns
        -------
        (M, 4, 3)
            In the order of ``markers``.

        """
        T = frames[self.sections]
        return np.einsum('mij,mpj->mpi', T[:, :3, :3], self.corners_local) + \
            T[:, None, :3, 3]
