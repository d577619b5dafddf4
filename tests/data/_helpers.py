"""Small scenes and cameras for the data tests (NumPy, seeded)."""

import numpy as np

from jaxell.data import CalibratedImage
from jaxell.geometry import look_at  # noqa: F401  (re-exported for the tests)

K640 = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])


def ring_cameras(target, n, radius=2.0, heights=(0.3, 1.2), K=K640, size=(640, 480), phase=0.0):
    """``n`` calibrated images on a ring around ``target``, at alternating heights."""
    out = []
    for i in range(n):
        a = phase + 2 * np.pi * i / n
        h = heights[i % len(heights)]
        eye = np.asarray(target) + np.array([radius * np.cos(a), radius * np.sin(a), h])
        R, t = look_at(eye, target)
        out.append(CalibratedImage(f"im{i:03d}.png", K, R, t, *size))
    return out


def rotation_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
