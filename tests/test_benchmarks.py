"""Smoke run of the benchmark suite (`python -m benchmarks --quick`) into a temporary directory:
every benchmark still runs and writes real numbers; committed results are never touched.

Cold, it compiles four MJX programs (raw physics, env step, training iteration, DASS collection),
which is minutes on a 2-core CPU (15 min at load 10); the persistent compilation cache of
conftest.py makes reruns much faster (139 s warm at load 7; tracing and lowering remain).
"""

import json
from pathlib import Path

import pytest

from benchmarks import __main__ as suite
from benchmarks import common


def _load(results_dir, name):
    paths = list(results_dir.glob(f"{name}-*.json"))
    assert len(paths) == 1, f"{name}: {paths}"
    return json.loads(paths[0].read_text())


@pytest.mark.slow
def test_quick_suite_writes_real_numbers(tmp_path, monkeypatch):
    # dass and policy-latency write under the names of committed results: those files must stay as
    # they are (others, e.g. a benchmark run beside this test, may legitimately change).
    guarded = [
        p for p in common.RESULTS_DIR.glob("*.json") if p.name.startswith(("dass-", "policy-latency-"))
    ]
    committed = {p.name: p.stat().st_mtime_ns for p in guarded}
    monkeypatch.delenv(common.RESULTS_DIR_ENV, raising=False)
    try:
        suite.main(["--quick", "--results-dir", str(tmp_path)])
    finally:
        monkeypatch.delenv(common.RESULTS_DIR_ENV, raising=False)  # main() sets it for its subprocesses

    physics = _load(tmp_path, "physics-quick")["results"]
    assert physics["mjx"][0]["steps_per_s"] > 0 and physics["native"][0]["steps_per_s"] > 0

    (env_row,) = _load(tmp_path, "env-overhead-quick")["results"]
    assert env_row["control_steps_per_s"] > 0 and env_row["raw_physics_steps_per_s"] > 0
    assert env_row["env_physics_steps_per_s"] == env_row["control_steps_per_s"] * env_row["substeps"]
    # The ratio is a timing: under load either side can run slow, so only its definition is checked.
    assert env_row["ratio"] == pytest.approx(
        env_row["env_physics_steps_per_s"] / env_row["raw_physics_steps_per_s"]
    )

    (train_row,) = _load(tmp_path, "training-quick")["results"]
    assert train_row["impl"] == "ours" and train_row["steps_per_s"] > 0 and train_row["loss_finite"]
    assert train_row["compile_s"] > 0 and train_row["host_maxrss_bytes"] > 0

    dass = _load(tmp_path, "dass")
    assert dass["collection"][0]["tuples_per_s"] > 0 and dass["compression"]["iterations"] > 0

    latency = _load(tmp_path, "policy-latency")["results"]
    assert all(r["pd_targets_mirrored_half"]["median_us"] > 0 for r in latency.values())

    summary = (tmp_path / "SUMMARY.md").read_text()
    for title in ("Physics", "Env overhead", "Training throughput", "DASS", "policy latency"):
        assert title in summary
    assert {p.name: p.stat().st_mtime_ns for p in guarded} == committed
    assert not list(common.RESULTS_DIR.glob("*-quick-*")), "a smoke run wrote into benchmarks/results"


def test_readme_performance_block_comes_from_the_gpu_results(tmp_path):
    from benchmarks import summary

    records = summary.load(common.RESULTS_DIR)

    def by_card(name):
        return {
            r["device"]["device_kind"]: r
            for p, r in records
            if r["device"]["backend"] == "gpu" and summary._base_name(r, p) == name
        }

    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{summary.README_START}\nstale\n{summary.README_END}\nrest\n")
    summary.write_readme(readme, common.RESULTS_DIR)
    text = readme.read_text()
    assert (
        text.startswith("intro\n") and text.endswith(f"{summary.README_END}\nrest\n") and "stale" not in text
    )
    lines = text.splitlines()

    def row_of(label, card):
        return next(line for line in lines if line.startswith(f"| {label}") and f", {card} |" in line)

    for card, rec in by_card("training").items():  # each card's rows have that card's benchmark cases
        cases = [r for r in rec["results"] if "expert" not in r]
        row = row_of("PPO env steps/s incl. learning, (256, 256)", card)
        assert all(
            f"{r['impl']} {r['steps_per_s'] / 1e3:.1f} k at {r['num_envs']}" in row
            for r in cases
            if r["hidden"] == [256, 256]
        )
        for r in (r for r in cases if r["hidden"] != [256, 256]):  # the width sweep: its own row
            assert f"{'x'.join(map(str, r['hidden']))} {r['steps_per_s'] / 1e3:.1f} k" in row_of(
                "PPO env steps/s incl. learning by network width", card
            )
    dass_by_card = by_card("dass")
    assert (
        len(dass_by_card) > 1 and len(by_card("training")) > 1
    )  # results from two cards: each row names its own
    for card, rec in dass_by_card.items():
        row = next(line for line in lines if line.startswith(f"| DASS tuples/s, {card} |"))
        assert all(f"at {c['envs']} envs" in row for c in rec["collection"])
    readme.write_text("no markers")
    with pytest.raises(SystemExit, match="no performance markers"):
        summary.write_readme(readme, common.RESULTS_DIR)


def test_training_append_replaces_only_rerun_cases(tmp_path, monkeypatch):
    from benchmarks import training

    monkeypatch.setenv(common.RESULTS_DIR_ENV, str(tmp_path))
    old = [
        dict(impl="brax", num_envs=8192, hidden=[256, 256], steps_per_s=1.0),
        dict(impl="ours", num_envs=4096, hidden=[256, 256], steps_per_s=2.0, expert="in_place"),
        dict(impl="ours", num_envs=4096, hidden=[256, 256], steps_per_s=3.0),
    ]
    common.result_path("training").write_text(json.dumps({"results": old}))
    new = dict(impl="ours", num_envs=4096, hidden=[256, 256], steps_per_s=4.0)
    rows = common.merged_rows("training", [new], training._key)
    # The transcribed train_expert row (it names an expert) stays; only the same benchmark case is replaced.
    assert [r["steps_per_s"] for r in rows] == [1.0, 2.0, 4.0]
    assert common.merged_rows("no-such-file", [new], training._key) == [new]  # nothing to merge with


@pytest.mark.slow
def test_env_overhead_append_keeps_other_batch_sizes(tmp_path, monkeypatch):
    from benchmarks import env_overhead

    monkeypatch.setenv(common.RESULTS_DIR_ENV, str(tmp_path))
    old = [dict(batch=4096, ratio=0.9), dict(batch=16384, ratio=0.95)]
    path = common.result_path("env-overhead-quick")
    path.write_text(json.dumps({"results": old}))
    env_overhead.main(["--quick", "--batch-sizes", "2", "--append"])
    rows = json.loads(path.read_text())["results"]
    assert [r["batch"] for r in rows] == [2, 4096, 16384] and rows[1:] == old
    assert rows[0]["control_steps_per_s"] > 0
    env_overhead.main(["--quick", "--batch-sizes", "2"])  # without --append the file holds this run only
    assert [r["batch"] for r in json.loads(path.read_text())["results"]] == [2]


def test_training_rows_get_rollout_ratio_from_the_same_gpu_only():
    from benchmarks import summary

    def dev(kind, backend="gpu"):
        return {"device_kind": kind, "backend": backend, "jax": "x", "mujoco": "y"}

    env = {
        "name": "env-overhead",
        "device": dev("H100"),
        "results": [{"batch": 4096, "control_steps_per_s": 50.0}],
    }
    cpu_env = {
        "name": "env-overhead",
        "device": dev("cpu", "cpu"),
        "results": [{"batch": 16, "control_steps_per_s": 9.0}],
    }
    train = {
        "name": "training",
        "device": dev("H100"),
        "results": [{"num_envs": 4096, "steps_per_s": 40.0}, {"num_envs": 8192, "steps_per_s": 70.0}],
    }
    other = {"name": "training", "device": dev("H200"), "results": [{"num_envs": 4096, "steps_per_s": 45.0}]}
    cpu = {
        "name": "training",
        "device": dev("cpu", "cpu"),
        "results": [{"num_envs": 16, "steps_per_s": 10.0}],
    }
    out = dict(
        (p.name, r)
        for p, r in summary.with_rollout_ratios(
            [(Path(f"{i}.json"), r) for i, r in enumerate([env, cpu_env, train, other, cpu])]
        )
    )
    assert out["2.json"]["results"][0]["rollout_ratio"] == pytest.approx(0.8)
    assert "rollout_ratio" not in out["2.json"]["results"][1]  # no env-overhead case at 8192
    assert "rollout_ratio" not in out["3.json"]["results"][0]  # another card's env-overhead is not used
    assert "rollout_ratio" not in out["4.json"]["results"][0]  # CPU runs are not divided
    assert "rollout_ratio" not in train["results"][0]  # the records read from disk are left as they are


def test_time_to_walk_figure_gives_mean_and_spread_only_over_seeds_that_met_the_goal():
    from benchmarks import summary, time_to_walk

    ev = [{"wall_s": 100.0, "mean_step_tracking_reward": 0.5, "mean_speed_error": 0.3, "fall_rate": 1.0}]
    runs = [
        {"seed": 0, "goal_met": True, "wall_s_to_goal": 480.0, "evaluations": ev},
        {"seed": 1, "goal_met": True, "wall_s_to_goal": 720.0, "evaluations": ev},
        {"seed": 2, "goal_met": False, "wall_s_to_goal": None, "evaluations": ev},
    ]
    rec = {"runs": runs, "results": time_to_walk.summarize(runs)}
    text = summary._time_to_walk_figure(rec)
    assert text.startswith("seed 0: 8.0 min, seed 1: 12.0 min, seed 2: not met")
    assert text.endswith("; median 12.0 min; mean 10.0 min, std 2.0 min over the 2 seeds that met it")
    one = runs[:1] + runs[2:]
    assert "mean" not in summary._time_to_walk_figure({"runs": one, "results": time_to_walk.summarize(one)})


def test_time_to_walk_summarizes_each_setting_apart():
    from benchmarks import summary

    ev = [{"wall_s": 100.0, "mean_step_tracking_reward": 0.9, "mean_speed_error": 0.05, "fall_rate": 0.0}]
    runs = [
        {"setting": "old", "seed": 0, "goal_met": True, "wall_s_to_goal": 600.0, "evaluations": ev},
        {"setting": "old", "seed": 1, "goal_met": True, "wall_s_to_goal": 720.0, "evaluations": ev},
        {"setting": "new", "seed": 11, "goal_met": True, "wall_s_to_goal": 240.0, "evaluations": ev},
        {"setting": "new", "seed": 12, "goal_met": True, "wall_s_to_goal": 300.0, "evaluations": ev},
    ]
    text = summary._time_to_walk_figure({"runs": runs})
    assert text == (
        "old: seed 0: 10.0 min, seed 1: 12.0 min; median 11.0 min; mean 11.0 min, std 1.0 min over the 2 "
        "seeds that met it; new: seed 11: 4.0 min, seed 12: 5.0 min; median 4.5 min; mean 4.5 min, std "
        "0.5 min over the 2 seeds that met it"
    )


def test_time_to_walk_median_counts_a_seed_that_missed_the_goal_as_never():
    from benchmarks import time_to_walk

    def runs(*walls):
        return [{"goal_met": w is not None, "wall_s_to_goal": w} for w in walls]

    assert time_to_walk.summarize(runs(200.0, 250.0, 300.0))["median_s"] == 250.0
    assert time_to_walk.summarize(runs(200.0, 250.0, None))["median_s"] == 250.0  # the miss is the longest
    assert time_to_walk.summarize(runs(360.0, 364.0, None, None))["median_s"] is None  # half missed
    assert time_to_walk.summarize(runs(None, None)) == {"seeds": 2, "seeds_meeting_goal": 0}


@pytest.mark.parametrize(
    "bad, named",
    [
        (dict(batch_sizes=()), "--batch-sizes"),
        (dict(batch_sizes=(0, 4)), "--batch-sizes"),
        (dict(steps=0), "--steps"),
        (dict(speeds=()), "--speeds"),
    ],
)
def test_dass_benchmark_names_a_bad_argument_before_compiling(bad, named):
    from benchmarks import dass as dass_bench

    with pytest.raises(ValueError, match=named):
        dass_bench.main(dass_bench.Args(**bad))


def test_time_to_walk_trains_with_cheaper_physics_as_its_own_setting():
    from benchmarks import time_to_walk

    def config(*flags):
        return time_to_walk.training_config(time_to_walk.parse_args(["--seeds", "21", *flags]), 21)

    default, paper = config(), config("--preset", "paper")
    cheap = config("--preset", "paper", "--solver-iterations", "2", "--sim-dt", "0.0025")
    assert default.env.solver_iterations == 2 and default.env.sim_dt is None  # the gpu preset's physics
    assert paper.env.solver_iterations is None and paper.env.sim_dt is None  # the model file's
    assert (cheap.env.solver_iterations, cheap.env.sim_dt) == (2, 0.0025)
    assert time_to_walk.setting_of(cheap) == time_to_walk.setting_of(paper) + ", Newton 2, dt 0.0025"
    assert time_to_walk.setting_of(default).endswith("reward tracking 1, Newton 2")
    with pytest.raises(SystemExit):
        time_to_walk.parse_args(["--solver-iterations", "0"])


def test_time_to_walk_trains_another_batch_shape_as_its_own_setting():
    """The PPO settings that change the programs' shapes are flags; a row's label names those
    that differ from the preset's, and a batch the minibatches do not divide is refused."""
    from benchmarks import time_to_walk
    from dass_mjx.presets.experts import preset_config

    def config(*flags):
        return time_to_walk.training_config(time_to_walk.parse_args(["--seeds", "24", *flags]), 24)

    preset = preset_config("forward", "gpu").ppo
    default = config()
    other = config(
        "--num-envs", "4096", "--num-minibatches", "8", "--update-epochs", "2", "--unroll-length", "40"
    )
    assert (
        other.ppo.num_envs,
        other.ppo.num_minibatches,
        other.ppo.update_epochs,
        other.ppo.unroll_length,
    ) == (
        4096,
        8,
        2,
        40,
    )
    assert other.ppo.actor_lr == default.ppo.actor_lr == preset.actor_lr
    assert time_to_walk.setting_of(default, preset) == time_to_walk.setting_of(default)  # the rows so far
    assert time_to_walk.setting_of(other, preset).startswith(
        "4096 envs, minibatches 8, epochs 2, unroll 40, actor lr"
    )
    with pytest.raises(ValueError, match="minibatch"):
        config("--num-envs", "1000", "--num-minibatches", "3")
    with pytest.raises(SystemExit):
        time_to_walk.parse_args(["--update-epochs", "0"])


def test_time_to_walk_trains_a_falling_learning_rate_as_its_own_setting_and_hands_each_setting_on():
    """--actor-lr-final (over --actor-lr-decay-iterations) is a setting of its own; every setting
    given reaches a seed's process: its flags give the same training config there."""
    from benchmarks import time_to_walk

    flags = ["--actor-lr", "6e-4", "--actor-lr-final", "2e-4", "--actor-lr-decay-iterations", "150"]
    flags += [
        "--speed-weight",
        "0.25",
        "--solver-iterations",
        "4",
        "--num-envs",
        "4096",
        "--num-minibatches",
        "8",
    ]
    args = time_to_walk.parse_args(["--seeds", "24", *flags])
    cfg = time_to_walk.training_config(args, 24)
    assert (cfg.actor_lr_at(0), cfg.actor_lr_at(75), cfg.actor_lr_at(300)) == pytest.approx(
        (6e-4, 4e-4, 2e-4)
    )
    assert "actor lr 0.0006 -> 0.0002 over 150 iterations" in time_to_walk.setting_of(cfg)
    handed = [
        a for name, value in time_to_walk._given(args).items() for a in (time_to_walk._flag(name), str(value))
    ]
    assert time_to_walk.training_config(time_to_walk.parse_args(["--seeds", "24", *handed]), 24) == cfg
    with pytest.raises(SystemExit):
        time_to_walk.parse_args(["--actor-lr-decay-iterations", "100"])  # no rate to fall to


@pytest.mark.slow
def test_time_to_walk_sums_its_sittings(tmp_path, monkeypatch):
    # Two sittings of the quick run (tiny learner): the second resumes the first's checkpoint
    # and cache, and the seed's row sums their wall times and keeps both sittings' evaluations.
    from benchmarks import time_to_walk

    monkeypatch.setenv(common.RESULTS_DIR_ENV, str(tmp_path / "results"))
    out = ["--quick", "--out", str(tmp_path / "runs")]
    first = time_to_walk.main(out)["runs"][0]
    assert (
        first["sittings"] == 1
        and first["iterations"] == 2
        and [e["iteration"] for e in first["evaluations"]] == [2]
    )
    assert "empty compile cache" in first["protocol"]
    from dass_mjx import networks

    _, header = networks.load_policy(tmp_path / "runs" / "seed0" / time_to_walk.POLICY_FILE)
    assert header["metadata"]["iterations"] == 2  # the policy it ended with, for the sim-to-sim check
    with pytest.raises(SystemExit, match="no earlier sitting"):
        time_to_walk.main(out + ["--resume", "--out", str(tmp_path / "elsewhere")])
    record = time_to_walk.main(out + ["--resume", "--max-iterations", "4"])
    (second,) = record["runs"]
    assert second["sittings"] == 2 and second["iterations"] == 4 and "2 sittings" in second["protocol"]
    walls = [e["wall_s"] for e in second["evaluations"]]
    assert [e["iteration"] for e in second["evaluations"]] == [2, 4] and walls[0] == first["evaluations"][0][
        "wall_s"
    ]
    assert walls[1] > walls[0]  # the second sitting's clock starts where the first stopped
    (written,) = (tmp_path / "results").glob("time-to-walk-*.json")
    assert record["results"]["seeds"] == 1 and json.loads(written.read_text())["runs"][0]["sittings"] == 2


def test_a_quick_run_never_writes_into_the_committed_results(monkeypatch, capsys):
    """Without --results-dir a smoke run writes into a new temporary folder; pointing it at
    benchmarks/results is refused before any benchmark runs (the runners and summary are stubbed:
    only where they would write is under test)."""
    from benchmarks import summary

    seen = {}
    monkeypatch.setattr(
        suite,
        "RUNNERS",
        {
            name: (lambda quick, name=name: seen.setdefault(name, (quick, common.results_dir())))
            for name in suite.SUITE
        },
    )
    monkeypatch.setattr(summary, "write_summary", lambda results_dir: seen.setdefault("summary", results_dir))
    monkeypatch.setenv(
        common.RESULTS_DIR_ENV, str(common.RESULTS_DIR)
    )  # even a caller's setting is overridden
    suite.main(["--quick", "--only", "dass", "policy_latency"])
    quick, where = seen["dass"]
    assert quick and seen["policy_latency"] == (True, where) and seen["summary"] == where
    assert where.is_dir() and where.name.startswith("dass-mjx-bench-quick-") and where != common.RESULTS_DIR
    assert f"smoke run: results go to {where}" in capsys.readouterr().out
    where.rmdir()
    seen.clear()
    with pytest.raises(
        SystemExit, match="--results-dir .* with --quick: a smoke run would overwrite the committed"
    ):
        suite.main(["--quick", "--results-dir", str(common.RESULTS_DIR / ".." / "results")])
    assert seen == {}  # refused before any benchmark ran


def test_compile_flags_appends_xla_flags_and_gives_ratios_to_the_same_runs_default():
    from benchmarks import compile_flags, summary

    env = compile_flags.variant_env({"XLA_FLAGS": "--a=1", "X": "0"}, {"XLA_FLAGS": "--b=2", "X": "1"})
    assert env == {"XLA_FLAGS": "--a=1 --b=2", "X": "1"}
    assert compile_flags.variant_env({}, {"XLA_FLAGS": "--b=2"}) == {"XLA_FLAGS": "--b=2"}
    times = ("to_first_iteration_s", "first_iteration_s", "steady_iteration_s")
    rows = compile_flags.with_ratios(
        [
            {"variant": "default", **dict(zip(times, (100.0, 60.0, 2.0)))},
            {"variant": "autotune-0", **dict(zip(times, (80.0, 30.0, 2.2)))},
            {"variant": "effort-low", "error": "rc -6: unknown flag"},
        ]
    )
    assert rows[1]["first_iteration_vs_default"] == 0.5 and rows[1]["to_first_iteration_vs_default"] == 0.8
    assert rows[1]["steady_iteration_vs_default"] == pytest.approx(1.1)
    assert "first_iteration_vs_default" not in rows[2]  # a refused variant keeps its error only
    table = "\n".join(summary.compile_flags({"runs": [{"rows": rows}]}))
    assert "| 1 | autotune-0 |  | 80.0 (0.80x) | 30.0 (0.50x) | 2.20 (1.10x) |" in table
    assert "| 1 | effort-low | rc -6: unknown flag |" in table


@pytest.mark.slow
def test_compile_flags_quick_runs_the_default_first_and_records_a_refused_variant(tmp_path, monkeypatch):
    from benchmarks import compile_flags

    monkeypatch.setenv(common.RESULTS_DIR_ENV, str(tmp_path))
    monkeypatch.setitem(compile_flags.VARIANTS, "bogus", {"XLA_FLAGS": "--xla_no_such_flag_here=1"})
    record = compile_flags.main(["--quick", "--variants", "bogus"])
    (run,) = record["runs"]
    default, bogus = run["rows"]
    assert (
        default["variant"] == "default" and default["first_iteration_s"] > default["steady_iteration_s"] > 0
    )
    assert default["to_first_iteration_s"] >= default["first_iteration_s"]
    assert bogus["variant"] == "bogus" and "xla_no_such_flag_here" in bogus["error"]
    assert json.loads((tmp_path / "compile-flags-smoke-cpu.json").read_text())["runs"] == record["runs"]


@pytest.mark.slow  # four fresh processes, each compiling or loading its MJX programs (about 12 min in CI)
def test_design_iteration_times_a_cold_and_a_warm_guided_iteration(tmp_path, monkeypatch):
    """The cpu-smoke preset's B_rl and B, each phase a fresh process on one cache: all run the
    stages (none found done), the parts add up to the stage's time, the warm phase's PPO run
    loads what the cold one compiled, and with the programs stored (forced on here) the warm phase
    traces less than the same warm start without them."""
    from benchmarks import design_iteration
    from dass_mjx.presets.pipeline import PRESETS

    monkeypatch.setenv(common.RESULTS_DIR_ENV, str(tmp_path))
    monkeypatch.setenv("DASS_MJX_PROGRAM_STORE", "1")
    phases = ("cold", "warm", "cold-unstored", "warm-unstored")
    record = design_iteration.main(["--quick", "--phases", *phases])
    cold, warm, cold_unstored, unstored = (record["results"][p] for p in phases)
    assert cold["program_store"] and warm["program_store"]
    assert not cold_unstored["program_store"] and not unstored["program_store"]
    traced = lambda r: sum(p["trace_s"] + p["lower_s"] for p in r["programs"].values())  # noqa: E731
    assert traced(warm) < 0.5 * traced(unstored)
    assert unstored["parts"]["ppo_compile_s"] < cold_unstored["parts"]["ppo_compile_s"]
    assert record["results"]["summary"]["warm_unstored_design_iteration_s"] == unstored["design_iteration_s"]
    for r in (cold, warm, cold_unstored, unstored):
        stages, parts = r["stages"], r["parts"]
        assert not stages["B_rl"]["skipped"] and not stages["B"]["skipped"]
        assert parts["ppo_iterations"] == PRESETS["cpu-smoke"].iterations
        assert 0 < parts["ppo_s"] < stages["B_rl"]["wall_s"] and parts["guide_collection_s"] > 0
        assert parts["ppo_setup_s"] > 0 and 0 < parts["guide_set_s"] < parts["guide_collection_s"]
        assert r["programs"] and all(
            p["trace_s"] >= 0 and p["compile_s"] >= 0 for p in r["programs"].values()
        )
        assert r["design_iteration_s"] == pytest.approx(stages["B_rl"]["wall_s"] + stages["B"]["wall_s"])
        assert r["since_process_start_s"] > r["design_iteration_s"]
    assert warm["parts"]["ppo_compile_s"] < cold["parts"]["ppo_compile_s"]
    assert record["results"]["summary"]["met"] is None  # the 180 s target is the gpu preset's
    assert (tmp_path / f"design-iteration-smoke-{common.device_slug()}.json").is_file()


def test_design_iteration_refuses_a_warm_phase_without_a_filled_cache(tmp_path, capsys):
    from benchmarks import design_iteration

    for extra in ([], ["--cache", str(tmp_path)]):  # none, and an empty one
        with pytest.raises(SystemExit):
            design_iteration.main(["--quick", "--phases", "warm", *extra])
        assert "a warm phase alone needs --cache" in capsys.readouterr().err


def test_solver_settings_compares_each_run_to_its_own_model_row_and_refuses_an_unknown_setting(capsys):
    from benchmarks import solver_settings, summary

    args = solver_settings.parse_args(["--settings", "dt 3 ms (10 substeps)"])
    assert [row[0] for row in solver_settings.selected(args)] == [
        "model (newton 4, ls 8, dt 2 ms)",
        "dt 3 ms (10 substeps)",
    ]
    with pytest.raises(SystemExit):
        solver_settings.parse_args(["--settings", "dt 9 ms"])
    assert "unknown --settings ['dt 9 ms']" in capsys.readouterr().err

    def row(name, env, raw):
        return {"setting": name, "batch": 8, "control_steps_per_s": env, "raw_physics_steps_per_s": raw}

    runs = [
        {"rows": solver_settings.with_ratios([row("model", 100.0, 1000.0), row("newton 2", 150.0, 1400.0)])},
        {"rows": solver_settings.with_ratios([row("model", 80.0, 900.0), row("dt 3 ms", 120.0, 900.0)])},
    ]
    assert runs[0]["rows"][0]["control_steps_per_s_vs_model"] == 1.0
    assert runs[0]["rows"][1]["control_steps_per_s_vs_model"] == 1.5
    assert runs[1]["rows"][1]["control_steps_per_s_vs_model"] == 1.5  # to run 2's own model row, not run 1's
    assert runs[1]["rows"][1]["raw_physics_steps_per_s_vs_model"] == 1.0
    figure = summary._solver_figure({"runs": runs})
    assert figure == "model's settings 0.1 k at 8 envs; newton 2 1.50x, dt 3 ms 1.50x"


def test_solver_settings_names_the_row_the_gpu_presets_train_with(monkeypatch):
    from benchmarks import solver_settings
    from dass_mjx.presets import experts

    assert solver_settings.adopted().startswith("newton 2, ls 8: ")
    monkeypatch.setattr(experts, "GPU_PHYSICS", {"sim_dt": 0.0025})
    assert solver_settings.adopted().startswith("dt 2.5 ms (12 substeps): ")


def test_solver_fidelity_runs_an_expert_from_the_same_starts_under_each_setting(tmp_path, monkeypatch):
    from benchmarks import solver_fidelity, solver_settings, summary

    monkeypatch.setenv(common.RESULTS_DIR_ENV, str(tmp_path))
    monkeypatch.chdir(tmp_path)  # MuJoCo's warnings go to MUJOCO_LOG.TXT in the working directory
    record = solver_fidelity.main(["--quick"])
    (rows,) = record["experts"].values()
    assert [r["setting"] for r in rows] == [s[0] for s in solver_settings.SETTINGS[:2]]
    assert rows[0]["fall_rate_vs_model"] == 0.0 and rows[0]["episodes"] == 2
    assert rows[1]["newton_iterations"] == 2
    assert rows[1]["mean_speed_vs_model"] == pytest.approx(rows[1]["mean_speed"] - rows[0]["mean_speed"])
    assert _load(tmp_path, "solver-fidelity-smoke")["experts"] == json.loads(json.dumps(record["experts"]))
    table = "\n".join(summary.solver_fidelity(record))
    assert f"| in_place | {rows[1]['setting']} |" in table
