"""Synthetic LINEMOD-like and room datasets, rendered by a JAX ray caster over analytic solids.

- `generate` (and ``python -m jaxell.data.synth``) writes a BOP dataset;
- `library` holds the 23 objects (15 LINEMOD-like ones with LINEMOD's names and obj_ids, and
  8 pieces of furniture), unions of 2–6 ellipsoids, boxes and cylinders;
- `layout_linemod` / `layout_room` and `camera_linemod` / `camera_room` sample scenes and views;
- `prepare` and `render` (`render_exact`) are the renderer.
"""

from jaxell.data.synth.dataset import generate, preset_intrinsics, render_view, sensor
from jaxell.data.synth.objects import LINEMOD_NAMES, ROOM_NAMES, ObjectModel, library
from jaxell.data.synth.raycast import Lights, SceneArrays, prepare, render, render_exact
from jaxell.data.synth.scenes import (
    LINEMOD_K,
    PRESETS,
    ROOM_K,
    Layout,
    camera_linemod,
    camera_room,
    layout_linemod,
    layout_room,
)

__all__ = [
    "LINEMOD_K",
    "LINEMOD_NAMES",
    "Layout",
    "Lights",
    "ObjectModel",
    "PRESETS",
    "ROOM_K",
    "ROOM_NAMES",
    "SceneArrays",
    "camera_linemod",
    "camera_room",
    "generate",
    "layout_linemod",
    "layout_room",
    "library",
    "prepare",
    "preset_intrinsics",
    "render",
    "render_exact",
    "render_view",
    "sensor",
]
