"""The paper's design process (Fig. 3), policies A to F, as one table of stages in the order they
run (dass_mjx.pipeline runs it; `python -m experiments.pipeline` is its command):

  A           stepping-in-place expert compressed to (16, 16) with 600 DASS tuples at 0 m/s
  B_rl        stable-pelvis reward at 0 m/s, from scratch, guided by DASS tuples of the in-place expert
  B           B_rl compressed to (16, 16) with 600 tuples
  B_finetune  baseline: the in-place expert fine-tuned on the stable-pelvis reward, no DASS
  C_mid       stable pelvis over 0..0.8 m/s, guided by the in-place (0 m/s) and forward experts
  C_back      stable pelvis over -0.4..0 m/s, guided by the backward expert
  C_fast      stable pelvis over 0.8..1.2 m/s, guided by the fast expert
  C           C_mid, C_back, C_fast distilled into one policy for -0.4..1.2 m/s (DASS union)
  D           C compressed to (64, 64), 600 tuples per speed of the grid (0.08 m/s apart)
  D_sparse    the same from speeds 0.4 m/s apart
  E_rl        low joint accelerations only (joint_accel), guided by DASS tuples of D
  E           E_rl compressed to (64, 64)
  F           higher steps: stable pelvis + 20 x foot_lift (per gait cycle and foot, the metres its
              highest point falls short of 20 cm; the stable-pelvis term keeps it walking at the
              command), guided by DASS tuples of E
  report      robustness rows (Table I's four conditions) of every policy, stepping measure,
              figures, summary.md (dass_mjx.report)

Each stage is declared once (Stage): its kind (what running it does), the policies it reads, the
speeds its policy serves, its seed and its kind's settings. From the table come the run order, the
report's policies and their measures, the speeds each policy is measured at, and each stage's
config: the preset fields its kind reads (READS), the checksums of the policy files it reads and
its own spec. A stage whose recorded config matches and whose outputs exist is done; so a preset
field reruns only the stages that read it, and, through the checksums of their new files,
everything downstream of them.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Literal

from dass_mjx import design, provenance
from dass_mjx.design import Iteration
from dass_mjx.presets.pipeline import PRESETS, SPEED_RANGE, VARIANTS, Preset
from dass_mjx.reference import GAITS

STABLE = (("stable_pelvis", 1.0),)
IN_PLACE = "expert:in_place"
FAST_ABOVE = GAITS["fast"].speed_range[0]  # m/s: the fast gait (and so C_fast) serves the speeds above it
# F's weight: at E's 5 cm lift, 20 x 0.3 m short per 28-step cycle is about 0.2 per step against
# the stable-pelvis term's 0.75. (5 x foot_clearance, about 0.05 per step, and blind to lifts below
# 3 cm, left the gpu run's apex where E had it: docs/pipeline-gpu/F-touchdown.)
F_LIFT_WEIGHT = 20.0

# The preset fields each kind of stage reads; its config holds these and no others. (Collections
# run in the evaluation env, max(collection.steps, eval_steps) steps long: a collection ends first,
# so its tuples do not depend on eval_steps.)
_COLLECTS = ("collection", "pad_hidden")  # DASS tuples of padded policies
_FITS = ("validation", "sup_max_iterations", "sup_window")  # a supervised fit
_TRAINS = ("ppo", "iterations", "portable_checkpoints")  # a PPO run
READS = {
    "compress": (*_COLLECTS, "compress_per_speed", *_FITS),
    "distill": (*_COLLECTS, "guide_per_speed", *_FITS),
    "guided": (*_COLLECTS, "guide_per_speed", "guide_total", *_TRAINS),
    "fine_tune": _TRAINS,
    # the measures' episodes and the state sets; the grid of speed tracking and foot apex
    "report": (*_COLLECTS, "eval_episodes", "eval_steps", "grid_step"),
}

# A stage's speeds by name: the grid over SPEED_RANGE, or the part of it each of C's policies serves.
GRID_PARTS = {
    "grid": lambda s: True,
    "back": lambda s: s < 0,
    "mid": lambda s: 0 <= s <= FAST_ABOVE,
    "fast": lambda s: s > FAST_ABOVE,
}


@dataclasses.dataclass(frozen=True)
class Stage:
    """One stage of the design process.

    kind: compress (a supervised student of one policy), guided (a design iteration from scratch,
    guided by DASS tuples of its inputs), fine_tune (a design iteration continuing its input, no
    DASS), distill (one student of several policies) or report.
    inputs: the policies it reads ('expert:NAME' or a stage). Where there are several, each labels
    the speeds it serves (its own speeds). The report's are the policies it measures.
    speeds: the speeds its policy serves and is measured at: '0' (0 m/s), 'sparse' (SPEED_RANGE
    at the preset's sparse_step) or a GRID_PARTS name; collect_at, when set, the speeds its
    tuples come from instead."""

    name: str
    kind: Literal["compress", "guided", "fine_tune", "distill", "report"]
    inputs: tuple[str, ...]
    speeds: str | None = None
    seed: int | None = None
    hidden: tuple[int, ...] | None = None  # a student's size (a distillation: the PPO actor's)
    iteration: Iteration | None = None  # a design iteration's reward, speeds and DASS settings
    collect_at: str | None = None
    measures: tuple[str, ...] = ()  # the report's measures of its policy besides its robustness row


_POLICY_STAGES = (
    Stage("A", "compress", (IN_PLACE,), "0", seed=1, hidden=(16, 16)),
    Stage("B_rl", "guided", (IN_PLACE,), "0", seed=2, measures=("stepping",),
          iteration=Iteration(STABLE, (0.0, 0.0))),
    Stage("B", "compress", ("B_rl",), "0", seed=3, hidden=(16, 16), measures=("stepping", "states")),
    Stage("B_finetune", "fine_tune", (IN_PLACE,), "0", seed=4, measures=("stepping",),
          iteration=Iteration(STABLE, (0.0, 0.0), dass_weight=0.0, fine_tune=True)),
    # each part's command range is that of the gait whose expert guides it
    Stage("C_mid", "guided", (IN_PLACE, "expert:forward"), "mid", seed=5,
          iteration=Iteration(STABLE, GAITS["forward"].speed_range)),
    Stage("C_back", "guided", ("expert:backward",), "back", seed=6,
          iteration=Iteration(STABLE, GAITS["backward"].speed_range)),
    Stage("C_fast", "guided", ("expert:fast",), "fast", seed=7,
          iteration=Iteration(STABLE, GAITS["fast"].speed_range)),
    Stage("C", "distill", ("C_mid", "C_back", "C_fast"), "grid", seed=8, measures=("tracking",)),
    Stage("D", "compress", ("C",), "grid", seed=9, hidden=(64, 64), measures=("tracking", "states")),
    Stage("D_sparse", "compress", ("C",), "grid", seed=10, hidden=(64, 64), measures=("tracking",),
          collect_at="sparse"),
    Stage("E_rl", "guided", ("D",), "grid", seed=11,
          iteration=Iteration((("joint_accel", 1.0),), SPEED_RANGE, min_reward=None)),
    Stage("E", "compress", ("E_rl",), "grid", seed=12, hidden=(64, 64), measures=("apex", "states")),
    Stage("F", "guided", ("E",), "grid", seed=13, measures=("apex",),
          iteration=Iteration(STABLE + (("foot_lift", F_LIFT_WEIGHT),), SPEED_RANGE, min_reward=None)),
)  # fmt: skip
# The experts the report measures beside the stages' policies, with their measures besides the
# robustness row: the in-place expert, where B and B_finetune start, measured as they are.
REPORTED_EXPERTS = {IN_PLACE: ("stepping", "states")}
POLICY_STAGES = tuple(s.name for s in _POLICY_STAGES)  # those that make a policy.npz
REPORT_POLICIES = (*REPORTED_EXPERTS, *POLICY_STAGES)
STAGES = (*_POLICY_STAGES, Stage("report", "report", REPORT_POLICIES))  # in the order they run
STAGE = {s.name: s for s in STAGES}
STAGE_NAMES = tuple(STAGE)


def is_policy_ref(ref: str) -> bool:
    """REF names a policy: 'expert:NAME' or a stage that writes one."""
    return ref.startswith("expert:") or ref in POLICY_STAGES


def measures_of(ref: str) -> tuple[str, ...]:
    """The report's measures of policy REF: its robustness row and those its declaration names."""
    return ("robustness", *(REPORTED_EXPERTS[ref] if ref in REPORTED_EXPERTS else STAGE[ref].measures))


def measured_refs(kind: str) -> tuple[str, ...]:
    """The report's policies that get measure KIND, in the report's order."""
    return tuple(r for r in REPORT_POLICIES if kind in measures_of(r))


# ---------------------------------------------------------------------------------------------
# Speeds


def grid(p: Preset) -> tuple[float, ...]:
    """The speeds of the preset's grid over SPEED_RANGE."""
    return design.speed_grid(*SPEED_RANGE, p.grid_step)


def speed_set(name: str, p: Preset) -> tuple[float, ...]:
    """The speeds a stage names (Stage.speeds, Stage.collect_at) at the preset's grids."""
    if name == "0":
        return (0.0,)
    if name == "sparse":
        return design.speed_grid(*SPEED_RANGE, p.sparse_step)
    return tuple(s for s in grid(p) if GRID_PARTS[name](s))


def tracking_expert(s: float) -> str:
    """The shipped expert whose gait serves speed s."""
    return "expert:" + (
        "in_place" if s == 0 else "backward" if s < 0 else "forward" if s <= FAST_ABOVE else "fast"
    )


def speeds_of(ref: str, p: Preset) -> tuple[float, ...]:
    """The speeds policy REF serves: a stage's declared speeds, an expert's those of the grid its gait serves."""
    if not is_policy_ref(ref):  # an unknown name must not fall back to the whole grid
        raise ValueError(
            f"{ref!r} is neither a stage with a policy ({', '.join(POLICY_STAGES)}) nor 'expert:NAME'"
        )
    if ref.startswith("expert:"):
        return tuple(s for s in grid(p) if tracking_expert(s) == ref)
    return speed_set(STAGE[ref].speeds, p)


def collect_speeds(stage: Stage, p: Preset) -> tuple[float, ...]:
    """The speeds a stage collects its tuples at."""
    return speed_set(stage.collect_at or stage.speeds, p)


def hidden_of(stage: Stage, p: Preset) -> tuple[int, ...]:
    """A student's hidden sizes: the stage's, else (a distillation) those of the preset's PPO actor."""
    return stage.hidden or p.ppo.actor_hidden


def source_at(stage: Stage, s: float, p: Preset) -> str:
    """Which of the stage's inputs labels its tuples at speed s: its one input, or the one that serves s."""
    if len(stage.inputs) == 1:
        return stage.inputs[0]
    serving = [ref for ref in stage.inputs if s in speeds_of(ref, p)]
    if len(serving) != 1:
        raise ValueError(f"stage {stage.name}: {len(serving)} of its inputs {stage.inputs} serve {s} m/s")
    return serving[0]


# ---------------------------------------------------------------------------------------------
# Configs


def iteration_of(stage: Stage, preset: str) -> Iteration:
    """The stage's design iteration under the preset's variant (the paper's method otherwise)."""
    changes = VARIANTS.get(preset, (None, {}))[1].get(stage.name, {})
    return dataclasses.replace(stage.iteration, **changes)


def spec(stage: Stage, preset: str) -> dict:
    """The stage's own part of its config: what the table and the preset's speeds make of it."""
    p = PRESETS[preset]
    if stage.kind == "report":
        return {"policies": list(stage.inputs)}
    if stage.kind in ("compress", "distill"):
        return {"hidden": list(hidden_of(stage, p)), "speeds": collect_speeds(stage, p), "seed": stage.seed}
    guide = {"guide_speeds": collect_speeds(stage, p)} if stage.kind == "guided" else {}
    return {"iteration": iteration_of(stage, preset).spec(), **guide, "seed": stage.seed}


def config(stage: Stage, preset: str, checksums: dict[str, str]) -> dict:
    """What the stage's stage.json records and compares: the preset fields its kind reads, the
    checksums of its input files (by ref) and its spec."""
    fields = dataclasses.asdict(PRESETS[preset])
    return {
        "preset": {k: fields[k] for k in READS[stage.kind]},
        "inputs": checksums,
        "stage": spec(stage, preset),
    }


def upgraded(saved: dict, stage: Stage, preset: str) -> dict | None:
    """A config recorded in the form before configs held only the preset fields their stage reads,
    in today's form; None for a config of another form. That form held the whole preset and no
    seed (nor B_rl's guide speeds), which the code fixed then as the table does now: the upgraded
    config has the saved preset's fields the stage reads, the saved inputs and spec, and what the
    saved spec lacks from the stage's spec at PRESET."""
    fields = saved.get("preset")
    if not isinstance(fields, dict) or set(fields) <= set(READS[stage.kind]):
        return None
    return {
        "preset": {k: fields[k] for k in READS[stage.kind] if k in fields},
        "inputs": saved.get("inputs"),
        "stage": {**spec(stage, preset), **saved.get("stage", {})},
    }


def upgrade_records(stage_dir: Path, stage: Stage, preset: str, log=print) -> None:
    """Rewrite the stage folder's records of the older form (its stage.json, its pending.json) in
    today's form (upgraded); design.run_stage then compares them as any other."""
    for name, key in ((design.STAGE_FILE, "config"), (design.PENDING_FILE, None)):
        path = stage_dir / name
        if not path.is_file():
            continue
        record = design.read_record(path)
        config = upgraded(record.get(key, {}) if key else record, stage, preset)
        if config is not None:
            text = json.dumps({**record, key: config} if key else config, indent=1, default=str)
            provenance.write_text_atomic(path, text)
            log(f"[{stage.name}] {name}: its config in the per-stage form")
