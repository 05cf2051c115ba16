"""A workaround for a deadlock of JAX's CPU backend on small machines; imported by dass_mjx.env.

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

import warnings

_applied = False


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
        warnings.warn(f"dass_mjx: could not route CPU Cholesky around jaxlib's LAPACK thread pool ({err}); "
                      "on small CPUs batched MJX rollouts may hang", RuntimeWarning, stacklevel=2)
        return False
    _applied = True
    return True


use_sequential_cholesky_on_cpu()
