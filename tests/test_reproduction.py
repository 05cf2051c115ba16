"""The claims table (docs/reproduction.json) agrees with the committed files it cites, and its
thresholds are evaluated as written."""

import json
import shutil

import pytest

from dass_mjx import reproduction as rep


def test_the_committed_table_is_the_one_its_sources_give():
    table = json.loads((rep.ROOT / "docs/reproduction.json").read_text())
    assert rep.check_table(table) == []
    ids = [r["id"] for r in table["claims"]]
    assert len(ids) == len(set(ids)) == len(rep.CLAIMS)
    for r in table["claims"]:
        assert set(r) >= {"id", "claim", "paper", "ours", "threshold", "holds", "mechanism", "source"}
        if r["holds"] is not None:  # recomputed here from the figures and the written threshold
            assert rep.evaluate_threshold(r["threshold"], r["figures"]) is r["holds"]


def test_the_readable_page_is_generated_from_the_table():
    table = json.loads((rep.ROOT / "docs/reproduction.json").read_text())
    assert (rep.ROOT / "docs/reproduction.md").read_text() == rep.markdown(table) + "\n"


@pytest.mark.parametrize(
    "expression, holds",
    [
        ("a >= 0.9 * b", False),
        ("a >= 0.6 * b", True),
        ("a < b", True),
        ("0 < a <= b", True),
        ("a > b or abs(c) <= 1", True),
        ("not a > b and max(a, c) == a", True),
        ("min(a, b) - c > 3", False),
    ],
)
def test_thresholds_compare_named_figures(expression, holds):
    assert rep.evaluate_threshold(expression, {"a": 2.0, "b": 3.0, "c": -1.0}) is holds


@pytest.mark.parametrize(
    "expression, named",
    [
        ("a >= d", "'d'"),
        ("__import__('os')", "not allowed"),
        ("a + b", "not true or false"),
        ("a >=", "not an expression"),
        ("a.real > 1", "not allowed"),
    ],
)
def test_a_bad_threshold_is_named(expression, named):
    with pytest.raises(rep.ReproductionError, match=named):
        rep.evaluate_threshold(expression, {"a": 2.0, "b": 3.0})


def test_a_changed_source_is_caught_and_a_missing_one_is_not_measured(tmp_path):
    table = json.loads((rep.ROOT / "docs/reproduction.json").read_text())
    for name in {s for c in rep.CLAIMS for s in c.sources}:
        if (rep.ROOT / name).is_file():
            (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(rep.ROOT / name, tmp_path / name)
    assert rep.check_table(table, tmp_path) == []
    # E's accelerations as high as D's: the E claim flips and the check names it
    results = json.loads((tmp_path / rep.PIPELINE).read_text())
    results["motor_accel_rms_0ms"]["E"] = results["motor_accel_rms_0ms"]["D"]
    (tmp_path / rep.PIPELINE).write_text(json.dumps(results))
    assert [p.split(":")[0] for p in rep.check_table(table, tmp_path)] == ["E-softer"]
    assert {r["id"]: r["holds"] for r in rep.build(tmp_path)["claims"]}["E-softer"] is False
    (tmp_path / rep.DISTILL).unlink()
    row = {r["id"]: r for r in rep.build(tmp_path)["claims"]}["distill-three-experts"]
    assert row["holds"] is None and "docs/distill/results.json: missing" in row["note"]


def _knee_dataset(angle_noise: float, n: int = 560):
    """Tuples whose left knee follows a limit cycle in phase, spread by angle_noise (rad)."""
    import numpy as np

    import cassie_model as cm
    from dass_mjx import dass
    from dass_mjx import env as env_lib
    from experiments import dass_figure

    rng = np.random.default_rng(0)
    phase = np.arange(n) % 14  # first half cycle only: the left knee is read from its own slot
    obs = np.zeros((n, env_lib.OBS_SIZE), np.float32)
    knee = cm.MOTOR_NAMES.index("left-knee")
    obs[:, dass_figure.MOTOR_POS + knee] = np.sin(phase / 4) + angle_noise * rng.standard_normal(n)
    obs[:, dass_figure.MOTOR_VEL + knee] = np.cos(phase / 4)
    return dass.make_dataset(
        [{"env": {"mirror": True}}],
        obs=obs,
        action=np.zeros((n, 10)),
        speed=np.zeros(n),
        phase=phase,
        episode=np.zeros(n),
        step=np.arange(n),
        episode_fell=np.zeros(n, bool),
        source=np.zeros(n),
    )


def test_figure4_spread_measures_distance_from_the_limit_cycle():
    """Figure 4's number: the knee's spread among tuples of one phase; 0 on the cycle itself."""
    from experiments import dass_figure

    on_cycle = dass_figure.spread_around_cycle(_knee_dataset(0.0))
    around = dass_figure.spread_around_cycle(_knee_dataset(0.1))
    assert on_cycle["angle_std_rad"] < 1e-6 and on_cycle["velocity_std_rad_s"] < 1e-6
    assert abs(around["angle_std_rad"] - 0.1) < 0.02 and around["tuples"] == 560


def test_the_rows_that_try_a_target_beyond_the_paper_are_claims_of_the_table():
    ids = [c.id for c in rep.CLAIMS]
    assert len(set(ids)) == len(ids)
    tried = {t: c.id for c in rep.CLAIMS for t in c.tried}
    assert tried and set(tried) <= set(ids) and all(t != c for t, c in tried.items())
    assert all(rep.CLAIMS[ids.index(t)].mechanism != "paper" for t in tried)
    table = json.loads((rep.ROOT / "docs/reproduction.json").read_text())
    page = rep.markdown(table)
    row = {r["id"]: r for r in table["claims"]}["B-dass-steps-smoother"]
    verdict = {True: "yes", False: "**no**", None: "not measured"}
    holds = {r["id"]: r["holds"] for r in table["claims"]}
    assert (
        "- tried beyond the paper: " + ", ".join(f"{t} ({verdict[holds[t]]})" for t in row["tried"]) in page
    )
