"""The design pipeline: stage skip/rerun logic, fine-tuning init, a DASS-guided iteration, padding."""

import dataclasses
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np
import pytest

from dass_mjx import dass, design, networks, pipeline, ppo, provenance, report, stages, supervised, train
from dass_mjx import env as env_lib
from dass_mjx import evaluate as eval_lib
from dass_mjx.presets.pipeline import GUIDED_AND_FINE_TUNED, PRESETS, VARIANTS, check_preset

# ---------------------------------------------------------------------------------------------
# Stages (cheap fake stage functions)


class FakeStage:
    def __init__(self, content="x", fail=False):
        self.calls, self.content, self.fail = 0, content, fail

    def __call__(self, d):
        self.calls += 1
        (d / "partial.txt").write_text("started")
        if self.fail:
            raise RuntimeError("crash mid-stage")
        (d / "out.txt").write_text(self.content)
        (d / "tuples.txt").write_text("collected")
        return {"outputs": ["out.txt"], "datasets": ["tuples.txt"], "value": self.calls}


def test_stage_skips_when_config_matches_and_reruns_otherwise(tmp_path):
    fn = FakeStage()
    first = design.run_stage(tmp_path, "s", {"a": 1}, fn, log=lambda m: None)
    assert (fn.calls, first["skipped"], first["summary"]["value"]) == (1, False, 1)
    assert first["device"].startswith("CPU")  # the machine that ran it: sittings may move between them
    again = design.run_stage(tmp_path, "s", {"a": 1}, fn, log=lambda m: None)
    assert (fn.calls, again["skipped"], again["summary"]["value"]) == (1, True, 1)  # summary read back
    with pytest.raises(design.StageChanged, match=r"stage s: .* \(differs in a\)\. Pass --rerun-changed"):
        design.run_stage(tmp_path, "s", {"a": 2}, fn, log=lambda m: None)  # changed config: refused
    assert fn.calls == 1 and (tmp_path / "s" / "out.txt").read_text() == "x"  # nothing touched
    design.run_stage(tmp_path, "s", {"a": 2}, fn, log=lambda m: None, rerun_changed=True)
    assert fn.calls == 2
    aside = tmp_path / "s.replaced-1"  # the old folder, every file kept
    assert (
        design.read_record(aside / design.STAGE_FILE)["config"] == {"a": 1} and (aside / "out.txt").exists()
    )
    (tmp_path / "s" / "out.txt").unlink()  # missing output
    design.run_stage(tmp_path, "s", {"a": 2}, fn, log=lambda m: None)
    assert fn.calls == 3
    design.run_stage(tmp_path, "s", {"a": 2}, fn, log=lambda m: None)
    assert fn.calls == 3
    # A stage's datasets are not needed to skip it: a run moved with its policies alone stays done.
    (tmp_path / "s" / "tuples.txt").unlink()
    moved = design.run_stage(tmp_path, "s", {"a": 2}, fn, log=lambda m: None)
    assert (fn.calls, moved["skipped"], moved["datasets"]) == (3, True, ["tuples.txt"])


def test_stage_that_does_not_write_its_dataset_fails(tmp_path):
    def forgets(d):
        (d / "out.txt").write_text("x")
        return {"outputs": ["out.txt"], "datasets": ["tuples.txt"]}

    with pytest.raises(RuntimeError, match="tuples.txt"):
        design.run_stage(tmp_path, "s", {"a": 1}, forgets, log=lambda m: None)
    assert not (tmp_path / "s" / design.STAGE_FILE).exists()


def test_crashed_stage_resumes_in_place_and_other_config_starts_clean(tmp_path):
    with pytest.raises(RuntimeError):
        design.run_stage(tmp_path, "s", {"a": 1}, FakeStage(fail=True), log=lambda m: None)
    assert not (tmp_path / "s" / design.STAGE_FILE).exists()
    (tmp_path / "s" / "checkpoint").write_text("kept for a resume")
    design.run_stage(tmp_path, "s", {"a": 1}, FakeStage(), log=lambda m: None)
    assert (tmp_path / "s" / "checkpoint").exists()  # same config: the folder is resumed
    design.run_stage(tmp_path, "s", {"a": 9}, FakeStage(), log=lambda m: None, rerun_changed=True)
    assert not (tmp_path / "s" / "checkpoint").exists()  # another config: a clean folder
    assert (tmp_path / "s.replaced-1" / "checkpoint").exists()  # the old one set aside


def test_stage_folder_not_made_by_a_stage_or_with_a_corrupt_record_is_refused(tmp_path):
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "notes.txt").write_text("mine")
    with pytest.raises(design.StageChanged, match="holds files no stage recorded"):
        design.run_stage(tmp_path, "s", {"a": 1}, FakeStage(), log=lambda m: None)
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / design.STAGE_FILE).write_text('{"config": ')
    with pytest.raises(design.StageChanged, match=r"t/stage.json: not a readable stage record"):
        design.run_stage(tmp_path, "t", {"a": 1}, FakeStage(), log=lambda m: None)
    (tmp_path / "t" / design.STAGE_FILE).write_text("[1, 2]")
    with pytest.raises(design.StageChanged, match="a JSON object, found list"):
        design.run_stage(tmp_path, "t", {"a": 1}, FakeStage(), log=lambda m: None)
    assert (tmp_path / "s" / "notes.txt").read_text() == "mine"


def test_changed_upstream_output_reruns_downstream(tmp_path):
    def chain(up_config, up, down):
        design.run_stage(tmp_path, "up", up_config, up, log=lambda m: None, rerun_changed=True)
        inputs = {"up": design.file_checksum(tmp_path / "up" / "out.txt")}
        design.run_stage(tmp_path, "down", {"inputs": inputs}, down, log=lambda m: None, rerun_changed=True)

    up, down = FakeStage("v1"), FakeStage()
    chain({"k": 1}, up, down)
    chain({"k": 1}, up, down)
    assert (up.calls, down.calls) == (1, 1)
    up.content = "v2"
    chain({"k": 2}, up, down)  # upstream reruns and writes another file: downstream reruns
    assert (up.calls, down.calls) == (2, 2)


# ---------------------------------------------------------------------------------------------
# Pure helpers


def _random_policy(hidden, seed=0):
    actor = networks.actor_net(hidden).init(jax.random.PRNGKey(seed), jp.zeros((1, env_lib.OBS_SIZE)))
    obs = jax.random.normal(jax.random.PRNGKey(seed + 1), (64, env_lib.OBS_SIZE))
    return networks.Policy(actor, networks.fitted_normalizer(obs), jp.full((10,), -2.0), tuple(hidden)), obs


def _teacher_guide() -> dass.Dataset:
    """DASS tuples of a random (16,) teacher, as many as the pipeline's smoke guide sets (one compile)."""
    teacher, obs = _random_policy((16,), seed=5)
    obs = jp.concatenate([obs, obs[: SMOKE.guide_total - obs.shape[0]] + 0.1])
    n = obs.shape[0]
    return dass.make_dataset(
        [{"test": True}],
        obs=obs,
        action=teacher.mean_action(obs),
        speed=np.zeros(n),
        phase=np.zeros(n),
        episode=np.arange(n),
        step=np.zeros(n),
        episode_fell=np.zeros(n),
        source=np.zeros(n),
    )


def test_padding_keeps_the_policy_function():
    policy, obs = _random_policy((16, 16))
    padded = networks.pad_policy(policy, (64, 64))
    np.testing.assert_allclose(
        np.asarray(padded.mean_action(obs)), np.asarray(policy.mean_action(obs)), atol=1e-6
    )
    with pytest.raises(ValueError):
        networks.pad_policy(policy, (8, 8))


def test_foot_lift_per_cycle_tells_stepping_from_standing():
    t = np.arange(design.CYCLE * 3)
    swing = np.stack(
        [
            np.maximum(np.sin(2 * np.pi * t / design.CYCLE), 0) * 0.1,
            np.maximum(-np.sin(2 * np.pi * t / design.CYCLE), 0) * 0.1,
        ],
        -1,
    )
    heights = np.stack([swing, np.zeros_like(swing)], axis=1)  # (steps, 2 envs, 2 feet)
    lift = design.foot_lift_per_cycle(heights, np.array([len(t), len(t)]))
    assert lift[0] == pytest.approx(0.1, abs=0.005) and lift[1] == 0.0


def _state_set(obs, episode, step, phase) -> dass.Dataset:
    n = len(obs)
    return dass.Dataset(
        obs=np.asarray(obs, np.float32),
        action=np.zeros((n, 10), np.float32),
        speed=np.zeros(n, np.float32),
        phase=np.asarray(phase),
        episode=np.asarray(episode, np.int32),
        step=np.asarray(step, np.int32),
        episode_fell=np.zeros(n, bool),
        source=np.zeros(n, np.int32),
        sources=({},),
    )


def test_motor_accel_rms_differences_consecutive_steps_of_one_episode_only():
    """Motor velocities rising 2 rad/s^2 in each of two episodes, the second far above the first and
    numbered on where the first stops, with steps dropped and rows shuffled as a collection keeps
    them: 2 rad/s^2, from same-episode neighbours alone (a cross-episode pair would add ~1e4)."""
    dt, steps = 0.03, np.arange(20)
    episode = (steps >= 10).astype(int)
    obs = np.zeros((20, 85))
    obs[:, 21:31] = (2.0 * steps * dt + 300.0 * episode)[:, None]
    keep = np.random.default_rng(0).permutation(np.setdiff1d(steps, [3, 4, 15]))  # pairs survive around gaps
    ds = _state_set(
        obs[keep], episode[keep], steps[keep], np.zeros(len(keep), int)
    )  # first half: not mirrored
    assert design.motor_accel_rms(ds, dt) == pytest.approx(2.0, rel=1e-4)
    with pytest.raises(ValueError, match="no two consecutive steps"):
        design.motor_accel_rms(_state_set(obs[::2], episode[::2], steps[::2], np.zeros(10, int)), dt)


# ---------------------------------------------------------------------------------------------
# Training (one tiny env shared by both tests)

# The cpu-smoke pipeline's PPO shapes and B's env, so these runs reuse its compiled programs
# from the persistent cache (and the pipeline reuses theirs).
SMOKE = PRESETS["cpu-smoke"]
TINY_IT = design.Iteration(reward=(("stable_pelvis", 1.0),), speed_range=(0.0, 0.0))
TINY = train.TrainConfig(ppo=SMOKE.ppo, iterations=6, checkpoint_every=6, eval_every=0)


def test_fine_tuning_starts_from_the_policy():
    hidden = SMOKE.ppo.actor_hidden
    policy, _ = _random_policy(hidden, seed=3)
    cfg = design.iteration_train_config(
        dataclasses.replace(TINY_IT, fine_tune=True, dass_weight=0.0), TINY, hidden
    )
    env_params = env_lib.make_params(cfg.env)
    ts = train.start_from_policy(ppo.init(cfg.ppo, env_params, jax.random.PRNGKey(0)), policy)
    obs = ts.env_state.obs
    np.testing.assert_allclose(
        np.asarray(ts.policy(hidden).mean_action(obs)), np.asarray(policy.mean_action(obs)), atol=1e-6
    )
    with pytest.raises(ppo.ConfigError, match="hidden"):
        train.start_from_policy(ts, _random_policy((8,))[0])


def test_dass_guided_iteration_reduces_the_dass_loss(tmp_path):
    guide = _teacher_guide()
    _, history = design.design_iteration(
        TINY_IT, TINY, tmp_path / "run", None, guide, tmp_path / "policy.npz", "test"
    )
    losses = [h["dass_loss"] for h in history]
    # Iteration 1 normalizes with the initial statistics; from iteration 2 the normalizer has seen
    # rollouts (random DASS states then look far off), and from there the regression must pull in.
    assert len(losses) == TINY.iterations and losses[-1] < 0.85 * losses[1], losses
    assert all(b < a for a, b in zip(losses[1:], losses[2:])), losses
    header = networks.load_policy(tmp_path / "policy.npz")[1]
    assert json.loads(json.dumps(header["metadata"]["iteration"]))["dass_weight"] == 10.0


def test_time_budget_ends_a_sitting_mid_stage_and_the_next_sitting_continues(tmp_path):
    """A spent budget stops the PPO stage at a checkpoint and leaves it pending (exit 75 from the
    CLI); the next run resumes that training run on the guide set it started with (not collected
    again) and completes the stage, no iteration repeated."""
    import time

    guide = _teacher_guide()
    pipe = pipeline.Pipeline("cpu-smoke", tmp_path, experts={}, log=lambda *_: None, time_budget_s=3600.0)

    def spend_budget_then_iterate(d):
        pipe.deadline = time.perf_counter() - 1.0  # the budget runs out as the stage starts
        return pipe.iterate(d, TINY_IT, lambda: guide, None, seed=2)

    def collected_again():
        raise AssertionError("the resumed stage collected its guide set again")

    with pytest.raises(pipeline.SittingOver, match=f"iteration 1 of {SMOKE.iterations}"):
        pipe.run_stage("B_rl", {"test": 1}, spend_budget_then_iterate)
    assert (tmp_path / "B_rl" / design.PENDING_FILE).is_file() and not (
        tmp_path / "B_rl" / design.STAGE_FILE
    ).exists()
    with pytest.raises(pipeline.SittingOver, match="before stage B_rl"):  # a spent budget starts nothing
        pipe.run_stage("B_rl", {"test": 1}, spend_budget_then_iterate)
    pipe.deadline = None  # the next sitting: no budget
    record = pipe.run_stage(
        "B_rl", {"test": 1}, lambda d: pipe.iterate(d, TINY_IT, collected_again, None, seed=2)
    )
    assert record["summary"]["iterations"] == SMOKE.iterations and not record["skipped"]
    assert record["summary"]["dass_tuples"] == len(guide)
    np.testing.assert_array_equal(dass.load_dataset(tmp_path / "B_rl" / "guide.npz").obs, guide.obs)
    logged = [json.loads(x) for x in (tmp_path / "B_rl" / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [row["iteration"] for row in logged] == list(range(1, SMOKE.iterations + 1))
    # the record's first iteration is the run's (logged by the first sitting), not the last sitting's
    assert record["summary"]["first"]["reward"] == logged[0]["reward"]


def test_measures_are_kept_per_policy_file_and_a_spent_budget_stops_after_the_one_it_finished(
    tmp_path, monkeypatch
):
    """The report (longer than one device call at the gpu preset) keeps each measure as it
    finishes; a sitting whose budget is spent stops after that measure, and the next reads it
    back. A measure belongs to its policy file: a changed policy is measured again."""
    import time

    pipe = pipeline.Pipeline("cpu-smoke", tmp_path, experts={}, log=lambda *_: None, time_budget_s=3600.0)
    (tmp_path / "A").mkdir()
    (tmp_path / "A" / "policy.npz").write_bytes(b"policy one")
    calls = []

    def measure(refs):  # every policy not kept yet, in one call (one batched run)
        calls.append(list(refs))
        return [{"mean": np.float32(0.25 * len(calls)), "per_speed": {0.4: np.arange(2)}} for _ in refs]

    pipe.deadline = time.perf_counter() - 1.0  # spent
    with pytest.raises(pipeline.SittingOver, match=r"after the robustness measures of \['A'\]"):
        pipe.measures.measured("robustness", ["A"], measure)
    pipe.deadline = None  # the next sitting
    got = pipe.measures.measured("robustness", ["A"], measure)["A"]
    assert got == {"mean": 0.25, "per_speed": {"0.4": [0, 1]}} and calls == [
        ["A"]
    ]  # kept, not measured again
    stored = json.loads(next((tmp_path / "measures").glob("robustness-A-*.json")).read_text())
    assert (
        stored["value"] == got
        and stored["device"].startswith("CPU")
        and pipe.measures.devices == {stored["device"]}
    )
    assert pipe.measures.measured("stepping", ["A"], measure)["A"] == {
        "mean": 0.5,
        "per_speed": {"0.4": [0, 1]},
    }  # another kind
    (tmp_path / "A" / "policy.npz").write_bytes(b"policy two")  # A trained again, B new
    (tmp_path / "B").mkdir()
    (tmp_path / "B" / "policy.npz").write_bytes(b"policy B")

    def fails_at_b(refs):
        if "B" in refs:
            raise RuntimeError("stopped while measuring B")
        return measure(refs)

    with pytest.raises(RuntimeError):  # one at a time here (the CPU): A is kept before B is measured
        pipe.measures.measured("robustness", ["A", "B"], fails_at_b)
    assert calls[-1] == ["A"] and pipe.measures.missing("robustness", ["A", "B"]) == ["B"]
    (tmp_path / "A" / "policy.npz").write_bytes(b"policy three")
    monkeypatch.setattr(design, "side_by_side", lambda: True)  # an accelerator: both in one call
    both = pipe.measures.measured("robustness", ["A", "B"], measure)
    assert calls[-1] == ["A", "B"] and both["A"]["mean"] == both["B"]["mean"] == 1.0
    (tmp_path / "B" / "policy.npz").write_bytes(b"policy B, again")  # only B is measured again
    assert pipe.measures.measured("robustness", ["A", "B"], measure)["A"]["mean"] == 1.0 and calls[-1] == [
        "B"
    ]
    assert len(list((tmp_path / "measures").glob("*.json"))) == 6 and not list(
        (tmp_path / "measures").glob("*.tmp*")
    )


def test_measure_keeps_each_measure_of_a_policy_and_reads_them_back_without_simulating(tmp_path, monkeypatch):
    """The report's measures of the in-place expert at the cpu-smoke size: robustness row, stepping
    and deterministic states are measured once, kept, and a second pass reads the same values."""
    pipe = pipeline.Pipeline("cpu-smoke", tmp_path, SHIPPED_EXPERTS, log=lambda *_: None)
    first = pipe.measures.of(["expert:in_place"])
    row, stepping, states = (first[k]["expert:in_place"] for k in ("robustness", "stepping", "states"))
    assert set(row) == {"no_noise", "action_noise_0.1", "pelvis_mass_+20%", "push_50N"}
    steps = pipe.p.eval_steps
    assert all(
        0 < c["mean"] <= steps and 0 <= c["fall_rate"] <= 1 for c in row.values()
    )  # reward per step <= 1
    assert (
        row["no_noise"]["mean"] > 0.9 * steps and row["no_noise"]["fall_rate"] == 0
    )  # the expert tracks its gait
    assert (
        stepping["fall_rate"] == 0 and stepping["foot_lift_per_cycle_m"] > 0.005
    )  # the expert steps in place
    assert len(states) == pipe.p.collection.per_call and np.all(np.isfinite(states.obs))
    assert not first["tracking"] and not first["apex"]  # only C, D, D_sparse and E, F have those
    kept = sorted(f.name.split("-")[0] for f in (tmp_path / report.MEASURES).iterdir())
    assert kept == ["robustness", "states", "stepping"]

    def no_simulation(*_, **__):
        raise AssertionError("a kept measure was simulated again")

    for name in ("robustness_rows", "episodes_at_many", "collect_grid"):
        monkeypatch.setattr(design, name, no_simulation)
    again = pipe.measures.of(["expert:in_place"])
    assert again["robustness"] == first["robustness"] and again["stepping"] == first["stepping"]
    assert np.array_equal(again["states"]["expert:in_place"].obs, states.obs)


def test_measure_finished_measures_the_report_policies_whose_stage_finished(tmp_path, monkeypatch):
    for name, done in (("A", True), ("B_rl", True), ("B", False), ("F", True)):
        (tmp_path / name).mkdir()
        (tmp_path / name / ("stage.json" if done else "pending.json")).write_text("{}")
    asked, row = (
        [],
        {c: {"mean": 300.0, "std": 1.0, "fall_rate": 0.0} for c in eval_lib.ROBUSTNESS_CONDITIONS},
    )

    def measure(self, refs):  # what the report reads, without simulating: a robustness row and F's apex
        asked.append(refs)
        return {
            "robustness": {r: row for r in refs},
            "stepping": {},
            "tracking": {},
            "apex": {"F": 0.21},
            "states": {},
        }

    monkeypatch.setattr(report.Measures, "of", measure)
    pipe = pipeline.Pipeline("cpu-smoke", tmp_path, experts=pipeline.EXPERTS, log=lambda *_: None)
    assert pipe.measure_finished() == ["expert:in_place", "A", "B_rl", "F"] and asked == [
        ["expert:in_place", "A", "B_rl", "F"]
    ]
    # and reports them: the measured policies' rows and figures, the unfinished ones named as missing
    interim = tmp_path / report.INTERIM
    summary = (interim / "summary.md").read_text()
    assert sorted(f.name for f in interim.glob("*.png")) == ["foot_apex.png"]
    assert (
        "| B_rl | 300.0 +- 1.0" in summary
        and "- F: 0.210 m" in summary
        and "## Speed tracking" not in summary
    )
    missing = [r for r in stages.REPORT_POLICIES if r not in ("expert:in_place", "A", "B_rl", "F")]
    assert f"Not finished yet, so not in this report: {', '.join(missing)}." in summary
    assert json.loads((interim / "results.json").read_text())["not_finished"] == missing
    no_experts = pipeline.Pipeline("cpu-smoke", tmp_path, experts={}, log=lambda *_: None)
    assert no_experts.measure_finished() == [
        "A",
        "B_rl",
        "F",
    ]  # an expert with no shipped file is not a finished policy


def test_the_report_of_kept_measures_measures_nothing_and_shows_what_is_kept(tmp_path, monkeypatch):
    for name in ("A", "B_rl"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "stage.json").write_text("{}")
        (tmp_path / name / "policy.npz").write_bytes(name.encode())
    row = {c: {"mean": 300.0, "std": 1.0, "fall_rate": 0.0} for c in eval_lib.ROBUSTNESS_CONDITIONS}
    pipe = pipeline.Pipeline("cpu-smoke", tmp_path, experts={}, log=lambda *_: None)
    pipe.measures.store(pipe.measures.path("robustness", "B_rl"), row, pipe.measures.save_json)
    monkeypatch.setattr(report.Measures, "of", lambda self, refs: pytest.fail("measured"))
    assert pipe.measure_finished(measure=False) == ["A", "B_rl"]
    results = json.loads((tmp_path / report.INTERIM / "results.json").read_text())
    assert results["robustness"] == {"B_rl": row} and results["stepping_0ms"] == {}
    from experiments import pipeline as cli

    with pytest.raises(SystemExit, match="--report-kept .* --measure-finished"):
        cli.main(cli.Args(out=tmp_path, report_kept=True))


def test_the_report_of_every_policy_draws_each_figure_and_section(tmp_path):
    """The report stage's write-up from given measures: every section and figure, the values in them."""
    pipe = pipeline.Pipeline("cpu-smoke", tmp_path, experts=pipeline.EXPERTS, log=lambda *_: None)
    row = {c: {"mean": 350.0, "std": 2.0, "fall_rate": 0.25} for c in eval_lib.ROBUSTNESS_CONDITIONS}
    gait = {"foot_lift_per_cycle_m": 0.05, "pelvis_angvel": 0.3, "fall_rate": 0.0}
    per_speed = {round(float(v), 3): {"speed": 0.9 * v, "tracking": 0.8, "fall_rate": 0.0} for v in pipe.grid}
    n = 4 * design.CYCLE
    states = _state_set(
        np.random.default_rng(0).normal(size=(n, 85)), np.zeros(n), np.arange(n), np.arange(n) % design.CYCLE
    )
    measure = {"stepping": gait, "tracking": per_speed, "apex": 0.2, "states": states}
    m = {
        "robustness": {r: row for r in stages.REPORT_POLICIES},
        **{kind: {r: v for r in stages.measured_refs(kind)} for kind, v in measure.items()},
    }
    out = report.write(pipe, tmp_path / "report", m)
    drawn = {
        "stepping.png",
        "pelvis_angvel.png",
        "phase_portraits.png",
        "foot_apex.png",
        "speed_tracking.png",
    }
    assert set(out["outputs"]) == {"summary.md", "results.json", *drawn} and out["not_finished"] == []
    assert {f.name for f in (tmp_path / "report").glob("*.png")} == drawn
    summary = (tmp_path / "report" / "summary.md").read_text()
    assert "Not finished" not in summary and "| expert in_place | 350.0 +- 2.0 (falls 0.25) |" in summary
    assert "| B_finetune | 0.050 | 0.300 | 0.00 |" in summary and "- F: 0.200 m" in summary
    assert (
        f"| {pipe.grid[-1]:+.2f} | " + " | ".join([f"{0.9 * pipe.grid[-1]:+.2f} (falls 0.00)"] * 3) in summary
    )
    assert "pelvis_angvel.png (Fig. 5)" in summary and "phase_portraits.png (Fig. 6)" in summary
    accel = design.motor_accel_rms(states, pipe.probe.cfg.control_dt)  # one state set for both: equal
    assert out["motor_accel_rms_0ms"] == {"D": accel, "E": accel} and f"- E: {accel:.1f} rad/s^2" in summary


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_passes_its_check(name):
    check_preset(PRESETS[name])


@pytest.mark.parametrize(
    "change, named",
    [
        (dict(guide_per_speed=10**6), "guide_per_speed"),
        (dict(validation=10**6), "compress_per_speed"),
        (dict(grid_step=0.3), "grid_step"),
        (dict(iterations=0), "iterations"),
    ],
)
def test_a_bad_preset_is_named_before_compiling(change, named):
    with pytest.raises(ValueError, match=named):
        check_preset(dataclasses.replace(PRESETS["cpu-smoke"], **change))


# ---------------------------------------------------------------------------------------------
# A tiny pipeline run (tmp folder, made once for the tests below): its files are the ones its
# stages read and wrote, and a copy of it without its datasets is a finished run.
#
# The stages run as the pipeline runs them (Pipeline.run, its stage wiring, configs, checksums,
# guide sets, the supervised fits of the compressions, the report and its kept measures), with the
# simulations replaced by cheap stand-ins: a "collection" labels seeded random observations with
# the policy's mean actions (so a compression really fits the policy file it read), a "design
# iteration" writes a seeded policy with a training log and a checkpoint folder, and the report's
# episodes and robustness rows are made up from the speeds. The real pieces have their own tests
# above (design_iteration, measure, the time budget); MJX compiles would cost this run many minutes.

REPO = Path(__file__).resolve().parents[1]
SHIPPED_EXPERTS = {
    name: REPO / path for name, path in pipeline.EXPERTS.items()
}  # package data, not run output
EXPECTED_INPUTS = {  # each stage reads the policies of these (Fig. 3 of the paper)
    "A": ["expert:in_place"],
    "B_rl": ["expert:in_place"],
    "B": ["B_rl"],
    "B_finetune": ["expert:in_place"],
    "C_mid": ["expert:forward", "expert:in_place"],
    "C_back": ["expert:backward"],
    "C_fast": ["expert:fast"],
    "C": ["C_mid", "C_back", "C_fast"],
    "D": ["C"],
    "D_sparse": ["C"],
    "E_rl": ["D"],
    "E": ["E_rl"],
    "F": ["E"],
    "report": list(stages.REPORT_POLICIES),
}


def _stub_collect(env_params, policies, speeds, keep, c, seed, action_std=None, source=None):
    """design.collect_grid without simulating: per speed, `keep` seeded random observations (one
    episode of consecutive steps) labelled with the mean actions of that speed's policy."""
    sets = []
    for i, s in enumerate(speeds):
        obs = np.random.default_rng(seed + i).normal(size=(keep, env_lib.OBS_SIZE)).astype(np.float32)
        action = np.asarray(policies(float(s)).mean_action(jp.asarray(obs)))
        step = np.arange(keep)
        sets.append(
            dass.make_dataset(
                [{"stub": "collect", "speed": float(s), "seed": seed + i}],
                obs=obs,
                action=action,
                speed=np.full(keep, s),
                phase=step % design.CYCLE,
                episode=np.zeros(keep),
                step=step,
                episode_fell=np.zeros(keep),
                source=np.zeros(keep),
            )
        )
    return dass.union(sets)


def _stub_design_iteration(
    it, base, out_dir, previous, dass_set, policy_out, command, resume=True, progress=False, relabeller=None
):
    """design.design_iteration without PPO: the previous policy nudged (fine-tuning) or a fresh one
    fitted to the guide's observations, seeded; a metrics log and a checkpoint folder as a run leaves."""
    cfg = design.iteration_train_config(it, base, previous.hidden if previous is not None else None)
    key = jax.random.PRNGKey(cfg.seed)
    if it.fine_tune:
        leaves, tree = jax.tree.flatten(previous.actor)
        noise = [
            1e-3 * jax.random.normal(k, x.shape) for k, x in zip(jax.random.split(key, len(leaves)), leaves)
        ]
        policy = dataclasses.replace(
            previous, actor=jax.tree.unflatten(tree, [x + n for x, n in zip(leaves, noise)])
        )
    else:
        hidden = cfg.ppo.actor_hidden
        actor = networks.actor_net(hidden).init(key, jp.zeros((1, env_lib.OBS_SIZE)))
        policy = networks.Policy(
            actor, networks.fitted_normalizer(jp.asarray(dass_set.obs)), jp.full((10,), -2.0), tuple(hidden)
        )
    history = [
        {
            "iteration": k,
            "reward": 0.5 + 0.01 * k,
            "episode_length": 40.0,
            "dass_loss": 1.0 / k,
            "tracking": 0.6,
            "env_steps": k * 128,
            "wall_s": 0.1 * k,
        }
        for k in range(1, cfg.iterations + 1)
    ]
    (Path(out_dir) / "checkpoints" / str(cfg.iterations)).mkdir(parents=True, exist_ok=True)
    (Path(out_dir) / "checkpoints" / str(cfg.iterations) / "state").write_text("stub checkpoint")
    (Path(out_dir) / "metrics.jsonl").write_text("".join(json.dumps(h) + "\n" for h in history))
    extra = {"iteration": it.spec(), "dass_checksum": dass_set.checksum() if dass_set is not None else None}
    provenance.save_trained_policy(policy_out, policy, cfg, history, command=command, extra=extra)
    return policy, history


def _stub_episodes(probe, policy, speeds, batch, steps, seed=0):
    """design.episodes_at's arrays without simulating: every robot at 0.9 x its command, stepping."""
    speeds = np.asarray(speeds, np.float32)
    n, t = len(speeds), np.arange(steps)
    swing = 0.05 * np.maximum(np.sin(2 * np.pi * t / design.CYCLE), 0)
    return {
        "foot_height": np.broadcast_to(np.stack([swing, swing[::-1]], -1)[:, None], (steps, n, 2)).copy(),
        "steps": np.full(n, steps),
        "pelvis_angvel": np.full(n, 0.3),
        "fell": np.zeros(n, bool),
        "mean_speed": 0.9 * speeds,
        "mean_tracking": np.full(n, 0.8),
        "speed_command": speeds,
    }


def _stub_episodes_many(probe, policies, speeds, batch, steps, seed=0):
    return [_stub_episodes(probe, p, speeds, batch, steps, seed) for p in policies]


def _stub_robustness(probe, policies, episodes, steps, speeds_each, seed=0):
    row = {c: {"mean": 0.9 * steps, "std": 1.0, "fall_rate": 0.0} for c in eval_lib.ROBUSTNESS_CONDITIONS}
    return [row for _ in policies]


def _no_simulation(*_, **__):
    raise AssertionError("a finished stage or a kept measure was computed again")


NO_SIMULATION = [
    (design, "collect_grid"),
    (design, "design_iteration"),
    (design, "episodes_at_many"),
    (design, "robustness_rows"),
    (supervised, "train_on_dataset"),
]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """Every stage of the cpu-smoke pipeline, A to the report, run once into a tmp folder (the
    stand-ins above for the simulations); about a minute on 2 cores, most of it the compressions'
    supervised fits and the report's figures."""
    out = tmp_path_factory.mktemp("tiny") / "pipeline"
    with pytest.MonkeyPatch.context() as mp:
        for name, stub in (
            ("collect_grid", _stub_collect),
            ("design_iteration", _stub_design_iteration),
            ("episodes_at_many", _stub_episodes_many),
            ("robustness_rows", _stub_robustness),
        ):
            mp.setattr(design, name, stub)
        summary = pipeline.Pipeline("cpu-smoke", out, SHIPPED_EXPERTS, log=lambda m: None).run()
    assert list(summary["stages"]) == list(stages.STAGE_NAMES) and not any(
        s["skipped"] for s in summary["stages"].values()
    )
    return out


def _shipped_copy(run: Path, to: Path) -> Path:
    """The run as a run is shipped: its stage records, policies, configs, report and JSON measures,
    without the stages' datasets, training runs (logs, checkpoints) and the report's state sets."""
    shutil.copytree(run, to)
    for record in to.glob(f"*/{design.STAGE_FILE}"):
        for name in design.read_record(record)["datasets"]:
            (record.parent / name).unlink(missing_ok=True)
        shutil.rmtree(record.parent / "run", ignore_errors=True)
    for states in (to / report.MEASURES).glob("states-*.npz"):
        states.unlink()
    (to / "pipeline.json").unlink()
    return to


def test_tiny_run_is_one_consistent_chain(tiny_run):
    """Each stage's recorded inputs are the very files the upstream stages wrote (the checksums in
    its stage.json), and each downstream stage learned from the policy it names."""
    records = {p.parent.name: design.read_record(p) for p in tiny_run.glob(f"*/{design.STAGE_FILE}")}
    assert set(records) == set(stages.STAGE_NAMES)
    smoke, hidden = design._jsonable(dataclasses.asdict(PRESETS["cpu-smoke"])), {}
    for name, record in records.items():
        reads = stages.READS[stages.STAGE[name].kind]
        assert record["config"]["preset"] == {k: smoke[k] for k in reads}, f"{name}: not the cpu-smoke preset"
        assert sorted(record["config"]["inputs"]) == sorted(EXPECTED_INPUTS[name]), name
        for ref, checksum in record["config"]["inputs"].items():
            path = pipeline.policy_file(tiny_run, ref, SHIPPED_EXPERTS)
            assert design.file_checksum(path) == checksum, (
                f"{name} read another {ref} than the one in the run"
            )
        assert all((tiny_run / name / f).is_file() for f in record["outputs"] + record["datasets"]), name
        if name != "report":
            policy, header = networks.load_policy(
                tiny_run / name / "policy.npz"
            )  # schema and checksum checked
            assert np.isfinite(np.asarray(policy.log_std)).all() and header.get("checksum")
            hidden[name] = tuple(policy.hidden)
    assert {n: hidden[n] for n in ("A", "B", "D", "D_sparse", "E")} == {
        "A": (16, 16),
        "B": (16, 16),
        "D": (64, 64),
        "D_sparse": (64, 64),
        "E": (64, 64),
    }
    assert (
        hidden["B_finetune"] == networks.load_policy(SHIPPED_EXPERTS["in_place"])[0].hidden
    )  # the expert's size
    # what a stage learned from is the policy it names: B's tuples are B_rl's actions, F's guide E's
    run = pipeline.Pipeline("cpu-smoke", tiny_run, SHIPPED_EXPERTS, log=lambda m: None)
    for stage, tuples, source in (
        ("B", "dataset.npz", "B_rl"),
        ("D", "dataset.npz", "C"),
        ("F", "guide.npz", "E"),
    ):
        data = dass.load_dataset(tiny_run / stage / tuples)
        np.testing.assert_allclose(
            data.action,
            np.asarray(run.padded(source).mean_action(jp.asarray(data.obs))),
            atol=1e-5,
            err_msg=f"{stage} did not learn from {source}",
        )
    # a guided stage's guide is as large as its run's programs were compiled ahead for
    guided = [n for n, r in records.items() if "guide.npz" in r["datasets"]]
    assert "B_rl" in guided and "F" in guided
    for name in guided:
        guide = dass.load_dataset(tiny_run / name / "guide.npz")
        assert run.guide_size(stages.STAGE[name]) == (len(guide), len(design.guide_speeds(guide))), name
    # the B_rl stage's config: the preset fields a guided iteration reads, its input, its iteration
    it_b = design.Iteration(reward=stages.STABLE, speed_range=(0.0, 0.0), min_reward=0.3)
    reads = ("collection", "pad_hidden", "guide_per_speed", "guide_total", "ppo", "iterations")
    expected = {
        "preset": {k: smoke[k] for k in (*reads, "portable_checkpoints")},
        "inputs": run.checksums(["expert:in_place"]),
        "stage": {"iteration": it_b.spec(), "guide_speeds": [0.0], "seed": 2},
    }
    assert design._jsonable(expected) == records["B_rl"]["config"]
    # each policy is measured at the speeds it was trained on, an expert at those it guides
    full = tuple(run.grid)
    assert run.speeds_of("expert:in_place") == run.speeds_of("B") == (0.0,)
    assert run.speeds_of("expert:backward") == run.speeds_of("C_back") == tuple(s for s in full if s < 0)
    assert run.speeds_of("expert:forward") == tuple(s for s in full if 0 < s <= stages.FAST_ABOVE)
    assert run.speeds_of("expert:fast") == run.speeds_of("C_fast") and tuple(run.speeds_of("D")) == full
    # the report read every policy's measures, kept under measures/ by policy file and settings
    expected = {
        run.measures.path(kind, r).name
        for r in stages.REPORT_POLICIES
        for kind in stages.measures_of(r)
        if kind != "states"
    }
    assert {f.name for f in (tiny_run / report.MEASURES).glob("*.json")} == expected
    assert (tiny_run / "report" / "summary.md").read_text().startswith("# Design process A to F (cpu-smoke)")


def _assert_every_stage_is_done(monkeypatch, preset: str, out: Path) -> None:
    """The run in OUT, run again at PRESET, skips every stage: the time budget is spent at once, so
    a stage that would rerun stops the test instead, and nothing is simulated or fitted."""
    for module, name in NO_SIMULATION:
        monkeypatch.setattr(module, name, _no_simulation)
    summary = pipeline.Pipeline(preset, out, SHIPPED_EXPERTS, log=lambda m: None, time_budget_s=1e-9).run()
    assert list(summary["stages"]) == list(stages.STAGE_NAMES)
    assert all(s["skipped"] for s in summary["stages"].values())


def test_tiny_run_copied_without_datasets_resumes_as_done(tiny_run, tmp_path, monkeypatch):
    """Copied as a run is shipped (no datasets, logs, checkpoints or state sets), the run is
    complete: the same command skips every stage (the time budget is spent at once, so a stage
    that would rerun stops the test instead, and nothing is simulated or fitted)."""
    out = _shipped_copy(tiny_run, tmp_path / "copy")
    _assert_every_stage_is_done(monkeypatch, "cpu-smoke", out)
    # --stop-after ends a sitting at a stage boundary, finished or found finished, whatever its budget.
    run = pipeline.Pipeline("cpu-smoke", out, SHIPPED_EXPERTS, log=lambda m: None, stop_after="D_sparse")
    with pytest.raises(pipeline.StoppedAfter, match="after stage D_sparse"):
        run.run()
    assert list(run.records) == list(stages.STAGE_NAMES[: stages.STAGE_NAMES.index("D_sparse") + 1])
    with pytest.raises(ValueError, match="'Dsparse'"):
        pipeline.Pipeline("cpu-smoke", out, SHIPPED_EXPERTS, stop_after="Dsparse")
    # A changed policy file reruns what reads it, not what it came from: E replaced by D's policy.
    shutil.copy(out / "D" / "policy.npz", out / "E" / "policy.npz")
    changed = pipeline.Pipeline("cpu-smoke", out, SHIPPED_EXPERTS, log=lambda m: None, time_budget_s=1e-9)
    with pytest.raises(pipeline.SittingOver, match="before stage F"):
        changed.run()
    assert list(changed.records) == list(stages.STAGE_NAMES[: stages.STAGE_NAMES.index("F")])
    assert all(r["skipped"] for r in changed.records.values())


# ---------------------------------------------------------------------------------------------
# The stage table (dass_mjx.stages) and the configs it gives each stage

GPU_GRID = (-0.4, -0.32, -0.24, -0.16, -0.08, 0.0, 0.08, 0.16, 0.24, 0.32, 0.4, 0.48, 0.56, 0.64, 0.72, 0.8,
            0.88, 0.96, 1.04, 1.12, 1.2)  # fmt: skip
PPO_STAGES = {"B_rl", "B_finetune", "C_mid", "C_back", "C_fast", "E_rl", "F"}


def test_the_table_gives_the_run_order_the_report_its_measures_and_each_policys_speeds():
    names = tuple("A B_rl B B_finetune C_mid C_back C_fast C D D_sparse E_rl E F".split())
    assert stages.STAGE_NAMES == (*names, "report") and stages.POLICY_STAGES == names
    assert {s.name: s.seed for s in stages.STAGES} == {**dict(zip(names, range(1, 14))), "report": None}
    assert {s.name: sorted(s.inputs) for s in stages.STAGES} == {
        k: sorted(v) for k, v in EXPECTED_INPUTS.items()
    }
    assert stages.REPORT_POLICIES == ("expert:in_place", *names)
    assert {kind: stages.measured_refs(kind) for kind in ("stepping", "tracking", "apex", "states")} == {
        "stepping": ("expert:in_place", "B_rl", "B", "B_finetune"),
        "tracking": ("C", "D", "D_sparse"),
        "apex": ("E", "F"),
        "states": ("expert:in_place", "B", "D", "E"),
    }
    assert stages.measured_refs("robustness") == stages.REPORT_POLICIES
    # each policy is measured at the speeds it serves, an expert at those of the grid it guides (gpu grid)
    gpu = PRESETS["gpu"]
    back, mid, fast = GPU_GRID[:5], GPU_GRID[5:16], GPU_GRID[16:]
    expected = {
        "expert:in_place": (0.0,),
        "expert:backward": back,
        "expert:forward": mid[1:],
        "expert:fast": fast,
        **dict.fromkeys(("A", "B_rl", "B", "B_finetune"), (0.0,)),
        "C_mid": mid,
        "C_back": back,
        "C_fast": fast,
        **dict.fromkeys(("C", "D", "D_sparse", "E_rl", "E", "F"), GPU_GRID),
    }
    assert {ref: stages.speeds_of(ref, gpu) for ref in expected} == expected
    collected = {name: expected[name] for name in names} | {"D_sparse": (-0.4, 0.0, 0.4, 0.8, 1.2)}
    assert {s.name: stages.collect_speeds(s, gpu) for s in stages.STAGES if s.kind != "report"} == collected
    # where a stage reads several policies, each labels the speeds it serves
    c_mid = [stages.source_at(stages.STAGE["C_mid"], s, gpu) for s in mid]
    assert c_mid == ["expert:in_place", *10 * ["expert:forward"]]
    c = [stages.source_at(stages.STAGE["C"], s, gpu) for s in GPU_GRID]
    assert c == [*5 * ["C_back"], *11 * ["C_mid"], *5 * ["C_fast"]]


def _changed_stages(monkeypatch, **change) -> set[str]:
    """The stages whose own config (their inputs' checksums aside) differs under the cpu-smoke
    preset with CHANGE."""
    monkeypatch.setitem(PRESETS, "changed", dataclasses.replace(SMOKE, **change))
    config = lambda s, preset: design._jsonable(stages.config(s, preset, {}))  # noqa: E731
    return {s.name for s in stages.STAGES if config(s, "changed") != config(s, "cpu-smoke")}


def test_a_stage_config_holds_the_preset_fields_its_stage_reads_and_no_others(monkeypatch):
    compressions = {"A", "B", "D", "D_sparse", "E"}
    assert _changed_stages(monkeypatch, eval_episodes=3) == {"report"}
    assert _changed_stages(monkeypatch, eval_steps=30) == {"report"}
    assert _changed_stages(monkeypatch, ppo=dataclasses.replace(SMOKE.ppo, actor_lr=1e-3)) == PPO_STAGES
    assert _changed_stages(monkeypatch, compress_per_speed=50) == compressions
    assert _changed_stages(monkeypatch, guide_total=80) == PPO_STAGES - {"B_finetune"}
    assert _changed_stages(monkeypatch, sparse_step=0.4) == {"D_sparse"}
    on_the_grid = set("C_mid C_back C_fast C D E_rl E F report".split())
    assert _changed_stages(monkeypatch, grid_step=0.2) == on_the_grid
    assert _changed_stages(monkeypatch, pad_hidden=(128, 128)) == set(stages.STAGE_NAMES) - {"B_finetune"}
    # every preset field is read by some stage, so none can change without rerunning what it changes
    every = {f.name for f in dataclasses.fields(SMOKE)}
    assert set().union(*stages.READS.values()) | {"sparse_step"} == every


def test_a_preset_field_reruns_the_stages_that_read_it_and_no_others(tiny_run, tmp_path, monkeypatch):
    """The tiny run at its preset with more evaluation episodes: every training stage is current and
    the report would run again; with another PPO learning rate the first PPO stage would (and so,
    through its new policy file, the stages that read it), while A is current."""
    out = _shipped_copy(tiny_run, tmp_path / "copy")
    for module, name in NO_SIMULATION:
        monkeypatch.setattr(module, name, _no_simulation)
    for change, first in (
        (dict(eval_episodes=3), "report"),
        (dict(ppo=dataclasses.replace(SMOKE.ppo, actor_lr=1e-3)), "B_rl"),
    ):
        monkeypatch.setitem(PRESETS, "changed", dataclasses.replace(SMOKE, **change))
        run = pipeline.Pipeline("changed", out, SHIPPED_EXPERTS, log=lambda m: None, time_budget_s=1e-9)
        with pytest.raises(pipeline.SittingOver, match=f"before stage {first}$"):
            run.run()
        assert list(run.records) == list(stages.STAGE_NAMES[: stages.STAGE_NAMES.index(first)])
        assert all(r["skipped"] for r in run.records.values())


def _old_form(config: dict, name: str) -> dict:
    """A config as the pipeline recorded it before per-stage configs: the whole cpu-smoke preset,
    no seed, and B_rl without its guide speeds."""
    spec = {k: v for k, v in config["stage"].items() if k != "seed" and (name, k) != ("B_rl", "guide_speeds")}
    return {**config, "preset": design._jsonable(dataclasses.asdict(SMOKE)), "stage": spec}


def test_a_run_recorded_with_the_whole_preset_is_upgraded_and_stays_done(tiny_run, tmp_path, monkeypatch):
    out = _shipped_copy(tiny_run, tmp_path / "old")
    for path in out.glob(f"*/{design.STAGE_FILE}"):
        record = design.read_record(path)
        path.write_text(json.dumps({**record, "config": _old_form(record["config"], path.parent.name)}))
    for module, name in NO_SIMULATION:
        monkeypatch.setattr(module, name, _no_simulation)
    summary = pipeline.Pipeline(
        "cpu-smoke", out, SHIPPED_EXPERTS, log=lambda m: None, time_budget_s=1e-9
    ).run()
    assert all(s["skipped"] for s in summary["stages"].values())
    for name in stages.STAGE_NAMES:  # rewritten as the run wrote them, every other field kept
        assert design.read_record(out / name / design.STAGE_FILE) == design.read_record(
            tiny_run / name / design.STAGE_FILE
        )
    # a pending stage's config too (its sitting resumes), and a config of today's form is left alone
    pending = tmp_path / "pending" / "F"
    pending.mkdir(parents=True)
    today = design.read_record(tiny_run / "F" / design.STAGE_FILE)["config"]
    (pending / design.PENDING_FILE).write_text(json.dumps(_old_form(today, "F")))
    stages.upgrade_records(pending, stages.STAGE["F"], "cpu-smoke", log=lambda m: None)
    assert design.read_record(pending / design.PENDING_FILE) == today
    assert stages.upgraded(today, stages.STAGE["F"], "cpu-smoke") is None


def _laid_over(out: Path, *runs: str) -> Path:
    """The shipped runs docs/RUN copied into OUT in order, each over the ones before (as their
    commands run)."""
    for run in runs:
        shutil.copytree(REPO / "docs" / run, out, dirs_exist_ok=True)
    return out


def _stages_in(run: str) -> set[str]:
    return {d.name for d in (REPO / "docs" / run).iterdir() if (d / design.STAGE_FILE).is_file()}


def test_the_shipped_gpu_run_is_finished_at_the_gpu_preset(tmp_path, monkeypatch):
    """docs/pipeline-gpu, run again at its preset, skips every stage (nothing simulated or fitted)."""
    out = _laid_over(tmp_path / "gpu", "pipeline-gpu")
    _assert_every_stage_is_done(monkeypatch, "gpu", out)


def test_the_shipped_relabel_run_is_finished_at_its_variant(tmp_path, monkeypatch):
    """docs/pipeline-gpu-relabel holds the stages gpu-relabel changed and its report; laid over
    docs/pipeline-gpu, as its command runs, every stage is up to date at the variant's configs."""
    out = _laid_over(tmp_path / "relabel", "pipeline-gpu", "pipeline-gpu-relabel")
    _assert_every_stage_is_done(monkeypatch, "gpu-relabel", out)
    unchanged = {"A", "B_finetune"}
    assert _stages_in("pipeline-gpu-relabel") == set(stages.STAGE_NAMES) - unchanged


def test_the_shipped_three_round_run_is_finished_at_its_variant(tmp_path, monkeypatch):
    """docs/pipeline-gpu-relabel-b3 holds B_rl (three rounds), B and the report; laid over the gpu
    and gpu-relabel runs, as its command runs, every stage is up to date at gpu-relabel-b3."""
    out = _laid_over(tmp_path / "b3", "pipeline-gpu", "pipeline-gpu-relabel", "pipeline-gpu-relabel-b3")
    _assert_every_stage_is_done(monkeypatch, "gpu-relabel-b3", out)
    assert _stages_in("pipeline-gpu-relabel-b3") == {"B_rl", "B", "report"}
    record = design.read_record(out / "B_rl" / design.STAGE_FILE)
    assert record["config"]["stage"]["iteration"]["relabelling"]["rounds"] == 3


def _run_in_progress(tiny_run, tmp_path) -> Path:
    """A run with B_rl finished (the tiny run's) and C_mid pending."""
    shutil.copytree(tiny_run / "B_rl", tmp_path / "run" / "B_rl")
    (tmp_path / "run" / "C_mid").mkdir()
    (tmp_path / "run" / "C_mid" / design.PENDING_FILE).write_text("{}")
    return tmp_path / "run"


def test_stage_report_refuses_unfinished_stages_unknown_experts_missing_files_and_no_episodes(
    tiny_run, tmp_path
):
    from experiments import stage_report

    args = stage_report.Args(
        out=_run_in_progress(tiny_run, tmp_path),
        preset="cpu-smoke",
        stages=("B_rl", "C_mid", "expert:sideways", "B_rl=no/such/policy.npz"),
    )
    with pytest.raises(SystemExit, match=r"\['C_mid', 'expert:sideways', 'B_rl=no/such/policy.npz'\]"):
        stage_report.main(args)
    with pytest.raises(SystemExit, match="--episodes"):
        stage_report.main(dataclasses.replace(args, stages=("B_rl",), episodes=0))
    # a name that is no stage would say nothing of the speeds to measure at
    policy = args.out / "B_rl" / "policy.npz"
    with pytest.raises(SystemExit, match=r"expert:NAME: \['B_rl_r1=.*policy.npz'\]"):
        stage_report.main(dataclasses.replace(args, stages=("B_rl", f"B_rl_r1={policy}")))
    with pytest.raises(ValueError, match="'B_rl_r1' is neither a stage"):
        pipeline.Pipeline("cpu-smoke", args.out, SHIPPED_EXPERTS).speeds_of("B_rl_r1")


def test_stage_report_measures_a_policy_file_as_the_named_stage(tiny_run, monkeypatch):
    """B_rl=PATH measures the file at B_rl's speeds; plain B_rl the run's own policy (the measures
    themselves are stubbed: only which policy, speeds and batch reach them is under test)."""
    from experiments import stage_report

    seen = []
    monkeypatch.setattr(
        design,
        "episodes_at",
        lambda probe, policy, speeds, batch, steps: seen.append((policy, np.asarray(speeds), batch, steps)),
    )
    monkeypatch.setattr(design, "gait_measures", lambda episodes: {})
    monkeypatch.setattr(
        design,
        "robustness_row",
        lambda probe, policy, episodes, steps, speeds: {"speeds": list(speeds), "episodes": episodes},
    )
    other = tiny_run / "F" / "policy.npz"  # another policy of the same size
    result = stage_report.main(
        stage_report.Args(out=tiny_run, preset="cpu-smoke", stages=("B_rl", f"B_rl={other}"), episodes=2)
    )
    assert list(result["stages"]) == ["B_rl", f"B_rl={other}"]
    assert all(r["robustness"] == {"speeds": [0.0], "episodes": 2} for r in result["stages"].values())
    pad = PRESETS["cpu-smoke"].pad_hidden
    for (policy, speeds, batch, steps), path in zip(seen, (tiny_run / "B_rl" / "policy.npz", other)):
        expected = networks.pad_policy(networks.load_policy(path)[0], pad)
        for got, want in zip(jax.tree.leaves(policy), jax.tree.leaves(expected)):
            np.testing.assert_array_equal(got, want)
        assert (
            (batch, steps) == (8, PRESETS["cpu-smoke"].eval_steps)
            and np.all(speeds == 0.0)
            and speeds.shape == (8,)
        )
    first, second = (jax.tree.leaves(p[0].actor) for p in seen)
    assert not all(
        np.array_equal(a, b) for a, b in zip(first, second)
    )  # two different policies were measured


def test_training_log_of_a_resumed_stage_reads_as_one_run(tmp_path):
    """A log spanning two sittings: the second's clock restarts, and iterations in which no episode
    ended log length 0. plot_training lays the sittings end to end and leaves those gaps."""
    from experiments import plot_training

    rows = [
        {
            "iteration": k,
            "env_steps": 1000 * k,
            "wall_s": 2.0 * (k if k <= 30 else k - 30),
            "reward": 0.5,
            "episode_length": 0.0 if k in (12, 45) else 20.0 + k,
            "dass_loss": 0.1,
            "tracking": 0.8,
        }
        for k in range(1, 51)
    ]
    path = tmp_path / "B_rl" / "metrics.jsonl"
    path.parent.mkdir()
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    log = plot_training.read_log(path)
    assert (
        plot_training.label_of(path) == "B_rl"
        and plot_training.label_of(Path("forward-metrics.jsonl")) == "forward"
    )
    assert rows[30]["wall_s"] < rows[29]["wall_s"]  # the second sitting's clock restarted
    assert all(b > a for a, b in zip(log["wall_s"], log["wall_s"][1:]))
    assert log["wall_s"][30] == pytest.approx(rows[29]["wall_s"] + rows[30]["wall_s"])
    none_ended = [i for i, r in enumerate(rows) if r["episode_length"] == 0]
    assert none_ended == [11, 44] and all(np.isnan(log["episode_length"][i]) for i in none_ended)
    assert log["episode_length"][0] == pytest.approx(rows[0]["episode_length"])
    assert plot_training.main(plot_training.Args(logs=(path,), out=tmp_path / "curves.png")).is_file()


@pytest.mark.parametrize(
    "argv, named",
    [
        (["--num-envs", "0"], "num.envs"),
        (["--preset", "tpu"], "--preset"),
        (["--reward", "height:x"], "--reward"),
    ],
)
def test_iterate_names_a_bad_argument_before_compiling(tmp_path, argv, named):
    import tyro

    from experiments import iterate

    args = tyro.cli(
        iterate.Args,
        args=[
            "--previous",
            str(REPO / pipeline.EXPERTS["in_place"]),
            "--out",
            str(tmp_path / "it"),
            "--preset",
            "cpu",
            *argv,
        ],
    )
    with pytest.raises((ppo.ConfigError, SystemExit), match=named):
        iterate.main(args)
    assert not (tmp_path / "it").exists()  # nothing collected or trained


def test_a_guided_iteration_compiles_its_run_ahead_of_the_guide_unless_asked_not_to(tmp_path, monkeypatch):
    """Pipeline.iterate starts the PPO run's programs (design.compile_ahead) before the guide's
    collection, for the guide's size; compile_ahead=False (benchmarks.design_iteration's baseline)
    leaves them to the run, and neither compiles ahead for a guide already collected."""
    ahead, order = [], []
    monkeypatch.setattr(
        design, "compile_ahead", lambda it, base, tuples, speeds: ahead.append((tuples, speeds))
    )

    class Collected(Exception):
        pass

    def collect(stage_dir, make_guide):
        order.append(len(ahead))
        raise Collected

    it = design.Iteration(reward=stages.STABLE, speed_range=(0.0, 0.0), min_reward=0.3)
    for compile_ahead, guide_there in ((True, False), (False, False), (True, True)):
        stage_dir = tmp_path / f"{compile_ahead}-{guide_there}"
        stage_dir.mkdir()
        if guide_there:
            (stage_dir / pipeline.GUIDE_FILE).write_bytes(b"")
        run = pipeline.Pipeline(
            "cpu-smoke", tmp_path, SHIPPED_EXPERTS, log=lambda m: None, compile_ahead=compile_ahead
        )
        monkeypatch.setattr(run, "stage_guide", collect)
        with pytest.raises(Collected):
            run.iterate(stage_dir, it, lambda: None, None, seed=0, guide_size=(96, 1))
    assert ahead == [(96, 1)] and order == [1, 1, 1]  # once, and before the collection


def test_iterate_relabels_in_its_run_with_the_previous_policys_labels(tmp_path):
    """--relabel-rounds 1: halfway through, the learner's states labelled by --previous join the
    guide, recorded with their round; the run ends with the grown guide."""
    from experiments import iterate

    previous = REPO / pipeline.EXPERTS["in_place"]
    args = iterate.Args(
        previous=previous,
        out=tmp_path / "it",
        preset="cpu-smoke",
        iterations=2,
        num_envs=16,
        tuples_per_speed=30,
        relabel_rounds=1,
        relabel_tuples=20,
        seed=3,
    )
    summary = iterate.main(args)
    assert summary["dass_tuples"] == 30 and summary["final"]["iteration"] == 2
    round_1 = dass.load_dataset(tmp_path / "it" / "run" / "relabel" / "round-1.npz")
    assert len(round_1) == 20
    expert = networks.load_policy(previous)[0]
    np.testing.assert_allclose(
        round_1.action, np.asarray(expert.mean_action(jp.asarray(round_1.obs))), atol=1e-5
    )
    assert all(src["round"] == 1 and src["labels_of"] == str(previous) for src in round_1.sources)


def test_main_job_answers_help_and_refuses_arguments_before_running(capsys):
    from experiments import main as main_job

    with pytest.raises(SystemExit) as done:
        main_job.main(["--help"])
    assert done.value.code == 0 and "embedded default" in capsys.readouterr().out
    with pytest.raises(SystemExit) as refused:
        main_job.main(["--preset", "gpu"])
    assert refused.value.code == 2 and "--preset" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# How far a policy strays from a guide set (experiments.guide_gap)


def test_nearest_distance_agrees_with_brute_force_in_chunks():
    rng = np.random.default_rng(0)
    states, to = rng.normal(size=(50, 7)), rng.normal(size=(30, 7))
    brute = np.sqrt(((states[:, None] - to[None]) ** 2).sum(-1)).min(axis=1)
    np.testing.assert_allclose(design.nearest_distance(states, to, chunk=8), brute, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(design.nearest_distance(to, to), 0.0, atol=1e-6)  # every state is in the set
    np.testing.assert_allclose(design.nearest_distance(np.zeros((1, 2)), np.array([[3.0, 4.0]])), [5.0])


def test_guide_gap_of_the_guiding_expert_is_zero_and_of_another_policy_not(tiny_run, tmp_path):
    """The expert's own row is the reference: its actions are the guide's, on the guide's states and
    on its own. A (16, 16) student of it (the tiny run's A) walks near the guide yet differs;
    relabelled, its own states carry the expert's actions, so the expert's gap on them is 0."""
    from experiments import guide_gap

    run = pipeline.Pipeline("cpu-smoke", tmp_path, SHIPPED_EXPERTS, log=lambda m: None)
    expert = run.padded("expert:in_place")
    guide = run.collect(lambda s: "expert:in_place", (0.0,), SMOKE.guide_per_speed, seed=2)
    own = guide_gap.gap(guide, expert, expert, guide_gap.walk(run, expert, seed=100))
    assert own["guide_loss"] < 1e-10 and own["own_gap"] < 1e-10 and own["own_tuples"] == SMOKE.guide_per_speed
    assert 0 < own["distance_median"] <= own["distance_p90"]  # noise-free states near the noisy guide's
    compressed = networks.pad_policy(networks.load_policy(tiny_run / "A" / "policy.npz")[0], SMOKE.pad_hidden)
    walked = guide_gap.walk(run, compressed, seed=100)
    other = guide_gap.gap(guide, expert, compressed, walked)
    assert other["guide_loss"] > 1e-4 and other["own_gap"] > 1e-4
    labelled = guide_gap.relabelled(walked, expert, "A")
    np.testing.assert_array_equal(labelled.obs, walked.obs)
    assert guide_gap.gap(guide, expert, expert, labelled)["own_gap"] < 1e-10
    assert labelled.sources[0]["states_of"] == "A"
    assert np.mean(np.sum((labelled.action - walked.action) ** 2, axis=-1)) > 1e-4
    # The loss both columns use: each of the 10 motors 1 off gives 10.
    assert supervised.policy_loss(expert, labelled.obs, labelled.action + 1.0) == pytest.approx(
        10.0, rel=1e-5
    )


def test_guide_gap_names_a_bad_argument_before_collecting(tiny_run, tmp_path):
    from experiments import guide_gap

    args = guide_gap.Args(out=_run_in_progress(tiny_run, tmp_path), preset="cpu-smoke", stages=("B_rl",))
    with pytest.raises(SystemExit, match="no/such/guide.npz"):
        guide_gap.main(dataclasses.replace(args, guide=Path("no/such/guide.npz")))
    with pytest.raises(SystemExit, match="one policy"):
        guide_gap.main(dataclasses.replace(args, stages=("B_rl", "B"), relabel_out=tmp_path / "g.npz"))
    with pytest.raises(SystemExit, match="C_mid"):  # pending, not finished
        guide_gap.main(dataclasses.replace(args, stages=("C_mid",)))


def test_relabel_variant_changes_only_its_stages(tiny_run, tmp_path, monkeypatch):
    """gpu-relabel is the gpu preset with relabelling rounds in the expert-guided iterations and a
    falling guide weight in F. The same changes on the tiny run's preset, pointed at a copy of that
    run: the stages whose own config changes are exactly the variant's, a stage it leaves alone (A)
    is current, and the first one it changes (B_rl) would run again."""
    iterations = [s for s in stages.STAGES if s.iteration is not None]
    assert all(stages.iteration_of(s, "gpu") == s.iteration for s in iterations)
    it = stages.STAGE["B_rl"].iteration
    beyond_paper = {"relabelling", "dass_weight_final", "solver_iterations"}
    assert set(it.spec()) == {f.name for f in dataclasses.fields(it)} - beyond_paper
    variant = {s.name: stages.iteration_of(s, "gpu-relabel") for s in iterations}
    assert variant["B_rl"].relabelling.rounds == 1 and variant["E_rl"] == stages.STAGE["E_rl"].iteration
    assert variant["F"].dass_weight_final == 1.0
    assert "relabelling" in variant["C_mid"].spec()
    assert PRESETS["gpu-relabel"] == PRESETS["gpu"]
    base, changes = VARIANTS["gpu-relabel"]
    assert base == "gpu" and set(changes) == {"B_rl", "C_mid", "C_back", "C_fast", "F"}
    monkeypatch.setitem(VARIANTS, "smoke-relabel", ("cpu-smoke", changes))
    monkeypatch.setitem(PRESETS, "smoke-relabel", PRESETS["cpu-smoke"])
    out = _shipped_copy(tiny_run, tmp_path / "variant")
    # Which stages' own configs differ from the run's records (each stage found done, so that the
    # files, and with them every input checksum, stay the run's): the variant's, in what it changes.
    differ = {}

    def compare(root, name, config, fn, log=print, rerun_changed=False):
        record = design.read_record(Path(root) / name / design.STAGE_FILE)
        if design._jsonable(config) != record["config"]:
            differ[name] = design.config_diff(record["config"], design._jsonable(config))
        return {**record, "skipped": True}

    with monkeypatch.context() as m:
        m.setattr(design, "run_stage", compare)
        pipeline.Pipeline("smoke-relabel", out, SHIPPED_EXPERTS, log=lambda m: None).run()
    assert differ == {
        "B_rl": ["stage.iteration.relabelling"],
        "C_mid": ["stage.iteration.relabelling"],
        "C_back": ["stage.iteration.relabelling"],
        "C_fast": ["stage.iteration.relabelling"],
        "F": ["stage.iteration.dass_weight_final"],
    }
    for module, name in NO_SIMULATION:
        monkeypatch.setattr(module, name, _no_simulation)
    variant = pipeline.Pipeline("smoke-relabel", out, SHIPPED_EXPERTS, log=lambda m: None, time_budget_s=1e-9)
    with pytest.raises(pipeline.SittingOver, match="before stage B_rl"):
        variant.run()
    assert list(variant.records) == ["A"] and variant.records["A"]["skipped"]


def test_relabel_b3_variant_differs_from_gpu_relabel_in_b_rls_rounds_only():
    """gpu-relabel-b3, pointed at a copy of the gpu-relabel run, reruns B_rl (and B, its only
    dependent) with three rounds; every other stage keeps gpu-relabel's config."""
    for s in stages.STAGES:
        if s.iteration is None:
            continue
        b3, one = stages.iteration_of(s, "gpu-relabel-b3"), stages.iteration_of(s, "gpu-relabel")
        assert (b3 == one) is (s.name != "B_rl"), s.name
    b3 = stages.iteration_of(stages.STAGE["B_rl"], "gpu-relabel-b3")
    assert b3.relabelling.rounds == 3 and b3.relabelling.tuples_per_speed == 3000
    assert dataclasses.replace(
        b3, relabelling=stages.iteration_of(stages.STAGE["B_rl"], "gpu-relabel").relabelling
    ) == (stages.iteration_of(stages.STAGE["B_rl"], "gpu-relabel"))
    assert [s.name for s in stages.STAGES if "B_rl" in s.inputs] == ["B", "report"]
    assert PRESETS["gpu-relabel-b3"] == PRESETS["gpu"]


def test_newton2_variant_changes_the_training_physics_only():
    """gpu-newton2 gives every PPO stage (and only those) Newton 2 in its training env; the stage's
    spec records it, and the guide's collections and evaluations keep the model's physics."""
    ppo_stages = {s.name for s in stages.STAGES if s.iteration is not None}
    assert set(GUIDED_AND_FINE_TUNED) == ppo_stages
    base, changes = VARIANTS["gpu-newton2"]
    assert base == "gpu" and set(changes) == ppo_stages
    for name in ppo_stages:
        it = stages.iteration_of(stages.STAGE[name], "gpu-newton2")
        assert it.env_config().solver_iterations == 2 and it.spec()["solver_iterations"] == 2
        assert stages.STAGE[name].iteration.env_config().solver_iterations is None
    assert "solver_iterations" not in stages.STAGE["B_rl"].iteration.spec()
