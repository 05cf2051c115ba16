"""dass-mjx: PPO + DASS design of Cassie locomotion skills on MuJoCo MJX."""

import os

# XLA's multi-threaded Eigen on CPU can deadlock MJX programs on small machines (seen here on 2
# cores, all threads idle); it only concerns the CPU backend. Set before JAX starts its backends.
if "--xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()
