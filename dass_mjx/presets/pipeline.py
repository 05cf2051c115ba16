"""The scales of the design process A to F (experiments.pipeline; experiments.iterate,
stage_report and guide_gap open a run at its preset) and its variants.

PRESETS: `cpu-smoke` keeps every stage but shrinks it (its policies are too small to walk), `cpu`
has the paper's tuple counts and evaluation length with a PPO small enough for a CPU, `gpu` is
the paper's scale. VARIANTS: a preset whose named design iterations change beyond the paper's
method; PRESETS holds each variant under its name too, as its base preset. check_preset names
what would fail minutes into a run, before anything compiles.

A stage records the fields of the preset that it reads (dass_mjx.stages.READS) and is done while
that record matches: changing a preset's field reruns the stages that read it, and what depends
on them. TOO_SMALL_TO_WALK: said of a preset at the start of its run and in its report.
"""

from __future__ import annotations

import dataclasses

from dass_mjx import dass, ppo
from dass_mjx.design import Collection
from dass_mjx.errors import ConfigError
from dass_mjx.presets import GPU_PPO, SMOKE_PPO

SPEED_RANGE = (-0.4, 1.2)  # m/s: the range the distilled policy C and everything after it cover


@dataclasses.dataclass(frozen=True)
class Preset:
    ppo: ppo.PPOConfig  # the PPO learner of every design iteration (B_rl, B_finetune, C_*, E_rl, F)
    iterations: int  # PPO iterations per design iteration
    guide_per_speed: int  # DASS tuples per speed guiding a design iteration (the paper: 3000)
    guide_total: int | None  # every guide set subsampled to this many (None: keep all)
    compress_per_speed: int  # tuples per speed of a compression (the paper: 600)
    validation: int  # held out of each compression's set
    collection: Collection  # the shape of every DASS collection (one compiled rollout for all)
    sup_max_iterations: int  # of a compression's supervised fit (it stops earlier on its tolerance)
    sup_window: int  # the fit stops once its loss improves too little over this many iterations
    eval_episodes: int  # report: episodes per robustness condition
    eval_steps: int  # report: control steps of an evaluation episode
    grid_step: float = 0.08  # m/s between the speeds of the grid over SPEED_RANGE
    sparse_step: float = 0.4  # m/s between the speeds D_sparse is compressed from
    pad_hidden: tuple[int, ...] = (256, 256)  # every policy is evaluated at this size (zero-padded)
    # Leave the env state out of PPO checkpoints: at 8192 robots it is hundreds of MB, too much to
    # carry a sitting to the next machine. A resumed stage then restarts its episodes.
    portable_checkpoints: bool = False


PRESETS = {
    "cpu-smoke": Preset(
        ppo=SMOKE_PPO,
        iterations=10,
        guide_per_speed=90,
        guide_total=90,
        compress_per_speed=60,
        validation=30,
        collection=Collection(per_call=100, envs_per_speed=4, steps=40, survived_only=False),
        sup_max_iterations=1000,
        sup_window=500,
        eval_episodes=2,
        eval_steps=40,
        grid_step=0.4,
        sparse_step=0.8,
    ),
    # Between the two, for a machine without a GPU: the paper's tuple counts and 400-step
    # evaluations, PPO small enough for a CPU (32 robots, 300 iterations = 154 k env steps per
    # design iteration; the DASS term does most of the work: guided from scratch, B_rl walked its
    # 400 steps after ~120 iterations, while C_mid still fell at 0 and 0.2 m/s after 150), a
    # 0.2 m/s grid and 4 episodes per condition. About three hours on 2 cores, in sittings.
    "cpu": Preset(
        ppo=ppo.PPOConfig(num_envs=32, unroll_length=16, num_minibatches=4, update_epochs=4),
        iterations=300,
        guide_per_speed=3000,
        guide_total=None,
        compress_per_speed=600,
        validation=300,
        collection=Collection(per_call=3000, envs_per_speed=16, steps=300, survived_only=True),
        sup_max_iterations=20_000,
        sup_window=1000,
        eval_episodes=4,
        eval_steps=400,
        grid_step=0.2,
    ),
    "gpu": Preset(
        ppo=GPU_PPO,
        # 100 iterations = 16 M env steps per design iteration. Unguided, the forward expert met its
        # goal from scratch in 23 to 26 M (benchmarks/results/time-to-walk-*); a guided run starts
        # from the guide's behaviour (at the cpu preset B_rl walked after 61 k env steps), so the
        # RL term gets the rest to move the new reward.
        iterations=100,
        guide_per_speed=3000,
        guide_total=None,
        compress_per_speed=600,
        validation=300,
        collection=Collection(per_call=3000, envs_per_speed=16, steps=300, survived_only=True),
        sup_max_iterations=200_000,
        sup_window=1000,
        eval_episodes=32,
        eval_steps=400,
        portable_checkpoints=True,
    ),
}


# The stages that run PPO (dass_mjx.stages holds them; a test checks the two agree).
GUIDED_AND_FINE_TUNED = ("B_rl", "B_finetune", "C_mid", "C_back", "C_fast", "E_rl", "F")

_RELABEL_CHANGES = {
    **{
        name: {"relabelling": dass.Relabelling(rounds=1, tuples_per_speed=3000)}
        for name in ("B_rl", "C_mid", "C_back", "C_fast")
    },
    "F": {"dass_weight_final": 1.0},
}

# Variants of a preset that change some design iterations beyond the paper's method. Their other
# stages keep the configs of the preset's own run, so pointed at a copy of it (--out), a variant
# reruns only the stages it changes and what depends on them.
VARIANTS = {
    # One DAgger-style round halfway through each iteration guided by a tracking expert (B_rl
    # stood on states 2.5x farther from its guide than the expert's own; one round outside the
    # pipeline made it step again: B_rl-r1 in docs/pipeline-gpu/README.md), and F's guide weight
    # falling from the paper's 10 to 1 (at w = 1 F lifted its feet to 12 cm, at 10 to 4.7 cm).
    "gpu-relabel": ("gpu", _RELABEL_CHANGES),
    # gpu-relabel with three rounds in B_rl (at iterations 25, 50 and 75): one round halfway left it
    # standing (0.25 cm foot lift), three rounds in experiments.iterate made it step (3.3 cm,
    # docs/pipeline-gpu-relabel/checks/B_rl-r3). Pointed at a copy of the gpu-relabel run, it
    # reruns B_rl and B only.
    "gpu-relabel-b3": (
        "gpu",
        {
            **_RELABEL_CHANGES,
            "B_rl": {"relabelling": dass.Relabelling(rounds=3, tuples_per_speed=3000)},
        },
    ),
    # The paper's method on cheaper training physics: Newton 2 instead of the model's 4 (1.36x env
    # steps/s at 8192 robots on an H100, benchmarks/results/solver-settings-*.json; the shipped
    # experts walk unchanged under it in MuJoCo C, benchmarks/results/solver-fidelity-cpu.json).
    "gpu-newton2": (
        "gpu",
        {name: {"solver_iterations": 2} for name in GUIDED_AND_FINE_TUNED},
    ),
}
PRESETS.update({name: PRESETS[base] for name, (base, _) in VARIANTS.items()})


# Said at the start of a run and in its report: a smoke run's falls are its scale, not the method.
TOO_SMALL_TO_WALK = {
    "cpu-smoke": "cpu-smoke checks that every stage runs; its policies are too small to walk (10 PPO "
    "iterations of 16 robots, 60-tuple compressions) and fall in most episodes. Walking policies: "
    "python -m experiments.main (the shipped experts), docs/pipeline-cpu/, docs/pipeline-gpu/."
}


def check_preset(p: Preset) -> None:
    """What would otherwise fail minutes into a run, named before anything compiles."""
    p.ppo.validate()
    if p.iterations < 1 or p.eval_episodes < 1 or p.eval_steps < 1 or p.sup_max_iterations < 1:
        raise ConfigError("iterations, eval_episodes, eval_steps and sup_max_iterations must be >= 1")
    compress_keep = p.compress_per_speed + p.validation + 1  # A and B compress one speed
    for name, keep in (
        ("guide_per_speed", p.guide_per_speed),
        ("compress_per_speed + validation + 1", compress_keep),
    ):
        if keep > p.collection.per_call:
            raise ConfigError(
                f"{name} = {keep} exceeds the {p.collection.per_call} tuples one collection call gives"
            )
    lo, hi = SPEED_RANGE
    for name, step in (("grid_step", p.grid_step), ("sparse_step", p.sparse_step)):
        n = (hi - lo) / step
        if step <= 0 or abs(n - round(n)) > 1e-6:
            raise ConfigError(f"{name} {step} must divide the {lo}..{hi} m/s range into whole steps")
