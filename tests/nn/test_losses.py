import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxell.geometry import EMBEDDING_FORMS, Ellipse, canonical
from jaxell.nn.losses import SAMPLING_FORMS, multibin_loss, multibin_targets, sampling_loss
from jaxell.nn.model import ModelConfig, decode

#: One compiled loss per (form, shapes): eager op-by-op dispatch is slow on this CPU.
loss = jax.jit(sampling_loss, static_argnames="form")


def random_crop_ellipses(rng, n, dtype):
    """Ellipses that a crop would hold: centre inside, semi-axes 5 %–60 % of the side."""
    return Ellipse.create(
        rng.uniform(0.2, 0.8, (n, 2)),
        rng.uniform(0.05, 0.6, (n, 2)),
        rng.uniform(-np.pi / 2, np.pi / 2, n),
        dtype=dtype,
    )


def brute_force(pred, gt, form):
    """Σ over the 25×25 grid of (Φ_pred − Φ_gt)², with explicit matrices and Python loops."""
    g = np.linspace(-0.2, 1.2, 25)

    def mat(e, i):
        a, b = (float(v) for v in np.asarray(e.axes[i], np.float64))
        m = {"ab": (a, b), "ab2": (a * a, b * b), "inv_ab": (1 / a, 1 / b)}.get(
            form, (1 / a**2, 1 / b**2)
        )
        t = float(e.angle[i])
        R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
        return R @ np.diag(m) @ R.T, np.asarray(e.center[i], np.float64)

    out = []
    for i in range(pred.shape[0]):
        (Mp, cp), (Mg, cg) = mat(pred, i), mat(gt, i)
        s = 0.0
        for y in g:
            for x in g:
                p = np.array([x, y])
                s += ((p - cp) @ Mp @ (p - cp) - (p - cg) @ Mg @ (p - cg)) ** 2
        out.append(s)
    return np.array(out)


@pytest.mark.parametrize("form", EMBEDDING_FORMS)
def test_matches_brute_force(form, rng):
    pred = random_crop_ellipses(rng, 4, jnp.float64)
    gt = random_crop_ellipses(rng, 4, jnp.float64)
    got = np.asarray(jax.jit(sampling_loss, static_argnames="form")(pred, gt, form=form))
    np.testing.assert_allclose(got, brute_force(pred, gt, form), rtol=1e-10)


@pytest.mark.parametrize("form", EMBEDDING_FORMS)
def test_zero_for_identical_and_symmetric_invariances(form, dtype, rng):
    e = random_crop_ellipses(rng, 64, dtype)
    other = random_crop_ellipses(rng, 64, dtype)
    assert np.all(np.asarray(loss(e, e, form=form)) == 0)
    base = np.asarray(loss(e, other, form=form), np.float64)
    assert base.min() > 0
    a, b = e.axes[:, 0], e.axes[:, 1]
    variants = [
        Ellipse(e.center, e.axes, e.angle + jnp.pi),
        Ellipse(e.center, e.axes, e.angle - jnp.pi),
        Ellipse(e.center, jnp.stack([b, a], -1), e.angle + jnp.pi / 2),
        canonical(e),
    ]
    rtol = 1e-9 if dtype == np.float64 else 2e-4
    for v in variants:
        np.testing.assert_allclose(np.asarray(loss(v, other, form=form)), base, rtol=rtol)
        scale = np.asarray(loss(e, other, form=form), np.float64).mean()
        assert np.abs(np.asarray(loss(v, e, form=form))).max() <= rtol * scale


def test_finite_gradients_near_circles_and_tiny_ellipses(dtype):
    gt = Ellipse.create([[0.5, 0.5]] * 4, [[0.3, 0.2]] * 4, [0.3] * 4, dtype=dtype)
    cases = [
        ([0.3, 0.3], 0.0),  # circle: angle undefined
        ([0.3, 0.3 * (1 + 1e-7)], 1.0),  # near-circle
        ([1e-4, 1e-4], 0.5),  # tiny (0.03 px of a 256-pixel crop)
        ([1e-4, 0.2], -1.2),  # degenerate needle
    ]
    pred = Ellipse.create(
        [[0.4, 0.6]] * 4, [c[0] for c in cases], [c[1] for c in cases], dtype=dtype
    )
    # Through the network's angle decoding too, at sin θ = ±1 where arcsin's slope is infinite.
    cfg = ModelConfig(depth=11, input_size=32)
    out = jnp.array(
        [[0.5, 0.5, 0.3, 0.2, 1.0], [0.5, 0.5, 0.3, 0.2, -1.0], [0.5, 0.5, 0.3, 0.3, 0.3]], dtype
    )

    @jax.jit  # every form in one compilation
    def grads(pred, out):
        return {
            form: (
                jax.grad(lambda p, f=form: jnp.sum(sampling_loss(p, gt, f)))(pred),
                jax.grad(lambda o, f=form: jnp.sum(sampling_loss(decode(o, cfg), gt[:3], f)))(out),
            )
            for form in EMBEDDING_FORMS
        }

    for form, g in grads(pred, out).items():
        for leaf in jax.tree.leaves(g):
            assert np.all(np.isfinite(np.asarray(leaf))), (form, leaf)


@pytest.mark.parametrize("form", EMBEDDING_FORMS)
@pytest.mark.parametrize("deform", ["shift", "scale_a", "scale_b", "scale_both"])
def test_strictly_increasing_along_deformations(form, deform, rng):
    # (Not rotations: the loss grows as sin² of the rotation times a factor that depends on the
    # square grid's anisotropy, so it need not be monotone all the way to 90°.)
    n, steps = 16, 40
    gt = random_crop_ellipses(rng, n, jnp.float64)
    direction = rng.normal(size=(n, 2))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    s = np.linspace(0.0, 1.0, steps)[None, :]  # deformation parameter, (1, steps)
    c, ax, ang = (np.asarray(v, np.float64)[:, None] for v in (gt.center, gt.axes, gt.angle))
    c = np.broadcast_to(c, (n, steps, 2))
    ax = np.broadcast_to(ax, (n, steps, 2))
    ang = np.broadcast_to(ang, (n, steps))
    if deform == "shift":
        c = c + 0.3 * s[..., None] * direction[:, None, :]
    else:
        k = np.array({"scale_a": [1, 0], "scale_b": [0, 1], "scale_both": [1, 1]}[deform])
        ax = ax * (1 + s[..., None] * k)
    gts = Ellipse.create(
        *(
            np.broadcast_to(np.asarray(v)[:, None], w.shape)
            for v, w in ((gt.center, c), (gt.axes, ax), (gt.angle, ang))
        )
    )
    vals = np.asarray(loss(Ellipse.create(c, ax, ang), gts, form=form))  # (n, steps)
    assert np.all(vals[:, 0] == 0)
    assert np.all(np.diff(vals, axis=1) > 0), (form, deform)


def test_batch_shapes_and_jit(rng):
    e1 = random_crop_ellipses(rng, 6, jnp.float32)
    e2 = random_crop_ellipses(rng, 6, jnp.float32)
    r = lambda e: jax.tree.map(lambda x: x.reshape((2, 3) + x.shape[1:]), e)
    eager = np.asarray(sampling_loss(e1, e2))
    jitted = np.asarray(jax.jit(sampling_loss)(r(e1), r(e2)))
    assert jitted.shape == (2, 3)
    np.testing.assert_allclose(jitted.ravel(), eager, rtol=1e-6)
    with pytest.raises(ValueError, match="form"):
        sampling_loss(e1, e2, "abc")
    with pytest.raises(ValueError, match="batch shape"):
        sampling_loss(e1, e2[:3])


def test_multibin_targets_decode_back_and_loss_is_minimal_there(rng):
    bins = 8
    cfg = ModelConfig(depth=11, input_size=32, head="multibin", bins=bins)
    gt = canonical(random_crop_ellipses(rng, 32, jnp.float32))
    idx, res, g = multibin_targets(gt, bins)
    assert np.all((np.asarray(res) >= -1) & (np.asarray(res) <= 1))
    logits = 20.0 * jax.nn.one_hot(idx, bins, dtype=jnp.float32)
    residuals = jnp.broadcast_to(res[:, None], (32, bins))
    out = jnp.concatenate([g.center, g.axes, logits, residuals], axis=-1)
    back = decode(out, cfg)
    np.testing.assert_allclose(np.asarray(back.angle), np.asarray(g.angle), atol=1e-5)
    best = np.asarray(multibin_loss(out, gt, bins))
    assert best.max() < 1e-6
    # Any wrong bin, residual, centre or axis costs more.
    for k, delta in [(0, 0.05), (2, 0.05), (4 + int(idx[0]), -20.0), (4 + bins + int(idx[0]), 0.5)]:
        worse = np.asarray(multibin_loss(out.at[:, k].add(delta), gt, bins))
        assert worse[0] > best[0] + 1e-3
    with pytest.raises(ValueError, match="bins"):
        multibin_loss(out, gt, bins + 1)


def test_distance_form_samples_the_radial_distance(rng):
    from jaxell.geometry import radial_distance, sampling_grid

    assert SAMPLING_FORMS[-1] == "distance"
    pred = random_crop_ellipses(rng, 8, jnp.float64)
    gt = random_crop_ellipses(rng, 8, jnp.float64)
    g = jnp.broadcast_to(sampling_grid(25, 0.2, dtype=jnp.float64), (8, 625, 2))
    want = np.sum(
        (np.asarray(radial_distance(pred, g)) - np.asarray(radial_distance(gt, g))) ** 2, -1
    )
    np.testing.assert_allclose(loss(pred, gt, form="distance"), want, rtol=1e-12)
    assert np.all(np.asarray(loss(gt, gt, form="distance")) == 0)
    # Indifferent to the parametrisation: θ + π, and swapped axes with θ + π/2.
    a, b = gt.axes[:, 0], gt.axes[:, 1]
    for v in (
        Ellipse(gt.center, gt.axes, gt.angle + jnp.pi),
        Ellipse(gt.center, jnp.stack([b, a], -1), gt.angle + jnp.pi / 2),
    ):
        np.testing.assert_allclose(loss(pred, v, form="distance"), want, rtol=1e-9)
    with pytest.raises(ValueError, match="form must be one of"):
        sampling_loss(pred, gt, "sdf")


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_gaussian_loss_is_the_bhattacharyya_distance_and_scale_free(dtype, rng):
    """Against a NumPy evaluation of ⅛ Δᵀ Σ⁻¹ Δ + ½ ln(det Σ / √(det Σ₁ det Σ₂)); zero for equal
    ellipses and for a circle at any angle; unchanged when both ellipses are scaled about the
    origin (so a 1 % axis error costs the same at every size); finite gradients."""
    from jaxell.nn.losses import LOSS_FORMS, ellipse_loss, gaussian_loss

    p, g = random_crop_ellipses(rng, 64, dtype), random_crop_ellipses(rng, 64, dtype)
    got = np.asarray(jax.jit(gaussian_loss)(p, g), np.float64)

    def sigma(e):
        a = np.asarray(e.axes, np.float64)
        t = np.asarray(e.angle, np.float64)
        R = np.stack([np.cos(t), -np.sin(t), np.sin(t), np.cos(t)], -1).reshape(-1, 2, 2)
        return R @ (a[:, :, None] ** 2 * np.eye(2)) @ np.swapaxes(R, 1, 2)

    S1, S2 = sigma(p), sigma(g)
    S = (S1 + S2) / 2
    d = np.asarray(p.center, np.float64) - np.asarray(g.center, np.float64)
    maha = np.einsum("ni,nij,nj->n", d, np.linalg.inv(S), d)
    ref = maha / 8 + 0.5 * np.log(np.linalg.det(S) / np.sqrt(np.linalg.det(S1) * np.linalg.det(S2)))
    tol = 1e-4 if dtype == np.float32 else 1e-10
    np.testing.assert_allclose(got, ref, rtol=tol, atol=tol)
    k = 0.37
    scaled = jax.jit(gaussian_loss)(
        Ellipse(p.center * k, p.axes * k, p.angle), Ellipse(g.center * k, g.axes * k, g.angle)
    )
    np.testing.assert_allclose(np.asarray(scaled, np.float64), ref, rtol=10 * tol, atol=tol)
    assert float(jnp.max(gaussian_loss(p, p))) <= tol
    circle = Ellipse.create([0.5, 0.5], [0.2, 0.2], 0.0, dtype=dtype)
    turned = Ellipse(circle.center, circle.axes, circle.angle + 1)
    assert float(gaussian_loss(circle, turned)) <= tol
    grads = jax.grad(lambda c, a, t: jnp.sum(gaussian_loss(Ellipse(c, a, t), g)), (0, 1, 2))(
        p.center, p.axes, p.angle
    )
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in grads)
    assert LOSS_FORMS[-1] == "bhattacharyya"
    np.testing.assert_allclose(np.asarray(ellipse_loss(p, g, "bhattacharyya")), got, rtol=tol)


def test_log_area_loss_known_values_and_invariances(rng):
    """(ln(ab) − ln(a*b*))²: (2 ln 1.01)² for both semi-axes 1 % too long, whatever the centre,
    angle and size; 0 for the same area with other semi-axes, centre or angle; raises on a
    shape mismatch."""
    from jaxell.nn.losses import log_area_loss

    g = random_crop_ellipses(rng, 32, np.float64)
    f = jax.jit(log_area_loss)
    longer = Ellipse(g.center + 0.1, g.axes * 1.01, g.angle + 0.3)
    np.testing.assert_allclose(np.asarray(f(longer, g)), (2 * np.log(1.01)) ** 2, rtol=1e-9)
    k = 3.0  # one semi-axis ×k, the other ÷k: the same area
    same = Ellipse(g.center[::-1], g.axes * np.array([[k, 1 / k]]), -g.angle)
    np.testing.assert_allclose(np.asarray(f(same, g)), 0.0, atol=1e-20)
    half = Ellipse(g.center * 0.5, g.axes * 0.5, g.angle)
    np.testing.assert_allclose(np.asarray(f(Ellipse(half.center, half.axes * 1.01, half.angle),
                                            half)), (2 * np.log(1.01)) ** 2, rtol=1e-9)  # fmt: skip
    with pytest.raises(ValueError, match="same batch shape"):
        log_area_loss(g, Ellipse(g.center[:3], g.axes[:3], g.angle[:3]))
