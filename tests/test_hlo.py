"""LAPACK calls in compiled programs: the checker on known programs, then jaxell's own kernels.

Unordered LAPACK calls in one XLA:CPU program can deadlock its thread pool (``jaxell.hlo``);
P2E's 115 of them hung CI. These tests pin the rule on the programs that had them.
"""

import jax
import jax.numpy as jnp
import numpy as np

from jaxell import hlo
from jaxell.geometry import Ellipse, Ellipsoid, reconstruct_ellipsoid
from jaxell.pose import p2e, position_from_ellipse, refine_pose

K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])


def _compiled(f, *args):
    return jax.jit(f).lower(*args).compile().as_text()


def test_checker_finds_two_independent_calls_and_accepts_a_chain():
    a = jnp.asarray(np.eye(3) + np.zeros((4, 1, 1)))
    two = _compiled(lambda a, b: jnp.linalg.eigh(a)[0] + jnp.linalg.eigh(b)[0], a, 2 * a)
    chain = _compiled(lambda a: jnp.linalg.eigh(a + jnp.linalg.eigh(a)[0][..., None])[0], a)
    assert [c[2] for c in hlo.lapack_calls(two)] == ["lapack_dsyevd_ffi"] * 2
    assert len(hlo.unordered_lapack_pairs(two)) == 1
    assert len(hlo.lapack_calls(chain)) == 2
    assert hlo.unordered_lapack_pairs(chain) == []


def test_checker_on_a_hand_written_module():
    text = """HloModule m
ENTRY %main (p: f64[3,3]) -> f64[3] {
  %p = f64[3,3]{1,0} parameter(0)
  %e1 = (f64[3,3]{1,0}, f64[3]{0}) custom-call(%p), custom_call_target="lapack_dsyevd_ffi"
  %w1 = f64[3]{0} get-tuple-element(%e1), index=1
  %e2 = (f64[3,3]{1,0}, f64[3]{0}) custom-call(%p), custom_call_target="lapack_dsyevd_ffi"
  %n = f64[3]{0} custom-call(%p), custom_call_target="TopK"
  %e3 = f64[3] custom-call(%p), custom_call_target="lapack_dgesdd_ffi", control-predecessors={%e2}
  ROOT %w2 = f64[3]{0} get-tuple-element(%e2), index=1
}
"""
    assert [c[1] for c in hlo.lapack_calls(text)] == ["e1", "e2", "e3"]
    # e1 is ordered with neither; e3 waits for e2 (a control predecessor).
    assert sorted(hlo.unordered_lapack_pairs(text)) == [("e1", "e2"), ("e1", "e3")]


def _ellipsoids(n):
    rng = np.random.default_rng(0)
    return Ellipsoid.create(
        rng.uniform(-1, 1, (n, 3)),
        rng.uniform(0.1, 0.3, (n, 3)),
        np.broadcast_to(np.eye(3), (n, 3, 3)),
    )


def _ellipses(shape):
    n = int(np.prod(shape))
    c = np.tile([300.0, 200.0], (n, 1)).reshape(shape + (2,))
    a = np.tile([40.0, 20.0], (n, 1)).reshape(shape + (2,))
    return Ellipse.create(c, a, np.zeros(shape))


def test_pose_solvers_make_no_lapack_call():
    n = 3
    Kb = jnp.broadcast_to(jnp.asarray(K), (n, 3, 3))
    R = jnp.broadcast_to(jnp.eye(3), (n, 3, 3))
    q2 = jax.tree.map(lambda x: x.reshape((n, 2) + x.shape[1:]), _ellipsoids(2 * n))
    up = jnp.broadcast_to(jnp.asarray([0.0, 0, 1]), (n, 3))
    lowered = {
        "p1e": jax.jit(position_from_ellipse).lower(_ellipses((n,)), _ellipsoids(n), Kb, R),
        "p2e": jax.jit(p2e).lower(_ellipses((n, 2)), q2, Kb, up),
    }
    for name, lo in lowered.items():
        assert "lapack" not in lo.as_text(), name


def test_reconstruction_and_refinement_keep_lapack_calls_in_one_chain():
    V = 4
    rng = np.random.default_rng(1)
    P = jnp.asarray(rng.normal(size=(2, V, 3, 4)))
    text = _compiled(reconstruct_ellipsoid.kernel, _ellipses((2, V)), P, jnp.ones((2, V), bool))
    assert len(hlo.lapack_calls(text)) == 6  # 3 SVDs, 3 eigh
    assert hlo.unordered_lapack_pairs(text) == []
    text = _compiled(
        refine_pose, jnp.eye(3), jnp.asarray([0.0, 0, 3]), _ellipses((4,)), _ellipsoids(4), K
    )
    assert len(hlo.lapack_calls(text)) >= 2  # lineax's QR in the Levenberg–Marquardt loop
    assert hlo.unordered_lapack_pairs(text) == []
