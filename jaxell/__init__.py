"""jaxell: object-based camera pose estimation from ellipsoids, in JAX."""

__version__ = "0.1.0"
