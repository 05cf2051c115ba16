"""dass-mjx: PPO + DASS design of Cassie locomotion skills on MuJoCo MJX."""

import os


def set_default_xla_flag(option: str, value: str) -> None:
    """Add --option=value to XLA_FLAGS unless the caller's XLA_FLAGS already set the option. XLA
    reads the flags when JAX starts its backends, so this must run before that."""
    flags = os.environ.get("XLA_FLAGS", "")
    if f"--{option}" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --{option}={value}".strip()


# XLA's multi-threaded Eigen on CPU can deadlock MJX programs on small machines (seen here on 2
# cores, all threads idle); it only concerns the CPU backend.
set_default_xla_flag("xla_cpu_multi_thread_eigen", "false")
