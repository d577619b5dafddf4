"""The object library: LINEMOD-like objects and room furniture as unions of 2–6 solids.

Objects are built in a natural frame (metres, z up, standing on z = 0) and then re-centred on
the centre of their 3D bounding box, as BOP's models are. The 15 small objects carry LINEMOD's
names and ``obj_id``s (1 ape … 15 phone) and its sizes (8–30 cm); they are deliberately *not*
ellipsoids — elongated, asymmetric, with handles, spouts and arms — so that the ellipse
inscribed in an object's box differs from the projection of the object's ellipsoid. The room
objects (ids 16–23) are furniture for the ``room`` preset.

``library()`` returns ``{name: ObjectModel}``; each model has its solids (object frame), its
surface samples (the BOP PLY), and its 3D box.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxell.data.synth.primitives import Solids, box, concat, cylinder, ellipsoid, rotation

__all__ = ["ObjectModel", "library", "LINEMOD_NAMES", "ROOM_NAMES", "by_id"]

LINEMOD_NAMES = (
    "ape",
    "benchvise",
    "bowl",
    "camera",
    "can",
    "cat",
    "cup",
    "driller",
    "duck",
    "eggbox",
    "glue",
    "holepuncher",
    "iron",
    "lamp",
    "phone",
)
ROOM_NAMES = ("chair", "table", "sofa", "bookshelf", "floorlamp", "plant", "tv", "cabinet")


def _rgb(hexstr: str) -> np.ndarray:
    """sRGB hex colour → linear RGB albedo."""
    c = np.array([int(hexstr[i : i + 2], 16) for i in (0, 2, 4)]) / 255.0
    return c**2.2


def material(c1, c2=None, texture="flat", freq=4.0, axis=2):
    """A primitive's material keywords: sRGB hex colours ``c1`` (and ``c2`` for the texture's
    second colour), the procedural ``texture`` and its frequency and axis."""
    return {
        "color": _rgb(c1),
        "color2": _rgb(c2) if c2 else None,
        "texture": texture,
        "tex_freq": freq,
        "tex_axis": axis,
    }


Y = rotation(("x", 90))  # local z → world −y… a cylinder lying along y
X = rotation(("y", 90))  # local z → world x: a cylinder lying along x


# ---------------------------------------------------------------------- LINEMOD-like


def _ape():
    fur = material("7a4a2a", "5a3418", "noise", 12)
    return [
        ellipsoid([0, 0, 0.038], [0.032, 0.036, 0.038], **fur),
        ellipsoid([0.004, 0, 0.092], [0.026, 0.028, 0.025], **fur),
        ellipsoid([0.026, 0, 0.086], [0.012, 0.018, 0.012], **material("c8a080")),
        cylinder([0, 0.042, 0.03], 0.009, 0.03, rotation(("x", -15)), **fur),
        cylinder([0.012, -0.045, 0.075], 0.009, 0.032, rotation(("x", 40), ("y", -20)), **fur),
    ]


def _benchvise():
    blue = material("2f5fa8", "1d3f78", "noise", 6)
    steel = material("a0a4a8", "70747a", "stripes", 30, 0)
    return [
        box([0, 0, 0.012], [0.1, 0.065, 0.012], **blue),
        box([-0.01, 0, 0.06], [0.075, 0.035, 0.036], **blue),
        box([0.075, 0, 0.115], [0.018, 0.055, 0.022], **steel),
        box([-0.05, 0, 0.115], [0.018, 0.055, 0.022], **steel),
        cylinder([-0.12, 0, 0.075], 0.009, 0.045, X, **steel),
        cylinder([-0.165, 0, 0.075], 0.005, 0.07, Y, **steel),
    ]


def _bowl():
    glaze = material("d8d0c0", "a84030", "stripes", 5, 2)
    return [
        ellipsoid([0, 0, 0.062], [0.085, 0.085, 0.056], clip_z=(-1.0, 0.0), **glaze),
        cylinder([0, 0, 0.062], 0.088, 0.004, **material("a84030")),
        cylinder([0, 0, 0.005], 0.038, 0.005, **material("b8b0a0")),
    ]


def _camera():
    body = material("303030", "484848", "noise", 20)
    return [
        box([0, 0, 0.045], [0.035, 0.065, 0.042], **body),
        cylinder(
            [0.062, 0.012, 0.045], 0.031, 0.028, X, **material("101010", "606060", "stripes", 8)
        ),
        box([0, -0.018, 0.098], [0.025, 0.022, 0.012], **body),
        box([0.012, -0.075, 0.04], [0.024, 0.013, 0.034], **material("1c1c1c")),
    ]


def _can():
    paint = material("d8b020", "b08010", "noise", 6)
    return [
        cylinder([0, 0, 0.07], 0.052, 0.07, **paint),
        ellipsoid([0, 0, 0.14], [0.045, 0.045, 0.02], clip_z=(0.0, 1.0), **paint),
        cylinder([0.085, 0, 0.1], 0.009, 0.07, rotation(("y", 45)), **paint),
        box([-0.075, 0, 0.11], [0.007, 0.012, 0.06], rotation(("y", -20)), **material("303030")),
        box([-0.03, 0, 0.175], [0.05, 0.012, 0.007], rotation(("y", 10)), **material("303030")),
    ]


def _cat():
    fur = material("d08030", "402010", "stripes", 14, 0)
    return [
        ellipsoid([0, 0, 0.045], [0.06, 0.032, 0.04], **fur),
        ellipsoid([0.055, 0, 0.098], [0.026, 0.028, 0.025], **fur),
        box([0.055, 0.014, 0.126], [0.006, 0.008, 0.012], rotation(("x", -15)), **fur),
        box([0.055, -0.014, 0.126], [0.006, 0.008, 0.012], rotation(("x", 15)), **fur),
        cylinder([-0.07, 0, 0.085], 0.007, 0.05, rotation(("y", -35)), **fur),
    ]


def _cup():
    china = material("e8e8f0", "3050a0", "stripes", 3, 2)
    dark = material("3050a0")
    return [
        cylinder([0, 0, 0.048], 0.04, 0.048, **china),
        box([0.05, 0, 0.075], [0.012, 0.006, 0.005], **dark),
        box([0.05, 0, 0.025], [0.012, 0.006, 0.005], **dark),
        box([0.062, 0, 0.05], [0.005, 0.006, 0.03], **dark),
    ]


def _driller():
    shell = material("1f6f4a", "103826", "noise", 10)
    black = material("181818", "2a2a2a", "stripes", 25, 2)
    return [
        cylinder([0.01, 0, 0.19], 0.036, 0.085, X, **shell),
        cylinder([0.115, 0, 0.19], 0.02, 0.022, X, **black),
        cylinder([0.165, 0, 0.19], 0.004, 0.03, X, **material("b0b0b0")),
        box([-0.02, 0, 0.1], [0.022, 0.028, 0.065], rotation(("y", 12)), **black),
        box([-0.01, 0, 0.025], [0.06, 0.045, 0.025], **shell),
    ]


def _duck():
    yellow = material("f0c820", "e0a810", "noise", 8)
    return [
        ellipsoid([0, 0, 0.032], [0.048, 0.034, 0.031], **yellow),
        ellipsoid([0.028, 0, 0.074], [0.022, 0.021, 0.022], **yellow),
        ellipsoid([0.054, 0, 0.07], [0.016, 0.011, 0.005], **material("e06010")),
        ellipsoid([-0.045, 0, 0.05], [0.014, 0.01, 0.018], rotation(("y", -35)), **yellow),
    ]


def _eggbox():
    card = material("b8a890", "9a8a70", "noise", 25)
    bumps = [
        ellipsoid([x, y, 0.05], [0.022, 0.022, 0.018], clip_z=(0.0, 1.0), **card)
        for x, y in ((-0.045, -0.025), (0.0, 0.025), (0.045, -0.025))
    ]
    return [
        box([0, 0, 0.025], [0.078, 0.052, 0.025], **card),
        *bumps,
        box([0.085, 0, 0.035], [0.008, 0.03, 0.006], **card),
    ]


def _glue():
    return [
        cylinder(
            [0, 0, 0.065], (0.019, 0.013), 0.065, **material("f0f0f0", "d02020", "stripes", 6, 2)
        ),
        cylinder([0, 0, 0.148], 0.011, 0.018, **material("d02020")),
        cylinder([0.002, 0, 0.175], 0.004, 0.012, rotation(("y", 8)), **material("d02020")),
    ]


def _holepuncher():
    grey = material("404448", "2c2f33", "noise", 12)
    return [
        box([0, 0, 0.01], [0.05, 0.06, 0.01], **grey),
        box([-0.015, 0, 0.035], [0.032, 0.05, 0.018], **grey),
        box([0.01, 0, 0.066], [0.055, 0.045, 0.006], rotation(("y", 10)), **material("2050b0")),
        cylinder([0.025, 0.03, 0.035], 0.01, 0.02, **material("a0a0a0")),
        cylinder([0.025, -0.03, 0.035], 0.01, 0.02, **material("a0a0a0")),
    ]


def _iron():
    shell = material("3a78c8", "e8e8e8", "stripes", 3, 0)
    return [
        ellipsoid([0.02, 0, 0.0], [0.13, 0.058, 0.05], clip_z=(0.0, 1.0), **material("c0c4c8")),
        ellipsoid([0.0, 0, 0.05], [0.09, 0.045, 0.03], **shell),
        cylinder([-0.01, 0, 0.13], 0.013, 0.07, X, **shell),
        cylinder([0.06, 0, 0.09], 0.01, 0.04, rotation(("y", -30)), **shell),
        box([-0.085, 0, 0.095], [0.012, 0.02, 0.04], **shell),
    ]


def _lamp():
    metal = material("c8c8c8", "909090", "noise", 15)
    return [
        cylinder([0, 0, 0.01], 0.065, 0.01, **metal),
        cylinder([0.03, 0, 0.1], 0.008, 0.095, rotation(("y", 20)), **metal),
        cylinder([0.01, 0, 0.23], 0.007, 0.07, rotation(("y", -70)), **metal),
        ellipsoid(
            [-0.07, 0, 0.215], [0.05, 0.05, 0.06], rotation(("y", 140)), clip_z=(0.0, 1.0),
            **material("c02828", "901818", "noise", 6),
        ),
    ]  # fmt: skip


def _phone():
    dark = material("2a2a2e", "3c3c42", "noise", 15)
    keys = material("505058", "c0c0c0", "checker", 30)
    return [
        box([0, 0, 0.03], [0.075, 0.09, 0.03], **dark),
        box([0.045, 0, 0.065], [0.035, 0.07, 0.006], rotation(("y", -15)), **keys),
        cylinder([-0.035, 0, 0.085], 0.016, 0.09, Y, **dark),
        box([-0.035, 0.09, 0.072], [0.025, 0.018, 0.02], **dark),
        box([-0.035, -0.09, 0.072], [0.025, 0.018, 0.02], **dark),
    ]


# ---------------------------------------------------------------------- room furniture


def _chair():
    wood = material("8a5a30", "6a4220", "wood", 6, 0)
    legs = [
        box([x, y, 0.22], [0.02, 0.02, 0.22], **wood)
        for x, y in ((0.2, 0.2), (0.2, -0.2), (-0.2, 0.2), (-0.2, -0.2))
    ]
    return [
        box([0, 0, 0.46], [0.23, 0.23, 0.025], **material("a03020", "701810", "noise", 10)),
        box([-0.21, 0, 0.72], [0.02, 0.22, 0.24], **wood),
        *legs,
    ]


def _table():
    wood = material("b08050", "805028", "wood", 3, 0)
    legs = [
        box([x, y, 0.36], [0.03, 0.03, 0.36], **wood)
        for x, y in ((0.6, 0.35), (0.6, -0.35), (-0.6, 0.35), (-0.6, -0.35))
    ]
    return [box([0, 0, 0.74], [0.7, 0.42, 0.02], **wood), *legs]


def _sofa():
    fabric = material("4a6a58", "3a5646", "noise", 8)
    return [
        box([0, 0, 0.22], [0.45, 0.95, 0.2], **fabric),
        box([-0.35, 0, 0.6], [0.12, 0.95, 0.22], **fabric),
        box([0.05, 0.9, 0.5], [0.4, 0.1, 0.1], **fabric),
        box([0.05, -0.9, 0.5], [0.4, 0.1, 0.1], **fabric),
    ]


def _bookshelf():
    wood = material("d0c0a0", "a89870", "wood", 4, 2)
    return [
        box([-0.16, 0, 0.9], [0.01, 0.45, 0.9], **wood),
        box([0, 0.44, 0.9], [0.16, 0.015, 0.9], **wood),
        box([0, -0.44, 0.9], [0.16, 0.015, 0.9], **wood),
        box([0, 0, 0.6], [0.15, 0.43, 0.015], **wood),
        box([0, 0, 1.2], [0.15, 0.43, 0.015], **wood),
        box([0.02, 0.1, 0.75], [0.11, 0.3, 0.14], **material("6030a0", "e0a020", "stripes", 20, 1)),
    ]


def _floorlamp():
    return [
        cylinder([0, 0, 0.015], 0.16, 0.015, **material("303030")),
        cylinder([0, 0, 0.8], 0.015, 0.78, **material("a0a0a0")),
        cylinder([0.1, 0, 1.6], 0.012, 0.12, rotation(("y", 60)), **material("a0a0a0")),
        ellipsoid(
            [0.22, 0, 1.62], [0.14, 0.14, 0.16], rotation(("y", 150)), clip_z=(0.0, 1.0),
            **material("f0e0b0", "d0c090", "noise", 6),
        ),
    ]  # fmt: skip


def _plant():
    leaves = material("3a8a30", "1e5a1a", "noise", 10)
    return [
        cylinder([0, 0, 0.16], 0.14, 0.16, **material("b05a30", "8a4020", "stripes", 4, 2)),
        ellipsoid([0, 0, 0.55], [0.25, 0.22, 0.3], **leaves),
        ellipsoid([0.12, 0.08, 0.85], [0.14, 0.12, 0.2], rotation(("x", 20)), **leaves),
    ]


def _tv():
    return [
        box([0, 0, 0.02], [0.12, 0.25, 0.02], **material("202020")),
        cylinder([0, 0, 0.12], 0.025, 0.1, **material("202020")),
        box([0.02, 0, 0.5], [0.03, 0.6, 0.35], **material("101014", "202840", "noise", 3)),
    ]


def _cabinet():
    wood = material("e8e4dc", "c0bcb4", "noise", 6)
    return [
        box([0, 0, 0.4], [0.25, 0.45, 0.4], **wood),
        box([0.26, 0.22, 0.55], [0.01, 0.2, 0.2], **material("d0ccc4")),
        box([0.26, -0.22, 0.55], [0.01, 0.2, 0.2], **material("d0ccc4")),
        box([0.275, 0, 0.55], [0.01, 0.05, 0.015], **material("808080")),
    ]


_BUILDERS = {
    "ape": (1, _ape),
    "benchvise": (2, _benchvise),
    "bowl": (3, _bowl),
    "camera": (4, _camera),
    "can": (5, _can),
    "cat": (6, _cat),
    "cup": (7, _cup),
    "driller": (8, _driller),
    "duck": (9, _duck),
    "eggbox": (10, _eggbox),
    "glue": (11, _glue),
    "holepuncher": (12, _holepuncher),
    "iron": (13, _iron),
    "lamp": (14, _lamp),
    "phone": (15, _phone),
    "chair": (16, _chair),
    "table": (17, _table),
    "sofa": (18, _sofa),
    "bookshelf": (19, _bookshelf),
    "floorlamp": (20, _floorlamp),
    "plant": (21, _plant),
    "tv": (22, _tv),
    "cabinet": (23, _cabinet),
}


# ---------------------------------------------------------------------- models


@dataclasses.dataclass(frozen=True, eq=False)
class ObjectModel:
    """One library object.

    **Fields:** `name`, `obj_id`; `solids` in the object frame (metres, z up, origin at the
    centre of the 3D box); `points (n, 3)`, `normals (n, 3)`, `colors (n, 3)` uint8 surface
    samples (the BOP model); `bbox_min (3,)`, `bbox_size (3,)`; `base_z`, the height of the
    object's base below its origin (it stands on ``z = base_z``).
    """

    name: str
    obj_id: int
    solids: Solids
    points: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    bbox_min: np.ndarray
    bbox_size: np.ndarray

    @property
    def base_z(self) -> float:
        return float(self.bbox_min[2])

    @property
    def diameter(self) -> float:
        from jaxell.data.bop import diameter

        return diameter(self.points)


def _fibonacci_sphere(n: int) -> np.ndarray:
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    r = np.sqrt(1 - z * z)
    phi = np.pi * (3 - np.sqrt(5)) * k
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)


def _face_samples(s: Solids, step: float):
    """Local points and normals on the boundary of one solid, spaced about ``step`` (world)."""
    M, _ = s.local_to_world()
    sig = float(np.linalg.svd(M[0], compute_uv=False).max())
    h = step / sig  # local step
    w, lo, hi = s.w[0], s.lo[0], s.hi[0]
    ext = s.local_extent()[0]
    pts, nrm = [], []
    if np.all(w > 0):
        n = int(4 * np.pi / h**2) + 16
        u = _fibonacci_sphere(n)
        pts.append(u)
        nrm.append(u)
    elif w[0] > 0 and w[1] > 0:
        n_th = int(2 * np.pi / h) + 8
        th = np.linspace(0, 2 * np.pi, n_th, endpoint=False)
        z = np.arange(ext[0, 2], ext[1, 2] + h / 2, h)
        T, Z = np.meshgrid(th, z)
        u = np.stack([np.cos(T), np.sin(T), Z], -1).reshape(-1, 3)
        pts.append(u)
        nrm.append(u * np.array([1.0, 1.0, 0.0]))
    for i in range(3):
        for side, val in ((-1.0, lo[i]), (1.0, hi[i])):
            if not np.isfinite(val):
                continue
            j, k = (i + 1) % 3, (i + 2) % 3
            a = np.arange(ext[0, j], ext[1, j] + h / 2, h)
            b = np.arange(ext[0, k], ext[1, k] + h / 2, h)
            A, B = np.meshgrid(a, b)
            p = np.zeros(A.shape + (3,))
            p[..., i], p[..., j], p[..., k] = val, A, B
            p = p.reshape(-1, 3)
            nv = np.zeros(3)
            nv[i] = side
            pts.append(p)
            nrm.append(np.broadcast_to(nv, p.shape))
    p = np.concatenate(pts)
    n = np.concatenate(nrm)
    keep = (np.sum(w * p * p, -1) <= 1 + 1e-9) & np.all((p >= lo - 1e-9) & (p <= hi + 1e-9), -1)
    return p[keep], n[keep]


def surface_samples(solids: Solids, spacing: float = 0.003):
    """Points ``(n, 3)``, unit normals and local coordinates (+ solid index) on the boundary of
    the union of ``solids``, about ``spacing`` metres apart (voxel-thinned).
    """
    M, c = solids.local_to_world()
    P, N, L, I = [], [], [], []
    for i in range(len(solids)):
        p, n = _face_samples(solids[i : i + 1], spacing / 2)
        X = p @ M[i].T + c[i]
        nw = n @ solids.A[i]  # Aᵀ n, as rows
        nw /= np.maximum(np.linalg.norm(nw, axis=-1, keepdims=True), 1e-12)
        others = np.ones(len(solids), bool)
        others[i] = False
        if others.any():
            inside = solids[others].inside(X, margin=1e-4).any(axis=0)
            X, nw, p = X[~inside], nw[~inside], p[~inside]
        P.append(X)
        N.append(nw)
        L.append(p)
        I.append(np.full(len(X), i))
    X, Nn, Lp, Ii = (np.concatenate(a) for a in (P, N, L, I))
    key = np.floor(X / spacing).astype(np.int64)
    key -= key.min(axis=0)
    span = key.max(axis=0) + 1
    flat_key = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
    _, first = np.unique(flat_key, return_index=True)
    first = np.sort(first)
    return X[first], Nn[first], Lp[first], Ii[first]


def _sample_colors(solids: Solids, local: np.ndarray, which: np.ndarray) -> np.ndarray:
    """sRGB uint8 colours of surface samples, by the renderer's own texture function."""
    n = len(local)
    size = 1 << max(n - 1, 1).bit_length()  # bucketed length: one compile for all objects
    idx = np.zeros(size, np.int64)
    idx[:n] = which
    p = np.zeros((size, 3), np.float32)
    p[:n] = local
    sel = jax.tree.map(
        lambda x: np.asarray(x)[idx].astype(np.float32) if np.asarray(x).dtype.kind == "f"
        else np.asarray(x)[idx],
        solids,
    )  # fmt: skip
    albedo = np.asarray(_albedo_jit(jnp.asarray(p), sel))[:n]
    return np.clip(255 * np.clip(albedo, 0, 1) ** (1 / 2.2) + 0.5, 0, 255).astype(np.uint8)


@functools.cache
def _albedo_fn():
    from jaxell.data.synth.raycast import albedo

    return jax.jit(albedo)


def _albedo_jit(p, sel):
    return _albedo_fn()(p, sel)


def build(name: str, spacing: float = 0.003) -> ObjectModel:
    """Build the library object ``name`` (see `library`)."""
    if name not in _BUILDERS:
        raise KeyError(f"unknown object {name!r}; known: {sorted(_BUILDERS)}")
    obj_id, fn = _BUILDERS[name]
    solids = concat(fn())
    X, N, local, which = surface_samples(solids, spacing)
    centre = (X.min(0) + X.max(0)) / 2
    # Translating the world leaves the local coordinates (and so the colours) unchanged.
    solids = solids.transformed(np.eye(3), -centre)
    X = X - centre
    colors = _sample_colors(solids, local, which)
    lo, hi = X.min(0), X.max(0)
    return ObjectModel(name, obj_id, solids, X, N, colors, lo, hi - lo)


@functools.cache
def _cached(name: str, spacing: float) -> ObjectModel:
    return build(name, spacing)


#: Surface sample spacing (m): 3 mm for the small objects (LINEMOD's models have a few
#: thousand vertices), 3 cm for furniture.
SPACING = {n: 0.003 for n in LINEMOD_NAMES} | {n: 0.03 for n in ROOM_NAMES}


def library(names=None) -> dict[str, ObjectModel]:
    """``{name: ObjectModel}`` for ``names`` (default: all 23), built once per process."""
    names = list(_BUILDERS) if names is None else list(names)
    return {n: _cached(n, SPACING[n]) for n in names}


def by_id(obj_id: int) -> str:
    for name, (oid, _) in _BUILDERS.items():
        if oid == obj_id:
            return name
    raise KeyError(f"no library object with obj_id {obj_id}")
