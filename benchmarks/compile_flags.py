"""Cold-start compile time against XLA's compile options: what of a run's first minutes the
compiler's effort buys. Each variant is a fresh process with an empty persistent cache that trains
the forward expert's gpu preset for a few iterations (benchmarks.compile_once's cold phase) under
the variant's environment, without evaluations; the row keeps its time to the first iteration,
the first iteration (the train program's compile) and the steady iteration.

    python -m benchmarks.compile_flags                                  # GPU: every variant
    python -m benchmarks.compile_flags --variants autotune-0 effort-low # some (and the default)
    python -m benchmarks.compile_flags --quick                          # smoke run on the CPU

Every invocation also runs the default, first, and gives each variant's times as ratios to that
default of the same invocation (one machine); invocations append to the device's file. A variant is
worth adopting only where its steady iteration stays as fast as the default's. A variant that XLA
refuses (a flag this jaxlib does not know aborts the process) is recorded with its error.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from benchmarks import compile_once

# name -> environment added to the process: XLA_FLAGS are appended to the caller's.
VARIANTS = {
    "default": {},
    # GEMM and convolution autotuning off: cuBLAS's heuristic choice, no timing runs at compile.
    "autotune-0": {"XLA_FLAGS": "--xla_gpu_autotune_level=0"},
    # The fusion autotuner (XLA's emitter against Triton's) off.
    "fusion-autotuner-off": {"XLA_FLAGS": "--xla_gpu_experimental_enable_fusion_autotuner=false"},
    # JAX's exec_time_optimization_effort in [-1, 1]: below 0 trades run time for compile time.
    "effort-low": {"JAX_EXEC_TIME_OPTIMIZATION_EFFORT": "-0.5"},
    # cuBLAS for every GEMM instead of Triton's, whose tilings the autotuner times at compile.
    "triton-gemm-off": {"XLA_FLAGS": "--xla_gpu_enable_triton_gemm=false"},
    # The train iteration compiled beside the env reset's program (dass_mjx.train.AheadIteration),
    # and one after the other: the default on a GPU is the first, on a CPU the second.
    "overlap-compiles": {"DASS_MJX_OVERLAP_COMPILES": "1"},
    "no-overlap": {"DASS_MJX_OVERLAP_COMPILES": "0"},
}
ITERATIONS = 3


def parse_args(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--variants", nargs="+", choices=sorted(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--quick", action="store_true", help="smoke run: compile_once's tiny CPU learner")
    parser.add_argument("--case", action="store_true", help=argparse.SUPPRESS)  # internal: one variant, here
    return parser.parse_args(argv)


def variant_env(base: dict, changes: dict) -> dict:
    """base with CHANGES: XLA_FLAGS appended to base's, anything else set."""
    env = dict(base)
    for key, value in changes.items():
        env[key] = f"{env.get(key, '')} {value}".strip() if key == "XLA_FLAGS" else value
    return env


def run_variant(name: str, quick: bool) -> dict:
    """The variant's cold process: its timings, or the error it stopped with."""
    from benchmarks import common

    cache = Path(tempfile.mkdtemp()) / "jax-cache"  # empty: a cold start
    cache.mkdir(parents=True)
    env = variant_env({**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache)}, VARIANTS[name])
    cmd = [sys.executable, "-m", "benchmarks.compile_flags", "--case"] + (["--quick"] if quick else [])
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    shutil.rmtree(cache.parent, ignore_errors=True)
    run = common.last_tagged(proc.stdout.splitlines(), compile_once.TAG)
    row = {"variant": name, "env": VARIANTS[name]}
    if proc.returncode or run is None:
        return {**row, "error": f"rc {proc.returncode}: {(proc.stderr or proc.stdout)[-800:]}"}
    return {
        **row,
        "to_first_iteration_s": run["first_iteration_since_process_start_s"],
        "first_iteration_s": run["iteration_s"][0],
        "steady_iteration_s": min(run["iteration_s"][1:]),
        "steps_per_s_last": run["steps_per_s_last"],
        "programs": run["programs"],
    }


def case(quick: bool) -> dict:
    """In the variant's process: the forward expert's preset for ITERATIONS, no evaluation."""
    import dataclasses

    cfg = compile_once.config(argparse.Namespace(quick=quick, iterations=ITERATIONS))
    return compile_once.timed_run(dataclasses.replace(cfg, eval_every=0), Path(tempfile.mkdtemp()))


def with_ratios(rows: list[dict]) -> list[dict]:
    """Each measured row with its times as ratios to the default row's."""
    base = next((r for r in rows if r["variant"] == "default" and "error" not in r), None)
    out = []
    for r in rows:
        if base is not None and "error" not in r:
            r = dict(r)
            for key in ("to_first_iteration_s", "first_iteration_s", "steady_iteration_s"):
                r[key.removesuffix("_s") + "_vs_default"] = r[key] / base[key]
        out.append(r)
    return out


def main(argv=None) -> dict:
    args = parse_args(argv)
    from dass_mjx import xla_cpu

    xla_cpu.configure()  # before the first JAX computation; the variants' processes inherit it
    if args.case:
        print(compile_once.TAG + json.dumps(case(args.quick)), flush=True)
        return {}
    from benchmarks import common

    info = common.print_device()
    name = "compile-flags" + ("-smoke" if args.quick else "")
    path = common.result_path(name, info=info)
    earlier = json.loads(path.read_text())["runs"] if path.exists() and not args.quick else []
    variants = ["default"] + [v for v in args.variants if v != "default"]
    rows: list[dict] = []
    for variant in variants:
        rows.append(run_variant(variant, args.quick))
        print(json.dumps(rows[-1]), flush=True)
        run = {"git_commit": info.get("git_commit"), "rows": with_ratios(rows)}
        record = {
            "config": {
                "expert": "forward",
                "preset": "cpu-smoke" if args.quick else "gpu",
                "iterations": ITERATIONS,
            },
            "runs": earlier + [run],
        }
        common.write_result(name, record)  # after every variant: a lost machine keeps the finished ones
    return record


if __name__ == "__main__":
    main()
