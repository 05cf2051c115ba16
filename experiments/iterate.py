"""One design iteration: a new reward, trained from scratch, guided by DASS tuples of the previous policy.

    python -m experiments.iterate --previous dass_mjx/data/experts/in_place.npz \\
        --reward stable_pelvis:1.0 --speed-range 0 0 --out runs/B --preset gpu
    python -m experiments.iterate ... --dataset guide.npz        # tuples from a file instead
    python -m experiments.iterate ... --no-dass                  # the fine-tuning baseline
    python -m experiments.iterate ... --relabel-rounds 3         # DAgger-style rounds in the run

The loss of every minibatch is rl_weight * PPO + w * mean ||mu(s_D) - a_D||^2 (w = --dass-weight,
default 10, the paper's). The paper balances 3000 DASS tuples against 3000 on-policy samples per
iteration; here each minibatch holds minibatch_size = num_envs * unroll_length / num_minibatches
on-policy samples and as many DASS tuples (dass_batch = minibatch_size, drawn with replacement
from the fixed DASS set), so both counts are equal per update, as in the paper; --tuples-per-speed
(default: the preset's, 3000 at gpu scale) sets the size of the DASS set per speed of the grid.

--no-dass continues training the previous policy (its actor, action std and observation
normalizer; the critic starts fresh) on the new reward without DASS: the paper's fine-tuning
baseline, which tends to forget the previous motion.

--relabel-rounds K (beyond the paper, which has none) splits the run into K + 1 parts; after each
but the last the learner walks with its action noise (under the four robustness conditions with
--relabel-perturbed), the previous policy labels the states it visits with its mean action, and
those tuples join the guide (--relabel-tuples per speed and round).

Reward terms (dass_mjx.rewards.TERMS): tracking, stable_pelvis, velocity, speed, joint_accel,
foot_clearance, foot_lift, zero; give each as NAME:WEIGHT. --min-reward ends an episode when the
step reward falls below it (the paper's 0.3 for rewards in [0, 1]; pass --min-reward None for
penalties).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
from pathlib import Path

from dass_mjx import dass, design, networks, train
from dass_mjx.design import Iteration
from dass_mjx.presets.pipeline import PRESETS
from experiments import setup_jax


@dataclasses.dataclass
class Args:
    previous: Path  # the previous policy (.npz)
    out: Path  # run directory (resumable); the policy goes to OUT/policy.npz
    reward: tuple[str, ...] = ("stable_pelvis:1.0",)
    speed_range: tuple[float, float] = (0.0, 0.0)  # speeds the new policy trains on (m/s)
    min_reward: float | None = 0.3
    dass_weight: float = 10.0  # the paper's w
    no_dass: bool = False  # fine-tune the previous policy without DASS (the baseline)
    dataset: Path | None = None  # DASS tuples from a file; default: collect from --previous
    grid_step: float = 0.08  # collection speeds: the speed range at this spacing
    tuples_per_speed: int | None = None  # default: the preset's (gpu 3000, the paper's; cpu-smoke 90)
    preset: str = "cpu-smoke"  # scale of PPO and collection (dass_mjx.presets.pipeline)
    iterations: int | None = None
    num_envs: int | None = None  # default: the preset's; more envs mean bigger on-policy minibatches
    seed: int = 0
    relabel_rounds: int = 0  # DAgger-style rounds in the run (0: the paper's method)
    relabel_tuples: int | None = None  # per speed and round; default: the preset's guide_per_speed
    relabel_perturbed: bool = False  # the learner walks under the four robustness conditions


def parse_reward(spec: tuple[str, ...]) -> tuple[tuple[str, float], ...]:
    terms = []
    for item in spec:
        name, _, weight = item.partition(":")
        try:
            terms.append((name, float(weight or 1.0)))
        except ValueError:
            raise SystemExit(f"--reward {item!r}: expected NAME:WEIGHT, e.g. stable_pelvis:1.0") from None
    return tuple(terms)


def guide_dataset(args: Args, padded: networks.Policy, header: dict, preset, probe) -> dass.Dataset:
    """The guide: --dataset's tuples, or the previous policy's (padded) collected in probe()."""
    if args.dataset is not None:
        return dass.load_dataset(args.dataset)
    lo, hi = args.speed_range
    speeds = design.speed_grid(lo, hi, args.grid_step) if hi > lo else (lo,)
    keep = preset.guide_per_speed if args.tuples_per_speed is None else args.tuples_per_speed
    # The preset's collection shape (shared with the pipeline's compiled program) unless more is asked.
    c = dataclasses.replace(preset.collection, per_call=max(keep, preset.collection.per_call))
    return design.collect_grid(
        probe(),
        lambda s: padded,
        speeds,
        keep,
        c,
        args.seed,
        source=dass.expert_source(args.previous, header),
    )


def check_args(args: Args) -> None:
    """Bad values named before anything loads or compiles; a 0 is never replaced by a default."""
    from dass_mjx import cli_checks

    cli_checks.require_positive("--grid-step", args.grid_step)
    cli_checks.require_range("--speed-range", args.speed_range)
    cli_checks.require_non_negative("--dass-weight", args.dass_weight)
    cli_checks.require_non_negative("--relabel-rounds", args.relabel_rounds)
    if args.relabel_rounds and args.no_dass:
        raise SystemExit("--relabel-rounds needs a DASS-guided iteration, not --no-dass")
    for flag, value in (
        ("--relabel-tuples", args.relabel_tuples),
        ("--tuples-per-speed", args.tuples_per_speed),
        ("--iterations", args.iterations),
        ("--num-envs", args.num_envs),
    ):
        if value is not None:
            cli_checks.require_positive(flag, value)
    if args.min_reward is not None:
        cli_checks.require_finite("--min-reward", args.min_reward)
    cli_checks.require_preset("--preset", args.preset, PRESETS)


def main(args: Args) -> dict:
    check_args(args)
    setup_jax()
    preset = PRESETS[args.preset]
    it = Iteration(
        reward=parse_reward(args.reward),
        speed_range=tuple(args.speed_range),
        min_reward=args.min_reward,
        dass_weight=0.0 if args.no_dass else args.dass_weight,
        fine_tune=args.no_dass,
        relabelling=dass.Relabelling(
            rounds=args.relabel_rounds,
            tuples_per_speed=preset.guide_per_speed if args.relabel_tuples is None else args.relabel_tuples,
            perturbed=args.relabel_perturbed,
        ),
    )
    it.env_config().validate()  # bad reward names or speeds fail before anything compiles
    ppo_cfg = (
        preset.ppo
        if args.num_envs is None
        else dataclasses.replace(preset.ppo, num_envs=args.num_envs).validate()
    )
    previous, header = networks.load_policy(args.previous)
    # where the guide is collected and the relabelling rounds walk (every gait, no low-reward cut);
    # built once, and only if one of them needs it
    probe = functools.cache(lambda: design.probe_env(max(preset.collection.steps, preset.eval_steps)))
    padded = networks.pad_policy(previous, preset.pad_hidden)
    guide = None if args.no_dass else guide_dataset(args, padded, header, preset, probe)
    if guide is not None:
        dass.save_dataset(args.out / "guide.npz", guide)
    iterations = preset.iterations if args.iterations is None else args.iterations
    base = train.TrainConfig(
        ppo=ppo_cfg,
        iterations=iterations,
        eval_every=0,
        checkpoint_every=max(1, iterations // 5),
        seed=args.seed,
    )
    command = " ".join(["python -m experiments.iterate", *sys.argv[1:]])
    relabeller = None
    if args.relabel_rounds:  # the previous policy labels every round, at every speed
        relabeller = design.Relabeller(
            probe(),
            guides=lambda s: padded,
            names=lambda s: str(args.previous),
            collection=preset.collection,
        )
    _, history = design.design_iteration(
        it,
        base,
        args.out / "run",
        previous,
        guide,
        args.out / "policy.npz",
        command,
        progress=True,
        relabeller=relabeller,
    )
    summary = {
        "iteration": it.spec(),
        "dass_tuples": len(guide) if guide is not None else 0,
        "final": history[-1],
        "policy": str(args.out / "policy.npz"),
    }
    print(json.dumps(summary, indent=1, default=str))
    return summary


if __name__ == "__main__":
    from experiments import parse_cli

    main(parse_cli(Args))
