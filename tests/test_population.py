"""A population of learners in one program: each member's results equal a separate run of the
single-learner program, and a sweep compiles once."""

import dataclasses
import json

import jax
import numpy as np
import pytest
from test_ppo import TINY

from dass_mjx import env as env_lib
from dass_mjx import population, ppo, train

# test_ppo's tiny run: the single-learner program it compiles is the one the members are checked
# against (the persistent cache keeps it between the files)
CFG = dataclasses.replace(TINY, iterations=2)
MEMBERS = (
    population.Member(seed=0, hparams=(("actor_lr", 3e-4),)),
    population.Member(
        seed=1,
        hparams=(("actor_lr", 1e-3), ("gamma", 0.95)),
        env=(("reward", (("tracking", 0.5), ("stable_pelvis", 0.5))), ("min_reward", 0.2)),
    ),
    # a learned action std from another start than the paper's fixed exp(-2)
    population.Member(seed=2, hparams=(("learn_std", 1.0),), log_std=-1.0),
)


def _alone(m: population.Member, iterations: int):
    """The member trained by itself with the single-learner program (as train.train runs it)."""
    env_cfg = dataclasses.replace(CFG.env, **dict(m.env))
    mesh = train.make_mesh(None)
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    params = train.put(env_lib.program_params(env_lib.make_params(env_cfg)), replicated)
    ts = train.shard_train_state(ppo.init(m.ppo_config(CFG.ppo), params, jax.random.PRNGKey(m.seed)), mesh)
    step = train.jitted_iteration(CFG.ppo, mesh)
    dass = train.put(ppo.DassData.empty(), replicated)
    for it in range(iterations):
        hp = train.put(
            ppo.HParams.of(CFG.ppo, dass_weight=CFG.dass_weight_at(it), **dict(m.hparams)), replicated
        )
        fresh = ppo.reset_pool(params, ppo.reset_pool_key(m.seed, it), CFG.ppo.num_envs)
        batched = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
        ts, metrics = step(params, hp, ts, dass, train.put(fresh, batched))
    return ts, metrics


def test_each_member_equals_its_own_run_and_the_sweep_compiles_once():
    ts, histories = population.train(CFG, MEMBERS)
    program = population.jitted_iteration(CFG.ppo, population.init(CFG, MEMBERS[:1])[0])
    assert program._cache_size() == 1  # two iterations, one program
    for i, m in enumerate(MEMBERS):
        alone, metrics = _alone(m, CFG.iterations)
        mine = population.member(ts, i)
        for a, b in zip(
            jax.tree.leaves((alone.actor, alone.critic, alone.log_std)),
            jax.tree.leaves((mine.actor, mine.critic, mine.log_std)),
        ):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-5)
        assert histories[i][-1]["iteration"] == 2 and not histories[i][-1]["diverged"]
        np.testing.assert_allclose(histories[i][-1]["loss"], float(metrics["loss"]), rtol=1e-4, atol=1e-5)
    # a fixed std stays where it started, a learned one moves
    np.testing.assert_array_equal(np.asarray(population.member(ts, 0).log_std), np.full(10, -2.0, np.float32))
    learned = np.asarray(population.member(ts, 2).log_std)
    assert np.all(np.abs(learned + 1.0) > 0) and np.all(np.abs(learned + 1.0) < 0.1)
    # the members differ: their actors are not the same network
    assert not np.allclose(
        jax.tree.leaves(population.member(ts, 0).actor)[0], jax.tree.leaves(population.member(ts, 1).actor)[0]
    )


@pytest.mark.parametrize(
    "members, named",
    [
        ((), "at least one member"),
        ((population.Member(hparams=(("num_envs", 8),)),), "'num_envs' is not a traced hyperparameter"),
        ((population.Member(hparams=(("actor_lr", float("nan")),)),), "actor_lr = nan is not finite"),
        ((population.Member(env=(("gaits", ("backward",)),)),), "'gaits' shapes the program"),
        ((population.Member(hparams=(("learn_std", 0.5),)),), "learn_std = 0.5 must be 0 or 1"),
        ((population.Member(log_std=float("inf")),), "log_std = inf is not finite"),
    ],
)
def test_a_bad_population_is_named_before_compiling(members, named):
    with pytest.raises(ppo.ConfigError, match=named):
        population.check_members(members)


@pytest.mark.parametrize(
    "changes, named",
    [
        ({"seeds": ()}, "--seeds needs at least one value"),
        ({"actor_lr": (0.0,)}, "--actor-lr must be > 0"),
        ({"speed_weight": (1.5,)}, "--speed-weight must be within"),
        ({"iterations": 0}, "--iterations must be > 0"),
        ({"speed_weight": (float("nan"),)}, "--speed-weight must be finite"),
        ({"eval_at": (0,)}, "--eval-at must be > 0"),
        ({"eval_at": (5,), "iterations": 3}, "after the last iteration"),
        ({"log_std": (float("nan"),)}, "--log-std must be finite"),
    ],
)
def test_the_sweep_refuses_bad_flags_before_compiling(changes, named):
    from experiments import sweep

    with pytest.raises(SystemExit, match=named):
        sweep.check_args(dataclasses.replace(sweep.Args(), **changes))


def test_a_sweep_member_mixes_the_speed_term_into_its_reward():
    from dass_mjx import rewards
    from experiments import sweep

    assert rewards.with_speed_term((("tracking", 1.0),), 0.25) == (("tracking", 0.75), ("speed", 0.25))
    assert rewards.with_speed_term((("tracking", 1.0),), 0.0) == (("tracking", 1.0),)
    members = sweep.members_of(sweep.Args(seeds=(7, 8), actor_lr=(2e-4, 6e-4)), (("tracking", 1.0),))
    assert [(m.seed, dict(m.hparams)["actor_lr"]) for m in members] == [
        (7, 2e-4),
        (7, 6e-4),
        (8, 2e-4),
        (8, 6e-4),
    ]
    members = sweep.members_of(sweep.Args(seeds=(7,), learn_std=(False, True), log_std=(-2.0, -1.0)), ())
    assert [(dict(m.hparams)["learn_std"], m.log_std) for m in members] == [
        (0.0, -2.0),
        (0.0, -1.0),
        (1.0, -2.0),
        (1.0, -1.0),
    ]
    assert members[3].label() == "seed=7 learn_std=1.0 log_std=-1.0"
    assert members[3].ppo_config(ppo.PPOConfig()).log_std == -1.0


def test_a_sweep_evaluates_its_members_when_asked_and_says_when_the_goal_was_met(tmp_path, monkeypatch):
    from experiments import sweep

    # the tiny run above as the sweep's preset: its population program is already compiled
    monkeypatch.setattr(sweep, "preset_config", lambda expert, preset, **kw: dataclasses.replace(CFG, **kw))
    written, write = [], sweep.provenance.write_text_atomic
    monkeypatch.setattr(
        sweep.provenance,
        "write_text_atomic",
        lambda path, text: (
            (written.append(json.loads(text)) if path.name == "results.json" else None) or write(path, text)
        ),
    )
    result = sweep.main(sweep.Args(seeds=(0, 1), eval_envs=2, eval_at=(1,), out=tmp_path))
    # after each evaluation the results so far are on disk: a sweep cut short keeps them
    assert [w["complete"] for w in written] == [False, False, True]
    assert [len(m["evaluations"]) for m in written[0]["members"]] == [1, 1]
    assert json.loads((tmp_path / "results.json").read_text()) == written[-1]
    batch = CFG.ppo.batch_size
    assert len(result["members"]) == 2 and result["eval_s"] > 0
    assert result["wall_s"] == pytest.approx(result["train_s"] + result["eval_s"])
    for row in result["members"]:
        evals = row["evaluations"]
        assert [(e["iteration"], e["env_steps"]) for e in evals] == [(1, batch), (2, 2 * batch)]
        assert evals[0]["wall_s"] < evals[1]["wall_s"] <= result["wall_s"]
        assert row["evaluation"]["episodes"] == 2 and row["goal_met"] == evals[-1]["goal_met"]
        first = next((e for e in evals if e["goal_met"]), None)
        assert row["goal_met_at"] == (first and {k: first[k] for k in ("iteration", "env_steps", "wall_s")})
        assert (tmp_path / row["policy"]).exists()
