"""Latency of the numpy deployment runtime per control call, on one CPU core.

    python -m benchmarks.policy_latency            # (64, 64) and (256, 256) policies
    python -m benchmarks.policy_latency --quick    # fewer calls (smoke run)

One call is what the robot computer does every 30 ms: build the 85-number observation from
(qpos, qvel, accelerometer, phase), mirror it, evaluate the MLP, mirror the action back and add
the reference motor positions (DeployedPolicy.pd_targets). The parts are timed alone too, and the
PD torque that runs at the servo rate. The process is pinned to one core and BLAS/OpenMP run one
thread. Goal: <= 50 us per call for a (64, 64) policy.

Policies are random-initialised at each size (latency does not depend on the weights' values),
exported through dass_mjx.export like any trained policy.
"""

from __future__ import annotations

import os

# One thread for every math library, set before numpy loads them.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "XLA_CPU_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import cassie_model as cm  # noqa: E402
from benchmarks.common import print_device, write_result  # noqa: E402
from dass_mjx import xla_cpu  # noqa: E402

SIZES = ((64, 64), (256, 256))
GOAL_US = 50.0


def pin_to_one_core() -> int:
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    return core


def random_deploy_file(hidden, workdir: Path, seed: int = 0) -> Path:
    """A random policy of this size in the networks format, exported for deployment."""
    import jax

    from dass_mjx import export, networks

    k_actor, k_mean, k_std = jax.random.split(jax.random.PRNGKey(seed), 3)
    n = cm.OBS_SIZE
    actor = networks.actor_net(hidden).init(k_actor, jax.numpy.zeros(n))
    normalizer = networks.init_normalizer(n).replace(
        mean=jax.random.normal(k_mean, (n,)), std=jax.random.uniform(k_std, (n,), minval=0.5, maxval=2.0)
    )
    policy = networks.Policy(
        actor=actor, normalizer=normalizer, log_std=jax.numpy.full(cm.ACTION_SIZE, -2.0), hidden=tuple(hidden)
    )
    name = "x".join(map(str, hidden))
    src = networks.save_policy(workdir / f"policy-{name}.npz", policy, {"purpose": "latency benchmark"})
    return export.export_policy(src, workdir / f"deploy-{name}.npz")


def time_calls(fn, calls: int, repeats: int) -> dict:
    """Per-call microseconds: median and spread over `repeats` batches of `calls` calls, and the
    99th percentile of single calls."""
    for _ in range(min(calls, 200)):  # warm caches and numpy's dispatch
        fn()
    batch_us = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(calls):
            fn()
        batch_us.append((time.perf_counter_ns() - t0) / calls / 1e3)
    single = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter_ns()
        fn()
        single[i] = (time.perf_counter_ns() - t0) / 1e3
    return {
        "median_us": statistics.median(batch_us),
        "min_us": min(batch_us),
        "max_us": max(batch_us),
        "p99_single_us": float(np.percentile(single, 99)),
        "calls": calls,
        "repeats": repeats,
    }


def robot_state(policy, rng):
    """A plausible robot state: the reference with noise, as a controller would see it."""
    g = policy.gaits[0]
    qpos = g.qpos[3] + 0.02 * rng.normal(size=g.qpos.shape[1])
    qpos[3:7] /= np.linalg.norm(qpos[3:7])
    return qpos, g.qvel[3] + 0.1 * rng.normal(size=g.qvel.shape[1]), rng.normal(size=3)


def measure(path: Path, calls: int, repeats: int) -> dict:
    from dass_mjx.runtime import DeployedPolicy

    policy = DeployedPolicy.load(path)
    rng = np.random.default_rng(0)
    qpos, qvel, accel = robot_state(policy, rng)
    speed, yaw, origin = policy.gaits[0].design_speed, 0.3, np.zeros(2)
    obs = policy.observation(qpos, qvel, accel, 3, 0, yaw, origin, speed)
    target = policy.pd_targets(qpos, qvel, accel, 3, 0, yaw, origin, speed)
    motor_q, motor_v = qpos[policy.tables["motor_qpos"]], qvel[policy.tables["motor_qvel"]]
    cases = {
        "pd_targets_first_half": lambda: policy.pd_targets(qpos, qvel, accel, 3, 0, yaw, origin, speed),
        "pd_targets_mirrored_half": lambda: policy.pd_targets(qpos, qvel, accel, 17, 0, yaw, origin, speed),
        "observation": lambda: policy.observation(qpos, qvel, accel, 17, 0, yaw, origin, speed),
        "mlp_mean_action": lambda: policy.mean_action(obs),
        "pd_torque": lambda: policy.pd_torque(target, motor_q, motor_v),
    }
    return {name: time_calls(fn, calls, repeats) for name, fn in cases.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    xla_cpu.configure()  # before the first JAX computation (dass_mjx.xla_cpu)
    core = pin_to_one_core()
    info = print_device()
    print(f"pinned to core {core}; BLAS/OpenMP threads 1", flush=True)
    calls, repeats = (500, 3) if args.quick else (5000, 7)
    print(f"load average before: {os.getloadavg()[0]:.2f}", flush=True)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for hidden in SIZES:
            name = "x".join(map(str, hidden))
            results[name] = measure(random_deploy_file(hidden, Path(tmp)), calls, repeats)
            full = results[name]["pd_targets_mirrored_half"]["median_us"]
            parts = ", ".join(f"{k} {v['median_us']:.1f}" for k, v in results[name].items())
            print(f"{name}: per call (us, median) {parts}", flush=True)
            results[name]["meets_goal"] = full <= GOAL_US
    payload = {
        "config": {
            "sizes": [list(s) for s in SIZES],
            "calls": calls,
            "repeats": repeats,
            "pinned_core": core,
            "threads": 1,
            "goal_us": GOAL_US,
            "numpy": np.__version__,
            "call": "DeployedPolicy.pd_targets: observation + mirror + MLP + unmirror + reference",
        },
        "results": results,
        "cpu": info["cpu"],
        # The machine is shared: its load during the run says how much other work competed.
        "load_average_1_5_15min": list(os.getloadavg()),
    }
    write_result("policy-latency", payload)


if __name__ == "__main__":
    main()
