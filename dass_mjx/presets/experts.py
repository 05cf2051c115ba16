"""The tracking experts and the scales they are trained at, shared by the expert-training CLI
(experiments.train_expert) and the benchmarks that time it (benchmarks.compile_once, time_to_walk).

    from dass_mjx.presets import experts
    cfg = experts.preset_config("forward", "gpu", seed=1)   # a train.TrainConfig

EXPERTS: each expert is the paper's, a reference gait and the speed range it tracks (its env
config). PRESETS: the scale (and, as `physics`, EnvConfig fields of the training physics);
`cpu-smoke` finishes in minutes on a laptop CPU, `gpu` is the H100/H200 run, `paper` the same run
with the paper's learning rates and the model file's physics.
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

# The gpu presets' training physics: Newton 2 instead of the model file's 4, 1.36x env steps/s at
# 8192 robots on an H100 (benchmarks/results/solver-settings-*.json). Forward experts trained with it
# (seeds 21-23) met the goal in 199-251 s and pass the sim-to-sim check in MuJoCo C at the model
# file's settings, 2 kHz, every capsule colliding (docs/results/sim2sim-newton2-seed*-check.json);
# the timestep study's loop closure stays within 5 mm. The shipped experts were trained at Newton 4.
GPU_PHYSICS = dict(solver_iterations=2)

PRESETS = {
    "cpu-smoke": dict(
        ppo=SMOKE_PPO,
        iterations=6,
        checkpoint_every=3,
        eval_every=3,
        eval_envs=8,
    ),
    # Actor lr 6e-4, not GPU_PPO's 2e-4 (which trained the shipped experts): of lr 2e-4 / 6e-4 x
    # speed weight 0 / 0.25 at gpu-small (seed 11, H100), only lr 6e-4 on the tracking reward had
    # stopped most falls by iteration 60; at 8192 envs it met the forward goal in 13.1 M env steps
    # (seeds 11 and 12) where lr 2e-4 needed 22.9-26.2 M (seeds 0-2):
    # benchmarks/results/time-to-walk-nvidia-h100-80gb-hbm3.json. Measured on the forward expert.
    "gpu": dict(
        ppo=dataclasses.replace(GPU_PPO, actor_lr=6e-4),
        physics=GPU_PHYSICS,
        iterations=1000,
        checkpoint_every=20,
        eval_every=100,
        eval_envs=256,
    ),
    # Half the envs, the same minibatch size: about as much progress per iteration at half its cost.
    "gpu-small": dict(
        ppo=ppo.PPOConfig(num_envs=4096, unroll_length=20, num_minibatches=8, update_epochs=4, actor_lr=6e-4),
        physics=GPU_PHYSICS,
        iterations=1000,
        checkpoint_every=20,
        eval_every=100,
        eval_envs=256,
    ),
    # The paper's PPO settings at the gpu batch and the model file's physics: actor lr 1e-4, critic
    # 1e-3 (the others, fixed log std -2, clip 0.2, gamma 0.99 and no entropy bonus, are every
    # preset's). Its minibatches of 512
    # from about 3000 samples per iteration do not carry over to 8192 robots; not timed here.
    "paper": dict(
        ppo=dataclasses.replace(GPU_PPO, actor_lr=1e-4, critic_lr=1e-3),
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
    scale = dict(preset_of(preset, PRESETS, "unknown preset"))
    env = dataclasses.replace(env, **scale.pop("physics", {}))
    return dataclasses.replace(train.TrainConfig(env=env, **scale), **overrides)
