"""The scales of the distillation of the stepping-in-place, forward and backward experts into one
policy (experiments.distill).

PRESETS: `cpu-smoke` checks in a few minutes that everything runs, `cpu` has the paper's tuples
per speed on a coarser grid (a laptop CPU), `full` the paper's grid (a GPU).
"""

from __future__ import annotations

import dataclasses

from dass_mjx.design import speed_grid


@dataclasses.dataclass(frozen=True)
class Preset:
    seeds: int  # independent repeats (mean +- std across them)
    grids: dict  # expert gait -> the speeds its DASS tuples are collected and evaluated at
    tuples_per_speed: int  # DASS training tuples per speed (the validation split is collected on top)
    validation: int  # tuples held out of the union: the student's validation loss
    envs_per_speed: int  # robots collecting each speed's tuples
    rollout_steps: int  # collection horizon (control steps)
    eval_episodes: int  # evaluation episodes per speed and seed
    eval_steps: int  # control steps of an evaluation episode
    max_iterations: int  # of the student's supervised fit (it stops earlier on its tolerance)
    window: int = 1000  # the fit stops once its loss improves too little over this many iterations
    hidden: tuple[int, ...] = (64, 64)  # the student's hidden layers


PRESETS = {
    "cpu-smoke": Preset(
        seeds=3,
        grids={"backward": (-0.2,), "in_place": (0.0,), "forward": (0.4,)},
        tuples_per_speed=40,
        validation=30,
        envs_per_speed=4,
        rollout_steps=40,
        eval_episodes=2,
        eval_steps=40,
        max_iterations=2000,
        window=500,
    ),
    # The paper's 600 tuples per speed on a 2-core CPU in about 20 minutes: a coarser speed grid
    # (the ends of the range among its speeds), 6 episodes of 400 steps per speed.
    "cpu": Preset(
        seeds=2,
        grids={"backward": (-0.4, -0.2), "in_place": (0.0,), "forward": (0.2, 0.5, 0.8)},
        tuples_per_speed=600,
        validation=300,
        envs_per_speed=8,
        rollout_steps=300,
        eval_episodes=6,
        eval_steps=400,
        max_iterations=50_000,
    ),
    "full": Preset(
        seeds=3,
        grids={
            "backward": speed_grid(-0.4, -0.1, 0.1),
            "in_place": (0.0,),
            "forward": speed_grid(0.1, 0.8, 0.1),
        },
        tuples_per_speed=600,
        validation=300,
        envs_per_speed=16,
        rollout_steps=300,
        eval_episodes=16,
        eval_steps=400,
        max_iterations=200_000,
    ),
}
