"""The design process A to F run over one output folder, stage by stage from the table of
dass_mjx.stages (the stages, their inputs and configs are described there; the report's measures
in dass_mjx.report). `python -m experiments.pipeline` is its command.

Each stage is a folder of the run with stage.json = its config and outputs; a stage whose recorded
config matches and whose outputs exist is skipped, a changed one reruns (design.run_stage), and
since a stage's config holds the checksums of the files it reads, everything downstream of a
changed file reruns. Every policy is read back from its stage folder. A run recorded before stage
configs held only the preset fields their stage reads has its records rewritten in that form as
it is run again (stages.upgrade_records), and its finished stages stay finished.

Sittings: with a time budget the run stops once that much wall-clock has passed, at the training
checkpoint of the stage it is in (every CHECKPOINT_EVERY PPO iterations), or after the report's
measure in progress, with SittingOver; the same run continues from there. With stop_after it stops
(StoppedAfter) once that stage is done. A stage's DASS datasets (dataset.npz, guide.npz) are not
needed to skip it: no later stage reads them and a rerun of their stage rebuilds them.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

import cassie_model as cm
from dass_mjx import dass, design, networks, report, stages, supervised, train
from dass_mjx.design import Iteration
from dass_mjx.presets.pipeline import PRESETS
from dass_mjx.stages import Stage

EXPERT_DIR = Path("dass_mjx/data/experts")
EXPERTS = {
    name: EXPERT_DIR / f"{name}.npz" for name in ("in_place", "forward", "backward", "fast")
}  # shipped
CHECKPOINT_EVERY = 20  # PPO iterations: what a sitting that ends mid-stage can lose
GUIDE_FILE = "guide.npz"  # a guided stage's DASS tuples, in its folder


class SittingOver(Exception):
    """The time budget ran out; the stage in progress stays pending and resumes on the next run."""

    hint = "run the same command again to continue"


class StoppedAfter(SittingOver):
    """The sitting reached its stop_after stage."""

    hint = "rerun with a later --stop-after, or without it, to go on"


def policy_file(out: Path, ref: str, experts: dict[str, Path]) -> Path:
    """REF's policy file: 'expert:NAME' is a shipped expert, any other REF a stage folder under OUT."""
    return experts[ref.split(":", 1)[1]] if ref.startswith("expert:") else Path(out) / ref / "policy.npz"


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
        compile_ahead: bool = True,
    ):
        if stop_after is not None and stop_after not in stages.STAGE_NAMES:
            raise ValueError(f"stop_after {stop_after!r}: expected one of {stages.STAGE_NAMES}")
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
        # a guided stage's PPO programs compile (or load) while its guide is collected
        # (design.compile_ahead); off, after it: benchmarks.design_iteration's baseline
        self.compile_ahead = compile_ahead
        self.probe = design.probe_env(max(self.p.collection.steps, self.p.eval_steps))
        self.grid = stages.grid(self.p)
        self.command = " ".join(["python -m experiments.pipeline", *sys.argv[1:]])
        self.records: dict[str, dict] = {}
        self.measures = report.Measures(self)

    # -- files and policies
    def policy(self, ref: str) -> networks.Policy:
        """'expert:forward' or a stage name."""
        return networks.load_policy(policy_file(self.out, ref, self.experts))[0]

    def padded(self, ref: str) -> networks.Policy:
        return networks.pad_policy(self.policy(ref), self.p.pad_hidden)

    def checksums(self, refs) -> dict:
        return {r: design.file_checksum(policy_file(self.out, r, self.experts)) for r in refs}

    def speeds_of(self, ref: str) -> tuple[float, ...]:
        """The speeds REF serves and is measured at (stages.speeds_of)."""
        return stages.speeds_of(ref, self.p)

    def remaining_s(self) -> float | None:
        return None if self.deadline is None else self.deadline - time.perf_counter()

    def budget_spent(self) -> bool:
        return self.deadline is not None and self.remaining_s() <= 0

    def stop_if_spent(self, why: str) -> None:
        if self.budget_spent():
            raise SittingOver(why)

    # -- the stages
    def run(self) -> dict:
        start = time.perf_counter()
        for stage in stages.STAGES:
            self.stage(stage)
        summary = {
            "wall_s": time.perf_counter() - start,
            "stages": {k: {"skipped": v["skipped"], "wall_s": v["wall_s"]} for k, v in self.records.items()},
        }
        (self.out / "pipeline.json").write_text(json.dumps(summary, indent=1))
        return summary

    def stage(self, stage: Stage) -> dict:
        """The stage's record, after running it unless it is current."""
        stages.upgrade_records(self.out / stage.name, stage, self.name, self.log)
        config = stages.config(stage, self.name, self.checksums(stage.inputs))
        return self.run_stage(stage.name, config, lambda d: self.work(stage, d))

    def run_stage(self, name: str, config: dict, fn: Callable[[Path], dict]) -> dict:
        """design.run_stage within the sitting: a spent budget starts no stage, and the sitting ends
        after its stop_after stage."""
        if self.budget_spent() and not design.stage_is_current(self.out / name, config):
            raise SittingOver(f"time budget spent before stage {name}")
        self.records[name] = design.run_stage(self.out, name, config, fn, self.log, self.rerun_changed)
        if name == self.stop_after and name != stages.STAGE_NAMES[-1]:
            raise StoppedAfter(f"stopped after stage {name} (--stop-after {name})")
        return self.records[name]

    def work(self, stage: Stage, d: Path) -> dict:
        """Run the stage in its folder d, by its kind."""
        if stage.kind == "report":
            return report.write(self, d, self.measures.of(stage.inputs))
        if stage.kind == "compress":
            return self.compress(d, stage)
        if stage.kind == "distill":
            return self.distill(d, stage)
        it = stages.iteration_of(stage, self.name)
        if stage.kind == "fine_tune":
            return self.iterate(d, it, None, stage.inputs[0], stage.seed)
        guide = lambda: self.guide_set(stage)  # noqa: E731
        return self.iterate(d, it, guide, None, stage.seed, self.sources(stage), self.guide_size(stage))

    def measure_finished(self, measure: bool = True) -> list[str]:
        """The measures of every report policy whose stage has finished (no training), and their
        report in OUT/report-finished (what the report stage will write, less what the unfinished
        policies would add). measure=False: the report of the measures already kept (a policy
        measured in part has the rows it has)."""
        refs = [r for r in stages.REPORT_POLICIES if is_finished(self.out, r, self.experts)]
        missing = [r for r in stages.REPORT_POLICIES if r not in refs]
        m = self.measures.of(refs) if measure else self.measures.kept_of(refs)
        report.write(self, self.out / report.INTERIM, m, missing)
        return refs

    # -- building blocks
    def sources(self, stage: Stage) -> Callable[[float], str]:
        """Speed -> which of the stage's inputs labels its tuples there (stages.source_at)."""
        return lambda s: stages.source_at(stage, s, self.p)

    def collect(self, refs_by_speed, speeds, keep: int, seed: int, action_std=None) -> dass.Dataset:
        cache = {}

        def policy_at(s):
            ref = refs_by_speed(s)
            if ref not in cache:  # each policy file read once per grid
                cache[ref] = self.padded(ref)
            return cache[ref]

        return design.collect_grid(self.probe, policy_at, speeds, keep, self.p.collection, seed, action_std)

    def compress(self, stage_dir: Path, stage: Stage) -> dict:
        """A student of the stage's one input, on its tuples at the stage's speeds."""
        source, speeds = stage.inputs[0], stages.collect_speeds(stage, self.p)
        keep = self.p.compress_per_speed + self.p.validation // len(speeds) + 1
        data = self.collect(lambda s: source, speeds, keep, stage.seed)
        train_set, val = dass.split(data, self.p.validation, stage.seed)
        extra = {"source": source, "speeds": list(speeds)}
        return self.fit(stage_dir, train_set, val, stages.hidden_of(stage, self.p), stage.seed, extra)

    def distill(self, stage_dir: Path, stage: Stage) -> dict:
        """One student of the stage's inputs, each labelling the speeds it serves (a DASS union)."""
        speeds = stages.collect_speeds(stage, self.p)
        data = self.collect(self.sources(stage), speeds, self.p.guide_per_speed, stage.seed)
        train_set, val = dass.split(data, self.p.validation, stage.seed)
        extra = {"sources": list(stage.inputs), "speeds": list(speeds)}
        return self.fit(stage_dir, train_set, val, stages.hidden_of(stage, self.p), stage.seed, extra)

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

    def guide_set(self, stage: Stage) -> dass.Dataset:
        """A guided stage's DASS tuples: at each of its speeds, of the input that serves it
        (experiments.guide_gap collects B_rl's again to measure how far B_rl strays from it)."""
        speeds = stages.collect_speeds(stage, self.p)
        data = self.collect(self.sources(stage), speeds, self.p.guide_per_speed, stage.seed)
        total = self.p.guide_total
        return dass.subset(data, total, stage.seed) if total and len(data) > total else data

    def guide_size(self, stage: Stage) -> tuple[int, int]:
        """(tuples, speeds) of the stage's guide_set, before it is collected."""
        speeds = len(stages.collect_speeds(stage, self.p))
        tuples = speeds * self.p.guide_per_speed
        return (min(tuples, self.p.guide_total) if self.p.guide_total else tuples), speeds

    @staticmethod
    def stage_guide(stage_dir: Path, make_guide: Callable[[], dass.Dataset]) -> dass.Dataset:
        """The guide set of a design iteration, kept in its stage folder: a resumed sitting trains on
        the tuples the stage started with and skips their collection. A guide.npz there is this
        config's: run_stage clears the folder of any other."""
        path = stage_dir / GUIDE_FILE
        if path.is_file():
            return dass.load_dataset(path)
        guide = make_guide()
        dass.save_dataset(path, guide)
        return guide

    def train_base(self, seed: int) -> train.TrainConfig:
        """A design iteration's PPO run as the preset sets it, within the sitting's time left."""
        remaining = self.remaining_s()
        return train.TrainConfig(
            ppo=self.p.ppo,
            iterations=self.p.iterations,
            checkpoint_every=min(CHECKPOINT_EVERY, self.p.iterations),
            eval_every=0,
            seed=seed,
            checkpoint_env_state=not self.p.portable_checkpoints,
            time_budget_s=None if remaining is None else max(remaining, 0.0),
        )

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
        guide_size: tuple[int, int] | None = None,
    ) -> dict:
        """One design iteration in the stage folder: guided by make_guide's tuples (kept in the
        folder; guide_size, their (tuples, speeds), lets the run's programs compile while they are
        collected), or fine-tuning the policy PREVIOUS."""
        ahead = self.compile_ahead and make_guide is not None and guide_size is not None
        if ahead and not (stage_dir / GUIDE_FILE).is_file():
            design.compile_ahead(it, self.train_base(seed), *guide_size)
        guide = None if make_guide is None else self.stage_guide(stage_dir, make_guide)
        base = self.train_base(seed)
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
            "datasets": ([GUIDE_FILE] if guide is not None else []) + rounds,
            "first": {k: first[k] for k in keys},
            "last": {k: last[k] for k in keys},
            "dass_tuples": len(guide) if guide is not None else 0,
            "iterations": last["iteration"],
        }
