"""Data parallelism: 4 (host) devices give the same update as 1 device for the same global batch.

XLA's device count is fixed when JAX starts, so the comparison runs in a fresh interpreter with
XLA_FLAGS=--xla_force_host_platform_device_count=4.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

SCRIPT = textwrap.dedent("""
    from dass_mjx import xla_cpu
    xla_cpu.configure()  # as every entry point: the CPU Cholesky lowering (the flags come from the env below)
    import json, jax, numpy as np
    from jax.sharding import NamedSharding, PartitionSpec as P
    from dass_mjx import env as env_lib, ppo, train

    assert jax.device_count() == 4, jax.devices()
    cfg = ppo.PPOConfig(num_envs=8, unroll_length=2, num_minibatches=2, update_epochs=2,
                        actor_hidden=(16,), critic_hidden=(16,), actor_lr=1e-3)
    params = env_lib.make_params(env_lib.EnvConfig(gaits=("in_place",), max_steps=20))
    iteration = ppo.make_train_iteration(cfg)
    out = {}
    for n in (1, 4):
        mesh = train.make_mesh(n)
        ts = train.shard_train_state(ppo.init(cfg, params, jax.random.PRNGKey(0)), mesh)
        dass = jax.device_put(ppo.DassData.empty(), NamedSharding(mesh, P()))
        init_actor = [np.asarray(x).ravel().tolist() for x in jax.tree.leaves(ts.actor)]
        replicated = jax.device_put(params, NamedSharding(mesh, P()))
        hp = jax.device_put(ppo.HParams.of(cfg), NamedSharding(mesh, P()))
        ts, metrics = jax.jit(iteration)(replicated, hp, ts, dass)
        out[n] = {"actor": [np.asarray(x).ravel().tolist() for x in jax.tree.leaves(ts.actor)],
                  "critic": [np.asarray(x).ravel().tolist() for x in jax.tree.leaves(ts.critic)],
                  "loss": float(metrics["loss"]), "reward": float(metrics["reward"]),
                  "env_devices": len(ts.env_state.data.qpos.sharding.device_set), "init_actor": init_actor}
    print("RESULT " + json.dumps(out))
""")


@pytest.mark.slow
def test_four_devices_give_the_same_update_as_one():
    flags = [
        os.environ.get("XLA_FLAGS", ""),
        "--xla_force_host_platform_device_count=4",
        "--xla_cpu_multi_thread_eigen=false",
    ]  # the caller's flags (conftest's) kept
    env = dict(os.environ, XLA_FLAGS=" ".join(flags).strip(), JAX_PLATFORMS="cpu")
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT], env=env, cwd=root, capture_output=True, text=True, timeout=1200
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))
    out = json.loads(line[len("RESULT ") :])
    one, four = out["1"], out["4"]
    assert one["env_devices"] == 1 and four["env_devices"] == 4  # the envs really were split over 4 devices
    assert abs(one["reward"] - four["reward"]) < 1e-4  # same rollouts
    assert abs(one["loss"] - four["loss"]) < 1e-4 * max(1.0, abs(one["loss"]))
    for key in ("actor", "critic"):
        for a, b in zip(one[key], four[key]):
            diff = max(abs(x - y) for x, y in zip(a, b))
            assert diff < 2e-4, f"{key} parameters differ by {diff}"
    # The update did something: 4 Adam steps of 1e-3 moved the actor 10x farther than the tolerance.
    moved = max(max(abs(x - y) for x, y in zip(a, b)) for a, b in zip(one["actor"], one["init_actor"]))
    assert moved > 2e-3
