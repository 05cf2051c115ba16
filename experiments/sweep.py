"""A sweep of PPO settings trained side by side in one program (dass_mjx.population): every
combination of --seeds, --actor-lr, --learn-std, --log-std and --speed-weight is a member; then
each member's deterministic policy is evaluated (all members in one stacked rollout) against the
time-to-walk goal.

    python -m experiments.sweep --expert forward --preset gpu-small --seeds 7 8 \
        --actor-lr 2e-4 6e-4 --speed-weight 0 0.25 --iterations 60 --out results/sweep
    python -m experiments.sweep --preset gpu-small --seeds 31 32 33 34 \
        --learn-std False True --log-std -2 -1   # the paper's fixed action std against a learned one

--speed-weight w trains on (1 - w) x the expert's reward + w x the speed term (the backward
expert's is 0.25). --eval-at 20 40 60 also evaluates every member at those iterations, so the
sweep measures env steps and wall time to the goal (the first evaluation that meets it). Writes
--out/results.json (members, final training metrics, evaluations, goal met and when) and each
member's policy (member-K.npz, with its provenance). Members share the
preset's program shapes (envs, networks, epochs): a sweep of 8 members at 1024 envs costs about
what one run at 8192 does, and one compile.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import sys
import time
from pathlib import Path

import jax

from dass_mjx import cli_checks, networks, population, provenance, rewards
from dass_mjx import env as env_lib
from dass_mjx import evaluate as eval_lib
from dass_mjx.presets.experts import preset_config


@dataclasses.dataclass
class Args:
    expert: str = "forward"
    preset: str = "cpu-smoke"
    out: Path = Path("results/sweep")
    seeds: tuple[int, ...] = (0,)
    actor_lr: tuple[float, ...] = ()  # () : the preset's
    speed_weight: tuple[float, ...] = ()  # () : the expert's own reward
    log_std: tuple[float, ...] = ()  # initial log std of the action noise; () : the preset's (-2)
    learn_std: tuple[bool, ...] = ()  # train the log std (True) or keep it (False); () : the preset's
    iterations: int | None = None  # None: the preset's
    num_envs: int | None = None  # per member; None: the preset's
    eval_envs: int | None = None  # episodes per member; None: the preset's
    eval_at: tuple[int, ...] = ()  # iterations to evaluate every member at besides the last


def members_of(args: Args, base_reward) -> list[population.Member]:
    lrs = [(("actor_lr", lr),) for lr in args.actor_lr] or [()]
    learn = [(("learn_std", float(on)),) for on in args.learn_std] or [()]
    specs = [(("reward", rewards.with_speed_term(base_reward, w)),) for w in args.speed_weight] or [()]
    return [
        population.Member(seed=s, hparams=lr + on, env=r, log_std=std)
        for s, lr, on, std, r in itertools.product(args.seeds, lrs, learn, args.log_std or [None], specs)
    ]


def check_args(args: Args) -> None:
    """Every flag, before anything compiles."""
    for flag, value in (
        ("--iterations", args.iterations),
        ("--num-envs", args.num_envs),
        ("--eval-envs", args.eval_envs),
    ):
        if value is not None:
            cli_checks.require_positive(flag, value)
    cli_checks.require_not_empty("--seeds", args.seeds)
    for it in args.eval_at:
        cli_checks.require_positive("--eval-at", it)
    if args.iterations is not None and (late := [it for it in args.eval_at if it > args.iterations]):
        raise SystemExit(f"--eval-at {late}: after the last iteration ({args.iterations})")
    for lr in args.actor_lr:
        cli_checks.require_positive("--actor-lr", lr)
    cli_checks.require_finite("--log-std", *args.log_std)
    for w in args.speed_weight:
        cli_checks.require_range("--speed-weight", (0.0, w))
        if w > 1.0:
            raise SystemExit(f"--speed-weight must be within [0, 1], got {w!r}")


def main(args: Args) -> dict:
    check_args(args)
    cfg = preset_config(args.expert, args.preset, eval_every=0)
    if args.iterations is not None:
        cfg = dataclasses.replace(cfg, iterations=args.iterations)
    if args.num_envs is not None:
        cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, num_envs=args.num_envs))
    eval_envs = args.eval_envs or cfg.eval_envs
    members = population.check_members(members_of(args, cfg.env.reward))
    cfg.validate()
    command = " ".join(["python -m experiments.sweep", *sys.argv[1:]])
    print(f"{len(members)} members x {cfg.ppo.num_envs} envs, {cfg.iterations} iterations", flush=True)

    env_params = env_lib.make_params(cfg.env)
    goal = eval_lib.GoalCheck()
    eval_iterations = set(args.eval_at) | {cfg.iterations}
    evaluations: list[list[dict]] = [[] for _ in members]
    clock = {"eval_s": 0.0}

    def policies_of(ts) -> list[networks.Policy]:
        return [population.member(ts, i).policy(cfg.ppo.actor_hidden) for i in range(len(members))]

    def evaluate(it, ts):
        """Every member's deterministic policy judged on the expert's goal, in one stacked rollout
        (the same robots for each)."""
        t = time.perf_counter()
        ep = eval_lib.run_episodes(
            env_params,
            networks.stack_policies(policies_of(ts)),
            jax.random.PRNGKey(1),
            eval_envs * len(members),
        )
        summaries = [eval_lib.summarize(g) for g in eval_lib.split_groups(ep, len(members))]
        clock["eval_s"] += time.perf_counter() - t
        for i, summary in enumerate(summaries):
            evaluations[i].append(
                {
                    "iteration": it,
                    "env_steps": it * cfg.ppo.batch_size,
                    "wall_s": time.perf_counter() - t0,
                    **summary,
                    "goal_met": goal.passed(summary),
                }
            )

    def log(it, records, ts):
        best = max(r["tracking"] for r in records)
        print(
            f"iteration {it}: {records[0]['iteration_s']:.2f} s, best rollout tracking {best:.3f}", flush=True
        )
        if it in eval_iterations:
            evaluate(it, ts)
            # a sweep stopped before its end (a device call's limit) keeps its evaluations so far
            write_results(
                {**header(), "complete": False, "members": [member_row(i) for i in range(len(members))]}
            )
            for i, e in enumerate(evaluations):
                e = e[-1]
                print(
                    f"  member {i}: falls {e['fall_rate']:.2f}, tracking {e['mean_step_tracking_reward']:.3f}, "
                    f"speed error {e['mean_speed_error']:.3f}{'  goal met' if e['goal_met'] else ''}",
                    flush=True,
                )

    def member_row(i: int) -> dict:
        m, evals = members[i], evaluations[i]
        met = next((e for e in evals if e["goal_met"]), None)
        return {
            "member": i,
            "label": m.label(),
            "seed": m.seed,
            "hparams": dict(m.hparams),
            "env": {k: v for k, v in m.env},
            # the first evaluation that met the goal: env steps and the sweep's wall time to it
            "goal_met_at": None if met is None else {k: met[k] for k in ("iteration", "env_steps", "wall_s")},
            "evaluations": evals,
        }

    def header() -> dict:
        return {
            "command": command,
            "device": provenance.device_description(),
            "expert": args.expert,
            "preset": args.preset,
            "iterations": cfg.iterations,
            "num_envs_per_member": cfg.ppo.num_envs,
            "env_steps_per_member": cfg.iterations * cfg.ppo.batch_size,
        }

    def write_results(result: dict) -> None:
        provenance.write_text_atomic(args.out / "results.json", json.dumps(result, indent=1) + "\n")

    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    ts, histories = population.train(cfg, members, log=log)
    wall_s = time.perf_counter() - t0
    policies = policies_of(ts)

    rows = []
    for i, (m, history, evals) in enumerate(zip(members, histories, evaluations)):
        member_cfg = dataclasses.replace(
            cfg,
            seed=m.seed,
            env=dataclasses.replace(cfg.env, **dict(m.env)),
            ppo=m.ppo_config(cfg.ppo),
        )
        path = provenance.save_trained_policy(
            args.out / f"member-{i}.npz", policies[i], member_cfg, history, command, extra={"sweep_member": i}
        )
        summary = {
            k: v for k, v in evals[-1].items() if k not in ("iteration", "env_steps", "wall_s", "goal_met")
        }
        row = member_row(i)
        rows.append(
            {
                **row,
                "policy": path.name,
                "diverged": history[-1]["diverged"],
                "final": {k: history[-1][k] for k in ("reward", "tracking", "episode_length", "loss")},
                "evaluation": summary,
                "goal_met": evals[-1]["goal_met"],
            }
        )
        met = row["goal_met_at"]
        print(
            f"member {i} ({m.label()}): falls {summary['fall_rate']:.2f}, tracking "
            f"{summary['mean_step_tracking_reward']:.3f}, speed error {summary['mean_speed_error']:.3f}"
            + (f"  goal met at iteration {met['iteration']}" if met else ""),
            flush=True,
        )
    result = {
        **header(),
        "complete": True,
        "wall_s": wall_s,  # training and the evaluations, from the first iteration's start
        "train_s": wall_s - clock["eval_s"],
        "eval_s": clock["eval_s"],
        "first_iteration_s": histories[0][0]["iteration_s"],
        "members": rows,
    }
    write_results(result)
    print(
        f"wrote {args.out}/results.json and {len(rows)} policies ({wall_s - clock['eval_s']:.0f} s training, {clock['eval_s']:.0f} s evaluation)"
    )
    return result


if __name__ == "__main__":
    from experiments import parse_cli

    main(parse_cli(Args))
