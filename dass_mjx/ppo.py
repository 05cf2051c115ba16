"""PPO and the DASS regression loss, fused in one pure, jitted training iteration.

    iteration: rollout (lax.scan over the unroll, vmapped envs) -> GAE -> epochs x minibatches
    minibatch loss = rl_weight * (clipped surrogate + vf_coef * value loss - ent_coef * entropy)
                     + dass_weight * mean ||mu_theta(s_D) - a_D||^2

With dass_weight = 0 it is plain PPO, with rl_weight = 0 pure imitation: one code path.

Normalizer and DASS: a DASS dataset stores raw observations. The learner normalizes them with its
own running statistics (updated from its on-policy rollouts only), so the regression acts on the
same inputs the policy sees at run time, and the dataset stays valid for any learner.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jp
import numpy as np
import optax
from brax.training.acme import running_statistics
from flax import struct

import cassie_model as cm
from dass_mjx import env as env_lib
from dass_mjx import networks, program_store
from dass_mjx.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO and the DASS loss: batch shape, optimizer, networks, loss weights."""

    num_envs: int = 4096  # simulated robots, split over the devices
    unroll_length: int = 32  # control steps each env runs per iteration; batch = num_envs * unroll_length
    num_minibatches: int = 8  # minibatches per epoch; must divide the batch
    update_epochs: int = 4  # passes over the batch per iteration
    gamma: float = 0.99  # discount per control step
    gae_lambda: float = 0.95  # lambda of the generalized advantage estimate
    clip_eps: float = 0.2  # PPO's clip range of the probability ratio: 1 +- clip_eps
    vf_coef: float = 0.5  # weight of the value loss
    ent_coef: float = 0.0  # weight of the entropy bonus (the paper uses none)
    actor_lr: float = 2e-4  # Adam learning rate of the actor and its log std
    critic_lr: float = 1e-3  # Adam learning rate of the critic
    max_grad_norm: float = 1.0  # gradients are clipped to this global norm (actor and critic each)
    actor_hidden: tuple[int, ...] = (256, 256)  # widths of the actor MLP's hidden layers (ReLU)
    critic_hidden: tuple[int, ...] = (256, 256)  # widths of the critic MLP's hidden layers (ReLU)
    # Initial log std of the rollouts' Gaussian action noise (exp(-2) ~ 0.135 rad, as the paper);
    # it stays there unless learn_std.
    log_std: float = -2.0
    learn_std: bool = False  # train the log std along with the actor (traced: 0 or 1 in HParams)
    rl_weight: float = 1.0  # weight of the PPO loss (0: pure imitation of the DASS tuples)
    dass_weight: float = 0.0  # the paper's w: weight of the DASS regression loss (10 when guided)
    dass_batch: int = 512  # DASS tuples per minibatch
    reward_scale: float = 1.0  # multiplies the rewards before the advantage estimate

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.unroll_length

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    def validate(self, num_devices: int = 1) -> PPOConfig:
        positive_ints = ("num_envs", "unroll_length", "num_minibatches", "update_epochs", "dass_batch")
        for name in positive_ints:
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if self.batch_size % self.num_minibatches:
            raise ConfigError(
                f"num_minibatches {self.num_minibatches} must divide the batch "
                f"num_envs * unroll_length = {self.batch_size}"
            )
        if self.num_envs % num_devices:
            raise ConfigError(f"num_envs {self.num_envs} must be divisible by the {num_devices} devices")
        for name in ("actor_lr", "critic_lr"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("rl_weight", "dass_weight", "vf_coef", "ent_coef", "max_grad_norm", "clip_eps"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("gamma", "gae_lambda"):
            if not 0 <= getattr(self, name) <= 1:
                raise ConfigError(f"{name} must be within [0, 1], got {getattr(self, name)}")
        if self.rl_weight == 0 and self.dass_weight == 0:
            raise ConfigError("rl_weight and dass_weight are both 0: nothing to learn from")
        if not all(h > 0 for h in self.actor_hidden + self.critic_hidden):
            raise ConfigError("hidden sizes must be positive")
        return self


# Hyperparameters that enter the iteration as traced numbers (HParams), not as constants of the
# program: runs that differ only in these share one compiled iteration.
HPARAM_FIELDS = (
    "gamma",
    "gae_lambda",
    "clip_eps",
    "vf_coef",
    "ent_coef",
    "actor_lr",
    "critic_lr",
    "max_grad_norm",
    "rl_weight",
    "dass_weight",
    "reward_scale",
    "learn_std",
)
MIN_DASS_CAPACITY = 2**16  # guide buffers of up to this many tuples all have one shape


@struct.dataclass
class HParams:
    """The traced hyperparameters of one iteration (float32 scalars); see PPOConfig for meanings."""

    gamma: jax.Array
    gae_lambda: jax.Array
    clip_eps: jax.Array
    vf_coef: jax.Array
    ent_coef: jax.Array
    actor_lr: jax.Array
    critic_lr: jax.Array
    max_grad_norm: jax.Array
    rl_weight: jax.Array
    dass_weight: jax.Array
    reward_scale: jax.Array
    learn_std: jax.Array  # 1: the log std follows its gradient, 0: it stays where it started

    @staticmethod
    def of(cfg: PPOConfig, **overrides) -> HParams:
        values = {name: overrides.get(name, getattr(cfg, name)) for name in HPARAM_FIELDS}
        return HParams(**{name: jp.float32(v) for name, v in values.items()})


def program_config(cfg: PPOConfig) -> PPOConfig:
    """cfg with the traced hyperparameters and the initial log std (a value of the train state)
    zeroed: what shapes the compiled iteration."""
    return dataclasses.replace(cfg, log_std=0.0, **{name: 0.0 for name in HPARAM_FIELDS})


@struct.dataclass
class DassData:
    """DASS tuples as the update consumes them: raw observations and deterministic actions, in a
    buffer of fixed capacity whose first `count` rows are valid. The capacity is a power of two
    (at least MIN_DASS_CAPACITY), so guides of different sizes, and a guide that grows between
    relabelling rounds, share one compiled iteration."""

    obs: jax.Array  # (capacity, cm.OBS_SIZE)
    action: jax.Array  # (capacity, cm.ACTION_SIZE)
    count: jax.Array  # int32: valid rows at the front

    @staticmethod
    def padded(obs, action, capacity: int | None = None) -> DassData:
        n = int(obs.shape[0])
        if n < 1 or action.shape[0] != n:
            raise ConfigError(
                f"DASS data needs at least one tuple and one action per observation, "
                f"got {n} observations and {action.shape[0]} actions"
            )
        capacity = capacity or dass_capacity(n)
        if capacity < n:
            raise ConfigError(f"DASS buffer capacity {capacity} is smaller than its {n} tuples")

        def pad(x):  # on the host: eager device ops would each load a program of their own
            out = np.zeros((capacity,) + tuple(x.shape[1:]), np.float32)
            out[:n] = np.asarray(x, np.float32)
            return out

        return DassData(pad(obs), pad(action), np.int32(n))

    @staticmethod
    def empty(
        obs_size: int = cm.OBS_SIZE, action_size: int = cm.ACTION_SIZE, capacity: int | None = None
    ) -> DassData:
        # One dummy tuple: with dass_weight 0 the term is computed and weighted by 0 (same code path).
        return DassData.padded(np.zeros((1, obs_size)), np.zeros((1, action_size)), capacity)


def dass_capacity(n: int) -> int:
    return max(MIN_DASS_CAPACITY, 1 << (int(n) - 1).bit_length())


@struct.dataclass
class TrainState:
    actor: Any
    critic: Any
    log_std: jax.Array
    actor_opt: Any
    critic_opt: Any
    normalizer: running_statistics.RunningStatisticsState
    env_state: env_lib.EnvState
    rng: jax.Array
    iteration: jax.Array
    env_steps: jax.Array

    def policy(self, hidden) -> networks.Policy:
        return networks.Policy(self.actor, self.normalizer, self.log_std, tuple(hidden))


def _optimizers(hp: HParams | PPOConfig):
    """Adam after global-norm clipping. Built inside the iteration from traced numbers, so the
    learning rates and the clip are not constants of the program; the state's structure does not
    depend on them, so init builds it from the config's floats."""

    def make(lr):
        return optax.chain(optax.clip_by_global_norm(hp.max_grad_norm), optax.adam(lr))

    return make(hp.actor_lr), make(hp.critic_lr)


def init(cfg: PPOConfig, env_params: env_lib.EnvParams, key) -> TrainState:
    k_actor, k_critic, k_env, k_next = jax.random.split(key, 4)
    ts = TrainState(
        **_init_learner(program_config(cfg), cfg.log_std, k_actor, k_critic),
        env_state=reset_pool(env_params, k_env, cfg.num_envs),
        rng=k_next,
        iteration=jp.int32(0),
        env_steps=jp.int32(0),
    )
    return strong_types(ts)


def init_shapes(cfg: PPOConfig, env_params: env_lib.EnvParams, key) -> TrainState:
    """init's result as shapes and dtypes, without running it: from the stored programs of its
    parts where the store has them (program_store: a warm start traces nothing here), else
    traced, and those traces serve the real call."""
    k_actor, k_critic, k_env, k_next = jax.eval_shape(lambda k: tuple(jax.random.split(k, 4)), key)
    env_keys = jax.eval_shape(lambda k: jax.random.split(k, cfg.num_envs), k_env)
    scalar = jax.ShapeDtypeStruct((), jp.int32)
    ts = TrainState(
        **_init_learner.eval_shape(program_config(cfg), cfg.log_std, k_actor, k_critic),
        env_state=_reset_batch.eval_shape(env_params, env_keys),
        rng=k_next,
        iteration=scalar,
        env_steps=scalar,
    )
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype), ts)


@program_store.jit(static_argnums=(0,))
def _init_learner(cfg: PPOConfig, log_std, k_actor, k_critic) -> dict:
    """Networks, log std, optimizer states and normalizer in one program: run op by op, they were
    dozens of small compiles in every process (about 3 s of a warm start on a 2-core CPU)."""
    dummy = jp.zeros((1, cm.OBS_SIZE))
    actor = networks.actor_net(cfg.actor_hidden).init(k_actor, dummy)
    critic = networks.critic_net(cfg.critic_hidden).init(k_critic, dummy)
    log_std = jp.full((cm.ACTION_SIZE,), log_std, jp.float32)
    actor_tx, critic_tx = _optimizers(cfg)
    return dict(
        actor=actor,
        critic=critic,
        log_std=log_std,
        actor_opt=actor_tx.init((actor, log_std)),
        critic_opt=critic_tx.init(critic),
        normalizer=networks.init_normalizer(cm.OBS_SIZE),
    )


def strong_types(tree):
    """The tree with no weakly typed leaves. The iteration's outputs are strongly typed, so a
    weakly typed input (jp.full(2, jp.inf) is one) would make the second call compile again."""
    return jax.tree.map(
        lambda x: jax.lax.convert_element_type(x, jp.result_type(x)) if _is_weak(x) else x, tree
    )


def _is_weak(x) -> bool:
    return bool(getattr(getattr(x, "aval", None), "weak_type", False))


@program_store.jit
def _reset_batch(env_params, keys):
    return jax.vmap(env_lib.reset, in_axes=(None, 0))(env_params, keys)


def reset_pool(env_params: env_lib.EnvParams, key, num_envs: int) -> env_lib.EnvState:
    """A reset state per env, by the initial state's own program: the iteration's auto-resets
    start their new episodes from these (one pool per iteration; an env whose episode ends twice in
    one unroll starts both from its pool state). Resetting inside the rollout instead puts a
    second copy of MJX's forward into the iteration's program (on a 2-core CPU a scan of env steps
    compiled in 51 s with it, 32 s without) and runs it at every step."""
    return strong_types(_reset_batch(env_params, jax.random.split(key, num_envs)))


def compile_reset_ahead(env_params: env_lib.EnvParams, key, num_envs: int) -> bool:
    """The program of reset_pool(env_params, key, num_envs), compiled in a background thread where
    programs are stored (program_store.StoredJit.compile_ahead); False where they are not."""
    keys = jax.eval_shape(lambda k: jax.random.split(k, num_envs), key)
    return _reset_batch.compile_ahead(env_params, keys)


def reset_pool_key(seed: int, iteration: int):
    """The key of a run's reset pool at an iteration: a resumed run draws the same pools."""
    return jax.random.fold_in(jax.random.PRNGKey(seed + 2_000_003), iteration)


def gaussian_log_prob(x, mean, log_std):
    return jp.sum(-0.5 * ((x - mean) / jp.exp(log_std)) ** 2 - log_std - 0.5 * jp.log(2 * jp.pi), axis=-1)


@struct.dataclass
class Transition:
    obs: jax.Array
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    reward: jax.Array
    done: jax.Array
    truncated: jax.Array


def rollout(cfg: PPOConfig, env_params, ts: TrainState, key, fresh: env_lib.EnvState | None = None):
    """Unroll the stochastic policy for cfg.unroll_length steps in all envs; ended episodes start
    again from `fresh` (reset_pool), or are reset in the rollout where it is None."""
    actor_apply = networks.actor_net(cfg.actor_hidden).apply
    critic_apply = networks.critic_net(cfg.critic_hidden).apply
    autoreset = functools.partial(env_lib.step_autoreset, env_params)
    env_step = functools.partial(jax.vmap(autoreset), fresh=fresh)  # vmap maps keyword args over axis 0

    def one_step(env_state, k):
        obs = env_state.obs
        obs_n = networks.normalize(obs, ts.normalizer)
        mean = actor_apply(ts.actor, obs_n)
        action = mean + jp.exp(ts.log_std) * jax.random.normal(k, mean.shape)
        value = critic_apply(ts.critic, obs_n)[..., 0]
        nxt = env_step(env_state, action)
        tr = Transition(
            obs,
            action,
            gaussian_log_prob(action, mean, ts.log_std),
            value,
            nxt.reward,
            nxt.done,
            nxt.truncated,
        )
        return nxt, (tr, nxt)

    env_state, (traj, states) = jax.lax.scan(one_step, ts.env_state, jax.random.split(key, cfg.unroll_length))
    last_value = critic_apply(ts.critic, networks.normalize(env_state.obs, ts.normalizer))[..., 0]
    return env_state, traj, last_value, states


def gae(hp: HParams, traj: Transition, last_value):
    """Generalized advantage estimation; a time-limit end bootstraps with the current value.
    traj fields are [T, B], last_value [B]; returns advantages and value targets, [T, B]."""
    next_values = jp.concatenate([traj.value[1:], last_value[None]], axis=0)
    terminal = traj.done & ~traj.truncated
    next_values = jp.where(traj.truncated, traj.value, jp.where(terminal, 0.0, next_values))
    deltas = traj.reward * hp.reward_scale + hp.gamma * next_values - traj.value

    def back(adv, x):
        delta, done = x
        adv = delta + hp.gamma * hp.gae_lambda * (1.0 - done) * adv
        return adv, adv

    _, adv = jax.lax.scan(
        back, jp.zeros_like(last_value), (deltas, traj.done.astype(jp.float32)), reverse=True
    )
    return adv, adv + traj.value


def loss_fn(cfg: PPOConfig, hp: HParams, actor_and_std, critic, normalizer, mb, dass_mb):
    """The fused loss of one minibatch ([M] rows) and one DASS minibatch ([dass_batch] rows)."""
    actor, log_std = actor_and_std
    actor_apply = networks.actor_net(cfg.actor_hidden).apply
    obs_n = networks.normalize(mb["obs"], normalizer)
    mean = actor_apply(actor, obs_n)
    value = networks.critic_net(cfg.critic_hidden).apply(critic, obs_n)[..., 0]
    log_ratio = gaussian_log_prob(mb["action"], mean, log_std) - mb["log_prob"]
    ratio = jp.exp(log_ratio)
    adv = mb["advantage"]
    surrogate = -jp.mean(jp.minimum(ratio * adv, jp.clip(ratio, 1 - hp.clip_eps, 1 + hp.clip_eps) * adv))
    value_loss = 0.5 * jp.mean((value - mb["target"]) ** 2)
    entropy = jp.sum(log_std + 0.5 * jp.log(2 * jp.pi * jp.e))
    dass_mean = actor_apply(actor, networks.normalize(dass_mb.obs, normalizer))
    dass_loss = jp.mean(jp.sum((dass_mean - dass_mb.action) ** 2, axis=-1))
    rl_loss = surrogate + hp.vf_coef * value_loss - hp.ent_coef * entropy
    total = hp.rl_weight * rl_loss + hp.dass_weight * dass_loss
    return total, {
        "loss": total,
        "surrogate": surrogate,
        "value_loss": value_loss,
        "dass_loss": dass_loss,
        # from the log-ratio: a ratio that underflows to 0 (the first updates of a fresh
        # network move the policy far) would make log(ratio) -inf
        "approx_kl": jp.mean(jp.expm1(log_ratio) - log_ratio),
        "clip_frac": jp.mean(jp.abs(ratio - 1) > hp.clip_eps),
    }


def make_train_iteration(cfg: PPOConfig):
    """The whole training iteration as one pure function (env_params, hp, ts, dass, fresh) ->
    (ts, metrics); jit it (or take jitted_iteration's). fresh: the reset pool the rollout's ended
    episodes start from (reset_pool; None resets inside the rollout, a larger program).

    Everything a design iteration changes is an argument, not a closure: the env params (model,
    reference tables, reward weights, speed commands), the hyperparameters hp (learning rates, the
    guide weight w, ...) and the DASS buffer. So experts and design stages share one compiled
    program, and XLA does not spend its compile time folding them as constants. Only the fields
    of program_config(cfg) (sizes, network widths, epochs) shape the program.
    """
    cfg = program_config(cfg)
    grad_fn = jax.grad(functools.partial(loss_fn, cfg), argnums=(1, 2), has_aux=True)

    def sgd_step(carry, mb_and_key, hp: HParams, dass: DassData, normalizer):
        actor, log_std, critic, actor_opt, critic_opt = carry
        actor_tx, critic_tx = _optimizers(hp)
        mb, key = mb_and_key
        idx = jax.random.randint(key, (cfg.dass_batch,), 0, dass.count)
        dass_mb = DassData(dass.obs[idx], dass.action[idx], dass.count)
        (g_actor, g_critic), metrics = grad_fn(hp, (actor, log_std), critic, normalizer, mb, dass_mb)
        g_actor = (g_actor[0], hp.learn_std * g_actor[1])  # a zero gradient leaves Adam's step at 0
        upd, actor_opt = actor_tx.update(g_actor, actor_opt, (actor, log_std))
        actor, log_std = optax.apply_updates((actor, log_std), upd)
        upd, critic_opt = critic_tx.update(g_critic, critic_opt, critic)
        critic = optax.apply_updates(critic, upd)
        return (actor, log_std, critic, actor_opt, critic_opt), metrics

    def iteration(
        env_params: env_lib.EnvParams,
        hp: HParams,
        ts: TrainState,
        dass: DassData,
        fresh: env_lib.EnvState | None = None,
    ):
        key, k_roll, k_epochs = jax.random.split(ts.rng, 3)
        env_state, traj, last_value, states = rollout(cfg, env_params, ts, k_roll, fresh)
        advantage, target = gae(hp, traj, last_value)
        flat = lambda x: x.reshape((cfg.batch_size,) + x.shape[2:])  # noqa: E731
        batch = {
            "obs": flat(traj.obs),
            "action": flat(traj.action),
            "log_prob": flat(traj.log_prob),
            "advantage": flat(advantage),
            "target": flat(target),
        }
        batch["advantage"] = (batch["advantage"] - batch["advantage"].mean()) / (
            batch["advantage"].std() + 1e-8
        )

        def epoch(carry, k):
            k_perm, k_dass = jax.random.split(k)
            perm = jax.random.permutation(k_perm, cfg.batch_size)
            mbs = jax.tree.map(
                lambda x: x[perm].reshape((cfg.num_minibatches, cfg.minibatch_size) + x.shape[1:]), batch
            )
            keys = jax.random.split(k_dass, cfg.num_minibatches)
            # The loss normalizes with the statistics that sampled the actions, so the PPO ratio
            # compares like with like; the normalizer is updated after the epochs.
            step = functools.partial(sgd_step, hp=hp, dass=dass, normalizer=ts.normalizer)
            return jax.lax.scan(step, carry, (mbs, keys))

        carry = (ts.actor, ts.log_std, ts.critic, ts.actor_opt, ts.critic_opt)
        carry, metrics = jax.lax.scan(epoch, carry, jax.random.split(k_epochs, cfg.update_epochs))
        actor, log_std, critic, actor_opt, critic_opt = carry
        metrics = jax.tree.map(jp.mean, metrics)
        metrics.update(rollout_metrics(traj, states, ts.env_state))
        normalizer = running_statistics.update(ts.normalizer, traj.obs.reshape(-1, traj.obs.shape[-1]))
        ts = ts.replace(
            actor=actor,
            log_std=log_std,
            critic=critic,
            actor_opt=actor_opt,
            critic_opt=critic_opt,
            normalizer=normalizer,
            env_state=env_state,
            rng=key,
            iteration=ts.iteration + 1,
            env_steps=ts.env_steps + cfg.batch_size,
        )
        return ts, metrics

    return iteration


def rollout_metrics(traj: Transition, states: env_lib.EnvState, start: env_lib.EnvState) -> dict:
    done = traj.done.astype(jp.float32)
    n_done = jp.maximum(done.sum(), 1.0)
    return {
        "reward": traj.reward.mean(),
        "episode_return": jp.sum(states.last_return * done) / n_done,
        "episode_length": jp.sum(states.last_length * done) / n_done,
        "episodes": done.sum(),
        "nan_resets": jp.sum(states.nan_resets[-1] - start.nan_resets),  # counters are kept across resets
        "tracking": states.info["tracking"].mean(),
    }
