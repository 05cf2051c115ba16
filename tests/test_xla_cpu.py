"""The CPU workarounds (dass_mjx.xla_cpu.configure, which conftest calls as every entry point
does): a batched Cholesky factorization becomes a loop of unbatched LAPACK calls (no batched potrf
for jaxlib's thread pool to wedge, no host callback to keep it out of the compilation cache), with
the same factors, NaN for a matrix that is not positive definite, under vmap and jit as MJX uses
it; XLA's multi-threaded Eigen is off unless the caller's XLA_FLAGS say otherwise; and importing
dass_mjx applies neither (no environment variable changes, no lowering)."""

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np
import pytest

from dass_mjx import xla_cpu

REPO = Path(__file__).resolve().parent.parent


def _spd(n=6, batch=5, seed=0):
    a = np.random.default_rng(seed).normal(size=(batch, n, n)).astype(np.float32)
    return a @ a.transpose(0, 2, 1) + n * np.eye(n, dtype=np.float32)


_factor = jax.jit(jax.vmap(lambda x: jax.scipy.linalg.cho_factor(x, lower=True)[0]))


def test_batched_cho_factor_on_cpu_is_a_loop_of_unbatched_lapack_calls():
    assert xla_cpu.configure()  # conftest's call already applied it; a second call keeps it
    assert "--xla_cpu_multi_thread_eigen" in os.environ["XLA_FLAGS"]
    m = _spd()
    text = _factor.lower(m).as_text()
    potrf = [line for line in text.splitlines() if "potrf" in line and "custom_call" in line]
    assert potrf and all(re.search(r"tensor<6x6xf32>", line) and "5x6x6" not in line for line in potrf), potrf
    assert "callback" not in text  # a host callback would keep the program out of the persistent cache
    np.testing.assert_allclose(np.tril(np.asarray(_factor(m))), np.linalg.cholesky(m), rtol=1e-5, atol=1e-5)
    x = jax.jit(jax.vmap(lambda a, b: jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(a), b)))(
        m, jp.ones((5, 6))
    )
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


IMPORT_CHANGES_NOTHING = textwrap.dedent("""
    import os, sys
    # Third-party imports change the environment themselves: JAX sets TF_CPP_MIN_LOG_LEVEL and
    # TPU_SKIP_MDS_QUERY, MuJoCo sets PYOPENGL_PLATFORM from MUJOCO_GL. Taken as given: imported first.
    import jax, mujoco, flax, optax
    from mujoco import mjx
    from brax.training.acme import running_statistics
    before = dict(os.environ)
    import dass_mjx, dass_mjx.env, dass_mjx.train
    assert dict(os.environ) == before, {k: v for k, v in os.environ.items() if before.get(k) != v}
    from jax._src import xla_bridge
    assert not xla_bridge.backends_are_initialized()
    from jax._src.interpreters import mlir
    from jax._src.lax import linalg
    lowering = mlir._platform_specific_lowerings["cpu"][linalg.cholesky_p].rule
    from dass_mjx import xla_cpu
    assert not xla_cpu._applied
    assert xla_cpu.configure()
    assert mlir._platform_specific_lowerings["cpu"][linalg.cholesky_p].rule is not lowering
    assert "--xla_cpu_multi_thread_eigen=false" in os.environ["XLA_FLAGS"], os.environ["XLA_FLAGS"]
    assert not xla_bridge.backends_are_initialized()  # configure() starts no backend
    print("OK")
""")


def test_importing_dass_mjx_changes_nothing_and_configure_applies_both_settings():
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    done = subprocess.run(
        [sys.executable, "-c", IMPORT_CHANGES_NOTHING],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0 and "OK" in done.stdout, done.stderr[-3000:]


def test_configure_keeps_the_callers_flag_and_warns_after_the_backends_started(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=true")
    xla_cpu.configure()  # the caller's choice stands
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_multi_thread_eigen=true"
    jax.devices()  # the backends are up (as in every test): a flag not set yet comes too late
    monkeypatch.setenv("XLA_FLAGS", "")
    with pytest.warns(RuntimeWarning, match="after JAX started its backends"):
        assert xla_cpu.configure()
    assert os.environ["XLA_FLAGS"] == ""
