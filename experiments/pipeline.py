"""The paper's design process (Fig. 3), policies A to F, end to end and resumable:

    python -m experiments.pipeline --preset cpu-smoke --out results/pipeline
    python -m experiments.pipeline --preset cpu --out results/pipeline-cpu        # hours on a CPU
    python -m experiments.pipeline --preset gpu --out results/pipeline-gpu [--time-budget-s 1500]

The stages, A to F and the report, are the table of dass_mjx.stages (what each one does, reads and
records); dass_mjx.pipeline runs them over --out, one folder per stage with stage.json = its config
and outputs: a stage whose recorded config matches and whose outputs exist is skipped, a changed
one reruns, and since a stage's config holds the checksums of the files it reads, everything
downstream of a changed file reruns. The report (dass_mjx.report) keeps each policy's measures in
--out/measures/ (keyed by the policy file and the evaluation settings), and --measure-finished
measures every finished policy ahead of the report, e.g. on a CPU while a GPU trains the next
stage, and writes their report into --out/report-finished.

Sittings: with --time-budget-s the run stops once that much wall-clock has passed, at the training
checkpoint of the stage it is in (every 20 PPO iterations), and exits with code 75; the same command
continues from there. With --stop-after STAGE it stops (also with code 75) once that stage is done,
so the PPO stages can run on a GPU and the distillation and compressions on a CPU (a stage's
record names the device it ran on). The gpu preset needs about an hour of H100 time (7 PPO stages
of 100 iterations of 8192 robots at ~78k steps/s, 210 s each, plus per stage 60-140 s of guide
collection and compile, and the compressions and the report): sittings.
A run moves between machines without its DASS datasets (dataset.npz, guide.npz: no later stage
reads them and a rerun of their stage rebuilds them): the stage folders' stage.json and policy.npz
mark the finished stages, and the pending stage's run/ (portable checkpoints in the gpu preset)
continues it.

Scale (the presets: dass_mjx.presets.pipeline): gpu is the paper's (3000 guide tuples per speed,
600 per compression speed, 0.08 m/s grid, 300-step collections, 400-step evaluations). cpu-smoke
keeps every stage but shrinks them: a 0.4 m/s grid, 60 tuples, 40-step rollouts, 10 PPO iterations
of 16 robots, and one DASS set size for every guided run, so that one compiled program serves them
(MJX programs take minutes to compile on a CPU; the persistent compilation cache makes a rerun
fast). cpu is for a machine without a GPU: the paper's tuple counts and evaluation length with 32
robots, 300 PPO iterations and a 0.2 m/s grid (hours on 2 cores, in sittings: the same
--time-budget-s applies).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Literal

from dass_mjx import design
from dass_mjx.cli_checks import require_preset
from dass_mjx.pipeline import EXPERTS, Pipeline, SittingOver
from dass_mjx.presets.pipeline import PRESETS, TOO_SMALL_TO_WALK, check_preset
from dass_mjx.report import INTERIM, MEASURES
from dass_mjx.stages import STAGE_NAMES
from experiments import setup_jax

SITTING_OVER_EXIT = 75  # EX_TEMPFAIL: the sitting ended before the report; rerun to continue


@dataclasses.dataclass
class Args:
    preset: str = "cpu-smoke"
    out: Path = Path("results/pipeline")
    in_place: Path = EXPERTS["in_place"]
    forward: Path = EXPERTS["forward"]
    backward: Path = EXPERTS["backward"]
    fast: Path = EXPERTS["fast"]
    time_budget_s: float | None = (
        None  # end this sitting after this long (at a checkpoint); rerun to continue
    )
    stop_after: Literal[STAGE_NAMES] | None = None  # end this sitting once this stage is done (or found done)
    measure_finished: bool = False  # only measure (and report) the finished policies (no training), then stop
    report_kept: bool = False  # with --measure-finished: report the measures already kept, measuring none
    # Run again the stages of --out made with another config (preset, input files): their folders are
    # moved aside (NAME.replaced-K), never deleted. Without it such a stage stops the run, named.
    rerun_changed: bool = False


def main(args: Args) -> dict:
    if args.report_kept and not args.measure_finished:
        raise SystemExit("--report-kept reports without measuring: it goes with --measure-finished")
    setup_jax()
    check_preset(require_preset("--preset", args.preset, PRESETS))
    if args.preset in TOO_SMALL_TO_WALK:
        print(TOO_SMALL_TO_WALK[args.preset], flush=True)
    experts = {
        "in_place": args.in_place,
        "forward": args.forward,
        "backward": args.backward,
        "fast": args.fast,
    }
    missing = [str(p) for p in experts.values() if not Path(p).is_file()]
    if missing:
        raise SystemExit(f"expert files not found: {missing}")
    if args.time_budget_s is not None and args.time_budget_s <= 0:
        raise SystemExit(f"--time-budget-s must be > 0, got {args.time_budget_s}")
    try:
        run = Pipeline(
            args.preset,
            args.out,
            experts,
            time_budget_s=args.time_budget_s,
            stop_after=args.stop_after,
            rerun_changed=args.rerun_changed,
        )
        if args.measure_finished:
            refs = run.measure_finished(measure=not args.report_kept)
            done = "reported the kept measures of" if args.report_kept else "measured"
            print(
                f"{done} {len(refs)} finished policies in {args.out / MEASURES}: {' '.join(refs)}; "
                f"their report: {args.out / INTERIM}/summary.md"
            )
            return {"measured": refs}
        summary = run.run()
    except SittingOver as stop:
        print(f"{stop}; {stop.hint}", flush=True)
        raise SystemExit(SITTING_OVER_EXIT) from None
    except design.StageChanged as changed:
        raise SystemExit(str(changed)) from None
    print(json.dumps(summary, indent=1))
    print(f"wrote {args.out}/report/summary.md")
    return summary


if __name__ == "__main__":
    from experiments import parse_cli

    main(parse_cli(Args))
