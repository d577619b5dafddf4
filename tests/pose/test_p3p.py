"""P3P against the true poses of 10⁵ random problems and against PoseLib's solution sets."""

import jax
import jax.numpy as jnp
import numpy as np
import poselib
import pytest

from jaxell.pose import p3p
from jaxell.testing import p3p_problems

_p3p = jax.jit(p3p)


def _errors(R, t, R_true, t_true):
    rot = np.linalg.norm((np.asarray(R) - R_true[:, None]).reshape(len(R_true), 4, 9), axis=-1)
    rel = np.linalg.norm(np.asarray(t) - t_true[:, None], axis=-1)
    rel = rel / np.linalg.norm(t_true, axis=-1)[:, None]
    return rot, rel


def test_true_pose_among_valid_solutions_1e5_problems():
    y, X, R_true, t_true = p3p_problems(np.random.default_rng(0), 100_000)
    R, t, valid = _p3p(jnp.asarray(y), jnp.asarray(X))
    assert (
        R.shape == (100_000, 4, 3, 3) and t.shape == (100_000, 4, 3) and valid.shape == (100_000, 4)
    )
    rot, rel = _errors(R, t, R_true, t_true)
    hit = (np.asarray(valid) & (rot < 1e-6) & (rel < 1e-6)).any(axis=1)
    print(f"float64: true pose recovered in {hit.mean():.5%} of 1e5 problems")
    assert hit.mean() >= 0.9999
    # Valid slots are proper rotations, never NaN.
    Rv = np.asarray(R)[np.asarray(valid)]
    assert np.all(np.isfinite(Rv))
    np.testing.assert_allclose(
        Rv @ np.swapaxes(Rv, -1, -2), np.broadcast_to(np.eye(3), Rv.shape), atol=1e-9
    )


def test_float32():
    y, X, R_true, t_true = p3p_problems(np.random.default_rng(1), 20_000)
    R, t, valid = _p3p(jnp.asarray(y, jnp.float32), jnp.asarray(X, jnp.float32))
    assert R.dtype == jnp.float32
    rot, rel = _errors(R, t, R_true, t_true)
    hit = (np.asarray(valid) & (rot < 1e-3) & (rel < 1e-3)).any(axis=1)
    print(f"float32: true pose recovered (1e-3) in {hit.mean():.4%}")
    assert hit.mean() >= 0.99


def test_solution_sets_match_poselib():
    y, X, _, _ = p3p_problems(np.random.default_rng(2), 1500)
    R, t, valid = map(np.asarray, _p3p(jnp.asarray(y), jnp.asarray(X)))
    missing = extra = 0
    for i in range(len(y)):
        theirs = [(s.R, s.t) for s in poselib.p3p(list(y[i]), list(X[i]))]
        ours = [(R[i, k], t[i, k]) for k in range(4) if valid[i, k]]
        same = lambda a, b: np.abs(a[0] - b[0]).max() < 1e-6 and np.abs(a[1] - b[1]).max() < 1e-6
        missing += sum(not any(same(p, o) for o in ours) for p in theirs)
        extra += sum(not any(same(o, p) for p in theirs) for o in ours)
    print(f"vs poselib.p3p on 1500 problems: {missing} of theirs missing, {extra} extra")
    assert missing <= 1 and extra <= 1


def test_degenerate_inputs_are_invalid_and_finite():
    rng = np.random.default_rng(3)
    y, X, _, _ = p3p_problems(rng, 4)
    X = X.copy()
    X[0, 2] = X[0, 0]  # coincident points
    X[1, 2] = 0.5 * (X[1, 0] + X[1, 1])  # collinear points
    y = y.copy()
    y[2] = -y[2]  # every point behind the camera
    R, t, valid = map(np.asarray, _p3p(jnp.asarray(y), jnp.asarray(X)))
    assert not valid[:3].any()
    assert np.all(np.isfinite(R)) and np.all(np.isfinite(t))
    assert valid[3].any()  # the untouched problem still solves


@pytest.mark.parametrize("shape", [(), (1,), (3, 2)])
def test_batch_shapes_jit_and_vmap(shape):
    n = int(np.prod(shape))
    y, X, _, _ = p3p_problems(np.random.default_rng(4), n)
    y, X = jnp.asarray(y.reshape(shape + (3, 3))), jnp.asarray(X.reshape(shape + (3, 3)))
    R, t, valid = p3p(y, X)
    assert R.shape == shape + (4, 3, 3)
    if shape:
        Rv, tv, vv = jax.vmap(p3p)(y, X)
        np.testing.assert_allclose(Rv, R, atol=1e-12)
        np.testing.assert_array_equal(vv, valid)
