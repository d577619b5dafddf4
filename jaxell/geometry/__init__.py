"""Pure-JAX geometry of ellipses, ellipsoids and cameras (imports nothing else of jaxell)."""

from jaxell.geometry.camera import (
    camera_center,
    look_at,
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

__all__ = [
    "EMBEDDING_FORMS",
    "Ellipse",
    "Ellipsoid",
    "bhattacharyya",
    "camera_center",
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
    "gaussian_wasserstein",
    "look_at",
    "project_ellipsoid",
    "project_ellipsoid_gaussian",
    "project_points",
    "projection_matrix",
    "reconstruct_ellipsoid",
    "sampling_grid",
    "shape_matrix",
    "transform_ellipse",
]
