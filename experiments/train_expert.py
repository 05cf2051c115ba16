"""Train a tracking expert with PPO: python -m experiments.train_expert --expert forward --preset gpu

Presets name the scale: `cpu-smoke` finishes in minutes on a laptop CPU, `gpu` is the H100/H200 run.
Each expert is the paper's: a reference gait and the speed range it tracks.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import tyro

from dass_mjx import env as env_lib
from dass_mjx import ppo, train

EXPERTS = {
    "in_place": env_lib.EnvConfig(gaits=("in_place",)),
    "forward": env_lib.EnvConfig(gaits=("forward",)),
    "backward": env_lib.EnvConfig(gaits=("backward",)),
    "fast": env_lib.EnvConfig(gaits=("fast",)),
}

PRESETS = {
    "cpu-smoke": dict(ppo=ppo.PPOConfig(num_envs=16, unroll_length=8, num_minibatches=2, update_epochs=2,
                                        actor_hidden=(64, 64), critic_hidden=(64, 64)),
                      iterations=6, checkpoint_every=3, eval_every=3, eval_envs=8),
    "gpu": dict(ppo=ppo.PPOConfig(num_envs=4096, unroll_length=20, num_minibatches=8, update_epochs=4),
                iterations=1000, checkpoint_every=50, eval_every=100, eval_envs=256),
}


def preset_config(expert: str, preset: str, **overrides) -> train.TrainConfig:
    if expert not in EXPERTS:
        raise ppo.ConfigError(f"unknown expert {expert!r}; expected one of {sorted(EXPERTS)}")
    if preset not in PRESETS:
        raise ppo.ConfigError(f"unknown preset {preset!r}; expected one of {sorted(PRESETS)}")
    return dataclasses.replace(train.TrainConfig(env=EXPERTS[expert], **PRESETS[preset]), **overrides)


@dataclasses.dataclass
class Args:
    expert: str = "forward"
    preset: str = "cpu-smoke"
    out: Path | None = None  # run directory; default runs/<expert>-<preset>
    resume: bool = False
    iterations: int | None = None
    seed: int = 0
    time_budget_s: float | None = None
    policy_out: Path | None = None  # also write the final policy here (.npz), with its provenance


def main(args: Args) -> dict:
    overrides = {k: v for k, v in (("iterations", args.iterations), ("time_budget_s", args.time_budget_s)) if v is not None}
    cfg = preset_config(args.expert, args.preset, seed=args.seed, **overrides)
    out = args.out or Path("runs") / f"{args.expert}-{args.preset}"
    ts, history = train.train(cfg, out, resume=args.resume)
    summary = {"expert": args.expert, "preset": args.preset, "iterations": int(ts.iteration),
               "env_steps": int(ts.iteration) * cfg.ppo.batch_size, "final": history[-1] if history else None}
    if args.policy_out:
        from dass_mjx import provenance

        provenance.save_trained_policy(args.policy_out, ts.policy(cfg.ppo.actor_hidden), cfg, history,
                                       command=" ".join(["python -m experiments.train_expert", *sys.argv[1:]]))
    print(json.dumps(summary, indent=1, default=str))
    return summary


if __name__ == "__main__":
    main(tyro.cli(Args))
