"""Evaluation of a policy: batched episodes without auto-reset, and the paper's robustness protocol."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jp
import numpy as np

from dass_mjx import env as env_lib
from dass_mjx import networks, program_store
from dass_mjx.networks import Policy


def run_episodes(
    env_params: env_lib.EnvParams,
    policy: Policy,
    key,
    num_envs: int,
    steps: int | None = None,
    tasks: env_lib.Task | None = None,
    action_std: float = 0.0,
):
    """Run num_envs episodes of up to `steps` control steps; per-episode arrays (numpy).

    The deterministic policy acts (action_std 0) unless asked otherwise; perturbations come from
    each robot's task (default: the env config's). An episode that ends is frozen from then on.
    A stack of G policies (networks.stack_policies) runs G equal groups of envs side by side, in one
    compiled program: group g acts with policy g, and every group meets the same robots (initial
    states, env noise and action noise repeat across groups), so the groups compare like for like.
    """
    steps = env_params.cfg.max_steps if steps is None else int(steps)
    if steps < 1 or num_envs < 1:
        raise ValueError(f"run_episodes needs steps >= 1 and num_envs >= 1, got {steps} and {num_envs}")
    # program_params: evaluations under another reward or speed command share one compiled program
    return jax.device_get(
        _run(env_lib.program_params(env_params), policy, key, num_envs, steps, tasks, action_std)
    )


@program_store.jit(static_argnums=(3, 4))
def _run(env_params, policy, key, num_envs, steps, tasks, action_std):
    k_reset, k_act = jax.random.split(key)
    groups = networks.policy_groups(policy)
    if num_envs % groups:
        raise ValueError(f"{num_envs} envs do not split into {groups} equal policy groups")
    per_group = num_envs // groups
    keys = jp.tile(jax.random.split(k_reset, per_group), (groups, 1))
    if tasks is None:
        state = jax.vmap(functools.partial(env_lib.reset, env_params))(keys)
    else:
        state = jax.vmap(functools.partial(env_lib.reset, env_params))(keys, task=tasks)
    env_step = jax.vmap(functools.partial(env_lib.step, env_params))

    def one(carry, k):
        state, alive = carry
        mean = networks.grouped_mean_action(policy, state.obs)
        noise = jax.random.normal(k, (per_group,) + mean.shape[1:])
        action = mean + action_std * jp.tile(noise, (groups, 1))
        nxt = env_step(state, action)
        # Frozen episodes keep their last state (no reset), and count nothing more.
        nxt = jax.tree.map(lambda a, b: jp.where(_bcast(alive, a), a, b), nxt, state)
        # The env contains a NaN by keeping the last finite state, whose tracking is still high:
        # a step that went non-finite tracks 0 (its reward is 0 too), and is counted.
        finite_step = nxt.nan_resets == state.nan_resets
        out = dict(
            reward=nxt.reward * alive,
            tracking=nxt.info["tracking"] * alive * finite_step,
            speed=nxt.info["speed_forward"] * alive,
            alive=alive,
            non_finite_action=~jp.all(jp.isfinite(action), axis=-1) & alive,
            non_finite_state=~finite_step & alive,
            pelvis_angvel=jp.linalg.norm(nxt.data.qvel[:, 3:6], axis=-1) * alive,
            foot_height=env_lib.foot_heights_batch(nxt.data),
        )
        fell = nxt.done & ~nxt.truncated
        return (nxt, alive & ~nxt.done), (out, fell & alive)

    (_, alive), (out, fell) = jax.lax.scan(
        one, (state, jp.ones(num_envs, bool)), jax.random.split(k_act, steps)
    )
    n = jp.maximum(out["alive"].sum(0), 1)
    return {
        "speed_command": state.task.speed,
        "fell": fell.any(0),
        "steps": out["alive"].sum(0),
        "cumulative_reward": out["reward"].sum(0),
        "mean_reward": out["reward"].sum(0) / n,
        "mean_tracking": out["tracking"].sum(0) / n,
        "mean_speed": out["speed"].sum(0) / n,
        "pelvis_angvel": out["pelvis_angvel"].sum(0) / n,
        "foot_height": out["foot_height"],  # (steps, envs, 2), for gait measures
        "non_finite_actions": out["non_finite_action"].sum(0),  # steps whose action had a NaN or inf
        "non_finite": out["non_finite_state"].any(0),  # the episode ended on a non-finite state
    }


def _bcast(mask, x):
    return mask.reshape(mask.shape + (1,) * (x.ndim - 1))


def split_groups(ep: dict, groups: int) -> list[dict]:
    """Each policy's episodes of a run with a stack of `groups` policies (equal, contiguous groups)."""
    return [
        {k: np.split(v, groups, axis=1 if k == "foot_height" else 0)[g] for k, v in ep.items()}
        for g in range(groups)
    ]


def per_speed(ep: dict) -> dict:
    """speed (rounded to mm/s) -> mean speed, tracking, fall rate over the episodes at that command."""
    out = {}
    for s in np.unique(ep["speed_command"]):
        rows = ep["speed_command"] == s
        out[round(float(s), 3)] = {
            "speed": float(ep["mean_speed"][rows].mean()),
            "tracking": float(ep["mean_tracking"][rows].mean()),
            "fall_rate": float(ep["fell"][rows].mean()),
        }
    return out


def summarize(ep: dict) -> dict:
    """The metrics of the PPO issue's goal, as plain floats."""
    return {
        "episodes": int(len(ep["fell"])),
        "fall_rate": float(np.mean(ep["fell"])),
        "mean_step_tracking_reward": float(np.mean(ep["mean_tracking"])),
        "mean_cumulative_reward": float(np.mean(ep["cumulative_reward"])),
        "std_cumulative_reward": float(np.std(ep["cumulative_reward"])),
        "mean_speed_error": float(np.mean(np.abs(ep["mean_speed"] - ep["speed_command"]))),
        "mean_speed": float(np.mean(ep["mean_speed"])),
        "mean_speed_command": float(np.mean(ep["speed_command"])),
        "mean_episode_steps": float(np.mean(ep["steps"])),
        "mean_pelvis_angvel": float(np.mean(ep["pelvis_angvel"])),
        # A NaN policy's episodes end on their first step, as falls: these say why.
        "non_finite_episodes": int(np.sum(ep["non_finite"])),
        "non_finite_actions": int(np.sum(ep["non_finite_actions"])),
    }


# ---------------------------------------------------------------------------------------------
# The paper's robustness protocol (Table I): cumulative reward over 400 control steps.

ROBUSTNESS_CONDITIONS = {
    "no_noise": dict(),
    "action_noise_0.1": dict(action_noise=0.1),
    "pelvis_mass_+20%": dict(pelvis_mass_scale=1.2),
    "push_50N": dict(push_force=50.0, push_duration=0.2, push_period=3.0),
}


def robustness(
    env_params: env_lib.EnvParams,
    policy: Policy,
    key,
    episodes: int = 32,
    seeds: int = 1,
    speeds=None,
    steps: int = 400,
) -> dict:
    """All four conditions and all seeds in one batched run: each robot's task carries its condition.

    Each seed draws its own batch of `episodes` speeds (from the env's speed set or range, or from
    `speeds`) and initial phases. Per condition: mean/std/fall rate over all episodes, each seed's
    mean, and the mean of the seeds' means with the std across seeds (the paper's "mean +- std").
    """
    return robustness_many(env_params, [policy], key, episodes, seeds, speeds, steps)[0]


def robustness_many(
    env_params: env_lib.EnvParams,
    policies,
    key,
    episodes: int = 32,
    seeds: int = 1,
    speeds=None,
    steps: int = 400,
    speeds_each=None,
) -> list[dict]:
    """robustness() of several policies (of one depth, any widths) in one batched run; each policy
    meets the same robots, so its result is the one robustness() gives it alone. speeds_each: one
    speed set per policy, in place of `speeds` for all."""
    names = list(ROBUSTNESS_CONDITIONS)
    seed_keys = jax.random.split(key, seeds + 1)
    k_run = seed_keys[0]
    speed_sets = [speeds] * len(policies) if speeds_each is None else list(speeds_each)
    if len(speed_sets) != len(policies):
        raise ValueError(f"{len(speed_sets)} speed sets for {len(policies)} policies")

    def tasks_at(speeds):  # every condition for each seed's batch of episodes at these speeds
        batches = jp.concatenate([_robustness_speeds(env_params, k, episodes, speeds) for k in seed_keys[1:]])
        return [condition_tasks(env_params, name, batches) for name in names]

    tasks = jax.tree.map(lambda *xs: jp.concatenate(xs), *[t for s in speed_sets for t in tasks_at(s)])
    per_policy = episodes * seeds * len(names)
    stacked = policies[0] if len(policies) == 1 else networks.stack_policies(policies)
    ep = run_episodes(env_params, stacked, k_run, per_policy * len(policies), steps=steps, tasks=tasks)
    results = []
    for group in split_groups(ep, len(policies)):
        out = {}
        for i, name in enumerate(names):
            sl = slice(i * episodes * seeds, (i + 1) * episodes * seeds)
            out[name] = condition_summary(
                group["cumulative_reward"][sl].reshape(seeds, episodes),
                group["fell"][sl].reshape(seeds, episodes),
            )
        results.append(out)
    return results


def _robustness_speeds(env_params, key, episodes, speeds):
    if speeds is None:
        return jax.vmap(functools.partial(env_lib.sample_speed, env_params))(jax.random.split(key, episodes))
    return jax.random.choice(key, jp.asarray(speeds, jp.float32), (episodes,))


def condition_tasks(env_params: env_lib.EnvParams, condition: str, speeds) -> env_lib.Task:
    """Per-robot tasks of one robustness condition at the given commanded speeds."""
    base = env_lib.default_task(env_params, 0.0)
    base = base.replace(**{k: jp.float32(v) for k, v in ROBUSTNESS_CONDITIONS[condition].items()})
    speeds = jp.asarray(speeds, jp.float32)
    return jax.tree.map(lambda x: jp.broadcast_to(x, speeds.shape), base).replace(speed=speeds)


def condition_summary(cumulative: np.ndarray, fell: np.ndarray) -> dict:
    """cumulative, fell: (seeds, episodes). Over all episodes, and across the seeds' means."""
    seed_means = cumulative.mean(axis=1)
    return {
        "mean": float(cumulative.mean()),
        "std": float(cumulative.std()),
        "fall_rate": float(fell.mean()),
        "seed_means": [float(m) for m in seed_means],
        "mean_of_seed_means": float(seed_means.mean()),
        "std_across_seeds": float(seed_means.std()),
        "episodes": int(cumulative.size),
        "seeds": int(cumulative.shape[0]),
    }


@dataclasses.dataclass(frozen=True)
class GoalCheck:
    """The PPO issue's goal for the forward expert."""

    max_fall_rate: float = 0.05
    min_tracking: float = 0.75
    max_speed_error: float = 0.1

    def passed(self, summary: dict) -> bool:
        return (
            summary["fall_rate"] <= self.max_fall_rate
            and summary["mean_step_tracking_reward"] >= self.min_tracking
            and summary["mean_speed_error"] <= self.max_speed_error
            and summary.get("non_finite_actions", 0) == 0
            and summary.get("non_finite_episodes", 0) == 0
        )
