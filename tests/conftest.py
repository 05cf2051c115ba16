"""Shared test setup: MJX compiles dominate CPU test time, so compiled programs are cached on disk
and reused across tests (and across CI runs of the same clone)."""

import os

import jax

jax.config.update("jax_compilation_cache_dir", os.environ.get("DASS_MJX_JAX_CACHE", "/tmp/dass-mjx-jax-cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
