"""Shared test setup: MJX compiles dominate CPU test time, so compiled programs are cached on disk
and reused across tests (and across CI runs of the same clone), and are compiled with LLVM's
optimization level 0: the tests run small batches for a few steps, so compile time dwarfs run
time, and level 0 cuts their compiles by about 30 % (an env-step test: 140 s -> 100 s cold).
Same HLO; XLA_FLAGS enter the cache key, so these programs never mix with optimized ones.
Subprocesses (the benchmark smoke runs, the multi-device test) inherit the flag. Set before JAX
starts its backends.

The CPU settings every entry point applies (dass_mjx.xla_cpu.configure: XLA's multi-threaded
Eigen off, the sequential CPU Cholesky lowering) are applied here too, before any test runs: on a
small CPU, MJX programs can hang without them. A test's own subprocess that runs MJX calls
configure() itself (the XLA flags it inherits, the lowering it does not)."""

import os

# MuJoCo picks its OpenGL backend at its first import, whichever test file imports it first: EGL
# for all (as experiments.render sets it), never GLFW, which needs an X display.
os.environ.setdefault("MUJOCO_GL", "egl")

from dass_mjx import xla_cpu  # imports no JAX: the flags below are set before JAX starts its backends

xla_cpu.set_default_xla_flag("xla_backend_optimization_level", "0")
xla_cpu.configure()

from dass_mjx import quiet  # noqa: E402

quiet.install()  # MuJoCo C's warnings to the log, not into MUJOCO_LOG.TXT in the working tree

import jax  # noqa: E402

jax.config.update(
    "jax_compilation_cache_dir", os.environ.get("DASS_MJX_JAX_CACHE", "/tmp/dass-mjx-jax-cache")
)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


import pytest  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def _fresh_jit_caches_per_file():
    """Each test file starts without the compiled programs of the files before it in this worker
    (they stay in the persistent cache): a worker's memory stays that of one file's programs."""
    yield
    jax.clear_caches()
