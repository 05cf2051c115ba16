"""Entry points: python -m experiments.<name>. Each parses its command line with parse_cli."""

from dass_mjx import quiet

quiet.install()  # no "Failed to import warp" from mujoco.mjx, no MUJOCO_LOG.TXT from MuJoCo C


def setup_jax() -> None:
    """Before the first computation: JAX's CPU settings (dass_mjx.xla_cpu.configure) and the
    persistent compilation cache (dass_mjx.compile_cache), so a rerun does not compile the MJX
    programs again. parse_cli calls it; so does an entry point's main, which tests call directly."""
    from dass_mjx import compile_cache, xla_cpu

    xla_cpu.configure()
    compile_cache.enable()


def parse_cli(args_type, default=None):
    """The command line parsed into args_type (tyro: the dataclass's fields are the flags; default:
    an instance whose values are the flags' defaults), after setup_jax."""
    import tyro

    setup_jax()
    return tyro.cli(args_type, default=default)
