"""Training over several processes (hosts) with jax.distributed: one run, its envs sharded over
every process's devices, the parameters replicated.

Each process runs the same command with the coordinator's address (process 0's host and a free
port), the number of processes and its own id, as flags or environment variables:

    JAX_COORDINATOR_ADDRESS=host0:1234 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=0  (on host0)
    JAX_COORDINATOR_ADDRESS=host0:1234 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=1  (on host1)

After initialize, jax.devices() lists every process's devices (jax.local_devices() this one's).
Process 0 writes the run directory's files (config, metrics, TensorBoard, policy files); every
process takes part in the orbax checkpoints, which must be on a folder all of them see.
"""

from __future__ import annotations

import os

import numpy as np

ADDRESS_ENV = "JAX_COORDINATOR_ADDRESS"  # read by jax.distributed itself too
PROCESSES_ENV = "JAX_NUM_PROCESSES"
PROCESS_ID_ENV = "JAX_PROCESS_ID"


def initialize(
    coordinator_address: str | None = None, num_processes: int | None = None, process_id: int | None = None
) -> bool:
    """Join a run of several processes if one is asked for (the arguments, else the environment
    variables above); returns whether it was. Call it before anything else uses JAX's devices.
    Asking for part of it (an address without the number of processes, say) is a ValueError
    naming what is missing."""
    address = coordinator_address or os.environ.get(ADDRESS_ENV) or None
    count = num_processes if num_processes is not None else _int_env(PROCESSES_ENV)
    pid = process_id if process_id is not None else _int_env(PROCESS_ID_ENV)
    if address is None and count is None and pid is None:
        return False
    missing = [
        name
        for name, v in ((ADDRESS_ENV, address), (PROCESSES_ENV, count), (PROCESS_ID_ENV, pid))
        if v is None
    ]
    if missing:
        raise ValueError(
            f"a run over several processes needs {', '.join(missing)} too (or the matching flags)"
        )
    import jax

    if jax.distributed.is_initialized():
        return True
    # Cross-process collectives on CPU (the tests; a GPU run uses NCCL): set before the backends start.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(address, num_processes=count, process_id=pid)
    _place_mjx_on_local_devices()
    # The first collective sets up the processes' CPU communicator, waiting only 30 s for the
    # others; here they have just met, later (at the first checkpoint) one may be a minute behind.
    barrier("dass_mjx.distributed.initialize")
    return True


def _place_mjx_on_local_devices():
    """MJX puts models and data on jax.devices()[0] unless told a device: after initialize that is
    process 0's device, which no other process can use (their models would hold no data). Here the
    default becomes this process's first device."""
    import functools

    import jax
    from mujoco import mjx

    for name in ("put_model", "make_data"):
        original = getattr(mjx, name)

        @functools.wraps(original)
        def local(m, device=None, *args, _original=original, **kwargs):
            return _original(m, device or jax.local_devices()[0], *args, **kwargs)

        setattr(mjx, name, local)


def is_main() -> bool:
    """Whether this process writes the run's files: process 0 (the only one, in a run of one)."""
    import jax

    return jax.process_index() == 0


def agree(flag: bool) -> bool:
    """Process 0's flag, in every process: decisions that depend on a process's own clock (a time
    budget) are taken once, so that all of them stop at the same iteration."""
    import jax

    if jax.process_count() == 1:
        return bool(flag)
    from jax.experimental import multihost_utils

    return bool(multihost_utils.broadcast_one_to_all(np.bool_(flag)))


def barrier(name: str):
    """Wait until every process gets here (no-op in a run of one)."""
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def _int_env(name: str) -> int | None:
    value = os.environ.get(name, "").strip()
    if not value:
        return None
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"{name} must be an integer, got {value!r}") from None
