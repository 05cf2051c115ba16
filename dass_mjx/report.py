"""The report of the design process A to F (the last stage of dass_mjx.stages): each policy's
measures, kept as they finish, and their write-up (summary.md, results.json, the figures).

Measures (dass_mjx.stages.measures_of): the robustness row (Table I's four conditions) of every
policy; stepping at 0 m/s of the in-place expert, B_rl, B and the fine-tuned baseline (does B keep
stepping where fine-tuning forgets?); speed tracking of C, D, D_sparse and the swing apex of E and
F over the grid; states of the deterministic expert, B, D and E at 0 m/s (Figs. 5 and 6).

Each measure is kept in OUT/measures/ under a key of the policy file and the evaluation settings
(Measures.key), so it stays valid whatever else in the run changes. The policies missing a measure
are measured side by side, one stacked run for all of them: on an H100 a physics step of 1024
robots takes 2.3 ms against 2.0 ms for 256 (benchmarks/results/physics-*, dass-*), and each policy
meets the robots it would meet alone. The report stops after
the measures in which its sitting's time budget ran out and the next sitting goes on from there; --measure-finished fills the store ahead, on whichever
machine is free, as each policy's stage finishes, and writes their report into
OUT/report-finished.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

import cassie_model as cm
from dass_mjx import dass, design, provenance
from dass_mjx import evaluate as eval_lib
from dass_mjx.presets.pipeline import TOO_SMALL_TO_WALK
from dass_mjx.stages import measures_of

if TYPE_CHECKING:
    from dass_mjx.pipeline import Pipeline

KINDS = ("stepping", "tracking", "apex", "robustness", "states")  # the measures, in the order taken
MEASURES = "measures"  # the folder of the run that keeps each policy's measures
INTERIM = "report-finished"  # the folder of the run where --measure-finished reports the finished policies
ANGVEL = cm.OBS_SLICES["pelvis_ang_vel"]  # of the observation: the pelvis angular velocity (figure)
FIGURE_OF = {"pelvis_angvel.png": "Fig. 5", "phase_portraits.png": "Fig. 6"}  # the paper's figures redrawn


class Measures:
    """The report's measures of one run's policies, each kept as OUT/measures/KIND-REF-KEY.SUFFIX."""

    def __init__(self, run: Pipeline):
        self.run = run
        self.devices: set[str] = set()  # the devices of the JSON measures read

    def key(self, ref: str, kind: str) -> str:
        """What a measure depends on: the policy file and the preset's evaluation settings. A
        measure stays valid while these do, whichever stage config around it changes."""
        run, p = self.run, self.run.p
        spec = {
            "kind": kind,
            "policy": run.checksums([ref])[ref],
            "speeds": run.speeds_of(ref),
            "grid": run.grid,
            "episodes": p.eval_episodes,
            "steps": p.eval_steps,
            "pad_hidden": p.pad_hidden,
            "collection": dataclasses.asdict(p.collection),
        }
        return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:12]

    def path(self, kind: str, ref: str, suffix: str = ".json") -> Path:
        return self.run.out / MEASURES / f"{kind}-{ref.replace(':', '-')}-{self.key(ref, kind)}{suffix}"

    def kept(self, kind: str, ref: str, suffix: str, compute: Callable, save: Callable, load: Callable):
        """One measure of one policy: computed and saved unless kept, then read back from its file
        (so every sitting sees the same values). A sitting whose budget is spent ends after it."""
        path = self.path(kind, ref, suffix)
        if not path.is_file():
            self.store(path, compute(), save)
            self.run.stop_if_spent(f"time budget reached after the measure {path.name}")
        return load(path)

    def store(self, path: Path, value, save: Callable) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_suffix(".tmp" + path.suffix)
        save(partial, value)  # a sitting killed mid-write leaves no measure under the final name
        partial.rename(path)
        self.run.log(f"[measures] {path.name} ({provenance.device_description()})")

    @staticmethod
    def save_json(path: Path, value) -> None:
        path.write_text(
            json.dumps({"device": provenance.device_description(), "value": value}, default=_plain)
        )

    def load_json(self, path: Path):
        """A JSON measure's value; the device that measured it joins the report's devices."""
        kept = json.loads(path.read_text())
        self.devices.add(kept["device"])
        return kept["value"]

    def missing(self, kind: str, refs, suffix: str = ".json") -> list[str]:
        """The refs whose measure KIND is not kept yet."""
        return [r for r in refs if not self.path(kind, r, suffix).is_file()]

    def measured(self, kind: str, refs, measure: Callable[[list[str]], list]) -> dict:
        """{ref: value} of a JSON measure: those not kept yet measured now by one call of measure
        (all of them side by side, one batched run), each stored with the device that measured it.
        Where runs are not side by side (the CPU), one call per policy, each stored before the
        next starts: a run stopped an hour in keeps what it measured."""
        missing = self.missing(kind, refs)
        for chunk in [missing] if design.side_by_side() else [[r] for r in missing]:
            if chunk:
                for r, v in zip(chunk, measure(chunk), strict=True):
                    self.store(self.path(kind, r), v, self.save_json)
                self.run.stop_if_spent(f"time budget reached after the {kind} measures of {chunk}")
        return {r: self.load_json(self.path(kind, r)) for r in refs}

    def kept_of(self, refs) -> dict:
        """{kind: {ref: value}} of the measures of refs already kept; nothing is measured."""
        wanted = _wanted(refs)

        def kept(kind, suffix=".json", load=self.load_json):
            absent = self.missing(kind, wanted[kind], suffix)
            return {r: load(self.path(kind, r, suffix)) for r in wanted[kind] if r not in absent}

        return {
            kind: kept(kind) if kind != "states" else kept(kind, ".npz", dass.load_dataset) for kind in KINDS
        }

    def of(self, refs) -> dict:
        """{kind: {ref: value}}: the report's measures of each policy in refs (those not kept yet
        are measured now, each kind's policies side by side in one batched run)."""
        run, p = self.run, self.run.p
        batch = 4 * p.eval_episodes  # robustness runs 4 conditions x episodes robots: one program for all
        grid = np.repeat(np.asarray(run.grid, np.float32), p.eval_episodes)
        padded = lambda rs: [run.padded(r) for r in rs]  # noqa: E731
        at = lambda rs, speeds: design.episodes_at_many(run.probe, padded(rs), speeds, batch, p.eval_steps)  # noqa: E731
        wanted = _wanted(refs)
        # Tracking and the apex are read from the same episodes over the grid: one run for both.
        on_grid = list(
            dict.fromkeys(self.missing("tracking", wanted["tracking"]) + self.missing("apex", wanted["apex"]))
        )
        grid_runs = {}

        def over_grid(rs):  # side by side, every policy on_grid in the first run
            todo = [r for r in (on_grid if design.side_by_side() else rs) if r not in grid_runs]
            if todo:
                grid_runs.update(zip(todo, at(todo, grid)))
            return [grid_runs[r] for r in rs]

        measure = {  # robustness, the longest, last: a sitting its budget stops has the others
            "stepping": lambda rs: [design.gait_measures(e) for e in at(rs, np.zeros(batch))],
            "tracking": lambda rs: [eval_lib.per_speed(e) for e in over_grid(rs)],
            "apex": lambda rs: [design.gait_measures(e)["foot_lift_per_cycle_m"] for e in over_grid(rs)],
            "robustness": lambda rs: design.robustness_rows(
                run.probe, padded(rs), p.eval_episodes, p.eval_steps, [run.speeds_of(r) for r in rs]
            ),
        }
        m = {kind: self.measured(kind, wanted[kind], measure[kind]) for kind in measure}
        deterministic = lambda r: run.collect(lambda s: r, (0.0,), p.collection.per_call, 99, action_std=0.0)  # noqa: E731
        m["states"] = {
            r: self.kept(
                "states", r, ".npz", lambda r=r: deterministic(r), dass.save_dataset, dass.load_dataset
            )
            for r in wanted["states"]
        }
        return m


def _wanted(refs) -> dict[str, list[str]]:
    """{kind: the refs the report measures that way}."""
    return {kind: [r for r in refs if kind in measures_of(r)] for kind in KINDS}


def write(run: Pipeline, d: Path, m: dict, missing=()) -> dict:
    """summary.md, results.json and the figures of the measures m in folder d; a figure is drawn
    when its policies are measured (all of them, in the report stage)."""
    d.mkdir(parents=True, exist_ok=True)
    stepping, tracking, apex, states = m["stepping"], m["tracking"], m["apex"], m["states"]
    angvel = {
        r.replace("expert:", ""): _by_phase(np.linalg.norm(states[r].obs[:, ANGVEL], axis=1), states[r].phase)
        for r in ("expert:in_place", "B")
        if r in states
    }
    portraits = {
        f"{r} (before)" if r == "D" else f"{r} (after)": design.unmirrored_motors(states[r])
        for r in ("D", "E")
        if r in states
    }
    dt = run.probe.cfg.control_dt
    accel = {r: design.motor_accel_rms(states[r], dt) for r in ("D", "E") if r in states}  # what E rewards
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
        "measured_on": sorted(run.measures.devices),
        "not_finished": list(missing),
    }
    (d / "summary.md").write_text(summary_markdown(run, summary, drawn))
    (d / "results.json").write_text(json.dumps(summary, indent=1, default=str))
    return {"outputs": ["summary.md", "results.json", *drawn], **summary}


def summary_markdown(run: Pipeline, s: dict, figures: list[str]) -> str:
    p = run.p
    lines = [f"# Design process A to F ({run.name})\n"]
    if run.name in TOO_SMALL_TO_WALK:
        lines.append(f"**{TOO_SMALL_TO_WALK[run.name]}**\n")
    if s["not_finished"]:
        lines.append(f"Not finished yet, so not in this report: {', '.join(s['not_finished'])}.\n")
    lines += [
        f"Robustness (Table I conditions): cumulative tracking reward over {p.eval_steps} control steps, "
        f"{p.eval_episodes} episodes per condition at the policy's speeds; episodes end only by falls.\n",
        design.robustness_markdown({k.replace("expert:", "expert "): v for k, v in s["robustness"].items()}),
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
        for v in run.grid:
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
        for k, v in run.records.items()
        if "last" in v.get("summary", {})
    ]
    if runs:
        lines += ["\n## Stage runs\n", *runs]
    lines += [f"\nMeasured on: {', '.join(s['measured_on'])} (each measure's device: {MEASURES}/*.json)."]
    lines += [
        "\nFigures: " + ", ".join(f"{f} ({FIGURE_OF[f]})" if f in FIGURE_OF else f for f in figures) + ".\n"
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
