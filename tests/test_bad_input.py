"""Bad input to the entry points: flags refused before anything compiles, naming the flag; no
command overwrites its own input; evaluations recorded beside a policy, never lost; a NaN policy
reported as non-finite, not as tracking."""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np
import pytest
import tyro

from dass_mjx import cli_checks, networks, provenance
from dass_mjx import evaluate as eval_lib

REPO = Path(__file__).resolve().parents[1]
EXPERT = REPO / "dass_mjx" / "data" / "experts" / "forward.npz"


def _boom(*args, **kwargs):
    raise AssertionError("reached a simulation: the flag was not refused first")


def _small_policy(tmp_path, name="p.npz", metadata=None):
    actor = networks.actor_net((8,)).init(jax.random.PRNGKey(0), jp.zeros((1, 85)))
    norm = networks.fitted_normalizer(np.random.default_rng(0).normal(size=(16, 85)).astype(np.float32))
    policy = networks.Policy(actor, norm, jp.full((10,), -2.0), (8,))
    meta = (
        {"config": {"env": {"gaits": ["forward"], "speed_range": [0.2, 0.4]}}}
        if metadata is None
        else metadata
    )
    return networks.save_policy(tmp_path / name, policy, meta), policy


# ---------------------------------------------------------------------------------------------
# The shared checks


def test_checks_name_the_flag_and_the_value():
    with pytest.raises(SystemExit, match=r"^--episodes must be > 0, got 0$"):
        cli_checks.require_positive("--episodes", 0)
    with pytest.raises(SystemExit, match=r"--steps must be > 0, got -1"):
        cli_checks.require_positive("--steps", -1)
    with pytest.raises(SystemExit, match=r"--sim-dt must be > 0, got nan"):
        cli_checks.require_positive("--sim-dt", float("nan"))
    with pytest.raises(SystemExit, match=r"--speed-range must be finite numbers, got nan nan"):
        cli_checks.require_range("--speed-range", (float("nan"), float("nan")))
    with pytest.raises(SystemExit, match=r"--speed-range must be LO HI with LO <= HI, got 0.5 0.1"):
        cli_checks.require_range("--speed-range", (0.5, 0.1))
    with pytest.raises(SystemExit, match=r"--gaits needs at least one value"):
        cli_checks.require_not_empty("--gaits", ())
    cli_checks.require_positive("--episodes", 1), cli_checks.require_range("--speed-range", (0.0, 0.0))
    cli_checks.require_not_empty("--gaits", None)  # not given: the default applies


def test_an_output_naming_an_input_is_refused(tmp_path):
    policy = tmp_path / "p.npz"
    with pytest.raises(SystemExit, match=r"--out .*p.npz is the file given as --policy"):
        cli_checks.refuse_overwriting_inputs(
            {"--out": tmp_path / "sub" / ".." / "p.npz"}, {"--policy": policy}
        )
    cli_checks.refuse_overwriting_inputs(
        {"--out": tmp_path / "q.npz", "--json-out": None}, {"--policy": policy, "--guide": None}
    )


# ---------------------------------------------------------------------------------------------
# experiments.evaluate


EVALUATE_BAD = [
    (["--episodes", "0"], "--episodes must be > 0, got 0"),
    (["--episodes", "-1"], "--episodes must be > 0, got -1"),
    (["--steps", "0"], "--steps must be > 0, got 0"),
    (["--robustness", "--seeds", "0"], "--seeds must be > 0, got 0"),
    (["--speed-range", "nan", "nan"], "--speed-range must be finite numbers, got nan nan"),
    (["--speed-range", "0.4", "0.2"], "--speed-range must be LO HI with LO <= HI"),
]


@pytest.mark.parametrize("argv, message", EVALUATE_BAD, ids=[" ".join(a) for a, _ in EVALUATE_BAD])
def test_evaluate_refuses_bad_flags_before_reading_or_compiling(monkeypatch, argv, message):
    from experiments import evaluate

    monkeypatch.setattr(networks, "load_policy", _boom)
    monkeypatch.setattr(eval_lib, "run_episodes", _boom)
    with pytest.raises(SystemExit, match=message):
        evaluate.main(tyro.cli(evaluate.Args, args=["--policy", str(EXPERT), *argv]))


def _fake_episodes(params, policy, key, num_envs, steps=None, tasks=None, action_std=0.0):
    n = num_envs
    return {
        "speed_command": np.full(n, 0.3, np.float32),
        "fell": np.zeros(n, bool),
        "steps": np.full(n, steps),
        "cumulative_reward": np.ones(n),
        "mean_reward": np.ones(n),
        "mean_tracking": np.full(n, 0.9),
        "mean_speed": np.full(n, 0.3),
        "pelvis_angvel": np.zeros(n),
        "non_finite": np.zeros(n, bool),
        "non_finite_actions": np.zeros(n, int),
    }


def test_evaluate_record_appends_beside_the_policy_and_keeps_the_file(tmp_path, monkeypatch):
    from experiments import evaluate

    path, _ = _small_policy(tmp_path)
    before = path.read_bytes()
    monkeypatch.setattr(eval_lib, "run_episodes", _fake_episodes)  # the wiring is under test, not MJX
    args = evaluate.Args(policy=path, episodes=2, steps=3, record=True)
    first = evaluate.main(args)
    second = evaluate.main(dataclasses.replace(args, episodes=4))
    sidecar = provenance.evaluations_path(path)
    assert first["recorded_in"] == second["recorded_in"] == str(sidecar) == str(path) + ".evaluations.json"
    assert path.read_bytes() == before  # the policy file is not rewritten
    record = json.loads(sidecar.read_text())
    checksum = networks.load_policy(path)[1]["checksum"]
    assert record["policy"] == "p.npz" and [e["episodes"] for e in record["evaluations"]] == [2, 4]
    assert all(
        e["policy_checksum"] == checksum and e["non_finite_actions"] == 0 for e in record["evaluations"]
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "p.npz",
        "p.npz.evaluations.json",
    ]  # no temporary left


def test_record_in_place_keeps_earlier_evaluations_and_the_checksum(tmp_path):
    path, _ = _small_policy(tmp_path)
    checksum = networks.load_policy(path)[1]["checksum"]
    provenance.record_evaluation(path, {"falls": 1}, in_place=True)
    provenance.record_evaluation(path, {"falls": 2}, in_place=True)
    provenance.record_evaluation(path, {"falls": 3}, in_place=True)
    meta = networks.load_policy(path)[1]["metadata"]
    assert meta["evaluation"] == {"falls": 3, "policy_checksum": checksum}
    assert [e["falls"] for e in meta["earlier_evaluations"]] == [1, 2]
    assert networks.load_policy(path)[1]["checksum"] == checksum
    assert not provenance.evaluations_path(path).exists()


def test_a_broken_evaluations_file_is_named_and_left_alone(tmp_path):
    path, _ = _small_policy(tmp_path)
    sidecar = provenance.evaluations_path(path)
    sidecar.write_text("{not json")
    with pytest.raises(ValueError, match=r"p.npz.evaluations.json: not an evaluations file"):
        provenance.record_evaluation(path, {"falls": 0})
    assert sidecar.read_text() == "{not json"


# ---------------------------------------------------------------------------------------------
# A NaN policy is reported as such


def test_summarize_reports_non_finite_episodes_and_actions():
    ep = _fake_episodes(None, None, None, 4, steps=1)
    ep.update(
        fell=np.ones(4, bool),
        non_finite=np.array([True, True, False, True]),
        non_finite_actions=np.array([1, 1, 0, 1]),
    )
    summary = eval_lib.summarize(ep)
    assert summary["non_finite_episodes"] == 3 and summary["non_finite_actions"] == 3
    clean = eval_lib.summarize(_fake_episodes(None, None, None, 4, steps=400))
    assert eval_lib.GoalCheck().passed(clean) and not eval_lib.GoalCheck().passed(
        {**clean, "non_finite_actions": 1}
    )


def test_a_nan_policy_evaluates_as_non_finite_not_as_tracking(tmp_path):
    """One small MJX program (2 robots, 2 steps): every action is NaN, each episode ends on its
    first step with a non-finite state, and that step tracks 0."""
    from dass_mjx import env as env_lib

    _, policy = _small_policy(tmp_path)
    nan_policy = policy.replace(
        log_std=policy.log_std, actor=jax.tree.map(lambda x: x * jp.nan, policy.actor)
    )
    params = env_lib.make_params(env_lib.EnvConfig(gaits=("forward",), speed_range=(0.3, 0.3), max_steps=2))
    ep = eval_lib.run_episodes(params, nan_policy, jax.random.PRNGKey(0), 2, 2)
    assert ep["non_finite_actions"].tolist() == [1, 1] and ep["non_finite"].tolist() == [True, True]
    assert ep["steps"].tolist() == [1, 1] and ep["mean_tracking"].tolist() == [0.0, 0.0]
    summary = eval_lib.summarize(ep)
    assert summary["non_finite_episodes"] == 2 and summary["fall_rate"] == 1.0
    assert summary["mean_step_tracking_reward"] == 0.0 and not eval_lib.GoalCheck().passed(summary)


# ---------------------------------------------------------------------------------------------
# The other entry points


SIM2SIM_BAD = [
    (["--episodes", "0"], "--episodes must be > 0, got 0"),
    (["--steps", "0"], "--steps must be > 0, got 0"),
    (["--sim-dt", "0"], "--sim-dt must be > 0"),
    (["--action-latency-ms", "-1"], "--action-latency-ms must be >= 0"),
    (["--solver-iterations", "0"], "--solver-iterations must be > 0, got 0"),
    (["--model-variant", "arms"], "--model-variant must be one of \\('feet', 'full'\\), got 'arms'"),
    (["--tracking-tolerance", "nan"], "--tracking-tolerance must be >= 0"),
]


@pytest.mark.parametrize("argv, message", SIM2SIM_BAD, ids=[" ".join(a) for a, _ in SIM2SIM_BAD])
def test_sim2sim_refuses_bad_flags_before_exporting(monkeypatch, argv, message):
    from experiments import sim2sim as cli

    monkeypatch.setattr(cli, "deploy_file", _boom)
    with pytest.raises(SystemExit, match=message):
        cli.main(tyro.cli(cli.Args, args=["--policy", str(EXPERT), *argv]))


RENDER_BAD = [
    (["--frames", "0"], "--frames must be > 0, got 0"),
    (["--steps", "0"], "--steps must be > 0, got 0"),
    (["--width", "-1"], "--width must be > 0"),
    (["--phase", "-1"], "--phase must be >= 0"),
    (["--speed", "nan"], "--speed must be finite numbers, got nan"),
    (["--out", str(EXPERT)], "--out .*forward.npz is the file given as --policy"),
]


@pytest.mark.parametrize("argv, message", RENDER_BAD, ids=[" ".join(a) for a, _ in RENDER_BAD])
def test_render_refuses_bad_flags_before_loading(monkeypatch, argv, message):
    from experiments import render

    monkeypatch.setattr(render, "deploy_file", _boom)
    with pytest.raises(SystemExit, match=message):
        render.main(tyro.cli(render.Args, args=["--policy", str(EXPERT), *argv]))


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--seeds", "0"], "--seeds must be > 0, got 0"),
        (["--max-iterations", "0"], "--max-iterations must be > 0, got 0"),
        (["--out", str(EXPERT)], "--out .* is the file given as --forward"),
    ],
)
def test_distill_refuses_bad_flags_before_loading(monkeypatch, argv, message):
    from experiments import distill

    monkeypatch.setattr(distill, "load_expert", _boom)
    with pytest.raises(SystemExit, match=message):
        distill.main(tyro.cli(distill.Args, args=argv))


def test_stage_report_and_guide_gap_refuse_to_overwrite_their_inputs(tmp_path, monkeypatch):
    from experiments import guide_gap, stage_report

    monkeypatch.setattr(stage_report, "open_run", _boom)
    monkeypatch.setattr(guide_gap, "open_run", _boom)
    policy = tmp_path / "policy.npz"
    with pytest.raises(SystemExit, match="--episodes must be > 0, got -1"):
        stage_report.main(stage_report.Args(out=tmp_path, stages=("B_rl",), episodes=-1))
    with pytest.raises(SystemExit, match=r"--json-out .*policy.npz is the file given as --stages B_rl="):
        stage_report.main(stage_report.Args(out=tmp_path, stages=(f"B_rl={policy}",), json_out=policy))
    guide = tmp_path / "guide.npz"
    guide.write_bytes(b"a guide set")
    with pytest.raises(SystemExit, match=r"--relabel-out .*guide.npz is the file given as --guide"):
        guide_gap.main(guide_gap.Args(out=tmp_path, stages=("B_rl",), guide=guide, relabel_out=guide))
    with pytest.raises(SystemExit, match=r"--json-out .*out.json is the file given as --relabel-out"):
        guide_gap.main(
            guide_gap.Args(
                out=tmp_path,
                stages=("B_rl",),
                relabel_out=tmp_path / "out.json",
                json_out=tmp_path / "out.json",
            )
        )
    assert guide.read_bytes() == b"a guide set"


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(grid_step=0.0), r"--grid-step must be > 0, got 0.0"),
        (dict(tuples_per_speed=0), r"--tuples-per-speed must be > 0, got 0"),
        (dict(iterations=0), r"--iterations must be > 0, got 0"),
        (dict(speed_range=(float("nan"), float("nan"))), r"--speed-range must be finite"),
        (dict(dass_weight=-1.0), r"--dass-weight must be >= 0"),
        (dict(relabel_rounds=-1), r"--relabel-rounds must be >= 0"),
        (dict(relabel_tuples=0), r"--relabel-tuples must be > 0, got 0"),
        (dict(relabel_rounds=1, no_dass=True), r"--relabel-rounds needs a DASS-guided iteration"),
    ],
)
def test_iterate_refuses_bad_flags_before_loading_anything(tmp_path, change, match):
    from experiments import iterate

    args = iterate.Args(previous=tmp_path / "absent.npz", out=tmp_path / "run", **change)
    with pytest.raises(SystemExit, match=match):
        iterate.main(args)
    assert not (tmp_path / "run").exists()
