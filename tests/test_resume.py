"""Interrupted and damaged runs resume exactly or fail with an error naming the file ("Nothing lost,
nothing silent"): killed before the first checkpoint, an empty checkpoints folder, a metrics line
cut short or damaged, a damaged checkpoint, the clocks across sittings, a foreign config.json,
temporary files of killed atomic writes, and a SIGKILL at a chosen point of a training subprocess.

Every resume is compared with one uninterrupted run of the same seed (losses bit for bit), and no
file outside the run directory may change."""

import contextlib
import dataclasses
import hashlib
import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from test_ppo import TINY

from dass_mjx import train

FULL = dataclasses.replace(TINY, iterations=4)  # the uninterrupted run every resume is compared with
PART = dataclasses.replace(TINY, iterations=2)  # checkpoints 1 and 2, metrics of iterations 1 and 2


class Killed(Exception):
    """Stands for a kill between two iterations."""


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("reference")
    ts, history = train.train(FULL, root / "full", progress=False)
    train.train(PART, root / "part", progress=False)
    return {"ts": ts, "history": history, "part": root / "part"}


def _snapshot(root: Path, skip: Path) -> dict:
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and skip not in p.parents:
            out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@contextlib.contextmanager
def only_inside(run_dir: Path, monkeypatch):
    """Runs with the working directory beside run_dir, among files of a neighbouring run (with a
    temporary file of the same name pattern), none of which may change."""
    root = run_dir.parent
    neighbour = root / "neighbour"
    neighbour.mkdir(exist_ok=True)
    (neighbour / "metrics.jsonl").write_text('{"iteration": 1}\n')
    (neighbour / f".metrics.jsonl.{_dead_pid()}.tmp").write_text("{")
    (root / f".config.json.{_dead_pid()}.tmp").write_text(
        "not the run's"
    )  # config.json's name, another folder
    monkeypatch.chdir(root)
    before = _snapshot(root, run_dir)
    yield
    assert _snapshot(root, run_dir) == before


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", ""])
    p.wait()
    return p.pid


def _complete_lines(path: Path) -> int:
    return path.read_text().count("\n") if path.exists() else 0


def _iterations(run_dir: Path) -> list[int]:
    return [json.loads(line)["iteration"] for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def _assert_as_uninterrupted(runs, run_dir: Path, ts=None):
    """The log of run_dir reads iterations 1..4 with the uninterrupted run's losses, bit for bit."""
    assert _iterations(run_dir) == [1, 2, 3, 4]
    logged = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    for key in ("loss", "reward", "surrogate", "value_loss"):
        assert [r[key] for r in logged] == [r[key] for r in runs["history"]], key
    if ts is not None:
        for a, b in zip(
            jax.tree.leaves((runs["ts"].actor, runs["ts"].critic, runs["ts"].normalizer)),
            jax.tree.leaves((ts.actor, ts.critic, ts.normalizer)),
        ):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _killed_before_a_checkpoint(run_dir: Path):
    """A run killed after logging iterations 1 and 2, before its first checkpoint."""

    def kill(ts, record):
        if record["iteration"] == 2:
            raise Killed

    with pytest.raises(Killed):
        train.train(dataclasses.replace(FULL, checkpoint_every=100), run_dir, progress=False, dass_hook=kill)
    assert _iterations(run_dir) == [1, 2] and train._checkpoint_steps(run_dir / "checkpoints") == []


def _copy_part(runs, tmp_path, name="run") -> Path:
    run_dir = tmp_path / name
    shutil.copytree(runs["part"], run_dir)
    return run_dir


def _damage(checkpoint: Path):
    for f in checkpoint.rglob("*"):
        if f.is_file() and f.parent.name == "d":  # the array data
            with f.open("r+b") as fh:
                fh.truncate(10)


def test_resume_without_a_checkpoint_drops_the_lost_iterations(runs, tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    with only_inside(run_dir, monkeypatch):
        _killed_before_a_checkpoint(run_dir)
        ts, history = train.train(FULL, run_dir, resume=True, progress=False)
    assert [h["iteration"] for h in history] == [1, 2, 3, 4]
    _assert_as_uninterrupted(runs, run_dir, ts)


def test_a_fresh_run_refuses_only_a_checkpoint_that_exists(runs, tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    with only_inside(run_dir, monkeypatch):
        _killed_before_a_checkpoint(run_dir)  # leaves an empty checkpoints folder
        assert (run_dir / "checkpoints").is_dir()
        ts, _ = train.train(FULL, run_dir, progress=False)
    _assert_as_uninterrupted(runs, run_dir, ts)
    with pytest.raises(train.CheckpointMismatch, match="already holds checkpoints; pass --resume"):
        train.train(FULL, _copy_part(runs, tmp_path, "with-checkpoints"), progress=False)


def test_a_metrics_line_cut_short_at_the_end_is_skipped(runs, tmp_path, monkeypatch, capsys):
    run_dir = _copy_part(runs, tmp_path)
    with (run_dir / "metrics.jsonl").open("a") as f:
        f.write('{"iteration": 3, "env_steps": 4')  # a kill during the append of iteration 3
    with only_inside(run_dir, monkeypatch):
        ts, history = train.train(FULL, run_dir, resume=True, progress=False)
    assert "metrics.jsonl, line 3: skipping a record cut short" in capsys.readouterr().err
    assert [h["iteration"] for h in history] == [3, 4]
    _assert_as_uninterrupted(runs, run_dir, ts)


@pytest.mark.parametrize(
    "bad, error",
    [
        ("{not json", r"metrics\.jsonl, line 1: not JSON"),
        ("[1, 2]", r"metrics\.jsonl, line 1: not a metrics record"),
        ('{"iteration": "1"}', r"metrics\.jsonl, line 1: not a metrics record"),
    ],
)
def test_a_damaged_metrics_line_in_the_middle_names_file_and_line(runs, tmp_path, monkeypatch, bad, error):
    run_dir = _copy_part(runs, tmp_path)
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    (run_dir / "metrics.jsonl").write_text("\n".join([bad] + lines[1:]) + "\n")
    before = (run_dir / "metrics.jsonl").read_text()
    with only_inside(run_dir, monkeypatch), pytest.raises(train.RunDirectoryError, match=error):
        train.train(FULL, run_dir, resume=True, progress=False)
    assert (run_dir / "metrics.jsonl").read_text() == before  # left as it was, for mending


def test_a_damaged_latest_checkpoint_falls_back_to_the_newest_intact_one(runs, tmp_path, monkeypatch, capsys):
    run_dir = _copy_part(runs, tmp_path)
    _damage(run_dir / "checkpoints" / "2")
    with only_inside(run_dir, monkeypatch):
        ts, history = train.train(FULL, run_dir, resume=True, progress=False)
    err = capsys.readouterr().err
    assert f"checkpoint {run_dir / 'checkpoints' / '2'} is damaged" in err
    assert f"resuming from the newest intact checkpoint, {run_dir / 'checkpoints' / '1'} (iteration 1)" in err
    assert [h["iteration"] for h in history] == [2, 3, 4]
    _assert_as_uninterrupted(runs, run_dir, ts)
    assert (run_dir / "checkpoints-damaged" / "2").is_dir()  # kept aside, not deleted
    assert train._checkpoint_steps(run_dir / "checkpoints") == [3, 4]


def test_no_intact_checkpoint_is_an_error_naming_the_folder(runs, tmp_path, monkeypatch):
    run_dir = _copy_part(runs, tmp_path)
    for step in ("1", "2"):
        _damage(run_dir / "checkpoints" / step)
    with (
        only_inside(run_dir, monkeypatch),
        pytest.raises(
            train.RunDirectoryError, match=f"no intact checkpoint in {run_dir / 'checkpoints'}: every one"
        ),
    ):
        train.train(FULL, run_dir, resume=True, progress=False)
    assert _iterations(run_dir) == [1, 2]


def test_clocks_continue_across_a_resume(runs, tmp_path, monkeypatch):
    run_dir = _copy_part(runs, tmp_path)
    last = json.loads((run_dir / "metrics.jsonl").read_text().splitlines()[-1])
    with only_inside(run_dir, monkeypatch):
        _, history = train.train(FULL, run_dir, resume=True, progress=False)
    walls = [json.loads(line)["wall_s"] for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert all(b > a for a, b in itertools.pairwise(walls)) and history[0]["wall_s"] > last["wall_s"]
    assert history[0]["compile_s"] > last["compile_s"]  # this sitting's first iteration added to the first's
    assert history[0]["train_s"] == last["train_s"] and history[1]["train_s"] > last["train_s"]
    assert history[-1]["eval_s_total"] == last["eval_s_total"] == 0.0


@pytest.mark.parametrize(
    "text, error",
    [
        ("{not json", r"config\.json: not JSON"),
        ("[1, 2]", r"config\.json: a JSON list, not an object"),
        ('{"name": "another tool"}', r"config\.json: missing fields \['env', 'ppo', 'seed'"),
        (
            '{"env": 3, "ppo": {}, "seed": 0}',
            r"config\.json: field env is not a JSON object; missing fields \['ppo\.num_envs'",
        ),
    ],
)
def test_a_corrupt_or_foreign_config_names_the_file(tmp_path, monkeypatch, text, error):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.json").write_text(text)
    with only_inside(run_dir, monkeypatch):
        for resume in (False, True):
            with pytest.raises(train.RunDirectoryError, match=error):
                train.train(FULL, run_dir, resume=resume, progress=False)
    assert (run_dir / "config.json").read_text() == text and sorted(p.name for p in run_dir.iterdir()) == [
        "config.json"
    ]


def test_atomic_writes_remove_the_temporary_files_of_killed_writes(tmp_path):
    import jax.numpy as jp

    from dass_mjx import dass, networks, provenance
    from dass_mjx.env import OBS_SIZE

    actor = networks.actor_net((8,)).init(jax.random.PRNGKey(0), jp.zeros((1, OBS_SIZE)))
    policy = networks.Policy(
        actor, networks.fitted_normalizer(np.ones((4, OBS_SIZE), np.float32)), jp.full((10,), -2.0), (8,)
    )
    n = 4
    dataset = dass.make_dataset(
        [{"expert": "test"}],
        obs=np.zeros((n, OBS_SIZE)),
        action=np.zeros((n, 10)),
        speed=np.zeros(n),
        phase=np.arange(n),
        episode=np.zeros(n),
        step=np.arange(n),
        episode_fell=np.zeros(n, bool),
        source=np.zeros(n),
    )
    writers = {
        "notes.json": lambda p: provenance.write_text_atomic(p, "{}"),
        "policy.onnx": lambda p: provenance.write_bytes_atomic(p, b"onnx"),
        "policy.npz": lambda p: networks.save_policy(p, policy),
        "guide.npz": lambda p: dass.save_dataset(p, dataset),
    }
    out = tmp_path / "out"
    out.mkdir()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        for name, write in writers.items():
            stale = [out / f".{name}.{_dead_pid()}.tmp", out / f".{name}.{os.getpid()}.tmp"]
            kept = [
                out / f".{name}.{live.pid}.tmp",  # a write in progress
                out / f".{name}.x{_dead_pid()}.tmp",
                out / f".{name}.{_dead_pid()}.tmp.keep",
                out / f".{name}.1.{_dead_pid()}.tmp",  # of the path name.1
                out / f".other-{name}.{_dead_pid()}.tmp",
                out / f"{name}.{_dead_pid()}.tmp",
            ]
            for p in stale + kept:
                p.write_text("half")
            write(out / name)
            # Exactly the stale temporary files of this path are gone; every other file is as it was.
            assert sorted(p.name for p in out.iterdir()) == sorted([name] + [p.name for p in kept])
            assert all(p.read_text() == "half" for p in kept)
            for p in kept + [out / name]:
                p.unlink()
    finally:
        live.kill()
        live.wait()


CHILD = textwrap.dedent("""
    import dataclasses, sys, time
    from dass_mjx import xla_cpu
    xla_cpu.configure()  # as every entry point (conftest's flags are inherited, its Cholesky lowering is not)
    import jax
    jax.config.update("jax_compilation_cache_dir", sys.argv[2])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    sys.path.insert(0, sys.argv[3])
    from test_ppo import TINY
    from dass_mjx import train

    def hold(ts, record):  # the parent kills the process here: iteration 3 logged, its checkpoint not due
        if record["iteration"] == 3:
            time.sleep(600)

    train.train(dataclasses.replace(TINY, iterations=4, checkpoint_every=2), sys.argv[1], progress=False,
                dass_hook=hold)
""")


@pytest.mark.slow
def test_sigkill_of_a_training_process_then_resume_matches_an_uninterrupted_run(runs, tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    cache = os.environ.get("DASS_MJX_JAX_CACHE", "/tmp/dass-mjx-jax-cache")
    with (tmp_path / "child.log").open("w") as log:
        child = subprocess.Popen(
            [sys.executable, "-c", CHILD, str(run_dir), cache, str(Path(__file__).parent)],
            cwd=Path(__file__).parent.parent,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    try:
        deadline = time.monotonic() + 400
        while _complete_lines(run_dir / "metrics.jsonl") < 3:
            assert child.poll() is None, (tmp_path / "child.log").read_text()[-3000:]
            assert time.monotonic() < deadline, "the training subprocess did not reach iteration 3"
            time.sleep(0.2)
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    assert child.returncode == -signal.SIGKILL
    assert _iterations(run_dir) == [1, 2, 3] and train._checkpoint_steps(run_dir / "checkpoints") == [2]
    with only_inside(run_dir, monkeypatch):
        ts, history = train.train(
            dataclasses.replace(FULL, checkpoint_every=2), run_dir, resume=True, progress=False
        )
    assert [h["iteration"] for h in history] == [3, 4]
    _assert_as_uninterrupted(runs, run_dir, ts)
