"""
Reference corners p* of the reference images: save to and load from YAML.

The file holds ``q_ref`` and, per camera, the corners of each marker id::

    q_ref: [0.0, ...]
    cameras:
      cam0: {1: [[u, v], [u, v], [u, v], [u, v]], 2: ...}

A file of the first design (``corners: {section: ...}``, one camera) reads as the
corners of the camera named ``camera`` keyed by marker id (= section for the flags).
"""

import os
from typing import Dict, Mapping, Optional, Tuple

import numpy as np
from trunk_kinematics import LEGACY_CAMERA_NAME
import yaml

References = Dict[str, Dict[int, np.ndarray]]


def save_reference(path: str, corners: Mapping, q_ref: np.ndarray,
                   image_size: Optional[Tuple[int, int]] = None) -> None:
    """
    Write reference corners and q_ref to a YAML file.

    ``corners`` is camera -> (marker id -> (4, 2) px), or for one camera marker id ->
    (4, 2) (written as the camera ``camera``).
    """
    if corners and not isinstance(next(iter(corners.values())), Mapping):
        corners = {LEGACY_CAMERA_NAME: corners}
    doc = {
        'q_ref': [float(v) for v in np.asarray(q_ref, dtype=float).reshape(-1)],
        'cameras': {str(name): {int(i): [[float(x), float(y)]
                                         for x, y in np.asarray(c).reshape(4, 2)]
                                for i, c in sorted(markers.items())}
                    for name, markers in corners.items()},
    }
    if image_size is not None:
        doc['image_size'] = [int(image_size[0]), int(image_size[1])]
    # written whole, then renamed: a reader never sees half a file
    tmp = f'{path}.tmp{os.getpid()}'
    with open(tmp, 'w', encoding='utf-8') as stream:
        yaml.safe_dump(doc, stream, sort_keys=False)
    os.replace(tmp, path)


def _corners(path: str, where: str, markers) -> Dict[int, np.ndarray]:
    out = {}
    if not isinstance(markers, Mapping):
        raise ValueError(f'{path}: {where} must map marker ids to corners')
    for i, c in markers.items():
        try:
            arr = np.asarray(c, dtype=float)
            key = int(i)
        except (TypeError, ValueError):
            arr, key = np.zeros(0), -1
        if arr.shape != (4, 2) or not np.all(np.isfinite(arr)) or key < 0:
            raise ValueError(f'{path}: corners of {where} marker {i} are not 4 finite (u, v)')
        out[key] = arr
    return out


def load_reference(path: str) -> Tuple[References, np.ndarray]:
    """
    Read reference corners (camera -> id -> (4, 2)) and q_ref from a YAML file.

    Raises
    ------
    ValueError
        When the file does not hold finite (4, 2) corners per marker and a q_ref.

    """
    try:
        with open(path, 'r', encoding='utf-8') as stream:
            doc = yaml.safe_load(stream)
    except yaml.YAMLError as err:
        raise ValueError(f'{path}: not valid YAML ({str(err).splitlines()[0]})') from None
    if not isinstance(doc, dict) or 'q_ref' not in doc or not (
            'cameras' in doc or 'corners' in doc):
        raise ValueError(f'{path}: a reference file needs "cameras" (or "corners") and '
                         '"q_ref"')
    if 'cameras' in doc:
        if not isinstance(doc['cameras'], Mapping):
            raise ValueError(f'{path}: "cameras" must map camera names to markers')
        refs = {str(n): _corners(path, f'camera {n}', m) for n, m in doc['cameras'].items()}
    else:
        refs = {LEGACY_CAMERA_NAME: _corners(path, 'section', doc['corners'])}
    try:
        q_ref = np.asarray(doc['q_ref'], dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f'{path}: q_ref is not a list of numbers') from None
    if not np.all(np.isfinite(q_ref)):
        raise ValueError(f'{path}: q_ref is not finite')
    return refs, q_ref
