"""P1E (known orientation) and P2E (zero roll) on synthetic frames with known answers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxell.geometry import (
    Ellipse,
    Ellipsoid,
    camera_center,
    ellipse_bbox,
    ellipse_from_box,
    project_ellipsoid,
    projection_matrix,
)
from jaxell.metrics import position_error, rotation_error_deg
from jaxell.pose import p2e, position_from_ellipse
from jaxell.testing import (
    camera_looking_at_scene,
    perturb_ellipses,
    random_rotations,
    room_scene,
)

K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])


def euler_noise(rng, n, deg):
    """Rotations with independent U(−deg, deg) angles about x, y and z."""
    out = []
    for a, b, c in np.radians(rng.uniform(-deg, deg, (n, 3))):
        Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
        Ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
        Rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
        out.append(Rz @ Ry @ Rx)
    return np.stack(out)


def p1e_frames(rng, n):
    """Object 0.5–1.3 m away (LINEMOD-like), random orientation of camera and object."""
    q = Ellipsoid.create(
        np.zeros((n, 3)), rng.uniform(0.04, 0.15, (n, 3)), random_rotations(rng, (n,))
    )
    R = random_rotations(rng, (n,))
    d = rng.uniform(0.5, 1.3, n)
    offset = np.concatenate([rng.uniform(-0.15, 0.15, (n, 2)), np.ones((n, 1))], -1) * d[:, None]
    t = offset  # the object (at the origin) sits at `offset` in the camera frame
    P = projection_matrix(np.broadcast_to(K, (n, 3, 3)), R, t)
    e, ok = project_ellipsoid(q, P)
    assert np.all(np.asarray(ok))
    return e, q, R, t


def test_p1e_exact_on_noise_free_data(rng):
    e, q, R, t = p1e_frames(rng, 300)
    C, valid = position_from_ellipse(e, q, np.broadcast_to(K, (300, 3, 3)), R)
    assert np.all(np.asarray(valid))
    err = np.linalg.norm(np.asarray(C) - np.asarray(camera_center(R, t)), axis=-1)
    assert err.max() < 1e-8


def test_p1e_error_with_orientation_and_ellipse_noise(rng):
    n = 400
    e, q, R, t = p1e_frames(rng, n)
    Rn = euler_noise(rng, n, 2.0) @ R
    c, a, th = perturb_ellipses(
        rng, np.asarray(e.center), np.asarray(e.axes), np.asarray(e.angle), 1.0
    )
    C, valid = position_from_ellipse(Ellipse.create(c, a, th), q, np.broadcast_to(K, (n, 3, 3)), Rn)
    err = np.linalg.norm(np.asarray(C) - np.asarray(camera_center(R, t)), axis=-1)
    dist = np.linalg.norm(np.asarray(t), axis=-1)
    rel = err / dist
    print(
        f"P1E, ±2° per Euler angle and 1 px ellipse noise, objects at 0.5–1.3 m: median position "
        f"error {np.median(err) * 100:.1f} cm ({np.median(rel):.1%} of the distance), 90th "
        f"percentile {np.percentile(err, 90) * 100:.1f} cm"
    )
    assert np.mean(np.asarray(valid)) > 0.99
    assert np.median(rel) < 0.05 and np.percentile(rel, 90) < 0.12


def test_p1e_defined_for_inconsistent_ellipses(rng):
    # The inscribed ellipse of the projection's box is the paper's baseline: far from the
    # projected ellipse for rotated ellipses. By Sylvester's law P1E still has a solution, with
    # the camera outside the ellipsoid and the ellipsoid in front of it.
    n = 400
    e, q, R, t = p1e_frames(rng, n)
    ins = ellipse_from_box(ellipse_bbox(e))
    Rn = euler_noise(rng, n, 2.0) @ R
    C, valid = position_from_ellipse(ins, q, np.broadcast_to(K, (n, 3, 3)), Rn)
    C = np.asarray(C)
    assert np.all(np.asarray(valid))
    A = np.einsum("nij,nj,nkj->nik", q.rotation, 1 / np.asarray(q.axes) ** 2, q.rotation)
    d = C - np.asarray(q.center)
    assert np.all(np.einsum("ni,nij,nj->n", d, A, d) > 1.0)
    depth = np.einsum("ni,ni->n", Rn[:, 2], np.asarray(q.center) - C)
    assert np.all(depth > 0)
    err = np.linalg.norm(C - np.asarray(camera_center(R, t)), axis=-1)
    assert np.median(err / np.linalg.norm(np.asarray(t), axis=-1)) < 0.5


def test_p1e_jit_vmap_float32_and_validation(rng):
    e, q, R, t = p1e_frames(rng, 6)
    Kb = jnp.broadcast_to(jnp.asarray(K), (6, 3, 3))
    C, _ = position_from_ellipse(e, q, Kb, R)
    Cj, _ = jax.jit(position_from_ellipse)(e, q, Kb, R)
    Cv, _ = jax.vmap(position_from_ellipse)(e, q, Kb, R)
    np.testing.assert_allclose(Cj, C, atol=1e-10)
    np.testing.assert_allclose(Cv, C, atol=1e-10)
    f32 = lambda tree: jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), tree)
    C32, v32 = position_from_ellipse(f32(e), f32(q), f32(Kb), f32(R))
    assert C32.dtype == jnp.float32 and np.all(np.asarray(v32))
    np.testing.assert_allclose(C32, C, atol=2e-3)
    with pytest.raises(ValueError, match="R must be a rotation"):
        position_from_ellipse(e, q, Kb, R * 2)
    # Inconsistent pairs (another object's ellipsoid): finite output; where valid, the camera
    # is outside that ellipsoid (the tangent cone needs it).
    big = Ellipsoid.create(np.zeros((6, 3)), np.full((6, 3), 5.0))
    Cb, vb = jax.jit(position_from_ellipse)(e, big, Kb, R)
    assert np.all(np.isfinite(np.asarray(Cb)))
    assert np.all(np.linalg.norm(np.asarray(Cb)[np.asarray(vb)], axis=-1) > 5.0)


def p2e_frames(rng, n, roll_deg):
    frames = []
    while len(frames) < n:
        centers, axes, rots, _ = room_scene(rng, 2)
        q = Ellipsoid.create(centers, axes, rots)
        R, t = camera_looking_at_scene(rng, centers, (2.5, 6.0), roll_deg * rng.choice([-1, 1]))
        P = projection_matrix(K, R, t)
        e, ok = project_ellipsoid(q, np.broadcast_to(np.asarray(P), (2, 3, 4)))
        c = np.asarray(e.center)
        if np.all(np.asarray(ok)) and np.all((c > 0) & (c < [640, 480])):
            frames.append((e, q, R, t))
    return (
        Ellipse.stack([f[0] for f in frames]),
        Ellipsoid.stack([f[1] for f in frames]),
        np.stack([f[2] for f in frames]),
        np.stack([f[3] for f in frames]),
    )


_p2e = jax.jit(p2e)


def _best(Rs, ts, valid, R, t):
    n, H = valid.shape
    Rb = jnp.broadcast_to(jnp.asarray(R)[:, None], (n, H, 3, 3))
    tb = jnp.broadcast_to(jnp.asarray(t)[:, None], (n, H, 3))
    pe = np.where(np.asarray(valid), np.asarray(position_error(Rs, ts, Rb, tb)), np.inf)
    re = np.where(np.asarray(valid), np.asarray(rotation_error_deg(Rs, Rb)), np.inf)
    j = np.argmin(pe, axis=1)
    return re[np.arange(n), j], pe[np.arange(n), j]


def test_p2e_recovers_zero_roll_pose(rng):
    e, q, R, t = p2e_frames(rng, 40, 0.0)
    n = len(R)
    Rs, ts, valid = _p2e(
        e,
        q,
        jnp.broadcast_to(jnp.asarray(K), (n, 3, 3)),
        jnp.broadcast_to(jnp.asarray([0.0, 0, 1]), (n, 3)),
    )
    assert Rs.shape == (n, 4, 3, 3) and valid.shape == (n, 4)
    rot, pos = _best(Rs, ts, valid, R, t)
    found = (rot < 1e-6) & (pos < 1e-6)
    print(
        f"P2E, zero roll: true pose (1e-6) among the hypotheses in {found.mean():.0%} of {n} frames"
    )
    assert found.mean() >= 0.95
    assert np.all(np.isfinite(np.asarray(Rs))) and np.all(np.isfinite(np.asarray(ts)))


def test_p2e_error_grows_with_roll(rng):
    rows = []
    for roll in (1.0, 5.0):
        e, q, R, t = p2e_frames(rng, 25, roll)
        n = len(R)
        Rs, ts, valid = _p2e(
            e,
            q,
            jnp.broadcast_to(jnp.asarray(K), (n, 3, 3)),
            jnp.broadcast_to(jnp.asarray([0.0, 0, 1]), (n, 3)),
        )
        rot, pos = _best(Rs, ts, valid, R, t)
        rows.append((roll, np.median(rot), np.median(pos)))
    print(
        "P2E under roll: "
        + "; ".join(f"{r:g}° roll → median {a:.2f}°, {p:.3f} m" for r, a, p in rows)
    )
    assert rows[0][1] < rows[1][1]  # more roll, more error
    assert rows[0][1] < 3.0  # 1° of roll stays a small error


def test_p1e_eigenpair_matches_numpy_eigh_with_nearly_double_eigenvalues(rng, dtype, tol):
    """The closed-form lone-sign eigenpair against ``numpy.linalg.eigh``: random inertia
    (−, +, +) and (−, −, +), the other two eigenvalues equal up to 0, 1e-9 or 1e-3 (noise-free
    P1E has them exactly double), scales from 1e-6 to 1e6."""
    from jaxell.pose.p1e import _lone_eigenpair

    n = 600
    lone = rng.uniform(0.05, 3.0, n) * rng.choice([-1.0, 1.0], n)
    pair = -np.sign(lone) * rng.uniform(0.05, 3.0, n)
    split = rng.choice([0.0, 1e-9, 1e-3], n) * pair
    w = np.stack([lone, pair, pair + split], -1) * 10.0 ** rng.uniform(-6, 6, (n, 1))
    V = random_rotations(rng, (n,))
    S = np.einsum("nij,nj,nkj->nik", V, w, V)
    lam_s, vec, lam_d = (np.asarray(x, np.float64) for x in _lone_eigenpair(jnp.asarray(S, dtype)))
    scale = np.abs(w).max(-1)
    np.testing.assert_allclose(lam_s / scale, w[:, 0] / scale, atol=tol)
    np.testing.assert_allclose(lam_d / scale, 0.5 * (w[:, 1] + w[:, 2]) / scale, atol=tol)
    # Eigenvectors up to sign: |cos| between ours and the true one.
    cos = np.abs(np.sum(vec * V[:, :, 0], -1))
    np.testing.assert_allclose(cos, 1.0, atol=10 * tol)
