"""Pose refinement with optimistix on synthetic frames."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxell.metrics import position_error, rotation_error_deg
from jaxell.pose import refine_pose
from jaxell.pose.refine import so3_exp
from jaxell.testing import CAMERA_K, refinement_frames


@pytest.fixture(scope="module")
def frames():
    return refinement_frames(np.random.default_rng(7), 40)


def test_refinement_reduces_median_errors(frames):
    ell, q, R, t, R0, t0 = frames
    Kb = jnp.broadcast_to(jnp.asarray(CAMERA_K), (len(R), 3, 3))
    Rr, tr, code, steps = jax.jit(refine_pose)(R0, t0, ell, q, Kb)
    rot0, pos0 = np.median(rotation_error_deg(R0, R)), np.median(position_error(R0, t0, R, t))
    rot1, pos1 = np.median(rotation_error_deg(Rr, R)), np.median(position_error(Rr, tr, R, t))
    print(
        f"refine_pose (gaussian), 5 objects, 2 px noise, 40 frames: median rotation "
        f"{rot0:.2f}° → {rot1:.2f}°, position {pos0 * 100:.1f} → {pos1 * 100:.1f} cm"
    )
    assert rot1 < 0.5 * rot0 and pos1 < pos0
    assert np.mean(np.asarray(code) == 0) > 0.9
    # Refined rotations stay rotations.
    Rr = np.asarray(Rr)
    np.testing.assert_allclose(
        Rr @ np.swapaxes(Rr, -1, -2), np.broadcast_to(np.eye(3), Rr.shape), atol=1e-9
    )


def test_noisy_optimum_is_the_noise_floor(frames):
    """Refining from the true pose and from the perturbed start (5°, 10 cm) reaches the same
    pose on every frame: the remaining error is that of the cost's minimum under 2 px ellipse
    noise, not a convergence failure (the claim of docs/benchmarks.md, "Pose refinement")."""
    ell, q, R, t, R0, t0 = frames
    Kb = jnp.broadcast_to(jnp.asarray(CAMERA_K), (len(R), 3, 3))
    f = jax.jit(refine_pose)
    Rs, ts, _, _ = f(R0, t0, ell, q, Kb)
    Rt, tt, _, _ = f(R, t, ell, q, Kb)
    assert np.median(rotation_error_deg(Rt, R)) > 0.5  # the noise floor is not zero
    assert np.max(rotation_error_deg(Rt, Rs)) < 1e-4
    assert np.max(position_error(Rt, tt, Rs, ts)) < 1e-6


def test_exact_data_converges_to_truth_with_both_residuals(frames):
    ell, q, R, t, R0, t0 = frames
    # Exact detections: project again without noise.
    from jaxell.geometry import project_ellipsoid, projection_matrix

    P = projection_matrix(jnp.broadcast_to(jnp.asarray(CAMERA_K), R.shape), R, t)
    exact, _ = project_ellipsoid(q, jnp.broadcast_to(P[:, None], q.center.shape[:2] + (3, 4)))
    Kb = jnp.broadcast_to(jnp.asarray(CAMERA_K), (len(R), 3, 3))
    for residual in ("gaussian", "level_set"):
        f = jax.jit(lambda *a, r=residual: refine_pose(*a, residual=r, max_steps=100))
        Rr, tr, code, _ = f(R0[:8], t0[:8], exact[:8], q[:8], Kb[:8])
        assert np.median(rotation_error_deg(Rr, R[:8])) < 1e-6
        assert np.median(position_error(Rr, tr, R[:8], t[:8])) < 1e-7


def test_mask_excludes_outliers(frames):
    ell, q, R, t, R0, t0 = frames
    # Corrupt one detection per frame; masking it out must restore the clean result.
    center = ell.center.at[:, 0].add(80.0)
    bad = type(ell)(center, ell.axes, ell.angle)
    mask = jnp.ones(ell.shape, bool).at[:, 0].set(False)
    Kb = jnp.broadcast_to(jnp.asarray(CAMERA_K), (len(R), 3, 3))
    f = jax.jit(refine_pose)
    Rm, tm, _, _ = f(R0, t0, bad, q, Kb, mask)
    Rc, tc, _, _ = f(R0, t0, ell, q, Kb, mask)
    np.testing.assert_allclose(Rm, Rc, atol=1e-9)
    np.testing.assert_allclose(tm, tc, atol=1e-9)


def test_so3_exp_is_a_rotation_with_finite_gradient_at_zero():
    w = jnp.array([0.3, -0.2, 0.9])
    R = np.asarray(so3_exp(w))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0)
    np.testing.assert_allclose(so3_exp(jnp.zeros(3)), np.eye(3))
    g = jax.jacfwd(lambda w: so3_exp(w))(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(g)))
    # d/dw exp([w]x) at 0 is the generator [e_i]x.
    np.testing.assert_allclose(g[:, :, 2], np.array([[0, -1, 0], [1, 0, 0], [0, 0, 0]]), atol=1e-12)


def test_bad_residual_name():
    with pytest.raises(ValueError, match="residual must be one of"):
        refine_pose(jnp.eye(3), jnp.zeros(3), None, None, None, residual="iou")
