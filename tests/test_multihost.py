"""Training over two processes (the scale-out path): jax.distributed on localhost, one CPU device per
process, gloo collectives, the envs sharded over both processes.

Two processes train 2 iterations and then resume to 3 (tests/multihost_worker.py); beside them one
process with 2 host devices trains the same config and seed for 3 iterations straight. The
parameters after 2 and 3 iterations, the logged losses and the checkpoints' arrays are the same
bit for bit (the data-parallel sums are of 2 parts, so their order cannot differ), and the run
directory holds each file once: process 0 writes the config, the log and TensorBoard events,
orbax writes each checkpoint once (every process its shards, process 0 the metadata).

Wall time: each process traces and compiles the train iteration itself. On CPU only process 0
can use JAX's persistent cache (the other process's cache keys differ: they hash its devices), so
process 1 compiles cold on every run of this test.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

ROOT = Path(__file__).resolve().parents[1]
WORKER = Path(__file__).with_name("multihost_worker.py")
TIMEOUT_S = 1500


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(**extra) -> dict:
    flags = [os.environ.get("XLA_FLAGS", ""), *extra.pop("flags", ())]  # the caller's flags (conftest's) kept
    return dict(os.environ, XLA_FLAGS=" ".join(flags).strip(), JAX_PLATFORMS="cpu", **extra)


def _run_all(commands: list[tuple[list[str], dict]], logs: Path) -> list[list[dict]]:
    """Run the commands side by side; the RESULT records each printed. One that fails stops the
    others (a process of a distributed run would otherwise wait minutes for its dead peer)."""
    procs = []
    for n, (args, env) in enumerate(commands):
        out, err = (logs / f"{n}.out").open("w"), (logs / f"{n}.err").open("w")
        procs.append(
            subprocess.Popen([sys.executable, str(WORKER), *args], env=env, cwd=ROOT, stdout=out, stderr=err)
        )
    deadline = time.monotonic() + TIMEOUT_S
    while any(p.poll() is None for p in procs):
        if time.monotonic() > deadline or any(p.poll() not in (None, 0) for p in procs):
            for p in procs:
                if p.poll() is None:
                    p.kill()
            break
        time.sleep(0.5)
    for n, p in enumerate(procs):
        assert p.wait() == 0, (
            f"command {n} ({commands[n][0]}) failed:\n{(logs / f'{n}.err').read_text()[-4000:]}"
        )
    return [
        [
            json.loads(line[len("RESULT ") :])
            for line in (logs / f"{n}.out").read_text().splitlines()
            if line.startswith("RESULT ")
        ]
        for n in range(len(procs))
    ]


def _assert_same_params(a: list, b: list, what: str):
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=what)


def _checkpoint(step_dir: Path) -> dict:
    """A checkpoint's arrays, read on this process's one device (whatever the devices that saved it)."""
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    with ocp.StandardCheckpointer() as ckptr:  # closed: no background thread outlives the test
        meta = ckptr.metadata(step_dir / "default")
        meta = getattr(meta, "item_metadata", meta)
        target = {k: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=device) for k, v in meta.items()}
        return {k: np.asarray(v) for k, v in ckptr.restore(step_dir / "default", target).items()}


@pytest.mark.slow
def test_two_processes_train_and_resume_as_one_process_with_two_devices(tmp_path):
    two, one, logs = tmp_path / "two", tmp_path / "one", tmp_path / "logs"
    logs.mkdir()
    address = f"127.0.0.1:{_free_port()}"
    distributed = [
        (
            [str(two), "2", "3"],
            _env(JAX_COORDINATOR_ADDRESS=address, JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(pid)),
        )
        for pid in (0, 1)
    ]
    single = (["--snapshot-at", "2", str(one), "3"], _env(flags=["--xla_force_host_platform_device_count=2"]))
    p0, p1, (ref,) = _run_all([*distributed, single], logs)

    # Two processes of one device each, the envs over both; one process of two devices.
    for pid, sittings in enumerate((p0, p1)):
        assert [s["iteration"] for s in sittings] == [2, 3]
        for s in sittings:
            layout = (s["process"], s["processes"], s["devices"], s["local_devices"], s["env_devices"])
            assert layout == (pid, 2, 2, 1, 2)
    assert (ref["processes"], ref["devices"], ref["env_devices"]) == (1, 2, 2)
    # Replicated parameters: the same in both processes.
    for a, b in zip(p0, p1):
        _assert_same_params(a["params"], b["params"], "the processes' parameters differ")
    # The same update as one process with two devices, after 2 iterations and after the resume to 3.
    _assert_same_params(p0[0]["params"], ref["snapshot"], "2 iterations: two processes differ from one")
    _assert_same_params(p0[1]["params"], ref["params"], "resumed to 3: two processes differ from one")
    assert [r["iteration"] for s in p0 for r in s["history"]] == [1, 2, 3]
    for key in ("loss", "reward", "surrogate", "value_loss", "episode_return"):
        assert [r[key] for s in p0 for r in s["history"]] == [r[key] for r in ref["history"]], key

    # Each file once: the log holds every iteration once (process 0's records), TensorBoard one
    # events file per sitting, and the checkpoints those of one run, with the same arrays.
    logged = [json.loads(line) for line in (two / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in logged] == [1, 2, 3]
    assert [r["loss"] for r in logged] == [r["loss"] for r in ref["history"]]
    assert len(list((two / "tb").iterdir())) == 2 and len(list((one / "tb").iterdir())) == 1
    steps = sorted(p.name for p in (two / "checkpoints").iterdir())
    assert steps == ["2", "3"]  # max_to_keep 2, no temporary folders
    assert sorted(p.name for p in two.iterdir()) == sorted(p.name for p in one.iterdir())
    for step in ("2", "3"):
        assert sorted(p.name for p in (two / "checkpoints" / step).iterdir()) == sorted(
            p.name for p in (one / "checkpoints" / step).iterdir()
        )
        ours, theirs = _checkpoint(two / "checkpoints" / step), _checkpoint(one / "checkpoints" / step)
        assert ours.keys() == theirs.keys()
        for k in ours:
            np.testing.assert_array_equal(ours[k], theirs[k], err_msg=f"checkpoint {step}: {k}")
