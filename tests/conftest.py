"""Test configuration: float64 available, strict promotion, both float dtypes exercised.

``jax_enable_x64`` makes float64 *available*; each test chooses its dtype through the ``dtype``
fixture, so float32 code paths run under the same strict settings.
"""

import zlib

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")

#: Per-dtype tolerances for quantities of order one computed in a few dozen operations.
TOL = {np.dtype("float64"): 1e-9, np.dtype("float32"): 2e-4}


@pytest.fixture(params=[np.float64, np.float32], ids=["f64", "f32"])
def dtype(request):
    return np.dtype(request.param)


@pytest.fixture
def tol(dtype):
    return TOL[dtype]


@pytest.fixture
def rng(request):
    """A generator seeded by the test's name: reproducible, different per test."""
    seed = zlib.crc32(request.node.nodeid.encode())
    return np.random.default_rng(seed)
