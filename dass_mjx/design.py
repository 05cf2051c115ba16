"""Iterative design with changing rewards (the paper's Fig. 3): the pieces the pipeline chains.

- Stages: a stage is a function of a folder; `run_stage` skips it when its recorded config and
  all its outputs are there, and reruns it otherwise. A stage's config holds the checksums of
  the files it reads, so a rerun upstream that changes a file reruns everything downstream.
- One design iteration (`design_iteration`): PPO on a new reward from scratch, with the fused
  DASS term on tuples of the previous policy (dass_mjx.train.train, one code path); or, for the
  fine-tuning baseline, the previous policy continued on the new reward without DASS.
- Shared shapes: every policy is evaluated and collected from in one env (`probe_env`) and
  zero-padded to one hidden size (`networks.pad_policy`, exact for ReLU MLPs), so one compiled rollout
  program serves every policy of every size. MJX programs take minutes to compile on a CPU. On an
  accelerator the speeds of a grid and the policies of a report run side by side (`side_by_side`).
- Measures and figures: stepping (foot lift per gait cycle), pelvis angular velocity, phase
  portraits, foot apex, speed tracking.

Balancing DASS and on-policy samples: the paper trains on 3000 DASS tuples and 3000 on-policy
samples per iteration. Our fused update sees, in every minibatch, `minibatch_size` on-policy
samples and `dass_batch` DASS tuples (drawn with replacement from the fixed DASS set); with
dass_batch = minibatch_size each epoch sees as many DASS tuples as on-policy samples, the
paper's 1:1 balance, and the two mean losses are weighted 1 : w (w = 10).

Relabelling rounds (Iteration.relabelling, not in the paper; 0 rounds is the paper's method): a
guided learner can fit the guide's tuples yet stand on states far from them (B_rl at the gpu
scale). The iteration's PPO iterations are split evenly into rounds + 1 parts; at each boundary
the learner walks at the guide's speeds with its action noise, the guiding policy labels the
states it visited (dass.relabel), and those tuples join the guide from the next PPO iteration on.
The guide lives in a fixed-capacity buffer (ppo.DassData.padded), so the compiled iteration stays
the same. Each round's tuples are saved in the run folder (relabel/round-K.npz): a resumed run
rebuilds the guide it had at its checkpoint instead of relabelling again.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np

import cassie_model as cm
from dass_mjx import dass, networks, ppo, provenance, train
from dass_mjx import env as env_lib
from dass_mjx import evaluate as eval_lib

ALL_GAITS = (
    "in_place",
    "backward",
    "forward",
    "fast",
)  # env.gait_index: first gait whose range holds the speed
STAGE_FILE = "stage.json"
PENDING_FILE = "pending.json"
CYCLE = env_lib.PHASES  # control steps per gait cycle


# ---------------------------------------------------------------------------------------------
# Stages: skip when the config matches and the outputs exist. A stage's datasets (DASS tuples it
# collected) are kept beside its outputs but are not needed to skip it: no later stage reads them
# and a rerun rebuilds them, so a run can move to another machine with its policies alone.


def file_checksum(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


class StageChanged(RuntimeError):
    """A stage folder holds the work of another config; it is neither deleted nor overwritten."""


def read_record(path: Path) -> dict:
    """A stage's JSON record (stage.json, pending.json), or an error naming the file."""
    try:
        record = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise StageChanged(
            f"{path}: not a readable stage record ({err}); move it away or use another --out"
        ) from err
    if not isinstance(record, dict):
        raise StageChanged(f"{path}: a stage record is a JSON object, found {type(record).__name__}")
    return record


def stage_is_current(stage_dir: Path, config: dict) -> bool:
    record = stage_dir / STAGE_FILE
    if not record.is_file():
        return False
    saved = read_record(record)
    return _jsonable(saved.get("config")) == _jsonable(config) and all(
        (stage_dir / name).exists() for name in saved.get("outputs", ())
    )


def saved_config(stage_dir: Path) -> dict | None:
    """The config a stage folder was made with (its finished record, else its pending one)."""
    for name, key in ((STAGE_FILE, "config"), (PENDING_FILE, None)):
        if (stage_dir / name).is_file():
            record = read_record(stage_dir / name)
            return record.get(key) if key else record
    return None


def config_diff(old, new, prefix: str = "") -> list[str]:
    """Dotted paths where two JSON configs differ."""
    if isinstance(old, dict) and isinstance(new, dict):
        return [
            d
            for k in sorted(set(old) | set(new), key=str)
            for d in config_diff(old.get(k), new.get(k), f"{prefix}{k}.")
        ]
    return [] if old == new else [prefix.rstrip(".") or "(the whole config)"]


def set_aside(stage_dir: Path) -> Path:
    """Move a stage folder out of the way (NAME.replaced-K beside it), keeping every file in it."""
    k = 1
    while (aside := stage_dir.with_name(f"{stage_dir.name}.replaced-{k}")).exists():
        k += 1
    stage_dir.rename(aside)
    return aside


def run_stage(
    root: Path, name: str, config: dict, fn: Callable[[Path], dict], log=print, rerun_changed: bool = False
) -> dict:
    """Run fn(stage_dir) -> {"outputs": [file names], "datasets": [file names] (optional), ...summary}
    unless the stage is current.

    A folder of the same config (a crashed stage, or one missing an output) is run again in place:
    its training run resumes. A folder made with another config, or not by a stage, is refused
    (StageChanged, naming what differs) unless rerun_changed, and then moved aside, never deleted.

    Returns the stage record (config, outputs, datasets, summary, wall_s, device, skipped)."""
    stage_dir = Path(root) / name
    if stage_is_current(stage_dir, config):
        record = read_record(stage_dir / STAGE_FILE)
        log(f"[{name}] up to date, skipped")
        return {**record, "skipped": True}
    pending = stage_dir / PENDING_FILE
    saved = saved_config(stage_dir) if stage_dir.exists() else None
    if stage_dir.exists() and _jsonable(saved) != _jsonable(config):
        why = (
            f"it was made with another config (differs in {', '.join(config_diff(saved, _jsonable(config))[:6])})"
            if saved is not None
            else "it holds files no stage recorded"
        )
        if not rerun_changed:
            raise StageChanged(
                f"stage {name}: {stage_dir} is not this run's: {why}. Pass --rerun-changed to run it "
                f"again (its folder is moved aside, not deleted), or use another --out"
            )
        log(f"[{name}] {why}: moved to {set_aside(stage_dir)}")
    stage_dir.mkdir(parents=True, exist_ok=True)
    provenance.write_text_atomic(pending, json.dumps(_jsonable(config), indent=1))
    log(f"[{name}] running")
    start = time.perf_counter()
    result = fn(stage_dir)
    record = {
        "config": _jsonable(config),
        "outputs": list(result.pop("outputs")),
        "datasets": list(result.pop("datasets", ())),
        "summary": _jsonable(result),
        "wall_s": time.perf_counter() - start,
        "device": provenance.device_description(),
    }
    missing = [o for o in record["outputs"] + record["datasets"] if not (stage_dir / o).exists()]
    if missing:
        raise RuntimeError(f"stage {name} did not write the files it named: {missing}")
    provenance.write_text_atomic(stage_dir / STAGE_FILE, json.dumps(record, indent=1))
    pending.unlink()
    log(f"[{name}] done in {record['wall_s']:.0f} s")
    return {**record, "skipped": False}


def _jsonable(x):
    return json.loads(json.dumps(x, default=str))


# ---------------------------------------------------------------------------------------------
# One env and one network size for collection and evaluation.


def probe_env(max_steps: int) -> env_lib.EnvParams:
    """All gaits, tracking reward (Table I's cumulative reward); episodes end only by falls or the
    horizon, so policies trained on other rewards are not cut short by low tracking."""
    return env_lib.make_params(env_lib.EnvConfig(gaits=ALL_GAITS, min_reward=None, max_steps=max_steps))


# A policy that falls now and then under the exploration noise (C_mid at 0 m/s kept 1854 of the
# 4800 states of one 16-robot rollout) gets more rollouts of the same shape, pooled, up to this many.
MAX_ROLLOUTS = 4


@dataclasses.dataclass(frozen=True)
class Collection:
    """One collection shape for every call (tuples per call, envs, horizon are compile-time
    constants of dass.collect); each speed's set is then subsampled to what a stage needs."""

    per_call: int
    envs_per_speed: int
    steps: int
    survived_only: bool


def speed_grid(lo: float, hi: float, step: float) -> tuple[float, ...]:
    """lo, lo + step, ..., hi (rounded to mm/s, so that speeds read back from JSON compare equal)."""
    return tuple(round(lo + i * step, 3) for i in range(int(round((hi - lo) / step)) + 1))


def collect_grid(
    env_params,
    policies: Callable[[float], networks.Policy],
    speeds,
    keep: int,
    c: Collection,
    seed: int,
    action_std: float | None = None,
    source: dict | None = None,
) -> dass.Dataset:
    """`keep` DASS tuples per speed; speed i's are those of a collection of that speed alone with
    seed + i. On an accelerator up to SPEEDS_PER_CALL speeds roll out side by side in one call.

    policies: speed -> padded policy (several experts may cover one grid, e.g. in place at 0 m/s)."""
    if keep > c.per_call:
        raise ValueError(f"{keep} tuples per speed asked, the collection gives {c.per_call}")
    sets = []
    for start, chunk in _chunks(speeds):
        cfg = _grid_config(c, chunk, seed + start, survived_only=c.survived_only, action_std=action_std)
        each = dass.collect_each(
            env_params, [policies(s) for s in chunk], cfg, source, MAX_ROLLOUTS, _pad_to(speeds)
        )
        sets += [dass.subset(d, keep, seed + start + k) for k, d in enumerate(each)]
    return dass.union(sets)


# A collection's cost on a GPU is its horizon, hardly its robots (100 control steps: 256 robots
# 3.0 s on an H100, 1024 robots 3.9 s and 4096 robots 6.4 s on an H200; benchmarks/results/dass-*),
# so there a grid's speeds roll out together, this many per call, a grid of more speeds padded to
# a multiple of it (every grid but a single speed then shares one program). A CPU pays for every
# robot: side by side runs about as long there (1.2x faster and 0.94x in one run on 2 cores:
# benchmarks/results/side-by-side-cpu.json) and adds a program to compile, so there each speed
# has its call. Neither changes a tuple.
SPEEDS_PER_CALL = 8


def side_by_side() -> bool:
    """Whether collections and evaluations of several speeds or policies share one run here."""
    return jax.default_backend() != "cpu"


def speeds_per_call() -> int:
    return SPEEDS_PER_CALL if side_by_side() else 1


def _chunks(speeds) -> list[tuple[int, tuple[float, ...]]]:
    speeds, n = tuple(float(s) for s in speeds), speeds_per_call()
    return [(i, speeds[i : i + n]) for i in range(0, len(speeds), n)]


def _pad_to(speeds) -> int:
    return 1 if len(speeds) == 1 else speeds_per_call()


def _grid_config(c: Collection, speeds, seed: int, **kw) -> dass.CollectConfig:
    return dass.CollectConfig(
        speeds=tuple(speeds),
        tuples_per_speed=c.per_call,
        envs_per_speed=c.envs_per_speed,
        steps=c.steps,
        seed=seed,
        **kw,
    )


def episodes_at(env_params, policy, speeds, batch: int, steps: int, seed: int = 0) -> dict:
    """evaluate.run_episodes at the given speeds in fixed batches of `batch` robots (one program)."""
    return episodes_at_many(env_params, [policy], speeds, batch, steps, seed)[0]


def episodes_at_many(
    env_params, policies, speeds, batch: int, steps: int, seed: int = 0, stacked: bool | None = None
) -> list[dict]:
    """episodes_at of each policy; stacked (default: side_by_side()), the policies side by side in
    one run per batch: each meets the same robots, so its episodes are those it gets alone."""
    if len(policies) > 1 and not (side_by_side() if stacked is None else stacked):
        return [episodes_at_many(env_params, [q], speeds, batch, steps, seed)[0] for q in policies]
    groups = len(policies)
    policy = policies[0] if groups == 1 else networks.stack_policies(list(policies))
    speeds = np.asarray(speeds, np.float32)
    padded = np.resize(speeds, -(-len(speeds) // batch) * batch)
    parts = []
    for i in range(0, len(padded), batch):
        tasks = eval_lib.condition_tasks(
            env_params, "no_noise", jp.asarray(np.tile(padded[i : i + batch], groups))
        )
        ep = eval_lib.run_episodes(
            env_params, policy, jax.random.PRNGKey(seed + i), batch * groups, steps, tasks
        )
        parts.append(eval_lib.split_groups(ep, groups))
    n, out = len(speeds), []
    for g in range(groups):
        mine = [part[g] for part in parts]
        joined = {
            k: np.concatenate([m[k] for m in mine], axis=1 if k == "foot_height" else 0) for k in mine[0]
        }
        out.append({k: (v[:, :n] if k == "foot_height" else v[:n]) for k, v in joined.items()})
    return out


# ---------------------------------------------------------------------------------------------
# Measures


def foot_lift_per_cycle(foot_height: np.ndarray, steps_alive: np.ndarray) -> np.ndarray:
    """Per episode: mean over complete gait cycles and both feet of the cycle's highest foot
    height (m). Stepping gives about the swing apex; standing still gives about 0."""
    t, envs, _ = foot_height.shape
    out = np.full(envs, np.nan)
    for e in range(envs):
        cycles = int(steps_alive[e]) // CYCLE
        if cycles:
            h = foot_height[: cycles * CYCLE, e].reshape(cycles, CYCLE, 2)
            out[e] = float(h.max(axis=1).mean())
    return out


def gait_measures(ep: dict) -> dict:
    lift = foot_lift_per_cycle(ep["foot_height"], ep["steps"])
    return {
        "foot_lift_per_cycle_m": float(np.nanmean(lift)) if np.isfinite(lift).any() else 0.0,
        "pelvis_angvel": float(np.mean(ep["pelvis_angvel"])),
        "fall_rate": float(np.mean(ep["fell"])),
        "mean_speed": float(np.mean(ep["mean_speed"])),
        "mean_tracking": float(np.mean(ep["mean_tracking"])),
    }


def robustness_row(env_params, policy, episodes: int, steps: int, speeds, seed: int = 0) -> dict:
    return robustness_rows(env_params, [policy], episodes, steps, [speeds], seed)[0]


def robustness_rows(
    env_params, policies, episodes: int, steps: int, speeds_each, seed: int = 0
) -> list[dict]:
    """robustness_row of each policy at its own speeds, where side_by_side() all in one batched run
    (each row is the one robustness_row gives that policy alone)."""
    if len(policies) > 1 and not side_by_side():
        return [
            robustness_rows(env_params, [q], episodes, steps, [s], seed)[0]
            for q, s in zip(policies, speeds_each)
        ]
    results = eval_lib.robustness_many(
        env_params,
        list(policies),
        jax.random.PRNGKey(7000 + seed),
        episodes,
        steps=steps,
        speeds_each=speeds_each,
    )
    return [
        {name: {"mean": v["mean"], "std": v["std"], "fall_rate": v["fall_rate"]} for name, v in r.items()}
        for r in results
    ]


def nearest_distance(states: np.ndarray, to: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """Per row of states: the Euclidean distance to the nearest row of `to` (both (N, D), already
    in common units, e.g. normalized observations). Chunked: N x M distances need not fit at once."""
    to = np.asarray(to, np.float64)
    to_sq = (to**2).sum(axis=1)
    out = []
    for i in range(0, len(states), chunk):
        x = np.asarray(states[i : i + chunk], np.float64)
        d2 = (x**2).sum(axis=1)[:, None] - 2.0 * x @ to.T + to_sq[None, :]
        out.append(np.sqrt(np.maximum(d2.min(axis=1), 0.0)))
    return np.concatenate(out) if out else np.zeros(0)


def unmirrored_motors(ds: dass.Dataset) -> tuple[np.ndarray, np.ndarray]:
    """Motor positions and velocities (N, ACTION_SIZE) in the robot's own frame: the observation is
    mirrored in the second half cycle, so those rows are mirrored back."""
    q, v = ds.obs[:, cm.OBS_SLICES["motor_pos"]], ds.obs[:, cm.OBS_SLICES["motor_vel"]]
    second = (ds.phase >= env_lib.HALF)[:, None]
    mq = np.asarray(jax.vmap(cm.mirror_motor)(jp.asarray(q)))
    mv = np.asarray(jax.vmap(cm.mirror_motor)(jp.asarray(v)))
    return np.where(second, mq, q), np.where(second, mv, v)


def motor_accel_rms(ds: dass.Dataset, dt: float) -> float:
    """RMS motor acceleration (rad/s^2) over the consecutive control steps a state set holds: the
    finite difference of the unmirrored motor velocities between steps t and t + 1 of one episode
    (a collection keeps a subset of the visited steps, so only the pairs that survived count)."""
    _, v = unmirrored_motors(ds)
    index = {(int(s), int(e), int(t)): i for i, (s, e, t) in enumerate(zip(ds.source, ds.episode, ds.step))}
    pairs = [(i, index[(s, e, t + 1)]) for (s, e, t), i in index.items() if (s, e, t + 1) in index]
    if not pairs:
        raise ValueError("motor_accel_rms: the state set holds no two consecutive steps of an episode")
    a, b = np.asarray(pairs).T
    return float(np.sqrt(np.mean(((v[b] - v[a]) / dt) ** 2)))


# ---------------------------------------------------------------------------------------------
# One design iteration


@dataclasses.dataclass(frozen=True)
class Iteration:
    """A design iteration: the new reward, the speeds it trains on, and how DASS guides it."""

    reward: tuple[tuple[str, float], ...]
    speed_range: tuple[float, float]
    min_reward: float | None = 0.3
    dass_weight: float = 10.0  # the paper's w; 0 with fine_tune: the baseline without DASS
    fine_tune: bool = False  # start from the previous policy instead of from scratch
    # Rounds of on-policy relabelling of the guide (tuples per round at each guide speed); 0 rounds
    # is the paper's method.
    relabelling: dass.Relabelling = dass.Relabelling()
    # The guide weight at the iteration's last PPO iteration, reached linearly from dass_weight
    # (None: constant, the paper's w).
    dass_weight_final: float | None = None
    # Newton iterations of the PPO run's physics (None: the model's 4); the guide's collections and
    # every evaluation keep the model's.
    solver_iterations: int | None = None

    def env_config(self) -> env_lib.EnvConfig:
        return env_lib.EnvConfig(
            gaits=ALL_GAITS,
            speed_range=tuple(self.speed_range),
            reward=tuple(self.reward),
            min_reward=self.min_reward,
            solver_iterations=self.solver_iterations,
        )

    def spec(self) -> dict:
        """The iteration as a stage config. Fields beyond the paper's method appear only when set, so
        a stage of the paper's method keeps the config it was made with, and stays current."""
        out = dataclasses.asdict(self)
        beyond_paper = {
            "relabelling": self.relabelling.rounds == 0,
            "dass_weight_final": self.dass_weight_final is None,
            "solver_iterations": self.solver_iterations is None,
        }
        return {k: v for k, v in out.items() if not beyond_paper.get(k, False)}


@dataclasses.dataclass(frozen=True)
class Relabeller:
    """Where a design iteration's relabelling rounds walk the learner and who labels its states."""

    env_params: env_lib.EnvParams  # e.g. probe_env(collection.steps): every gait, no low-reward cut
    guides: Callable[[float], networks.Policy]  # speed -> the guiding policy there
    names: Callable[[float], str]  # speed -> that policy's name, for the tuples' provenance
    collection: Collection  # the guide's collection shape (one compiled rollout for guide and rounds)


def round_boundaries(iterations: int, rounds: int) -> tuple[int, ...]:
    """The PPO iterations after which rounds 1..rounds run: the run split evenly into rounds + 1 parts."""
    return tuple(k * iterations // (rounds + 1) for k in range(1, rounds + 1))


def guide_speeds(dataset: dass.Dataset) -> tuple[float, ...]:
    """The speeds a guide set holds (rounded to mm/s, as speed_grid makes them)."""
    return tuple(sorted({round(float(s), 3) for s in np.unique(dataset.speed)}))


def relabel_grid(
    r: Relabeller,
    learner: networks.Policy,
    speeds,
    keep: int,
    round_index: int,
    seed: int,
    states_of: str,
    conditions: tuple[str, ...] = (),
) -> dass.Dataset:
    """One round: `keep` of the learner's states per speed, labelled by that speed's guide (the
    learner's states at every speed of the grid from one rollout, as collect_grid's)."""
    sets = []
    for start, chunk in _chunks(speeds):
        cfg = _grid_config(r.collection, chunk, seed + start, survived_only=False, conditions=conditions)
        visited = dass.collect_each(r.env_params, learner, cfg, pad_to=_pad_to(speeds))
        for k, (s, states) in enumerate(zip(chunk, visited)):
            marks = dass.relabel_marks(cfg, round_index, states_of, r.names(s))
            data = dass.relabelled(states, r.guides(s), marks)
            sets.append(dass.subset(data, keep, seed + start + k))
    return dass.union(sets)


def check_relabelling(it: Iteration, iterations: int, relabeller: Relabeller | None) -> None:
    """A guided iteration's relabelling settings, checked before anything compiles."""
    rl = it.relabelling.validate()
    if not rl.rounds:
        return
    if it.fine_tune or it.dass_weight <= 0:
        raise ValueError(
            "relabelling.rounds > 0 needs a DASS-guided iteration (dass_weight > 0, no fine_tune)"
        )
    if relabeller is None:
        raise ValueError("relabelling.rounds > 0 needs a Relabeller: who labels the learner's states")
    if iterations < rl.rounds + 1:
        raise ValueError(
            f"relabelling.rounds {rl.rounds} needs at least rounds + 1 = {rl.rounds + 1} PPO "
            f"iterations, got {iterations}"
        )
    if rl.tuples_per_speed > relabeller.collection.per_call:
        raise ValueError(
            f"relabelling.tuples_per_speed {rl.tuples_per_speed} exceeds the collection's per_call "
            f"{relabeller.collection.per_call}"
        )
    if rl.perturbed and relabeller.collection.envs_per_speed % len(rl.conditions):
        raise ValueError(
            f"relabelling.perturbed: the collection's envs_per_speed "
            f"{relabeller.collection.envs_per_speed} does not split across {len(rl.conditions)} conditions"
        )


def round_path(run_dir: Path, k: int) -> Path:
    return Path(run_dir) / "relabel" / f"round-{k}.npz"


def saved_rounds(run_dir: Path, boundaries: tuple[int, ...], upto: int) -> int:
    """How many rounds, from round 1 on, whose boundary is <= upto have their tuples saved in run_dir.
    A saved round of another split of the run (its boundary recorded in the file) is an error."""
    done = 0
    for k, b in enumerate(boundaries, start=1):
        if b > upto or not round_path(run_dir, k).is_file():
            break
        saved = dass.dataset_header(round_path(run_dir, k)).get("metadata", {}).get("boundary")
        if saved != b:
            raise ValueError(
                f"{round_path(run_dir, k)} is round {k} of a run split at PPO iteration {saved}, "
                f"this run's round {k} is at {b}: use another run folder"
            )
        done = k
    return done


def guide_after(base: dass.Dataset, run_dir: Path, rounds_done: int) -> dass.Dataset:
    """The guide after `rounds_done` rounds: the base set and the saved tuples of those rounds."""
    return dass.union([base] + [dass.load_dataset(round_path(run_dir, k)) for k in range(1, rounds_done + 1)])


def latest_checkpoint(run_dir: Path) -> int:
    """The PPO iteration a resumed run starts from (0 without checkpoints): orbax names each
    finished checkpoint's folder by its step."""
    folder = Path(run_dir) / "checkpoints"
    steps = [int(p.name) for p in folder.iterdir() if p.name.isdigit()] if folder.is_dir() else []
    return max(steps, default=0)


def relabel_hook(
    it: Iteration,
    cfg: train.TrainConfig,
    base: dass.Dataset,
    run_dir: Path,
    r: Relabeller,
    capacity: int,
    done: int,
):
    """train.train's dass_hook: once a round boundary is passed, relabel the learner's states (or read
    back the saved round) and return the grown guide, in the fixed-capacity buffer; None otherwise.
    `done`: the rounds already in the guide the run starts with."""
    rl, speeds = it.relabelling, guide_speeds(base)
    boundaries = round_boundaries(cfg.iterations, rl.rounds)
    state = {"done": done}

    def hook(ts, record):
        due = sum(b <= record["iteration"] for b in boundaries)
        if due == state["done"]:
            return None
        # Normally one round, at its boundary; a run resumed from the checkpoint of a boundary whose
        # round was not saved relabels it here, one iteration late.
        for k in range(state["done"] + 1, due + 1):
            if saved_rounds(run_dir, boundaries, boundaries[k - 1]) < k:
                learner = ts.policy(cfg.ppo.actor_hidden)
                more = relabel_grid(
                    r,
                    learner,
                    speeds,
                    rl.tuples_per_speed,
                    k,
                    cfg.seed + 1000 * k,
                    f"learner at PPO iteration {record['iteration']} of {run_dir}",
                    rl.conditions,
                )
                round_path(run_dir, k).parent.mkdir(parents=True, exist_ok=True)
                dass.save_dataset(
                    round_path(run_dir, k),
                    more,
                    {"round": k, "boundary": boundaries[k - 1], "iteration": record["iteration"]},
                )
        state["done"] = due
        return dass.to_dass_data(guide_after(base, run_dir, due), capacity)

    return hook


def iteration_train_config(
    it: Iteration, base: train.TrainConfig, init_hidden: tuple[int, ...] | None
) -> train.TrainConfig:
    """The run's TrainConfig: the preset's PPO with the iteration's weights; dass_batch matches the
    minibatch (the paper's 1:1 DASS to on-policy balance). Fine-tuning keeps the previous actor's size."""
    p = base.ppo
    p = dataclasses.replace(
        p,
        dass_weight=0.0 if it.fine_tune else it.dass_weight,
        dass_batch=p.minibatch_size,
        actor_hidden=tuple(init_hidden) if it.fine_tune else p.actor_hidden,
    )
    final = None if it.fine_tune else it.dass_weight_final
    return dataclasses.replace(base, env=it.env_config(), ppo=p, dass_weight_final=final)


def design_iteration(
    it: Iteration,
    base: train.TrainConfig,
    out_dir: Path,
    previous: networks.Policy | None,
    dass_set: dass.Dataset | None,
    policy_out: Path,
    command: str,
    resume: bool = True,
    progress: bool = False,
    relabeller: Relabeller | None = None,
) -> tuple[networks.Policy, list[dict]]:
    """Train the iteration's policy (train.train: resumable) and save it with its provenance.

    With it.relabelling.rounds > 0, `relabeller` says who labels the learner's states each round."""
    if it.fine_tune and previous is None:
        raise ValueError("fine-tuning needs the previous policy")
    if not it.fine_tune and it.dass_weight > 0 and dass_set is None:
        raise ValueError("a DASS-guided iteration needs DASS tuples of the previous policy")
    check_relabelling(it, base.iterations, relabeller)
    cfg = iteration_train_config(it, base, previous.hidden if previous is not None else None)
    data, hook, guide = None, None, dass_set
    if dass_set is not None and not it.fine_tune:
        data = dass.to_dass_data(dass_set)
    if it.relabelling.rounds:
        data, hook, guide = relabelled_guide(it, cfg, dass_set, Path(out_dir), relabeller, resume)
    ts, _ = train.train(
        cfg,
        out_dir,
        resume=resume,
        dass=data,
        progress=progress,
        init_policy=previous if it.fine_tune else None,
        **({"dass_hook": hook} if hook else {}),
    )
    # The log holds every sitting's iterations; a resumed run returns only its own.
    history = [
        json.loads(line) for line in (Path(out_dir) / "metrics.jsonl").read_text().splitlines() if line
    ]
    policy = ts.policy(cfg.ppo.actor_hidden)
    if it.relabelling.rounds:  # the guide the run ended with (a run stopped by its time budget: fewer rounds)
        boundaries = round_boundaries(cfg.iterations, it.relabelling.rounds)
        guide = guide_after(
            dass_set, Path(out_dir), saved_rounds(Path(out_dir), boundaries, int(ts.iteration))
        )
    extra = {
        "iteration": it.spec(),
        "dass_checksum": dass_set.checksum() if dass_set is not None and not it.fine_tune else None,
        **({"relabelled_guide_checksum": guide.checksum()} if it.relabelling.rounds else {}),
    }
    provenance.save_trained_policy(policy_out, policy, cfg, history, command=command, extra=extra)
    return policy, history


def guide_capacity(it: Iteration, tuples: int, speeds: int) -> int:
    """The DASS buffer of a guided run on `tuples` tuples at `speeds` speeds: room for every
    relabelling round from the start (the buffer keeps its shape, the compiled iteration its program)."""
    rl = it.relabelling
    return ppo.dass_capacity(tuples + rl.rounds * speeds * rl.tuples_per_speed)


def compile_ahead(it: Iteration, base: train.TrainConfig, tuples: int, speeds: int) -> None:
    """train.compile_ahead for a guided design iteration's run, before its guide of `tuples` tuples
    at `speeds` speeds is collected: the collection overlaps the run's compiles."""
    train.compile_ahead(iteration_train_config(it, base, None), guide_capacity(it, tuples, speeds))


def relabelled_guide(
    it: Iteration, cfg: train.TrainConfig, base: dass.Dataset, run_dir: Path, r: Relabeller, resume: bool
):
    """(initial DASS data, dass_hook, guide) of a run with relabelling rounds: a resumed run starts
    from the guide it had at its checkpoint, rebuilt from the saved rounds."""
    rl = it.relabelling
    capacity = guide_capacity(it, len(base), len(guide_speeds(base)))
    start = latest_checkpoint(run_dir) if resume else 0
    if start == 0:  # a run from scratch relabels with its own learner: rounds of an earlier start go
        shutil.rmtree(Path(run_dir) / "relabel", ignore_errors=True)
    done = saved_rounds(run_dir, round_boundaries(cfg.iterations, rl.rounds), start)
    guide = guide_after(base, run_dir, done)
    return dass.to_dass_data(guide, capacity), relabel_hook(it, cfg, base, run_dir, r, capacity, done), guide


# ---------------------------------------------------------------------------------------------
# Figures (matplotlib, Agg)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_pelvis_angvel(series: dict, path: Path, dt: float) -> Path:
    """Fig. 5: |w_pelvis| over the gait cycle (mean per phase of a deterministic policy's states, shown
    over two cycles), one curve per policy."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for name, w in series.items():
        ax.plot(np.arange(len(w)) * dt, w, label=name)
    (
        ax.set_xlabel("time in the gait cycle (s), two cycles"),
        ax.set_ylabel("|pelvis angular velocity| (rad/s)"),
    )
    ax.legend()
    fig.tight_layout(), fig.savefig(path, dpi=110), plt.close(fig)
    return path


def plot_phase_portraits(motors: dict, path: Path) -> Path:
    """Fig. 6: left-leg motor position vs velocity, one panel per joint, one colour per policy."""
    plt = _plt()
    names = ("hip roll", "hip yaw", "hip pitch", "knee", "foot")
    fig, axes = plt.subplots(1, 5, figsize=(17, 3.4))
    for label, (q, v) in motors.items():
        for j, ax in enumerate(axes):
            ax.plot(q[:, j], v[:, j], ".", ms=2, alpha=0.6, label=label)
    for j, ax in enumerate(axes):
        ax.set_title(f"left {names[j]}"), ax.set_xlabel("position (rad)")
    axes[0].set_ylabel("velocity (rad/s)"), axes[0].legend(markerscale=5)
    fig.tight_layout(), fig.savefig(path, dpi=110), plt.close(fig)
    return path


def plot_bars(values: dict, ylabel: str, path: Path, line: float | None = None) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.bar(list(values), list(values.values()), color="tab:blue")
    if line is not None:
        ax.axhline(line, color="k", ls=":")
    ax.set_ylabel(ylabel)
    fig.tight_layout(), fig.savefig(path, dpi=110), plt.close(fig)
    return path


def plot_speed_tracking(curves: dict, path: Path) -> Path:
    """Commanded vs achieved speed per policy (C and D)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    lo, hi = 0.0, 0.0
    for name, table in curves.items():
        s = sorted(float(k) for k in table)
        ax.plot(s, [table[_key(table, x)]["speed"] for x in s], "o-", label=name)
        lo, hi = min(lo, s[0]), max(hi, s[-1])
    ax.plot([lo, hi], [lo, hi], "k:", label="command")
    ax.set_xlabel("commanded speed (m/s)"), ax.set_ylabel("mean speed (m/s)"), ax.legend()
    fig.tight_layout(), fig.savefig(path, dpi=110), plt.close(fig)
    return path


def _key(table: dict, x: float):
    return next(k for k in table if abs(float(k) - x) < 1e-6)


def robustness_markdown(rows: dict) -> str:
    """rows: policy name -> robustness_row(...). Mean +- std of the cumulative reward, fall rate."""
    conditions = list(eval_lib.ROBUSTNESS_CONDITIONS)
    lines = ["| policy | " + " | ".join(conditions) + " |", "|---" * (len(conditions) + 1) + "|"]
    for name, row in rows.items():
        cells = [
            f"{row[c]['mean']:.1f} +- {row[c]['std']:.1f} (falls {row[c]['fall_rate']:.2f})"
            for c in conditions
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
