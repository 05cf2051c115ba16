"""One process of tests/test_multihost.py: tiny training runs (test_ppo's TINY config), in a run of
several processes when JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID are set.

    python tests/multihost_worker.py OUT_DIR ITERATIONS [ITERATIONS ...] [--snapshot-at N]

Trains OUT_DIR to the first ITERATIONS, then resumes it to each next one (from its checkpoint, as
a later sitting would: the compiled program is all that one keeps from the one before). After
each, prints a line "RESULT {json}": this process's index and device counts, the parameters
(actor, critic and normalizer leaves, flattened), those after iteration N if asked, the records.
"""

import argparse
import dataclasses
import json
import os

from dass_mjx import distributed, xla_cpu

xla_cpu.configure()  # the CPU settings of every entry point (and of conftest), before JAX starts
distributed.initialize()  # before anything touches the devices

import jax  # noqa: E402
import numpy as np  # noqa: E402
from test_ppo import TINY  # noqa: E402

from dass_mjx import train  # noqa: E402

jax.config.update(
    "jax_compilation_cache_dir", os.environ.get("DASS_MJX_JAX_CACHE", "/tmp/dass-mjx-jax-cache")
)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def params(ts) -> list[list[float]]:
    return [np.asarray(x).ravel().tolist() for x in jax.tree.leaves((ts.actor, ts.critic, ts.normalizer))]


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("out")
    parser.add_argument("iterations", type=int, nargs="+")
    parser.add_argument("--snapshot-at", type=int, default=None)
    args = parser.parse_args()
    for sitting, iterations in enumerate(args.iterations):
        snapshot = {}

        def hook(ts, record, snapshot=snapshot):
            if record["iteration"] == args.snapshot_at:
                snapshot["params"] = params(ts)

        cfg = dataclasses.replace(TINY, iterations=iterations)
        ts, history = train.train(cfg, args.out, resume=sitting > 0, progress=False, dass_hook=hook)
        out = {
            "process": jax.process_index(),
            "processes": jax.process_count(),
            "devices": jax.device_count(),
            "local_devices": jax.local_device_count(),
            "env_devices": len(ts.env_state.data.qpos.sharding.device_set),
            "iteration": int(ts.iteration),
            "params": params(ts),
            "snapshot": snapshot.get("params"),
            "history": history,
        }
        print("RESULT " + json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
