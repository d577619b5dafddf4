"""Rotations and similarity transforms built on the host, in NumPy float64.

The constructions that make datasets, noise and alignments: a camera looking at a point
(``look_at``), a rotation about an axis (``axis_angle``, Rodrigues' formula), rotations from
Euler angles (``euler_rotations``), the least-squares similarity between point sets
(``umeyama``, Umeyama 1991) and that similarity applied to ellipsoids and cameras
(``similarity_ellipsoid``, ``similarity_camera``).

Why NumPy and not JAX: these run once per camera or per object outside any jitted program,
and their results are stored (the synthetic renderer's cameras, an experiment's noise, an
SfM alignment). Float64 whatever the JAX configuration keeps them reproducible to the last
bit; JAX with ``jax_enable_x64`` off would round them to float32. Inside jitted code the
exponential map is ``jaxell.pose.refine.so3_exp`` (differentiable at zero).

Every function takes leading batch dimensions (looped: these are not hot paths) and raises
``ValueError`` naming the argument on bad shapes.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from jaxell.geometry.ellipsoid import Ellipsoid

__all__ = [
    "look_at",
    "axis_angle",
    "euler_rotations",
    "umeyama",
    "similarity_ellipsoid",
    "similarity_camera",
]


def _vec(name: str, x, n: int = 3) -> np.ndarray:
    a = np.asarray(x, np.float64)
    if a.ndim < 1 or a.shape[-1] != n:
        raise ValueError(f"{name} must have shape (..., {n}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has non-finite values: {a.tolist()}")
    return a


def _batched(fn: Callable, *args: np.ndarray, core: tuple[int, ...]):
    """``fn`` applied to the unbatched items of ``args`` (each with ``core[i]`` trailing
    dimensions), results stacked back into the broadcast batch shape."""
    batch = np.broadcast_shapes(*(a.shape[: a.ndim - k] for a, k in zip(args, core, strict=True)))
    if not batch:
        return fn(*args)
    flat = [
        np.broadcast_to(a, batch + a.shape[a.ndim - k :]).reshape((-1,) + a.shape[a.ndim - k :])
        for a, k in zip(args, core, strict=True)
    ]
    outs = [fn(*items) for items in zip(*flat, strict=True)]
    if isinstance(outs[0], tuple):
        return tuple(np.stack(o).reshape(batch + o[0].shape) for o in zip(*outs, strict=True))
    return np.stack(outs).reshape(batch + outs[0].shape)


def look_at(eye, target, up=(0.0, 0.0, 1.0), roll: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """World→camera ``(R (..., 3, 3), t (..., 3))`` of a camera at ``eye`` looking at ``target``.

    Camera axes follow the pixel convention: z forward, x right, y down; ``up`` is the world
    direction that appears towards the top of the image. ``roll`` (radians) then turns the
    camera about its optical axis (the image turns by ``−roll``). ``ValueError`` if ``eye``
    and ``target`` coincide or the view direction is parallel to ``up``.
    """
    eye, target, up = _vec("eye", eye), _vec("target", target), _vec("up", up)

    def one(eye, target, up):
        z = target - eye
        norm = np.linalg.norm(z)
        if not norm > 0:
            raise ValueError(f"look_at: eye and target coincide at {eye.tolist()}")
        z /= norm
        x = np.cross(z, up)
        norm = np.linalg.norm(x)
        if not norm > 1e-12:
            raise ValueError(f"look_at: the view direction {z.tolist()} is parallel to up")
        x /= norm
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        if roll:
            c, s = np.cos(roll), np.sin(roll)
            R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R
        return R, -R @ eye

    return _batched(one, eye, target, up, core=(1, 1, 1))


def axis_angle(axis, angle) -> np.ndarray:
    """Rotation ``(..., 3, 3)`` by ``angle`` radians about ``axis (..., 3)`` (any length > 0),
    right-handed: Rodrigues' formula ``I + sin θ [k]ₓ + (1 − cos θ) [k]ₓ²``."""
    axis = _vec("axis", axis)
    angle = np.asarray(angle, np.float64)

    def one(k, a):
        norm = np.linalg.norm(k)
        if not norm > 0:
            raise ValueError("axis_angle: axis must be a non-zero vector")
        k = k / norm
        Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx

    return _batched(one, axis, angle, core=(1, 0))


def euler_rotations(alpha, beta, gamma) -> np.ndarray:
    """``R_z(γ) R_y(β) R_x(α)`` ``(n, 3, 3)`` for angle arrays ``(n,)`` in radians."""
    a, b, c = (np.asarray(v, np.float64).reshape(-1) for v in (alpha, beta, gamma))
    if not a.shape == b.shape == c.shape:
        raise ValueError(
            f"alpha, beta, gamma must have one length, got {a.shape, b.shape, c.shape}"
        )
    n = len(a)
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    z, o = np.zeros(n), np.ones(n)
    Rx = np.stack(
        [np.stack([o, z, z], -1), np.stack([z, ca, -sa], -1), np.stack([z, sa, ca], -1)], -2
    )
    Ry = np.stack(
        [np.stack([cb, z, sb], -1), np.stack([z, o, z], -1), np.stack([-sb, z, cb], -1)], -2
    )
    Rz = np.stack(
        [np.stack([cc, -sc, z], -1), np.stack([sc, cc, z], -1), np.stack([z, z, o], -1)], -2
    )
    return Rz @ Ry @ Rx


def umeyama(src, dst, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity ``dst ≈ s R src + t`` minimising the squared error (Umeyama 1991).

    **Arguments:** `src`, `dst`: ``(N, 3)`` corresponding points (N ≥ 3, not all collinear);
    `with_scale`: False fixes ``s = 1`` (a rigid motion).
    **Returns:** ``(s, R (3, 3), t (3,))``, ``R`` a proper rotation. Used to bring an SfM
    reconstruction, defined up to a similarity, into a reference frame from its camera
    centres. ``ValueError`` on bad shapes or degenerate points.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"src and dst must both be (N, 3), got {src.shape} and {dst.shape}")
    if len(src) < 3 or not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise ValueError(f"umeyama needs >= 3 finite point pairs, got {len(src)}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    if S[1] <= 1e-12 * max(S[0], 1e-300):
        raise ValueError("umeyama: the points are (nearly) collinear; the rotation is undefined")
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt))])
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / np.mean(np.sum(a * a, axis=1))) if with_scale else 1.0
    return s, R, mu_d - s * R @ mu_s


def similarity_ellipsoid(ellipsoid: Ellipsoid, s: float, R, t) -> Ellipsoid:
    """``ellipsoid`` (batch ``(N,)``) moved by the similarity ``X ↦ s R X + t``."""
    R, t = np.asarray(R, np.float64), _vec("t", t)
    if R.shape != (3, 3):
        raise ValueError(f"R must have shape (3, 3), got {R.shape}")
    return Ellipsoid(
        np.asarray(ellipsoid.center) @ (s * R).T + t,
        s * np.asarray(ellipsoid.axes),
        np.einsum("ij,njk->nik", R, np.asarray(ellipsoid.rotation)),
    )


def similarity_camera(R_cam, t_cam, s: float, R, t) -> tuple[np.ndarray, np.ndarray]:
    """The camera of world→camera pose ``(R_cam, t_cam)`` after the world moves by
    ``X ↦ s R X + t``: its world→camera rotation ``R_cam Rᵀ (..., 3, 3)`` and its centre
    ``s R C + t (..., 3)`` (``C = −R_camᵀ t_cam``), for comparing poses across frames."""
    R_cam, t_cam = np.asarray(R_cam, np.float64), _vec("t_cam", t_cam)
    R, t = np.asarray(R, np.float64), _vec("t", t)

    def one(Rc, tc):
        return Rc @ R.T, s * R @ (-Rc.T @ tc) + t

    return _batched(one, R_cam, t_cam, core=(2, 1))
