"""Sim-to-sim check of a deployed policy: python -m experiments.sim2sim --policy FILE [--deploy FILE.npz]

Runs the exported policy in native MuJoCo (dass_mjx.sim2sim: C bindings, numpy runtime, PD at
the sim rate, policy every 30 ms) and, unless --no-compare, the MJX evaluation of the same policy
from the same episode starts, and prints both summaries side by side as JSON.

    --policy FILE      the dass-mjx-policy file (PPO or supervised); exported on the fly
                       when --deploy is not given
    --deploy FILE      its deployment file (from python -m experiments.export)
    --model FILE       another MJCF of Cassie with the same joint, body and site names
    --sim-dt 0.0005    the paper's 2 kHz instead of the model file's timestep
    --action-latency-ms 2   new PD targets reach the motors 2 ms into each control period
    --solver-iterations 2 --ls-iterations 4   other Newton / line-search caps than the model file's
    --model-variant full   every leg and pelvis capsule collides (default: the policy's training set)
    --out FILE.json        also write the result there (atomically), with the command

The sim-to-sim check a shipped expert passes: --no-compare --sim-dt 0.0005 --action-latency-ms 2
--model-variant full (MuJoCo C at 2 kHz, every capsule colliding, 2 ms latency).

Acceptance (once a walking expert exists): the same survival over 400 steps, and the mean step
tracking reward within 10 % of the MJX evaluation.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import tempfile
from pathlib import Path

from cassie_model.robot import VARIANTS
from dass_mjx import sim2sim
from dass_mjx.cli_checks import require_non_negative, require_positive
from dass_mjx.runtime import DeployedPolicy


@dataclasses.dataclass
class Args:
    policy: Path | None = None  # needed for the MJX comparison and to export on the fly
    deploy: Path | None = None
    model: Path | None = None
    sim_dt: float | None = None
    model_variant: str | None = None  # "feet" or "full"; default: the policy's training collision set
    action_latency_ms: float = 0.0
    solver_iterations: int | None = None
    ls_iterations: int | None = None
    episodes: int = 16
    steps: int | None = None  # default: the training env's 400
    seed: int = 0
    compare: bool = True  # also run the MJX evaluation (imports JAX, compiles MJX)
    tracking_tolerance: float = 0.10  # relative, for the acceptance line
    out: Path | None = None  # also write the JSON result here


def check_args(args: Args) -> None:
    """Counts, durations and tolerances in range, before a file is exported or MJX compiles."""
    require_positive("--episodes", args.episodes)
    check_sim_args(args)
    require_non_negative("--action-latency-ms", args.action_latency_ms)
    require_non_negative("--tracking-tolerance", args.tracking_tolerance)
    if args.model_variant is not None and args.model_variant not in VARIANTS:
        raise SystemExit(f"--model-variant must be one of {VARIANTS}, got {args.model_variant!r}")


def check_sim_args(args) -> None:
    """The flags experiments.sim2sim and experiments.render share."""
    if args.steps is not None:
        require_positive("--steps", args.steps)
    if args.sim_dt is not None:
        require_positive("--sim-dt", args.sim_dt)
    for flag in ("solver_iterations", "ls_iterations"):
        if getattr(args, flag, None) is not None:
            require_positive("--" + flag.replace("_", "-"), getattr(args, flag))


def deploy_file(args: Args, workdir: Path) -> Path:
    if args.deploy is not None:
        return args.deploy
    if args.policy is None:
        raise SystemExit("give --policy FILE (a policy) or --deploy FILE (an exported policy)")
    from dass_mjx import export  # JAX only here: exporting reads the policy with flax

    return export.export_policy(args.policy, workdir / "policy.deploy.npz")


def main(args: Args) -> dict:
    check_args(args)
    cfg = sim2sim.Sim2SimConfig(
        model=args.model,
        model_variant=args.model_variant,
        sim_dt=args.sim_dt,
        solver_iterations=args.solver_iterations,
        ls_iterations=args.ls_iterations,
        action_latency_ms=args.action_latency_ms,
        steps=args.steps,
    )
    with tempfile.TemporaryDirectory() as tmp:
        path = deploy_file(args, Path(tmp))
        if args.compare and args.policy is not None:
            result = sim2sim.compare_with_mjx(args.policy, path, args.episodes, args.seed, cfg)
            result["acceptance"] = {
                "same_survival": result["same_survival"],
                "tracking_within_tolerance": result["tracking_relative_difference"]
                <= args.tracking_tolerance,
                "tracking_tolerance": args.tracking_tolerance,
            }
        else:
            policy = DeployedPolicy.load(path)
            episodes = sim2sim.run_episodes(
                policy, sim2sim.sample_starts(policy, args.episodes, args.seed), cfg
            )
            result = {
                "deploy_file": str(args.deploy or args.policy),
                # which trained policy this is, where its file is not shipped beside the result
                "policy_checksum": policy.header["source"]["policy_checksum"],
                "sim2sim": sim2sim.summarize(episodes),
            }
    text = json.dumps(result, indent=1)
    print(text)
    if args.out is not None:
        from dass_mjx.provenance import write_text_atomic  # imports JAX: only where a file is written

        command = "python -m experiments.sim2sim " + " ".join(sys.argv[1:])
        write_text_atomic(args.out, json.dumps({"command": command, **result}, indent=1) + "\n")
    return result


if __name__ == "__main__":
    from experiments import parse_cli

    main(parse_cli(Args))
