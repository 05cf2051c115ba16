"""A workaround for a deadlock of JAX's CPU backend on small machines; imported by dass_mjx.env.

MJX factorizes its mass matrix and Newton Hessian with jax.scipy.linalg.cho_factor. On CPU, a
batched Cholesky (one per env, under vmap) lowers to LAPACK potrf through jaxlib's FFI, which
splits the batch over XLA's intra-op thread pool (jax::ParallelBatchMap) and blocks the calling
pool thread until the pieces finish. When every pool thread is inside such a call, nothing is left
to run the pieces and the process hangs with all threads idle (gdb: every tf_XLAEigen thread waits
in ParallelBatchMap's BlockingCounter). Seen here on 2 cores with jaxlib 0.10.2 in evaluation,
DASS compression and benchmarks; --xla_cpu_multi_thread_eigen=false makes it rarer, not gone.

The fix routes CPU Cholesky through numpy's LAPACK in a host callback: the same factorization
(potrf), run on the calling thread, with no thread pool to wedge. XLA's own HLO Cholesky would
also avoid LAPACK but ran MJX about 70x slower here. GPUs are untouched (cuSOLVER).
"""

from __future__ import annotations

import warnings

import numpy as np

_applied = False


def _host_cholesky(x: np.ndarray) -> np.ndarray:
    """Lower Cholesky factors of a batch of matrices; NaN for a matrix that is not positive
    definite (as JAX's own CPU lowering returns)."""
    x = np.asarray(x)
    try:
        return np.linalg.cholesky(x)
    except np.linalg.LinAlgError:
        flat = x.reshape((-1,) + x.shape[-2:])
        out = np.full_like(flat, np.nan)
        for i, m in enumerate(flat):
            try:
                out[i] = np.linalg.cholesky(m)
            except np.linalg.LinAlgError:
                pass
        return out.reshape(x.shape)


def _callback_cholesky(x):
    import jax

    return jax.pure_callback(_host_cholesky, jax.ShapeDtypeStruct(x.shape, x.dtype), x,
                             vmap_method="broadcast_all")


def use_host_cholesky_on_cpu() -> bool:
    """Register the host-callback lowering of cholesky for the CPU platform; True if registered."""
    global _applied
    if _applied:
        return True
    try:  # private JAX API: if it moves, keep JAX's default (and its deadlock risk) with a warning
        from jax._src.interpreters import mlir
        from jax._src.lax import linalg

        mlir.register_lowering(linalg.cholesky_p, mlir.lower_fun(_callback_cholesky, multiple_results=False),
                               platform="cpu")
    except (ImportError, AttributeError) as err:
        warnings.warn(f"dass_mjx: could not route CPU Cholesky around jaxlib's LAPACK thread pool ({err}); "
                      "on small CPUs batched MJX rollouts may hang", RuntimeWarning, stacklevel=2)
        return False
    _applied = True
    return True


use_host_cholesky_on_cpu()
