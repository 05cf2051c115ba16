"""DASS (Deterministic Action, Stochastic State) collection and datasets.

    data = collect(env_params, expert, CollectConfig(speeds=(0.0,), tuples_per_speed=600), source=...)
    save_dataset("in_place.npz", data); data = load_dataset("in_place.npz")
    sets = collect_each(env_params, [backward, forward], cfg)  # a dataset per speed, side by side
    both = union([forward, backward])            # distillation = union, provenance kept per tuple
    train, val = split(both, num_validation=300, seed=0)
    dass = to_dass_data(train)                   # what ppo's fused PPO+DASS update consumes
    more = relabel(env_params, learner, expert, cfg, round_index=1, states_of=..., labels_of=...)
    guide = union([guide, more])                 # one DAgger-style round of on-policy relabelling

Collection runs the expert with Gaussian action noise in many auto-resetting envs (one jitted
lax.scan) and stores, at every visited state, the raw observation and the expert's noise-free mean
action there. Behaviour cloning is the same with no noise (states of the deterministic rollout).

Keeping only tuples of rollouts that did not fall (survived_only): an episode's tuples are kept if
the episode ended by the time limit (env max_steps) or was still running when the collection
horizon ended; an episode that ended by a fall, low reward or NaN loses all its tuples.
From the kept tuples of each speed, exactly `tuples_per_speed` are drawn at random without
replacement (deterministic by seed), so every visited step of every episode is equally likely.

Perturbed collection (conditions): each speed's robots are split evenly across named robustness
conditions (evaluate.ROBUSTNESS_CONDITIONS: action noise, heavier pelvis, pushes), set in each
robot's env task; the collector's own action noise comes on top.

On-policy relabelling (relabel, not in the paper): a guided learner fits the guide's tuples yet can
drift to states the guide never visited, where nothing holds it. A round rolls out the learner with
its own action noise, keeps the states it visits and labels them with the guide's deterministic
action, DAgger-style: ordinary DASS tuples, so a round's set joins the guide by union() and feeds
the same fused update.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np

import cassie_model as cm
from dass_mjx import env as env_lib
from dass_mjx import evaluate as eval_lib
from dass_mjx import networks, npzfile, program_store

DATASET_SCHEMA = "dass-mjx-dataset/1"
# The meaning of the observation numbers: env.observe, in the blocks of cassie_model.policy_layout
# (robot values mirrored in the second half cycle, then the reference at the next phase). Files
# carry its version (obs_layout) and, since it was added, its block list (obs_blocks).
OBS_LAYOUT = cm.OBS_LAYOUT
# What dataset files named the same layout before cassie_model.policy_layout named it for every file.
LEGACY_OBS_LAYOUTS = ("dass-mjx-obs/1",)
ACTION_SIZE = cm.ACTION_SIZE
# Per-tuple arrays: name -> (dtype, trailing shape); obs and action are (N, OBS_SIZE) and (N, ACTION_SIZE).
TUPLE_FIELDS = {
    "obs": (np.float32, (cm.OBS_SIZE,)),
    "action": (np.float32, (ACTION_SIZE,)),
    "speed": (np.float32, ()),  # commanded speed, m/s
    "phase": (np.int32, ()),  # reference phase 0..27 at the state
    "episode": (np.int32, ()),  # episode id, unique within its source
    "step": (np.int32, ()),  # control step in the episode at the state
    "episode_fell": (np.bool_, ()),  # the episode this tuple is from ended by a fall (survived_only: never)
    "source": (np.int32, ()),  # index into Dataset.sources
}


class DatasetError(ValueError):
    """A dataset file or array is missing, corrupted, or of another schema/shape; the message says which."""


class CollectionError(ValueError):
    """A collection setting is invalid, or the rollouts gave too few tuples; the message says which."""


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    speeds: tuple[float, ...]  # the speed grid; each speed gets exactly tuples_per_speed tuples
    tuples_per_speed: int = 600
    envs_per_speed: int = 4
    steps: int = 300  # collection horizon, control steps per env (the authors: 300-step rollouts)
    action_std: float | None = None  # None: the expert's own exp(log_std); 0: behaviour cloning
    survived_only: bool = True
    seed: int = 0
    # Robustness conditions (evaluate.ROBUSTNESS_CONDITIONS) the robots of each speed are split
    # evenly across; () : the env config's own settings for every robot.
    conditions: tuple[str, ...] = ()

    def validate(self, env_params: env_lib.EnvParams | None = None) -> CollectConfig:
        if not self.speeds:
            raise CollectionError("speeds: at least one speed is needed")
        if len(set(self.speeds)) != len(self.speeds):
            raise CollectionError(f"speeds must be distinct, got {self.speeds}")
        for name in ("tuples_per_speed", "envs_per_speed", "steps"):
            if int(getattr(self, name)) < 1:
                raise CollectionError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if self.tuples_per_speed > self.envs_per_speed * self.steps:
            raise CollectionError(
                f"tuples_per_speed {self.tuples_per_speed} exceeds the envs_per_speed * steps = "
                f"{self.envs_per_speed * self.steps} states visited per speed"
            )
        if self.action_std is not None and self.action_std < 0:
            raise CollectionError(f"action_std must be >= 0 or None, got {self.action_std}")
        unknown = [c for c in self.conditions if c not in eval_lib.ROBUSTNESS_CONDITIONS]
        if unknown or len(set(self.conditions)) != len(self.conditions):
            raise CollectionError(
                f"conditions must be distinct names of {list(eval_lib.ROBUSTNESS_CONDITIONS)}, "
                f"got {list(self.conditions)}"
            )
        if self.conditions and self.envs_per_speed % len(self.conditions):
            raise CollectionError(
                f"envs_per_speed {self.envs_per_speed} does not split evenly across the "
                f"{len(self.conditions)} conditions {list(self.conditions)}"
            )
        if env_params is not None:
            if env_params.cfg.action_noise != 0:
                raise CollectionError(
                    f"the env config's action_noise is {env_params.cfg.action_noise}; the "
                    "collector adds the noise (action_std), so the env's must be 0"
                )
            lo, hi = env_params.cfg.gait_speed_span()
            outside = [s for s in self.speeds if s < lo - 1e-9 or s > hi + 1e-9]
            if outside:
                raise CollectionError(
                    f"speeds {outside} lie outside the env's gait range [{lo}, {hi}] "
                    f"of {env_params.cfg.gaits}"
                )
        return self

    @property
    def mode(self) -> str:
        return "behaviour_cloning" if self.action_std == 0 else "dass"


@dataclasses.dataclass(frozen=True)
class Dataset:
    """DASS tuples (numpy, host) with per-tuple metadata and the metadata of each source collection."""

    obs: np.ndarray
    action: np.ndarray
    speed: np.ndarray
    phase: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    episode_fell: np.ndarray
    source: np.ndarray
    sources: tuple[dict, ...]

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in TUPLE_FIELDS}

    def validate(self, where: str = "dataset") -> Dataset:
        n = len(self)
        for name, (dtype, tail) in TUPLE_FIELDS.items():
            a = getattr(self, name)
            if a.shape[1:] != tail:
                what = {"obs": "observation size", "action": "action size"}.get(name, "shape")
                raise DatasetError(
                    f"{where}: {name} has {what} {a.shape[1:]}, expected {tail} "
                    f"(observation layout {OBS_LAYOUT})"
                )
            if a.shape[0] != n:
                raise DatasetError(
                    f"{where}: mismatched array lengths: {name} has {a.shape[0]} tuples, obs has {n}"
                )
            if a.dtype != dtype:
                raise DatasetError(f"{where}: {name} has dtype {a.dtype}, expected {np.dtype(dtype)}")
        if n and (self.source.min() < 0 or self.source.max() >= len(self.sources)):
            raise DatasetError(f"{where}: source index out of range [0, {len(self.sources)})")
        if not (np.isfinite(self.obs).all() and np.isfinite(self.action).all()):
            raise DatasetError(f"{where}: non-finite observations or actions")
        return self

    def take(self, index) -> Dataset:
        index = np.asarray(index)
        return dataclasses.replace(self, **{k: v[index] for k, v in self.arrays().items()})

    def checksum(self) -> str:
        return networks.checksum(self.arrays())


def make_dataset(sources: Sequence[dict], **arrays) -> Dataset:
    """A Dataset from array-likes, cast to the schema's dtypes."""
    cast = {name: np.asarray(arrays[name], dtype) for name, (dtype, _) in TUPLE_FIELDS.items()}
    return Dataset(**cast, sources=tuple(sources)).validate()


# ---------------------------------------------------------------------------------------------
# Collection


def expert_source(path: str | Path, header: dict) -> dict:
    """The expert's identity for a dataset's provenance: its file and the checksum in its header."""
    return {
        "expert": str(path),
        "expert_checksum": header.get("checksum"),
        "expert_hidden": header.get("hidden"),
    }


def action_std_of(policy: networks.Policy, cfg: CollectConfig) -> np.ndarray:
    std = np.exp(np.asarray(policy.log_std, np.float32)) if cfg.action_std is None else cfg.action_std
    return np.broadcast_to(np.asarray(std, np.float32), (ACTION_SIZE,)).copy()


def collection_tasks(env_params: env_lib.EnvParams, cfg: CollectConfig) -> env_lib.Task:
    """Per-robot tasks (robots grouped by speed): each speed's robots split evenly across cfg.conditions,
    in their order; without conditions every robot has the env config's settings."""
    return _tasks(env_params, cfg.speeds, cfg.envs_per_speed, cfg.conditions)


def _tasks(env_params, speeds, envs_per_speed: int, conditions: tuple[str, ...]) -> env_lib.Task:
    robot_speed = jp.repeat(jp.asarray(speeds, jp.float32), envs_per_speed)
    conditions = conditions or ("no_noise",)  # no_noise: the env config's own settings
    per_condition = envs_per_speed // len(conditions)
    which = jp.tile(jp.repeat(jp.arange(len(conditions)), per_condition), len(speeds))
    tasks = [eval_lib.condition_tasks(env_params, c, robot_speed) for c in conditions]
    return jax.tree.map(lambda *xs: jp.stack(xs)[which, jp.arange(which.shape[0])], *tasks)


def collect(
    env_params: env_lib.EnvParams,
    policy: networks.Policy,
    cfg: CollectConfig,
    source: dict | None = None,
    max_rollouts: int = 1,
) -> Dataset:
    """Exactly cfg.tuples_per_speed tuples for each speed of cfg.speeds (in the order of the grid).

    Speed i of the grid draws its randomness from cfg.seed + i alone, so its tuples are those a
    collection of that speed alone with that seed gives (episode ids aside).
    With survived_only, a speed whose rollout kept too few tuples (its robots fell under the
    exploration noise) is rolled out again with fresh keys, by the same compiled program, and the
    surviving tuples of its rollouts are pooled: up to max_rollouts rollouts in all. Raises
    CollectionError when even those kept fewer tuples than asked.
    """
    cfg.validate(env_params)
    std = action_std_of(policy, cfg)
    rows = _collect_rows(
        env_params, policy, cfg.speeds, np.tile(std, (len(cfg.speeds), 1)), cfg, max_rollouts
    )
    meta = _meta(env_params, cfg, source, std, [kept for _, kept, _ in rows], max(r for _, _, r in rows))
    flat = {k: np.concatenate([row[k] for row, _, _ in rows]) for k in rows[0][0]}
    return make_dataset([meta], **flat, source=np.zeros(len(flat["obs"]), np.int32))


def collect_each(
    env_params: env_lib.EnvParams,
    policies: networks.Policy | Sequence[networks.Policy],
    cfg: CollectConfig,
    source: dict | None = None,
    max_rollouts: int = 1,
    pad_to: int = 1,
) -> list[Dataset]:
    """One dataset per speed of cfg.speeds, speed i's that of collect(env_params, policies[i], cfg
    with speeds (s_i,) and seed cfg.seed + i), from one rollout of every speed side by side.

    policies: one per speed (stacked: networks.stack_policies), or one for all. The rollout's cost
    on a GPU hardly depends on its robots, so a grid costs about what one speed does; pad_to
    pads the grid (repeating its last speed) so that grids of up to pad_to speeds share a program."""
    cfg.validate(env_params)
    speeds = list(cfg.speeds)
    shared = isinstance(policies, networks.Policy)
    per_speed = [policies] * len(speeds) if shared else list(policies)
    if len(per_speed) != len(speeds):
        raise CollectionError(f"{len(per_speed)} policies for the {len(speeds)} speeds {speeds}")
    stds = np.stack([action_std_of(p, cfg) for p in per_speed])
    pad = max(int(pad_to), len(speeds)) - len(speeds)
    speeds_padded, stds_padded = speeds + speeds[-1:] * pad, np.concatenate([stds, stds[-1:].repeat(pad, 0)])
    if shared or len(speeds_padded) == 1:
        policy = per_speed[0]
    else:
        policy = networks.stack_policies(per_speed + per_speed[-1:] * pad)
    rows = _collect_rows(env_params, policy, speeds_padded, stds_padded, cfg, max_rollouts, len(speeds))
    robots = len(speeds_padded) * cfg.envs_per_speed
    out = []
    for i, (s, (row, kept, rollouts)) in enumerate(zip(speeds, rows)):
        alone = dataclasses.replace(cfg, speeds=(s,), seed=cfg.seed + i)
        row = {**row, "episode": _as_alone(row["episode"], i, robots, cfg.envs_per_speed, cfg.steps)}
        meta = _meta(env_params, alone, source, stds[i], [kept], rollouts)
        out.append(make_dataset([meta], **row, source=np.zeros(len(row["obs"]), np.int32)))
    return out


def _collect_rows(env_params, policy, speeds, stds, cfg: CollectConfig, max_rollouts: int, real=None):
    """Per speed of the first `real` of `speeds` (all by default): (its n tuples as arrays, how many
    it kept, over how many rollouts). Speed i's keys come from cfg.seed + i; every rollout runs all
    speeds, and a speed pools only the rollouts it needed."""
    if max_rollouts < 1:
        raise CollectionError(f"max_rollouts must be >= 1, got {max_rollouts}")
    real = len(speeds) if real is None else real
    n, envs, steps = cfg.tuples_per_speed, cfg.envs_per_speed, cfg.steps
    robots = len(speeds) * envs
    tasks = _tasks(env_params, speeds, envs, cfg.conditions)
    keys = jp.stack([jax.random.PRNGKey(cfg.seed + i) for i in range(len(speeds))])
    rollouts, kept = [], np.zeros((0, real), np.int64)
    # Without survived_only every state is kept, and validate() ensured one rollout visits n.
    while len(rollouts) < max_rollouts and (not rollouts or (kept.sum(0) < n).any()):
        r = len(rollouts)
        out = jax.device_get(
            _collect(
                env_lib.program_params(env_params),  # one compiled collection for every reward
                policy,
                tasks,
                jp.asarray(stds, jp.float32),
                jp.bool_(cfg.survived_only),
                keys if r == 0 else jax.vmap(jax.random.fold_in, (0, None))(keys, r),
                envs,
                steps,
                n,
            )
        )
        kept = np.vstack([kept, np.asarray(out.pop("kept_per_speed"))[:real]])
        # Episode ids stay unique across rollouts: a robot ends at most `steps` episodes per rollout.
        out["episode"] = out["episode"] + r * robots * (steps + 1)
        rollouts.append(out)
    total = kept.cumsum(0)
    short = {float(s): int(t) for s, t in zip(speeds, total[-1]) if t < n}
    if short:
        raise CollectionError(
            f"too few kept tuples at speeds {short} (kept count each, over {len(rollouts)} rollout(s)) for "
            f"tuples_per_speed {n}: raise envs_per_speed, steps or max_rollouts, or set survived_only=False"
        )
    rows = []
    for i in range(real):
        used = int(np.argmax(total[:, i] >= n)) + 1
        parts = [{k: v[i] for k, v in ro.items()} for ro in rollouts[:used]]
        row = parts[0] if used == 1 else _pool_survivors(parts, n, cfg.seed + i)
        rows.append((row, int(total[used - 1, i]), used))
    return rows


def _as_alone(episode, i: int, robots: int, envs: int, steps: int):
    """Episode ids of speed i of a grid of `robots` robots, as a collection of that speed alone
    (envs robots) names them: rollout, episodes the robot ended before, robot within its speed."""
    rollout, rest = np.divmod(episode, robots * (steps + 1))
    done, robot = np.divmod(rest, robots)
    return rollout * envs * (steps + 1) + done * envs + (robot - i * envs)


def _meta(env_params, cfg: CollectConfig, source, std, kept, rollouts) -> dict:
    meta = {
        **(source or {}),
        "obs_layout": OBS_LAYOUT,
        "obs_size": cm.OBS_SIZE,
        "mode": cfg.mode,
        "action_std": np.asarray(std).tolist(),
        "speeds": list(cfg.speeds),
        "tuples_per_speed": cfg.tuples_per_speed,
        "envs_per_speed": cfg.envs_per_speed,
        "steps": cfg.steps,
        "survived_only": cfg.survived_only,
        "seed": cfg.seed,
        "kept_per_speed": list(kept),
        "rollouts": rollouts,
        "env": dataclasses.asdict(env_params.cfg),
        # Only when set: the headers of unperturbed collections stay as they were.
        **({"conditions": list(cfg.conditions)} if cfg.conditions else {}),
    }
    return json.loads(json.dumps(meta))  # plain JSON values, as a loaded file has them


def _pool_survivors(rollouts: list[dict], n: int, seed: int) -> dict:
    """One speed's n tuples drawn uniformly from the surviving ones its rollouts returned (each
    returns all it kept up to n), in (rollout, robot, step) order. Only survived_only collections
    need more than one rollout."""
    joined = {k: np.concatenate([r[k] for r in rollouts]) for k in rollouts[0]}
    rng = np.random.default_rng([seed, len(rollouts)])
    index = np.sort(rng.choice(np.flatnonzero(~joined["episode_fell"]), n, replace=False))
    return {k: v[index] for k, v in joined.items()}


def _speed_set_axes(env_params: env_lib.EnvParams):
    # vmap axes for EnvParams with only the speed set batched: each robot gets a one-speed set, so every
    # reset (including step_autoreset's) draws that robot's own speed again.
    return jax.tree.map(lambda _: None, env_params).replace(speed_set=0, speed_count=0)


@program_store.jit(static_argnums=(6, 7, 8))
def _collect(
    env_params, policy, tasks, action_std, survived_only, keys, envs_per_speed, steps, tuples_per_speed
):
    rollout = _rollout(env_params, policy, tasks, action_std, keys, envs_per_speed, steps)
    fell = _episode_fell(rollout.pop("done"), rollout.pop("fell"))
    keep = ~fell | ~survived_only  # traced, so both settings share one compile
    rollout["episode_fell"] = fell
    select_keys = jax.vmap(jax.random.fold_in, (0, None))(keys, 1)
    return _select_per_speed(rollout, keep, select_keys, keys.shape[0], envs_per_speed, tuples_per_speed)


def _rollout(env_params, policy, tasks, action_std, keys, envs_per_speed, steps):
    """(steps, robots) records of the noisy policy (a stack: one per speed) in auto-resetting envs,
    one task per robot (tasks are traced: perturbed and unperturbed collections share one compile).
    keys: one per speed; action_std: (speeds, action size)."""
    robot_speed = tasks.speed
    robots = robot_speed.shape[0]
    per_robot = env_params.replace(speed_set=robot_speed[:, None], speed_count=jp.ones(robots, jp.int32))
    axes = _speed_set_axes(env_params)
    split = jax.vmap(jax.random.split, (0, None))
    k_reset, k_noise = jp.swapaxes(split(keys, 2), 0, 1)
    reset_keys = split(k_reset, envs_per_speed).reshape((robots,) + keys.shape[1:])
    noise_keys = jp.swapaxes(split(k_noise, steps), 0, 1)  # (steps, speeds, key)
    std = jp.repeat(action_std, envs_per_speed, axis=0)
    reset = jax.vmap(env_lib.reset, in_axes=(axes, 0, 0))
    state = reset(per_robot, reset_keys, tasks)
    env_step = jax.vmap(env_lib.step_autoreset, in_axes=(axes, 0, 0))
    normal = jax.vmap(lambda k: jax.random.normal(k, (envs_per_speed, ACTION_SIZE)))

    def one(state, k):
        mean = networks.grouped_mean_action(policy, state.obs)
        nxt = env_step(per_robot, state, mean + std * normal(k).reshape(mean.shape))
        # episodes_done counts this robot's finished episodes: (robot, count) names the episode.
        record = dict(
            obs=state.obs,
            action=mean,
            speed=state.task.speed,
            phase=state.phase,
            episode=state.episodes_done * robots + jp.arange(robots),
            step=state.step_count,
            done=nxt.done,
            fell=nxt.done & ~nxt.truncated,
        )
        return nxt, record

    _, records = jax.lax.scan(one, state, noise_keys)
    return records


def _episode_fell(done, fell):
    """Per (step, robot): whether the episode this step belongs to ends by a fall. A reverse scan
    carries each episode's outcome back over its steps; episodes cut by the horizon did not fall."""

    def back(outcome, x):
        done_t, fell_t = x
        outcome = jp.where(done_t, fell_t, outcome)
        return outcome, outcome

    _, out = jax.lax.scan(back, jp.zeros(done.shape[1], bool), (done, fell), reverse=True)
    return out


def _select_per_speed(records, keep, keys, num_speeds, envs_per_speed, n):
    """n kept tuples per speed (speed i drawing with keys[i]), uniformly without replacement, in
    (robot, step) order."""
    steps = keep.shape[0]

    def by_speed(x):  # (steps, robots, ...) -> (speeds, envs_per_speed * steps, ...), robot-major
        x = jp.swapaxes(x, 0, 1)
        return x.reshape((num_speeds, envs_per_speed * steps) + x.shape[2:])

    keep = by_speed(keep)
    uniform = jax.vmap(lambda k: jax.random.uniform(k, keep.shape[1:]))(keys)
    score = jp.where(keep, uniform, 2.0)  # dropped tuples sort last
    index = jp.sort(jp.argsort(score, axis=-1)[:, :n], axis=-1)
    take = lambda x: jp.take_along_axis(by_speed(x), index.reshape(index.shape + (1,) * (x.ndim - 2)), axis=1)  # noqa: E731
    out = {k: take(v) for k, v in records.items()}
    out["kept_per_speed"] = keep.sum(-1)
    return out


# ---------------------------------------------------------------------------------------------
# On-policy relabelling (DAgger-style)


@dataclasses.dataclass(frozen=True)
class Relabelling:
    """Rounds of on-policy relabelling; 0 rounds is the paper's method."""

    rounds: int = 0
    tuples_per_speed: int = 600  # per round, at each speed of the grid
    perturbed: bool = False  # the learner visits its states under the four robustness conditions

    def validate(self) -> Relabelling:
        if int(self.rounds) < 0:
            raise CollectionError(f"relabelling rounds must be >= 0, got {self.rounds}")
        if int(self.tuples_per_speed) < 1:
            raise CollectionError(f"relabelling tuples_per_speed must be >= 1, got {self.tuples_per_speed}")
        return self

    @property
    def conditions(self) -> tuple[str, ...]:
        return tuple(eval_lib.ROBUSTNESS_CONDITIONS) if self.perturbed else ()

    def round_config(self, visit: CollectConfig, round_index: int) -> CollectConfig:
        """Round k's collection: visit's speeds, robots and horizon, this config's tuples and
        conditions, the learner's own action std, a seed of its own. Every visited state counts,
        falls included: the states before a fall are where the learner needs the guide most."""
        return dataclasses.replace(
            visit,
            tuples_per_speed=self.tuples_per_speed,
            conditions=self.conditions,
            action_std=None,
            survived_only=False,
            seed=visit.seed + 1000 * round_index,
        )


def relabel(
    env_params: env_lib.EnvParams,
    learner: networks.Policy,
    guide: networks.Policy,
    cfg: CollectConfig,
    round_index: int,
    states_of: dict | str,
    labels_of: dict | str,
    max_rollouts: int = 1,
) -> Dataset:
    """One relabelling round: the learner's states (collect's rollout, with the learner's action std
    unless cfg.action_std says otherwise, under cfg.conditions), labelled with the guide's mean
    action. Its sources say whose states, whose labels, and the round."""
    visited = collect(env_params, learner, cfg, max_rollouts=max_rollouts)
    return relabelled(visited, guide, relabel_marks(cfg, round_index, states_of, labels_of))


def relabel_marks(cfg: CollectConfig, round_index: int, states_of: dict | str, labels_of: dict | str) -> dict:
    """What a relabelled set's sources add: whose states (visited how), whose labels, which round."""
    return {
        "mode": "relabelled",
        "visit_mode": cfg.mode,
        "states_of": states_of,
        "labels_of": labels_of,
        "round": int(round_index),
    }


def relabelled(states: Dataset, guide: networks.Policy, marks: dict) -> Dataset:
    """The same states with the guide's deterministic actions; marks join every source's metadata."""
    sources = json.loads(json.dumps([{**src, **marks} for src in states.sources]))
    action = np.asarray(_mean_action(guide, jp.asarray(states.obs)), np.float32)
    return dataclasses.replace(states, action=action, sources=tuple(sources)).validate()


@jax.jit
def _mean_action(policy, obs):
    return policy.mean_action(obs)


# ---------------------------------------------------------------------------------------------
# Combining, splitting, and handing to PPO


def union(datasets: Sequence[Dataset]) -> Dataset:
    """Concatenation; each tuple's source index is shifted to point at its own source metadata."""
    if not datasets:
        raise DatasetError("union of no datasets")
    offsets = np.cumsum([0] + [len(d.sources) for d in datasets[:-1]])
    arrays = {
        name: np.concatenate([getattr(d, name) for d in datasets])
        for name in TUPLE_FIELDS
        if name != "source"
    }
    source = np.concatenate([d.source + off for d, off in zip(datasets, offsets)])
    # Episode ids stay unique within a source, so (source, episode) still names one episode.
    return make_dataset([s for d in datasets for s in d.sources], **arrays, source=source)


def split(dataset: Dataset, num_validation: int = 300, seed: int = 0) -> tuple[Dataset, Dataset]:
    """(train, validation): a random num_validation tuples held out, deterministic by seed."""
    if not 0 < num_validation < len(dataset):
        raise DatasetError(f"num_validation must be in (0, {len(dataset)}), got {num_validation}")
    perm = np.random.default_rng(seed).permutation(len(dataset))
    return dataset.take(np.sort(perm[num_validation:])), dataset.take(np.sort(perm[:num_validation]))


def subset(dataset: Dataset, n: int, seed: int = 0) -> Dataset:
    """n tuples drawn without replacement (e.g. the 300-sample row of Table I from a 600-tuple set)."""
    if not 0 < n <= len(dataset):
        raise DatasetError(f"subset size must be in (0, {len(dataset)}], got {n}")
    return dataset.take(np.sort(np.random.default_rng(seed).permutation(len(dataset))[:n]))


def to_dass_data(dataset: Dataset, capacity: int | None = None):
    """The tuples in PPO's fixed-capacity guide buffer (default: ppo's power-of-two capacity)."""
    from dass_mjx import ppo

    return ppo.DassData.padded(dataset.obs, dataset.action, capacity)


# ---------------------------------------------------------------------------------------------
# Files: .npz of the per-tuple arrays plus a JSON header (schema, layout, sources, checksum).


def save_dataset(path: str | Path, dataset: Dataset, metadata: dict | None = None) -> Path:
    """Write atomically: validate first, write a temporary file, then rename it over `path`."""
    path = Path(path)
    dataset.validate(str(path))
    arrays = dataset.arrays()
    header = {
        "schema": DATASET_SCHEMA,
        "obs_layout": OBS_LAYOUT,
        "obs_blocks": cm.obs_blocks_record(),
        "obs_size": cm.OBS_SIZE,
        "action_size": ACTION_SIZE,
        "num_tuples": len(dataset),
        "sources": list(dataset.sources),
        "checksum": networks.checksum(arrays),
        "metadata": metadata or {},
    }
    networks.remove_stale_temps(path)
    return npzfile.write(path, arrays, header)


def load_dataset(path: str | Path) -> Dataset:
    flat, header = npzfile.read(
        path, schema=DATASET_SCHEMA, checksum=networks.checksum, error=DatasetError, what="dataset file"
    )
    layout_ok = header.get("obs_layout") in (OBS_LAYOUT, *LEGACY_OBS_LAYOUTS)
    if not layout_ok or header.get("obs_size") != cm.OBS_SIZE:
        raise DatasetError(
            f"{path}: observation layout {header.get('obs_layout')!r} of size "
            f"{header.get('obs_size')}, expected {OBS_LAYOUT!r} of size {cm.OBS_SIZE}"
        )
    mismatch = cm.obs_blocks_mismatch(header["obs_blocks"]) if "obs_blocks" in header else None
    if mismatch:  # files written before obs_blocks existed have the layout their obs_layout names
        raise DatasetError(f"{path}: observation blocks differ from cassie_model.policy_layout's: {mismatch}")
    missing = sorted(set(TUPLE_FIELDS) - set(flat))
    if missing:
        raise DatasetError(f"{path}: missing arrays {missing}")
    return Dataset(**{k: flat[k] for k in TUPLE_FIELDS}, sources=tuple(header["sources"])).validate(str(path))


def dataset_header(path: str | Path) -> dict:
    """The JSON header alone (for provenance of students trained on the file)."""
    return npzfile.read_header(path)


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
