"""Random valid inputs for the geometry tests (NumPy, seeded)."""

import numpy as np

from jaxell.geometry import Ellipse, Ellipsoid
from jaxell.testing import random_rotations


def random_rotation(rng, shape=()):
    return random_rotations(rng, shape)


def random_ellipse(rng, shape=(), dtype=np.float64, lo=2.0, hi=200.0):
    center = rng.uniform(0, 640, shape + (2,))
    axes = np.exp(rng.uniform(np.log(lo), np.log(hi), shape + (2,)))
    angle = rng.uniform(-4, 4, shape)
    return Ellipse.create(center, axes, angle, dtype=dtype)


def random_ellipsoid(rng, shape=(), dtype=np.float64):
    center = rng.uniform(-1, 1, shape + (3,))
    axes = rng.uniform(0.05, 0.4, shape + (3,))
    return Ellipsoid.create(center, axes, random_rotation(rng, shape), dtype=dtype)


def random_camera_facing(rng, target, shape=(), dist=(1.5, 5.0)):
    """World→camera ``(K, R, t)`` of cameras looking roughly at ``target (3,)``."""
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    az = rng.uniform(-np.pi, np.pi, shape)
    el = rng.uniform(-1.0, 1.0, shape)  # |elevation| < 57°: "up" is never the viewing axis
    d = np.stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)], axis=-1)
    eye = target + d * rng.uniform(*dist, shape + (1,))
    look = target + rng.normal(0, 0.05, shape + (3,))
    z = look - eye
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), z.shape)
    x = np.cross(z, up)
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=-2)
    t = -np.einsum("...ij,...j->...i", R, eye)
    return np.broadcast_to(K, shape + (3, 3)), R, t
