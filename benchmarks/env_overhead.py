"""Env overhead: control steps/s of the training env (jit(vmap(dass_mjx.env.step)) in a lax.scan)
against raw MJX physics steps/s of the same batch, measured in the same run.

    python -m benchmarks.env_overhead                    # GPU: 1024 4096 16384 envs; CPU: 16 64
    python -m benchmarks.env_overhead --quick            # batch 2, 2 control steps (smoke run)
    python -m benchmarks.env_overhead --actions policy   # actions from a random (256, 256) actor

One control step is `substeps` (15 at 30 ms / 2 ms) physics steps plus what the env adds around
them: PD torques each substep, the reference lookup, observation, rewards, termination. So the
env's physics-equivalent rate is control steps/s * substeps, and its ratio to raw jit(vmap(mjx.step))
throughput (PD hold, same model, same batch) says how much of the work is physics: 1.0 means the
env adds nothing. Writes benchmarks/results/env-overhead-<device>.json.
"""

from __future__ import annotations

import argparse

import numpy as np

from benchmarks import common
from dass_mjx import xla_cpu

GPU_BATCH_SIZES = (1024, 4096, 16384)
CPU_BATCH_SIZES = (16, 64)


def parse_args(argv=None):
    import jax

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="batch 2, 2 control steps, 5 repeats")
    parser.add_argument("--batch-sizes", type=int, nargs="+", help="default: GPU 1024 4096 16384, CPU 16 64")
    parser.add_argument("--control-steps", type=int, default=10, help="control steps per timed scan")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--actions", choices=("zero", "policy"), default="zero")
    parser.add_argument(
        "--hidden", type=int, nargs="+", default=[256, 256], help="actor for --actions policy"
    )
    parser.add_argument("--gait", default="forward")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--append",
        action="store_true",
        help="merge into the existing result file (rows of the same batch size are replaced)",
    )
    args = parser.parse_args(argv)
    if args.quick:
        args.batch_sizes = args.batch_sizes or [2]
        args.control_steps, args.repeats = 2, 5  # runs of ~0.1 s: several, so load spikes drop out
    if not args.batch_sizes:
        args.batch_sizes = list(CPU_BATCH_SIZES if jax.default_backend() == "cpu" else GPU_BATCH_SIZES)
    return args


def make_env_rollout(control_steps: int, act):
    """jit(f)(env_params, states, actor) -> states after control_steps of vmap(env.step).
    `act(actor, obs) -> action` is traced once per step, so policy cost is included when used."""
    import jax

    from dass_mjx import env as env_lib

    def run(params, states, actor):
        batch_step = jax.vmap(env_lib.step, in_axes=(None, 0, 0))

        def one(s, _):
            return batch_step(params, s, act(actor, s.obs)), None

        return jax.lax.scan(one, states, None, length=control_steps)[0]

    return jax.jit(run)


def actions_fn(kind: str, hidden):
    """(actor params, act) for zero actions or a random-initialised actor MLP of this size."""
    import jax
    import jax.numpy as jp

    from dass_mjx import env as env_lib
    from dass_mjx import networks

    if kind == "zero":
        return jp.zeros(()), lambda actor, obs: jp.zeros(obs.shape[:-1] + (10,), obs.dtype)
    net = networks.actor_net(tuple(hidden))
    actor = net.init(jax.random.PRNGKey(1), jp.zeros((1, env_lib.OBS_SIZE)))
    return actor, lambda a, obs: net.apply(a, obs)


def time_env(params, batch: int, control_steps: int, repeats: int, kind: str, hidden, seed: int) -> dict:
    import jax

    from dass_mjx import env as env_lib

    states = jax.jit(jax.vmap(env_lib.reset, in_axes=(None, 0)))(
        params, jax.random.split(jax.random.PRNGKey(seed), batch)
    )
    actor, act = actions_fn(kind, hidden)
    # min: the least disturbed run, on a shared machine
    compile_s, run_s, out = common.time_compiled(
        make_env_rollout(control_steps, act), lambda s: (params, s, actor), states, repeats, stat=np.min
    )
    return {
        "compile_s": compile_s,
        "run_s": run_s,
        "control_steps_per_s": batch * control_steps / run_s,
        "fell_fraction": float(np.mean(np.asarray(out.data.qpos[:, 2]) < params.cfg.min_height)),
    }


def time_raw(mj_model, mx, batch: int, nsteps: int, repeats: int, seed: int) -> dict:
    """Raw jit(vmap(mjx.step)) with a PD hold, the rollout benchmarks.physics times, timed like
    time_env (the least disturbed run), so the ratio compares like with like."""
    from benchmarks import physics

    qpos, qvel = physics.perturbed_starts(mj_model, batch, seed, qpos_noise=0.02, qvel_noise=0.05)
    row = physics.time_mjx(mx, physics.batched_data(mj_model, qpos, qvel), nsteps, repeats, "pd", stat=np.min)
    return {"compile_s": row["compile_s"], "run_s": row["run_s"], "steps_per_s": row["steps_per_s"]}


def measure(params, mj_model, batch: int, args) -> dict:
    sub = params.substeps
    env = time_env(params, batch, args.control_steps, args.repeats, args.actions, args.hidden, args.seed)
    raw = time_raw(mj_model, params.model, batch, args.control_steps * sub, args.repeats, args.seed)
    physics_equiv = env["control_steps_per_s"] * sub
    row = {
        "batch": batch,
        "substeps": sub,
        "control_steps_per_s": env["control_steps_per_s"],
        "env_physics_steps_per_s": physics_equiv,
        "raw_physics_steps_per_s": raw["steps_per_s"],
        "ratio": physics_equiv / raw["steps_per_s"],
        "env_compile_s": env["compile_s"],
        "raw_compile_s": raw["compile_s"],
        "env_run_s": env["run_s"],
        "raw_run_s": raw["run_s"],
        "fell_fraction": env["fell_fraction"],
        **common.peak_memory(),
    }
    print(
        f"batch {batch:6d}: env {row['control_steps_per_s']:10.0f} control steps/s = {physics_equiv:11.0f} physics "
        f"steps/s | raw {raw['steps_per_s']:11.0f} steps/s | ratio {row['ratio']:.3f} | compile env "
        f"{env['compile_s']:.1f} s raw {raw['compile_s']:.1f} s",
        flush=True,
    )
    return row


def main(argv=None):
    xla_cpu.configure()  # before the first JAX computation (dass_mjx.xla_cpu)
    common.print_device()
    args = parse_args(argv)
    from cassie_model import robot
    from dass_mjx import env as env_lib

    env_cfg = env_lib.EnvConfig(gaits=(args.gait,))
    params = env_lib.make_params(env_cfg)
    mj_model = robot.load_mj_model(env_cfg.model_variant, env_cfg.sim_dt)  # the env's own model, in C
    config = {
        **vars(args),
        "env": {
            "gaits": list(env_cfg.gaits),
            "control_dt": env_cfg.control_dt,
            "sim_dt": params.sim_dt,
            "model_variant": env_cfg.model_variant,
        },
        "env_step": "jit(scan(vmap(dass_mjx.env.step))), no auto-reset",
        "raw_step": "jit(scan(vmap(mjx.step))) with PD hold of home (benchmarks.physics)",
    }
    name = "env-overhead-quick" if args.quick else "env-overhead"
    rows, path = [], None
    for batch in args.batch_sizes:  # written after each batch, so a run cut short keeps what it measured
        rows.append(measure(params, mj_model, batch, args))
        out = common.merged_rows(name, rows, lambda r: r["batch"]) if args.append else rows
        path = common.write_result(name, {"config": config, "results": sorted(out, key=lambda r: r["batch"])})
    return path


if __name__ == "__main__":
    main()
