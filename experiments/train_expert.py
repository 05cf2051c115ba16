"""Train a tracking expert with PPO: python -m experiments.train_expert --expert forward --preset gpu

Presets name the scale: `cpu-smoke` finishes in minutes on a laptop CPU, `gpu` is the H100/H200 run.
Each expert is the paper's: a reference gait and the speed range it tracks.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path


from dass_mjx import env as env_lib
from dass_mjx import ppo, train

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
    "cpu-smoke": dict(ppo=ppo.PPOConfig(num_envs=16, unroll_length=8, num_minibatches=2, update_epochs=2,
                                        actor_hidden=(64, 64), critic_hidden=(64, 64)),
                      iterations=6, checkpoint_every=3, eval_every=3, eval_envs=8),
    "gpu": dict(ppo=ppo.PPOConfig(num_envs=8192, unroll_length=20, num_minibatches=16, update_epochs=4),
                iterations=1000, checkpoint_every=20, eval_every=100, eval_envs=256),
    # Half the envs, the same minibatch size: about as much progress per iteration at half its cost.
    "gpu-small": dict(ppo=ppo.PPOConfig(num_envs=4096, unroll_length=20, num_minibatches=8, update_epochs=4),
                      iterations=1000, checkpoint_every=20, eval_every=100, eval_envs=256),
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
    eval_every: int | None = None
    portable_checkpoints: bool = False  # leave the env state out of checkpoints (small, carriable; inexact resume)
    policy_out: Path | None = None  # also write the policy here (.npz, with its provenance) at each checkpoint
    init_policy: Path | None = None  # start the actor and normalizer from this policy file (fresh critic)


def main(args: Args) -> dict:
    overrides = {k: v for k, v in (("iterations", args.iterations), ("time_budget_s", args.time_budget_s),
                                   ("eval_every", args.eval_every)) if v is not None}
    cfg = preset_config(args.expert, args.preset, seed=args.seed, checkpoint_env_state=not args.portable_checkpoints,
                        **overrides)
    out = args.out or Path("runs") / f"{args.expert}-{args.preset}"
    command = " ".join(["python -m experiments.train_expert", *sys.argv[1:]])

    def write_policy(ts, history):
        from dass_mjx import provenance

        provenance.save_trained_policy(args.policy_out, ts.policy(cfg.ppo.actor_hidden), cfg, history, command=command,
                                       extra={"init_policy": lineage} if lineage else None)

    init, lineage = None, None
    if args.init_policy is not None:
        from dass_mjx import networks

        init, header = networks.load_policy(args.init_policy)
        meta = header.get("metadata", {})
        lineage = {"file": str(args.init_policy), "checksum": header["checksum"], "command": meta.get("command"),
                   "device": meta.get("device"), "iterations": meta.get("iterations"),
                   "env_steps": meta.get("env_steps"), "init_policy": meta.get("init_policy")}
        if tuple(header["hidden"]) != tuple(cfg.ppo.actor_hidden):
            raise ppo.ConfigError(f"--init-policy {args.init_policy} has hidden sizes {header['hidden']}, the preset's "
                                  f"actor {cfg.ppo.actor_hidden}")
    ts, history = train.train(cfg, out, resume=args.resume, on_checkpoint=write_policy if args.policy_out else None,
                              init_policy=init)
    summary = {"expert": args.expert, "preset": args.preset, "iterations": int(ts.iteration),
               "env_steps": int(ts.iteration) * cfg.ppo.batch_size, "final": history[-1] if history else None}
    print(json.dumps(summary, indent=1, default=str))
    return summary


if __name__ == "__main__":
    from experiments import parse_cli

    main(parse_cli(Args))
