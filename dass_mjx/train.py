"""The training loop around the fused iteration: devices, progress, logs, checkpoints, resume.

One loop serves PPO experts, DASS-guided design iterations and pure imitation; only the config
(rl_weight, dass_weight) and the DASS data passed in differ.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np
import orbax.checkpoint as ocp
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from dass_mjx import env as env_lib
from dass_mjx import evaluate as eval_lib
from dass_mjx import networks, ppo

CONFIG_FILE = "config.json"


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    env: env_lib.EnvConfig = env_lib.EnvConfig()
    ppo: ppo.PPOConfig = ppo.PPOConfig()
    iterations: int = 100
    seed: int = 0
    checkpoint_every: int = 20  # iterations
    eval_every: int = 20  # iterations; 0: never
    eval_envs: int = 128
    num_devices: int | None = None  # None: all local devices
    time_budget_s: float | None = None  # stop (with a checkpoint) once this much wall-clock has passed
    # False: checkpoints leave out the env state (MBs instead of ~30 KB per env), so they can be
    # carried between machines; a resume from one restarts the episodes (RSI), so it is not exact.
    checkpoint_env_state: bool = True

    def validate(self) -> "TrainConfig":
        self.env.validate()
        devices = self.num_devices or jax.local_device_count()
        if devices > jax.device_count():
            raise ppo.ConfigError(f"num_devices {devices} > the {jax.device_count()} devices present")
        self.ppo.validate(devices)
        for name in ("iterations", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ppo.ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.eval_every < 0 or self.eval_envs < 1:
            raise ppo.ConfigError("eval_every must be >= 0 and eval_envs >= 1")
        return self

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


class CheckpointMismatch(ValueError):
    """A run directory holds a checkpoint made with another config."""


class TrainingDiverged(RuntimeError):
    """The loss became NaN/inf; the last good checkpoint is kept."""


def make_mesh(num_devices: int | None) -> Mesh:
    devices = jax.devices()[: num_devices or jax.local_device_count()]
    return Mesh(np.array(devices), ("batch",))


def shard_train_state(ts: ppo.TrainState, mesh: Mesh) -> ppo.TrainState:
    """Envs sharded over the mesh's batch axis, everything else replicated."""
    replicated = NamedSharding(mesh, P())
    batched = NamedSharding(mesh, P("batch"))
    env_state = jax.device_put(ts.env_state, batched)
    rest = jax.device_put(ts.replace(env_state=None), replicated)
    return rest.replace(env_state=env_state)


def _comparable(cfg_json: dict) -> dict:
    # What must match for a resume: everything but the length and scheduling of the run.
    return {k: v for k, v in cfg_json.items() if k not in ("iterations", "checkpoint_every", "eval_every",
                                                           "time_budget_s", "num_devices",
                                                           "checkpoint_env_state")}


class Run:
    """A run directory: config.json, metrics.jsonl, TensorBoard events, orbax checkpoints."""

    def __init__(self, cfg: TrainConfig, out_dir: str | Path, resume: bool):
        self.cfg, self.dir = cfg, Path(out_dir).resolve()
        self.dir.mkdir(parents=True, exist_ok=True)
        cfg_path = self.dir / CONFIG_FILE
        if cfg_path.exists():
            saved = json.loads(cfg_path.read_text())
            if _comparable(_jsonable(saved)) != _comparable(_jsonable(cfg.to_json())):
                raise CheckpointMismatch(f"{self.dir} holds a run with another config; use another --out or the "
                                         f"same config. Differences: {_diff(saved, cfg.to_json())}")
            if not resume and (self.dir / "checkpoints").exists():
                raise CheckpointMismatch(f"{self.dir} already holds checkpoints; pass --resume to continue")
        cfg_path.write_text(json.dumps(cfg.to_json(), indent=1))
        self.manager = ocp.CheckpointManager(self.dir / "checkpoints",
                                             options=ocp.CheckpointManagerOptions(max_to_keep=2, create=True))
        self.metrics_file = self.dir / "metrics.jsonl"
        from tensorboardX import SummaryWriter

        self.tb = SummaryWriter(str(self.dir / "tb"))

    def log(self, record: dict):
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
        step = self.manager.latest_step()
        if step is None:
            return None
        saved = self.manager.restore(step, args=ocp.args.StandardRestore())  # flat dict keyed by leaf path
        expected = _leaf_dict(template)
        unknown = sorted(set(saved) - set(expected))
        if unknown:
            raise CheckpointMismatch(f"checkpoint {self.dir / 'checkpoints' / str(step)} does not fit this train state; "
                                     f"unexpected entries: {unknown[:5]}")
        paths, treedef = jax.tree_util.tree_flatten_with_path(template)
        # Leaves absent from the checkpoint (the env state of a portable checkpoint) keep the template's.
        return jax.tree.unflatten(treedef, [_as_like(saved.get(_leaf_name(k)), leaf) for k, leaf in paths])

    def truncate_metrics(self, iteration: int):
        # Metrics logged after the checkpoint we resume from are dropped, so the log reads as one run.
        if not self.metrics_file.exists():
            return
        lines = [ln for ln in self.metrics_file.read_text().splitlines() if ln and json.loads(ln)["iteration"] <= iteration]
        self.metrics_file.write_text("".join(ln + "\n" for ln in lines))


def _leaf_dict(tree) -> dict:
    return {_leaf_name(k): leaf for k, leaf in jax.tree_util.tree_flatten_with_path(tree)[0] if np.size(leaf) > 0}


def _leaf_name(path) -> str:
    # "actor.params.Dense_0.kernel": plain names, safe as orbax keys.
    return ".".join(str(getattr(k, "name", getattr(k, "key", getattr(k, "idx", k)))) for k in path)


def _as_like(saved, template):
    if saved is None:
        return template
    if np.shape(saved) != np.shape(template):
        raise CheckpointMismatch(f"checkpoint leaf of shape {np.shape(saved)} where the run expects {np.shape(template)}")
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


def train(cfg: TrainConfig, out_dir: str | Path, resume: bool = False, dass: ppo.DassData | None = None,
          progress: bool = True, on_eval=None, on_checkpoint=None, stop_when=None,
          init_policy: networks.Policy | None = None) -> tuple[ppo.TrainState, list[dict]]:
    """Train; returns the final train state and the metrics history (also in out_dir/metrics.jsonl).

    init_policy: start the actor, log-std and normalizer from this policy (fine-tuning); a resume's
    checkpoint wins over it. stop_when(record) is asked after every iteration (the record holds
    "eval/..." keys after an evaluation); True stops training there, with a checkpoint (e.g. once
    a goal is met)."""
    cfg.validate()
    if dass is None and cfg.ppo.dass_weight > 0:
        raise ppo.ConfigError("dass_weight > 0 needs a DASS dataset")
    t_start = time.perf_counter()
    run = Run(cfg, out_dir, resume)
    env_params = env_lib.make_params(cfg.env)
    mesh = make_mesh(cfg.num_devices)
    ts = ppo.init(cfg.ppo, env_params, jax.random.PRNGKey(cfg.seed))
    ts = shard_train_state(ts if init_policy is None else start_from_policy(ts, init_policy), mesh)
    if resume:
        restored = restore_for_training(run, ts)
        if restored is not None:
            ts = shard_train_state(restored, mesh)
            run.truncate_metrics(int(ts.iteration))
    dass = dass if dass is not None else ppo.DassData.empty()
    dass = jax.device_put(dass, NamedSharding(mesh, P()))
    env_params = jax.device_put(env_params, NamedSharding(mesh, P()))  # replicated, like the parameters
    # Outputs keep the inputs' shardings, so the second iteration reuses the first one's program.
    ts_shardings = jax.tree.map(lambda x: x.sharding, ts)
    iteration = jax.jit(ppo.make_train_iteration(cfg.ppo), donate_argnums=(1,),
                        out_shardings=(ts_shardings, NamedSharding(mesh, P())))
    eval_key = jax.random.PRNGKey(cfg.seed + 1_000_003)

    history, bar = [], _progress(progress, cfg.iterations, int(ts.iteration))
    last_good = int(ts.iteration)
    compile_s = None
    while int(ts.iteration) < cfg.iterations:
        t0 = time.perf_counter()
        ts, metrics = iteration(env_params, ts, dass)
        metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
        dt = time.perf_counter() - t0
        compile_s = dt if compile_s is None else compile_s
        it = int(ts.iteration)
        if not math.isfinite(metrics["loss"]):
            raise TrainingDiverged(f"loss became {metrics['loss']} at iteration {it}; stopped. The last good "
                                   f"checkpoint (iteration {last_good}) in {run.dir / 'checkpoints'} is kept.")
        record = {"iteration": it, "env_steps": it * cfg.ppo.batch_size, "steps_per_s": cfg.ppo.batch_size / dt,
                  "wall_s": time.perf_counter() - t_start, **metrics}
        if cfg.eval_every and (it % cfg.eval_every == 0 or it == cfg.iterations):
            ep = eval_lib.run_episodes(env_params, ts.policy(cfg.ppo.actor_hidden), jax.random.fold_in(eval_key, it),
                                       cfg.eval_envs)
            record.update({f"eval/{k}": v for k, v in eval_lib.summarize(ep).items()})
            if on_eval is not None:
                on_eval(record)
        run.log(record)
        history.append(record)
        bar(it, record)
        out_of_time = cfg.time_budget_s is not None and record["wall_s"] > cfg.time_budget_s
        stop = out_of_time or (stop_when is not None and bool(stop_when(record)))
        if it % cfg.checkpoint_every == 0 or it == cfg.iterations or stop:
            run.save(ts)
            last_good = it
            if on_checkpoint is not None:
                on_checkpoint(ts, history)
        if stop:
            break
    bar(None, None)
    return ts, history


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
        raise ppo.ConfigError(f"init policy of hidden sizes {policy.hidden} does not fit the actor of this config")
    n = policy.normalizer
    normalizer = ts.normalizer.replace(mean=jp.asarray(n.mean), std=jp.asarray(n.std),
                                       summed_variance=jp.asarray(n.std) ** 2 * float(count),
                                       count=_count_like(ts.normalizer.count, count))
    return ts.replace(actor=policy.actor, log_std=jp.asarray(policy.log_std, jp.float32), normalizer=normalizer)


def _count_like(template, count: int):
    # brax counts samples as a UInt64 of two uint32 halves.
    return template.replace(hi=jp.zeros_like(jp.asarray(template.hi)), lo=jp.full_like(jp.asarray(template.lo), count))


def _progress(enabled: bool, total: int, start: int):
    if not enabled:
        return lambda it, rec: None
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    prog = Progress(TextColumn("[bold]train"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                    TextColumn("{task.fields[info]}"), TimeRemainingColumn())
    task = prog.add_task("train", total=total, completed=start, info="compiling...")
    prog.start()

    def update(it, rec):
        if it is None:
            prog.stop()
            return
        info = f"{rec['steps_per_s']:,.0f} steps/s  return {rec['episode_return']:.1f}  reward {rec['reward']:.3f}"
        prog.update(task, completed=it, info=info)

    return update
