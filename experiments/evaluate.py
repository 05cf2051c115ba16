"""Evaluate a policy file: python -m experiments.evaluate --policy FILE [--episodes N] [--robustness] --json

Runs the deterministic policy for N episodes of 400 control steps at speeds sampled over the
range the policy was trained on (or --speed-range), and prints the PPO issue's goal metrics.
--robustness adds the paper's four conditions (no noise, 0.1 action noise, +20 % pelvis mass,
50 N pushes) in one batched run; --seeds S runs S batches of N episodes each (own speeds and
phases) and reports the mean of the seeds' means and the std across seeds beside the per-episode ones.
--record appends the result to FILE.evaluations.json beside the policy (earlier evaluations kept;
the policy file is not touched); --record-in-place stores it in the policy file's metadata instead.
Counts, steps and speeds are checked before anything compiles.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import sys
from pathlib import Path

import jax

# MJX prints a notice about its optional warp backend on import; keep stdout pure JSON.
with contextlib.redirect_stdout(sys.stderr):
    from dass_mjx import env as env_lib
    from dass_mjx import evaluate as eval_lib
    from dass_mjx import networks, provenance
    from dass_mjx.cli_checks import require_not_empty, require_positive, require_range


@dataclasses.dataclass
class Args:
    policy: Path
    episodes: int = 100
    steps: int = 400
    seed: int = 0
    gaits: tuple[str, ...] | None = None  # default: the policy's training gaits
    speed_range: tuple[float, float] | None = None
    robustness: bool = False
    seeds: int = 1  # robustness batches, each with its own speeds and phases
    json: bool = False
    record: bool = False  # append the result to POLICY.evaluations.json (earlier ones kept)
    record_in_place: bool = False  # store it in the policy file's metadata instead (rewrites the file)


def check_args(args: Args) -> None:
    """Every count at least 1 and speeds finite, before the policy is read or anything compiles."""
    for flag, value in (("--episodes", args.episodes), ("--steps", args.steps), ("--seeds", args.seeds)):
        require_positive(flag, value)
    require_not_empty("--gaits", args.gaits)
    if args.speed_range is not None:
        require_range("--speed-range", args.speed_range)


def env_config_of(header: dict, args: Args) -> env_lib.EnvConfig:
    saved = header.get("metadata", {}).get("config", {}).get("env", {})
    gaits = args.gaits if args.gaits is not None else saved.get("gaits")
    if not gaits:  # a compressed or distilled student names no env
        raise SystemExit(
            f"{args.policy}: the file records no training gaits (a compressed or distilled policy?); "
            "pass --gaits (and --speed-range), e.g. --gaits in_place --speed-range 0 0"
        )
    speed_range = args.speed_range
    if speed_range is None and saved.get("speed_range"):
        speed_range = tuple(saved["speed_range"])
    return env_lib.EnvConfig(gaits=tuple(gaits), speed_range=speed_range, max_steps=args.steps).validate()


def main(args: Args) -> dict:
    check_args(args)
    policy, header = networks.load_policy(args.policy)
    params = env_lib.make_params(env_config_of(header, args))
    ep = eval_lib.run_episodes(params, policy, jax.random.PRNGKey(args.seed), args.episodes, args.steps)
    result = {"policy": str(args.policy), "gaits": params.cfg.gaits, **eval_lib.summarize(ep)}
    result["goal_passed"] = eval_lib.GoalCheck().passed(result)
    if args.robustness:
        key = jax.random.PRNGKey(args.seed + 1)
        result["robustness"] = eval_lib.robustness(
            params, policy, key, args.episodes, seeds=args.seeds, steps=args.steps
        )
    if args.record or args.record_in_place:
        command = " ".join(["python -m experiments.evaluate", *sys.argv[1:]])
        result["recorded_in"] = str(
            provenance.record_evaluation(
                args.policy, {**result, "command": command}, in_place=args.record_in_place
            )
        )
    print(json.dumps(result, indent=None if args.json else 1))
    return result


if __name__ == "__main__":
    from experiments import parse_cli

    main(parse_cli(Args))
