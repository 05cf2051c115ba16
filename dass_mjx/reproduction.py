"""The paper's claims, one by one: what the paper says, what we measured, and whether it holds.

Each claim reads its figures from committed result files (`sources`) and tests them against a
threshold written as a small expression over those figures. `build()` gives the table that
docs/reproduction.json holds; a test rebuilds it from the same files, so the table cannot drift
from its data. Only numpy-free JSON reading here: the table is cheap to check.
"""

from __future__ import annotations

import ast
import dataclasses
import json
import math
import operator
from collections.abc import Callable
from pathlib import Path

SCHEMA_VERSION = 1
ROOT = Path(__file__).resolve().parent.parent

TABLE1 = "docs/table1/results.json"
FIGURE4 = "docs/table1/figure4.json"
DISTILL = "docs/distill/results.json"
PIPELINE = "docs/pipeline-gpu/report/results.json"
# The gpu-relabel variant: one relabelling round in each iteration a tracking policy guides, and
# F's guide weight falling from 10 to 1.
RELABEL = "docs/pipeline-gpu-relabel/report/results.json"
RELABELLING = "one DAgger-style relabelling round halfway through each guided iteration (gpu-relabel)"
WEIGHT_SCHEDULE = "F's guide weight falling from 10 to 1 over its run, in the gpu-relabel run"
# gpu-relabel with three rounds in B_rl's run (at iterations 25, 50 and 75), and the same design
# iteration run apart from the pipeline (experiments.iterate --relabel-rounds 3), measured by
# experiments.stage_report beside the expert
RELABEL_B3 = "docs/pipeline-gpu-relabel-b3/report/results.json"
RELABELLING_B3 = "three DAgger-style relabelling rounds in B_rl's run (gpu-relabel-b3)"
APART_B3 = "docs/pipeline-gpu-relabel/checks/B_rl-r3/measures.json"
RELABELLING_APART_B3 = (
    "three DAgger-style relabelling rounds in B_rl's run (experiments.iterate --relabel-rounds 3)"
)
ACCEL = "docs/pipeline-gpu/accel.json"  # experiments.stage_report --measures accel, over E's range
ACCEL_RELABEL = "docs/pipeline-gpu-relabel/accel.json"
CONDITIONS = ("no_noise", "action_noise_0.1", "pelvis_mass_+20%", "push_50N")
PERTURBED = CONDITIONS[1:]
COND = {"no_noise": "no_noise", "action_noise_0.1": "noise", "pelvis_mass_+20%": "mass", "push_50N": "push"}
# C's and D's commands for the speed-range claim (-0.2 lies between two grid speeds: both count)
RANGE_SPEEDS = ("-0.4", "-0.24", "-0.16", "0.0", "0.4", "0.8", "1.2")


class ReproductionError(ValueError):
    """A threshold is malformed or a figure is not finite."""


class NotMeasured(ReproductionError):
    """A source file is missing or lacks a figure a claim reads."""


# ---------------------------------------------------------------------------------------------
# Thresholds: comparisons and arithmetic over named figures, nothing else.

_OPS = {
    ast.Add: operator.add,
    ast.Sub: operator.sub,
    ast.Mult: operator.mul,
    ast.Div: operator.truediv,
    ast.USub: operator.neg,
    ast.Lt: operator.lt,
    ast.LtE: operator.le,
    ast.Gt: operator.gt,
    ast.GtE: operator.ge,
    ast.Eq: operator.eq,
}
_FUNCS = {"abs": abs, "min": min, "max": max}


def evaluate_threshold(expression: str, values: dict[str, float]) -> bool:
    """True where the expression holds for these figures. It may use the figures' names, numbers,
    + - * /, comparisons (chained too), and/or/not, and abs/min/max."""

    def ev(node):
        if isinstance(node, ast.Expression):
            return ev(node.body)
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)):
            return node.value
        if isinstance(node, ast.Name):
            if node.id not in values:
                raise ReproductionError(
                    f"threshold {expression!r} names {node.id!r}, not one of {sorted(values)}"
                )
            return values[node.id]
        if isinstance(node, ast.BinOp) and type(node.op) in _OPS:
            return _OPS[type(node.op)](ev(node.left), ev(node.right))
        if isinstance(node, ast.UnaryOp) and type(node.op) in _OPS:
            return _OPS[type(node.op)](ev(node.operand))
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not):
            return not ev(node.operand)
        if isinstance(node, ast.BoolOp):
            parts = [ev(v) for v in node.values]
            return all(parts) if isinstance(node.op, ast.And) else any(parts)
        if isinstance(node, ast.Compare) and all(type(op) in _OPS for op in node.ops):
            left, ok = ev(node.left), True
            for op, right_node in zip(node.ops, node.comparators):
                right = ev(right_node)
                ok, left = ok and _OPS[type(op)](left, right), right
            return ok
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Name)
            and node.func.id in _FUNCS
            and not node.keywords
        ):
            return _FUNCS[node.func.id](*(ev(a) for a in node.args))
        raise ReproductionError(f"threshold {expression!r}: {ast.dump(node)[:60]} is not allowed")

    try:
        tree = ast.parse(expression, mode="eval")
    except SyntaxError as err:
        raise ReproductionError(f"threshold {expression!r} is not an expression: {err.msg}") from err
    result = ev(tree)
    if not isinstance(result, bool):
        raise ReproductionError(f"threshold {expression!r} gives {result!r}, not true or false")
    return result


# ---------------------------------------------------------------------------------------------
# Reading figures


class Sources:
    """The committed result files, each read once; every figure is looked up by its path of keys,
    with an error naming the file and the key that is missing."""

    def __init__(self, root: Path = ROOT):
        self.root = Path(root)
        self._cache: dict[str, dict] = {}

    def read(self, name: str) -> dict:
        if name not in self._cache:
            path = self.root / name
            try:
                self._cache[name] = json.loads(path.read_text())
            except FileNotFoundError as err:
                raise NotMeasured(f"{name}: missing (a claim reads it)") from err
            except json.JSONDecodeError as err:
                raise NotMeasured(f"{name}: not JSON ({err})") from err
        return self._cache[name]

    def get(self, name: str, *keys) -> float:
        node = self.read(name)
        for i, key in enumerate(keys):
            if not isinstance(node, dict) or key not in node:
                raise NotMeasured(f"{name}: no {'/'.join(map(str, keys[: i + 1]))}")
            node = node[key]
        return float(node)

    def table1(self, row: str, key: str) -> float:
        """A Table I figure of one row: the mean over seeds of each seed's value."""
        per_seed = self.read(TABLE1).get("per_seed")
        if not per_seed:
            raise NotMeasured(f"{TABLE1}: no per_seed results")
        if any(row not in seed or key not in seed[row] for seed in per_seed):
            raise NotMeasured(f"{TABLE1}: row {row!r} lacks {key!r} in a seed")
        return sum(float(seed[row][key]) for seed in per_seed) / len(per_seed)

    def distill_speeds(self) -> list[str]:
        return sorted(self.read(DISTILL)["per_seed"][0]["distilled"], key=float)

    def distill(self, who: str, speed: str, key: str) -> float:
        per_seed = self.read(DISTILL)["per_seed"]
        return sum(float(s[who][speed][key]) for s in per_seed) / len(per_seed)


# ---------------------------------------------------------------------------------------------
# The claims


@dataclasses.dataclass(frozen=True)
class Claim:
    id: str
    claim: str
    paper: str
    # over the names `figures` returns, written before the run it checks (or built from the
    # source's own grid where the claim is per speed)
    threshold: str | Callable[[Sources], str]
    sources: tuple[str, ...]
    figures: Callable[[Sources], dict[str, float]]
    mechanism: str = "paper"
    note: str = ""  # what the figures mean
    tried: tuple[str, ...] = ()  # the ids of the rows that try this claim's target beyond the paper


def _row(src: Sources, prefix: str, row: str) -> dict[str, float]:
    out = {f"{prefix}_{COND[c]}": src.table1(row, c) for c in CONDITIONS}
    out.update({f"{prefix}_falls_{COND[c]}": src.table1(row, f"{c}/fall_rate") for c in CONDITIONS})
    return out


def _expert_and(row: str, prefix: str) -> Callable[[Sources], dict[str, float]]:
    def figures(src: Sources) -> dict[str, float]:
        out = _row(src, "expert", "expert") | _row(src, prefix, row)
        out[f"{prefix}_train_loss"] = src.table1(row, "train_loss")
        out[f"{prefix}_validation_loss"] = src.table1(row, "validation_loss")
        return out

    return figures


def _compare_rows(a: str, pa: str, b: str, pb: str) -> Callable[[Sources], dict[str, float]]:
    def figures(src: Sources) -> dict[str, float]:
        fa, fb = _row(src, pa, a), _row(src, pb, b)
        return {
            f"{pa}_perturbed": sum(fa[f"{pa}_{COND[c]}"] for c in PERTURBED) / 3,
            f"{pb}_perturbed": sum(fb[f"{pb}_{COND[c]}"] for c in PERTURBED) / 3,
        }

    return figures


def _every_condition(prefix: str, kind: str) -> str:
    """'<prefix>_<condition> >= 0.9 * expert_<condition>' (kind 'reward') or falls <= 0.1 (kind
    'falls') for every condition, joined by 'and'."""
    if kind == "reward":
        return " and ".join(f"{prefix}_{c} >= 0.9 * expert_{c}" for c in COND.values())
    return " and ".join(f"{prefix}_falls_{c} <= 0.1" for c in COND.values())


def _keeps_robustness(prefix: str) -> str:
    """The 600-tuple target for a row: its reward and its falls in every condition."""
    return _every_condition(prefix, "reward") + " and " + _every_condition(prefix, "falls")


def _mean_falls(src: Sources, row: str) -> float:
    """A Table I row's fall rate, the mean over the four conditions."""
    return sum(src.table1(row, f"{c}/fall_rate") for c in CONDITIONS) / len(CONDITIONS)


# Where a B measure's figures sit: in a pipeline report (results.json), or in the file
# experiments.stage_report --json-out writes for policies measured apart.
_REPORT = (lambda name: ("stepping_0ms", name), lambda name: ("robustness", name))
_STAGE_REPORT = (lambda name: ("stages", name, "gait"), lambda name: ("stages", name, "robustness"))


def _stepping(
    stage: str, report: str = PIPELINE, key: str | None = None, layout=_REPORT
) -> Callable[[Sources], dict[str, float]]:
    """The B figures of STAGE (named KEY in REPORT, default STAGE) beside the in-place expert's."""
    gait, robustness = layout
    named = (("expert", "expert:in_place"), (stage, key or stage))

    def figures(src: Sources) -> dict[str, float]:
        out = {}
        for who, name in named:
            out[f"{who}_lift_m"] = src.get(report, *gait(name), "foot_lift_per_cycle_m")
            out[f"{who}_angvel"] = src.get(report, *gait(name), "pelvis_angvel")
        for c in CONDITIONS:
            for who, name in named:
                out[f"{who}_falls_{COND[c]}"] = src.get(report, *robustness(name), c, "fall_rate")
        return out

    return figures


def _b_target(stage: str) -> str:
    return f"{stage}_lift_m >= expert_lift_m and {stage}_angvel <= 0.85 * expert_angvel and " + " and ".join(
        f"{stage}_falls_{c} <= expert_falls_{c} + 0.05" for c in COND.values()
    )


def _speed_key(speed: str) -> str:
    return speed.replace("-", "m").replace(".", "_")


def _speed_range(stage: str, report: str = PIPELINE) -> Callable[[Sources], dict[str, float]]:
    def figures(src: Sources) -> dict[str, float]:
        out = {}
        for v in RANGE_SPEEDS:
            out[f"speed_{_speed_key(v)}"] = src.get(report, "speed_tracking", stage, v, "speed")
            out[f"falls_{_speed_key(v)}"] = src.get(report, "speed_tracking", stage, v, "fall_rate")
        return out

    return figures


SPEED_RANGE_THRESHOLD = " and ".join(
    f"abs(speed_{_speed_key(v)} - {float(v)}) <= max(0.1, 0.2 * abs({float(v)})) and falls_{_speed_key(v)} <= 0.05"
    for v in RANGE_SPEEDS
)


def _grid_error(src: Sources, stage: str, report: str) -> float:
    grid = src.read(report).get("speed_tracking", {}).get(stage)
    if not grid:
        raise NotMeasured(f"{report}: no speed_tracking/{stage}")
    return sum(abs(float(r["speed"]) - float(v)) for v, r in grid.items()) / len(grid)


DENSE_VS_SPARSE_THRESHOLD = "D_speed_error <= C_speed_error + 0.05 and D_sparse_speed_error >= D_speed_error"


def _dense_and_sparse(report: str = PIPELINE) -> Callable[[Sources], dict[str, float]]:
    def figures(src: Sources) -> dict[str, float]:
        return {f"{s}_speed_error": _grid_error(src, s, report) for s in ("C", "D", "D_sparse")}

    return figures


def _distilled(src: Sources) -> dict[str, float]:
    out = {}
    for v in src.distill_speeds():
        k = _speed_key(v)
        out[f"expert_tracking_{k}"] = src.distill("experts", v, "tracking")
        out[f"distilled_tracking_{k}"] = src.distill("distilled", v, "tracking")
        out[f"distilled_falls_{k}"] = src.distill("distilled", v, "fall_rate")
    return out


def _distill_threshold(src: Sources) -> str:
    return " and ".join(
        f"distilled_tracking_{k} >= expert_tracking_{k} - 0.05 and distilled_falls_{k} <= 0.05"
        for k in map(_speed_key, src.distill_speeds())
    )


def _apex(report: str = PIPELINE) -> Callable[[Sources], dict[str, float]]:
    def figures(src: Sources) -> dict[str, float]:
        out = {f"{stage}_apex_m": src.get(report, "foot_apex_m", stage) for stage in ("E", "F")}
        for stage in ("E", "F"):
            out[f"{stage}_falls"] = max(
                src.get(report, "robustness", stage, c, "fall_rate") for c in CONDITIONS
            )
        return out

    return figures


def _accel_at_0(report: str = PIPELINE) -> Callable[[Sources], dict[str, float]]:
    def figures(src: Sources) -> dict[str, float]:
        return {f"{stage}_accel": src.get(report, "motor_accel_rms_0ms", stage) for stage in ("D", "E")}

    return figures


def _accel_over_speeds(path: str = ACCEL) -> Callable[[Sources], dict[str, float]]:
    def figures(src: Sources) -> dict[str, float]:
        return {
            f"{stage}_accel_{_speed_key(v)}": src.get(path, "stages", stage, "motor_accel_rms", v)
            for v in _accel_speeds(src, path)
            for stage in ("D", "E")
        }

    return figures


def _accel_speeds(src: Sources, path: str) -> list[str]:
    return sorted(src.read(path).get("stages", {}).get("E", {}).get("motor_accel_rms", {}), key=float)


def _accel_threshold(path: str = ACCEL) -> Callable[[Sources], str]:
    def threshold(src: Sources) -> str:
        speeds = _accel_speeds(src, path)
        if not speeds:
            raise NotMeasured(f"{path}: no stages/E/motor_accel_rms")
        return " and ".join(f"E_accel_{k} <= 0.85 * D_accel_{k}" for k in map(_speed_key, speeds))

    return threshold


def _figure4(src: Sources) -> dict[str, float]:
    return {
        "dass_knee_std_rad": src.get(FIGURE4, "dass", "angle_std_rad"),
        "bc_knee_std_rad": src.get(FIGURE4, "bc", "angle_std_rad"),
    }


CLAIMS: tuple[Claim, ...] = (
    Claim(
        "table1-600-16x16",
        "600 DASS tuples compress the stepping-in-place expert into (16, 16) and keep its robustness",
        "600 samples, (16, 16): 394.24 no noise, 388.66 / 375.03 / 363.56 under noise / mass / push "
        "(expert 394.53 / 389.82 / 378.32 / 367.28)",
        _keeps_robustness("s600"),
        (TABLE1,),
        _expert_and("600 samples", "s600"),
        note="the issue's target: >= 90 % of the expert's cumulative reward and at most 10 % falls in every condition",
        tried=(
            "table1-600-relabelled",
            "table1-600-relabelled-perturbed",
            "table1-relabelling-beats-more-tuples",
        ),
    ),
    Claim(
        "table1-600-relabelled",
        "600 DASS tuples plus one round of on-policy relabelling (600 more) into (16, 16) keep the "
        "expert's robustness",
        "not in the paper; its 600-sample (16, 16) row: 394.24 no noise, 388.66 / 375.03 / 363.56 "
        "under noise / mass / push",
        _keeps_robustness("relab"),
        (TABLE1,),
        _expert_and("600 DASS + rounds", "relab"),
        mechanism="one round of on-policy relabelling (the student walks with the expert's noise, "
        "the expert labels its states)",
        note="the 600-tuple target, with the tuples of one relabelling round added (1200 in all); "
        "table1-relabelling-beats-more-tuples compares it with 1200 plain DASS tuples",
    ),
    Claim(
        "table1-600-relabelled-perturbed",
        "The same with the relabelled states visited under the four robustness conditions",
        "not in the paper (see table1-600-relabelled)",
        _keeps_robustness("prelab"),
        (TABLE1,),
        _expert_and("600 DASS + perturbed rounds", "prelab"),
        mechanism="one round of on-policy relabelling, the student walking under the four conditions",
    ),
    Claim(
        "table1-relabelling-beats-more-tuples",
        "Relabelling, not the extra tuples alone, is what makes the relabelled student fall less",
        "not in the paper: the control of table1-600-relabelled",
        "relab_falls <= same_size_falls - 0.05",
        (TABLE1,),
        lambda src: {
            "relab_falls": _mean_falls(src, "600 DASS + rounds"),
            # presets.compress.SAME_SIZE_ROW (named here: this module reads JSON only, no jax)
            "same_size_falls": _mean_falls(src, "DASS, relabelled size"),
        },
        mechanism="one round of on-policy relabelling, against as many plain DASS tuples",
        note="falls: the mean fall rate over the four conditions; the control row has as many DASS "
        "tuples (no relabelling) as the relabelled row fits",
    ),
    Claim(
        "table1-300-vs-600",
        "300 tuples compress less robustly than 600",
        "300 samples: 366.53 / 350.36 / 346.27 under noise / mass / push, each below 600's",
        "s300_perturbed < s600_perturbed",
        (TABLE1,),
        _compare_rows("300 samples", "s300", "600 samples", "s600"),
        note="mean cumulative reward over the three perturbed conditions",
    ),
    Claim(
        "table1-512x512-overfits",
        "(512, 512) overfits 600 tuples (validation loss far above training) yet stays as robust as the expert",
        "training 6.00e-6, validation 5.45e-4 (90x); 394.36 / 389.49 / 371.65 / 351.52",
        "big_validation_loss >= 10 * big_train_loss and " + _every_condition("big", "reward"),
        (TABLE1,),
        _expert_and("(512, 512)", "big"),
    ),
    Claim(
        "table1-8x8-too-small",
        "(8, 8) is too small to hold the skill",
        "92.52 no noise (expert 394.53)",
        "small_no_noise < 0.5 * expert_no_noise",
        (TABLE1,),
        _expert_and("(8, 8)", "small"),
    ),
    Claim(
        "table1-bc-fails",
        "Tuples collected without noise (behaviour cloning) do not make a walking student",
        "66.19 no noise (expert 394.53)",
        "bc_no_noise < 0.5 * expert_no_noise",
        (TABLE1,),
        _expert_and("no noise", "bc"),
    ),
    Claim(
        "figure4-dass-visits-more",
        "DASS (the expert's own noise) visits states around the limit cycle; behaviour cloning stays near it",
        "Fig. 4: the BC dataset's left knee lies on the limit cycle, DASS's spreads around it",
        "dass_knee_std_rad >= 2 * bc_knee_std_rad",
        (FIGURE4,),
        _figure4,
        note="spread: standard deviation of the left knee angle among tuples of the same reference phase",
    ),
    Claim(
        "distill-three-experts",
        "The in-place, forward and backward experts distil into one (64, 64) policy with 600 tuples each",
        "one (64, 64) policy that masters all three tasks",
        _distill_threshold,
        (DISTILL,),
        _distilled,
        note="at every evaluated speed: tracking within 0.05 of the expert's, at most 5 % falls",
    ),
    Claim(
        "B-finetune-forgets",
        "Fine-tuning the expert on the stable-pelvis reward forgets stepping (the robot stands still)",
        "Fig. 5 / text: fine-tuning learns to stand still",
        "B_finetune_lift_m < 0.5 * expert_lift_m",
        (PIPELINE,),
        _stepping("B_finetune"),
    ),
    Claim(
        "B-dass-steps-smoother",
        "DASS-guided learning on the new reward keeps stepping in place with a steadier pelvis (B_rl)",
        "Fig. 5: stepping kept, pelvis angular velocity markedly lower",
        _b_target("B_rl"),
        (PIPELINE,),
        _stepping("B_rl"),
        note="the issue's target: foot lift >= the expert's, pelvis angular velocity <= 0.85 x, "
        "falls <= the expert's + 5 points in every condition; one round after a whole run, then trained "
        "again (B_rl-r1, outside the pipeline): docs/pipeline-gpu/README.md",
        tried=(
            "B-dass-steps-smoother-relabelled",
            "B-dass-steps-smoother-relabelled-3-rounds",
            "B-dass-steps-smoother-relabelled-3-rounds-apart",
        ),
    ),
    Claim(
        "B-compressed-steps-smoother",
        "B_rl compressed into (16, 16) by 600 DASS tuples (policy B) keeps that",
        "Policy B: steps in place with a markedly smoother motion",
        _b_target("B"),
        (PIPELINE,),
        _stepping("B"),
        tried=("B-compressed-steps-smoother-relabelled", "B-compressed-steps-smoother-relabelled-3-rounds"),
    ),
    Claim(
        "C-speed-range",
        "One policy (C) walks from -0.4 to 1.2 m/s on command",
        "C: unified policy walking at -0.4 to 1.2 m/s (1.14 m/s on the treadmill)",
        SPEED_RANGE_THRESHOLD,
        (PIPELINE,),
        _speed_range("C"),
        note="mean speed within 0.1 m/s or 20 % of the command at each speed, at most 5 % falls",
        tried=("C-speed-range-relabelled",),
    ),
    Claim(
        "D-speed-range",
        "C compressed into (64, 64) at 0.08 m/s increments (D) keeps the range",
        "D: 0.8 m/s on the physical robot",
        SPEED_RANGE_THRESHOLD,
        (PIPELINE,),
        _speed_range("D"),
        tried=("D-speed-range-relabelled",),
    ),
    Claim(
        "D-vs-D_sparse",
        "D compresses C without losing its speed tracking; D_sparse (0.4 m/s increments) "
        "is similar but less responsive",
        "D_sparse: similar capabilities, less responsive to commanded changes in speed",
        DENSE_VS_SPARSE_THRESHOLD,
        (PIPELINE,),
        _dense_and_sparse(),
        note="speed error: mean |speed - command| over C's grid",
        tried=("D-vs-D_sparse-relabelled",),
    ),
    # The same design targets with relabelling; the paper's method is the rows above.
    Claim(
        "B-dass-steps-smoother-relabelled",
        "B_rl keeps stepping in place with a steadier pelvis when its guide grows by one round of "
        "relabelling (its own states, labelled by the in-place expert)",
        "not in the paper; its Fig. 5: stepping kept, pelvis angular velocity markedly lower",
        _b_target("B_rl"),
        (RELABEL,),
        _stepping("B_rl", RELABEL),
        mechanism=RELABELLING,
        note="the target of B-dass-steps-smoother",
    ),
    Claim(
        "B-compressed-steps-smoother-relabelled",
        "The relabelled B_rl compressed into (16, 16) by 600 DASS tuples (policy B) keeps that",
        "not in the paper; its policy B: steps in place with a markedly smoother motion",
        _b_target("B"),
        (RELABEL,),
        _stepping("B", RELABEL),
        mechanism=RELABELLING,
    ),
    Claim(
        "C-speed-range-relabelled",
        "C walks from -0.4 to 1.2 m/s on command when C_mid, C_back and C_fast each relabel once",
        "not in the paper; its C: -0.4 to 1.2 m/s",
        SPEED_RANGE_THRESHOLD,
        (RELABEL,),
        _speed_range("C", RELABEL),
        mechanism=RELABELLING,
        note="the target of C-speed-range",
    ),
    Claim(
        "D-speed-range-relabelled",
        "D, compressed from the relabelled run's C, keeps the range",
        "not in the paper; its D: 0.8 m/s on the physical robot",
        SPEED_RANGE_THRESHOLD,
        (RELABEL,),
        _speed_range("D", RELABEL),
        mechanism=RELABELLING,
    ),
    Claim(
        "D-vs-D_sparse-relabelled",
        "D compresses the relabelled run's C without losing its speed tracking; D_sparse is less responsive",
        "not in the paper; its D_sparse: similar capabilities, less responsive",
        DENSE_VS_SPARSE_THRESHOLD,
        (RELABEL,),
        _dense_and_sparse(RELABEL),
        mechanism=RELABELLING,
        note="speed error: mean |speed - command| over C's grid",
    ),
    Claim(
        "B-dass-steps-smoother-relabelled-3-rounds",
        "B_rl keeps stepping in place with a steadier pelvis when three rounds of relabelling in "
        "its run (at iterations 25, 50 and 75) grow its guide",
        "not in the paper; its Fig. 5: stepping kept, pelvis angular velocity markedly lower",
        _b_target("B_rl"),
        (RELABEL_B3,),
        _stepping("B_rl", RELABEL_B3),
        mechanism=RELABELLING_B3,
        note="the target of B-dass-steps-smoother",
    ),
    Claim(
        "B-dass-steps-smoother-relabelled-3-rounds-apart",
        "B_rl with three relabelling rounds keeps that in a second run of the same design "
        "iteration, apart from the pipeline (experiments.iterate)",
        "not in the paper; its Fig. 5: stepping kept, pelvis angular velocity markedly lower",
        _b_target("B_rl"),
        (APART_B3,),
        _stepping("B_rl", APART_B3, "B_rl=results/B_rl-r3/policy.npz", _STAGE_REPORT),
        mechanism=RELABELLING_APART_B3,
        note="same seed, its own guide collection and GPU run: a second sample of the same design "
        "iteration; its (16, 16) student by Table I's cpu recipe: docs/pipeline-gpu-relabel/checks/B_rl-r3/compressed",
    ),
    Claim(
        "B-compressed-steps-smoother-relabelled-3-rounds",
        "The three-round B_rl compressed into (16, 16) by 600 DASS tuples (policy B) keeps that",
        "not in the paper; its policy B: steps in place with a markedly smoother motion",
        _b_target("B"),
        (RELABEL_B3,),
        _stepping("B", RELABEL_B3),
        mechanism=RELABELLING_B3,
        note="the target of B-compressed-steps-smoother",
    ),
    Claim(
        "E-softer",
        "Optimizing for low joint accelerations (E) gives softer motion than D",
        "Fig. 6: smaller joint accelerations, softer and quieter contact",
        "E_accel <= 0.85 * D_accel",
        (PIPELINE,),
        _accel_at_0(),
        note="RMS motor acceleration at 0 m/s",
    ),
    Claim(
        "E-softer-over-its-range",
        "E's lower joint accelerations hold over its speed range, not at 0 m/s alone",
        "Fig. 6 (shown stepping in place); E is one policy for -0.4 to 1.2 m/s",
        _accel_threshold(),
        (ACCEL,),
        _accel_over_speeds(),
        note="RMS motor acceleration of the deterministic policy at each speed, the 0 m/s test at every one",
        tried=("E-softer-over-its-range-relabelled",),
    ),
    Claim(
        "F-higher-feet",
        "A foot-clearance reward guided by E's tuples lifts the feet to about 20 cm (F)",
        "F: feet lifted up to 20 cm (from 10 cm), good walking kept",
        "F_apex_m >= 0.15 and F_falls <= E_falls + 0.05",
        (PIPELINE,),
        _apex(),
        note="swing apex; falls: the worst robustness condition; F at w = 1 throughout, a run outside "
        "the pipeline: docs/pipeline-gpu/README.md",
        tried=("F-higher-feet-weight-schedule",),
    ),
    # E and F of the gpu-relabel run (their guides descend from its relabelled C)
    Claim(
        "E-softer-relabelled",
        "E of the relabelled run has softer motion than its D",
        "Fig. 6: smaller joint accelerations, softer and quieter contact",
        "E_accel <= 0.85 * D_accel",
        (RELABEL,),
        _accel_at_0(RELABEL),
        mechanism=RELABELLING,
        note="RMS motor acceleration at 0 m/s",
    ),
    Claim(
        "E-softer-over-its-range-relabelled",
        "E of the relabelled run keeps its lower joint accelerations over its speed range",
        "Fig. 6 (shown stepping in place); E is one policy for -0.4 to 1.2 m/s",
        _accel_threshold(ACCEL_RELABEL),
        (ACCEL_RELABEL,),
        _accel_over_speeds(ACCEL_RELABEL),
        mechanism=RELABELLING,
        note="RMS motor acceleration of the deterministic policy at each speed",
    ),
    Claim(
        "F-higher-feet-weight-schedule",
        "With its guide weight falling from 10 to 1 over its run, F lifts the feet to about 20 cm",
        "not in the paper (w = 10 throughout); its F: feet lifted up to 20 cm, good walking kept",
        "F_apex_m >= 0.15 and F_falls <= E_falls + 0.05",
        (RELABEL,),
        _apex(RELABEL),
        mechanism=WEIGHT_SCHEDULE,
        note="the target of F-higher-feet; swing apex; falls: the worst robustness condition",
    ),
)


def threshold_of(claim: Claim, src: Sources) -> str:
    return claim.threshold(src) if callable(claim.threshold) else claim.threshold


def _fmt(x: float) -> str:
    return f"{x:.4g}"


def entry(claim: Claim, src: Sources) -> dict:
    """One row of the table: the claim, the paper's figure, ours, the test and its outcome."""
    values = claim.figures(src)
    if not all(math.isfinite(v) for v in values.values()):
        raise ReproductionError(f"{claim.id}: a figure is not finite: {values}")
    threshold = threshold_of(claim, src)
    return {
        "id": claim.id,
        "claim": claim.claim,
        "paper": claim.paper,
        "ours": ", ".join(f"{k} {_fmt(v)}" for k, v in values.items()),
        "figures": values,
        "threshold": threshold,
        "holds": evaluate_threshold(threshold, values),
        "mechanism": claim.mechanism,
        "source": list(claim.sources),
        "note": claim.note,
        "tried": list(claim.tried),
    }


def build(root: Path = ROOT, claims: tuple[Claim, ...] = CLAIMS) -> dict:
    """The whole table from the committed files. A claim whose source is missing is listed with
    holds null and why, so the table says what is not measured yet."""
    src, rows = Sources(root), []
    for claim in claims:
        try:
            rows.append(entry(claim, src))
        except NotMeasured as err:
            rows.append(
                {
                    "id": claim.id,
                    "claim": claim.claim,
                    "paper": claim.paper,
                    "ours": None,
                    "figures": {},
                    "threshold": None,
                    "holds": None,
                    "mechanism": claim.mechanism,
                    "source": list(claim.sources),
                    "note": f"not measured: {err}",
                    "tried": list(claim.tried),
                }
            )
    return {"schema_version": SCHEMA_VERSION, "claims": rows}


def markdown(table: dict) -> str:
    """docs/reproduction.md: a readable page generated from the table."""
    rows = table["claims"]
    held = sum(r["holds"] is True for r in rows)
    lines = [
        "# The paper's claims, checked one by one",
        "",
        "Generated from docs/reproduction.json by `python -m experiments.reproduction`; every figure comes",
        "from the committed file in its source column, and a test recomputes each verdict from those files.",
        "",
        f"{held} of {len(rows)} claims hold.",
        "",
        "| id | claim | paper | holds | mechanism | source |",
        "|---|---|---|---|---|---|",
    ]
    verdict = {True: "yes", False: "**no**", None: "not measured"}
    holds = {r["id"]: r["holds"] for r in rows}
    for r in rows:
        lines.append(
            f"| {r['id']} | {r['claim']} | {r['paper']} | {verdict[r['holds']]} | {r['mechanism']} | "
            f"{', '.join(r['source'])} |"
        )
    lines += ["", "## Figures and tests", ""]
    for r in rows:
        lines += [
            f"### {r['id']}: {verdict[r['holds']]}",
            "",
            f"- ours: {r['ours']}",
            f"- test: `{r['threshold']}`",
        ]
        if r["note"]:
            lines.append(f"- note: {r['note']}")
        if r["tried"]:
            lines.append(
                "- tried beyond the paper: " + ", ".join(f"{t} ({verdict[holds[t]]})" for t in r["tried"])
            )
        lines.append("")
    return "\n".join(lines)


README_START, README_END = "<!-- claims:start (python -m experiments.reproduction) -->", "<!-- claims:end -->"


def readme_block(table: dict) -> str:
    """The README's short table of what holds (the full one is docs/reproduction.md)."""
    verdict = {True: "holds", False: "**does not hold**", None: "not measured"}
    rows = table["claims"]
    lines = [
        f"{sum(r['holds'] is True for r in rows)} of {len(rows)} of the paper's claims hold here; each row's "
        "figures, test and source file: [docs/reproduction.md](docs/reproduction.md).",
        "",
        "| claim | verdict |",
        "|---|---|",
    ]
    lines += [f"| {r['claim']} | {verdict[r['holds']]} |" for r in rows]
    return "\n".join(lines)


def with_readme_block(text: str, table: dict) -> str:
    """README text with its claims block replaced (an error if the markers are missing)."""
    if README_START not in text or README_END not in text:
        raise ReproductionError(f"README: no claims markers {README_START!r} ... {README_END!r}")
    head, rest = text.split(README_START, 1)
    tail = rest.split(README_END, 1)[1]
    return f"{head}{README_START}\n{readme_block(table)}\n{README_END}{tail}"


def check_table(table: dict, root: Path = ROOT) -> list[str]:
    """Where a committed table differs from the one its sources give now (empty: none)."""
    if table.get("schema_version") != SCHEMA_VERSION:
        return [f"schema_version {table.get('schema_version')!r}, expected {SCHEMA_VERSION}"]
    fresh = {r["id"]: r for r in build(root)["claims"]}
    problems = []
    for r in table["claims"]:
        now = fresh.pop(r["id"], None)
        if now is None:
            problems.append(f"{r['id']}: no such claim")
        elif any(r[k] != now[k] for k in ("threshold", "holds", "source", "mechanism")) or not _close(
            r["figures"], now["figures"]
        ):
            problems.append(f"{r['id']}: differs from its sources (holds {r['holds']} vs {now['holds']})")
    problems += [f"{name}: missing from the table" for name in fresh]
    return problems


def _close(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(math.isclose(a[k], b[k], rel_tol=1e-9, abs_tol=1e-12) for k in a)
