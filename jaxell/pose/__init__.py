"""Pose solvers: P3P, P1E, P2E, refinement, and localisation from detections (RANSAC)."""

from jaxell.pose.p1e import position_from_ellipse
from jaxell.pose.p2e import p2e
from jaxell.pose.p3p import p3p
from jaxell.pose.ransac import Localization, LocalizeConfig, localize, localize_batch
from jaxell.pose.refine import refine_pose

__all__ = [
    "Localization",
    "LocalizeConfig",
    "localize",
    "localize_batch",
    "p2e",
    "p3p",
    "position_from_ellipse",
    "refine_pose",
]
