"""One DASS-guided design iteration of a pipeline preset, timed from a cold and from a warm start:
B_rl (its guide collected from the in-place expert, then the guided PPO run) and its compression B,
as experiments.pipeline runs them.

    python -m benchmarks.design_iteration             # GPU: the gpu preset (target: 180 s warm)
    python -m benchmarks.design_iteration --quick     # smoke run: the cpu-smoke preset
    python -m benchmarks.design_iteration --preset gpu-newton2   # a variant of the gpu preset

Each phase is a fresh process on one persistent compilation cache that starts empty: the cold
phase fills it, the warm phase runs the same stages again into a new folder. Stage A (compressing
the in-place expert, not part of B's design iteration) is copied from the shipped run
(docs/pipeline-<preset>/A) where there is one, else run and timed apart. Per phase: process start
to B done, each stage's wall time (its stage.json), and the PPO run's compile, training and
evaluation totals (its metrics.jsonl); the guide's collection is B_rl's wall time less its PPO run,
of which guide_set_s the guide set itself; and each program's trace, lowering and compile (or
cache load) seconds (common.CompileLog), which say where a warm start's host time goes.
Writes benchmarks/results/design-iteration-<device>.json. Where one process may not run both
phases (a device call limit), run them as two sittings on one kept cache:

    python -m benchmarks.design_iteration --phases cold --cache /tmp/di-cache
    python -m benchmarks.design_iteration --phases warm --cache /tmp/di-cache   # merges the cold row

Phases `cold-unstored` and `warm-unstored` (not run by default) are the same two with the traced
programs neither stored nor read (DASS_MJX_PROGRAM_STORE=0): the same card's baseline for what
dass_mjx.program_store saves (`--phases cold warm cold-unstored warm-unstored`, in that order,
or in sittings on the kept cache). Each cold phase starts from an emptied cache. Phase
`warm-not-ahead`, after `cold`, is the warm phase with B_rl's PPO programs loaded once its guide is
collected rather than while it is (Pipeline(compile_ahead=False)): the same card's baseline for
what design.compile_ahead saves.
"""

from __future__ import annotations

import time

T_PROCESS = time.perf_counter()  # before jax is imported: a cold start's imports are in the time

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

TAG = "DESIGN_ITERATION "
STAGES = ("A", "B_rl", "B")  # the pipeline's order up to B; B_rl and B are the design iteration
PHASES = ("cold", "warm", "warm-not-ahead", "cold-unstored", "warm-unstored")
DEFAULT_PHASES = ("cold", "warm")
COLD = ("cold", "cold-unstored")  # each starts from an empty cache
# The same two phases with the traced programs neither stored nor read (dass_mjx.program_store):
# the same card's baseline for what they save. A cold phase of its own fills the cache with the
# programs as jax.jit lowers them, which the stored ones are not.
UNSTORED = {phase: {"DASS_MJX_PROGRAM_STORE": "0"} for phase in ("cold-unstored", "warm-unstored")}
TARGET_WARM_S = 180.0  # the time-to-walk issue's target for one guided design iteration
GPU_PRESETS = ("gpu", "gpu-newton2")  # the gpu preset and its variants that change only the physics


def parse_args(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="the cpu-smoke preset (a smoke run)")
    parser.add_argument(
        "--preset",
        default="gpu",
        choices=GPU_PRESETS,
        help="the gpu preset or a variant of it (its result file is named after the variant)",
    )
    parser.add_argument(
        "--phases",
        nargs="+",
        choices=PHASES,
        default=list(DEFAULT_PHASES),
        help="run only these; with --cache, `--phases cold` then `--phases warm` split the run in two "
        "sittings (a device call limit), the second merging into the first's result file",
    )
    parser.add_argument(
        "--cache",
        type=Path,
        help="the persistent compilation cache to use and keep (default: a new one, removed after); "
        "emptied before a cold phase",
    )
    parser.add_argument("--phase", choices=PHASES, help=argparse.SUPPRESS)  # one phase's process
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if not set(COLD) & set(args.phases) and not (
        args.cache and args.cache.is_dir() and any(args.cache.iterdir())
    ):
        parser.error("a warm phase alone needs --cache: the folder an earlier cold phase filled")
    return args


def preset_of(args) -> str:
    return "cpu-smoke" if args.quick else args.preset


def base_preset(preset: str) -> str:
    from dass_mjx.presets.pipeline import VARIANTS

    return VARIANTS.get(preset, (preset, {}))[0]


def ppo_totals(run_dir: Path) -> dict:
    """The PPO run's totals from its last metrics record (train.train's compile_s, train_s, ...)."""
    from dass_mjx import train

    last = train.read_metrics(run_dir / "metrics.jsonl")[-1]
    return {k: last.get(k) for k in ("iteration", "compile_s", "train_s", "eval_s_total", "wall_s")}


def timing_guides(pipeline, seconds: dict) -> None:
    """Pipeline.stage_guide timed per stage folder: the guide's collection (or load) and its save."""
    original = pipeline.Pipeline.stage_guide

    def timed(stage_dir, make_guide):
        start = time.perf_counter()
        guide = original(stage_dir, make_guide)
        seconds[Path(stage_dir).name] = time.perf_counter() - start
        return guide

    pipeline.Pipeline.stage_guide = staticmethod(timed)


def phase(args) -> dict:
    from benchmarks import common
    from experiments import setup_jax

    programs = common.compile_log()  # every program's trace, lowering and compile (or cache load)
    setup_jax()
    from dass_mjx import pipeline, program_store

    guide_s: dict = {}
    timing_guides(pipeline, guide_s)
    preset, out = preset_of(args), args.out
    shipped = Path(__file__).resolve().parent.parent / "docs" / f"pipeline-{base_preset(preset)}" / "A"
    if shipped.is_dir():  # found done by the pipeline if its config still matches, else run again
        shutil.copytree(shipped, out / "A")
    run = pipeline.Pipeline(
        preset,
        out,
        pipeline.EXPERTS,
        log=lambda *a, **k: None,
        stop_after="B",
        rerun_changed=True,
        compile_ahead=args.phase != "warm-not-ahead",
    )
    try:
        run.run()
    except pipeline.StoppedAfter:
        pass
    stages = {
        name: {"skipped": run.records[name]["skipped"], "wall_s": run.records[name]["wall_s"]}
        for name in STAGES
    }
    ppo = ppo_totals(out / "B_rl" / "run")
    iteration_s = stages["B_rl"]["wall_s"] + stages["B"]["wall_s"]
    return {
        "since_process_start_s": time.perf_counter() - T_PROCESS,
        "stages": stages,
        "design_iteration_s": iteration_s,
        "parts": {
            "guide_collection_s": stages["B_rl"]["wall_s"] - ppo["wall_s"],
            # of which the guide set itself (collected and saved); the rest is the stage's own work
            "guide_set_s": guide_s.get("B_rl"),
            "ppo_s": ppo["wall_s"],
            # env construction, the initial state and its compile, before the first iteration
            "ppo_setup_s": ppo["wall_s"] - ppo["compile_s"] - ppo["train_s"] - ppo["eval_s_total"],
            "ppo_compile_s": ppo["compile_s"],
            "ppo_train_s": ppo["train_s"],
            "ppo_eval_s": ppo["eval_s_total"],
            "ppo_iterations": ppo["iteration"],
            "compression_s": stages["B"]["wall_s"],
        },
        "programs": programs.summary(),
        "program_store": program_store.enabled(),
        "compile_ahead": run.compile_ahead,
    }


def run_phase(args, name: str, cache: Path, out: Path) -> dict:
    from benchmarks import common

    extra = ["--phase", name, "--out", str(out), "--preset", args.preset] + (
        ["--quick"] if args.quick else []
    )
    return common.run_phase("benchmarks.design_iteration", extra, cache, TAG, UNSTORED.get(name, {}))


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.phase:
        print(TAG + json.dumps(phase(args)), flush=True)
        return {}
    from benchmarks import common

    common.print_device()
    variant = "" if args.quick or args.preset == "gpu" else f"-{args.preset}"
    name = "design-iteration" + ("-smoke" if args.quick else variant)
    config = {"preset": preset_of(args), "stages": list(STAGES)}
    path = common.result_path(name)
    # an earlier sitting's phases of the same config (--phases), unless this one runs them again
    earlier = json.loads(path.read_text()) if path.exists() and args.phases != list(DEFAULT_PHASES) else {}
    result = (
        {k: v for k, v in earlier.get("results", {}).items() if k in PHASES}
        if earlier.get("config") == config
        else {}
    )
    work = Path(tempfile.mkdtemp(prefix="design-iteration-"))
    try:
        cache = args.cache or work / "jax-cache"
        for each in args.phases:
            if each in COLD:
                shutil.rmtree(cache, ignore_errors=True)
            cache.mkdir(parents=True, exist_ok=True)
            result[each] = run_phase(args, each, cache, work / each)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    warm = result["warm"]["design_iteration_s"] if "warm" in result else None
    result["summary"] = {
        "cold_design_iteration_s": result["cold"]["design_iteration_s"] if "cold" in result else None,
        "warm_design_iteration_s": warm,
        "warm_not_ahead_design_iteration_s": result.get("warm-not-ahead", {}).get("design_iteration_s"),
        "cold_unstored_design_iteration_s": result.get("cold-unstored", {}).get("design_iteration_s"),
        "warm_unstored_design_iteration_s": result.get("warm-unstored", {}).get("design_iteration_s"),
        "target_warm_s": TARGET_WARM_S,
        # the target is the gpu preset's
        "met": None if args.quick or warm is None else warm <= TARGET_WARM_S,
    }
    for k, v in result["summary"].items():
        print(f"{k}: {v}", flush=True)
    record = {"config": config, "results": result}
    common.write_result(name, record)
    return record


if __name__ == "__main__":
    main()
