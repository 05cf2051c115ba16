"""The tracking experts and the scales they are trained at, shared by the expert-training CLI
(experiments.train_expert) and the benchmarks that time it (benchmarks.compile_once, time_to_walk).

    from dass_mjx.presets import experts
    cfg = experts.preset_config("forward", "gpu", seed=1)   # a train.TrainConfig

EXPERTS: each expert is the paper's, a reference gait and the speed range it tracks (its env
config). PRESETS: the scale; `cpu-smoke` finishes in minutes on a laptop CPU, `gpu` is the
H100/H200 run.
"""

from __future__ import annotations

import dataclasses

from dass_mjx import env as env_lib
from dass_mjx import ppo, train
from dass_mjx.presets import GPU_PPO, SMOKE_PPO, preset_of

EXPERTS = {
    "in_place": env_lib.EnvConfig(gaits=("in_place",)),
    "forward": env_lib.EnvConfig(gaits=("forward",)),
    # Tracking alone left the backward expert stepping almost in place (-0.045 m/s for -0.245):
    # its pelvis-position term fades once the robot lags its reference by a metre, so a speed
    # term keeps pulling it backward.
    "backward": env_lib.EnvConfig(gaits=("backward",), reward=(("tracking", 0.75), ("speed", 0.25))),
    "fast": env_lib.EnvConfig(gaits=("fast",)),
}

PRESETS = {
    "cpu-smoke": dict(
        ppo=SMOKE_PPO,
        iterations=6,
        checkpoint_every=3,
        eval_every=3,
        eval_envs=8,
    ),
    "gpu": dict(
        ppo=GPU_PPO,
        iterations=1000,
        checkpoint_every=20,
        eval_every=100,
        eval_envs=256,
    ),
    # Half the envs, the same minibatch size: about as much progress per iteration at half its cost.
    "gpu-small": dict(
        ppo=ppo.PPOConfig(num_envs=4096, unroll_length=20, num_minibatches=8, update_epochs=4),
        iterations=1000,
        checkpoint_every=20,
        eval_every=100,
        eval_envs=256,
    ),
}


def preset_config(expert: str, preset: str, **overrides) -> train.TrainConfig:
    """The training config of EXPERT at scale PRESET, with overrides of TrainConfig's fields; an
    unknown name raises ConfigError naming the valid ones."""
    env = preset_of(expert, EXPERTS, "unknown expert")
    scale = preset_of(preset, PRESETS, "unknown preset")
    return dataclasses.replace(train.TrainConfig(env=env, **scale), **overrides)
