"""Time to walk: wall-clock from a cold start to a forward expert that meets the PPO issue's goal
(<= 5 % falls, mean step tracking reward >= 0.75, speed error <= 0.1 m/s over episodes of 400
control steps at speeds sampled over the forward range), one seed per fresh process.

    python -m benchmarks.time_to_walk --seeds 1 2          # GPU: the gpu preset (8192 envs)
    python -m benchmarks.time_to_walk --seeds 1 --actor-lr 2e-4 --speed-weight 0.25   # another setting
    python -m benchmarks.time_to_walk --seeds 24 --actor-lr-final 2e-4 --actor-lr-decay-iterations 150
    python -m benchmarks.time_to_walk --seeds 21 --solver-iterations 4      # the model file's physics
    python -m benchmarks.time_to_walk --seeds 24 --num-envs 4096 --num-minibatches 8   # another batch
    python -m benchmarks.time_to_walk --quick              # smoke run: tiny learner, 2 iterations

Cold means: a new Python process with an empty persistent compilation cache, so imports, env
construction and every compile are inside the time. Training is experiments.train_expert's (the
preset gpu of dass_mjx.presets.experts), evaluated deterministically every --eval-every iterations on its
eval envs (256 episodes); the clock stops after the first evaluation that meets the goal. Seeds
merge into benchmarks/results/time-to-walk-<device>.json, each row labelled with its setting (envs,
actor lr, reward, physics where not the model's); a seed run again replaces its row of that setting.
Each seed folder keeps the policy it ended with (policy.npz) for the sim-to-sim check.

Sittings: where one process may not run long enough (a device call limit), --max-wall-s stops a
seed with a checkpoint, and `--resume` on the same machine continues it from there, with the
compilation cache the first sitting filled (the first sitting's starts empty). The seed's time is
the sum of its sittings' wall times; each later sitting pays its own process start, env
construction and cache load, so the sum is an upper bound on one process's time.

    python -m benchmarks.time_to_walk --seeds 1 --max-wall-s 500            # sitting 1
    python -m benchmarks.time_to_walk --seeds 1 --max-wall-s 900 --resume   # sitting 2, same machine
"""

from __future__ import annotations

import time

T_PROCESS = time.perf_counter()  # before jax is imported: the cold start is part of the time

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

CASE_TAG = "TTW_RESULT "
# The smoke run's learner: the smallest batch and nets that train, so its cold compiles stay short;
# the env, evaluation and goal are the real ones.
QUICK_PPO = dict(
    num_envs=2, unroll_length=2, num_minibatches=1, update_epochs=1, actor_hidden=(16,), critic_hidden=(16,)
)
QUICK_EVAL_ENVS = 2
# PPO settings that change the programs' shapes (so no vmapped population of experiments.sweep can
# hold them): each is a time-to-walk setting of its own. PPOConfig field (--field-with-dashes) ->
# (its word in a row's label, what it sets); the number of envs leads every label anyway.
BATCH = {
    "num_envs": (None, "simulated robots"),
    "num_minibatches": ("minibatches", "minibatches per epoch"),
    "update_epochs": ("epochs", "passes over the batch per iteration"),
    "unroll_length": ("unroll", "control steps per env per iteration"),
}


def _flag(field: str) -> str:
    return "--" + field.replace("_", "-")


def parse_args(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--preset", default="gpu")
    parser.add_argument("--eval-every", type=int, default=20)
    parser.add_argument(
        "--eval-min-tracking",
        type=float,
        default=0.7,
        help="skip a scheduled evaluation while the training rollouts' step tracking is below "
        "this (0: evaluate every --eval-every); the goal asks 0.75 of the deterministic "
        "policy, which tracks no worse than its noisy rollouts",
    )
    parser.add_argument(
        "--actor-lr", type=float, default=None, help="the actor's learning rate (default: the preset's)"
    )
    parser.add_argument(
        "--actor-lr-final",
        type=float,
        default=None,
        help="the actor's learning rate falls linearly from --actor-lr (or the preset's) to this (default: constant)",
    )
    parser.add_argument(
        "--actor-lr-decay-iterations",
        type=int,
        default=None,
        help="iterations the fall takes, then the rate stays (default: --max-iterations)",
    )
    parser.add_argument(
        "--speed-weight",
        type=float,
        default=None,
        help="train on (1 - w) x the forward expert's reward + w x the speed term (default: its reward)",
    )
    parser.add_argument(
        "--solver-iterations",
        type=int,
        default=None,
        help="train with this Newton iteration cap (default: the preset's, gpu: 2; the model file's is 4)",
    )
    parser.add_argument(
        "--sim-dt", type=float, default=None, help="train with this physics timestep (default: the model's)"
    )
    for field, (_, what) in BATCH.items():
        parser.add_argument(_flag(field), type=int, default=None, help=f"{what} (default: the preset's)")
    parser.add_argument("--max-iterations", type=int, default=None, help="default 400 (--quick: 2)")
    parser.add_argument(
        "--max-wall-s",
        type=float,
        default=None,
        help="give up on a seed after this long (its sittings together); default 900 "
        "(--quick: no limit, so a slow machine's compile cannot end the smoke run early)",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue each seed from its earlier sitting's checkpoint in --out (same machine)",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="smoke run: cpu-smoke preset with a tiny learner, 2 iterations, one seed",
    )
    parser.add_argument(
        "--out", type=Path, default=Path("runs/time-to-walk"), help="run folders (metrics.jsonl)"
    )
    parser.add_argument("--seed-case", type=int, help=argparse.SUPPRESS)  # internal: one seed, here
    args = parser.parse_args(argv)
    if args.quick:
        args.seeds, args.preset, args.eval_every = [0], "cpu-smoke", 2
    args.max_iterations = args.max_iterations or (2 if args.quick else 400)
    if args.max_wall_s is None:
        args.max_wall_s = float("inf") if args.quick else 900.0
    if args.eval_every < 1 or args.max_iterations < 1:
        parser.error("--eval-every and --max-iterations must be >= 1")
    if not 0.0 <= args.eval_min_tracking <= 1.0:
        parser.error("--eval-min-tracking must be within [0, 1]")
    if args.actor_lr is not None and not args.actor_lr > 0:
        parser.error(f"--actor-lr must be > 0, got {args.actor_lr}")
    if args.actor_lr_final is not None and not args.actor_lr_final > 0:
        parser.error(f"--actor-lr-final must be > 0, got {args.actor_lr_final}")
    if args.actor_lr_decay_iterations is not None and (
        args.actor_lr_final is None or args.actor_lr_decay_iterations < 1
    ):
        parser.error("--actor-lr-decay-iterations must be >= 1, with --actor-lr-final")
    if args.speed_weight is not None and not 0.0 <= args.speed_weight <= 1.0:
        parser.error(f"--speed-weight must be within [0, 1], got {args.speed_weight}")
    if args.solver_iterations is not None and args.solver_iterations < 1:
        parser.error(f"--solver-iterations must be >= 1, got {args.solver_iterations}")
    for field, value in _given(args, BATCH).items():
        if value < 1:
            parser.error(f"{_flag(field)} must be >= 1, got {value}")
    if args.quick:
        args.eval_min_tracking = 0.0
    return args


# The settings a seed's process is given where the command line sets them (by argument name).
SETTINGS = (
    "actor_lr",
    "actor_lr_final",
    "actor_lr_decay_iterations",
    "speed_weight",
    "solver_iterations",
    "sim_dt",
    *BATCH,
)


def _given(args, names=SETTINGS) -> dict:
    """The settings among NAMES given on the command line, by argument name (for BATCH's, the
    PPOConfig field)."""
    return {name: getattr(args, name) for name in names if getattr(args, name) is not None}


ROLLOUT_EVERY = 10  # iterations between the training-rollout figures kept in a row
SITTINGS_FILE = "sittings.json"  # per seed folder: the wall time and evaluations of its sittings so far
POLICY_FILE = "policy.npz"  # per seed folder: the policy of its last sitting


def training_config(args, seed: int):
    """The forward expert's train.TrainConfig at --preset with this benchmark's overrides."""
    from dass_mjx import rewards
    from dass_mjx.presets.experts import preset_config

    cfg = preset_config(
        "forward",
        args.preset,
        seed=seed,
        iterations=args.max_iterations,
        eval_every=args.eval_every,
        eval_min_tracking=args.eval_min_tracking,
        checkpoint_every=10**9,
        checkpoint_env_state=False,
    )
    ppo = dict(QUICK_PPO) if args.quick else {}
    ppo.update(_given(args, BATCH))
    if args.actor_lr is not None:
        ppo["actor_lr"] = args.actor_lr
    physics = {"solver_iterations": args.solver_iterations, "sim_dt": args.sim_dt}
    env = dataclasses.replace(cfg.env, **{k: v for k, v in physics.items() if v is not None})
    if args.speed_weight is not None:
        env = dataclasses.replace(env, reward=rewards.with_speed_term(env.reward, args.speed_weight))
    cfg = dataclasses.replace(
        cfg,
        env=env,
        ppo=dataclasses.replace(cfg.ppo, **ppo),
        actor_lr_final=args.actor_lr_final,
        actor_lr_decay_iterations=args.actor_lr_decay_iterations,
        eval_envs=QUICK_EVAL_ENVS if args.quick else cfg.eval_envs,
    )
    return cfg.validate()  # a batch the minibatches do not divide is named here, before any compile


def setting_of(cfg, preset_ppo=None) -> str:
    """What a seed's time depends on besides the seed, as one label: rows with the same label
    are one setting's sample. The batch's shape is in it where it is not preset_ppo's."""
    reward = " + ".join(f"{name} {weight:g}" for name, weight in cfg.env.reward)
    physics = "".join(
        f", {label} {value:g}"
        for label, value in (("Newton", cfg.env.solver_iterations), ("dt", cfg.env.sim_dt))
        if value is not None
    )
    batch = "".join(
        f", {label} {getattr(cfg.ppo, field)}"
        for field, (label, _) in BATCH.items()
        if label and preset_ppo is not None and getattr(cfg.ppo, field) != getattr(preset_ppo, field)
    )
    lr = f"{cfg.ppo.actor_lr:g}" + (
        ""
        if cfg.actor_lr_final is None
        else f" -> {cfg.actor_lr_final:g} over {cfg.actor_lr_decay_span} iterations"
    )
    return f"{cfg.ppo.num_envs} envs{batch}, actor lr {lr}, reward {reward}{physics}"


def run_seed(args) -> dict:
    """One sitting of one seed in this process: train until the goal is met (or the limits), timing
    from T_PROCESS plus the wall time of the seed's earlier sittings."""
    from benchmarks import common
    from dass_mjx import evaluate as eval_lib
    from dass_mjx import program_store, provenance, train

    imports_s = time.perf_counter() - T_PROCESS
    compiles = common.compile_log()

    seed_dir = args.out / f"seed{args.seed_case}"
    earlier = (
        json.loads((seed_dir / SITTINGS_FILE).read_text())
        if args.resume
        else {"sittings": 0, "wall_s": 0.0, "evaluations": [], "steps_per_s": [], "first_iteration_s": None}
    )
    offset = earlier["wall_s"]  # main() checked that it leaves time and that the goal is not met yet
    cfg = dataclasses.replace(
        training_config(args, args.seed_case),
        time_budget_s=None if args.max_wall_s == float("inf") else args.max_wall_s - offset,
    )
    goal, evals = eval_lib.GoalCheck(), list(earlier["evaluations"])

    first_iteration_done = []

    def goal_met(record) -> bool:
        first_iteration_done[:] = first_iteration_done or [time.perf_counter()]
        if "eval/fall_rate" not in record:  # not an evaluation iteration
            return False
        summary = {k.removeprefix("eval/"): v for k, v in record.items() if k.startswith("eval/")}
        met = goal.passed(summary)
        evals.append(
            {
                "iteration": record["iteration"],
                "wall_s": offset + time.perf_counter() - T_PROCESS,
                "goal_met": met,
                **{
                    k: summary[k]
                    for k in ("episodes", "fall_rate", "mean_step_tracking_reward", "mean_speed_error")
                },
            }
        )
        print(f"seed {args.seed_case} iteration {record['iteration']}: {evals[-1]}", flush=True)
        return met

    t_train = time.perf_counter()
    ts, history = train.train(cfg, seed_dir, resume=args.resume, progress=False, stop_when=goal_met)
    # A sitting's first iteration pays the compile (or the cache load): not a steady-state figure.
    rates = earlier["steps_per_s"] + [h["steps_per_s"] for h in history[1:]]
    first = earlier["first_iteration_s"] or history[0]["wall_s"]
    sittings = {
        "sittings": earlier["sittings"] + 1,
        "wall_s": offset + time.perf_counter() - T_PROCESS,
        "evaluations": evals,
        "steps_per_s": rates,
        "first_iteration_s": first,
    }
    (seed_dir / SITTINGS_FILE).write_text(json.dumps(sittings))
    met = [e for e in evals if e["goal_met"]]
    last = met[0]["iteration"] if met else history[-1]["iteration"]
    # This sitting's parts (the records' totals run on across sittings).
    breakdown = {
        "imports_s": imports_s,  # process start and imports
        "env_construction_and_init_s": first_iteration_done[0] - t_train - history[0]["iteration_s"],
        "first_iteration_compile_s": history[0]["iteration_s"],
        "train_s": sum(h["iteration_s"] for h in history[1:]),
        "evaluation_s": sum(h.get("eval_s", 0.0) for h in history),
        "evaluations": sum("eval_s" in h for h in history),
        "programs": compiles.summary(),  # each program's trace, lowering and compile (or cache load)
    }
    breakdown["evaluation_fraction_of_wall"] = breakdown["evaluation_s"] / max(
        time.perf_counter() - T_PROCESS, 1e-9
    )
    # The policy it ended with, for the sim-to-sim check (experiments.sim2sim --policy); after the clock.
    provenance.save_trained_policy(
        seed_dir / POLICY_FILE, ts.policy(cfg.ppo.actor_hidden), cfg, history, command=" ".join(sys.argv)
    )
    return {
        "seed": args.seed_case,
        "goal_met": bool(met),
        "wall_s_to_goal": met[0]["wall_s"] if met else None,
        "wall_s": sittings["wall_s"],  # all its sittings, to the goal or the cap
        "breakdown_last_sitting": breakdown,
        "iterations": last,
        "env_steps": last * cfg.ppo.batch_size,
        "sittings": sittings["sittings"],
        "first_iteration_s": first,
        "median_steps_per_s": float(np.median(rates or [history[0]["steps_per_s"]])),
        # what the training rollouts did (this sitting's), so a seed that missed the goal shows how far it got
        "rollouts": [
            {k: h[k] for k in ("iteration", "tracking", "episode_length", "reward")}
            for h in history
            if h["iteration"] % ROLLOUT_EVERY == 0 or h is history[-1]
        ],
        "evaluations": evals,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),  # compile options change compile and step times
        "overlap_compiles": train.overlap_compiles(),
        "program_store": program_store.enabled(),
        "peak_memory": common.peak_memory(),
    }


def check_resumable(seed: int, seed_dir: Path, max_wall_s: float) -> None:
    """Before a later sitting starts a process: an earlier sitting exists, left time, missed the goal."""
    if not (seed_dir / SITTINGS_FILE).exists():
        raise SystemExit(f"--resume: no earlier sitting of seed {seed} in {seed_dir} on this machine")
    earlier = json.loads((seed_dir / SITTINGS_FILE).read_text())
    if any(e["goal_met"] for e in earlier["evaluations"]):
        raise SystemExit(f"seed {seed} met the goal in an earlier sitting: nothing to resume")
    if earlier["wall_s"] >= max_wall_s:
        raise SystemExit(
            f"seed {seed}: its sittings already took {earlier['wall_s']:.0f} s of --max-wall-s "
            f"{max_wall_s:.0f}; raise --max-wall-s to continue"
        )


def summarize(runs: list[dict]) -> dict:
    walls = [r["wall_s_to_goal"] for r in runs if r["goal_met"]]
    out = {"seeds": len(runs), "seeds_meeting_goal": len(walls)}
    if walls:
        # over every seed, one that missed the goal counting as never: None once half of them missed it
        median = float(np.median([r["wall_s_to_goal"] if r["goal_met"] else np.inf for r in runs]))
        out.update(
            median_s=median if np.isfinite(median) else None,
            mean_s=float(np.mean(walls)),
            std_s=float(np.std(walls)),
            min_s=float(min(walls)),
            max_s=float(max(walls)),
        )
    return out


def main(argv=None) -> dict:
    args = parse_args(argv)
    from dass_mjx import xla_cpu

    xla_cpu.configure()  # before the first JAX computation (dass_mjx.xla_cpu); its seeds inherit the flags
    if args.seed_case is not None:
        print(CASE_TAG + json.dumps(run_seed(args)), flush=True)
        return {}
    from benchmarks import common

    info = common.print_device()
    path = common.result_path("time-to-walk", info=info)
    old = json.loads(path.read_text()) if path.exists() and not args.quick else {}
    from dass_mjx.presets.experts import preset_config

    setting = setting_of(training_config(args, args.seeds[0]), preset_config("forward", args.preset).ppo)
    # Other settings' rows stay beside this one's; a seed run again replaces its row of this setting.
    runs = [r for r in old.get("runs", []) if r.get("setting") != setting or r.get("seed") not in args.seeds]
    for seed in args.seeds:
        seed_dir = args.out / f"seed{seed}"
        if args.resume:
            check_resumable(seed, seed_dir, args.max_wall_s)
        else:
            shutil.rmtree(seed_dir, ignore_errors=True)  # a cold start: no checkpoint, an empty cache
        cache = seed_dir / "jax-cache"  # kept for the seed's later sittings
        cache.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache)}
        cmd = (
            [
                sys.executable,
                "-m",
                "benchmarks.time_to_walk",
                "--seed-case",
                str(seed),
                "--preset",
                args.preset,
                "--eval-every",
                str(args.eval_every),
                "--eval-min-tracking",
                str(args.eval_min_tracking),
                "--max-iterations",
                str(args.max_iterations),
                *(a for field, value in _given(args).items() for a in (_flag(field), str(value))),
                "--max-wall-s",
                str(args.max_wall_s),
                "--out",
                str(args.out),
            ]
            + (["--resume"] if args.resume else [])
            + (["--quick"] if args.quick else [])
        )
        lines = []
        with subprocess.Popen(
            cmd, env=env, stdout=subprocess.PIPE, text=True
        ) as proc:  # stderr passes through
            for line in proc.stdout:  # echoed as they come: a run cut short still shows its evaluations
                print(line, end="", flush=True)
                lines.append(line)
        row = common.last_tagged(lines, CASE_TAG)
        if proc.returncode or row is None:
            raise RuntimeError(f"time-to-walk seed {seed} failed (rc {proc.returncode}); its output is above")
        stopped = (
            "at the goal"
            if row["goal_met"]
            else f"by the {args.max_wall_s:.0f} s / {args.max_iterations} iteration cap"
        )
        evaluated = f"evaluated every {args.eval_every} iterations" + (
            f" once the training rollouts' step tracking reached {args.eval_min_tracking:g}"
            if args.eval_min_tracking > 0
            else ""
        )
        parts = (
            "fresh process, empty compile cache"
            if row["sittings"] == 1
            else f"{row['sittings']} sittings (fresh "
            "processes; the first with an empty compile cache, later ones resume its checkpoint with that cache; "
            "wall times summed: an upper bound on one process)"
        )
        runs.append(
            {
                **row,
                "preset": args.preset,
                "setting": setting,
                "protocol": f"{parts}; {evaluated}; stopped {stopped}",
            }
        )
        runs.sort(key=lambda r: (r["setting"], r["seed"]))
        record = {
            "config": {
                "expert": "forward",
                "preset": args.preset,
                "setting": setting,
                "actor_lr": args.actor_lr,
                "actor_lr_final": args.actor_lr_final,
                "actor_lr_decay_iterations": args.actor_lr_decay_iterations,
                "speed_weight": args.speed_weight,
                "quick": args.quick,
                "eval_every": args.eval_every,
                "eval_min_tracking": args.eval_min_tracking,
                "max_iterations": args.max_iterations,
                "max_wall_s": args.max_wall_s,
                "goal": "<= 5 % falls, step tracking >= 0.75, speed error <= 0.1 m/s (issue 4)",
                "cold_start": "fresh process, empty persistent compilation cache",
            },
            **({"note": old["note"]} if "note" in old else {}),  # about the rows kept from earlier runs
            "runs": runs,
            "results": summarize([r for r in runs if r["setting"] == setting]),
            "results_by_setting": {
                label: summarize([r for r in runs if r["setting"] == label])
                for label in dict.fromkeys(r["setting"] for r in runs)
            },
        }
        common.write_result(
            "time-to-walk", record
        )  # after every seed: a lost machine keeps the finished ones
    return record


if __name__ == "__main__":
    main()
