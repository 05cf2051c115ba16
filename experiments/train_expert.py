"""Train a tracking expert with PPO: python -m experiments.train_expert --expert forward --preset gpu

Presets name the scale: `cpu-smoke` finishes in minutes on a laptop CPU, `gpu` is the H100/H200 run.
Each expert is the paper's: a reference gait and the speed range it tracks (dass_mjx.presets.experts).
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

from dass_mjx import distributed, ppo, train
from dass_mjx.presets.experts import EXPERTS, PRESETS, preset_config  # noqa: F401  (the experts and their scales)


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
    portable_checkpoints: bool = (
        False  # leave the env state out of checkpoints (small, carriable; inexact resume)
    )
    policy_out: Path | None = (
        None  # also write the policy here (.npz, with its provenance) at each checkpoint
    )
    init_policy: Path | None = None  # start the actor and normalizer from this policy file (fresh critic)
    # A run over several processes (hosts; README "Several hosts"): the same command in each, with these
    # or the environment variables JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID.
    coordinator_address: str | None = None  # host:port of process 0
    num_processes: int | None = None
    process_id: int | None = None


def main(args: Args) -> dict:
    # A run over several processes starts here, before anything uses JAX's devices.
    distributed.initialize(args.coordinator_address, args.num_processes, args.process_id)
    overrides = {
        k: v
        for k, v in (
            ("iterations", args.iterations),
            ("time_budget_s", args.time_budget_s),
            ("eval_every", args.eval_every),
        )
        if v is not None
    }
    cfg = preset_config(
        args.expert,
        args.preset,
        seed=args.seed,
        checkpoint_env_state=not args.portable_checkpoints,
        **overrides,
    )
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
                f"--init-policy {args.init_policy} has hidden sizes {header['hidden']}, the preset's "
                f"actor {cfg.ppo.actor_hidden}"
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

    main(parse_cli(Args))
