"""Measure finished stages of a pipeline run that is still in progress (its report stage comes last):
python -m experiments.stage_report --out docs/pipeline-gpu --stages expert:in_place B_rl B B_finetune
python -m experiments.stage_report --out docs/pipeline-gpu --stages B_rl B_rl=results/B_rl-r1/policy.npz

A stage given as NAME=PATH measures the policy file PATH as stage NAME would be measured (at its
speeds): a policy trained outside the pipeline, compared on equal terms. NAME must be one of the
pipeline's stages or an expert, since it decides the speeds.

For each stage (or 'expert:NAME'), at the speeds it was trained on, the report's two measures: the
gait (foot lift per gait cycle, pelvis angular velocity, falls, speed, tracking; 4 x episodes robots
at once, as the report's stepping measure) and the robustness row (Table I's four conditions,
`episodes` each). --accel-speeds adds the RMS motor acceleration of the deterministic policy at
each of those speeds (what E rewards; the report has it at 0 m/s):

    python -m experiments.stage_report --out docs/pipeline-gpu --stages D E --measures accel \
        --accel-speeds -0.4 0 0.4 0.8 1.2

Prints JSON; --json-out also writes it, with the command.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from dass_mjx import design, networks, provenance
from dass_mjx import pipeline as pl
from dass_mjx.cli_checks import refuse_overwriting_inputs, require_finite, require_positive, require_preset
from dass_mjx.presets.pipeline import PRESETS
from dass_mjx.stages import POLICY_STAGES, is_policy_ref
from experiments import setup_jax


@dataclasses.dataclass
class Args:
    out: Path  # the pipeline run's folder
    stages: tuple[str, ...]
    preset: str = "gpu"
    episodes: int = 16  # per robustness condition
    json_out: Path | None = None
    measures: tuple[str, ...] = ("gait", "robustness")  # any of gait, robustness, accel
    accel_speeds: tuple[float, ...] = (0.0,)  # m/s, for the accel measure


MEASURES = ("gait", "robustness", "accel")


def measure(
    run: pl.Pipeline,
    name: str,
    episodes: int,
    path: Path | None = None,
    measures=("gait", "robustness"),
    accel_speeds=(0.0,),
) -> dict:
    """Stage or expert NAME at its speeds; its policy read from PATH when given."""
    policy = policy_of(run, name, path)
    speeds = run.speeds_of(name)
    batch, steps = 4 * episodes, run.p.eval_steps
    out = {"speeds": list(speeds)}
    if "gait" in measures:
        out["gait"] = design.gait_measures(
            design.episodes_at(run.probe, policy, np.resize(speeds, batch), batch, steps)
        )
    if "robustness" in measures:
        out["robustness"] = design.robustness_row(run.probe, policy, episodes, steps, speeds)
    if "accel" in measures:
        out["motor_accel_rms"] = {str(float(s)): motor_accel_at(run, policy, s) for s in accel_speeds}
    return out


def motor_accel_at(run: pl.Pipeline, policy: networks.Policy, speed: float) -> float:
    """RMS motor acceleration (rad/s^2) of the deterministic policy's states at one speed command,
    collected as the report collects its state sets."""
    states = design.collect_grid(
        run.probe,
        lambda s: policy,
        (float(speed),),
        run.p.collection.per_call,
        run.p.collection,
        99,
        action_std=0.0,
    )
    return design.motor_accel_rms(states, run.probe.cfg.control_dt)


def policy_of(run: pl.Pipeline, name: str, path: Path | None) -> networks.Policy:
    """Stage or expert NAME's policy (padded to the run's evaluation size), or the file PATH's."""
    if path is None:
        return run.padded(name)
    return networks.pad_policy(networks.load_policy(path)[0], run.p.pad_hidden)


def open_run(out: Path, stages, preset: str) -> tuple[pl.Pipeline, dict]:
    """The run's Pipeline and the parsed refs, once every ref names a finished stage, a shipped
    expert or an existing file (checked before JAX starts)."""
    require_preset("--preset", preset, PRESETS)
    refs = {ref: _parse(ref) for ref in stages}
    missing = [ref for ref, (name, path) in refs.items() if not _finished(out, name, path, pl.EXPERTS)]
    if missing:
        raise SystemExit(
            f"not finished stages (no stage.json under {out}), unknown experts or missing "
            f"policy files: {missing}"
        )
    setup_jax()
    return pl.Pipeline(preset, out, pl.EXPERTS), refs


def _parse(ref: str) -> tuple[str, Path | None]:
    """'NAME' or 'NAME=PATH'."""
    name, _, path = ref.partition("=")
    return name, Path(path) if path else None


def _finished(out: Path, name: str, path: Path | None, experts: dict) -> bool:
    return path.is_file() if path is not None else pl.is_finished(out, name, experts)


def policy_files(stages) -> dict[str, Path]:
    """The policy files that NAME=PATH refs name, by ref (inputs no output may overwrite)."""
    return {f"--stages {ref}": path for ref in stages if (path := _parse(ref)[1]) is not None}


def main(args: Args) -> dict:
    require_positive("--episodes", args.episodes)
    bad = [m for m in args.measures if m not in MEASURES]
    if bad or not args.measures:
        raise SystemExit(f"--measures {' '.join(args.measures)}: expected some of {' '.join(MEASURES)}")
    require_finite("--accel-speeds", *args.accel_speeds)
    refuse_overwriting_inputs({"--json-out": args.json_out}, policy_files(args.stages))
    unknown = [ref for ref in args.stages if not is_policy_ref(_parse(ref)[0])]
    if unknown:  # NAME sets the speeds a policy is measured at, so it must be a stage or an expert
        raise SystemExit(
            f"not a stage ({', '.join(POLICY_STAGES)}) or expert:NAME: {unknown}; "
            f"measure a policy file as a stage with STAGE=PATH, e.g. F=runs/F-w1/policy.npz"
        )
    run, refs = open_run(args.out, args.stages, args.preset)
    result = {
        "command": " ".join(["python -m experiments.stage_report", *sys.argv[1:]]),
        "preset": args.preset,
        "episodes": args.episodes,
        "eval_steps": run.p.eval_steps,
        "device": provenance.device_description(),
    }
    return measure_each(
        result,
        refs,
        lambda name, path: measure(run, name, args.episodes, path, args.measures, args.accel_speeds),
        args.json_out,
    )


def measure_each(
    result: dict, refs: dict, measure_one: Callable[[str, Path | None], dict], json_out: Path | None
) -> dict:
    """result["stages"][ref] = measure_one(name, path) for each ref, printed as it comes (a long run
    shows its progress); then the whole result printed as JSON and written to json_out."""
    result["stages"] = {}
    for ref, (name, path) in refs.items():
        result["stages"][ref] = measure_one(name, path)
        print(ref, json.dumps(result["stages"][ref]), file=sys.stderr, flush=True)
    if json_out:
        provenance.write_text_atomic(json_out, json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    from experiments import parse_cli

    main(parse_cli(Args))
