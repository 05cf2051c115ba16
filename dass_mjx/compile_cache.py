"""JAX's persistent compilation cache, on by default in every entry point.

A cold start of the gpu preset spends minutes compiling the MJX programs; with the cache, a later
process loads them in seconds. The folder is per user ($XDG_CACHE_HOME/dass-mjx/jax, else
~/.cache/dass-mjx/jax); DASS_MJX_CACHE_DIR or JAX_COMPILATION_CACHE_DIR picks another one, and
DASS_MJX_NO_COMPILE_CACHE=1 turns it off (for timing a cold compile, say). A cache folder the
caller configured already (the tests, a benchmark's own) is kept.

Programs are traced one at a time: in the caller's thread, or (train's evaluation program, where
compiles overlap) in a background thread while the caller runs compiled programs only. JAX names
the functions inside a program by what its tracing caches hold at that moment, so a program traced
while another thread traces gets other text in every run and is never found in the cache
(measured: experiments.main took as long warm as cold until its background work was split so).
"""

from __future__ import annotations

import os
from pathlib import Path

DIR_ENV = "DASS_MJX_CACHE_DIR"
OFF_ENV = "DASS_MJX_NO_COMPILE_CACHE"


def default_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "dass-mjx" / "jax"


def enable() -> str | None:
    """Turn the cache on (before the first compile); returns its folder, or None when switched off."""
    import jax

    if os.environ.get(OFF_ENV, "") not in ("", "0"):
        return None
    folder = jax.config.jax_compilation_cache_dir or os.environ.get(DIR_ENV) or str(default_dir())
    jax.config.update("jax_compilation_cache_dir", folder)
    # Cache every program that took a second to compile, however small its executable.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder
