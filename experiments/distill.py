"""Distil the stepping-in-place, forward and backward experts into one (64, 64) policy.

    python -m experiments.distill --preset full [--in-place FILE --forward FILE --backward FILE]

The union env lists the gaits as ("in_place", "backward", "forward"): env.gait_index picks the
first gait whose speed range holds the command, so 0 m/s is stepping in place, negative speeds
walk backward and positive ones forward, over -0.4..0.8 m/s. Each expert's DASS tuples are
collected in that same env at speeds of its own range where the env picks its gait (checked), so
its observations are the ones it was trained on; distillation is the union of the sets.

Per seed: collect, union, hold out a validation split, train the student, then evaluate the
student and each expert at every speed of the grid (mean step tracking reward, mean speed, fall
rate). Writes to --out: table.md (also printed), results.json, tracking.png, config.json, the
seed-0 union dataset and the students. The presets: dass_mjx.presets.distill.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np

from dass_mjx import dass, networks, supervised
from dass_mjx import env as env_lib
from dass_mjx import evaluate as eval_lib
from dass_mjx.cli_checks import refuse_overwriting_inputs, require_positive, require_preset
from dass_mjx.presets.distill import PRESETS, Preset
from experiments.compress import (
    expert_gaits,
    load_expert,
    mean_std,
    run_key,
    run_record,
    run_seeds,
    write_json,
)

UNION_GAITS = ("in_place", "backward", "forward")
EXPERT_DIR = Path("dass_mjx/data/experts")


@dataclasses.dataclass
class Args:
    preset: str = "cpu-smoke"
    in_place: Path = EXPERT_DIR / "in_place.npz"
    forward: Path = EXPERT_DIR / "forward.npz"
    backward: Path = EXPERT_DIR / "backward.npz"
    out: Path = Path("results/distill")
    seeds: int | None = None
    max_iterations: int | None = None
    only_seeds: tuple[int, ...] | None = None  # as experiments.compress --only-seeds


def check_gaits(env_params, grids: dict) -> None:
    """Every grid speed must select its expert's gait in the union env (else the obs differ)."""
    for gait, speeds in grids.items():
        picked = [env_params.cfg.gaits[int(env_lib.gait_index(env_params, jp.float32(s)))] for s in speeds]
        wrong = {s: p for s, p in zip(speeds, picked) if p != gait}
        if wrong:
            raise SystemExit(f"grid of the {gait} expert: the union env {env_params.cfg.gaits} picks {wrong}")


def collect_union(env_params, experts: dict, preset: Preset, seed: int) -> dass.Dataset:
    # Extra tuples per speed so that the held-out validation split leaves about tuples_per_speed each.
    extra = math.ceil(preset.validation / sum(len(g) for g in preset.grids.values()))
    sets = []
    for gait, speeds in preset.grids.items():
        policy, _, source = experts[gait]
        cfg = dass.CollectConfig(
            speeds=speeds,
            tuples_per_speed=preset.tuples_per_speed + extra,
            envs_per_speed=preset.envs_per_speed,
            steps=preset.rollout_steps,
            seed=seed,
        )
        sets.append(dass.collect(env_params, policy, cfg, {**source, "gait": gait}))
    return dass.union(sets)


def per_speed_tracking(env_params, policies: dict, speeds, preset: Preset, seed: int) -> dict:
    """Policy name -> speed (rounded to mm/s, as the grid) -> mean step tracking reward, mean speed, fall rate
    (deterministic policies). Every policy runs every speed on the same robots, all in one batched
    run: a stack of policies (networks.stack_policies) shares one compiled rollout."""
    robot_speeds = np.repeat(np.asarray(speeds, np.float32), preset.eval_episodes)
    tasks = eval_lib.condition_tasks(env_params, "no_noise", jp.asarray(np.tile(robot_speeds, len(policies))))
    ep = eval_lib.run_episodes(
        env_params,
        networks.stack_policies(list(policies.values())),
        jax.random.PRNGKey(2000 + seed),
        len(robot_speeds) * len(policies),
        steps=preset.eval_steps,
        tasks=tasks,
    )
    return {
        name: eval_lib.per_speed(group)
        for name, group in zip(policies, eval_lib.split_groups(ep, len(policies)))
    }


def run_seed(env_params, experts, preset, seed, max_iterations, out: Path) -> dict:
    data = collect_union(env_params, experts, preset, seed)
    if seed == 0:
        dass.save_dataset(out / "union-seed0.npz", data)
    train, val = dass.split(data, preset.validation, seed)
    cfg = supervised.SupervisedConfig(
        hidden=preset.hidden, max_iterations=max_iterations, window=preset.window, seed=seed
    )
    student, fit = supervised.train_on_dataset(
        train, cfg, validation=val, log_std=experts["forward"][0].log_std
    )
    supervised.save_student(
        out / "students" / f"distilled-seed{seed}.npz",
        student,
        fit,
        cfg,
        train.checksum(),
        command=" ".join(["python -m experiments.distill", *sys.argv[1:]]),
        extra={"sources": list(data.sources), "union_gaits": list(UNION_GAITS)},
    )
    all_speeds = [s for speeds in preset.grids.values() for s in speeds]
    policies = {"distilled": student, **{gait: experts[gait][0] for gait in preset.grids}}
    tracked = per_speed_tracking(env_params, policies, all_speeds, preset, seed)
    result = {
        "train_loss": fit.train_loss,
        "validation_loss": fit.validation_loss,
        "iterations": fit.iterations,
        "distilled": tracked["distilled"],
        # each expert at the speeds of its own range
        "experts": {s: tracked[gait][s] for gait, speeds in preset.grids.items() for s in map(float, speeds)},
    }
    print(
        f"seed {seed}: train {fit.train_loss:.2e} val {fit.validation_loss:.2e} iterations {fit.iterations}",
        flush=True,
    )
    return result


def table_markdown(per_seed: list[dict], grids: dict) -> str:
    lines = [
        "| speed (m/s) | expert | expert tracking | distilled tracking | expert speed | distilled speed "
        "| expert falls | distilled falls |",
        "|---" * 8 + "|",
    ]
    for gait, speeds in grids.items():
        for s in speeds:

            def cell(who, key, s=s):
                return mean_std([r[who][str(float(s))][key] for r in per_seed])

            values = [
                cell(w, k) for k in ("tracking", "speed", "fall_rate") for w in ("experts", "distilled")
            ]
            lines.append(
                f"| {s:+.2f} | {gait} | " + " | ".join(f"{m:.3f} +- {d:.3f}" for m, d in values) + " |"
            )
    losses = [(r["train_loss"], r["validation_loss"]) for r in per_seed]
    (tm, ts), (vm, vs) = mean_std([t for t, _ in losses]), mean_std([v for _, v in losses])
    return (
        "\n".join(lines)
        + f"\n\nstudent loss: training {tm:.2e} +- {ts:.1e}, validation {vm:.2e} +- {vs:.1e}\n"
    )


def plot_tracking(per_seed: list[dict], grids: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    speeds = [s for g in grids.values() for s in g]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for ax, key, label in zip(
        axes,
        ("tracking", "speed", "fall_rate"),
        ("mean step tracking reward", "mean speed (m/s)", "fall rate"),
    ):
        for who, name in (("experts", "expert"), ("distilled", "distilled (64, 64)")):
            stats = [mean_std([r[who][str(float(s))][key] for r in per_seed]) for s in speeds]
            ax.errorbar(
                speeds, [m for m, _ in stats], yerr=[d for _, d in stats], marker="o", capsize=3, label=name
            )
        if key == "speed":
            ax.plot(speeds, speeds, "k:", label="command")
        ax.set_xlabel("commanded speed (m/s)"), ax.set_ylabel(label), ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(args: Args) -> dict:
    from dass_mjx import xla_cpu

    xla_cpu.configure()  # before the first computation (XLA's CPU thread-pool wedge on big vmaps)
    preset = require_preset("--preset", args.preset, PRESETS)
    seeds = preset.seeds if args.seeds is None else args.seeds
    max_iterations = preset.max_iterations if args.max_iterations is None else args.max_iterations
    require_positive("--seeds", seeds)
    require_positive("--max-iterations", max_iterations)
    refuse_overwriting_inputs(
        {"--out": args.out},
        {"--in-place": args.in_place, "--forward": args.forward, "--backward": args.backward},
    )
    experts = {
        "in_place": load_expert(args.in_place),
        "forward": load_expert(args.forward),
        "backward": load_expert(args.backward),
    }
    for gait, (_, header, source) in experts.items():
        if gait not in expert_gaits(header):
            print(
                f"warning: the {gait} expert {source['expert']} was trained on gaits {expert_gaits(header)}"
            )
    env_cfg = env_lib.EnvConfig(gaits=UNION_GAITS, max_steps=max(preset.rollout_steps, preset.eval_steps))
    env_params = env_lib.make_params(env_cfg)
    check_gaits(env_params, preset.grids)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    record = run_record(
        "experiments.distill",
        args,
        preset,
        {
            "experts": {g: e[2] for g, e in experts.items()},
            "env": dataclasses.asdict(env_cfg),
            "seeds": seeds,
            "max_iterations": max_iterations,
        },
    )
    write_json(out / "config.json", record)
    start = time.perf_counter()
    per_seed = run_seeds(
        out,
        seeds,
        args.only_seeds,
        run_key(record),
        lambda seed: json.loads(json.dumps(run_seed(env_params, experts, preset, seed, max_iterations, out))),
    )
    if per_seed is None:
        return {"per_seed": None, "table": None}
    table = table_markdown(per_seed, preset.grids)
    title = (
        f"Distillation into {preset.hidden} ({args.preset}, {seeds} seeds, "
        f"{preset.eval_episodes} episodes per speed and seed, {preset.eval_steps} steps); "
        "mean +- std across seeds.\n\n"
    )
    (out / "table.md").write_text(title + table)
    write_json(
        out / "results.json",
        {"per_seed": json.loads(json.dumps(per_seed)), "wall_s": time.perf_counter() - start, **record},
    )
    plot_tracking(per_seed, preset.grids, out / "tracking.png")
    print(title + table, flush=True)
    print(
        f"wrote {out}/table.md, results.json, tracking.png, config.json ({time.perf_counter() - start:.0f} s)"
    )
    return {"per_seed": per_seed, "table": table}


if __name__ == "__main__":
    from experiments import parse_cli

    main(parse_cli(Args))
