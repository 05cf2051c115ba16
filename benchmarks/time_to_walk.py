"""Time to walk: wall-clock from a cold start to a forward expert that meets the PPO issue's goal
(<= 5 % falls, mean step tracking reward >= 0.75, speed error <= 0.1 m/s over episodes of 400
control steps at speeds sampled over the forward range), one seed per fresh process.

    python -m benchmarks.time_to_walk --seeds 1 2          # GPU: the gpu preset (8192 envs)
    python -m benchmarks.time_to_walk --quick              # smoke run: cpu-smoke preset, 2 iterations

Cold means: a new Python process with an empty persistent compilation cache, so imports, env
construction and every compile are inside the time. Training is experiments.train_expert's
(preset gpu), evaluated deterministically every --eval-every iterations on its eval envs (256
episodes); the clock stops after the first evaluation that meets the goal. Seeds merge into
benchmarks/results/time-to-walk-<device>.json (a seed run again replaces its row).
"""

from __future__ import annotations

import time

T_PROCESS = time.perf_counter()  # before jax is imported: the cold start is part of the time

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

CASE_TAG = "TTW_RESULT "


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--preset", default="gpu")
    parser.add_argument("--eval-every", type=int, default=20)
    parser.add_argument("--max-iterations", type=int, default=400)
    parser.add_argument("--max-wall-s", type=float, default=900.0, help="give up on a seed after this long")
    parser.add_argument("--quick", action="store_true", help="cpu-smoke preset, 2 iterations, one seed")
    parser.add_argument("--out", type=Path, default=Path("runs/time-to-walk"), help="run folders (metrics.jsonl)")
    parser.add_argument("--seed-case", type=int, help=argparse.SUPPRESS)  # internal: one seed, here
    args = parser.parse_args(argv)
    if args.quick:
        args.seeds, args.preset, args.eval_every, args.max_iterations = [0], "cpu-smoke", 2, 2
    if args.eval_every < 1 or args.max_iterations < 1:
        parser.error("--eval-every and --max-iterations must be >= 1")
    return args


def run_seed(args) -> dict:
    """One seed in this process: train until the goal is met (or the limits), timing from T_PROCESS."""
    from benchmarks import common
    from dass_mjx import evaluate as eval_lib
    from dass_mjx import train
    from experiments import train_expert

    cfg = train_expert.preset_config("forward", args.preset, seed=args.seed_case, iterations=args.max_iterations,
                                     eval_every=args.eval_every, checkpoint_every=10**9, time_budget_s=args.max_wall_s,
                                     checkpoint_env_state=False)
    goal, evals = eval_lib.GoalCheck(), []

    def goal_met(record) -> bool:
        if "eval/fall_rate" not in record:  # not an evaluation iteration
            return False
        summary = {k.removeprefix("eval/"): v for k, v in record.items() if k.startswith("eval/")}
        met = goal.passed(summary)
        evals.append({"iteration": record["iteration"], "wall_s": time.perf_counter() - T_PROCESS, "goal_met": met,
                      **{k: summary[k] for k in ("episodes", "fall_rate", "mean_step_tracking_reward",
                                                 "mean_speed_error")}})
        print(f"seed {args.seed_case} iteration {record['iteration']}: {evals[-1]}", flush=True)
        return met

    _, history = train.train(cfg, args.out / f"seed{args.seed_case}", progress=False, stop_when=goal_met)
    met = [e for e in evals if e["goal_met"]]
    last = met[0]["iteration"] if met else history[-1]["iteration"]
    return {"seed": args.seed_case, "goal_met": bool(met), "wall_s_to_goal": met[0]["wall_s"] if met else None,
            "iterations": last, "env_steps": last * cfg.ppo.batch_size,
            "first_iteration_s": history[0]["wall_s"], "median_steps_per_s": float(np.median(
                [h["steps_per_s"] for h in history[1:]] or [history[0]["steps_per_s"]])),
            "evaluations": evals, "peak_memory": common.peak_memory()}


def summarize(runs: list[dict]) -> dict:
    walls = [r["wall_s_to_goal"] for r in runs if r["goal_met"]]
    out = {"seeds": len(runs), "seeds_meeting_goal": len(walls)}
    if walls:
        out.update(mean_s=float(np.mean(walls)), std_s=float(np.std(walls)), min_s=float(min(walls)),
                   max_s=float(max(walls)))
    return out


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.seed_case is not None:
        print(CASE_TAG + json.dumps(run_seed(args)), flush=True)
        return {}
    from benchmarks import common

    info = common.print_device()
    path = common.result_path("time-to-walk", info=info)
    old = json.loads(path.read_text()) if path.exists() and not args.quick else {}
    runs = [r for r in old.get("runs", []) if r.get("seed") not in args.seeds and r.get("preset") == args.preset]
    for seed in args.seeds:
        with tempfile.TemporaryDirectory() as cache:  # empty: a cold start compiles everything
            env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": cache}
            cmd = [sys.executable, "-m", "benchmarks.time_to_walk", "--seed-case", str(seed), "--preset", args.preset,
                   "--eval-every", str(args.eval_every), "--max-iterations", str(args.max_iterations),
                   "--max-wall-s", str(args.max_wall_s), "--out", str(args.out)]
            lines = []
            with subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True) as proc:  # stderr passes through
                for line in proc.stdout:  # echoed as they come: a run cut short still shows its evaluations
                    print(line, end="", flush=True)
                    lines += [line] if line.startswith(CASE_TAG) else []
        if proc.returncode or not lines:
            raise RuntimeError(f"time-to-walk seed {seed} failed (rc {proc.returncode}); its output is above")
        row = json.loads(lines[-1][len(CASE_TAG):])
        stopped = "at the goal" if row["goal_met"] else f"by the {args.max_wall_s:.0f} s / {args.max_iterations} iteration cap"
        runs.append({**row, "preset": args.preset, "protocol": f"fresh process, empty compile cache; evaluated every "
                     f"{args.eval_every} iterations; stopped {stopped}"})
        runs.sort(key=lambda r: r["seed"])
        record = {"config": {"expert": "forward", "preset": args.preset, "eval_every": args.eval_every,
                             "max_iterations": args.max_iterations, "max_wall_s": args.max_wall_s,
                             "goal": "<= 5 % falls, step tracking >= 0.75, speed error <= 0.1 m/s (issue 4)",
                             "cold_start": "fresh process, empty persistent compilation cache"},
                  "runs": runs, "results": summarize(runs)}
        common.write_result("time-to-walk", record)  # after every seed: a lost machine keeps the finished ones
    return record


if __name__ == "__main__":
    main()
