"""Several PPO learners in one program (PureJaxRL style): a sweep over seeds, hyperparameters and
rewards costs one compile.

A population is the train iteration vmapped over a leading member axis: each member has its own
train state (seed), traced hyperparameters (ppo.HParams: learning rates, gamma, clip, the guide
weight, ...) and task arrays of the env (reward weights, termination threshold, clearance height,
speed commands); the model, the reference gaits and the DASS guide are shared. Only what shapes
the program must agree between members: network widths, env counts, epochs, gaits.

    members = [Member(seed=s, hparams=(("actor_lr", lr),)) for s in (0, 1) for lr in (2e-4, 6e-4)]
    ts, histories = population.train(cfg, members)   # cfg: a train.TrainConfig
    policy = population.member(ts, 2).policy(cfg.ppo.actor_hidden)

The members' results equal separate runs of train.jitted_iteration's program (a test checks it).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import jax
import jax.numpy as jp

from dass_mjx import env as env_lib
from dass_mjx import ppo

# The EnvParams arrays a member may set (env_lib.TRACED_FIELDS of EnvConfig end up in these).
MEMBER_ARRAYS = (
    "reward_weights",
    "min_reward",
    "clearance_height",
    "speed_lo",
    "speed_hi",
    "speed_set",
    "speed_count",
)


@dataclasses.dataclass(frozen=True)
class Member:
    """One learner: its seed, the PPOConfig hyperparameters it changes (ppo.HPARAM_FIELDS, e.g.
    learn_std 1 to train its action std), its initial log std (None: the config's) and the
    EnvConfig fields it changes (env_lib.TRACED_FIELDS: reward, min_reward, clearance_height,
    speed_range, speeds)."""

    seed: int = 0
    hparams: tuple[tuple[str, float], ...] = ()
    env: tuple[tuple[str, object], ...] = ()
    log_std: float | None = None

    def ppo_config(self, cfg: ppo.PPOConfig) -> ppo.PPOConfig:
        """cfg as a single run of this member has it."""
        init = {} if self.log_std is None else {"log_std": self.log_std}
        return dataclasses.replace(cfg, **dict(self.hparams), **init)

    def label(self) -> str:
        parts = [
            f"seed={self.seed}",
            *(f"{k}={v}" for k, v in self.hparams),
            *([f"log_std={self.log_std}"] if self.log_std is not None else []),
            *(f"{k}={v}" for k, v in self.env),
        ]
        return " ".join(parts)


def check_members(members) -> tuple[Member, ...]:
    """Named before anything compiles: an empty population, an unknown field, a bad value."""
    members = tuple(members)
    if not members:
        raise ppo.ConfigError("a population needs at least one member")
    for i, m in enumerate(members):
        for name, value in m.hparams:
            if name not in ppo.HPARAM_FIELDS:
                raise ppo.ConfigError(
                    f"member {i}: {name!r} is not a traced hyperparameter; expected one of "
                    f"{sorted(ppo.HPARAM_FIELDS)}"
                )
            if not math.isfinite(float(value)):
                raise ppo.ConfigError(f"member {i}: {name} = {value} is not finite")
            if name == "learn_std" and float(value) not in (0.0, 1.0):
                raise ppo.ConfigError(f"member {i}: learn_std = {value} must be 0 or 1")
        if m.log_std is not None and not math.isfinite(float(m.log_std)):
            raise ppo.ConfigError(f"member {i}: log_std = {m.log_std} is not finite")
        for name, _ in m.env:
            if name not in env_lib.TRACED_FIELDS:
                raise ppo.ConfigError(
                    f"member {i}: env field {name!r} shapes the program and cannot differ "
                    f"between members; expected one of {sorted(env_lib.TRACED_FIELDS)}"
                )
    return members


def _stack(trees):
    return jax.tree.map(lambda *xs: jp.stack(xs), *trees)


def member(tree, i: int):
    """Member i's slice of a population's train state (or metrics)."""
    return jax.tree.map(lambda x: x[i], tree)


def init(cfg, members) -> tuple[env_lib.EnvParams, ppo.TrainState]:
    """The population's env params (task arrays stacked per member, the rest shared) and train
    states (stacked), each member initialized as a single run of its seed would be."""
    members = check_members(members)
    params = []
    for m in members:
        env_cfg = dataclasses.replace(cfg.env, **dict(m.env)).validate()
        params.append(env_lib.program_params(env_lib.make_params(env_cfg)))
    shared = params[0]
    states = [ppo.init(m.ppo_config(cfg.ppo), p, jax.random.PRNGKey(m.seed)) for p, m in zip(params, members)]
    stacked = shared.replace(**{f: jp.stack([getattr(p, f) for p in params]) for f in MEMBER_ARRAYS})
    return jax.device_put((stacked, _stack(states)), _device())


def member_params(env_params: env_lib.EnvParams, i: int) -> env_lib.EnvParams:
    """Member i's env params, as a single run of it has them."""
    return env_params.replace(**{f: getattr(env_params, f)[i] for f in MEMBER_ARRAYS})


def reset_pools(cfg, members, env_params: env_lib.EnvParams, iteration: int) -> env_lib.EnvState:
    """Each member's reset pool at an iteration, as its single run draws it (ppo.reset_pool),
    stacked; one program for all of them (the initial states')."""
    pools = [
        ppo.reset_pool(member_params(env_params, i), ppo.reset_pool_key(m.seed, iteration), cfg.ppo.num_envs)
        for i, m in enumerate(members)
    ]
    return jax.device_put(_stack(pools), _device())


def hparams(cfg, members, iteration: int) -> ppo.HParams:
    """Each member's traced hyperparameters at an iteration (the config's schedules: the guide
    weight unless the member sets it, the actor's learning rate from the member's)."""
    return _stack([cfg.hparams_at(iteration, **dict(m.hparams)) for m in members])


def jitted_iteration(cfg: ppo.PPOConfig, env_params: env_lib.EnvParams):
    """The train iteration over a population: (env_params, hp, ts, dass, fresh) -> (ts, metrics),
    with env_params' MEMBER_ARRAYS, hp, ts, the reset pools (reset_pools) and the metrics carrying
    the member axis first."""
    return _jitted(ppo.program_config(cfg), env_params.cfg, env_params.sim_dt)


@functools.lru_cache(maxsize=8)
def _jitted(cfg: ppo.PPOConfig, env_cfg: env_lib.EnvConfig, sim_dt: float):
    fields = [f.name for f in dataclasses.fields(env_lib.EnvParams) if f.metadata.get("pytree_node", True)]
    axes = env_lib.EnvParams(
        **{f: (0 if f in MEMBER_ARRAYS else None) for f in fields}, cfg=env_cfg, sim_dt=sim_dt
    )
    # Every input and output on one device, as train.jitted_iteration does over its mesh: the
    # outputs fed back in then match the inputs of the first call, and nothing compiles again.
    return jax.jit(
        jax.vmap(ppo.make_train_iteration(cfg), in_axes=(axes, 0, 0, None, 0)),
        donate_argnums=(2,),
        out_shardings=_device(),
    )


def _device() -> jax.sharding.Sharding:
    """Where a population lives: this process's first device (members are not split over devices)."""
    return jax.sharding.SingleDeviceSharding(jax.local_devices()[0])


def train(
    cfg, members, dass: ppo.DassData | None = None, log=None
) -> tuple[ppo.TrainState, list[list[dict]]]:
    """cfg.iterations iterations of every member; returns the stacked train state and each
    member's records (iteration, env_steps, iteration_s and the iteration's metrics). A member
    whose loss turns non-finite is marked "diverged" and keeps running (members do not mix).
    log(iteration, records, ts), when given, sees every iteration's records and train state."""
    cfg.validate()
    members = check_members(members)
    if dass is None and (
        cfg.ppo.dass_weight > 0 or any(dict(m.hparams).get("dass_weight", 0) > 0 for m in members)
    ):
        raise ppo.ConfigError("a dass_weight > 0 needs a DASS dataset")
    env_params, ts = init(cfg, members)
    dass = jax.device_put(dass if dass is not None else ppo.DassData.empty(), _device())
    iteration = jitted_iteration(cfg.ppo, env_params)
    histories: list[list[dict]] = [[] for _ in members]
    diverged = [False] * len(members)
    for it in range(cfg.iterations):
        t0 = time.perf_counter()
        hp = jax.device_put(hparams(cfg, members, it), _device())
        ts, metrics = iteration(env_params, hp, ts, dass, reset_pools(cfg, members, env_params, it))
        metrics = jax.device_get(metrics)
        dt = time.perf_counter() - t0
        for i, history in enumerate(histories):
            record = {k: float(v[i]) for k, v in metrics.items()}
            diverged[i] = diverged[i] or not math.isfinite(record["loss"])
            history.append(
                {
                    "iteration": it + 1,
                    "env_steps": (it + 1) * cfg.ppo.batch_size,
                    "iteration_s": dt,
                    "diverged": diverged[i],
                    **record,
                }
            )
        if log is not None:
            log(it + 1, [h[-1] for h in histories], ts)
    return ts, histories
