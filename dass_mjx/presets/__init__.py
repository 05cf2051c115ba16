"""Every named configuration of the commands in experiments/, one module per command:

    experts   the tracking experts and the scales they train at (experiments.train_expert, the
              benchmarks that time it): EXPERTS, PRESETS, preset_config
    compress  Table I (experiments.compress, experiments.main): Preset, PRESETS, its rows
    distill   the distillation of three experts into one policy (experiments.distill): Preset, PRESETS
    pipeline  the design process A to F (experiments.pipeline, iterate, stage_report, guide_gap):
              Preset, PRESETS, VARIANTS, check_preset

    from dass_mjx.presets import compress
    preset = preset_of("full", compress.PRESETS)

A run records its preset as dataclasses.asdict (a pipeline stage: the fields it reads, which it
compares to decide what is done), so a preset's fields and values are part of every saved run
made with it.
"""

from __future__ import annotations

from dass_mjx import ppo
from dass_mjx.errors import ConfigError

# The PPO learner at each scale, one for the experts' and the pipeline's presets alike.
SMOKE_PPO = ppo.PPOConfig(
    num_envs=16,
    unroll_length=8,
    num_minibatches=2,
    update_epochs=2,
    actor_hidden=(64, 64),
    critic_hidden=(64, 64),
)
GPU_PPO = ppo.PPOConfig(num_envs=8192, unroll_length=20, num_minibatches=16, update_epochs=4)


def preset_of(name: str, presets: dict, what: str = "--preset"):
    """presets[name]; any other name raises ConfigError naming WHAT and the valid choices."""
    if name not in presets:
        raise ConfigError(f"{what} {name!r}: expected one of {sorted(presets)}")
    return presets[name]
