"""Entry points: python -m experiments.<name>. Each parses its command line with parse_cli."""

from dass_mjx import quiet

quiet.install()  # no "Failed to import warp" from mujoco.mjx, no MUJOCO_LOG.TXT from MuJoCo C


def parse_cli(args_type, default=None):
    """The command line parsed into args_type (tyro: the dataclass's fields are the flags; default:
    an instance whose values are the flags' defaults), with JAX's CPU settings applied
    (dass_mjx.xla_cpu.configure: before the first computation) and the persistent compilation
    cache turned on first (dass_mjx.compile_cache)."""
    import tyro

    from dass_mjx import compile_cache, xla_cpu

    xla_cpu.configure()
    compile_cache.enable()
    return tyro.cli(args_type, default=default)
