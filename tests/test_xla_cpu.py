"""The CPU Cholesky workaround (dass_mjx.xla_cpu): no LAPACK FFI call left, same factors, NaN
for a matrix that is not positive definite, and it applies under vmap and jit as MJX uses it."""

import jax
import jax.numpy as jp
import numpy as np

from dass_mjx import env  # noqa: F401  (importing the env installs the workaround)
from dass_mjx import xla_cpu


def _spd(n=6, batch=5, seed=0):
    a = np.random.default_rng(seed).normal(size=(batch, n, n)).astype(np.float32)
    return a @ a.transpose(0, 2, 1) + n * np.eye(n, dtype=np.float32)


def test_batched_cho_factor_on_cpu_matches_numpy_without_lapack_ffi():
    assert xla_cpu.use_host_cholesky_on_cpu()
    m = _spd()
    factor = jax.jit(jax.vmap(lambda x: jax.scipy.linalg.cho_factor(x, lower=True)[0]))
    assert "potrf" not in factor.lower(m).as_text()  # the deadlock-prone thread-pool kernel is gone
    low = np.tril(np.asarray(factor(m)))
    np.testing.assert_allclose(low, np.linalg.cholesky(m), rtol=1e-5, atol=1e-5)
    x = jax.jit(jax.vmap(lambda a, b: jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(a), b)))(
        m, jp.ones((5, 6)))
    np.testing.assert_allclose(np.einsum("bij,bj->bi", m, np.asarray(x)), 1.0, rtol=1e-4)


def test_not_positive_definite_gives_nan_only_for_that_matrix():
    m = _spd(batch=3)
    m[1] = -m[1]
    out = xla_cpu._host_cholesky(m)
    assert np.isnan(out[1]).all() and np.isfinite(out[[0, 2]]).all()
    np.testing.assert_allclose(out[0], np.linalg.cholesky(m[0]), rtol=1e-6)
