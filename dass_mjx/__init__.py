"""dass-mjx: PPO + DASS design of Cassie locomotion skills on MuJoCo MJX.

Importing the package (or any module of it) changes no environment variable and no JAX setting.
Entry points call dass_mjx.xla_cpu.configure() before their first JAX computation: it sets the
CPU XLA flag defaults and the CPU Cholesky lowering that keep MJX programs from deadlocking on
small machines (see there).
"""

from dass_mjx.xla_cpu import set_default_xla_flag  # noqa: F401  (standard library only; changes nothing)
