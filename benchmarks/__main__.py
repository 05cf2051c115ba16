"""Every benchmark, then SUMMARY.md:

    python -m benchmarks                    # full sizes for this backend (GPU: hours of compile-free
                                            # work are minutes; CPU: tens of minutes)
    python -m benchmarks --quick            # smoke run, tiny sizes, into a new temporary folder
    python -m benchmarks --quick --results-dir /tmp/bench   # smoke results there (CI does this)
    python -m benchmarks --only physics training            # a subset

physics, env_overhead and training run here (each writes its JSON); DASS collection and
compression run through benchmarks.dass.main; the numpy policy latency runs as a subprocess,
since it pins its process to one core. The timestep study is not part of the suite (it is a model
study, not a throughput figure): run `python -m benchmarks.timestep_study` on its own. Nor is time
to walk (minutes of GPU training per seed): `python -m benchmarks.time_to_walk --seeds 0 1 2`.

A smoke run never writes into benchmarks/results: its numbers are not results, and some of its
benchmarks (dass, policy_latency) and the summary (SUMMARY.md, scaling.png) write under the names
of the committed files. Without --results-dir it writes into a new temporary folder (printed);
--results-dir benchmarks/results with --quick is refused.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks import common
from dass_mjx import xla_cpu

SUITE = ("physics", "env_overhead", "training", "dass", "policy_latency")

# Quick sizes share shapes where they can: physics' batch-2, 30-step rollout is the raw rollout
# env_overhead times (2 control steps x 15 substeps), so with a persistent compilation cache it
# compiles once.
QUICK_ARGV = {
    "physics": ["--quick", "--batch-sizes", "2", "--nsteps", "30"],
    "env_overhead": ["--quick"],
    "training": ["--quick", "--in-process"],
}


def run_physics(quick: bool):
    from benchmarks import physics

    return physics.main(QUICK_ARGV["physics"] if quick else [])


def run_env_overhead(quick: bool):
    from benchmarks import env_overhead

    return env_overhead.main(QUICK_ARGV["env_overhead"] if quick else [])


def run_training(quick: bool):
    from benchmarks import training

    return training.main(QUICK_ARGV["training"] if quick else [])


def run_dass(quick: bool):
    from benchmarks import dass

    args = dass.Args()
    if quick:
        args = dass.Args(
            batch_sizes=(2,), steps=4, speeds=(0.4,), compress_tuples=8, max_iterations=50, repeats=1
        )
    return dass.main(args)


def run_policy_latency(quick: bool):
    cmd = [sys.executable, "-m", "benchmarks.policy_latency"] + (["--quick"] if quick else [])
    subprocess.run(cmd, check=True, env=os.environ.copy())  # results dir travels in the environment


RUNNERS = {
    "physics": run_physics,
    "env_overhead": run_env_overhead,
    "training": run_training,
    "dass": run_dass,
    "policy_latency": run_policy_latency,
}


def cache_compiles() -> None:
    """Quick runs keep compiled programs on disk (as the tests do, same directory), so a rerun
    skips the MJX compiles; a cache the caller configured wins. Full runs are left alone: their
    compile times are results."""
    import jax

    if jax.config.jax_compilation_cache_dir or os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    jax.config.update(
        "jax_compilation_cache_dir", os.environ.get("DASS_MJX_JAX_CACHE", "/tmp/dass-mjx-jax-cache")
    )
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def parse_args(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--quick", action="store_true", help="tiny sizes: checks that every benchmark still runs"
    )
    parser.add_argument("--results-dir", type=Path, default=None, help="default benchmarks/results")
    parser.add_argument("--only", nargs="+", choices=SUITE, default=list(SUITE))
    return parser.parse_args(argv)


def smoke_results_dir(results_dir: Path | None) -> Path:
    """Where a --quick run writes: the folder asked for, else a new temporary one; never the
    committed benchmarks/results."""
    if results_dir is None:
        return Path(tempfile.mkdtemp(prefix="dass-mjx-bench-quick-"))
    if results_dir.resolve() == common.RESULTS_DIR.resolve():
        raise SystemExit(
            f"--results-dir {results_dir} with --quick: a smoke run would overwrite the committed "
            "results there; give another folder or leave --results-dir out (a temporary folder)"
        )
    return results_dir


def main(argv=None) -> dict:
    """Runs the chosen benchmarks in order, then the summary; returns {benchmark: wall seconds}."""
    args = parse_args(argv)
    if args.quick:
        args.results_dir = smoke_results_dir(args.results_dir)
        print(f"smoke run: results go to {args.results_dir}", flush=True)
    if args.results_dir is not None:
        os.environ[common.RESULTS_DIR_ENV] = str(args.results_dir)  # write_result and subprocesses read it
    xla_cpu.configure()  # before the first JAX computation (dass_mjx.xla_cpu)
    if args.quick:
        cache_compiles()
    walls = {}
    for name in args.only:
        print(f"=== {name}", flush=True)
        t0 = time.perf_counter()
        RUNNERS[name](args.quick)
        walls[name] = time.perf_counter() - t0
        print(f"=== {name}: {walls[name]:.1f} s", flush=True)
    from benchmarks import summary

    summary.write_summary(common.results_dir())
    return walls


if __name__ == "__main__":
    main()
