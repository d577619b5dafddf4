"""Geometry of ellipses, ellipsoids and cameras (imports nothing else of jaxell).

Pure JAX functions with leading batch dimensions, jit- and vmap-able, except the host-side
NumPy constructions of ``transforms`` (look-at cameras, axis-angle and Euler rotations,
Umeyama's similarity), which are float64 whatever the JAX configuration.
"""

from jaxell.geometry.camera import (
    camera_center,
    det3,
    inv3,
    project_ellipsoid,
    project_ellipsoid_gaussian,
    project_points,
    projection_matrix,
)
from jaxell.geometry.ellipse import (
    EMBEDDING_FORMS,
    Ellipse,
    canonical,
    conic_to_ellipse,
    dual_to_ellipse,
    ellipse_area,
    ellipse_bbox,
    ellipse_from_box,
    ellipse_points,
    ellipse_to_conic,
    ellipse_to_dual,
    embedding,
    radial_distance,
    sampling_grid,
    shape_matrix,
    transform_ellipse,
)
from jaxell.geometry.ellipsoid import (
    Ellipsoid,
    dual_to_ellipsoid,
    ellipsoid_points,
    ellipsoid_to_dual,
)
from jaxell.geometry.overlap import (
    bhattacharyya,
    ellipse_intersection_area,
    ellipse_iou,
    gaussian_wasserstein,
)
from jaxell.geometry.reconstruct import reconstruct_ellipsoid
from jaxell.geometry.transforms import (
    axis_angle,
    euler_rotations,
    look_at,
    similarity_camera,
    similarity_ellipsoid,
    umeyama,
)

__all__ = [
    "EMBEDDING_FORMS",
    "Ellipse",
    "Ellipsoid",
    "axis_angle",
    "bhattacharyya",
    "camera_center",
    "det3",
    "inv3",
    "canonical",
    "conic_to_ellipse",
    "dual_to_ellipse",
    "dual_to_ellipsoid",
    "ellipse_area",
    "ellipse_bbox",
    "ellipse_from_box",
    "ellipse_intersection_area",
    "ellipse_iou",
    "ellipse_points",
    "ellipse_to_conic",
    "ellipse_to_dual",
    "ellipsoid_points",
    "ellipsoid_to_dual",
    "embedding",
    "euler_rotations",
    "radial_distance",
    "gaussian_wasserstein",
    "look_at",
    "project_ellipsoid",
    "project_ellipsoid_gaussian",
    "project_points",
    "projection_matrix",
    "reconstruct_ellipsoid",
    "sampling_grid",
    "shape_matrix",
    "similarity_camera",
    "similarity_ellipsoid",
    "transform_ellipse",
    "umeyama",
]
