"""Side by side against one at a time, on one card in one process, at the gpu pipeline preset:
the DASS collection over the speed grid (design.collect_grid, each speed served by its shipped
expert: SPEEDS_PER_CALL speeds per call, padded, against one per call) and the report's episodes
over the grid (design.episodes_at_many of the four shipped experts stacked, against one at a
time). The pipeline runs side by side on an accelerator only (design.side_by_side).

    python -m benchmarks.side_by_side [--eval-steps 100] [--repeats 1]

Each variant runs once to compile (first_s) and then `repeats` times (wall_s, the least); both
variants give the same tuples and episodes (tests/test_dass.py checks that), so the ratio is
the time the pipeline saves. Writes benchmarks/results/side-by-side-<device>.json.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks import common
from dass_mjx import xla_cpu


@dataclasses.dataclass
class Args:
    preset: str = "gpu"  # the pipeline preset whose collection shape, grid and evaluation batch are used
    eval_steps: int = 100  # control steps of each evaluation episode (the report's: the preset's eval_steps)
    repeats: int = 1


def timed(fn, repeats: int) -> dict:
    start = time.perf_counter()
    fn()
    first = time.perf_counter() - start
    walls = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        walls.append(time.perf_counter() - start)
    return {"first_s": first, "wall_s": min(walls), "walls_s": walls}


def main(args: Args) -> Path:
    if args.eval_steps < 1 or args.repeats < 1:
        raise ValueError(f"--eval-steps and --repeats must be >= 1, got {args.eval_steps}, {args.repeats}")
    xla_cpu.configure()  # before the first JAX computation (dass_mjx.xla_cpu)
    common.print_device()
    from dass_mjx import design, pipeline, stages

    run = pipeline.Pipeline(args.preset, Path(tempfile.mkdtemp()), pipeline.EXPERTS, log=lambda *_: None)
    p, grid = run.p, run.grid
    keep = p.compress_per_speed

    def collect():
        run.collect(stages.tracking_expert, grid, keep, seed=0)

    experts = [f"expert:{name}" for name in pipeline.EXPERTS]
    policies = [run.padded(r) for r in experts]
    speeds = np.repeat(np.asarray(grid, np.float32), p.eval_episodes)
    batch = 4 * p.eval_episodes

    rows, chosen = {}, design.speeds_per_call
    for name, per_call in (
        ("collection_one_speed_per_call", 1),
        ("collection_side_by_side", design.SPEEDS_PER_CALL),
    ):
        design.speeds_per_call = lambda n=per_call: n  # as on an accelerator: padded to a multiple of it
        try:
            rows[name] = {"speeds_per_call": per_call, **timed(collect, args.repeats)}
        finally:
            design.speeds_per_call = chosen
        print(name, rows[name], flush=True)
    evaluations = {
        "episodes_one_policy_at_a_time": lambda: [
            design.episodes_at(run.probe, q, speeds, batch, args.eval_steps) for q in policies
        ],
        "episodes_side_by_side": lambda: design.episodes_at_many(
            run.probe, policies, speeds, batch, args.eval_steps, stacked=True
        ),
    }
    for name, fn in evaluations.items():
        rows[name] = timed(fn, args.repeats)
        print(name, rows[name], flush=True)
    ratio = lambda a, b: rows[a]["wall_s"] / rows[b]["wall_s"]  # noqa: E731
    payload = {
        "config": {
            **dataclasses.asdict(args),
            "grid": list(grid),
            "collection": dataclasses.asdict(p.collection),
            "side_by_side_here": design.side_by_side(),  # what the pipeline does on this backend
            "tuples_per_speed": keep,
            "policies": experts,
            "episodes": len(speeds),
            "batch": batch,
        },
        "results": rows,
        "speedup": {
            "collection": ratio("collection_one_speed_per_call", "collection_side_by_side"),
            "episodes": ratio("episodes_one_policy_at_a_time", "episodes_side_by_side"),
        },
    }
    print("speedup", payload["speedup"], flush=True)
    return common.write_result("side-by-side", payload)


if __name__ == "__main__":
    import tyro

    main(tyro.cli(Args))
