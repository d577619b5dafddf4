"""Synthetic datasets written in BOP format: layout → views → render → sensor model → files.

Deterministic: scene ``s`` is drawn from ``default_rng([seed, s])`` and its image ``i`` from
``default_rng([seed, s, i])``, so an image does not depend on which others were made, and a
rerun (or a resumed run) writes the same bytes. Resumable: images already recorded in a
scene's JSON files are skipped.

Per image: ``rgb`` (PNG), ``depth`` (uint16 PNG, mm, ``depth_scale`` 1), ``mask`` and
``mask_visib`` per annotated instance, ``scene_camera`` (with ``cam_R_w2c``/``cam_t_w2c``),
``scene_gt`` and ``scene_gt_info``. Annotated: the target alone for ``linemod`` (as BOP's
``lm``, whose scenes annotate only their own object; the clutter is still rendered and
occludes it), every instance for ``room``, in a fixed order, so the gt index is the instance id
across a scene. For instances cut by the image border, ``px_count_all`` and
``bbox_obj`` come from a coarser render (¼ resolution) of a 3× larger field of view, as BOP's
own ``calc_gt_info`` renders beyond the image; so ``visib_fract`` counts truncation.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from jaxell.data import bop
from jaxell.data.synth import raycast, scenes
from jaxell.data.synth.objects import LINEMOD_NAMES, ROOM_NAMES, by_id, library

__all__ = ["ViewSpec", "generate", "render_view", "sensor", "preset_intrinsics"]

_SIL_SCALE = 0.25  # resolution of the enlarged silhouette render
_SIL_SPAN = 3  # its field of view, in image widths and heights


@dataclasses.dataclass(frozen=True)
class ViewSpec:
    """Image size and intrinsics for a preset at a resolution ``scale`` (1: 640×480)."""

    K: np.ndarray
    width: int
    height: int


def preset_intrinsics(preset: str, scale: float = 1.0) -> ViewSpec:
    """The preset's camera, scaled: pixel centres map as ``u' = s (u + ½) − ½``."""
    K = scenes.LINEMOD_K if preset == "linemod" else scenes.ROOM_K
    w, h = scenes.LINEMOD_SIZE
    Ks = K.copy()
    Ks[:2, :2] *= scale
    Ks[:2, 2] = scale * (K[:2, 2] + 0.5) - 0.5
    return ViewSpec(Ks, max(1, round(w * scale)), max(1, round(h * scale)))


def prepare_layout(layout: scenes.Layout) -> raycast.SceneArrays:
    cfg = scenes.PRESETS[layout.preset]
    return raycast.prepare(
        layout.solids,
        layout.lights,
        layout.proxies,
        layout.background,
        n_solids=cfg["n_solids"],
        n_planes=cfg["n_planes"],
        n_proxies=cfg["n_proxies"],
    )


def render_view(arrays, layout, view: ViewSpec, R, t, supersample: int = 1) -> dict:
    """Render one view exactly (re-rendered with a larger K if a tile overflows), as NumPy."""
    K = scenes.PRESETS[layout.preset]["K"]
    out = raycast.render_exact(
        arrays, view.K, R, t, width=view.width, height=view.height, K=K, supersample=supersample
    )
    return {k: np.asarray(v) for k, v in out.items()}


def sensor(rng: np.random.Generator, rgb_linear: np.ndarray, noise: bool = True) -> np.ndarray:
    """Linear RGB → 8-bit sRGB-like image with exposure jitter, optional blur and noise."""
    img = np.asarray(rgb_linear, np.float32)
    if noise:
        img = img * np.float32(rng.uniform(0.85, 1.2))
    img = np.clip(img, 0.0, 1.0) ** np.float32(1 / 2.2)
    if noise:
        if rng.uniform() < 0.25:
            img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.4, 1.0))
        sigma = np.float32(rng.uniform(1.0, 3.5) / 255.0)
        img = img + sigma * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _silhouettes(arrays, layout, view: ViewSpec, R, t, instances):
    """Full silhouette area (px) and xyxy box of the given instances, beyond the image border."""
    s, W, H = _SIL_SCALE, view.width, view.height
    Wv, Hv = int(round(_SIL_SPAN * W * s)), int(round(_SIL_SPAN * H * s))
    Kv = view.K.copy()
    Kv[:2, :2] *= s
    off = np.array([W * (_SIL_SPAN - 1) / 2, H * (_SIL_SPAN - 1) / 2])
    Kv[:2, 2] = s * (view.K[:2, 2] + off + 0.5) - 0.5
    K = scenes.PRESETS[layout.preset]["K"]
    geo = dict(width=Wv, height=Hv, tile=16, supersample=1)
    while True:
        tt, idx, overflow = raycast._trace(arrays, Kv, R, t, K=K, **geo)
        if int(overflow) == 0 or K >= len(arrays.solids):
            break
        K = min(2 * K, len(arrays.solids))
    _, _, hits = raycast._nearest(arrays, tt, idx)
    hits = np.asarray(raycast.to_image(hits, **geo))
    area, boxes = np.zeros(len(instances)), np.full((len(instances), 4), np.nan)
    for j, k in enumerate(instances):
        m = (hits >> k) & 1 > 0
        if not m.any():
            continue
        area[j] = m.sum() / (s * s)
        ys, xs = np.nonzero(m)
        # Virtual pixel centres back to real pixel coordinates, edges half a pixel out.
        to_x = lambda x: (x + 0.5) / s - 0.5 - off[0]
        to_y = lambda y: (y + 0.5) / s - 0.5 - off[1]
        boxes[j] = [
            to_x(xs.min() - 0.5),
            to_y(ys.min() - 0.5),
            to_x(xs.max() + 0.5),
            to_y(ys.max() + 0.5),
        ]
    return area, boxes


def _write_image(writer, i, rng, rendered, objs, px_all, view, R, t, noise):
    writer.add(
        i,
        sensor(rng, rendered["rgb"], noise),
        view.K,
        objs,
        depth_mm=rendered["depth"].astype(np.float64) * 1000.0,
        R_w2c=R,
        t_w2c=t,
        px_count_all=px_all,
    )


def _truncated(mask: np.ndarray) -> bool:
    return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def _annotated(layout) -> list[int]:
    """The instances a frame annotates: the target alone for ``linemod``, else all."""
    if layout.preset == "linemod":
        return [layout.target]
    return list(range(len(layout.instances)))


def _frame_objects(layout, out, R, t):
    """Per annotated instance: its index in the layout, pose (model→camera), masks."""
    inst, hits = out["instance"], out["hits"]
    objs = []
    for k in _annotated(layout):
        it = layout.instances[k]
        R_m2c = R @ it.R
        t_m2c = R @ it.t + t
        objs.append(
            {
                "index": k,
                "obj_id": it.obj_id,
                "R": R_m2c,
                "t": t_m2c,
                "mask": ((hits >> k) & 1) > 0,
                "mask_visib": inst == k,
            }
        )
    return objs


def _annotations(arrays, layout, view: ViewSpec, rendered, R, t):
    """The annotated instances of a rendered view (``_frame_objects``) and their full
    silhouette areas ``px_all``; an instance cut by the image border gets its area and
    ``bbox_obj`` from ``_silhouettes``."""
    objs = _frame_objects(layout, rendered, R, t)
    px_all = [int(o["mask"].sum()) for o in objs]
    cut = [j for j, o in enumerate(objs) if _truncated(o["mask"])]
    if cut:
        area, boxes = _silhouettes(arrays, layout, view, R, t, [objs[j]["index"] for j in cut])
        for a, b, j in zip(area, boxes, cut, strict=True):
            if np.isfinite(b[0]):
                px_all[j] = max(px_all[j], int(round(a)))
                objs[j]["bbox_obj_xywh"] = bop.xyxy_to_xywh(b)
    return objs, px_all


def _scene_list(preset: str, objects: Sequence[str] | None, n_scenes: int):
    if preset == "linemod":
        names = list(LINEMOD_NAMES) if not objects else list(objects)
        return [(library([n])[n].obj_id, n) for n in names]
    return [(s + 1, None) for s in range(n_scenes)]


def _parse_objects(objects, preset):
    if not objects:
        return None
    out = []
    for o in objects:
        name = by_id(int(o)) if str(o).isdigit() else str(o)
        if name not in LINEMOD_NAMES:
            raise ValueError(f"unknown object {o!r}; choose among {list(LINEMOD_NAMES)}")
        out.append(name)
    return out


def generate(
    preset: str,
    out: str | Path,
    objects: Sequence[str] | None = None,
    images: int = 100,
    seed: int = 0,
    split: str = "test",
    n_scenes: int = 1,
    scale: float = 1.0,
    supersample: int = 1,
    noise: bool = True,
    progress: bool = True,
) -> Path:
    """Write (or complete) a synthetic BOP dataset at ``out``; returns ``out``.

    **Arguments:**
    - `preset`: ``linemod`` (one scene per target object, scene id = obj id, like BOP's
      ``lm``) or ``room`` (``n_scenes`` rooms).
    - `objects`: names or obj_ids of the targets (``linemod``) or of the small objects that may
      stand on the tables (``room``); default all 15.
    - `images`: images per scene; `seed`; `split`: the split folder name.
    - `scale`: image resolution relative to 640×480 (intrinsics scaled to match).
    - `supersample`: 1, or 2 for 2×2 rays per pixel; `noise`: sensor model on/off.
    """
    if preset not in scenes.PRESETS:
        raise ValueError(f"preset must be one of {list(scenes.PRESETS)}, got {preset!r}")
    out = Path(out)
    names = _parse_objects(objects, preset)
    view = preset_intrinsics(preset, scale)
    models = library(LINEMOD_NAMES if preset == "linemod" else LINEMOD_NAMES + ROOM_NAMES)
    bop.write_camera(out, view.K, view.width, view.height)
    info_path = out / "models" / "models_info.json"
    if not info_path.is_file():
        bop.write_models(
            out,
            {
                m.obj_id: {"points": m.points, "normals": m.normals, "colors": m.colors,
                           "name": m.name}
                for m in models.values()
            },
        )  # fmt: skip
    todo = []
    for scene_id, target in _scene_list(preset, names, n_scenes):
        writer = bop.BopSceneWriter(out / split / f"{scene_id:06d}")
        missing = [i for i in range(images) if not writer.done(i)]
        todo.append((scene_id, target, writer, missing))
    total = sum(len(m) for *_, m in todo)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc=f"synth {preset}", unit="img")
    for scene_id, target, writer, missing in todo:
        if not missing:
            continue
        srng = np.random.default_rng([seed, scene_id])
        if preset == "linemod":
            layout = scenes.layout_linemod(srng, target)
        else:
            layout = scenes.layout_room(srng, names)
        arrays = prepare_layout(layout)
        # The sensor model, masks and file writing of image i run in a worker thread while
        # image i + 1 renders (both release the GIL): ~1.5× faster on two cores.
        with ThreadPoolExecutor(max_workers=1) as pool:
            pending: deque = deque()
            for i in missing:
                irng = np.random.default_rng([seed, scene_id, i])
                if preset == "linemod":
                    R, t = scenes.camera_linemod(irng, layout)
                else:
                    R, t = scenes.camera_room(irng, layout, i)
                rendered = render_view(arrays, layout, view, R, t, supersample)
                objs, px_all = _annotations(arrays, layout, view, rendered, R, t)
                while len(pending) >= 2:
                    pending.popleft().result()
                pending.append(
                    pool.submit(
                        _write_image, writer, i, irng, rendered, objs, px_all, view, R, t, noise
                    )
                )
                if bar is not None:
                    bar.update(1)
            for f in pending:
                f.result()
        writer.flush()
    if bar is not None:
        bar.close()
    return out
