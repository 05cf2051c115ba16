"""The CPU Cholesky workaround (dass_mjx.xla_cpu): a batched factorization becomes a loop of
unbatched LAPACK calls (no batched potrf for jaxlib's thread pool to wedge, no host callback to
keep it out of the compilation cache), with the same factors, NaN for a matrix that is not
positive definite, under vmap and jit as MJX uses it."""

import re

import jax
import jax.numpy as jp
import numpy as np

from dass_mjx import env  # noqa: F401  (importing the env installs the workaround)
from dass_mjx import xla_cpu


def _spd(n=6, batch=5, seed=0):
    a = np.random.default_rng(seed).normal(size=(batch, n, n)).astype(np.float32)
    return a @ a.transpose(0, 2, 1) + n * np.eye(n, dtype=np.float32)


_factor = jax.jit(jax.vmap(lambda x: jax.scipy.linalg.cho_factor(x, lower=True)[0]))


def test_batched_cho_factor_on_cpu_is_a_loop_of_unbatched_lapack_calls():
    assert xla_cpu.use_sequential_cholesky_on_cpu()
    m = _spd()
    text = _factor.lower(m).as_text()
    potrf = [line for line in text.splitlines() if "potrf" in line and "custom_call" in line]
    assert potrf and all(re.search(r"tensor<6x6xf32>", line) and "5x6x6" not in line for line in potrf), potrf
    assert "callback" not in text  # a host callback would keep the program out of the persistent cache
    np.testing.assert_allclose(np.tril(np.asarray(_factor(m))), np.linalg.cholesky(m), rtol=1e-5, atol=1e-5)
    x = jax.jit(jax.vmap(lambda a, b: jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(a), b)))(
        m, jp.ones((5, 6)))
    np.testing.assert_allclose(np.einsum("bij,bj->bi", m, np.asarray(x)), 1.0, rtol=1e-4)


def test_not_positive_definite_gives_nan_only_for_that_matrix():
    m = _spd(batch=3)
    m[1] = -m[1]
    out = np.tril(np.asarray(_factor(m)))
    lower = np.tril_indices(6)
    assert np.isnan(out[1][lower]).all() and np.isfinite(out[[0, 2]]).all()
    np.testing.assert_allclose(out[0], np.linalg.cholesky(m[0]), rtol=1e-5, atol=1e-5)


def test_unbatched_and_nested_batches_match_numpy():
    m = _spd(batch=6).reshape(2, 3, 6, 6)
    nested = jax.jit(jax.vmap(jax.vmap(lambda x: jax.lax.linalg.cholesky(x))))(m)
    np.testing.assert_allclose(np.asarray(nested), np.linalg.cholesky(m), rtol=1e-5, atol=1e-5)
    single = jax.jit(jax.lax.linalg.cholesky)(m[0, 0])
    np.testing.assert_allclose(np.asarray(single), np.linalg.cholesky(m[0, 0]), rtol=1e-5, atol=1e-5)
