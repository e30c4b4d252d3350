"""Reference corners p_s* of the reference image: save to and load from YAML."""

from typing import Dict, Mapping, Optional, Tuple

import numpy as np
import yaml


def save_reference(path: str, corners: Mapping[int, np.ndarray], q_ref: np.ndarray,
                   image_size: Optional[Tuple[int, int]] = None) -> None:
    """Write reference corners (section -> (4, 2) px) and q_ref to a YAML file."""
    doc = {
        'q_ref': [float(v) for v in np.asarray(q_ref, dtype=float).reshape(-1)],
        'corners': {int(s): [[float(x), float(y)] for x, y in np.asarray(c).reshape(4, 2)]
                    for s, c in sorted(corners.items())},
    }
    if image_size is not None:
        doc['image_size'] = [int(image_size[0]), int(image_size[1])]
    with open(path, 'w', encoding='utf-8') as stream:
        yaml.safe_dump(doc, stream, sort_keys=False)


def load_reference(path: str) -> Tuple[Dict[int, np.ndarray], np.ndarray]:
    """
    Read reference corners and q_ref from a YAML file written by save_reference.

    Raises
    ------
    ValueError
        When the file does not hold finite (4, 2) corners per section and a q_ref.

    """
    with open(path, 'r', encoding='utf-8') as stream:
        doc = yaml.safe_load(stream)
    if not isinstance(doc, dict) or 'corners' not in doc or 'q_ref' not in doc:
        raise ValueError(f'{path}: a reference file needs "corners" and "q_ref"')
    corners = {}
    for s, c in dict(doc['corners']).items():
        arr = np.asarray(c, dtype=float)
        if arr.shape != (4, 2) or not np.all(np.isfinite(arr)):
            raise ValueError(f'{path}: corners of section {s} are not 4 finite (u, v)')
        corners[int(s)] = arr
    q_ref = np.asarray(doc['q_ref'], dtype=float).reshape(-1)
    if not np.all(np.isfinite(q_ref)):
        raise ValueError(f'{path}: q_ref is not finite')
    return corners, q_ref
