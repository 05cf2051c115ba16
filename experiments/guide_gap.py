"""How far policies stray from B_rl's guide, the DASS tuples of the in-place expert at 0 m/s:
python -m experiments.guide_gap --out docs/pipeline-gpu --stages expert:in_place B_rl B_finetune
python -m experiments.guide_gap --out docs/pipeline-gpu --stages B_rl cpu=results/pipeline-cpu/B_rl/policy.npz

DASS holds a policy to the expert's actions at the guide's states only. This asks whether a guided
policy that stopped stepping did so through states the guide does not cover. The guide set is
collected again as the B_rl stage collects it (same preset, expert and seed). Then each policy
(NAME or NAME=PATH, as in experiments.stage_report) walks at 0 m/s without action noise, its own
states collected like DASS tuples, and three numbers are measured:

  guide_loss     the DASS loss on the guide: mean over tuples of |mu(s) - a_expert|^2 (10 motors)
  own_gap        the same loss on the policy's own states, relabelled by the expert's actions
                 (what a DAgger step would train on)
  distance       distance of each own state to the nearest guide state, in the expert's normalized
                 observation units (its running statistics): median and 90th percentile

The expert's own row is the reference: its guide_loss is 0 by construction (the guide's actions are
its mean actions) and its distance is that of noise-free states to the noisy guide's.
Prints JSON; --json-out also writes it, with the command. --relabel-out writes the guide together
with one policy's own states labelled by the expert: a guide set that covers where it went; with
--guide GUIDE.npz (such a file) the next round aggregates onto it, as DAgger does.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

from dass_mjx import dass, design, networks, provenance, supervised
from dass_mjx import pipeline as pl
from dass_mjx.cli_checks import refuse_overwriting_inputs
from dass_mjx.stages import STAGE
from experiments.stage_report import measure_each, open_run, policy_files, policy_of

EXPERT = "expert:in_place"


@dataclasses.dataclass
class Args:
    out: Path  # the pipeline run's folder (its B stages)
    stages: tuple[str, ...]
    preset: str = "gpu"
    seed: int = 100  # of the policies' own walks (the guide's is the B_rl stage's)
    json_out: Path | None = None
    # Write the guide plus the one policy's own states labelled by the expert (DAgger aggregation),
    # a DASS set for `experiments.iterate --dataset`.
    relabel_out: Path | None = None
    guide: Path | None = None  # a guide set file (an earlier --relabel-out) instead of B_rl's, re-collected


def walk(run: pl.Pipeline, policy: networks.Policy, seed: int) -> dass.Dataset:
    """The policy's own states at 0 m/s without action noise, as many as the guide has, with its actions."""
    return design.collect_grid(
        run.probe, lambda s: policy, (0.0,), run.p.guide_per_speed, run.p.collection, seed, action_std=0.0
    )


def gap(guide: dass.Dataset, expert: networks.Policy, policy: networks.Policy, own: dass.Dataset) -> dict:
    """own: the policy's walk, its actions recorded; the expert's loss on it is the policy's own_gap."""
    unit = lambda obs: np.asarray(networks.normalize(obs, expert.normalizer))  # noqa: E731
    dist = design.nearest_distance(unit(own.obs), unit(guide.obs))
    return {
        "guide_loss": supervised.policy_loss(policy, guide.obs, guide.action),
        "own_gap": supervised.policy_loss(expert, own.obs, own.action),
        "distance_median": float(np.median(dist)),
        "distance_p90": float(np.percentile(dist, 90)),
        "own_tuples": len(own),
    }


def relabelled(own: dass.Dataset, expert: networks.Policy, policy_ref: str) -> dass.Dataset:
    """The policy's own states with the expert's actions (DAgger's labels), marked as such."""
    return dass.relabelled(own, expert, {"mode": "relabelled", "states_of": policy_ref, "labels_of": EXPERT})


def main(args: Args) -> dict:
    if args.guide is not None and not args.guide.is_file():
        raise SystemExit(f"--guide {args.guide}: no such file")
    if args.relabel_out is not None and len(args.stages) != 1:
        raise SystemExit(f"--relabel-out takes the states of one policy, got --stages {list(args.stages)}")
    inputs = {"--guide": args.guide, **policy_files(args.stages)}
    refuse_overwriting_inputs({"--json-out": args.json_out, "--relabel-out": args.relabel_out}, inputs)
    if args.json_out is not None and args.relabel_out is not None:
        refuse_overwriting_inputs({"--json-out": args.json_out}, {"--relabel-out": args.relabel_out})
    run, refs = open_run(args.out, args.stages, args.preset)
    guide = run.guide_set(STAGE["B_rl"]) if args.guide is None else dass.load_dataset(args.guide)
    expert = run.padded(EXPERT)
    result = {
        "command": " ".join(["python -m experiments.guide_gap", *sys.argv[1:]]),
        "preset": args.preset,
        "device": provenance.device_description(),
        "guide_tuples": len(guide),
    }

    def measure(name, path):
        policy = policy_of(run, name, path)
        own = walk(run, policy, args.seed)
        if args.relabel_out is not None:
            aggregated = dass.union([guide, relabelled(own, expert, args.stages[0])])
            dass.save_dataset(args.relabel_out, aggregated, {"command": result["command"]})
        return gap(guide, expert, policy, own)

    return measure_each(result, refs, measure, args.json_out)


if __name__ == "__main__":
    from experiments import parse_cli

    main(parse_cli(Args))
