"""Localising many frames: one batched RANSAC for the frames it can take, the rest one by one.

``localize_frames`` is what the experiments and ``python -m jaxell localize`` call: frames
with ≥ 3 usable detections (a same-category object in the scene model) and the same
intrinsics go through one ``localize_batch`` call (one compilation, the batch sharded over the
devices when ``sharding`` is given); the others through ``localize`` (P2E for two detections,
P1E for one with a known orientation). ``pose_record`` is a localisation as JSON.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from jaxell.detections import Detections
from jaxell.pose.ransac import Localization, LocalizeConfig, localize, localize_batch

__all__ = ["localize_frames", "merge_timings", "pose_record", "usable_detections"]


def usable_detections(detections: Detections, scene) -> int:
    """How many of ``detections`` have a same-category object in ``scene``."""
    return int(np.isin(detections.categories, scene.category_ids).sum())


def localize_frames(
    detections: Sequence[Detections],
    scene,
    K,
    config: LocalizeConfig | None = None,
    *,
    warmup: bool = False,
    sharding=None,
    distributed: bool = True,
    progress: bool = False,
) -> tuple[list[Localization], dict]:
    """Camera poses of many frames from their detections and the scene model.

    **Arguments:**
    - `detections`: one ``Detections`` per frame (with predicted ellipses or not).
    - `scene`: the ``SceneModel``; `config`: the ``LocalizeConfig`` of every frame (default
      ``LocalizeConfig()``).
    - `K`: ``(3, 3)`` intrinsics shared by every frame, or one ``(3, 3)`` per frame.
    - `warmup`: run the batched call once before the timed one (compilation excluded from
      the timing).
    - `sharding`: a ``jax.sharding.NamedSharding`` over the batched frames (see
      ``localize_batch``).
    - `distributed`: in a multi-process run (``jaxell.pipeline.distributed``), each process
      localises its share of the frames (round-robin) and every process gets all the results;
      False: this process localises all it is given (a caller that shares the frames itself).

    **Returns:** ``(localizations, timing)``; ``timing`` holds ``batched_frames``,
    ``batch_first_call_s`` (the warm-up's seconds, 0 without), ``batch_call_s`` and ``ms``,
    each frame's share of its call in milliseconds (in a multi-process run, summed or the
    longest over the processes, ``merge_timings``).
    """
    from tqdm import tqdm

    from jaxell.pipeline import distributed as dist

    config = LocalizeConfig() if config is None else config
    if distributed and dist.process_count() > 1:
        n = len(detections)
        Ks = np.asarray(K, np.float64)
        Ks = np.broadcast_to(Ks, (n, 3, 3)) if Ks.shape == (3, 3) else Ks
        mine = dist.shard(n)
        locs, timing = localize_frames(
            [detections[i] for i in mine], scene, Ks[mine] if len(mine) else np.zeros((0, 3, 3)),
            config, warmup=warmup, sharding=sharding, distributed=False, progress=progress,
        )  # fmt: skip
        ms = timing.pop("ms")
        out = dist.gather(list(zip(locs, ms, strict=True)), n)
        timing = merge_timings(dist.allgather(timing))
        timing["ms"] = [m for _, m in out]
        return [loc for loc, _ in out], timing
    n = len(detections)
    Ks = np.asarray(K, np.float64)
    if Ks.shape == (3, 3):
        Ks = np.broadcast_to(Ks, (n, 3, 3))
    if Ks.shape != (n, 3, 3):
        raise ValueError(f"K must be (3, 3) or ({n}, 3, 3), got {np.shape(K)}")
    K0 = Ks[0] if n else None
    batched = [
        i
        for i, d in enumerate(detections)
        if usable_detections(d, scene) >= 3 and np.array_equal(Ks[i], K0)
    ]
    locs: list[Localization | None] = [None] * n
    ms = [0.0] * n
    timing = {"batched_frames": len(batched), "batch_first_call_s": 0.0, "batch_call_s": 0.0}
    if batched:
        frames = [detections[i] for i in batched]
        t0 = time.perf_counter()
        if warmup:
            localize_batch(frames, scene, K0, config=config, sharding=sharding)
        t1 = time.perf_counter()
        out = localize_batch(frames, scene, K0, config=config, sharding=sharding)
        t2 = time.perf_counter()
        timing.update(batch_first_call_s=t1 - t0 if warmup else 0.0, batch_call_s=t2 - t1)
        for i, loc in zip(batched, out, strict=True):
            locs[i], ms[i] = loc, 1000 * (t2 - t1) / len(batched)
    single = [i for i in range(n) if locs[i] is None]
    for i in tqdm(single, desc="localize", unit="frame", disable=not progress or not single):
        t0 = time.perf_counter()
        locs[i] = localize(detections[i], scene, Ks[i], config=config)
        ms[i] = 1000 * (time.perf_counter() - t0)
    timing["ms"] = ms
    return locs, timing


def merge_timings(timings: Sequence[dict]) -> dict:
    """The ``localize_frames`` timings of several processes as one: frame counts summed,
    call times the longest (the processes run at once)."""
    out = {"batched_frames": sum(t["batched_frames"] for t in timings)}
    for k in ("batch_first_call_s", "batch_call_s"):
        out[k] = max(t[k] for t in timings)
    return out


def pose_record(loc: Localization) -> dict:
    """A localisation as JSON: ``ok``, ``reason``, ``solver``, world→camera ``R``, ``t`` and the
    camera centre (None without a pose), ``score``, ``inliers`` (the object id matched to each
    detection, −1: none), ``iou`` and ``n_hypotheses``."""
    ok = bool(loc.ok)
    return {
        "ok": ok,
        "reason": loc.reason,
        "solver": loc.solver,
        "R": loc.R.tolist() if ok else None,
        "t": loc.t.tolist() if ok else None,
        "center": (-loc.R.T @ loc.t).tolist() if ok else None,
        "score": float(loc.score),
        "inliers": [int(v) for v in loc.inliers],
        "iou": [float(v) for v in loc.iou],
        "n_hypotheses": int(loc.n_hypotheses),
    }
