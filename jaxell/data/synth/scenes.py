"""Scene presets: ``linemod`` (one object on a table, LINEMOD-like views) and ``room``.

A `Layout` is the static part of a BOP scene (solids, object instances and their poses,
lights); `camera_linemod` / `camera_room` sample the per-image views. Everything is drawn from
NumPy generators seeded by the caller, so a (seed, scene, image) triple fixes an image.

``linemod``: the world is the target object's model frame (z up, origin at its box centre),
so ``cam_R_w2c = cam_R_m2c`` of the target. The target stands on a textured table (a
half-space) with 3–6 clutter objects from the library around it, a wall behind, 1–3 point
lights. Cameras lie on a sphere cap 0.5–1.3 m from the target, elevation 15°–75°, looking at
it (±2 cm), with a random roll of ±30°; intrinsics are LINEMOD's (``LINEMOD_K``, 640×480).

``room``: an 18 × 15 m room (floor, 4 walls, ceiling) with 8–12 objects: three chairs around
a table, 1–3 small library objects on the table and furniture on a ring 2.2–2.8 m around it
(categories may repeat). Cameras move on trajectories around the table, looking at the scene,
``ROOM_LOOP`` views each (``room_trajectory``): every fifth one is *far* (5.6–6.9 m from the
centre), the others *near* (3.6–4.9 m, 1.2–1.8 m high, objects 1–7 m away). Each trajectory is
its own closed curve (phase, direction, radial and height wobble), so two near trajectories
cover the same band of space without repeating each other's views, as the train and test
sequences of 7-Scenes do.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxell.data.synth import primitives as pr
from jaxell.data.synth.objects import LINEMOD_NAMES, ObjectModel, library, material
from jaxell.data.synth.raycast import Lights
from jaxell.geometry import Ellipsoid, look_at

__all__ = [
    "Layout",
    "Instance",
    "LINEMOD_K",
    "LINEMOD_SIZE",
    "ROOM_K",
    "layout_linemod",
    "layout_room",
    "camera_linemod",
    "camera_room",
    "room_trajectory",
    "ROOM_LOOP",
    "PRESETS",
]

LINEMOD_K = np.array([[572.41, 0.0, 325.26], [0.0, 573.57, 242.04], [0.0, 0.0, 1.0]])
LINEMOD_SIZE = (640, 480)
ROOM_K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])

#: Renderer sizes per preset (bounded solids, half-spaces, shadow proxies, solids per tile).
PRESETS = {
    "linemod": {"n_solids": 48, "n_planes": 2, "n_proxies": 8, "K": 10},
    "room": {"n_solids": 96, "n_planes": 6, "n_proxies": 16, "K": 16},
}


@dataclasses.dataclass(frozen=True)
class Instance:
    """An object placed in the world: ``X_world = R X_model + t`` (metres)."""

    name: str
    obj_id: int
    R: np.ndarray
    t: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class Layout:
    """A static scene: world `solids`, `instances` (their ``obj`` index is their position),
    `lights`, shadow `proxies` (one ellipsoid per instance), the world `up`, and for
    ``linemod`` the `target` instance (0) and the table height `table_z`.
    """

    preset: str
    solids: pr.Solids
    instances: tuple[Instance, ...]
    lights: Lights
    proxies: Ellipsoid
    up: np.ndarray
    background: np.ndarray
    target: int | None = None
    table_z: float = 0.0
    center: np.ndarray | None = None


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _proxy(model: ObjectModel, R, t):
    """Moment ellipsoid of the object's surface samples (≈ its volume's), world frame."""
    P = model.points @ R.T + t
    c = P.mean(0)
    w, V = np.linalg.eigh(np.cov((P - c).T))
    V = V * np.sign(np.linalg.det(V))
    return c, np.sqrt(np.maximum(w, 1e-8)) * 1.7, V


def _place(models, names, R_list, t_list, parts, proxies):
    insts = []
    for name, R, t in zip(names, R_list, t_list, strict=True):
        m = models[name]
        k = len(insts)
        parts.append(m.solids.transformed(R, t).with_obj(k))
        proxies.append(_proxy(m, R, t))
        insts.append(Instance(name, m.obj_id, R, t))
    return insts


def _lights(rng, center, n_range=(1, 3), height=(0.8, 2.0), spread=1.2, scale=1.0):
    n = int(rng.integers(n_range[0], n_range[1] + 1))
    pos, col, rad = [], [], []
    for i in range(n):
        a = rng.uniform(0, 2 * np.pi)
        r = rng.uniform(0.3, spread)
        pos.append(center + np.array([r * np.cos(a), r * np.sin(a), rng.uniform(*height)]))
        warm = rng.uniform(-0.08, 0.08)
        base = (1.0 if i == 0 else rng.uniform(0.25, 0.5)) * scale
        col.append(base * np.array([1.0 + warm, 1.0, 1.0 - warm]))
        rad.append(np.linalg.norm(pos[-1] - center))
    amb = rng.uniform(0.12, 0.25) * np.array([1.0, 1.0, 1.05])
    return Lights(np.array(pos), np.array(col), np.array(rad), amb)


def _table_material(rng):
    """A table top: wood grain, felt, tiles or a striped cloth, in muted colours.

    Returns the material and the texture scale (metres per local unit of the half-space).
    """
    kind = str(rng.choice(["wood", "noise", "checker", "stripes"], p=[0.45, 0.3, 0.15, 0.1]))
    grey = rng.uniform(0.3, 0.7)
    base = (0.5 * rng.uniform(0.2, 0.8, 3) + 0.5 * grey) ** 2.2
    contrast = {"wood": 0.8, "noise": 0.75, "checker": 0.6, "stripes": 0.65}[kind]
    other = np.clip(base * rng.uniform(contrast - 0.1, contrast + 0.1), 0, 1)
    scale = {"wood": 0.06, "noise": 0.015, "checker": 0.1, "stripes": 0.04}[kind]
    surface = dict(
        color=base,
        color2=other,
        texture=kind,
        tex_freq=rng.uniform(0.8, 1.25),
        tex_axis=int(rng.integers(0, 2)),
    )
    return surface, scale


def _scatter(rng, models, names, r_range, keep_out, existing, max_tries=200):
    """Positions on the table (xy) for ``names``: in the ring ``r_range`` and not overlapping
    (bounding circles); ``keep_out`` is the radius kept free around the origin.
    """
    placed = []
    circles = list(existing)
    for name in names:
        m = models[name]
        rad = 0.5 * float(np.hypot(m.bbox_size[0], m.bbox_size[1]))
        for _ in range(max_tries):
            a = rng.uniform(0, 2 * np.pi)
            r = rng.uniform(*r_range)
            xy = np.array([r * np.cos(a), r * np.sin(a)])
            if np.linalg.norm(xy) < keep_out + rad:
                continue
            if all(np.linalg.norm(xy - c) > rad + cr + 0.01 for c, cr in circles):
                break
        else:
            continue
        circles.append((xy, rad))
        placed.append((name, xy, rng.uniform(0, 2 * np.pi)))
    return placed


def layout_linemod(rng: np.random.Generator, target: str, pool=LINEMOD_NAMES) -> Layout:
    """One ``linemod`` scene around ``target`` (see the module docstring)."""
    models = library(LINEMOD_NAMES)
    tm = models[target]
    table_z = tm.base_z
    others = [n for n in pool if n != target]
    n_clutter = int(rng.integers(3, 7))
    chosen = list(rng.choice(others, size=min(n_clutter, len(others)), replace=False))
    t_rad = 0.5 * float(np.hypot(tm.bbox_size[0], tm.bbox_size[1]))
    spots = _scatter(rng, models, chosen, (0.12, 0.45), t_rad, [(np.zeros(2), t_rad)])
    names = [target] + [s[0] for s in spots]
    Rs = [np.eye(3)] + [_rot_z(s[2]) for s in spots]
    ts = [np.zeros(3)] + [
        np.array([s[1][0], s[1][1], table_z - models[s[0]].base_z]) for s in spots
    ]
    parts, proxies = [], []
    insts = _place(models, names, Rs, ts, parts, proxies)
    surface, tex_scale = _table_material(rng)
    table = pr.half_space([0, 0, table_z], [0, 0, 1], texture_scale=tex_scale, **surface)
    a = rng.uniform(0, 2 * np.pi)
    wall_d = rng.uniform(1.6, 3.0)
    wall_n = np.array([np.cos(a), np.sin(a), 0.0])
    wall_col = rng.uniform(0.45, 0.85, 3) ** 2.2
    wall = pr.half_space(
        wall_n * wall_d,
        -wall_n,
        texture_scale=0.2,
        color=wall_col,
        color2=wall_col * 0.85,
        texture="noise",
        tex_freq=1.0,
    )
    lights = _lights(rng, np.array([0.0, 0.0, table_z]))
    solids = pr.concat(parts + [table, wall])
    c, ax, V = (np.stack(x) for x in zip(*proxies, strict=True))
    return Layout(
        "linemod",
        solids,
        tuple(insts),
        lights,
        Ellipsoid(c, ax, V),
        np.array([0.0, 0.0, 1.0]),
        wall_col * 0.6,
        target=0,
        table_z=table_z,
        center=np.zeros(3),
    )


def camera_linemod(rng: np.random.Generator, layout: Layout, max_tries: int = 50):
    """World→camera ``(R, t)`` on the sphere cap around the target (module docstring)."""
    models = library(LINEMOD_NAMES)
    for _ in range(max_tries):
        dist = rng.uniform(0.5, 1.3)
        el = np.deg2rad(rng.uniform(15.0, 75.0))
        az = rng.uniform(0, 2 * np.pi)
        eye = dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        # Keep the camera out of the clutter's bounding spheres.
        clear = True
        for inst in layout.instances[1:]:
            r = 0.5 * float(np.linalg.norm(models[inst.name].bbox_size)) + 0.05
            if np.linalg.norm(eye - inst.t) < r:
                clear = False
        if clear:
            break
    look = rng.normal(0.0, 0.02, 3)
    return look_at(eye, look, roll=np.deg2rad(rng.uniform(-30.0, 30.0)))


# ---------------------------------------------------------------------- room

_ROOM = (18.0, 15.0, 3.0)  # x, y, height (m)


def layout_room(rng: np.random.Generator, pool=None) -> Layout:
    """One ``room`` scene (module docstring); ``pool`` limits the small objects on tables."""
    small_pool = list(LINEMOD_NAMES if pool is None else pool)
    furniture = ("sofa", "bookshelf", "floorlamp", "plant", "tv", "cabinet")
    models = library(list(LINEMOD_NAMES) + ["chair", "table", *furniture])
    names, Rs, ts = [], [], []
    # A table with three chairs around it, near the centre.
    tc = rng.uniform(-0.6, 0.6, 2)
    ta = rng.uniform(0, np.pi)
    names.append("table")
    Rs.append(_rot_z(ta))
    ts.append(np.array([tc[0], tc[1], -models["table"].base_z]))
    for side in rng.permutation(4)[:3]:
        ang = ta + side * np.pi / 2
        off = (1.0 if side % 2 == 0 else 0.75) + rng.uniform(-0.05, 0.1)
        p = tc + off * np.array([np.cos(ang), np.sin(ang)])
        names.append("chair")
        Rs.append(_rot_z(ang + rng.uniform(-0.3, 0.3)))
        ts.append(np.array([p[0], p[1], -models["chair"].base_z]))
    table_top = ts[0][2] + models["table"].bbox_min[2] + models["table"].bbox_size[2]
    # Small objects on the table.
    n_small = int(rng.integers(1, 4))
    for name in rng.choice(small_pool, size=n_small, replace=False):
        m = models[str(name)]
        local = rng.uniform([-0.45, -0.25], [0.45, 0.25])
        R_t = _rot_z(ta)
        p = tc + R_t[:2, :2] @ local
        names.append(str(name))
        Rs.append(_rot_z(rng.uniform(0, 2 * np.pi)))
        ts.append(np.array([p[0], p[1], table_top - m.base_z]))
    # Other furniture on the floor, on a ring around the table, facing it.
    n_total = int(rng.integers(8, 13))
    n_furn = max(0, n_total - len(names))
    kinds = rng.choice(furniture, size=n_furn, replace=n_furn > len(furniture))
    angles = rng.permutation(np.linspace(0, 2 * np.pi, max(n_furn, 1), endpoint=False))
    for name, ang in zip(kinds, angles, strict=False):
        m = models[str(name)]
        ang = ang + rng.uniform(-0.2, 0.2)
        p = tc + rng.uniform(2.2, 2.8) * np.array([np.cos(ang), np.sin(ang)])
        names.append(str(name))
        Rs.append(_rot_z(ang + np.pi + rng.uniform(-0.3, 0.3)))
        ts.append(np.array([p[0], p[1], -m.base_z]))
    parts, proxies = [], []
    insts = _place(models, names, Rs, ts, parts, proxies)
    X, Y, H = _ROOM
    surface, tex_scale = _table_material(rng)
    floor = pr.half_space([0, 0, 0], [0, 0, 1], texture_scale=4 * tex_scale, **surface)
    wall_col = rng.uniform(0.55, 0.9, 3) ** 2.2
    wm = dict(
        color=wall_col, color2=wall_col * 0.85, texture="noise", tex_freq=1.0, texture_scale=0.4
    )
    walls = [
        pr.half_space([X / 2, 0, 0], [-1, 0, 0], **wm),
        pr.half_space([-X / 2, 0, 0], [1, 0, 0], **wm),
        pr.half_space([0, Y / 2, 0], [0, -1, 0], **wm),
        pr.half_space([0, -Y / 2, 0], [0, 1, 0], **wm),
        pr.half_space(
            [0, 0, H], [0, 0, -1], texture_scale=0.5, **material("e8e8e8", "d0d0d0", "noise", 1.0)
        ),
    ]
    lights = _lights(rng, np.zeros(3), (2, 3), (2.4, 2.8), 3.0, scale=1.0)
    solids = pr.concat(parts + [floor, *walls])
    c, ax, V = (np.stack(x) for x in zip(*proxies, strict=True))
    return Layout(
        "room",
        solids,
        tuple(insts),
        lights,
        Ellipsoid(c, ax, V),
        np.array([0.0, 0.0, 1.0]),
        wall_col * 0.5,
        center=np.array([tc[0], tc[1], 0.6]),
    )


#: Views per trajectory of the ``room`` preset; a view's pose depends only on its index, so a
#: dataset extended with more images keeps the poses of the ones it has.
ROOM_LOOP = 120
#: Every ``ROOM_FAR_EVERY``-th trajectory (the 5th, 10th, …) is a far one.
ROOM_FAR_EVERY = 5
_NEAR_R, _FAR_R = (4.25, 0.6), (6.25, 0.6)  # mean radius and wobble amplitude (m)


def room_trajectory(i: int) -> tuple[int, str]:
    """The trajectory of ``room`` view ``i``: its index ``i // ROOM_LOOP`` and its kind,
    ``"near"`` or ``"far"`` (module docstring)."""
    k = int(i) // ROOM_LOOP
    return k, "far" if k % ROOM_FAR_EVERY == ROOM_FAR_EVERY - 1 else "near"


def _trajectory_shape(k: int) -> dict:
    """The curve of trajectory ``k``: fixed per index (not per room), so that every room has the
    same set of distinct trajectories. Trajectory 0 is the loop of the earlier, single-loop
    room (``r = 4.25 + 0.6 sin 3a``, ``h = 1.5 + 0.3 sin 2a``): short datasets keep its views."""
    if k == 0:
        return {"phase": 0.0, "direction": 1.0, "r_freq": 3, "r_phase": 0.0, "h_freq": 2,
                "h_phase": 0.0}  # fmt: skip
    g = np.random.default_rng([20261216, k])
    return {
        "phase": g.uniform(0, 2 * np.pi),
        "direction": 1.0 if g.random() < 0.5 else -1.0,
        "r_freq": int(g.integers(2, 5)),
        "r_phase": g.uniform(0, 2 * np.pi),
        "h_freq": int(g.integers(1, 4)),
        "h_phase": g.uniform(0, 2 * np.pi),
    }


def camera_room(rng: np.random.Generator, layout: Layout, i: int):
    """View ``i``: position ``i % ROOM_LOOP`` along trajectory ``room_trajectory(i)`` around the
    room's centre (module docstring), with jitter from ``rng``."""
    k, kind = room_trajectory(i)
    q = _trajectory_shape(k)
    r0, amp = _FAR_R if kind == "far" else _NEAR_R
    a = q["phase"] + q["direction"] * 2 * np.pi * (i % ROOM_LOOP) / ROOM_LOOP
    a += rng.normal(0, 0.03)
    r = r0 + amp * np.sin(q["r_freq"] * a + q["r_phase"]) + rng.normal(0, 0.05)
    c = layout.center
    h = 1.5 + 0.3 * np.sin(q["h_freq"] * a + q["h_phase"])
    eye = np.array([c[0] + r * np.cos(a), c[1] + 0.85 * r * np.sin(a), h])
    look = c + rng.normal(0, 0.4, 3) * np.array([1.0, 1.0, 0.3])
    return look_at(eye, look, roll=np.deg2rad(rng.normal(0, 3.0)))
