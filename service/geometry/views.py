"""Camera placement about an object: look-at poses for view spheres and tests."""

from __future__ import annotations

import numpy as np

from .crops import look_at_rotation
from .poses import make_pose


def look_at_pose(eye: np.ndarray, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Object -> camera pose of a camera at `eye` (object frame) looking at `target`.

    `up` (object frame) points to -y in the image where possible.
    """
    eye = np.asarray(eye, float).reshape(3)
    direction = np.asarray(target, float).reshape(3) - eye
    R_wc = look_at_rotation(direction, np.asarray(up, float))  # rows: camera axes in object frame
    return make_pose(R_wc, -R_wc @ eye)
