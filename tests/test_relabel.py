"""On-policy relabelling (DAgger-style): a learner's states labelled by its guide, as DASS tuples.

One small env and the collection shape of test_dass (so the two files share one compiled rollout);
the learner and the guide are random policies of one size (different weights).
"""

import dataclasses

import jax
import jax.numpy as jp
import numpy as np
import pytest

from dass_mjx import dass, design, networks, supervised
from dass_mjx import env as E

SPEEDS = (0.2, 0.6)
ROUND = dass.CollectConfig(
    speeds=SPEEDS, tuples_per_speed=16, envs_per_speed=2, steps=12, survived_only=False, seed=5
)  # action_std None: the learner's own


def random_policy(seed, hidden, scale=0.3):
    obs = np.random.default_rng(seed).normal(size=(64, E.OBS_SIZE)).astype(np.float32)
    actor = networks.actor_net(hidden).init(jax.random.PRNGKey(seed), jp.zeros((1, E.OBS_SIZE)))
    actor = jax.tree.map(lambda w: scale * w, actor)  # small actions: the robot stays up for a few steps
    return networks.Policy(actor, networks.fitted_normalizer(obs), jp.full((10,), -2.0), tuple(hidden))


@pytest.fixture(scope="module")
def params():
    return E.make_params(E.EnvConfig(gaits=("forward",), max_steps=8))


@pytest.fixture(scope="module")
def learner():
    return random_policy(0, (16, 16))


@pytest.fixture(scope="module")
def guide():
    return random_policy(1, (16, 16), scale=1.0)  # same shapes as the learner: one compiled rollout


@pytest.fixture(scope="module")
def round_one(params, learner, guide):
    return dass.relabel(
        params,
        learner,
        guide,
        ROUND,
        round_index=1,
        states_of={"policy": "learner"},
        labels_of={"policy": "guide"},
    )


def guide_mean_action_by_hand(guide, obs):
    """mu(s) from the guide's weights in numpy: z-score, clip, ReLU layers, tanh."""
    n = guide.normalizer
    x = np.clip((obs - np.asarray(n.mean)) / np.asarray(n.std), -networks.OBS_CLIP, networks.OBS_CLIP)
    layers = guide.actor["params"]
    for i in range(len(guide.hidden)):
        x = np.maximum(
            x @ np.asarray(layers[f"hidden_{i}"]["kernel"]) + np.asarray(layers[f"hidden_{i}"]["bias"]), 0
        )
    return np.tanh(x @ np.asarray(layers["out"]["kernel"]) + np.asarray(layers["out"]["bias"]))


def test_relabelled_actions_are_the_guides_mean_action_at_the_learners_states(
    params, learner, guide, round_one
):
    np.testing.assert_allclose(round_one.action, guide_mean_action_by_hand(guide, round_one.obs), atol=1e-5)
    # The states are the learner's own rollout (with its action std), as dass.collect gives them.
    visited = dass.collect(params, learner, ROUND)
    np.testing.assert_array_equal(round_one.obs, visited.obs)
    assert not np.allclose(
        round_one.action, visited.action, atol=1e-3
    )  # the guide's labels, not the learner's
    np.testing.assert_allclose(round_one.sources[0]["action_std"], np.exp(-2.0), rtol=1e-6)


def test_a_round_grows_the_guide_by_its_count_and_keeps_both_provenances(tmp_path, params, guide, round_one):
    base = dass.collect(params, guide, dataclasses.replace(ROUND, action_std=0.1), {"expert": "guide"})
    grown = dass.union([base, round_one])
    assert len(round_one) == len(SPEEDS) * ROUND.tuples_per_speed
    assert len(grown) == len(base) + len(round_one)
    loaded = dass.load_dataset(dass.save_dataset(tmp_path / "grown.npz", grown))
    first, second = loaded.sources
    assert first["mode"] == "dass" and first["expert"] == "guide"
    assert second["mode"] == "relabelled" and second["visit_mode"] == "dass" and second["round"] == 1
    assert second["states_of"] == {"policy": "learner"} and second["labels_of"] == {"policy": "guide"}
    np.testing.assert_array_equal(loaded.source, np.repeat([0, 1], [len(base), len(round_one)]))
    np.testing.assert_array_equal(loaded.action[len(base) :], round_one.action)


def test_collection_tasks_split_each_speeds_robots_across_the_conditions(params):
    cfg = dataclasses.replace(ROUND, envs_per_speed=4, conditions=("no_noise", "pelvis_mass_+20%"))
    tasks = dass.collection_tasks(params, cfg)
    np.testing.assert_allclose(tasks.speed, np.repeat(SPEEDS, 4))
    np.testing.assert_allclose(tasks.pelvis_mass_scale, [1.0, 1.0, 1.2, 1.2] * 2)
    plain = dass.collection_tasks(params, ROUND)
    np.testing.assert_allclose(plain.pelvis_mass_scale, params.cfg.pelvis_mass_scale)
    np.testing.assert_allclose(plain.action_noise, 0.0)


def test_a_perturbed_round_visits_states_under_the_conditions(params, learner, guide, round_one):
    # Robot 1 of each speed under action noise, robot 0 as before (same shapes: no new compile).
    cfg = dataclasses.replace(ROUND, conditions=("no_noise", "action_noise_0.1"))
    perturbed = dass.relabel(params, learner, guide, cfg, 2, "learner", "guide")
    assert perturbed.sources[0]["conditions"] == ["no_noise", "action_noise_0.1"]
    assert "conditions" not in round_one.sources[0]
    robot = perturbed.episode % (len(SPEEDS) * cfg.envs_per_speed)
    calm, noisy = robot % 2 == 0, (robot % 2 == 1) & (perturbed.step > 0)
    assert calm.any() and noisy.any()
    np.testing.assert_array_equal(perturbed.obs[calm], round_one.obs[calm])
    assert np.all(np.abs(perturbed.obs[noisy] - round_one.obs[noisy]).max(axis=1) > 1e-5)


def test_relabelling_config_errors_name_the_field(params):
    with pytest.raises(dass.CollectionError, match="conditions"):
        dataclasses.replace(ROUND, conditions=("gale",)).validate(params)
    with pytest.raises(dass.CollectionError, match="envs_per_speed 2 does not split"):
        dataclasses.replace(ROUND, conditions=tuple(dass.eval_lib.ROBUSTNESS_CONDITIONS)).validate(params)
    with pytest.raises(dass.CollectionError, match="rounds"):
        dass.Relabelling(rounds=-1).validate()
    with pytest.raises(dass.CollectionError, match="tuples_per_speed"):
        dass.Relabelling(rounds=1, tuples_per_speed=0).validate()
    assert dass.Relabelling(perturbed=True).conditions == tuple(dass.eval_lib.ROBUSTNESS_CONDITIONS)


def test_compression_rounds_add_the_students_own_states_labelled_by_the_teacher(params, guide):
    base = dass.collect(params, guide, dataclasses.replace(ROUND, action_std=0.1), {"expert": "guide"})
    cfg = supervised.SupervisedConfig(hidden=(16, 16), max_iterations=200, window=100)
    rounds = dass.Relabelling(rounds=2, tuples_per_speed=ROUND.tuples_per_speed)
    student, fit, data = supervised.train_with_relabelling(
        params, guide, base, cfg, rounds, ROUND, log_std=guide.log_std, teacher_ref="guide"
    )
    assert len(data) == len(base) + 2 * len(SPEEDS) * ROUND.tuples_per_speed
    assert [s["mode"] for s in data.sources] == ["dass", "relabelled", "relabelled"]
    assert [s.get("round") for s in data.sources] == [None, 1, 2]
    assert (
        data.sources[2]["states_of"] == "student of round 1 ([16, 16])"
        and data.sources[2]["labels_of"] == "guide"
    )
    assert data.sources[1]["seed"] != data.sources[2]["seed"]  # each round walks with its own keys
    relabelled = data.source > 0
    np.testing.assert_allclose(
        data.action[relabelled], supervised.predict(guide, data.obs[relabelled]), atol=1e-5
    )
    np.testing.assert_allclose(
        fit.train_loss, supervised.policy_loss(student, data.obs, data.action), rtol=1e-5
    )
    # Zero rounds is the paper's method: the same student as a plain fit.
    plain, _ = supervised.train_on_dataset(base, cfg, log_std=guide.log_std)
    same, _, kept = supervised.train_with_relabelling(
        params, guide, base, cfg, dass.Relabelling(), ROUND, log_std=guide.log_std
    )
    assert kept is base
    jax.tree.map(np.testing.assert_array_equal, same.actor, plain.actor)


# ---------------------------------------------------------------------------------------------
# Design iterations: round boundaries, configs, the saved rounds a resumed run rebuilds its guide from


def test_rounds_split_the_ppo_iterations_evenly():
    assert design.round_boundaries(300, 0) == ()
    assert design.round_boundaries(300, 1) == (150,)
    assert design.round_boundaries(100, 3) == (25, 50, 75)
    assert design.round_boundaries(4, 3) == (1, 2, 3)


def test_an_iteration_without_rounds_has_the_stage_config_of_the_papers_method():
    it = design.Iteration(reward=(("stable_pelvis", 1.0),), speed_range=(0.0, 0.0))
    before = {
        "reward": (("stable_pelvis", 1.0),),
        "speed_range": (0.0, 0.0),
        "min_reward": 0.3,
        "dass_weight": 10.0,
        "fine_tune": False,
    }
    assert it.spec() == before
    with_rounds = dataclasses.replace(it, relabelling=dass.Relabelling(rounds=1, tuples_per_speed=90))
    assert with_rounds.spec()["relabelling"] == {"rounds": 1, "tuples_per_speed": 90, "perturbed": False}


def test_design_relabelling_errors_name_the_field(params):
    it = design.Iteration(
        reward=(("stable_pelvis", 1.0),),
        speed_range=(0.0, 0.0),
        relabelling=dass.Relabelling(rounds=2, tuples_per_speed=50),
    )
    c = design.Collection(per_call=40, envs_per_speed=2, steps=12, survived_only=False)
    r = design.Relabeller(params, guides=lambda s: None, names=str, collection=c)
    for kwargs, iterations, relabeller, match in (
        ({}, 10, None, "needs a Relabeller"),
        ({}, 2, r, "at least rounds \\+ 1"),
        ({}, 10, r, "tuples_per_speed 50 exceeds"),
        ({"fine_tune": True}, 10, r, "DASS-guided"),
        (
            {"relabelling": dass.Relabelling(rounds=1, tuples_per_speed=10, perturbed=True)},
            10,
            r,
            "perturbed",
        ),
    ):
        with pytest.raises(ValueError, match=match):
            design.check_relabelling(dataclasses.replace(it, **kwargs), iterations, relabeller)
    design.check_relabelling(
        dataclasses.replace(it, relabelling=dass.Relabelling()), 1, None
    )  # the paper's: no checks


def test_a_resumed_run_rebuilds_its_guide_from_the_saved_rounds(tmp_path):
    base = synthetic(12, "base", seed=0)
    boundaries = design.round_boundaries(30, 2)  # (10, 20)
    for k, b in enumerate(boundaries, start=1):
        path = design.round_path(tmp_path, k)
        path.parent.mkdir(parents=True, exist_ok=True)
        dass.save_dataset(
            path, synthetic(4, f"round {k}", seed=k), {"round": k, "boundary": b, "iteration": b}
        )
    assert [design.saved_rounds(tmp_path, boundaries, upto) for upto in (0, 9, 10, 19, 20, 30)] == [
        0,
        0,
        1,
        1,
        2,
        2,
    ]
    guide = design.guide_after(base, tmp_path, 1)
    assert len(guide) == 16 and [s["expert"] for s in guide.sources] == ["base", "round 1"]
    np.testing.assert_array_equal(guide.obs[12:], synthetic(4, "round 1", seed=1).obs)
    with pytest.raises(ValueError, match="split at PPO iteration 10"):
        design.saved_rounds(tmp_path, design.round_boundaries(40, 2), 40)  # another split's files
    (tmp_path / "checkpoints" / "20").mkdir(parents=True)
    (tmp_path / "checkpoints" / "30.orbax-checkpoint-tmp-1").mkdir()
    assert design.latest_checkpoint(tmp_path) == 20 and design.latest_checkpoint(tmp_path / "none") == 0


def synthetic(n, name, seed):
    rng = np.random.default_rng(seed)
    return dass.make_dataset(
        [{"expert": name}],
        obs=rng.normal(size=(n, E.OBS_SIZE)),
        action=rng.normal(size=(n, 10)),
        speed=np.zeros(n),
        phase=np.arange(n) % 28,
        episode=np.arange(n) // 4,
        step=np.arange(n) % 4,
        episode_fell=np.zeros(n, bool),
        source=np.zeros(n),
    )


def test_design_rounds_grow_the_guide_at_their_boundaries_and_a_resume_reads_them_back(
    tmp_path, params, learner, guide
):
    from types import SimpleNamespace

    from dass_mjx import ppo, train

    base = dass.make_dataset(
        [{"expert": "guide"}], **{**synthetic(12, "guide", 0).arrays(), "speed": np.full(12, 0.4)}
    )
    it = design.Iteration(
        reward=(("stable_pelvis", 1.0),),
        speed_range=(0.4, 0.4),
        relabelling=dass.Relabelling(rounds=2, tuples_per_speed=8),
    )
    cfg = train.TrainConfig(iterations=6, seed=3)
    r = design.Relabeller(
        params,
        guides=lambda s: guide,
        names=lambda s: f"guide at {s}",
        collection=design.Collection(per_call=16, envs_per_speed=2, steps=12, survived_only=True),
    )
    ts = SimpleNamespace(policy=lambda hidden: learner)  # the hook asks the train state for the learner only

    data, hook, start = design.relabelled_guide(it, cfg, base, tmp_path, r, resume=True)
    capacity = ppo.dass_capacity(len(base) + 2 * 8)  # room for both rounds from the start
    assert (
        int(data.count) == len(base) and data.obs.shape[0] == capacity and start.checksum() == base.checksum()
    )
    grown = {i: hook(ts, {"iteration": i}) for i in range(1, 7)}
    assert [i for i, d in grown.items() if d is not None] == [2, 4]  # boundaries of 6 iterations in 3 parts
    assert [int(grown[i].count) for i in (2, 4)] == [20, 28] and grown[4].obs.shape[0] == capacity
    rounds = [dass.load_dataset(design.round_path(tmp_path, k)) for k in (1, 2)]
    assert [s["round"] for d in rounds for s in d.sources] == [1, 2]
    assert (
        rounds[0].sources[0]["labels_of"] == "guide at 0.4" and rounds[0].sources[0]["survived_only"] is False
    )
    for d in rounds:
        np.testing.assert_allclose(d.action, guide_mean_action_by_hand(guide, d.obs), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(grown[4].obs)[12:20], rounds[0].obs)
    # A run resumed from its checkpoint at iteration 3 starts on base + round 1, read back, not relabelled.
    (tmp_path / "checkpoints" / "3").mkdir(parents=True)
    again, hook, start = design.relabelled_guide(it, cfg, base, tmp_path, r, resume=True)
    assert int(again.count) == 20 and len(start) == 20
    np.testing.assert_array_equal(np.asarray(again.obs)[:20], np.asarray(grown[2].obs)[:20])
    np.testing.assert_array_equal(np.asarray(hook(ts, {"iteration": 4}).obs), np.asarray(grown[4].obs))
    # A run from scratch relabels with its own learner: the earlier rounds go.
    design.relabelled_guide(it, cfg, base, tmp_path, r, resume=False)
    assert not design.round_path(tmp_path, 1).exists()
