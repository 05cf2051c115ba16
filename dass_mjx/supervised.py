"""Supervised compression and distillation of DASS tuples into a policy of any size.

    policy, result = train_policy(train_obs, train_action, SupervisedConfig(hidden=(16, 16)),
                                  validation=(val_obs, val_action), log_std=expert.log_std)

The authors' protocol: Adam, batch 128, stop when the training loss improves less than 1e-5 over
1000 iterations. Iterations run in jitted chunks of `window` lax.scan steps, and the stopping test
compares the full training-set loss at the ends of consecutive chunks, so it costs one host sync
per chunk. The observation normalizer is fitted once on the training set; the result is a
networks.Policy like PPO's, so evaluation, DASS collection and export treat both alike.

Loss: mean over tuples of ||mu(s) - a||^2 (summed over the 10 action numbers), the same DASS
regression term as ppo.loss_fn.

With relabelling rounds (train_with_relabelling, not in the paper; 0 rounds is the paper's method):
after each fit the student walks with its action noise (optionally under the four robustness
conditions), the teacher labels the states it visited (dass.relabel), and a new student is fitted
from scratch on all tuples so far, DAgger's aggregation.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jp
import numpy as np
import optax

from dass_mjx import dass, networks, program_store
from dass_mjx.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class SupervisedConfig:
    hidden: tuple[int, ...] = (16, 16)
    learning_rate: float = 1e-3
    batch_size: int = 128
    tolerance: float = 1e-5  # stop when the training loss improves less than this ...
    window: int = 1000  # ... over this many iterations (also the jitted chunk length)
    max_iterations: int = 200_000
    seed: int = 0

    def validate(self) -> SupervisedConfig:
        if not self.hidden or any(int(h) < 1 for h in self.hidden):
            raise ConfigError(f"hidden must be positive layer sizes, got {self.hidden}")
        for name in ("batch_size", "window", "max_iterations"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if not self.learning_rate > 0:
            raise ConfigError(f"learning_rate must be > 0, got {self.learning_rate}")
        if self.tolerance < 0:
            raise ConfigError(f"tolerance must be >= 0, got {self.tolerance}")
        return self


@dataclasses.dataclass(frozen=True)
class SupervisedResult:
    train_loss: float
    validation_loss: float | None
    iterations: int
    stopped_by: str  # "tolerance" or "max_iterations"
    wall_s: float
    history: tuple[tuple[int, float], ...]  # (iteration, training loss) at each chunk end

    def metadata(self) -> dict:
        return {k: v for k, v in dataclasses.asdict(self).items() if k != "history"} | {
            "history": [list(h) for h in self.history]
        }


def regression_loss(hidden, actor, normalizer, obs, action):
    """mean ||mu(s) - a||^2 of actor_net(hidden) on raw observations."""
    mean = networks.actor_net(hidden).apply(actor, networks.normalize(obs, normalizer))
    return jp.mean(jp.sum((mean - action) ** 2, axis=-1))


@program_store.jit(static_argnums=(0, 1, 2))
def _start(hidden, learning_rate, action_size, key, obs):
    """The student's normalizer (fitted to obs), network, optimizer state and training key in one
    program: run op by op, they were dozens of small compiles (or cache loads) in every process,
    about 5 s of a warm design iteration on an H200."""
    k_init, k_train = jax.random.split(key)
    actor = networks.actor_net(hidden, action_size).init(k_init, obs[:1])
    return networks.fitted_normalizer(obs), actor, optax.adam(learning_rate).init(actor), k_train


@program_store.jit(static_argnums=(0, 1, 2, 3))
def _chunk(hidden, learning_rate, batch_size, steps, actor, opt_state, normalizer, obs, action, key):
    """`steps` Adam iterations on minibatches drawn with replacement; then the full training loss."""
    tx = optax.adam(learning_rate)
    loss_grad = jax.value_and_grad(functools.partial(regression_loss, hidden))

    def one(carry, k):
        actor, opt_state = carry
        idx = jax.random.randint(k, (batch_size,), 0, obs.shape[0])
        _, grads = loss_grad(actor, normalizer, obs[idx], action[idx])
        updates, opt_state = tx.update(grads, opt_state, actor)
        return (optax.apply_updates(actor, updates), opt_state), None

    (actor, opt_state), _ = jax.lax.scan(one, (actor, opt_state), jax.random.split(key, steps))
    return actor, opt_state, regression_loss(hidden, actor, normalizer, obs, action)


_full_loss = jax.jit(regression_loss, static_argnums=0)


def policy_loss(policy: networks.Policy, obs, action) -> float:
    """The regression (DASS) loss of a policy on tuples: mean ||mu(s) - a||^2."""
    return float(_full_loss(policy.hidden, policy.actor, policy.normalizer, obs, action))


def train_policy(
    obs, action, cfg: SupervisedConfig, validation: tuple | None = None, log_std=None
) -> tuple[networks.Policy, SupervisedResult]:
    """Fit actor_net(cfg.hidden) to (obs, action); log_std is carried into the Policy (default -2)."""
    cfg.validate()
    obs, action = jp.asarray(obs, jp.float32), jp.asarray(action, jp.float32)
    if obs.ndim != 2 or action.ndim != 2 or obs.shape[0] != action.shape[0] or obs.shape[0] == 0:
        raise ConfigError(
            f"obs (N, D) and action (N, A) must have the same N > 0, got {obs.shape}, {action.shape}"
        )
    start = time.perf_counter()
    normalizer, actor, opt_state, k_train = _start(
        tuple(cfg.hidden), cfg.learning_rate, action.shape[1], jax.random.PRNGKey(cfg.seed), obs
    )

    history, previous, iterations, stopped_by = [], None, 0, "max_iterations"
    while iterations < cfg.max_iterations:
        steps = min(cfg.window, cfg.max_iterations - iterations)
        actor, opt_state, loss = _chunk(
            tuple(cfg.hidden),
            cfg.learning_rate,
            cfg.batch_size,
            steps,
            actor,
            opt_state,
            normalizer,
            obs,
            action,
            jax.random.fold_in(k_train, iterations),
        )
        iterations += steps
        loss = float(loss)
        history.append((iterations, loss))
        if previous is not None and steps == cfg.window and previous - loss < cfg.tolerance:
            stopped_by = "tolerance"
            break
        previous = loss

    log_std = jp.full((action.shape[1],), -2.0) if log_std is None else jp.asarray(log_std, jp.float32)
    policy = networks.Policy(actor=actor, normalizer=normalizer, log_std=log_std, hidden=tuple(cfg.hidden))
    val_loss = None
    if validation is not None:
        val_obs, val_action = (jp.asarray(x, jp.float32) for x in validation)
        val_loss = float(_full_loss(cfg.hidden, actor, normalizer, val_obs, val_action))
    result = SupervisedResult(
        train_loss=history[-1][1],
        validation_loss=val_loss,
        iterations=iterations,
        stopped_by=stopped_by,
        wall_s=time.perf_counter() - start,
        history=tuple(history),
    )
    return policy, result


def train_on_dataset(train, cfg: SupervisedConfig, validation=None, log_std=None):
    """train_policy on dass.Dataset objects (train and optional validation split)."""
    val = (validation.obs, validation.action) if validation is not None else None
    return train_policy(train.obs, train.action, cfg, validation=val, log_std=log_std)


def train_with_relabelling(
    env_params,
    teacher: networks.Policy,
    train,
    cfg: SupervisedConfig,
    relabelling: dass.Relabelling,
    visit: dass.CollectConfig,
    validation=None,
    log_std=None,
    teacher_ref: dict | str = "teacher",
):
    """train_on_dataset, then relabelling.rounds rounds of: the student's own states labelled by the
    teacher, joined to the set, and a student fitted again on the whole set.

    visit: where the student walks (speeds, envs_per_speed, steps, seed); each round's tuple count
    and conditions come from `relabelling`. Returns (student, result, the aggregated set)."""
    relabelling.validate()
    for k in range(1, relabelling.rounds + 1):  # every round's config checked before anything runs
        relabelling.round_config(visit, k).validate(env_params)
    data = train
    student, result = train_on_dataset(data, cfg, validation, log_std)
    for k in range(1, relabelling.rounds + 1):
        more = dass.relabel(
            env_params,
            student,
            teacher,
            relabelling.round_config(visit, k),
            k,
            states_of=f"student of round {k - 1} ({list(cfg.hidden)})",
            labels_of=teacher_ref,
        )
        data = dass.union([data, more])
        student, result = train_on_dataset(data, cfg, validation, log_std)
    return student, result, data


def save_student(
    path,
    policy: networks.Policy,
    result: SupervisedResult,
    cfg: SupervisedConfig,
    dataset_checksum: str | None,
    command: str,
    extra: dict | None = None,
):
    """The student as a policy file with its provenance: dataset checksum, config, losses, command."""
    from dass_mjx import provenance

    metadata = {
        "kind": "supervised",
        "command": command,
        "config": dataclasses.asdict(cfg),
        "dataset_checksum": dataset_checksum,
        "hidden": list(cfg.hidden),
        "device": provenance.device_description(),
        **result.metadata(),
        **(extra or {}),
    }
    return networks.save_policy(path, policy, metadata)


@jax.jit
def _mean_action(policy, obs):
    return policy.mean_action(obs)


def predict(policy: networks.Policy, obs) -> np.ndarray:
    """The policy's deterministic actions for raw observations (numpy)."""
    return np.asarray(_mean_action(policy, jp.asarray(obs, jp.float32)))
