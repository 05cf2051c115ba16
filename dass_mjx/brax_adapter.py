"""Brax `Env` interface over the functional env, so Brax's own PPO (or wrappers) can train it:

    from brax.training.agents.ppo import train as brax_ppo
    env = CassieBraxEnv(EnvConfig(gaits=("forward",)))
    brax_ppo.train(environment=env, ...)

Brax's wrappers add episode limits and auto-reset; the env's own 400-step limit is reported as
`info["truncation"]`, which Brax's PPO uses for bootstrapping.
"""

from __future__ import annotations

import jax.numpy as jp
from brax.envs.base import Env, State

import cassie_model as cm
from dass_mjx import env as env_lib


class CassieBraxEnv(Env):
    def __init__(self, cfg: env_lib.EnvConfig | None = None):
        self.params = env_lib.make_params(cfg or env_lib.EnvConfig())

    def _wrap(self, s: env_lib.EnvState, metrics: dict) -> State:
        return State(
            pipeline_state=s,
            obs=s.obs,
            reward=s.reward,
            done=s.done.astype(jp.float32),
            metrics=metrics,
            info={"truncation": s.truncated.astype(jp.float32)},
        )

    def reset(self, rng) -> State:
        s = env_lib.reset(self.params, rng)
        return self._wrap(s, {"tracking": s.info["tracking"]})

    def step(self, state: State, action) -> State:
        s = env_lib.step(self.params, state.pipeline_state, action)
        nxt = self._wrap(s, {"tracking": s.info["tracking"]})
        # Brax's wrappers keep their own entries in info (step counts, first states): carry them over.
        return nxt.replace(info={**state.info, **nxt.info})

    @property
    def observation_size(self) -> int:
        return cm.OBS_SIZE

    @property
    def action_size(self) -> int:
        return cm.ACTION_SIZE

    @property
    def backend(self) -> str:
        return "mjx"
