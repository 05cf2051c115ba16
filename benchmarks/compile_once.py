"""Where the minutes of a training run go before learning starts: the first iteration (compile),
the second (it must not compile again), the evaluation (compiled ahead in a background thread),
a run with another reward and learning rate in the same process (it must reuse the program),
and a fresh process on a warm persistent compilation cache (its time to the first iteration).

    python -m benchmarks.compile_once            # GPU: the gpu preset of the forward expert
    python -m benchmarks.compile_once --quick    # smoke run: a tiny learner on the CPU

Every phase is a training run of an expert preset (dass_mjx.presets.experts, as experiments.train_expert
runs them); the cache folder starts empty (--cache), so the first phase is a cold start.
"""

from __future__ import annotations

import time

T_PROCESS = time.perf_counter()

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

TAG = "COMPILE_ONCE "
QUICK_PPO = dict(
    num_envs=2, unroll_length=2, num_minibatches=1, update_epochs=1, actor_hidden=(16,), critic_hidden=(16,)
)
# Phase 2 changes what a reward-design iteration changes: the reward terms and a learning rate.
OTHER_REWARD = (("tracking", 0.75), ("speed", 0.25))


def parse_args(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--iterations", type=int, default=6, help="iterations of the cold run")
    parser.add_argument("--cache", type=Path, default=None, help="persistent cache folder (emptied first)")
    parser.add_argument("--phase", choices=("cold", "warm"), help=argparse.SUPPRESS)  # internal
    args = parser.parse_args(argv)
    if args.iterations < 3:
        parser.error("--iterations must be >= 3 (the third iteration is the steady-state reference)")
    return args


def config(args, **env_changes):
    from dass_mjx.presets.experts import preset_config

    cfg = preset_config(
        "forward",
        "cpu-smoke" if args.quick else "gpu",
        iterations=args.iterations,
        eval_every=3,
        checkpoint_every=10**9,
        checkpoint_env_state=False,
    )
    if args.quick:
        cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, **QUICK_PPO), eval_envs=2)
    return dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, **env_changes))


def timed_run(cfg, out: Path) -> dict:
    from benchmarks import common
    from dass_mjx import train

    log = common.compile_log()
    since = log.mark()
    t0 = time.perf_counter()
    first = {}

    def note_first(record):
        first.setdefault("since_process_start_s", time.perf_counter() - T_PROCESS)
        return False

    _, hist = train.train(cfg, out, progress=False, stop_when=note_first)
    return {
        "iteration_s": [h["iteration_s"] for h in hist],
        "eval_s": [h["eval_s"] for h in hist if "eval_s" in h],
        "wall_s": time.perf_counter() - t0,
        "first_iteration_since_process_start_s": first["since_process_start_s"],
        "steps_per_s_last": hist[-1]["steps_per_s"],
        "programs": log.summary(since),  # what each program's trace, lowering and compile took
    }


def phase(args) -> dict:
    out = Path(tempfile.mkdtemp())
    if args.phase == "warm":  # another gait, reward and learning rate, on the cache the cold phase filled
        cfg = config(args, gaits=("backward",), reward=OTHER_REWARD)
        cfg = dataclasses.replace(cfg, iterations=3, ppo=dataclasses.replace(cfg.ppo, actor_lr=6e-4))
        return {"warm_process": timed_run(cfg, out / "warm")}
    cold = timed_run(config(args), out / "cold")
    cfg = config(args, reward=OTHER_REWARD)
    cfg = dataclasses.replace(cfg, iterations=3, ppo=dataclasses.replace(cfg.ppo, actor_lr=6e-4))
    return {"cold": cold, "same_process_other_reward": timed_run(cfg, out / "other")}


def run_phase(args, name: str, cache: Path) -> dict:
    from benchmarks import common

    extra = ["--phase", name, "--iterations", str(args.iterations)] + (["--quick"] if args.quick else [])
    return common.run_phase("benchmarks.compile_once", extra, cache, TAG)


def main(argv=None) -> dict:
    args = parse_args(argv)
    from dass_mjx import xla_cpu

    xla_cpu.configure()  # before the first JAX computation (dass_mjx.xla_cpu); its phases inherit the flags
    if args.phase:
        print(TAG + json.dumps(phase(args)), flush=True)
        return {}
    from benchmarks import common

    common.print_device()
    cache = args.cache or Path(tempfile.mkdtemp()) / "jax-cache"
    shutil.rmtree(cache, ignore_errors=True)
    cache.mkdir(parents=True)
    result = {**run_phase(args, "cold", cache), **run_phase(args, "warm", cache)}
    cold = result["cold"]
    result["summary"] = {
        "first_iteration_s": cold["iteration_s"][0],
        "second_iteration_s": cold["iteration_s"][1],
        "third_iteration_s": cold["iteration_s"][2],
        "second_over_third": cold["iteration_s"][1] / cold["iteration_s"][2],
        "first_eval_s": cold["eval_s"][0] if cold["eval_s"] else None,
        "later_eval_s": cold["eval_s"][1:],
        "other_reward_first_iteration_s": result["same_process_other_reward"]["iteration_s"][0],
        "warm_process_first_iteration_since_start_s": result["warm_process"][
            "first_iteration_since_process_start_s"
        ],
    }
    for k, v in result["summary"].items():
        print(f"{k}: {v}", flush=True)
    record = {"config": {**vars(args), "cache": str(cache)}, "results": result}
    common.write_result("compile-once" + ("-smoke" if args.quick else ""), record)
    return record


if __name__ == "__main__":
    main()
