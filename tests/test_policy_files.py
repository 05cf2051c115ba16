"""Policy files (dass_mjx.networks over dass_mjx.npzfile): round trip, and bad files give a clear
error that names what is wrong and leave the file as it was."""

import io
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np
import pytest
from npz_edit import rewrite

from dass_mjx import networks

OBS = 85


def small_policy(seed=0):
    actor = networks.actor_net((8, 8)).init(jax.random.PRNGKey(seed), jp.zeros((1, OBS)))
    norm = networks.fitted_normalizer(np.random.default_rng(seed).normal(size=(64, OBS)).astype(np.float32))
    return networks.Policy(actor, norm, jp.full((10,), -2.0), (8, 8))


def mean_action(policy, obs):
    return np.asarray(networks.actor_net(policy.hidden).apply(policy.actor, networks.normalize(obs, policy.normalizer)))


def test_round_trip_keeps_the_function_and_metadata(tmp_path):
    policy = small_policy()
    path = networks.save_policy(tmp_path / "p.npz", policy, {"command": "test", "speeds": [0.1, 0.2]})
    loaded, header = networks.load_policy(path)
    obs = jp.asarray(np.random.default_rng(1).normal(size=(16, OBS)), jp.float32)
    np.testing.assert_allclose(mean_action(loaded, obs), mean_action(policy, obs), atol=1e-6)
    assert header["hidden"] == [8, 8] and header["metadata"] == {"command": "test", "speeds": [0.1, 0.2]}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.npz"]  # no temporary file left behind


def test_record_metadata_adds_entries_and_keeps_the_weights(tmp_path):
    path = networks.save_policy(tmp_path / "p.npz", small_policy(), {"command": "test"})
    before = networks.load_policy(path)[1]["checksum"]
    networks.record_metadata(path, evaluation={"falls": 0})
    header = networks.load_policy(path)[1]
    assert header["checksum"] == before and header["metadata"] == {"command": "test", "evaluation": {"falls": 0}}


def _without_header(path):
    with np.load(path) as f:
        flat = {k: f[k] for k in f.files if k != "header"}
    buf = io.BytesIO()
    np.savez(buf, **flat)
    return buf.getvalue()


BAD = {
    "truncated": (lambda p: p.write_bytes(p.read_bytes()[:200]), "truncated or corrupted"),
    "garbage": (lambda p: p.write_bytes(b"not an npz"), "not a readable dass-mjx policy file"),
    "no header": (lambda p: p.write_bytes(_without_header(p)), "not a readable"),
    "schema": (lambda p: rewrite(p, lambda h, f: ({**h, "schema": "dass-mjx-policy/9"}, f)),
               "schema 'dass-mjx-policy/9', expected 'dass-mjx-policy/1'"),
    "weights changed": (lambda p: rewrite(p, lambda h, f: (h, {**f, "log_std": f["log_std"] + 1.0})),
                        "checksum mismatch"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_policy_files_fail_clearly_and_change_nothing(tmp_path, case):
    path = networks.save_policy(tmp_path / "p.npz", small_policy())
    damage, message = BAD[case]
    damage(path)
    before = path.read_bytes()
    with pytest.raises(networks.PolicyFileError, match=message):
        networks.load_policy(path)
    with pytest.raises(networks.PolicyFileError):  # recording into a bad file is refused, not a rewrite
        networks.record_metadata(path, evaluation={})
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["p.npz"]


def test_missing_policy_file(tmp_path):
    with pytest.raises(networks.PolicyFileError, match="policy file not found"):
        networks.load_policy(tmp_path / "nope.npz")


def test_evaluating_a_student_asks_for_its_gaits(tmp_path):
    """A compressed policy records no training env: evaluate says so instead of guessing a gait."""
    from experiments import evaluate

    path = networks.save_policy(tmp_path / "student.npz", small_policy(), {"command": "compress"})
    _, header = networks.load_policy(path)
    with pytest.raises(SystemExit, match="--gaits"):
        evaluate.env_config_of(header, evaluate.Args(policy=path))
    cfg = evaluate.env_config_of(header, evaluate.Args(policy=path, gaits=("in_place",), speed_range=(0.0, 0.0)))
    assert cfg.gaits == ("in_place",) and tuple(cfg.speed_range) == (0.0, 0.0)
    expert = networks.load_policy(Path(__file__).resolve().parents[1] / "dass_mjx/data/experts/backward.npz")[1]
    assert evaluate.env_config_of(expert, evaluate.Args(policy=path)).gaits == ("backward",)
