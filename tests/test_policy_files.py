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
    return np.asarray(
        networks.actor_net(policy.hidden).apply(policy.actor, networks.normalize(obs, policy.normalizer))
    )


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
    assert header["checksum"] == before and header["metadata"] == {
        "command": "test",
        "evaluation": {"falls": 0},
    }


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
    "schema": (
        lambda p: rewrite(p, lambda h, f: ({**h, "schema": "dass-mjx-policy/9"}, f)),
        "schema 'dass-mjx-policy/9', expected 'dass-mjx-policy/2'",
    ),
    "weights changed": (
        lambda p: rewrite(p, lambda h, f: (h, {**f, "log_std": f["log_std"] + 1.0})),
        "checksum mismatch",
    ),
    # Schema 2: the checksum covers the header settings and the training config too.
    "hidden edited": (lambda p: rewrite(p, lambda h, f: ({**h, "hidden": [8, 4]}, f)), "checksum mismatch"),
    "obs_clip edited": (lambda p: rewrite(p, lambda h, f: ({**h, "obs_clip": 5.0}, f)), "checksum mismatch"),
    "gaits edited": (
        lambda p: rewrite(p, lambda h, f: (_with_env(h, gaits=["backward"]), f)),
        "checksum mismatch",
    ),
    "control_dt edited": (
        lambda p: rewrite(p, lambda h, f: (_with_env(h, control_dt=0.02), f)),
        "checksum mismatch",
    ),
}


def _with_env(header, **env):
    config = header["metadata"]["config"]
    return {
        **header,
        "metadata": {**header["metadata"], "config": {**config, "env": {**config["env"], **env}}},
    }


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_policy_files_fail_clearly_and_change_nothing(tmp_path, case):
    config = {"env": {"gaits": ["forward"], "control_dt": 0.03}}
    path = networks.save_policy(tmp_path / "p.npz", small_policy(), {"config": config})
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
    cfg = evaluate.env_config_of(
        header, evaluate.Args(policy=path, gaits=("in_place",), speed_range=(0.0, 0.0))
    )
    assert cfg.gaits == ("in_place",) and tuple(cfg.speed_range) == (0.0, 0.0)
    expert = networks.load_policy(Path(__file__).resolve().parents[1] / "dass_mjx/data/experts/backward.npz")[
        1
    ]
    assert evaluate.env_config_of(expert, evaluate.Args(policy=path)).gaits == ("backward",)


# ---------------------------------------------------------------------------------------------
# Schema 2: what the checksum covers; contents checked against the header; schema 1 still loads

EXPERTS = sorted((Path(__file__).resolve().parents[1] / "dass_mjx/data/experts").glob("*.npz"))


def test_provenance_changes_keep_the_checksum_behaviour_changes_do_not(tmp_path):
    policy = small_policy()
    meta = {"command": "a", "config": {"env": {"gaits": ["forward"]}}}
    base = networks.load_policy(networks.save_policy(tmp_path / "a.npz", policy, meta))[1]
    notes = networks.load_policy(
        networks.save_policy(tmp_path / "b.npz", policy, {**meta, "command": "b", "evaluation": {"falls": 3}})
    )[1]
    other_env = networks.load_policy(
        networks.save_policy(tmp_path / "c.npz", policy, {**meta, "config": {"env": {"gaits": ["backward"]}}})
    )[1]
    assert base["schema"] == networks.POLICY_SCHEMA == "dass-mjx-policy/2"
    assert notes["checksum"] == base["checksum"] != other_env["checksum"]
    assert set(networks.behaviour_fields(base)) == {
        "schema",
        "hidden",
        "activation",
        "out",
        "obs_size",
        "action_size",
        "obs_clip",
        "config",
    }


def _set(name, value):
    return lambda h, f: (h, {**f, name: value(f[name])})


def _refresh_checksum(mutate):
    """Damage the contents, then give the file a valid checksum: only the content checks can catch it."""

    def apply(header, flat):
        header, flat = mutate(header, flat)
        return {**header, "checksum": networks.policy_checksum(flat, header)}, flat

    return apply


CONTENT = {
    "NaN weight": (
        _set(
            "actor/params/hidden_0/kernel",
            lambda k: np.where(np.arange(k.size).reshape(k.shape) == 3, np.nan, k).astype(k.dtype),
        ),
        r"array actor/params/hidden_0/kernel has 1 non-finite values",
    ),
    "inf log_std": (_set("log_std", lambda a: np.full_like(a, np.inf)), "array log_std has 10 non-finite"),
    "zero obs_std": (
        _set("obs_std", lambda a: np.where(np.arange(a.size) == 7, 0.0, a).astype(a.dtype)),
        r"array obs_std has values <= 0 at \[7\]",
    ),
    "negative obs_std": (_set("obs_std", lambda a: -a), r"array obs_std has values <= 0 at \[0, 1,"),
    "wrong shape": (
        _set("actor/params/out/bias", lambda a: a[:9]),
        r"array actor/params/out/bias has shape \(9,\), the header says \(10,\)",
    ),
    "missing array": (
        lambda h, f: (h, {k: v for k, v in f.items() if k != "obs_mean"}),
        r"array obs_mean is missing \(expected shape \(85,\)\)",
    ),
    "hidden unlike the arrays": (
        lambda h, f: ({**h, "hidden": [8, 6]}, f),
        r"array actor/params/hidden_1/kernel has shape \(8, 8\), the header says \(8, 6\)",
    ),
    "extra layer": (
        lambda h, f: (h, {**f, "actor/params/hidden_2/bias": np.zeros(8, np.float32)}),
        r"arrays \['actor/params/hidden_2/bias'\] are not part of a policy of hidden sizes \[8, 8\]",
    ),
    "obs_clip": (lambda h, f: ({**h, "obs_clip": 5.0}, f), "header obs_clip is 5.0, this code runs 10.0"),
    "activation": (
        lambda h, f: ({**h, "activation": "tanh"}, f),
        "header activation is 'tanh', this code runs 'relu'",
    ),
}


@pytest.mark.parametrize("case", sorted(CONTENT))
def test_contents_are_checked_against_the_header_even_with_a_valid_checksum(tmp_path, case):
    path = networks.save_policy(tmp_path / "p.npz", small_policy())
    mutate, message = CONTENT[case]
    rewrite(path, _refresh_checksum(mutate))
    with pytest.raises(networks.PolicyFileError, match=message) as err:
        networks.load_policy(path)
    assert str(path) in str(err.value)


def test_saving_a_nan_policy_is_refused_and_writes_nothing(tmp_path):
    policy = small_policy()
    bad = policy.replace(log_std=policy.log_std.at[2].set(jp.nan))
    with pytest.raises(networks.PolicyFileError, match="array log_std has 1 non-finite"):
        networks.save_policy(tmp_path / "p.npz", bad)
    assert list(tmp_path.iterdir()) == []


def _as_schema_1(header, flat):
    return {**header, "schema": networks.POLICY_SCHEMA_1, "checksum": networks.checksum(flat)}, flat


def test_schema_1_files_still_load_and_their_arrays_stay_checked(tmp_path):
    path = networks.save_policy(tmp_path / "p.npz", small_policy(), {"command": "old"})
    rewrite(path, _as_schema_1)
    policy, header = networks.load_policy(path)
    assert header["schema"] == "dass-mjx-policy/1" and policy.hidden == (8, 8)
    rewrite(path, lambda h, f: (h, {**f, "log_std": f["log_std"] + 1.0}))
    with pytest.raises(networks.PolicyFileError, match="checksum mismatch"):
        networks.load_policy(path)


@pytest.mark.parametrize("path", EXPERTS, ids=lambda p: p.name)
def test_shipped_experts_load_as_schema_1_and_stay_unchanged(path):
    before = path.read_bytes()
    policy, header = networks.load_policy(path)
    assert header["schema"] == networks.POLICY_SCHEMA_1 and policy.hidden == (256, 256)
    assert header["checksum"] == networks.checksum(networks.policy_arrays(policy))
    assert path.read_bytes() == before
    assert len(EXPERTS) == 4


def test_recording_upgrades_a_schema_1_file_and_keeps_its_weights(tmp_path):
    path = networks.save_policy(tmp_path / "p.npz", small_policy(), {"command": "old"})
    rewrite(path, _as_schema_1)
    before = networks.policy_arrays(networks.load_policy(path)[0])
    networks.record_metadata(path, evaluation={"falls": 0})
    policy, header = networks.load_policy(path)
    assert header["schema"] == networks.POLICY_SCHEMA and header["metadata"]["evaluation"] == {"falls": 0}
    for name, array in networks.policy_arrays(policy).items():
        np.testing.assert_array_equal(array, before[name])
