"""The training loop around the fused iteration: devices, progress, logs, checkpoints, resume.

One loop serves PPO experts, DASS-guided design iterations and pure imitation; only the config
(rl_weight, dass_weight) and the DASS data passed in differ.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np
import orbax.checkpoint as ocp
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from dass_mjx import distributed, networks, ppo, program_store, provenance
from dass_mjx import env as env_lib
from dass_mjx import evaluate as eval_lib

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
CHECKPOINTS = "checkpoints"
DAMAGED_CHECKPOINTS = "checkpoints-damaged"  # where a resume sets aside checkpoints it cannot read


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """A training run: the env, PPO, its length, evaluations and checkpoints."""

    env: env_lib.EnvConfig = env_lib.EnvConfig()
    ppo: ppo.PPOConfig = ppo.PPOConfig()
    iterations: int = 100  # training iterations: each a rollout of the batch, then its updates
    seed: int = 0  # seeds all of the run's randomness (networks, envs, minibatches, evaluations)
    checkpoint_every: int = 20  # iterations between checkpoints (and one at the end)
    eval_every: int = 20  # iterations between evaluations of the deterministic policy; 0: never
    eval_envs: int = 128  # episodes per evaluation (max_steps long, one per env)
    # Skip a scheduled evaluation while the training rollouts' mean step tracking is below this
    # (0: evaluate at every eval_every): a policy whose noisy rollouts track badly cannot meet a
    # goal, and a 400-step evaluation costs as much as several iterations.
    eval_min_tracking: float = 0.0
    # The guide weight w goes linearly from ppo.dass_weight at the first iteration to this at the
    # last (None: constant, the paper's w). Traced: a schedule compiles nothing new.
    dass_weight_final: float | None = None
    # The actor's learning rate goes linearly from ppo.actor_lr at the first iteration to this
    # at iteration actor_lr_decay_iterations (None: the last) and stays there (None: constant).
    # Traced, as the guide weight: a schedule compiles nothing new.
    actor_lr_final: float | None = None
    actor_lr_decay_iterations: int | None = None
    num_devices: int | None = None  # devices to train on; None: all (every process's, in a run of several)
    time_budget_s: float | None = None  # s of wall clock per sitting, then stop (with a checkpoint)
    # Checkpoints hold the env state, so a resume continues exactly. False: they leave it out (a
    # checkpoint of MBs instead of ~30 KB per env) and can be carried between machines; a resume
    # from one restarts the episodes (RSI), so it is not exact.
    checkpoint_env_state: bool = True

    def validate(self) -> TrainConfig:
        self.env.validate()
        devices = self.num_devices or jax.device_count()
        if devices > jax.device_count():
            raise ppo.ConfigError(f"num_devices {devices} > the {jax.device_count()} devices present")
        if jax.process_count() > 1 and devices != jax.device_count():
            raise ppo.ConfigError(
                f"a run of {jax.process_count()} processes trains on all their "
                f"{jax.device_count()} devices; leave num_devices unset"
            )
        self.ppo.validate(devices)
        for name in ("iterations", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ppo.ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.eval_every < 0 or self.eval_envs < 1:
            raise ppo.ConfigError("eval_every must be >= 0 and eval_envs >= 1")
        if not 0.0 <= self.eval_min_tracking <= 1.0:
            raise ppo.ConfigError(f"eval_min_tracking must be within [0, 1], got {self.eval_min_tracking}")
        if self.dass_weight_final is not None and not self.dass_weight_final >= 0:
            raise ppo.ConfigError(f"dass_weight_final must be >= 0, got {self.dass_weight_final}")
        if self.actor_lr_final is not None and not self.actor_lr_final > 0:
            raise ppo.ConfigError(f"actor_lr_final must be > 0, got {self.actor_lr_final}")
        if self.actor_lr_decay_iterations is not None and self.actor_lr_decay_iterations < 1:
            raise ppo.ConfigError(
                f"actor_lr_decay_iterations must be >= 1, got {self.actor_lr_decay_iterations}"
            )
        if self.actor_lr_decay_iterations is not None and self.actor_lr_final is None:
            raise ppo.ConfigError("actor_lr_decay_iterations needs actor_lr_final: the rate to decay to")
        return self

    def dass_weight_at(self, iteration: int) -> float:
        """The guide weight of the iteration that starts after `iteration` iterations."""
        if self.dass_weight_final is None:
            return self.ppo.dass_weight
        return _linear(self.ppo.dass_weight, self.dass_weight_final, iteration, max(self.iterations - 1, 1))

    @property
    def actor_lr_decay_span(self) -> int:
        """Iterations the actor's learning rate takes to fall to actor_lr_final."""
        return self.actor_lr_decay_iterations or max(self.iterations - 1, 1)

    def actor_lr_at(self, iteration: int, start: float | None = None) -> float:
        """The actor's learning rate of the iteration that starts after `iteration` iterations,
        on its schedule from START (default: ppo.actor_lr)."""
        start = self.ppo.actor_lr if start is None else start
        if self.actor_lr_final is None:
            return start
        return _linear(start, self.actor_lr_final, iteration, self.actor_lr_decay_span)

    def hparams_at(self, iteration: int, **overrides) -> ppo.HParams:
        """The traced hyperparameters of the iteration that starts after `iteration` iterations:
        the config's with OVERRIDES (a population member's), the guide weight on its schedule
        unless overridden, and the actor's learning rate on its schedule from the overridden rate."""
        values = {"dass_weight": self.dass_weight_at(iteration), **overrides}
        values["actor_lr"] = self.actor_lr_at(iteration, values.get("actor_lr"))
        return ppo.HParams.of(self.ppo, **values)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def _linear(start: float, final: float, iteration: int, span: int) -> float:
    """A schedule from START at iteration 0 to FINAL at iteration SPAN, then FINAL."""
    return start + min(iteration / span, 1.0) * (final - start)


class CheckpointMismatch(ValueError):
    """A run directory holds a checkpoint made with another config."""


class RunDirectoryError(CheckpointMismatch):
    """A run directory's file is damaged or not a training run's (config.json, metrics.jsonl, the
    checkpoints); the message names the file and what is wrong with it."""


class TrainingDiverged(RuntimeError):
    """The loss became NaN/inf; the last good checkpoint is kept."""


def make_mesh(num_devices: int | None) -> Mesh:
    devices = jax.devices()[: num_devices or jax.device_count()]
    return Mesh(np.array(devices), ("batch",))


def shard_train_state(ts: ppo.TrainState, mesh: Mesh) -> ppo.TrainState:
    """Envs sharded over the mesh's batch axis, everything else replicated."""
    replicated = NamedSharding(mesh, P())
    batched = NamedSharding(mesh, P("batch"))
    env_state = put(ts.env_state, batched)
    rest = put(ts.replace(env_state=None), replicated)
    return rest.replace(env_state=env_state)


def put(tree, sharding: NamedSharding):
    """jax.device_put(tree, sharding), for a mesh over several processes too: there each process
    holds the whole value (the same in every process: the same seed, config and checkpoint) and
    puts its own devices' slices of it."""
    if sharding.is_fully_addressable:
        return jax.device_put(tree, sharding)
    return jax.tree.map(lambda x: _global_array(x, sharding), tree)


def _global_array(x, sharding: NamedSharding) -> jax.Array:
    if isinstance(x, jax.Array) and not x.is_fully_addressable:  # global already (a checkpoint's)
        return jax.device_put(x, sharding)
    value = np.asarray(x)
    return jax.make_array_from_callback(value.shape, sharding, lambda index: value[index])


def _comparable(cfg_json: dict) -> dict:
    # What must match for a resume: everything but the length and scheduling of the run.
    return {
        k: v
        for k, v in cfg_json.items()
        if k
        not in (
            "iterations",
            "checkpoint_every",
            "eval_every",
            "time_budget_s",
            "num_devices",
            "checkpoint_env_state",
            "eval_min_tracking",
        )
    }


def jitted_iteration(cfg: ppo.PPOConfig, mesh: Mesh):
    """The jitted train iteration (env_params, hp, ts, dass, fresh) -> (ts, metrics), one per program
    config and mesh in a process: runs that differ in reward, guide, hyperparameters or gait
    tables reuse its compiled program. Outputs keep the inputs' shardings (envs over the batch
    axis, the rest replicated), so the second call reuses the first one's program."""
    return _jitted_iteration(ppo.program_config(cfg), mesh)


def _train_state_shardings(mesh: Mesh) -> ppo.TrainState:
    """Per field of the train state: envs over the batch axis, the rest replicated."""
    replicated = NamedSharding(mesh, P())
    shardings = ppo.TrainState(**{f.name: replicated for f in dataclasses.fields(ppo.TrainState)})
    return shardings.replace(env_state=NamedSharding(mesh, P("batch")))


@functools.lru_cache(maxsize=8)
def _jitted_iteration(cfg: ppo.PPOConfig, mesh: Mesh):
    return program_store.StoredJit(
        ppo.make_train_iteration(cfg),
        donate_argnums=(2,),
        closure=repr(cfg),
        out_shardings=(_train_state_shardings(mesh), NamedSharding(mesh, P())),
    )


# 1: train() compiles its iteration beside the initial state's program (AheadIteration); 0: one
# after the other. Unset: on where the backend is a GPU, whose host has cores to spare (an H100's,
# benchmarks.compile_flags: process start to the first iteration 108.8 -> 75.0 s), off on a CPU,
# where the two compiles share the cores the programs run on (2 cores: 70 -> 76 s).
OVERLAP_COMPILES_ENV = "DASS_MJX_OVERLAP_COMPILES"


def overlap_compiles() -> bool:
    """Whether train() compiles its iteration ahead, beside the env reset's (OVERLAP_COMPILES_ENV)."""
    value = os.environ.get(OVERLAP_COMPILES_ENV, "")
    if value == "":
        return jax.default_backend() == "gpu"
    if value not in ("0", "1"):
        raise ppo.ConfigError(f"{OVERLAP_COMPILES_ENV} must be 0 or 1 (or unset), not {value!r}")
    return value == "1"


# Compiled train iterations of this process, by jitted iteration and argument signature.
_COMPILED_ITERATIONS: dict[tuple, concurrent.futures.Future] = {}


class AheadIteration:
    """The train iteration, traced from the arguments' shapes before the initial state exists and
    compiled in a background thread while the initial state's own program (the env reset)
    compiles and runs in this one: the two compiles overlap. Traced in the caller's thread, as
    AheadEvaluator says why. One compiled program per jitted iteration and argument signature in
    a process, so a later run with another reward, guide or learning rate reuses it. Should the
    first call's arguments not match the traced signature, the jitted function serves instead."""

    def __init__(self, iteration, args):
        self._jitted, self._signature = iteration, _signature(args)
        key = (iteration, self._signature)
        if key not in _COMPILED_ITERATIONS:
            lowered = iteration.lower(*args)
            pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="iteration-compile")
            _COMPILED_ITERATIONS[key] = pool.submit(lowered.compile)
            pool.shutdown(wait=False)
        self._compiled, self._checked = _COMPILED_ITERATIONS[key], False

    def __call__(self, *args):
        if not self._checked:
            self._checked = True
            if _signature(jax.tree.map(_abstract, args)) != self._signature:
                self._compiled = None
        return (self._compiled.result() if self._compiled is not None else self._jitted)(*args)


def compiled_iterations(iteration) -> int:
    """How many programs of this jitted iteration the process has compiled ahead."""
    return sum(key[0] is iteration for key in _COMPILED_ITERATIONS)


def _signature(args) -> tuple:
    leaves, treedef = jax.tree.flatten(args)
    return treedef, tuple((x.shape, x.dtype, x.sharding, x.weak_type) for x in leaves)


def _ahead_iteration(cfg: TrainConfig, env_params, mesh: Mesh, placed: tuple) -> AheadIteration:
    """The run's train iteration, compiling ahead on the shapes of its arguments: placed is
    (env params, hyperparameters, DASS buffer) as train() places them."""
    ts_shapes = _train_state_shapes(cfg.ppo, env_params, jax.random.PRNGKey(cfg.seed), mesh)
    params, hp, dass = jax.tree.map(_abstract, placed)
    return AheadIteration(jitted_iteration(cfg.ppo, mesh), (params, hp, ts_shapes, dass, ts_shapes.env_state))


def _hparams(cfg: TrainConfig, iteration: int, sharding) -> ppo.HParams:
    """The traced hyperparameters of an iteration (on their schedules), placed."""
    return put(cfg.hparams_at(iteration), sharding)


def compile_ahead(cfg: TrainConfig, dass_capacity: int) -> None:
    """Start compiling (or loading) the programs train(cfg) runs first, the train iteration and the
    env reset, in background threads before the run's inputs exist, so that work meanwhile (a design
    iteration collecting its guide) overlaps them; train(cfg) with a guide buffer of dass_capacity
    rows then finds them. Only where compiles overlap (overlap_compiles); the reset only where
    programs are stored (program_store: a jitted function keeps no program compiled apart)."""
    if not overlap_compiles():
        return
    cfg.validate()
    env_params = env_lib.program_params(env_lib.make_params(cfg.env))
    mesh = make_mesh(cfg.num_devices)
    replicated = NamedSharding(mesh, P())
    buffer = ppo.DassData.empty(capacity=dass_capacity)  # of the guide's shapes
    placed = (put(env_params, replicated), _hparams(cfg, 0, replicated), put(buffer, replicated))
    _ahead_iteration(cfg, env_params, mesh, placed)
    ppo.compile_reset_ahead(env_params, jax.random.PRNGKey(cfg.seed), cfg.ppo.num_envs)


def _train_state_shapes(cfg: ppo.PPOConfig, env_params, key, mesh: Mesh) -> ppo.TrainState:
    """ppo.init's result as shapes with the shardings shard_train_state gives it, without running
    it (ppo.init_shapes)."""
    shapes = ppo.init_shapes(cfg, env_params, key)
    shardings = _train_state_shardings(mesh)

    def placed(field):
        sharding = getattr(shardings, field.name)
        return jax.tree.map(
            lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sharding), getattr(shapes, field.name)
        )

    return ppo.TrainState(**{f.name: placed(f) for f in dataclasses.fields(ppo.TrainState)})


class AheadEvaluator:
    """The evaluation program, compiled in a background thread while training runs (its compile
    would otherwise stop training for about a minute on a GPU at the first evaluation).

    Traced here, in the caller's thread, unless trace_in_background: JAX names a program's
    functions by what its tracing caches hold, so a trace beside another thread's trace gives other
    text each run, and the persistent cache then never finds it (dass_mjx.compile_cache). train()
    traces it in the background only once its own programs are traced, and waits for the trace
    (wait_traced) before anything of its own that may trace: an evaluation, a checkpoint, a hook."""

    def __init__(
        self,
        env_params,
        policy: networks.Policy,
        key,
        num_envs: int,
        steps: int,
        trace_in_background: bool = False,
    ):
        # Shapes, dtypes and shardings only: the train state's buffers are donated meanwhile.
        args = jax.tree.map(_abstract, (env_params, policy, key))
        lower = functools.partial(eval_lib._run.lower, *args, num_envs, steps, None, 0.0)
        pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="eval-compile")
        if trace_in_background:
            self._lowered = pool.submit(lower)
        else:
            self._lowered = concurrent.futures.Future()
            self._lowered.set_result(lower())
        self._compiled = pool.submit(lambda: self._lowered.result().compile())
        pool.shutdown(wait=False)

    def wait_traced(self) -> None:
        self._lowered.result()

    def __call__(self, env_params, policy: networks.Policy, key) -> dict:
        return jax.device_get(self._compiled.result()(env_params, policy, key, None, 0.0))


class Run:
    """A run directory: config.json, metrics.jsonl, TensorBoard events, orbax checkpoints. In a run
    of several processes, process 0 writes the files and every process takes part in the
    checkpoints (orbax coordinates them)."""

    def __init__(self, cfg: TrainConfig, out_dir: str | Path, resume: bool):
        self.cfg, self.dir = cfg, Path(out_dir).resolve()
        self.dir.mkdir(parents=True, exist_ok=True)
        cfg_path = self.dir / CONFIG_FILE
        if cfg_path.exists():
            saved = _read_config(cfg_path, cfg.to_json())
            if _comparable(_jsonable(saved)) != _comparable(_jsonable(cfg.to_json())):
                raise CheckpointMismatch(
                    f"{self.dir} holds a run with another config; use another --out or the "
                    f"same config. Differences: {_diff(saved, cfg.to_json())}"
                )
        if not resume and _checkpoint_steps(self.dir / CHECKPOINTS):
            raise CheckpointMismatch(f"{self.dir} already holds checkpoints; pass --resume to continue")
        self.main = distributed.is_main()
        if self.main:
            # atomic: a kill leaves the old one
            provenance.write_text_atomic(cfg_path, json.dumps(cfg.to_json(), indent=1))
        self.manager = ocp.CheckpointManager(
            self.dir / CHECKPOINTS,
            options=ocp.CheckpointManagerOptions(max_to_keep=2, create=True, cleanup_tmp_directories=True),
        )
        self.metrics_file = self.dir / METRICS_FILE
        if self.main:
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(str(self.dir / "tb"))

    def log(self, record: dict):
        if not self.main:
            return
        with self.metrics_file.open("a") as f:
            f.write(json.dumps(record) + "\n")
        for k, v in record.items():
            if isinstance(v, (int, float)) and k != "iteration":
                self.tb.add_scalar(k, v, record["iteration"])
        self.tb.flush()

    # Orbax cannot store zero-size arrays (MJX data has a few); the train state is saved as a flat
    # dict of its non-empty leaves and rebuilt on restore from a freshly initialized template.
    def save(self, ts: ppo.TrainState):
        leaves = _leaf_dict(ts if self.cfg.checkpoint_env_state else ts.replace(env_state=None))
        self.manager.save(int(ts.iteration), args=ocp.args.StandardSave(leaves))
        self.manager.wait_until_finished()

    def restore(self, template: ppo.TrainState) -> ppo.TrainState | None:
        """The newest checkpoint that can be read (None: there is none). Newer ones that cannot be
        read (damaged) are reported and set aside in checkpoints-damaged/, so that training saves
        their iterations again; none readable is a RunDirectoryError naming the folder."""
        folder, damaged = self.dir / CHECKPOINTS, []
        for step in sorted(self.manager.all_steps(), reverse=True):
            try:
                # a flat dict keyed by leaf path
                saved = self.manager.restore(step, args=ocp.args.StandardRestore())
            except Exception as e:  # noqa: BLE001 - orbax and tensorstore raise many kinds for a damaged file
                why = (str(e).strip().splitlines() or [""])[0][:200]
                print(
                    f"warning: checkpoint {folder / str(step)} is damaged, it cannot be read "
                    f"({type(e).__name__}: {why})",
                    file=sys.stderr,
                    flush=True,
                )
                damaged.append(step)
                continue
            if damaged:
                print(
                    f"warning: resuming from the newest intact checkpoint, {folder / str(step)} (iteration "
                    f"{step}); {self._set_aside(damaged)}",
                    file=sys.stderr,
                    flush=True,
                )
            return self._fit(saved, step, template)
        if damaged:
            raise RunDirectoryError(
                f"no intact checkpoint in {folder}: every one ({', '.join(map(str, damaged))}) is "
                f"damaged; move the folder away to train from the start"
            )
        return None

    def _set_aside(self, steps: list[int]) -> str:
        aside = self.dir / DAMAGED_CHECKPOINTS
        moved = []
        for step in steps if self.main else ():  # process 0 moves them, the others wait for it
            aside.mkdir(exist_ok=True)
            target = aside / str(step)
            n = 1
            while target.exists():
                target, n = aside / f"{step}.{n}", n + 1
            shutil.move(str(self.dir / CHECKPOINTS / str(step)), str(target))
            moved.append(str(target))
        distributed.barrier("dass_mjx.set_aside")
        self.manager.reload()
        if not self.main:
            return f"process 0 moved the damaged ones to {aside}"
        return f"the damaged one{'s' if len(moved) > 1 else ''} moved to {', '.join(moved)}"

    def _fit(self, saved: dict, step: int, template: ppo.TrainState) -> ppo.TrainState:
        expected = _leaf_dict(template)
        unknown = sorted(set(saved) - set(expected))
        if unknown:
            raise CheckpointMismatch(
                f"checkpoint {self.dir / 'checkpoints' / str(step)} does not fit this train state; "
                f"unexpected entries: {unknown[:5]}"
            )
        paths, treedef = jax.tree_util.tree_flatten_with_path(template)
        # Leaves absent from the checkpoint (the env state of a portable checkpoint) keep the template's.
        return jax.tree.unflatten(treedef, [_as_like(saved.get(_leaf_name(k)), leaf) for k, leaf in paths])

    def truncate_metrics(self, iteration: int) -> list[dict]:
        """Drop the records of iterations after `iteration` (those after the checkpoint a run resumes
        from, every one for a run that starts from scratch), so the log reads as one run; returns
        the records kept. A final line cut short (a kill during an append) is dropped with a
        warning; any other line that is not a record is a RunDirectoryError naming the line."""
        if not self.metrics_file.exists():
            return []
        text = self.metrics_file.read_bytes().decode("utf-8", errors="replace")
        if iteration <= 0:  # nothing to keep: whatever the file holds
            kept, lost = [], [ln for ln in text.splitlines() if ln.strip()]
        else:
            kept, lost = _kept_records(read_metrics(self.metrics_file, text), iteration)
        new_text = "".join(json.dumps(r) + "\n" for r in kept)
        if new_text != text and self.main:
            if lost:
                start = (
                    f"iteration {iteration}, the checkpoint this run resumes from"
                    if iteration > 0
                    else "the start: no checkpoint was left, training starts from scratch"
                )
                print(
                    f"note: {self.metrics_file}: dropped {len(lost)} record(s) of lost iterations, after {start}",
                    file=sys.stderr,
                    flush=True,
                )
            provenance.write_text_atomic(self.metrics_file, new_text)  # a kill leaves the old log
        if iteration > 0 and (not kept or kept[-1]["iteration"] != iteration) and self.main:
            print(
                f"warning: {self.metrics_file} holds no record of iteration {iteration}, the checkpoint's; "
                f"the log has a gap",
                file=sys.stderr,
                flush=True,
            )
        return kept


def read_metrics(path: str | Path, text: str | None = None) -> list[dict]:
    """The records of a metrics.jsonl. A final line with no newline that is not JSON (a kill during
    an append) is skipped with a warning; any other line that is not a record is a
    RunDirectoryError naming the file and the line."""
    path = Path(path)
    text = path.read_bytes().decode("utf-8", errors="replace") if text is None else text
    lines = text.split("\n")  # a log that ends in a newline ends in ""
    records = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as e:
            if number == len(lines):
                print(
                    f"warning: {path}, line {number}: skipping a record cut short ({line[:60]!r}...)",
                    file=sys.stderr,
                    flush=True,
                )
                break
            raise RunDirectoryError(
                f"{path}, line {number}: not JSON ({e.msg}, column {e.colno}); the log is "
                f"damaged: mend or remove that line to resume"
            ) from None
        if not isinstance(record, dict) or type(record.get("iteration")) is not int:
            raise RunDirectoryError(
                f"{path}, line {number}: not a metrics record (a JSON object with an integer "
                f"'iteration'); mend or remove that line to resume"
            )
        records.append(record)
    return records


def _kept_records(records: list[dict], iteration: int) -> tuple[list[dict], list[dict]]:
    # A record of an iteration at or below an earlier one's starts a later sitting, which redid
    # those iterations: its records replace the earlier sitting's from that iteration on.
    kept, lost = [], []
    for r in records:
        while kept and kept[-1]["iteration"] >= r["iteration"]:
            lost.append(kept.pop())
        kept.append(r)
    lost += [r for r in kept if r["iteration"] > iteration]
    return [r for r in kept if r["iteration"] <= iteration], lost


def _checkpoint_steps(folder: Path) -> list[int]:
    # Orbax names a finished checkpoint by its step; its temporary folders have other names.
    if not folder.is_dir():
        return []
    return sorted(int(p.name) for p in folder.iterdir() if p.name.isdigit() and p.is_dir())


def _read_config(path: Path, expected: dict) -> dict:
    """The saved config of a run directory, after it is checked to be one (JSON, an object, the keys
    of a TrainConfig); anything else is a RunDirectoryError naming the file and what is wrong."""
    how = "it is not a training run's config.json: use another --out, or move it away"
    try:
        saved = json.loads(path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RunDirectoryError(f"{path}: not JSON ({e}); {how}") from None
    if not isinstance(saved, dict):
        raise RunDirectoryError(
            f"{path}: a JSON {type(saved).__name__}, not an object of config fields; {how}"
        )
    missing, not_objects = [], []
    _missing_fields(saved, _comparable(expected), "", missing, not_objects)
    wrong = [f"field {k} is not a JSON object" for k in not_objects]
    if missing:
        wrong.append(f"missing fields {missing[:8]}{' ...' if len(missing) > 8 else ''}")
    if wrong:
        raise RunDirectoryError(f"{path}: {'; '.join(wrong)}; {how}")
    return saved


def _missing_fields(saved: dict, expected: dict, prefix: str, missing: list, not_objects: list):
    for k, v in expected.items():
        if k not in saved:
            missing.append(prefix + k)
        elif isinstance(v, dict) and not isinstance(saved[k], dict):
            not_objects.append(prefix + k)
        elif isinstance(v, dict):
            _missing_fields(saved[k], v, f"{prefix}{k}.", missing, not_objects)


def _leaf_dict(tree) -> dict:
    return {
        _leaf_name(k): leaf for k, leaf in jax.tree_util.tree_flatten_with_path(tree)[0] if np.size(leaf) > 0
    }


def _leaf_name(path) -> str:
    # "actor.params.Dense_0.kernel": plain names, safe as orbax keys.
    return ".".join(str(getattr(k, "name", getattr(k, "key", getattr(k, "idx", k)))) for k in path)


def _as_like(saved, template):
    if saved is None:
        return template
    if np.shape(saved) != np.shape(template):
        raise CheckpointMismatch(
            f"checkpoint leaf of shape {np.shape(saved)} where the run expects {np.shape(template)}"
        )
    return jp.asarray(saved, dtype=jp.asarray(template).dtype)


def _jsonable(x):
    return json.loads(json.dumps(x))


def _diff(a: dict, b: dict, prefix="") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = _jsonable(a.get(k)), _jsonable(b.get(k))
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {va} -> {vb}")
    return out


def train(
    cfg: TrainConfig,
    out_dir: str | Path,
    resume: bool = False,
    dass: ppo.DassData | None = None,
    progress: bool = True,
    on_eval=None,
    on_checkpoint=None,
    stop_when=None,
    init_policy: networks.Policy | None = None,
    dass_hook=None,
) -> tuple[ppo.TrainState, list[dict]]:
    """Train; returns the final train state and the metrics history (also in out_dir/metrics.jsonl).

    init_policy: start the actor, log-std and normalizer from this policy (fine-tuning); a resume's
    checkpoint wins over it. stop_when(record) is asked after every iteration (the record holds
    "eval/..." keys after an evaluation); True stops training there, with a checkpoint (e.g. once
    a goal is met); it should only read the record, as the evaluation program may be tracing in
    a background thread meanwhile (AheadEvaluator). dass_hook(ts, record) is asked after every
    iteration but the last: a DassData it returns (of the same capacity) is the guide from the next
    iteration on (relabelling rounds).

    Each record times its parts: iteration_s (the first pays the compile), eval_s, and the
    run's totals so far (compile_s, train_s, eval_s_total) for where the minutes go."""
    cfg.validate()
    if dass is None and cfg.ppo.dass_weight > 0:
        raise ppo.ConfigError("dass_weight > 0 needs a DASS dataset")
    t_start = time.perf_counter()
    run = Run(cfg, out_dir, resume)
    # The reward and speed commands are arrays, not constants of the compiled programs.
    env_params = env_lib.program_params(env_lib.make_params(cfg.env))
    mesh = make_mesh(cfg.num_devices)
    replicated = NamedSharding(mesh, P())
    dass = _as_buffer(dass if dass is not None else ppo.DassData.empty(), replicated)
    placed_params = put(env_params, replicated)  # replicated, like the parameters
    init_key = jax.random.PRNGKey(cfg.seed)
    iteration = jitted_iteration(cfg.ppo, mesh)

    def reset_pool(it: int) -> env_lib.EnvState:
        # from env_params as ppo.init resets: the pools reuse the initial state's compiled program
        pool = ppo.reset_pool(env_params, ppo.reset_pool_key(cfg.seed, it), cfg.ppo.num_envs)
        return put(pool, NamedSharding(mesh, P("batch")))

    overlap = overlap_compiles()
    if overlap:
        iteration = _ahead_iteration(
            cfg, env_params, mesh, (placed_params, _hparams(cfg, 0, replicated), dass)
        )
    ts = ppo.init(cfg.ppo, env_params, init_key)
    ts = shard_train_state(ts if init_policy is None else start_from_policy(ts, init_policy), mesh)
    restored = restore_for_training(run, ts) if resume else None
    if restored is not None:
        ts = shard_train_state(restored, mesh)
    # Records after the iteration training starts from were of lost iterations (all of them, when
    # it starts from scratch): they are dropped. The clocks go on from the last record kept.
    kept = run.truncate_metrics(int(ts.iteration))
    before = kept[-1] if kept else {}
    wall_before = float(before.get("wall_s") or 0.0)
    eval_key = put(jax.random.PRNGKey(cfg.seed + 1_000_003), replicated)  # on the mesh, like the policy
    evaluator = None

    def settle():  # the evaluation program traced before this thread may trace again
        if evaluator is not None:
            evaluator.wait_traced()

    history, bar = [], _progress(progress, cfg.iterations, int(ts.iteration))
    last_good = int(ts.iteration)
    totals = {
        "compile_s": None,
        "train_s": float(before.get("train_s") or 0.0),
        "eval_s_total": float(before.get("eval_s_total") or 0.0),
    }
    while int(ts.iteration) < cfg.iterations:
        t0 = time.perf_counter()
        index = int(ts.iteration)  # of the iteration about to run, from 0
        ts, metrics = iteration(placed_params, _hparams(cfg, index, replicated), ts, dass, reset_pool(index))
        metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
        dt = time.perf_counter() - t0
        if totals["compile_s"] is None:
            # The first iteration of a process: compile (or cache load) and one iteration, added
            # to the earlier sittings'.
            totals["compile_s"] = float(before.get("compile_s") or 0.0) + dt
        else:
            totals["train_s"] += dt
        if evaluator is None and cfg.eval_every:
            # Compiled while the next iterations run: started after the first one, whose tracing it
            # would slow down (both hold Python's lock). Where compiles overlap (a GPU's host), it is
            # traced beside the next iterations too, which trace nothing.
            evaluator = AheadEvaluator(
                placed_params,
                ts.policy(cfg.ppo.actor_hidden),
                eval_key,
                cfg.eval_envs,
                placed_params.cfg.max_steps,
                trace_in_background=overlap,
            )
        done = int(ts.iteration)  # iterations run, this one included
        if not math.isfinite(metrics["loss"]):
            raise TrainingDiverged(
                f"loss became {metrics['loss']} at iteration {done}; stopped. The last good "
                f"checkpoint (iteration {last_good}) in {run.dir / 'checkpoints'} is kept."
            )
        record = {
            "iteration": done,
            "env_steps": done * cfg.ppo.batch_size,
            "steps_per_s": cfg.ppo.batch_size / dt,
            "iteration_s": dt,
            "dass_weight": cfg.dass_weight_at(done - 1),
            "actor_lr": cfg.actor_lr_at(done - 1),
            "wall_s": wall_before + time.perf_counter() - t_start,
            **metrics,
        }
        scheduled = cfg.eval_every and (done % cfg.eval_every == 0 or done == cfg.iterations)
        if scheduled and (metrics["tracking"] >= cfg.eval_min_tracking or done == cfg.iterations):
            t_eval = time.perf_counter()
            settle()  # before the key's fold_in, which may trace
            ep = evaluator(placed_params, ts.policy(cfg.ppo.actor_hidden), jax.random.fold_in(eval_key, done))
            record.update({f"eval/{k}": v for k, v in eval_lib.summarize(ep).items()})
            record["eval_s"] = time.perf_counter() - t_eval
            totals["eval_s_total"] += record["eval_s"]
            if on_eval is not None:
                on_eval(record)
        elapsed = time.perf_counter() - t_start  # this sitting's: the time budget is per sitting
        record.update(totals, wall_s=wall_before + elapsed)
        run.log(record)
        history.append(record)
        bar(done, record)
        out_of_time = cfg.time_budget_s is not None and elapsed > cfg.time_budget_s
        asked = stop_when is not None and bool(stop_when(record))  # sees every record, out of time or not
        # Every process stops at the same iteration: process 0's clock decides.
        stop = distributed.agree(out_of_time or asked)
        if done % cfg.checkpoint_every == 0 or done == cfg.iterations or stop:
            settle()
            run.save(ts)
            last_good = done
            if on_checkpoint is not None and run.main:  # it writes files (policies): process 0's
                on_checkpoint(ts, history)
        if stop:
            break
        if dass_hook is not None and done < cfg.iterations:  # a guide for the iterations still to come
            settle()
            new = dass_hook(ts, record)
            if new is not None:
                dass = _as_buffer(new, replicated, capacity=dass.obs.shape[0])
    bar(None, None)
    settle()  # the caller's next trace must not run beside it
    return ts, history


def _abstract(x):
    return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding, weak_type=jax.typeof(x).weak_type)


def _as_buffer(dass: ppo.DassData, sharding, capacity: int | None = None) -> ppo.DassData:
    """dass replicated, in a buffer of `capacity` rows if given: a guide that keeps its capacity
    keeps the compiled program."""
    count = int(dass.count)
    if capacity is not None and dass.obs.shape[0] != capacity:
        if count > capacity:
            raise ppo.ConfigError(
                f"the guide grew to {count} tuples, past its buffer of {capacity}; make the "
                f"first guide with ppo.DassData.padded(..., capacity=...)"
            )
        dass = ppo.DassData.padded(dass.obs[:count], dass.action[:count], capacity)
    return put(dass, sharding)


def restore_for_training(run: Run, template: ppo.TrainState) -> ppo.TrainState | None:
    """The run's latest checkpoint. A portable one restarts every episode at once; their step counters
    are spread over the episode, else all robots would reach the time limit and restart together every
    max_steps steps (periodic dips in the batch reward that a run in one process does not have)."""
    ts, cfg = run.restore(template), run.cfg
    if ts is None or cfg.checkpoint_env_state:
        return ts
    key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), int(ts.iteration))
    return ts.replace(env_state=stagger_episodes(ts.env_state, key, cfg.env.max_steps))


def stagger_episodes(env_state, key, max_steps: int):
    """Batched env states with step counters drawn uniformly from [0, max_steps)."""
    count = env_state.step_count
    return env_state.replace(step_count=jax.random.randint(key, count.shape, 0, max_steps, dtype=count.dtype))


def start_from_policy(ts: ppo.TrainState, policy: networks.Policy, count: int = 2**30) -> ppo.TrainState:
    """ts with the actor, log-std and normalizer of `policy`; its mean action is the policy's.

    The normalizer gets a large sample count so the rollouts' statistics barely move it: the
    fine-tuned actor keeps seeing the inputs it was trained on."""
    shapes = lambda t: jax.tree.map(jp.shape, t)  # noqa: E731
    if shapes(policy.actor) != shapes(ts.actor):
        raise ppo.ConfigError(
            f"init policy of hidden sizes {policy.hidden} does not fit the actor of this config"
        )
    n = policy.normalizer
    normalizer = ts.normalizer.replace(
        mean=jp.asarray(n.mean),
        std=jp.asarray(n.std),
        summed_variance=jp.asarray(n.std) ** 2 * float(count),
        count=_count_like(ts.normalizer.count, count),
    )
    return ts.replace(
        actor=policy.actor, log_std=jp.asarray(policy.log_std, jp.float32), normalizer=normalizer
    )


def _count_like(template, count: int):
    # brax counts samples as a UInt64 of two uint32 halves.
    return template.replace(
        hi=jp.zeros_like(jp.asarray(template.hi)), lo=jp.full_like(jp.asarray(template.lo), count)
    )


def _progress(enabled: bool, total: int, start: int):
    if not enabled:
        return lambda it, rec: None
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    prog = Progress(
        TextColumn("[bold]train"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TextColumn("{task.fields[info]}"),
        TimeRemainingColumn(),
    )
    task = prog.add_task("train", total=total, completed=start, info="compiling...")
    prog.start()

    def update(it, rec):
        if it is None:
            prog.stop()
            return
        info = f"{rec['steps_per_s']:,.0f} steps/s  return {rec['episode_return']:.1f}  reward {rec['reward']:.3f}"
        prog.update(task, completed=it, info=info)

    return update
