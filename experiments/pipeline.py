"""The paper's design process (Fig. 3), policies A to F, end to end and resumable:

    python -m experiments.pipeline --preset cpu-smoke --out results/pipeline
    python -m experiments.pipeline --preset cpu --out results/pipeline-cpu        # hours on a CPU
    python -m experiments.pipeline --preset gpu --out results/pipeline-gpu [--time-budget-s 1500]

Stages (each a folder of --out with stage.json = its config and outputs; a stage whose recorded
config matches and whose outputs exist is skipped, a changed one reruns, and since a stage's
config holds the checksums of the files it reads, everything downstream of a changed file reruns):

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
              figures, summary.md; each policy's measures are kept in --out/measures/ (keyed by
              the policy file and the evaluation settings), and --measure-finished measures every
              finished policy ahead of the report, e.g. on a CPU while a GPU trains the next stage,
              and writes their report into --out/report-finished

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
import hashlib
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np

import cassie_model as cm
from dass_mjx import dass, design, networks, provenance, reference, supervised, train
from dass_mjx import evaluate as eval_lib
from dass_mjx.cli_checks import require_preset
from dass_mjx.design import Iteration
from dass_mjx.presets.pipeline import PRESETS, SPEED_RANGE, VARIANTS, check_preset

EXPERT_DIR = Path("dass_mjx/data/experts")
EXPERTS = {
    name: EXPERT_DIR / f"{name}.npz" for name in ("in_place", "forward", "backward", "fast")
}  # shipped
STABLE = (("stable_pelvis", 1.0),)
FAST_ABOVE = reference.GAITS["fast"].speed_range[
    0
]  # m/s: the fast gait (and so C_fast) serves the speeds above it
# F's weight: at E's 5 cm lift, 20 x 0.3 m short per 28-step cycle is about 0.2 per step against
# the stable-pelvis term's 0.75. (5 x foot_clearance, about 0.05 per step, and blind to lifts below
# 3 cm, left the gpu run's apex where E had it: docs/pipeline-gpu/F-touchdown.)
F_LIFT_WEIGHT = 20.0
ANGVEL = cm.OBS_SLICES["pelvis_ang_vel"]  # of the observation: the pelvis angular velocity (figure)
CHECKPOINT_EVERY = 20  # PPO iterations: what a sitting that ends mid-stage can lose
REPORT_POLICIES = (
    "expert:in_place",
    "A",
    "B_rl",
    "B",
    "B_finetune",
    "C_mid",
    "C_back",
    "C_fast",
    "C",
    "D",
    "D_sparse",
    "E_rl",
    "E",
    "F",
)
MEASURED_REFS = {  # the report's measures besides every policy's robustness row, and whose
    "stepping": (
        "expert:in_place",
        "B_rl",
        "B",
        "B_finetune",
    ),  # does B keep stepping where fine-tuning forgets?
    "tracking": ("C", "D", "D_sparse"),  # speed per command over the grid
    "apex": ("E", "F"),  # swing-foot apex over the grid
    "states": ("expert:in_place", "B", "D", "E"),  # deterministic states at 0 m/s: Figs. 5 and 6
}
MEASURES = "measures"  # the folder of --out that keeps each policy's measures (see Pipeline.kept)
INTERIM = "report-finished"  # the folder of --out where --measure-finished reports the finished policies
FIGURE_OF = {"pelvis_angvel.png": "Fig. 5", "phase_portraits.png": "Fig. 6"}  # the paper's figures redrawn
SITTING_OVER_EXIT = 75  # EX_TEMPFAIL: the sitting ended before the report; rerun to continue
STAGES = (
    "A",
    "B_rl",
    "B",
    "B_finetune",
    "C_mid",
    "C_back",
    "C_fast",
    "C",
    "D",
    "D_sparse",
    "E_rl",
    "E",
    "F",
    "report",
)  # in the order Pipeline.run runs them
POLICY_STAGES = STAGES[:-1]  # those that make a policy.npz


class SittingOver(Exception):
    """The time budget ran out; the stage in progress stays pending and resumes on the next run."""

    hint = "run the same command again to continue"


class StoppedAfter(SittingOver):
    """The sitting reached its --stop-after stage."""

    hint = "rerun with a later --stop-after, or without it, to go on"


def measure_kinds(ref: str) -> tuple[str, ...]:
    """The report's measures of policy REF: its robustness row, and those MEASURED_REFS names it in."""
    return ("robustness", *(kind for kind, refs in MEASURED_REFS.items() if ref in refs))


def policy_file(out: Path, ref: str, experts: dict[str, Path]) -> Path:
    """REF's policy file: 'expert:NAME' is a shipped expert, any other REF a stage folder under OUT."""
    return experts[ref.split(":", 1)[1]] if ref.startswith("expert:") else Path(out) / ref / "policy.npz"


def is_policy_ref(ref: str) -> bool:
    """REF names a policy: 'expert:NAME' or a stage that writes one."""
    return ref.startswith("expert:") or ref in POLICY_STAGES


def is_finished(out: Path, ref: str, experts: dict[str, Path]) -> bool:
    """REF names a shipped expert, or a stage under OUT whose record is written (it ran to its end)."""
    if ref.startswith("expert:"):
        return ref.split(":", 1)[1] in experts
    return (Path(out) / ref / design.STAGE_FILE).is_file()


class Pipeline:
    """The stages over one output folder; every policy file is read back from its stage folder."""

    def __init__(
        self,
        preset_name: str,
        out: Path,
        experts: dict[str, Path],
        log=print,
        time_budget_s: float | None = None,
        stop_after: str | None = None,
        rerun_changed: bool = False,
    ):
        if stop_after is not None and stop_after not in STAGES:
            raise ValueError(f"stop_after {stop_after!r}: expected one of {STAGES}")
        self.name, self.p, self.out, self.experts, self.log = (
            preset_name,
            PRESETS[preset_name],
            Path(out),
            experts,
            log,
        )
        self.deadline = None if time_budget_s is None else time.perf_counter() + time_budget_s
        self.stop_after = stop_after
        self.rerun_changed = rerun_changed  # stages of another config: run again (moved aside), not refused
        self.probe = design.probe_env(max(self.p.collection.steps, self.p.eval_steps))
        self.full = design.speed_grid(*SPEED_RANGE, self.p.grid_step)
        self.sparse = design.speed_grid(*SPEED_RANGE, self.p.sparse_step)
        self.command = " ".join(["python -m experiments.pipeline", *sys.argv[1:]])
        self.records: dict[str, dict] = {}
        self.measured_on: set[str] = set()  # the devices of the measures the report read

    # -- files and policies
    def policy(self, ref: str) -> networks.Policy:
        """'expert:forward' or a stage name."""
        return networks.load_policy(policy_file(self.out, ref, self.experts))[0]

    def padded(self, ref: str) -> networks.Policy:
        return networks.pad_policy(self.policy(ref), self.p.pad_hidden)

    def checksums(self, refs) -> dict:
        return {r: design.file_checksum(policy_file(self.out, r, self.experts)) for r in refs}

    def remaining_s(self) -> float | None:
        return None if self.deadline is None else self.deadline - time.perf_counter()

    def budget_spent(self) -> bool:
        return self.deadline is not None and self.remaining_s() <= 0

    def stage(self, name: str, inputs: list[str], spec: dict, fn):
        config = {"preset": dataclasses.asdict(self.p), "inputs": self.checksums(inputs), "stage": spec}
        if self.budget_spent() and not design.stage_is_current(self.out / name, config):
            raise SittingOver(f"time budget spent before stage {name}")
        self.records[name] = design.run_stage(self.out, name, config, fn, self.log, self.rerun_changed)
        if name == self.stop_after and name != STAGES[-1]:
            raise StoppedAfter(f"stopped after stage {name} (--stop-after {name})")
        return self.records[name]

    # -- building blocks
    def tracking_experts(self, s: float) -> str:
        return "expert:" + (
            "in_place" if s == 0 else "backward" if s < 0 else "forward" if s <= FAST_ABOVE else "fast"
        )

    @staticmethod
    def c_part(s: float) -> str:
        """Which of the three stable-pelvis policies that C distils covers speed s."""
        return "C_back" if s < 0 else "C_fast" if s > FAST_ABOVE else "C_mid"

    def collect(self, refs_by_speed, speeds, keep: int, seed: int, action_std=None) -> dass.Dataset:
        cache = {}

        def policy_at(s):
            ref = refs_by_speed(s)
            if ref not in cache:  # each policy file read once per grid
                cache[ref] = self.padded(ref)
            return cache[ref]

        return design.collect_grid(self.probe, policy_at, speeds, keep, self.p.collection, seed, action_std)

    def compress(self, stage_dir: Path, source: str, speeds, hidden, seed: int) -> dict:
        data = self.collect(
            lambda s: source, speeds, self.p.compress_per_speed + self.p.validation // len(speeds) + 1, seed
        )
        train_set, val = dass.split(data, self.p.validation, seed)
        return self.fit(stage_dir, train_set, val, hidden, seed, {"source": source, "speeds": list(speeds)})

    def fit(self, stage_dir, train_set, val, hidden, seed, extra) -> dict:
        cfg = supervised.SupervisedConfig(
            hidden=tuple(hidden),
            max_iterations=self.p.sup_max_iterations,
            window=self.p.sup_window,
            seed=seed,
        )
        student, fit = supervised.train_on_dataset(
            train_set, cfg, validation=val, log_std=-2.0 * np.ones(cm.ACTION_SIZE)
        )
        dass.save_dataset(stage_dir / "dataset.npz", train_set)
        supervised.save_student(
            stage_dir / "policy.npz", student, fit, cfg, train_set.checksum(), self.command, extra
        )
        return {
            "outputs": ["policy.npz"],
            "datasets": ["dataset.npz"],
            "tuples": len(train_set),
            "train_loss": fit.train_loss,
            "validation_loss": fit.validation_loss,
            "iterations": fit.iterations,
        }

    def guide_set(self, refs_by_speed, speeds, seed: int) -> dass.Dataset:
        data = self.collect(refs_by_speed, speeds, self.p.guide_per_speed, seed)
        total = self.p.guide_total
        return dass.subset(data, total, seed) if total and len(data) > total else data

    def b_rl_guide(self) -> dass.Dataset:
        """B_rl's guide set: DASS tuples of the in-place expert at 0 m/s (experiments.guide_gap
        collects it again to measure how far B_rl strays from it)."""
        return self.guide_set(lambda s: "expert:in_place", (0.0,), 2)

    @staticmethod
    def stage_guide(stage_dir: Path, make_guide: Callable[[], dass.Dataset]) -> dass.Dataset:
        """The guide set of a design iteration, kept in its stage folder: a resumed sitting trains on
        the tuples the stage started with and skips their collection (a minute of GPU for 11
        speeds). A guide.npz there is this config's: run_stage clears the folder of any other."""
        path = stage_dir / "guide.npz"
        if path.is_file():
            return dass.load_dataset(path)
        guide = make_guide()
        dass.save_dataset(path, guide)
        return guide

    def variant_of(self, stage: str, it: Iteration) -> Iteration:
        """The stage's iteration under this preset's variant (the paper's method otherwise)."""
        changes = VARIANTS.get(self.name, (None, {}))[1].get(stage, {})
        return dataclasses.replace(it, **changes)

    def relabeller(self, guides_by_speed: Callable[[float], str]) -> design.Relabeller:
        """Who labels a relabelling round's states: at each speed, the policy that guides it."""
        return design.Relabeller(
            self.probe,
            guides=lambda s: self.policy(guides_by_speed(s)),
            names=guides_by_speed,
            collection=self.p.collection,
        )

    def iterate(
        self,
        stage_dir: Path,
        it: Iteration,
        make_guide: Callable[[], dass.Dataset] | None,
        previous: str | None,
        seed: int,
        guides_by_speed: Callable[[float], str] | None = None,
    ) -> dict:
        guide = None if make_guide is None else self.stage_guide(stage_dir, make_guide)
        remaining = self.remaining_s()
        base = train.TrainConfig(
            ppo=self.p.ppo,
            iterations=self.p.iterations,
            checkpoint_every=min(CHECKPOINT_EVERY, self.p.iterations),
            eval_every=0,
            seed=seed,
            checkpoint_env_state=not self.p.portable_checkpoints,
            time_budget_s=None if remaining is None else max(remaining, 0.0),
        )
        prev = self.policy(previous) if it.fine_tune else None
        relabeller = self.relabeller(guides_by_speed) if it.relabelling.rounds else None
        _, history = design.design_iteration(
            it,
            base,
            stage_dir / "run",
            prev,
            guide,
            stage_dir / "policy.npz",
            self.command,
            relabeller=relabeller,
        )
        first, last = history[0], history[-1]
        if last["iteration"] < self.p.iterations:  # stopped by the time budget: the stage stays pending
            raise SittingOver(
                f"time budget reached in {stage_dir.name} at PPO iteration {last['iteration']} of "
                f"{self.p.iterations}"
            )
        keys = ("reward", "episode_length", "dass_loss", "tracking")
        rounds = [f"run/relabel/round-{k}.npz" for k in range(1, it.relabelling.rounds + 1)]
        return {
            "outputs": ["policy.npz"],
            "datasets": (["guide.npz"] if guide is not None else []) + rounds,
            "first": {k: first[k] for k in keys},
            "last": {k: last[k] for k in keys},
            "dass_tuples": len(guide) if guide is not None else 0,
            "iterations": last["iteration"],
        }

    # -- the stages
    def run(self) -> dict:
        start = time.perf_counter()
        zero, full = (0.0,), self.full
        mid, back, fast = (
            tuple(s for s in full if self.c_part(s) == part) for part in ("C_mid", "C_back", "C_fast")
        )

        def guided(reward, lo, hi, min_reward=0.3):
            return Iteration(reward=reward, speed_range=(lo, hi), min_reward=min_reward)

        self.stage(
            "A",
            ["expert:in_place"],
            {"hidden": [16, 16], "speeds": zero},
            lambda d: self.compress(d, "expert:in_place", zero, (16, 16), seed=1),
        )
        it_b = guided(STABLE, 0.0, 0.0)
        it_b_rl = self.variant_of("B_rl", it_b)
        self.stage(
            "B_rl",
            ["expert:in_place"],
            {"iteration": it_b_rl.spec()},
            lambda d: self.iterate(d, it_b_rl, self.b_rl_guide, None, 2, lambda s: "expert:in_place"),
        )
        self.stage(
            "B",
            ["B_rl"],
            {"hidden": [16, 16], "speeds": zero},
            lambda d: self.compress(d, "B_rl", zero, (16, 16), seed=3),
        )
        it_ft = dataclasses.replace(it_b, fine_tune=True, dass_weight=0.0)
        self.stage(
            "B_finetune",
            ["expert:in_place"],
            {"iteration": it_ft.spec()},
            lambda d: self.iterate(d, it_ft, None, "expert:in_place", 4),
        )
        # each part's command range is that of the gait whose expert guides it
        for name, speeds, gait, seed in (
            ("C_mid", mid, "forward", 5),
            ("C_back", back, "backward", 6),
            ("C_fast", fast, "fast", 7),
        ):
            it_c = self.variant_of(name, guided(STABLE, *reference.GAITS[gait].speed_range))
            experts = sorted({self.tracking_experts(s) for s in speeds})
            self.stage(
                name,
                experts,
                {"iteration": it_c.spec(), "guide_speeds": speeds},
                lambda d, it_c=it_c, speeds=speeds, seed=seed: self.iterate(
                    d,
                    it_c,
                    lambda: self.guide_set(self.tracking_experts, speeds, seed),
                    None,
                    seed,
                    self.tracking_experts,
                ),
            )
        self.stage(
            "C",
            ["C_mid", "C_back", "C_fast"],
            {"hidden": list(self.p.ppo.actor_hidden), "speeds": full},
            lambda d: self.distill(d, self.c_part, full, seed=8),
        )
        self.stage(
            "D",
            ["C"],
            {"hidden": [64, 64], "speeds": full},
            lambda d: self.compress(d, "C", full, (64, 64), seed=9),
        )
        self.stage(
            "D_sparse",
            ["C"],
            {"hidden": [64, 64], "speeds": self.sparse},
            lambda d: self.compress(d, "C", self.sparse, (64, 64), seed=10),
        )
        it_e = self.variant_of("E_rl", guided((("joint_accel", 1.0),), *SPEED_RANGE, min_reward=None))
        self.stage(
            "E_rl",
            ["D"],
            {"iteration": it_e.spec(), "guide_speeds": full},
            lambda d: self.iterate(
                d, it_e, lambda: self.guide_set(lambda s: "D", full, 11), None, 11, lambda s: "D"
            ),
        )
        self.stage(
            "E",
            ["E_rl"],
            {"hidden": [64, 64], "speeds": full},
            lambda d: self.compress(d, "E_rl", full, (64, 64), seed=12),
        )
        it_f = self.variant_of(
            "F", guided(STABLE + (("foot_lift", F_LIFT_WEIGHT),), *SPEED_RANGE, min_reward=None)
        )
        self.stage(
            "F",
            ["E"],
            {"iteration": it_f.spec(), "guide_speeds": full},
            lambda d: self.iterate(
                d, it_f, lambda: self.guide_set(lambda s: "E", full, 13), None, 13, lambda s: "E"
            ),
        )
        policies = list(REPORT_POLICIES)
        self.stage("report", policies, {"policies": policies}, lambda d: self.report(d, policies))
        summary = {
            "wall_s": time.perf_counter() - start,
            "stages": {k: {"skipped": v["skipped"], "wall_s": v["wall_s"]} for k, v in self.records.items()},
        }
        (self.out / "pipeline.json").write_text(json.dumps(summary, indent=1))
        return summary

    def distill(self, stage_dir, by_part, speeds, seed: int) -> dict:
        data = self.collect(by_part, speeds, self.p.guide_per_speed, seed)
        train_set, val = dass.split(data, self.p.validation, seed)
        return self.fit(
            stage_dir,
            train_set,
            val,
            self.p.ppo.actor_hidden,
            seed,
            {"sources": ["C_mid", "C_back", "C_fast"], "speeds": list(speeds)},
        )

    # -- the report
    def speeds_of(self, ref: str) -> tuple[float, ...]:
        """The speeds REF was trained on: an expert's are those it tracks in the guide sets."""
        if not is_policy_ref(ref):  # an unknown name must not fall back to the whole grid
            raise ValueError(
                f"{ref!r} is neither a stage with a policy ({', '.join(POLICY_STAGES)}) nor 'expert:NAME'"
            )
        if ref.startswith("expert:"):
            return tuple(s for s in self.full if self.tracking_experts(s) == ref)
        if ref in ("A", "B_rl", "B", "B_finetune"):
            return (0.0,)
        if ref in ("C_mid", "C_back", "C_fast"):
            return tuple(s for s in self.full if self.c_part(s) == ref)
        return tuple(self.full)

    # -- measures: each policy's evaluations, kept as they finish
    def measure_key(self, ref: str, kind: str) -> str:
        """What a measure depends on: the policy file and the preset's evaluation settings. A
        measure stays valid while these do, whichever stage config around it changes."""
        p = self.p
        spec = {
            "kind": kind,
            "policy": self.checksums([ref])[ref],
            "speeds": self.speeds_of(ref),
            "grid": self.full,
            "episodes": p.eval_episodes,
            "steps": p.eval_steps,
            "pad_hidden": p.pad_hidden,
            "collection": dataclasses.asdict(p.collection),
        }
        return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:12]

    def measure_path(self, kind: str, ref: str, suffix: str = ".json") -> Path:
        return self.out / MEASURES / f"{kind}-{ref.replace(':', '-')}-{self.measure_key(ref, kind)}{suffix}"

    def kept(self, kind: str, ref: str, suffix: str, compute: Callable, save: Callable, load: Callable):
        """One measure of one policy, kept as --out/measures/KIND-REF-KEY.SUFFIX (KEY: measure_key).
        The report (longer than one device call at the gpu preset) stops after the measure in which
        its time budget ran out and the next sitting goes on from there; --measure-finished fills
        the store ahead, on whichever machine is free, as each policy's stage finishes. A fresh
        measure is read back from its file too, so every sitting sees the same values."""
        path = self.measure_path(kind, ref, suffix)
        if not path.is_file():
            path.parent.mkdir(parents=True, exist_ok=True)
            value, partial = compute(), path.with_suffix(".tmp" + suffix)
            save(partial, value)  # a sitting killed mid-write leaves no measure under the final name
            partial.rename(path)
            self.log(f"[measures] {path.name} ({provenance.device_description()})")
            if self.budget_spent():
                raise SittingOver(f"time budget reached after the measure {path.name}")
        return load(path)

    def measured(self, kind: str, ref: str, measure: Callable[[], dict]) -> dict:
        """A JSON measure, stored with the device that measured it."""

        def save(path, v):
            path.write_text(
                json.dumps({"device": provenance.device_description(), "value": v}, default=_plain)
            )

        kept = self.kept(kind, ref, ".json", measure, save, lambda path: json.loads(path.read_text()))
        self.measured_on.add(kept["device"])
        return kept["value"]

    def measure(self, refs) -> dict:
        """The report's measures of each policy in refs (those not kept yet are measured now): the
        robustness row of every policy; stepping at 0 m/s of the in-place expert, B_rl, B and the
        fine-tuned baseline; speed tracking of C, D, D_sparse and the swing apex of E and F over the
        grid; states of the deterministic expert, B, D and E at 0 m/s (Figs. 5 and 6)."""
        p = self.p
        batch = 4 * p.eval_episodes  # robustness runs 4 conditions x episodes robots: one program for all
        grid = np.repeat(np.asarray(self.full, np.float32), p.eval_episodes)
        at = lambda r, speeds: design.episodes_at(self.probe, self.padded(r), speeds, batch, p.eval_steps)  # noqa: E731
        gait = lambda r, speeds: design.gait_measures(at(r, speeds))  # noqa: E731
        deterministic = lambda r: self.collect(lambda s: r, (0.0,), p.collection.per_call, 99, action_std=0.0)  # noqa: E731
        by_kind = {
            "robustness": lambda r: self.measured(
                "robustness",
                r,
                lambda: design.robustness_row(
                    self.probe, self.padded(r), p.eval_episodes, p.eval_steps, self.speeds_of(r)
                ),
            ),
            "stepping": lambda r: self.measured("stepping", r, lambda: gait(r, np.zeros(batch))),
            "tracking": lambda r: self.measured("tracking", r, lambda: eval_lib.per_speed(at(r, grid))),
            "apex": lambda r: self.measured("apex", r, lambda: gait(r, grid))["foot_lift_per_cycle_m"],
            "states": lambda r: self.kept(
                "states", r, ".npz", lambda: deterministic(r), dass.save_dataset, dass.load_dataset
            ),
        }
        m = {kind: {} for kind in by_kind}
        for r in refs:
            for kind in measure_kinds(r):
                m[kind][r] = by_kind[kind](r)
        return m

    def measure_finished(self) -> list[str]:
        """--measure-finished: the measures of every policy whose stage has finished (no training),
        and the report of those policies in --out/report-finished (what the report stage will
        write, less what the unfinished policies would add)."""
        refs = [r for r in REPORT_POLICIES if is_finished(self.out, r, self.experts)]
        self.write_report(
            self.out / INTERIM, self.measure(refs), missing=[r for r in REPORT_POLICIES if r not in refs]
        )
        return refs

    def report(self, d: Path, policies: list[str]) -> dict:
        """Every policy's measures (kept ones read back), the figures and summary.md."""
        return self.write_report(d, self.measure(policies))

    def write_report(self, d: Path, m: dict, missing=()) -> dict:
        """summary.md, results.json and the figures of the measures m; a figure is drawn when
        its policies are measured (all of them, in the report stage)."""
        d.mkdir(parents=True, exist_ok=True)
        stepping, tracking, apex, states = m["stepping"], m["tracking"], m["apex"], m["states"]
        angvel = {
            r.replace("expert:", ""): _by_phase(
                np.linalg.norm(states[r].obs[:, ANGVEL], axis=1), states[r].phase
            )
            for r in ("expert:in_place", "B")
            if r in states
        }
        portraits = {
            f"{r} (before)" if r == "D" else f"{r} (after)": design.unmirrored_motors(states[r])
            for r in ("D", "E")
            if r in states
        }
        dt = self.probe.cfg.control_dt
        accel = {
            r: design.motor_accel_rms(states[r], dt) for r in ("D", "E") if r in states
        }  # what E rewards
        figures = {
            "stepping.png": (
                {r.replace("expert:", ""): v["foot_lift_per_cycle_m"] for r, v in stepping.items()},
                lambda v, path: design.plot_bars(v, "foot lift per gait cycle (m), 0 m/s", path),
            ),
            "pelvis_angvel.png": (angvel, lambda v, path: design.plot_pelvis_angvel(v, path, dt=dt)),
            "phase_portraits.png": (portraits, design.plot_phase_portraits),
            "foot_apex.png": (
                apex,
                lambda v, path: design.plot_bars(v, "swing apex per cycle (m)", path, line=0.20),
            ),
            "speed_tracking.png": (tracking, design.plot_speed_tracking),
        }
        drawn = []
        for name, (data, draw) in figures.items():
            if data:
                draw(data, d / name)
                drawn.append(name)
        summary = {
            "robustness": m["robustness"],
            "stepping_0ms": stepping,
            "speed_tracking": tracking,
            "foot_apex_m": apex,
            "pelvis_angvel_mean": {k: float(np.mean(v)) for k, v in angvel.items()},
            "motor_accel_rms_0ms": accel,
            "measured_on": sorted(self.measured_on),
            "not_finished": list(missing),
        }
        (d / "summary.md").write_text(self.summary_markdown(summary, drawn))
        (d / "results.json").write_text(json.dumps(summary, indent=1, default=str))
        return {"outputs": ["summary.md", "results.json", *drawn], **summary}

    def summary_markdown(self, s: dict, figures: list[str]) -> str:
        p = self.p
        lines = [f"# Design process A to F ({self.name})\n"]
        if self.name in TOO_SMALL_TO_WALK:
            lines.append(f"**{TOO_SMALL_TO_WALK[self.name]}**\n")
        if s["not_finished"]:
            lines.append(f"Not finished yet, so not in this report: {', '.join(s['not_finished'])}.\n")
        lines += [
            f"Robustness (Table I conditions): cumulative tracking reward over {p.eval_steps} control steps, "
            f"{p.eval_episodes} episodes per condition at the policy's speeds; episodes end only by falls.\n",
            design.robustness_markdown(
                {k.replace("expert:", "expert "): v for k, v in s["robustness"].items()}
            ),
        ]
        if s["stepping_0ms"]:
            lines += [
                "\n## Stepping at 0 m/s (B vs the fine-tuning baseline)\n",
                "| policy | foot lift per cycle (m) | pelvis angular velocity (rad/s) | falls |",
                "|---|---|---|---|",
            ]
            for r, m in s["stepping_0ms"].items():
                lines.append(
                    f"| {r} | {m['foot_lift_per_cycle_m']:.3f} | {m['pelvis_angvel']:.3f} | {m['fall_rate']:.2f} |"
                )
        if s["speed_tracking"]:
            lines += [
                "\n## Speed tracking (mean speed per command)\n",
                "| command | " + " | ".join(s["speed_tracking"]) + " |",
                "|---" * (1 + len(s["speed_tracking"])) + "|",
            ]
            for v in self.full:
                cells = [
                    f"{t[_k(t, v)]['speed']:+.2f} (falls {t[_k(t, v)]['fall_rate']:.2f})"
                    for t in s["speed_tracking"].values()
                ]
                lines.append(f"| {v:+.2f} | " + " | ".join(cells) + " |")
        if s["motor_accel_rms_0ms"]:
            lines += [
                "\n## Motor acceleration at 0 m/s (D before, E after; E rewards low joint accelerations)\n",
                "RMS over the 10 motors of the velocity change between consecutive control steps of the "
                "deterministic state sets (those of the phase portraits).\n",
            ]
            lines += [f"- {k}: {v:.1f} rad/s^2" for k, v in s["motor_accel_rms_0ms"].items()]
        if s["foot_apex_m"]:
            lines += ["\n## Foot apex (E before, F after; F asks for 0.20 m)\n"]
            lines += [f"- {k}: {v:.3f} m" for k, v in s["foot_apex_m"].items()]
        runs = [
            f"- {k}: {json.dumps(v['summary']['last'])}"
            for k, v in self.records.items()
            if "last" in v.get("summary", {})
        ]
        if runs:
            lines += ["\n## Stage runs\n", *runs]
        lines += [f"\nMeasured on: {', '.join(s['measured_on'])} (each measure's device: {MEASURES}/*.json)."]
        lines += [
            "\nFigures: "
            + ", ".join(f"{f} ({FIGURE_OF[f]})" if f in FIGURE_OF else f for f in figures)
            + ".\n"
        ]
        return "\n".join(lines) + "\n"


def _plain(x):
    """numpy scalars and arrays as JSON numbers and lists."""
    return x.tolist() if hasattr(x, "tolist") else str(x)


def _k(table: dict, v: float):
    return next(k for k in table if abs(float(k) - v) < 1e-6)


def _by_phase(values: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """Mean per gait phase over two cycles (a readable periodic curve from unordered states)."""
    per = np.array([values[phase == i].mean() if (phase == i).any() else np.nan for i in range(design.CYCLE)])
    return np.concatenate([per, per])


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
    stop_after: Literal[STAGES] | None = None  # end this sitting once this stage is done (or found done)
    measure_finished: bool = False  # only measure (and report) the finished policies (no training), then stop
    # Run again the stages of --out made with another config (preset, input files): their folders are
    # moved aside (NAME.replaced-K), never deleted. Without it such a stage stops the run, named.
    rerun_changed: bool = False


# Said at the start of a run and in its report: a smoke run's falls are its scale, not the method.
TOO_SMALL_TO_WALK = {
    "cpu-smoke": "cpu-smoke checks that every stage runs; its policies are too small to walk (10 PPO "
    "iterations of 16 robots, 60-tuple compressions) and fall in most episodes. Walking policies: "
    "python -m experiments.main (the shipped experts), docs/pipeline-cpu/, docs/pipeline-gpu/."
}


def setup_jax() -> None:
    """Before the first computation: XLA's CPU settings (dass_mjx.xla_cpu), and a persistent
    compilation cache, so a rerun (or a changed stage) does not compile the MJX programs again."""
    from dass_mjx import xla_cpu

    xla_cpu.configure()
    from dass_mjx import compile_cache

    compile_cache.enable()


def main(args: Args) -> dict:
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
            refs = run.measure_finished()
            print(
                f"measured {len(refs)} finished policies into {args.out / MEASURES}: {' '.join(refs)}; "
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
