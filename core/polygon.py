"""Plane-polygon helpers shared by plane boundaries, occluder meshes and render regions."""
from __future__ import annotations

import numpy as np


def signed_area(xy: np.ndarray) -> float:
    """Shoelace area of a closed 2D polygon (N, 2): positive when counter-clockwise; right for concave ones too."""
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))
