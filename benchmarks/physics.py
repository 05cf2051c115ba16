"""Physics throughput of the Cassie model: MJX (jit(vmap(mjx.step)) in a lax.scan) across batch sizes,
against native MuJoCo C on all CPU threads (mujoco.rollout), at the same timestep.

    python -m benchmarks.physics            # GPU: batch 1..16384; CPU: 1, 16, 64
    python -m benchmarks.physics --quick    # batch 1 and 8, 20 steps (smoke run)

Steps/s counts physics steps summed over the batch (batch * nsteps / wall time).
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx, rollout

from benchmarks.common import home_data, print_device, time_compiled, write_result
from cassie_model import robot
from dass_mjx import xla_cpu

GPU_BATCH_SIZES = (1, 64, 256, 1024, 4096, 8192, 16384)
CPU_BATCH_SIZES = (1, 16, 64)
NATIVE_CHUNK = 1024  # rollout returns every step's state: chunk the batch to bound that memory


# ---------------------------------------------------------------------------------------------
# Starting states and the MJX rollout (shared with benchmarks.timestep_study)


def perturbed_starts(model: mujoco.MjModel, batch: int, seed: int, qpos_noise: float, qvel_noise: float):
    """Home keyframe with uniform noise on the motor joints and Gaussian noise on every velocity."""
    lay = robot.layout()
    rng = np.random.default_rng(seed)
    qpos = np.tile(lay.home_qpos, (batch, 1))
    qpos[:, lay.motor_qpos] += rng.uniform(-qpos_noise, qpos_noise, (batch, len(lay.motor_qpos)))
    qvel = rng.normal(0.0, qvel_noise, (batch, model.nv))
    return qpos, qvel


def batched_data(model: mujoco.MjModel, qpos: np.ndarray, qvel: np.ndarray):
    """A batch of mjx.Data, one per row of qpos/qvel."""
    dx = mjx.put_data(model, home_data(model))
    return jax.vmap(lambda q, v: dx.replace(qpos=q, qvel=v))(
        jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32)
    )


def make_rollout(nsteps: int, ctrl: str):
    """jit(f)(mjx_model, batch_data) -> batch_data after nsteps. The model is an argument, so models
    differing only in array fields (e.g. the timestep) share one compile; iterations are static."""
    lay = robot.layout()
    target = jnp.asarray(lay.home_qpos[lay.motor_qpos], jnp.float32)
    mq, mv = jnp.asarray(lay.motor_qpos), jnp.asarray(lay.motor_qvel)

    def step(mx, d):
        if ctrl == "pd":
            d = d.replace(ctrl=robot.pd_motor_command(target, d.qpos[mq], d.qvel[mv], xp=jnp))
        return mjx.step(mx, d)

    def run(mx, d):
        batch_step = jax.vmap(step, in_axes=(None, 0))
        return jax.lax.scan(lambda d, _: (batch_step(mx, d), None), d, None, length=nsteps)[0]

    return jax.jit(run)


def time_mjx(mx, dx, nsteps: int, repeats: int, ctrl: str, stat=np.median) -> dict:
    """Compile once for this batch shape, then time `repeats` runs (their median, or `stat`)."""
    compile_s, run_s, out = time_compiled(make_rollout(nsteps, ctrl), lambda d: (mx, d), dx, repeats, stat)
    batch = dx.qpos.shape[0]
    finite = np.isfinite(np.asarray(out.qpos)).all(axis=1) & np.isfinite(np.asarray(out.qvel)).all(axis=1)
    return {
        "batch": batch,
        "nsteps": nsteps,
        "compile_s": compile_s,
        "run_s": run_s,
        "steps_per_s": batch * nsteps / run_s,
        "nan_fraction": float(1.0 - finite.mean()),
        "final_qpos": np.asarray(out.qpos),
    }


# ---------------------------------------------------------------------------------------------
# Native MuJoCo C


def initial_states(model: mujoco.MjModel, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    data = home_data(model)
    states = np.empty((len(qpos), mujoco.mj_stateSize(model, spec)))
    for i, (q, v) in enumerate(zip(qpos, qvel)):
        data.qpos[:], data.qvel[:] = q, v
        mujoco.mj_getState(model, data, states[i], spec)
    return states


def time_native(
    model: mujoco.MjModel, qpos: np.ndarray, qvel: np.ndarray, nsteps: int, repeats: int, nthread: int
) -> dict:
    """mujoco.rollout on nthread threads with ctrl 0 (rollout is open loop: no PD feedback)."""
    states = initial_states(model, qpos, qvel)
    datas = [mujoco.MjData(model) for _ in range(nthread)]
    times = []
    with rollout.Rollout(nthread=nthread) as runner:
        for _ in range(repeats + 1):  # first run warms up the thread pool
            t0 = time.perf_counter()
            for start in range(0, len(states), NATIVE_CHUNK):
                chunk = states[start : start + NATIVE_CHUNK]
                control = np.zeros((len(chunk), nsteps, model.nu))
                runner.rollout(model, datas, chunk, control, nstep=nsteps)
            times.append(time.perf_counter() - t0)
    run_s = float(np.median(times[1:]))
    return {
        "batch": len(states),
        "run_s": run_s,
        "steps_per_s": len(states) * nsteps / run_s,
        "nthread": nthread,
    }


# ---------------------------------------------------------------------------------------------


def parse_args(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="batch 1 and 8, 20 steps, 1 repeat")
    parser.add_argument("--batch-sizes", type=int, nargs="+", help="default: GPU 1..16384, CPU 1 16 64")
    parser.add_argument("--nsteps", type=int, default=100, help="steps per timed scan")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--ctrl", choices=("pd", "zero"), default="pd", help="MJX controls: PD hold of home, or 0"
    )
    parser.add_argument("--timestep", type=float, default=None, help="default: the model file's (0.002)")
    parser.add_argument("--qpos-noise", type=float, default=0.02, help="rad, uniform, motor joints")
    parser.add_argument("--qvel-noise", type=float, default=0.05, help="std, every dof")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--native-threads", type=int, default=os.cpu_count())
    parser.add_argument("--no-native", action="store_true", help="skip the MuJoCo C rollout")
    args = parser.parse_args(argv)
    if args.quick:
        args.batch_sizes = args.batch_sizes or [1, 8]
        args.nsteps, args.repeats = 20, 1
    if not args.batch_sizes:
        args.batch_sizes = list(CPU_BATCH_SIZES if jax.default_backend() == "cpu" else GPU_BATCH_SIZES)
    return args


def plot(results: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for key, label in (
        ("mjx", f"MJX ({results['device_kind']})"),
        ("native", f"MuJoCo C rollout ({results['native_threads']} threads)"),
    ):
        rows = results[key]
        if rows:
            ax.plot([r["batch"] for r in rows], [r["steps_per_s"] for r in rows], "o-", label=label)
    ax.set(
        xscale="log",
        yscale="log",
        xlabel="batch size",
        ylabel="physics steps / s",
        title=f"Cassie physics, dt {results['timestep']} s",
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


def main(argv=None):
    xla_cpu.configure()  # before the first JAX computation (dass_mjx.xla_cpu)
    info = print_device()
    args = parse_args(argv)
    model = robot.load_mj_model(timestep=args.timestep)
    mx = mjx.put_model(model)
    starts = {
        b: perturbed_starts(model, b, args.seed, args.qpos_noise, args.qvel_noise) for b in args.batch_sizes
    }
    mjx_rows, native_rows = [], []
    for batch, (qpos, qvel) in starts.items():
        row = time_mjx(mx, batched_data(model, qpos, qvel), args.nsteps, args.repeats, args.ctrl)
        row.pop("final_qpos")
        mjx_rows.append(row)
        print(
            f"mjx    batch {batch:6d}: {row['steps_per_s']:12.0f} steps/s  compile {row['compile_s']:.1f} s  "
            f"nan {row['nan_fraction']:.3f}",
            flush=True,
        )
    # Native runs after all MJX runs, so that MuJoCo's thread pool never competes with XLA's.
    for batch, (qpos, qvel) in ({} if args.no_native else starts).items():
        nat = time_native(model, qpos, qvel, args.nsteps, args.repeats, args.native_threads)
        native_rows.append(nat)
        print(f"native batch {batch:6d}: {nat['steps_per_s']:12.0f} steps/s", flush=True)
    config = vars(args)
    results = {
        "timestep": model.opt.timestep,
        "solver": "Newton",
        "iterations": int(model.opt.iterations),
        "device_kind": info["device_kind"],
        "native_threads": args.native_threads,
        "native_ctrl": "zero (rollout is open loop)",
        "mjx": mjx_rows,
        "native": native_rows,
    }
    name = "physics-quick" if args.quick else "physics"  # a smoke run never overwrites the real one
    path = write_result(name, {"config": config, "results": results})
    plot(results, path.with_suffix(".png"))
    return path


if __name__ == "__main__":
    main()
