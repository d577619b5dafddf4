"""``jaxell.workflow.umeyama``: the least-squares similarity between point sets."""

import numpy as np
import pytest

from jaxell.workflow import umeyama


def _rotation(rng):
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q * np.sign(np.linalg.det(q))


@pytest.mark.parametrize("seed", range(5))
def test_recovers_an_exact_similarity(seed):
    rng = np.random.default_rng(seed)
    src = rng.standard_normal((10, 3))
    s, R, t = rng.uniform(0.01, 100.0), _rotation(rng), rng.standard_normal(3) * 10
    s2, R2, t2 = umeyama(src, s * src @ R.T + t)
    np.testing.assert_allclose(s2, s, rtol=1e-10)
    np.testing.assert_allclose(R2, R, atol=1e-10)
    np.testing.assert_allclose(t2, t, atol=1e-8 * max(1.0, s))


def test_least_squares_with_noise_and_a_reflection_free_answer():
    rng = np.random.default_rng(7)
    src = rng.standard_normal((200, 3))
    R = _rotation(rng)
    dst = 2.0 * src @ R.T + 1.0 + 0.01 * rng.standard_normal((200, 3))
    s, R2, t = umeyama(src, dst)
    assert abs(s - 2.0) < 0.01 and np.abs(R2 - R).max() < 0.01
    # A mirrored target still gives a proper rotation.
    _, Rm, _ = umeyama(src, src * np.array([1.0, 1.0, -1.0]))
    assert np.linalg.det(Rm) > 0
    # Without scale: a rigid motion.
    s1, R1, _ = umeyama(src, src @ R.T, with_scale=False)
    assert s1 == 1.0 and np.abs(R1 - R).max() < 1e-10


def test_bad_input():
    with pytest.raises(ValueError, match="src and dst"):
        umeyama(np.zeros((4, 3)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match=">= 3"):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="collinear"):
        umeyama(line, line)
