"""Which timestep and solver iterations the Cassie model can use: stability in MuJoCo C and speed and
NaN rate in MJX, written to benchmarks/results/timestep-<device>.json.

    python -m benchmarks.timestep_study                 # GPU: MJX batch 4096; CPU: 16
    python -m benchmarks.timestep_study --batch 256

MuJoCo C, per dt: PD hold with the pelvis held in the air (motor error, settled loop closure), drop
from home without control (loop closure through the impact), PD hold standing on the floor; each
compared at the end with the smallest dt. MJX, per dt: steps/s and NaN rate of a batch of perturbed
starts under PD hold; then solver iterations 2 vs 4 at the chosen dt.
"""

from __future__ import annotations

import argparse
import time

import jax
import mujoco
import numpy as np
from mujoco import mjx

from benchmarks.common import closure_error, home_data, print_device, simulate, write_result
from benchmarks.physics import batched_data, make_rollout, perturbed_starts
from cassie_model import robot
from dass_mjx import xla_cpu

DTS = (0.0005, 0.001, 0.002, 0.004)
MODEL_CHOICE = {"timestep": 0.002, "solver": "Newton", "iterations": 4}  # what cassie.xml uses

# What "works" means (same bounds as tests/test_model.py).
MAX_DROP_CLOSURE = 5e-3  # m, loop closure through the impact
MAX_SETTLED_CLOSURE = 1e-3  # m, PD hold in the air
MAX_MOTOR_ERROR = 0.05  # rad, PD hold in the air
MAX_HOLD_DRIFT = 0.01  # rad or m, final held state against the smallest dt
MAX_HOLD_SPEED = 0.1  # rad/s or m/s, every dof at the end of the PD hold (no sustained oscillation,
# which the stiff heel springs show first when dt is too large)
MAX_AT_ITERATION_CAP = 0.1  # MJX: fraction of sampled steps whose Newton solve stopped at the cap


# ---------------------------------------------------------------------------------------------
# MuJoCo C


def c_checks(dt: float, args) -> dict:
    hold = simulate(robot.load_mj_model(timestep=dt, hold_pelvis=True), args.hold_seconds, pd_hold=True)
    drop = simulate(robot.load_mj_model(timestep=dt), args.drop_seconds, pd_hold=False)
    stand = simulate(robot.load_mj_model(timestep=dt), args.stand_seconds, pd_hold=True)
    return {"hold": hold, "drop": drop, "stand": stand}


def compare_with_reference(runs: dict, ref: dict) -> dict:
    """Largest |qpos - qpos_ref| at the end of each scenario (qvel too, for the held legs)."""
    out = {f"{k}_qpos_diff": float(np.abs(runs[k]["qpos"] - ref[k]["qpos"]).max()) for k in runs}
    out["hold_qvel_diff"] = float(np.abs(runs["hold"]["qvel"] - ref["hold"]["qvel"]).max())
    return out


def summarize_c(runs: dict) -> dict:
    """The scalar numbers of each scenario, without the final states."""
    return {k: {n: v for n, v in r.items() if n not in ("qpos", "qvel")} for k, r in runs.items()}


# ---------------------------------------------------------------------------------------------
# MJX


def mjx_run(model: mujoco.MjModel, rollout, starts, args) -> dict:
    """Simulate `args.mjx_seconds` of a batch in chunks of `args.chunk` steps; time after warm-up."""
    mx = mjx.put_model(model)
    dx = batched_data(model, *starts)
    nchunks = max(1, round(args.mjx_seconds / (model.opt.timestep * args.chunk)))
    t0 = time.perf_counter()
    warm = jax.block_until_ready(rollout(mx, dx))  # compiles on the first call of a static configuration
    first_call_s = time.perf_counter() - t0
    jax.block_until_ready(rollout(mx, warm))  # outputs differ in weak types from put_data's: 2nd signature
    niters = []  # Newton iterations of the last step of each chunk: hitting the cap means unconverged
    t0 = time.perf_counter()
    for _ in range(nchunks):
        dx = rollout(mx, dx)
        niters.append(dx._impl.solver_niter)
    jax.block_until_ready(dx)
    run_s = time.perf_counter() - t0
    niters = np.asarray(niters)
    qpos, qvel = np.asarray(dx.qpos), np.asarray(dx.qvel)
    finite = np.isfinite(qpos).all(axis=1) & np.isfinite(qvel).all(axis=1)
    batch, nsteps = len(qpos), nchunks * args.chunk
    return {
        "batch": batch,
        "steps": nsteps,
        "first_call_s": first_call_s,
        "steps_per_s": batch * nsteps / run_s,
        "sim_seconds_per_s": batch * nsteps * model.opt.timestep / run_s,
        "nan_fraction": float(1.0 - finite.mean()),
        "solver_niter_mean": float(niters.mean()),
        "solver_at_iteration_cap": float((niters >= model.opt.iterations).mean()),
        "max_closure": final_closure(model, qpos[finite][: args.closure_samples]),
    }


def final_closure(model: mujoco.MjModel, qpos: np.ndarray) -> float:
    """Largest loop-closure error of the final MJX states, measured by MuJoCo C on a sample."""
    if len(qpos) == 0:
        return float("nan")
    data = home_data(model)
    errors = []
    for q in qpos:
        data.qpos[:] = q
        mujoco.mj_forward(model, data)
        errors.append(closure_error(model, data))
    return float(max(errors))


# ---------------------------------------------------------------------------------------------
# Choice


def dt_passes(c: dict, agree: dict, mjx_row: dict | None) -> dict:
    checks = {
        "finite": all(r["finite"] for r in c.values()),
        "drop_closure": c["drop"]["max_closure"] < MAX_DROP_CLOSURE,
        "hold_settled_closure": c["hold"]["settled_closure"] < MAX_SETTLED_CLOSURE,
        "hold_motor_error": c["hold"]["motor_error"] < MAX_MOTOR_ERROR,
        "hold_at_rest": c["hold"]["final_speed"] < MAX_HOLD_SPEED,
        "stand_closure": c["stand"]["max_closure"] < MAX_DROP_CLOSURE,
        "hold_agrees_with_smallest_dt": agree["hold_qpos_diff"] < MAX_HOLD_DRIFT,
    }
    if mjx_row is not None:
        checks["mjx_no_nan"] = mjx_row["nan_fraction"] == 0.0
    return checks


def choose(per_dt: dict, iterations: dict) -> dict:
    passing = [dt for dt, r in per_dt.items() if all(r["checks"].values())]
    best_dt = max(passing) if passing else None
    lines = []
    for dt, r in per_dt.items():
        failed = [k for k, ok in r["checks"].items() if not ok]
        c = r["c"]
        lines.append(
            f"dt {dt}: drop closure {c['drop']['max_closure'] * 1e3:.2f} mm, hold settled closure "
            f"{c['hold']['settled_closure'] * 1e3:.2f} mm, motor error {c['hold']['motor_error']:.3f} rad, "
            f"final speed {c['hold']['final_speed']:.2g}, stand closure {c['stand']['max_closure'] * 1e3:.2f} mm, "
            f"hold drift vs smallest dt {r['agreement']['hold_qpos_diff']:.1e}"
            + (
                f", MJX {r['mjx']['sim_seconds_per_s']:.3g} sim-s/s, NaN {r['mjx']['nan_fraction']:.3f}"
                if r.get("mjx")
                else ""
            )
            + (f" -> fails {failed}" if failed else " -> passes")
        )
    for it, row in iterations.items():
        lines.append(
            f"MJX iterations {it} at dt {MODEL_CHOICE['timestep']}: NaN {row['nan_fraction']:.3f}, "
            f"closure {row['max_closure'] * 1e3:.2f} mm, Newton iterations mean "
            f"{row['solver_niter_mean']:.2f}, at the cap {row['solver_at_iteration_cap']:.0%} of sampled steps, "
            f"{row['steps_per_s']:.0f} steps/s"
        )
    # Fewest iterations that give no NaN, closed loops, and a Newton solve that converges before the cap.
    it_ok = sorted(
        it
        for it, row in iterations.items()
        if row["nan_fraction"] == 0.0
        and row["max_closure"] < MAX_DROP_CLOSURE
        and row["solver_at_iteration_cap"] <= MAX_AT_ITERATION_CAP
    )
    fewest = it_ok[0] if it_ok else None
    return {
        **MODEL_CHOICE,
        "largest_passing_dt": best_dt,
        "fewest_passing_iterations": fewest,
        "consistent_with_numbers": best_dt == MODEL_CHOICE["timestep"]
        and fewest == MODEL_CHOICE["iterations"],
        "reason": "; ".join(lines)
        + f". Largest dt passing every check: {best_dt}. Fewest iterations without "
        f"NaN, with closure < {MAX_DROP_CLOSURE * 1e3:.0f} mm and converging before the cap in at least "
        f"{1 - MAX_AT_ITERATION_CAP:.0%} of sampled steps: {fewest}.",
    }


# ---------------------------------------------------------------------------------------------


def parse_args(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--dts", type=float, nargs="+", default=list(DTS))
    parser.add_argument("--batch", type=int, default=None, help="MJX batch; default GPU 4096, CPU 16")
    parser.add_argument(
        "--mjx-seconds", type=float, default=None, help="sim time per MJX run; GPU 1.0, CPU 0.2"
    )
    parser.add_argument("--chunk", type=int, default=50, help="steps per jitted scan")
    parser.add_argument("--iterations", type=int, nargs="+", default=[2, 4])
    parser.add_argument("--qpos-noise", type=float, default=0.1, help="rad, uniform, motor joints")
    parser.add_argument("--qvel-noise", type=float, default=0.5, help="std, every dof")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--closure-samples", type=int, default=64, help="MJX final states checked in C")
    parser.add_argument("--hold-seconds", type=float, default=2.0)
    parser.add_argument("--drop-seconds", type=float, default=0.5)
    parser.add_argument("--stand-seconds", type=float, default=1.0)
    parser.add_argument("--no-mjx", action="store_true")
    args = parser.parse_args(argv)
    gpu = jax.default_backend() != "cpu"
    args.batch = args.batch or (4096 if gpu else 16)
    args.mjx_seconds = args.mjx_seconds or (1.0 if gpu else 0.2)
    args.dts = sorted(args.dts)
    return args


def main(argv=None) -> None:
    xla_cpu.configure()  # before the first JAX computation (dass_mjx.xla_cpu)
    print_device()
    args = parse_args(argv)
    rollout = make_rollout(args.chunk, "pd")  # one jitted function: recompiles only for new iterations
    starts = perturbed_starts(robot.load_mj_model(), args.batch, args.seed, args.qpos_noise, args.qvel_noise)

    c_runs = {dt: c_checks(dt, args) for dt in args.dts}
    ref = c_runs[args.dts[0]]
    per_dt = {}
    for dt in args.dts:
        agree = compare_with_reference(c_runs[dt], ref)
        mjx_row = None if args.no_mjx else mjx_run(robot.load_mj_model(timestep=dt), rollout, starts, args)
        per_dt[dt] = {
            "c": summarize_c(c_runs[dt]),
            "agreement": agree,
            "mjx": mjx_row,
            "checks": dt_passes(c_runs[dt], agree, mjx_row),
        }
        print(f"dt {dt}: {per_dt[dt]['checks']}", flush=True)

    iterations = {}
    if not args.no_mjx:
        for it in args.iterations:
            model = robot.load_mj_model(timestep=MODEL_CHOICE["timestep"])
            model.opt.iterations = it
            iterations[it] = mjx_run(model, rollout, starts, args)
            print(f"iterations {it}: nan {iterations[it]['nan_fraction']:.3f}", flush=True)

    chosen = choose(per_dt, iterations)
    print(chosen["reason"])
    config = vars(args) | {
        "criteria": {
            "max_drop_closure": MAX_DROP_CLOSURE,
            "max_settled_closure": MAX_SETTLED_CLOSURE,
            "max_motor_error": MAX_MOTOR_ERROR,
            "max_hold_drift": MAX_HOLD_DRIFT,
            "max_hold_speed": MAX_HOLD_SPEED,
            "max_at_iteration_cap": MAX_AT_ITERATION_CAP,
        }
    }
    write_result(
        "timestep",
        {
            "config": config,
            "per_dt": {str(k): v for k, v in per_dt.items()},
            "iterations": {str(k): v for k, v in iterations.items()},
            "chosen": chosen,
        },
    )


if __name__ == "__main__":
    main()
