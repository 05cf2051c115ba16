"""Training throughput: our fused PPO iteration (dass_mjx.ppo.make_train_iteration, as dass_mjx.train
runs it) against Brax's PPO (brax.training.agents.ppo.train) on the same env through
dass_mjx.brax_adapter.CassieBraxEnv, with matched settings, side by side in one run.

    python -m benchmarks.training                 # GPU: 4096 8192 16384 envs, widths 64..512 at 8192
    python -m benchmarks.training --num-envs 16 --widths 64x64 --unroll 8 --minibatches 2 --epochs 2
    python -m benchmarks.training --quick         # 2 envs, tiny nets, ours only (smoke run)

Each case (implementation, env count, width) runs in its own subprocess, so its compile time and
peak memory (GPU: peak_bytes_in_use; host: max RSS) are its own. Steps/s counts env (control)
steps including learning: num_envs * unroll / wall time of one iteration, after the first
(compiling) one. Brax runs `iterations` training steps per epoch inside one jit; epoch 1 includes
its compile, epoch 2 may compile again (seen on CPU), epoch 3 is timed; compile time is the excess
of epochs 1-2 over two timed epochs.

Matched: envs, unroll, minibatch size and count, epochs, gamma, GAE lambda, clip, grad-norm clip,
observation normalisation, hidden sizes, no entropy bonus, learning rate (Brax has one for both
nets: ours' actor rate); neither treats the 400-step time limit as terminal (Brax: its episode
wrapper's truncation mask in GAE; ours: bootstraps with the value). Not matched (Brax's design):
a learned, tanh-squashed Gaussian policy (ours: fixed log-std, no squash) and its auto-reset to
each env's first state (ours: a fresh reset with a new speed). Writes benchmarks/results/training-<device>.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import subprocess
import sys
import time

import numpy as np

from benchmarks import common
from dass_mjx import xla_cpu

CASE_TAG = "CASE_RESULT "
BRAX_EPOCHS = 3  # the last is timed: epoch 1 compiles, and any retrace would show in epoch 2


@dataclasses.dataclass(frozen=True)
class Case:
    impl: str  # "ours" or "brax"
    num_envs: int
    hidden: tuple[int, ...]
    unroll: int
    minibatches: int
    epochs: int
    iterations: int
    gait: str = "forward"
    seed: int = 0


def parse_hidden(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.split("x"))


def parse_args(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--quick", action="store_true", help="2 envs, unroll 2, (16,) nets, ours only, 2 iterations"
    )
    parser.add_argument(
        "--num-envs", type=int, nargs="+", help="env-count sweep; default GPU 4096 8192 16384, CPU 16"
    )
    parser.add_argument(
        "--hidden", type=parse_hidden, default=None, help="width of the env sweep, e.g. 256x256"
    )
    parser.add_argument(
        "--widths", type=parse_hidden, nargs="+", help="width sweep (ours), e.g. 64x64 256x256 512x512"
    )
    parser.add_argument(
        "--width-envs", type=int, default=None, help="env count of the width sweep (default: 8192 / 16)"
    )
    parser.add_argument("--unroll", type=int, default=None, help="default GPU 20 (preset gpu), CPU 8")
    parser.add_argument("--minibatches", type=int, default=None, help="default GPU 16, CPU 2")
    parser.add_argument("--epochs", type=int, default=None, help="default GPU 4, CPU 2")
    parser.add_argument(
        "--iterations", type=int, default=None, help="timed iterations per case (Brax: per epoch)"
    )
    parser.add_argument("--no-brax", action="store_true")
    parser.add_argument("--impls", nargs="+", choices=("ours", "brax"), default=["ours", "brax"])
    parser.add_argument(
        "--append",
        action="store_true",
        help="merge into the existing result file (rows of the same case are replaced)",
    )
    parser.add_argument("--in-process", action="store_true", help="run the cases here, not in subprocesses")
    parser.add_argument("--case", help=argparse.SUPPRESS)  # internal: one case as JSON, run here
    args = parser.parse_args(argv)
    gpu = _backend() != "cpu"
    if args.quick:
        defaults = dict(
            num_envs=[2],
            hidden=(16,),
            widths=[],
            width_envs=2,
            unroll=2,
            minibatches=1,
            epochs=1,
            iterations=2,
        )
        args.no_brax = True
    elif gpu:
        defaults = dict(
            num_envs=[4096, 8192, 16384],
            hidden=(256, 256),
            widths=[(64, 64), (256, 256), (512, 512)],
            width_envs=8192,
            unroll=20,
            minibatches=16,
            epochs=4,
            iterations=5,
        )
    else:
        defaults = dict(
            num_envs=[16],
            hidden=(64, 64),
            widths=[],
            width_envs=16,
            unroll=8,
            minibatches=2,
            epochs=2,
            iterations=3,
        )
    for key, value in defaults.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    return args


def _backend() -> str:
    import jax

    return jax.default_backend()


def cases(args) -> list[Case]:
    """Env sweep (ours, then Brax, at each count), then the width sweep (ours) where not yet run."""
    make = functools.partial(
        Case, unroll=args.unroll, minibatches=args.minibatches, epochs=args.epochs, iterations=args.iterations
    )
    out = []
    for n in args.num_envs:
        out.append(make("ours", n, args.hidden))
        out.append(make("brax", n, args.hidden))
    for h in args.widths:
        case = make("ours", args.width_envs, h)
        if case not in out:
            out.append(case)
    impls = set(args.impls) - ({"brax"} if args.no_brax else set())
    return [c for c in out if c.impl in impls]


def _key(row: dict) -> tuple:
    # Rows transcribed from train_expert runs name their expert; they are never this benchmark's cases.
    return row["impl"], row["num_envs"], tuple(row["hidden"]), row.get("expert")


# ---------------------------------------------------------------------------------------------
# Ours


def run_ours(case: Case) -> dict:
    import jax

    from dass_mjx import env as env_lib
    from dass_mjx import ppo

    cfg = ppo.PPOConfig(
        num_envs=case.num_envs,
        unroll_length=case.unroll,
        num_minibatches=case.minibatches,
        update_epochs=case.epochs,
        actor_hidden=case.hidden,
        critic_hidden=case.hidden,
    ).validate()
    env_params = env_lib.make_params(env_lib.EnvConfig(gaits=(case.gait,)))
    t0 = time.perf_counter()
    ts = jax.block_until_ready(ppo.init(cfg, env_params, jax.random.PRNGKey(case.seed)))
    init_s = time.perf_counter() - t0
    dass = ppo.DassData.empty()
    hp = ppo.HParams.of(cfg)
    pool = lambda i: ppo.reset_pool(env_params, ppo.reset_pool_key(case.seed, i), cfg.num_envs)  # noqa: E731
    t0 = time.perf_counter()
    # As dass_mjx.train: env params and hyperparameters first, the train state donated, a reset pool.
    iteration = jax.jit(ppo.make_train_iteration(cfg), donate_argnums=(2,))
    compiled = iteration.lower(env_params, hp, ts, dass, pool(0)).compile()
    compile_s = time.perf_counter() - t0
    times = []
    for i in range(case.iterations + 1):  # the first run pays one-off transfers; not timed
        t0 = time.perf_counter()  # the pool is part of an iteration's time, as in train
        ts, metrics = compiled(env_params, hp, ts, dass, pool(i))
        loss = float(jax.device_get(metrics["loss"]))
        times.append(time.perf_counter() - t0)
    iteration_s = float(np.median(times[1:]))
    return {
        "steps_per_s": cfg.batch_size / iteration_s,
        "iteration_s": iteration_s,
        "compile_s": compile_s,
        "first_iteration_s": times[0],
        "env_init_s": init_s,
        "steps_per_iteration": cfg.batch_size,
        "final_loss": loss,
        "loss_finite": bool(np.isfinite(loss)),
    }


# ---------------------------------------------------------------------------------------------
# Brax


def shim_device_put_replicated() -> None:
    """jax >= 0.10 dropped jax.device_put_replicated, which Brax's PPO still calls once to put its
    training state on the pmap devices: a copy of every leaf per device, stacked on a new axis 0."""
    import jax
    import jax.numpy as jp

    if hasattr(jax, "device_put_replicated"):
        return

    def device_put_replicated(x, devices):
        # Through an identity pmap, so the arrays carry the sharding pmap outputs have: the first
        # epoch's inputs then look like every later epoch's, and Brax's pmap does not retrace.
        stacked = jax.tree.map(lambda a: jp.stack([jp.asarray(a)] * len(devices)), x)
        return jax.pmap(lambda t: t, devices=devices)(stacked)

    jax.device_put_replicated = device_put_replicated


def brax_env(env_cfg):
    from dass_mjx import brax_adapter

    return brax_adapter.CassieBraxEnv(env_cfg)


def run_brax(case: Case) -> dict:
    shim_device_put_replicated()
    from brax.training.agents.ppo import networks as brax_networks
    from brax.training.agents.ppo import train as brax_ppo

    from dass_mjx import env as env_lib
    from dass_mjx import ppo

    ours = ppo.PPOConfig()  # the defaults both share
    env_cfg = env_lib.EnvConfig(gaits=(case.gait,))
    steps_per_iteration = case.num_envs * case.unroll
    epochs = []  # (env steps, training walltime) after each epoch

    def progress(step, metrics):
        epochs.append((int(step), float(metrics["training/walltime"])))

    t0 = time.perf_counter()
    brax_ppo.train(
        environment=brax_env(env_cfg),
        num_timesteps=BRAX_EPOCHS * case.iterations * steps_per_iteration,  # epochs of `iterations` steps
        num_evals=BRAX_EPOCHS + 1,
        run_evals=False,
        log_training_metrics=False,
        num_envs=case.num_envs,
        episode_length=env_cfg.max_steps,
        unroll_length=case.unroll,
        batch_size=case.num_envs // case.minibatches,
        num_minibatches=case.minibatches,  # one unroll per step
        num_updates_per_batch=case.epochs,
        learning_rate=ours.actor_lr,
        entropy_cost=ours.ent_coef,
        discounting=ours.gamma,
        gae_lambda=ours.gae_lambda,
        clipping_epsilon=ours.clip_eps,
        max_grad_norm=ours.max_grad_norm,
        vf_loss_coefficient=ours.vf_coef,
        normalize_observations=True,
        reward_scaling=ours.reward_scale,
        seed=case.seed,
        progress_fn=progress,
        network_factory=functools.partial(
            brax_networks.make_ppo_networks,
            policy_hidden_layer_sizes=case.hidden,
            value_hidden_layer_sizes=case.hidden,
        ),
    )
    total_s = time.perf_counter() - t0
    walls = np.diff([0.0] + [w for _, w in epochs])  # each epoch's own training time
    iteration_s = float(walls[-1]) / case.iterations
    return {
        "steps_per_s": steps_per_iteration / iteration_s,
        "iteration_s": iteration_s,
        "compile_s": float(walls[:-1].sum() - (len(walls) - 1) * walls[-1]),
        "first_epoch_s": float(walls[0]),
        "train_call_s": total_s,
        "steps_per_iteration": steps_per_iteration,
        "epoch_walls_s": walls.tolist(),
        # Epoch 2 has been seen to compile again (its inputs differ from epoch 1's), hence the sum.
        "compile_note": f"epochs 1..{len(walls) - 1} minus {len(walls) - 1} x epoch {len(walls)} (run only)",
    }


# ---------------------------------------------------------------------------------------------


def run_case(case: Case) -> dict:
    row = {**dataclasses.asdict(case), "hidden": list(case.hidden)}
    row.update(run_ours(case) if case.impl == "ours" else run_brax(case))
    row.update(common.peak_memory())
    return row


def run_case_subprocess(case: Case) -> dict:
    cmd = [sys.executable, "-m", "benchmarks.training", "--case", json.dumps(dataclasses.asdict(case))]
    out = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith(CASE_TAG)]
    if out.returncode != 0 or not lines:  # recorded, so one failing case does not lose the others
        noise = ("Failed to import warp", "Failed to import mujoco_warp")  # harmless MJX import notices
        lines = [ln for ln in (out.stdout + out.stderr).strip().splitlines() if not ln.startswith(noise)]
        tail = [f"rc {out.returncode}"] + lines[-3:]
        print(f"case {case} failed (rc {out.returncode}):\n{out.stderr[-3000:]}", flush=True)
        return {**dataclasses.asdict(case), "hidden": list(case.hidden), "error": " | ".join(tail)}
    return json.loads(lines[-1][len(CASE_TAG) :])


def describe(row: dict) -> str:
    if "error" in row:
        return f"{row['impl']:4s} envs {row['num_envs']:6d}: FAILED {row['error'][:200]}"
    mem = row.get("device_peak_bytes", row["host_maxrss_bytes"]) / 2**30
    return (
        f"{row['impl']:4s} envs {row['num_envs']:6d} hidden {'x'.join(map(str, row['hidden'])):8s}: "
        f"{row['steps_per_s']:10.0f} steps/s  iteration {row['iteration_s']:.3f} s  compile {row['compile_s']:.1f} s  "
        f"peak {mem:.2f} GiB"
    )


def main(argv=None):
    xla_cpu.configure()  # before the first JAX computation (dass_mjx.xla_cpu)
    args = parse_args(argv)
    if args.case:  # child process: one case, result on stdout
        spec = json.loads(args.case)
        row = run_case(Case(**{**spec, "hidden": tuple(spec["hidden"])}))
        print(CASE_TAG + json.dumps(row, default=common._to_json), flush=True)
        return None
    common.print_device()
    config = {k: v for k, v in vars(args).items() if k != "case"}
    config["env"] = "EnvConfig(gaits=('forward',)) defaults: 400-step episodes, 15 substeps of 2 ms"
    name = "training-quick" if args.quick else "training"
    rows, path = [], None
    for case in cases(args):  # written after each case, so a run cut short keeps what it measured
        rows.append(run_case(case) if args.in_process else run_case_subprocess(case))
        print(describe(rows[-1]), flush=True)
        out = common.merged_rows(name, rows, _key) if args.append else rows
        path = common.write_result(name, {"config": config, "results": out})
    return path


if __name__ == "__main__":
    main()
