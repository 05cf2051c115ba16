"""The scales of Table I (experiments.compress; experiments.main runs one row of the cpu preset):
the stepping-in-place expert compressed with DASS into small networks, every row under the four
robustness conditions.

PRESETS: `cpu-smoke` checks in a few minutes that everything runs, `cpu` has the paper's sample
counts on a laptop CPU, `full` is the paper's table (a GPU). ROWS, SAME_SIZE_ROW and RELABEL_ROWS are
the table's rows; relabelling_of and relabel_visit are the configs of a relabelling row, and
check_relabelling checks them before anything compiles.
"""

from __future__ import annotations

import dataclasses

from dass_mjx import dass


@dataclasses.dataclass(frozen=True)
class Preset:
    seeds: int  # independent repeats of the whole table (mean +- std across them)
    small_samples: int  # training tuples of the "300 samples" row
    samples: int  # training tuples of the "600 samples" rows
    validation: int  # DASS tuples held out: every row's validation loss
    envs_per_speed: int  # robots collecting the tuples
    rollout_steps: int  # collection horizon and env episode limit (the authors: 300)
    eval_episodes: int  # robustness episodes per condition and seed
    eval_steps: int  # control steps of a robustness episode (the paper: 400)
    max_iterations: int  # of a student's supervised fit (it stops earlier on its tolerance)
    window: int = 1000  # the fit stops once its loss improves too little over this many iterations
    relabel_rounds: int = 2  # rounds of the relabelling rows (0: no such rows)
    relabel_tuples: int = 600  # relabelled tuples per round


PRESETS = {
    # A few minutes on a 2-core CPU: tiny sets, short rollouts, few iterations.
    "cpu-smoke": Preset(
        seeds=3,
        small_samples=30,
        samples=60,
        validation=30,
        envs_per_speed=8,
        rollout_steps=30,
        eval_episodes=2,
        eval_steps=40,
        max_iterations=2000,
        window=500,
        relabel_rounds=1,
        relabel_tuples=30,
    ),
    # The paper's sample counts and 400-step robustness episodes on a 2-core CPU in about half an hour,
    # with fewer episodes per condition than the paper.
    "cpu": Preset(
        seeds=3,
        small_samples=300,
        samples=600,
        validation=300,
        envs_per_speed=16,
        rollout_steps=300,
        eval_episodes=6,
        eval_steps=400,
        max_iterations=50_000,
        relabel_tuples=300,
    ),
    "full": Preset(
        seeds=5,
        small_samples=300,
        samples=600,
        validation=300,
        envs_per_speed=16,
        rollout_steps=300,
        eval_episodes=32,
        eval_steps=400,
        max_iterations=200_000,
    ),
}

# (row name, hidden sizes, training tuples: "small" or "samples", dataset: "dass" or "bc")
ROWS = (
    ("300 samples", (16, 16), "small", "dass"),
    ("600 samples", (16, 16), "samples", "dass"),
    ("(512, 512)", (512, 512), "samples", "dass"),
    ("(8, 8)", (8, 8), "samples", "dass"),
    ("no noise", (16, 16), "samples", "bc"),
)
# Relabelling rows (row name, whether the student walks under the four robustness conditions): the
# "600 samples" row's set and network, plus the preset's relabelling rounds.
RELABEL_ROWS = (
    ("600 DASS + rounds", False),
    ("600 DASS + perturbed rounds", True),
)
RELABEL_HIDDEN = (16, 16)
# The relabelling rows' control: as many plain DASS tuples as a relabelling row fits, into the same
# network, so the table tells what relabelling adds from what more tuples add.
SAME_SIZE_ROW = "DASS, relabelled size"


def relabelled_size(preset: Preset) -> int:
    """Tuples a relabelling row fits: the 600-sample row's plus every round's."""
    return preset.samples + preset.relabel_rounds * preset.relabel_tuples


def relabelling_of(preset: Preset, perturbed: bool) -> dass.Relabelling:
    """The rounds of a relabelling row."""
    return dass.Relabelling(
        rounds=preset.relabel_rounds, tuples_per_speed=preset.relabel_tuples, perturbed=perturbed
    )


def relabel_visit(preset: Preset, speed: float, seed: int) -> dass.CollectConfig:
    """Where a relabelling row's student walks: the expert's collection shape at the table's speed."""
    return dass.CollectConfig(
        speeds=(speed,),
        tuples_per_speed=preset.relabel_tuples,
        envs_per_speed=preset.envs_per_speed,
        steps=preset.rollout_steps,
        seed=seed,
    )


def check_relabelling(env_params, preset: Preset, speed: float) -> None:
    """The relabelling rows' settings, checked before anything compiles (errors name the field)."""
    for _, perturbed in RELABEL_ROWS:
        relabelling = relabelling_of(preset, perturbed).validate()
        for k in range(1, relabelling.rounds + 1):
            relabelling.round_config(relabel_visit(preset, speed, 0), k).validate(env_params)
