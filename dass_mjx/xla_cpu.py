"""JAX's CPU settings for MJX, applied by one explicit call at the start of every entry point:

    from dass_mjx import xla_cpu
    xla_cpu.configure()   # before the first JAX computation (experiments.parse_cli, benchmarks, tests)

Importing dass_mjx changes nothing: no environment variable, no JAX lowering. configure() does two
things, both workarounds for deadlocks of JAX's CPU backend on small machines (seen here on 2
cores: block_until_ready never returns, every thread idle); GPU kernels use neither.

  * XLA_FLAGS gets --xla_cpu_multi_thread_eigen=false, unless the caller's XLA_FLAGS set the
    option already. XLA reads its flags when JAX starts its backends, so this only takes effect
    before that (configure() warns when it comes too late); subprocesses inherit it.
  * batched CPU Cholesky is lowered without LAPACK's thread pool (use_sequential_cholesky_on_cpu):

MJX factorizes its mass matrix and Newton Hessian with jax.scipy.linalg.cho_factor. On CPU, a
batched Cholesky (one per env, under vmap) lowers to LAPACK potrf through jaxlib's FFI, which
splits the batch over XLA's intra-op thread pool (jax::ParallelBatchMap) and blocks the calling
pool thread until the pieces finish. When every pool thread is inside such a call, nothing is left
to run the pieces and the process hangs with all threads idle (gdb: every tf_XLAEigen thread waits
in ParallelBatchMap's BlockingCounter). Seen here on 2 cores with jaxlib 0.10.2 in evaluation,
DASS compression and benchmarks; --xla_cpu_multi_thread_eigen=false makes it rarer, not gone.

The fix lowers a batched CPU Cholesky as a loop over its matrices (lax.map), each an unbatched
LAPACK potrf: jaxlib runs a batch of one inline on the calling thread (ParallelBatchMap starts no
tasks when the batch is within one task's share), so no pool thread waits on another. It stays a
plain XLA program, so the persistent compilation cache keeps it (an earlier version of this fix
called numpy through a host callback, which JAX never caches: every MJX program compiled anew).
XLA's own HLO Cholesky would also avoid LAPACK but ran MJX about 70x slower here. A public report
finds the parallel path compiled out of open-source jaxlib from 0.11.1; the fix is harmless there.
GPUs are untouched (cuSOLVER).
"""

from __future__ import annotations

import os
import sys
import warnings

_applied = False
# Turned off on CPU by configure(): XLA's multi-threaded Eigen can deadlock MJX programs on small
# machines (all threads idle); it only concerns the CPU backend.
CPU_FLAGS = (("xla_cpu_multi_thread_eigen", "false"),)


def set_default_xla_flag(option: str, value: str) -> None:
    """Add --option=value to XLA_FLAGS unless the caller's XLA_FLAGS already set the option. XLA
    reads the flags when JAX starts its backends, so this must run before that."""
    flags = os.environ.get("XLA_FLAGS", "")
    if f"--{option}" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --{option}={value}".strip()


def backends_started() -> bool:
    """Whether JAX has started its backends (after which XLA_FLAGS no longer take effect)."""
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # private JAX API; assume the worst
        return True


def configure() -> bool:
    """The CPU settings above (a second call changes nothing): the XLA flag defaults if JAX's
    backends have not started (else a RuntimeWarning, for a flag not set already), and the
    sequential CPU Cholesky lowering. Starts no backend. True if the lowering is in place."""
    missing = [(o, v) for o, v in CPU_FLAGS if f"--{o}" not in os.environ.get("XLA_FLAGS", "")]
    if missing and backends_started():
        warnings.warn(
            f"dass_mjx.xla_cpu.configure() after JAX started its backends: XLA flags "
            f"{[f'--{o}={v}' for o, v in missing]} cannot take effect in this process; call it "
            "before the first JAX computation",
            RuntimeWarning,
            stacklevel=2,
        )
    else:
        for option, value in missing:
            set_default_xla_flag(option, value)
    return use_sequential_cholesky_on_cpu()


def _one_at_a_time(x):
    """Lower Cholesky factors of a batch, one matrix per LAPACK call (NaN where one is not
    positive definite, as JAX's CPU lowering returns)."""
    import jax
    from jax._src.lax import linalg

    flat = x.reshape((-1,) + x.shape[-2:])
    return jax.lax.map(linalg.cholesky_p.bind, flat).reshape(x.shape)


def use_sequential_cholesky_on_cpu() -> bool:
    """Register the one-matrix-at-a-time lowering of batched cholesky for the CPU platform
    (unbatched calls keep JAX's own LAPACK lowering); True if registered."""
    global _applied
    if _applied:
        return True
    try:  # private JAX API: if it moves, keep JAX's default (and its deadlock risk) with a warning
        from jax._src.interpreters import mlir
        from jax._src.lax import linalg

        lapack = mlir._platform_specific_lowerings["cpu"][linalg.cholesky_p].rule
        sequential = mlir.lower_fun(_one_at_a_time, multiple_results=False)

        def lowering(ctx, operand):
            batched = len(ctx.avals_in[0].shape) > 2
            return sequential(ctx, operand) if batched else lapack(ctx, operand)

        mlir.register_lowering(linalg.cholesky_p, lowering, platform="cpu")
    except (ImportError, AttributeError, KeyError) as err:
        warnings.warn(
            f"dass_mjx: could not route CPU Cholesky around jaxlib's LAPACK thread pool ({err}); "
            "on small CPUs batched MJX rollouts may hang",
            RuntimeWarning,
            stacklevel=2,
        )
        return False
    _applied = True
    return True
