"""Train a tracking expert with PPO: python -m experiments.train_expert --expert forward --preset gpu

Presets name the scale: `cpu-smoke` finishes in minutes on a laptop CPU, `gpu` is the H100/H200 run
(`paper`: the same with the paper's learning rates).
Each expert is the paper's: a reference gait and the speed range it tracks (dass_mjx.presets.experts).
Every field of the training config is a flag, its default the expert's at that preset (`--expert X
--preset Y --help` lists them):

    python -m experiments.train_expert --expert forward --preset gpu --ppo.actor-lr 6e-4 \
        --env.reward tracking 0.75 speed 0.25 --iterations 500
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated

import tyro

from dass_mjx import cli_checks, distributed, ppo, train
from dass_mjx.presets.experts import EXPERTS, PRESETS, preset_config

# The names --expert and --preset accept (tyro lists them in --help).
Expert = tyro.extras.literal_type_from_choices(EXPERTS)
Preset = tyro.extras.literal_type_from_choices(PRESETS)


@dataclasses.dataclass(kw_only=True)
class Args:
    """Train a tracking expert with PPO."""

    expert: Expert = "forward"  # the expert: its gaits, speeds and reward (dass_mjx.presets.experts)
    preset: Preset = "cpu-smoke"  # the scale: envs, networks, iterations, evaluations
    out: Path | None = None  # run directory; default runs/<expert>-<preset>
    resume: bool = False  # continue the run in --out from its last checkpoint
    portable_checkpoints: bool = False  # same as --no-checkpoint-env-state (small, carriable; inexact resume)
    # Also write the policy here (.npz, with its provenance) at each checkpoint.
    policy_out: Path | None = None
    init_policy: Path | None = None  # start the actor and normalizer from this policy file (fresh critic)
    # A run over several processes (hosts; README "Several hosts"): the same command in each, with these
    # or the environment variables JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID.
    coordinator_address: str | None = None  # host:port of process 0
    num_processes: int | None = None  # processes in the run
    process_id: int | None = None  # this process's, 0 to num_processes - 1
    # The training config, its fields flags without a prefix (--iterations, --ppo.actor-lr, --env.reward).
    config: Annotated[train.TrainConfig, tyro.conf.arg(name="")]


def preset_args(argv: Sequence[str]) -> Args:
    """The defaults of the command line argv: the config of its --expert at its --preset (forward,
    cpu-smoke where it names none), which its other flags change (tyro.cli(Args, default=...))."""
    names = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    names.add_argument("--expert", default=Args.expert)
    names.add_argument("--preset", default=Args.preset)
    named, _ = names.parse_known_args(argv)
    cli_checks.require_preset("--expert", named.expert, EXPERTS)
    cli_checks.require_preset("--preset", named.preset, PRESETS)
    return Args(expert=named.expert, preset=named.preset, config=preset_config(named.expert, named.preset))


def main(args: Args) -> dict:
    # A run over several processes starts here, before anything uses JAX's devices.
    distributed.initialize(args.coordinator_address, args.num_processes, args.process_id)
    cfg = args.config
    if args.portable_checkpoints:
        cfg = dataclasses.replace(cfg, checkpoint_env_state=False)
    cfg.validate()  # a bad value is named here, before any file is read or anything compiles
    out = args.out or Path("runs") / f"{args.expert}-{args.preset}"
    command = " ".join(["python -m experiments.train_expert", *sys.argv[1:]])

    def write_policy(ts, history):
        from dass_mjx import provenance

        provenance.save_trained_policy(
            args.policy_out,
            ts.policy(cfg.ppo.actor_hidden),
            cfg,
            history,
            command=command,
            extra={"init_policy": lineage} if lineage else None,
        )

    init, lineage = None, None
    if args.init_policy is not None:
        from dass_mjx import networks

        init, header = networks.load_policy(args.init_policy)
        meta = header.get("metadata", {})
        lineage = {
            "file": str(args.init_policy),
            "checksum": header["checksum"],
            "command": meta.get("command"),
            "device": meta.get("device"),
            "iterations": meta.get("iterations"),
            "env_steps": meta.get("env_steps"),
            "init_policy": meta.get("init_policy"),
        }
        if tuple(header["hidden"]) != tuple(cfg.ppo.actor_hidden):
            raise ppo.ConfigError(
                f"--init-policy {args.init_policy} has hidden sizes {header['hidden']}, the config's "
                f"actor (--ppo.actor-hidden) {cfg.ppo.actor_hidden}"
            )
    ts, history = train.train(
        cfg,
        out,
        resume=args.resume,
        on_checkpoint=write_policy if args.policy_out else None,
        init_policy=init,
    )
    summary = {
        "expert": args.expert,
        "preset": args.preset,
        "iterations": int(ts.iteration),
        "env_steps": int(ts.iteration) * cfg.ppo.batch_size,
        "final": history[-1] if history else None,
    }
    print(json.dumps(summary, indent=1, default=str))
    return summary


if __name__ == "__main__":
    from experiments import parse_cli

    main(parse_cli(Args, default=preset_args(sys.argv[1:])))
