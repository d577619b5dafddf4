"""A tiled ray caster in JAX for scenes of `Solids`: nearest hit, Lambert shading, labels.

One ray per pixel (or 4 + 1 with 2×2 supersampling) through the pixel centre, in jaxell's
pixel convention. Work is organised in square tiles of pixels: each tile tests only the ``K``
bounded primitives whose conservative screen boxes overlap it (nearest first), plus every
half-space. ``render`` reports ``overflow`` (tiles with more than ``K`` overlapping primitives,
where the farthest ones were skipped); `render_exact` re-renders such images with a larger
``K``, so results never depend on ``K``.

Outputs per pixel: linear RGB, depth (camera ``z``, metres; 0 where nothing is hit), the
instance hit first (−1 for background), and a bit mask of every instance the ray meets
whatever the occlusion (BOP's ``mask``), for up to 31 instances.

Shading: albedo from a procedural texture in primitive-local coordinates, ambient plus 1–3
point lights (Lambert, inverse-square falloff past a radius); the first light casts soft
shadows of the object instances, each approximated by an ellipsoid proxy.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxell.data.synth.primitives import Solids
from jaxell.geometry import Ellipsoid, ellipse_bbox, inv3, project_ellipsoid

__all__ = ["SceneArrays", "Lights", "prepare", "render", "render_exact", "MAX_INSTANCES"]

MAX_INSTANCES = 31
_F = jnp.float32
_BIG = 1e30


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Lights:
    """Point lights: `pos (L, 3)` metres, `color (L, 3)` linear RGB intensity at `radius (L,)`
    metres (inverse-square beyond), and `ambient (3,)`. Light 0 casts shadows.
    """

    pos: np.ndarray
    color: np.ndarray
    radius: np.ndarray
    ambient: np.ndarray


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SceneArrays:
    """A scene ready for `render` (float32): bounded solids with their culling volumes,
    half-spaces, lights, shadow proxies and the background colour.
    """

    solids: Solids  # bounded, (P,) padded with empty solids
    live: np.ndarray  # (P,) bool: not padding
    corners: np.ndarray  # (P, 8, 3) world corners of each solid's local box
    ell: Ellipsoid  # (P,) each solid's full ellipsoid (tighter box when is_ell)
    is_ell: np.ndarray  # (P,) bool
    planes: Solids  # half-spaces, (Q,)
    lights: Lights
    proxy_A: np.ndarray  # (O, 3, 3) world → proxy unit sphere, per instance
    proxy_b: np.ndarray  # (O, 3)
    proxy_live: np.ndarray  # (O,) bool
    background: np.ndarray  # (3,)


def _box_corners(lo, hi):
    sel = np.array([[i >> k & 1 for k in range(3)] for i in range(8)], bool)
    return np.where(sel[None], hi[:, None, :], lo[:, None, :])


def prepare(
    solids: Solids,
    lights: Lights,
    proxies: Ellipsoid | None = None,
    background=(0.5, 0.5, 0.5),
    n_solids: int | None = None,
    n_planes: int = 6,
    n_proxies: int = 16,
) -> SceneArrays:
    """Split ``solids`` into bounded ones and half-spaces, pad to fixed sizes, precompute the
    culling volumes. Fixed sizes (``n_solids``, ``n_planes``, ``n_proxies``) make every scene of a
    preset share one compiled renderer.
    """
    from jaxell.data.synth.primitives import concat, empty

    if np.max(solids.obj, initial=-1) >= MAX_INSTANCES:
        raise ValueError(f"instance ids must be below {MAX_INSTANCES} (one bit each in `hits`)")
    bounded = solids.bounded()
    finite = solids[bounded]
    planes = solids[~bounded]
    ok = np.all(planes.w == 0, 1) & np.all(np.isinf(planes.lo), 1)
    if not np.all(ok & np.all(np.isinf(planes.hi[:, :2]), 1)):
        raise ValueError("unbounded solids must be half-spaces (use primitives.half_space)")
    n_solids = len(finite) if n_solids is None else n_solids
    if len(finite) > n_solids or len(planes) > n_planes:
        raise ValueError(
            f"scene has {len(finite)} bounded solids and {len(planes)} half-spaces; the "
            f"renderer was sized for {n_solids} and {n_planes}"
        )
    live = np.arange(n_solids) < len(finite)
    pad = n_solids - len(finite)
    finite = concat([finite, empty(pad)]) if pad else finite
    planes = concat([planes, empty(n_planes - len(planes))]) if n_planes > len(planes) else planes

    M, c = finite.local_to_world()
    ext = finite.local_extent()
    ext = np.where(live[:, None, None], ext, 0.0)
    corners = np.einsum("pij,pkj->pki", M, _box_corners(ext[:, 0], ext[:, 1])) + c[:, None, :]
    # Full ellipsoids get their projected ellipse's box too (much tighter than the 8 corners).
    is_ell = live & np.all(finite.w > 0, axis=1)
    U, S, _ = np.linalg.svd(M)
    U = U * np.where(np.linalg.det(U) < 0, -1.0, 1.0)[:, None, None]
    ell = Ellipsoid(c, S, U)

    # Pad to 3 lights (black ones) so that scenes with 1–3 lights share a compiled renderer.
    n_l = int(np.shape(lights.pos)[0])
    if not 1 <= n_l <= 3:
        raise ValueError(f"1 to 3 lights are supported, got {n_l}")
    pad_l = lambda x, v: np.concatenate([np.asarray(x), np.full((3 - n_l,) + np.shape(x)[1:], v)])
    lights = Lights(
        pad_l(lights.pos, 0.0) + (np.arange(3) >= n_l)[:, None] * 1e3,
        pad_l(lights.color, 0.0),
        pad_l(lights.radius, 1.0),
        np.asarray(lights.ambient),
    )
    n_inst = 0 if proxies is None else int(np.shape(proxies.center)[0])
    if n_inst > n_proxies:
        raise ValueError(f"{n_inst} shadow proxies, the renderer was sized for {n_proxies}")
    pA = np.tile(np.eye(3), (n_proxies, 1, 1))
    pb = np.zeros((n_proxies, 3))
    if n_inst:
        L = np.asarray(proxies.rotation) * np.asarray(proxies.axes)[:, None, :]
        pA[:n_inst] = np.linalg.inv(L)
        pb[:n_inst] = -np.einsum("pij,pj->pi", pA[:n_inst], np.asarray(proxies.center))
    f32 = lambda tree: jax.tree.map(
        lambda x: np.asarray(x, np.float32) if np.asarray(x).dtype.kind == "f" else np.asarray(x),
        tree,
    )
    return SceneArrays(
        f32(finite),
        live,
        f32(corners),
        f32(ell),
        is_ell,
        f32(planes),
        f32(lights),
        f32(pA),
        f32(pb),
        np.arange(n_proxies) < n_inst,
        np.asarray(background, np.float32),
    )


# ---------------------------------------------------------------------- culling


def _screen_boxes(scene: SceneArrays, P, width, height):
    """Conservative pixel boxes ``(P, 4)`` of the bounded solids and whether each can be seen."""
    X = scene.corners
    h = jnp.einsum("ij,pkj->pki", P[:, :3], X) + P[None, None, :, 3]
    z = h[..., 2]
    front = jnp.all(z > 1e-4, axis=-1)
    behind = jnp.all(z <= 1e-4, axis=-1)
    uv = h[..., :2] / jnp.where(front[:, None], z, 1.0)[..., None]
    box = jnp.concatenate([jnp.min(uv, axis=1), jnp.max(uv, axis=1)], axis=-1)
    full = jnp.asarray([-_BIG, -_BIG, _BIG, _BIG], _F)
    box = jnp.where(front[:, None], box, full[None, :])
    ellipse, ok = project_ellipsoid.kernel(scene.ell, P[None])
    ebox = ellipse_bbox.kernel(ellipse)
    use = (scene.is_ell & ok)[:, None]
    box = jnp.concatenate(
        [
            jnp.where(use, jnp.maximum(box[:, :2], ebox[:, :2]), box[:, :2]),
            jnp.where(use, jnp.minimum(box[:, 2:], ebox[:, 2:]), box[:, 2:]),
        ],
        axis=-1,
    )
    inside = (box[:, 2] >= -1.0) & (box[:, 0] <= width) & (box[:, 3] >= -1.0)
    inside = inside & (box[:, 1] <= height)
    depth = jnp.min(jnp.where(front[:, None], z, 0.0), axis=1)
    return box, scene.live & ~behind & inside, depth


def _candidates(box, seen, depth, tiles_y, tiles_x, tile, K):
    """Per tile, the indices ``(NT, K)`` of the nearest overlapping solids and a validity mask."""
    ty = jnp.arange(tiles_y, dtype=_F)[:, None]
    tx = jnp.arange(tiles_x, dtype=_F)[None, :]
    # Tile rectangle in pixel coordinates (pixel centres at integers), one pixel of margin.
    x0, x1 = (tx * tile - 1.5).reshape(1, -1), (tx * tile + tile + 0.5).reshape(1, -1)
    y0, y1 = (ty * tile - 1.5).reshape(-1, 1), (ty * tile + tile + 0.5).reshape(-1, 1)
    ox = (box[None, None, :, 0] <= x1[..., None]) & (box[None, None, :, 2] >= x0[..., None])
    oy = (box[None, None, :, 1] <= y1[..., None]) & (box[None, None, :, 3] >= y0[..., None])
    overlap = (ox & oy & seen[None, None, :]).reshape(tiles_y * tiles_x, -1)
    score = jnp.where(overlap, 1.0 / (1.0 + jnp.maximum(depth, 0.0))[None, :], -1.0)
    top, idx = jax.lax.top_k(score, K)
    overflow = jnp.sum(jnp.sum(overlap, axis=1) > K)
    return idx, top > -0.5, overflow


# ---------------------------------------------------------------------- intersection


def _safe_inv(x):
    return 1.0 / jnp.where(jnp.abs(x) < 1e-30, jnp.where(x < 0, -1e-30, 1e-30), x)


# Vectors are lists of three arrays (x, y, z components): elementwise code that XLA fuses
# into one loop, where einsum over a size-3 axis would not.


def _interval(op, dp, w, lo, hi):
    """Entry ``t`` and hit flag of rays ``op + t dp`` (local) in the convex solid ``(w, lo, hi)``.

    All arguments are lists of three broadcastable arrays.
    """
    a = w[0] * dp[0] * dp[0] + w[1] * dp[1] * dp[1] + w[2] * dp[2] * dp[2]
    bq = w[0] * op[0] * dp[0] + w[1] * op[1] * dp[1] + w[2] * op[2] * dp[2]
    c = w[0] * op[0] * op[0] + w[1] * op[1] * op[1] + w[2] * op[2] * op[2] - 1.0
    disc = bq * bq - a * c
    quad = a > 1e-20
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    t_in = jnp.where(quad, (-bq - sq) / jnp.where(quad, a, 1.0), -_BIG)
    t_out = jnp.where(quad, (-bq + sq) / jnp.where(quad, a, 1.0), _BIG)
    ok = jnp.where(quad, disc >= 0.0, c <= 0.0)
    for i in range(3):
        inv = _safe_inv(dp[i])
        ta = (lo[i] - op[i]) * inv
        tb = (hi[i] - op[i]) * inv
        t_in = jnp.maximum(t_in, jnp.minimum(ta, tb))
        t_out = jnp.minimum(t_out, jnp.maximum(ta, tb))
    return t_in, ok & (t_in <= t_out)


def _matvec(A, x, b=None):
    """``A x (+ b)`` for ``A`` a 3×3 nested list of arrays and ``x`` a list of three."""
    out = [A[i][0] * x[0] + A[i][1] * x[1] + A[i][2] * x[2] for i in range(3)]
    return out if b is None else [out[i] + b[i] for i in range(3)]


def _entry_face(A, b, w, lo, hi, o, d):
    """Which constraint each ray enters its solid by: 0 the quadric, ``i + 1`` the slab on axis
    ``i`` (the largest of the entry parameters).
    """
    dp = _matvec(A, d)
    op = _matvec(A, o, b)
    a = w[0] * dp[0] * dp[0] + w[1] * dp[1] * dp[1] + w[2] * dp[2] * dp[2]
    bq = w[0] * op[0] * dp[0] + w[1] * op[1] * dp[1] + w[2] * op[2] * dp[2]
    c = w[0] * op[0] * op[0] + w[1] * op[1] * op[1] + w[2] * op[2] * op[2] - 1.0
    quad = a > 1e-20
    sq = jnp.sqrt(jnp.maximum(bq * bq - a * c, 0.0))
    best = jnp.where(quad, (-bq - sq) / jnp.where(quad, a, 1.0), -_BIG)
    face = jnp.zeros(a.shape, jnp.int32)
    for i in range(3):
        inv = _safe_inv(dp[i])
        tn = jnp.minimum((lo[i] - op[i]) * inv, (hi[i] - op[i]) * inv)
        face = jnp.where(tn > best, i + 1, face)
        best = jnp.maximum(best, tn)
    return face


# ---------------------------------------------------------------------- texture


def _hash(ix, iy, iz):
    h = ix * jnp.uint32(0x8DA6B343) ^ iy * jnp.uint32(0xD8163841) ^ iz * jnp.uint32(0xCB1AB31F)
    h = (h ^ (h >> 15)) * jnp.uint32(0x2C1B3C6D)
    h = h ^ (h >> 12)
    return (h & jnp.uint32(0xFFFFFF)).astype(_F) * (1.0 / 16777216.0)


def value_noise(x):
    """Smooth value noise in [0, 1] at points ``x`` (a list of three arrays)."""
    fl = [jnp.floor(c) for c in x]
    u = [(c - f) * (c - f) * (3.0 - 2.0 * (c - f)) for c, f in zip(x, fl, strict=True)]
    i = [f.astype(jnp.int32).astype(jnp.uint32) for f in fl]
    out = 0.0
    for dx in (0, 1):
        wx = u[0] if dx else 1.0 - u[0]
        for dy in (0, 1):
            wy = u[1] if dy else 1.0 - u[1]
            for dz in (0, 1):
                wz = u[2] if dz else 1.0 - u[2]
                out = out + _hash(i[0] + dx, i[1] + dy, i[2] + dz) * (wx * wy * wz)
    return out


def _wave(x):
    """A smooth periodic wave in [0, 1] (0 at integers, 1 halfway): smoothstep of a parabola,
    as cheap as a few multiplications where ``sin`` costs ~20 ns an element on this CPU.
    """
    f = x - jnp.floor(x)
    u = 4.0 * f * (1.0 - f)
    return u * u * (3.0 - 2.0 * u)


def _mix(p, kind, freq, axis, n):
    """The texture's mix factor in [0, 1] between its two colours; ``n`` is the value noise."""
    x = [c * freq for c in p]
    along = jnp.where(axis == 0, x[0], jnp.where(axis == 1, x[1], x[2]))
    stripes = jnp.clip((_wave(along) - 0.35) * 3.3, 0.0, 1.0)
    checker = jnp.mod(jnp.floor(x[0]) + jnp.floor(x[1]) + jnp.floor(x[2]), 2.0)
    wood = _wave(along + 0.8 * n)
    m = jnp.where(kind == 1, stripes, jnp.where(kind == 2, n, jnp.where(kind == 3, checker, wood)))
    return jnp.where(kind == 0, 0.0, m)


def _albedo_components(p, color, color2, kind, freq, axis, n=None, m=None):
    """Linear RGB (list of 3) of the procedural textures at local points ``p`` (list of 3);
    ``n`` (value noise at ``p · freq``) and ``m`` (`_mix`) when already computed.
    """
    n = value_noise([c * freq for c in p]) if n is None else n
    m = _mix(p, kind, freq, axis, n) if m is None else m
    grain = 0.9 + 0.2 * n
    return [(color[i] * (1.0 - m) + color2[i] * m) * grain for i in range(3)]


def albedo(p, s: Solids):
    """Albedo ``(n, 3)`` of solids ``s`` (batch ``(n,)``) at local points ``p (n, 3)``."""
    rgb = _albedo_components(
        [p[:, i] for i in range(3)],
        [s.color[:, i] for i in range(3)],
        [s.color2[:, i] for i in range(3)],
        s.texture,
        s.tex_freq,
        s.tex_axis,
    )
    return jnp.stack(rgb, axis=-1)


# ---------------------------------------------------------------------- rendering


def _shadow(scene: SceneArrays, X, to_light, own):
    """Light visibility in [0, 1] along ``X → X + to_light`` through the instance proxies."""
    vis = 1.0
    for k in range(scene.proxy_A.shape[0]):
        A = [[scene.proxy_A[k, i, j] for j in range(3)] for i in range(3)]
        op = _matvec(A, X, [scene.proxy_b[k, i] for i in range(3)])
        dp = _matvec(A, to_light)
        dd = dp[0] * dp[0] + dp[1] * dp[1] + dp[2] * dp[2]
        od = op[0] * dp[0] + op[1] * dp[1] + op[2] * dp[2]
        s = jnp.clip(-od / jnp.maximum(dd, 1e-20), 0.0, 1.0)
        m2 = sum((op[i] + s * dp[i]) * (op[i] + s * dp[i]) for i in range(3))
        # Soft edge: dark well inside the proxy, lit outside it.
        occ = jnp.clip((1.1 - m2) * 2.5, 0.0, 1.0)
        vis = vis * (1.0 - jnp.where(scene.proxy_live[k] & (own != k), occ, 0.0))
    return vis


def _offsets(samples: int):
    if samples == 1:
        return np.zeros((1, 2), np.float32)
    g = np.array([-0.25, 0.25])
    sub = np.stack(np.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2)
    return np.concatenate([np.zeros((1, 2)), sub]).astype(np.float32)


def _cat_tables(s: Solids, pl: Solids) -> Solids:
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=0), s, pl)


def _rays(Kmat, R, tiles_y, tiles_x, tile, supersample):
    """World ray directions (three ``(NT, M)`` arrays, unnormalised, camera ``z`` = 1)."""
    offs = jnp.asarray(_offsets(supersample))
    j = jnp.arange(tile * tile)
    u = (jnp.arange(tiles_x)[None, :, None] * tile + (j % tile)[None, None, :]).astype(_F)
    v = (jnp.arange(tiles_y)[:, None, None] * tile + (j // tile)[None, None, :]).astype(_F)
    nt = tiles_y * tiles_x
    u = jnp.broadcast_to(u, (tiles_y, tiles_x, tile * tile)).reshape(nt, -1)
    v = jnp.broadcast_to(v, (tiles_y, tiles_x, tile * tile)).reshape(nt, -1)
    u = (u[:, :, None] + offs[None, None, :, 0]).reshape(nt, -1)  # (NT, M)
    v = (v[:, :, None] + offs[None, None, :, 1]).reshape(nt, -1)
    Kinv = inv3(Kmat)
    dc = [Kinv[i, 0] * u + Kinv[i, 1] * v + Kinv[i, 2] for i in range(3)]
    return [R[0, i] * dc[0] + R[1, i] * dc[1] + R[2, i] * dc[2] for i in range(3)]  # Rᵀ d_cam


def _camera(Kmat, R, t):
    Kmat, R, t = (jnp.asarray(x, _F) for x in (Kmat, R, t))
    return Kmat, R, t, -R.T @ t


@functools.partial(jax.jit, static_argnames=("width", "height", "tile", "K", "supersample"))
def _trace(scene: SceneArrays, Kmat, R, t, *, width, height, tile, K, supersample):
    """Entry ``t`` ``(NT, K, M)`` of each ray (M per tile) in each of the K candidate solids of
    its tile (BIG where missed), the candidates' indices ``(NT, K)`` and the overflow count.
    """
    Kmat, R, t, o = _camera(Kmat, R, t)
    P = Kmat @ jnp.concatenate([R, t[:, None]], axis=1)
    ty, tx = -(-height // tile), -(-width // tile)
    box, seen, depth = _screen_boxes(scene, P, width, height)
    idx, valid, overflow = _candidates(box, seen, depth, ty, tx, tile, K)
    d = _rays(Kmat, R, ty, tx, tile, supersample)

    # Bounded solids: entry t of each ray in each of its tile's K candidates (BIG: missed).
    s = scene.solids
    cA, cb, cw, clo, chi = (x[idx] for x in (s.A, s.b, s.w, s.lo, s.hi))  # (NT, K, ...)
    op = [sum(cA[:, :, i, m] * o[m] for m in range(3)) + cb[:, :, i] for i in range(3)]
    dp = [sum(cA[:, :, i, m, None] * d[m][:, None, :] for m in range(3)) for i in range(3)]
    col = lambda x, i: x[:, :, i, None]
    t_in, hit = _interval(
        [x[:, :, None] for x in op],
        dp,
        [col(cw, i) for i in range(3)],
        [col(clo, i) for i in range(3)],
        [col(chi, i) for i in range(3)],
    )
    hit = hit & (t_in > 1e-4) & valid[:, :, None]
    return jnp.where(hit, t_in, _BIG), idx, overflow


@jax.jit
def _nearest(scene: SceneArrays, tt, idx):
    """From the entry ``t`` per candidate ``(NT, K, M)``: the nearest solid's index ``(N,)``, its
    ``t`` ``(N,)`` (BIG: none) and the bit mask ``(N,)`` of every instance the ray meets.
    """
    k_best = jnp.argmin(tt, axis=1)
    t_best = jnp.min(tt, axis=1)
    cobj = scene.solids.obj[idx]
    bit = jnp.where(cobj >= 0, jnp.left_shift(1, jnp.clip(cobj, 0, 30)), 0)
    bits = jnp.where(tt < 0.5 * _BIG, bit[:, :, None], 0)
    hits = jax.lax.reduce(bits, np.int32(0), jax.lax.bitwise_or, (1,))
    prim = jnp.take_along_axis(idx, k_best, axis=1)
    flat = lambda x: x.reshape(-1)
    return flat(prim), flat(t_best), flat(hits)


def _planes(scene: SceneArrays, o, d, prim, t_best):
    """Half-spaces, entered at ``t = −p_z / d'_z`` from outside; combined with the solids' hits
    into ``(which (N,) index in the solids+planes table, t (N,), hit (N,))``.
    """
    pl = scene.planes
    t_plane = jnp.full(t_best.shape, _BIG, _F)
    q_best = jnp.zeros(t_best.shape, jnp.int32)
    for q in range(pl.A.shape[0]):
        pz = pl.A[q, 2, 0] * o[0] + pl.A[q, 2, 1] * o[1] + pl.A[q, 2, 2] * o[2] + pl.b[q, 2]
        dz = pl.A[q, 2, 0] * d[0] + pl.A[q, 2, 1] * d[1] + pl.A[q, 2, 2] * d[2]
        live = (pl.hi[q, 2] >= pl.lo[q, 2]) & (pz > 0)
        tq = -pz / jnp.where(dz < 0, dz, -1.0)
        better = live & (dz < 0) & (tq < t_plane)
        t_plane = jnp.where(better, tq, t_plane)
        q_best = jnp.where(better, q, q_best)
    use_plane = t_plane < t_best
    t_all = jnp.minimum(t_plane, t_best)
    which = jnp.where(use_plane, scene.solids.A.shape[0] + q_best, prim)
    return which, t_all, t_all < 0.5 * _BIG


@functools.partial(jax.jit, static_argnames=("width", "height", "tile", "supersample"))
def _hit(scene: SceneArrays, Kmat, R, t, prim, t_best, *, width, height, tile, supersample):
    """``(which, t, hit)`` per ray: the nearest of the bounded solid and the half-spaces."""
    Kmat, R, t, o = _camera(Kmat, R, t)
    ty, tx = -(-height // tile), -(-width // tile)
    d = [x.reshape(-1) for x in _rays(Kmat, R, ty, tx, tile, supersample)]
    return _planes(scene, o, d, prim, t_best)


@jax.jit
def _select(scene: SceneArrays, which):
    """The parameters of each ray's solid, a `Solids` of batch ``(N,)``; its own program so
    that each gather runs once (fused into consumers, XLA repeats a gather per use).
    """
    return jax.tree.map(lambda x: x[which], _cat_tables(scene.solids, scene.planes))


@functools.partial(jax.jit, static_argnames=("width", "height", "tile", "supersample"))
def _ray_dirs(Kmat, R, *, width, height, tile, supersample):
    """The rays' world directions, three ``(N,)`` arrays (computed once, used by three stages)."""
    Kmat, R = jnp.asarray(Kmat, _F), jnp.asarray(R, _F)
    ty, tx = -(-height // tile), -(-width // tile)
    return tuple(x.reshape(-1) for x in _rays(Kmat, R, ty, tx, tile, supersample))


def _unpack(sel: Solids):
    A = [[sel.A[:, i, j] for j in range(3)] for i in range(3)]
    vec = lambda x: [x[:, i] for i in range(3)]
    return A, vec(sel.b), vec(sel.w), vec(sel.lo), vec(sel.hi)


@jax.jit
def _face(sel: Solids, R, t, d):
    """The entered face per ray (see `_entry_face`), ``(N,)`` int32."""
    o = _camera(jnp.eye(3), R, t)[3]
    d = list(d)
    A, b, w, lo, hi = _unpack(sel)
    return _entry_face(A, b, w, lo, hi, o, d)


@jax.jit
def _points(sel: Solids, R, t, d, t_hit, hit):
    """World entry points ``X`` and local points ``p`` (tuples of three ``(N,)``)."""
    o = _camera(jnp.eye(3), R, t)[3]
    A, b, _, _, _ = _unpack(sel)
    tr = jnp.where(hit, t_hit, 1.0)
    X = [o[i] + tr * d[i] for i in range(3)]
    return tuple(X), tuple(_matvec(A, X, b))


@jax.jit
def _normal(sel: Solids, d, p, face):
    """World normals ``(3, N)``, unnormalised, facing the camera: the quadric's gradient
    ``w ⊙ p`` or the entered slab's outward axis, mapped by ``Aᵀ``.
    """
    A, _, w, _, _ = _unpack(sel)
    dp = _matvec(A, d)
    nl = [jnp.where(face == 0, w[i] * p[i], jnp.where(face == i + 1, -jnp.sign(dp[i]), 0.0))
          for i in range(3)]  # fmt: skip
    # Aᵀ nl; the entered face always faces the ray, so n · d < 0 already.
    return tuple(A[0][j] * nl[0] + A[1][j] * nl[1] + A[2][j] * nl[2] for j in range(3))


@jax.jit
def _noise(sel: Solids, p):
    """`value_noise` of each hit's texture coordinates, ``(N,)``."""
    return value_noise([c * sel.tex_freq for c in p])


@jax.jit
def _mix_stage(sel: Solids, p, noise):
    return _mix(list(p), sel.texture, sel.tex_freq, sel.tex_axis, noise)


@jax.jit
def _surface(sel: Solids, hit, p, noise, mix):
    """Albedo ``(3, N)`` and instance ``(N,)`` (−1: background) of each ray's hit."""
    vec = lambda x: [x[:, i] for i in range(3)]
    albedo = _albedo_components(
        list(p), vec(sel.color), vec(sel.color2), sel.texture, sel.tex_freq, sel.tex_axis,
        noise, mix,
    )  # fmt: skip
    return tuple(albedo), jnp.where(hit, sel.obj, -1)


@functools.partial(jax.jit, static_argnames=("light",))
def _irradiance(scene: SceneArrays, X, n, own, *, light):
    """Lambert factor ``(N,)`` of one point light (with falloff; light 0 with shadows)."""
    X, n = list(X), list(n)
    lt = scene.lights
    L = [lt.pos[light, i] - X[i] for i in range(3)]
    dist2 = jnp.maximum(L[0] * L[0] + L[1] * L[1] + L[2] * L[2], 1e-12)
    n2 = jnp.maximum(n[0] * n[0] + n[1] * n[1] + n[2] * n[2], 1e-30)
    ndl = jnp.maximum(n[0] * L[0] + n[1] * L[1] + n[2] * L[2], 0.0) * jax.lax.rsqrt(dist2 * n2)
    fall = jnp.minimum(1.0, lt.radius[light] * lt.radius[light] / dist2)
    vis = _shadow(scene, X, L, own) if light == 0 else 1.0
    return ndl * fall * vis


@jax.jit
def _compose(scene: SceneArrays, hit, albedo, irradiance):
    """Linear RGB (tuple of three ``(N,)``): albedo × (ambient + Σ light colour × factor)."""
    lt = scene.lights
    out = []
    for i in range(3):
        light = lt.ambient[i] + sum(lt.color[k, i] * g for k, g in enumerate(irradiance))
        out.append(jnp.where(hit, albedo[i] * light, scene.background[i]))
    return tuple(out)


def _tiles_to_image(x, width, height, tile, S):
    ty, tx = -(-height // tile), -(-width // tile)
    x = x.reshape(ty, tx, tile, tile, S, *x.shape[1:])
    x = jnp.moveaxis(x, 2, 1).reshape(ty * tile, tx * tile, S, *x.shape[5:])
    return x[:height, :width]


@functools.partial(jax.jit, static_argnames=("width", "height", "tile", "supersample"))
def to_image(x, *, width, height, tile, supersample=1):
    """Per-ray values ``(N,)`` (tile order) → ``(H, W)`` image (the pixel-centre sample)."""
    return _tiles_to_image(x, width, height, tile, _offsets(supersample).shape[0])[:, :, 0]


@functools.partial(jax.jit, static_argnames=("width", "height", "tile", "supersample"))
def _images(rgb, depth, inst, hits, *, width, height, tile, supersample):
    S = _offsets(supersample).shape[0]
    image = lambda x: _tiles_to_image(x, width, height, tile, S)
    rgb_img = jnp.stack([image(c) for c in rgb], axis=-1)
    colour = rgb_img[:, :, 0] if S == 1 else jnp.mean(rgb_img[:, :, 1:], axis=2)
    return {
        "rgb": colour,
        "depth": image(depth)[:, :, 0],
        "instance": image(inst)[:, :, 0],
        "hits": image(hits)[:, :, 0],
    }


def render(scene: SceneArrays, Kmat, R, t, *, width, height, tile=16, K=12, supersample=1):
    """Render one view.

    **Arguments:** `scene` from `prepare`; intrinsics `Kmat (3, 3)`; world→camera `R (3, 3)`,
    `t (3,)` metres; `width`, `height`, `tile` (pixels), `K` (solids per tile), `supersample`
    1 or 2 (2×2 rays per pixel for the colour; labels from the pixel centre).

    **Returns:** dict with `rgb (H, W, 3)` linear float32, `depth (H, W)` metres (0: no hit),
    `instance (H, W)` int32 (−1: background), `hits (H, W)` int32 bit mask of instances on the
    ray, `overflow` the number of tiles with more than `K` candidate solids.

    The work is split into small jitted stages (trace, nearest, planes, select, rays, face,
    points, normal, noise, mix, surface, one irradiance per light, compose, images), each with
    outputs that are cheap to compute from its inputs, and vectors leave a stage as tuples of
    arrays, never stacked: within one program XLA fused, and so repeated, expensive producers
    into each of their consumers (each channel of a stacked colour recomputed the whole
    lighting), measured 10–30× slower.
    """
    geo = dict(width=width, height=height, tile=tile, supersample=supersample)
    tt, idx, overflow = _trace(scene, Kmat, R, t, K=K, **geo)
    prim, t_best, hits = _nearest(scene, tt, idx)
    which, t_hit, hit = _hit(scene, Kmat, R, t, prim, t_best, **geo)
    sel = _select(scene, which)
    d = _ray_dirs(Kmat, R, **geo)
    face = _face(sel, R, t, d)
    X, p = _points(sel, R, t, d, t_hit, hit)
    n = _normal(sel, d, p, face)
    noise = _noise(sel, p)
    albedo, inst = _surface(sel, hit, p, noise, _mix_stage(sel, p, noise))
    g = [_irradiance(scene, X, n, inst, light=k) for k in range(scene.lights.pos.shape[0])]
    rgb = _compose(scene, hit, albedo, g)
    out = _images(rgb, jnp.where(hit, t_hit, 0.0), inst, hits, **geo)
    out["overflow"] = overflow
    return out


def render_exact(scene: SceneArrays, Kmat, R, t, *, width, height, K=12, **kw):
    """`render`, re-run with twice the ``K`` until no tile overflows (at most all solids)."""
    n = len(scene.solids)
    K = min(K, n)
    while True:
        out = render(scene, Kmat, R, t, width=width, height=height, K=K, **kw)
        if int(out["overflow"]) == 0 or K >= n:
            return out
        K = min(2 * K, n)
