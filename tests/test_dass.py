"""DASS collection, datasets (files, union, split), supervised training, robustness over seeds.

MJX compiles dominate: one small env, one random policy and one collection shape are shared at
module scope (DASS and behaviour cloning share that compile). Dataset-file and trainer tests use
synthetic arrays and need no MJX.
"""

import dataclasses

import jax
import jax.numpy as jp
import numpy as np
import pytest
from npz_edit import rewrite

import cassie_model as cm
from dass_mjx import dass, design, networks, supervised
from dass_mjx import env as E
from dass_mjx import evaluate as ev

SPEEDS = (0.2, 0.6)
COLLECT = dass.CollectConfig(
    speeds=SPEEDS,
    tuples_per_speed=16,
    envs_per_speed=2,
    steps=12,
    action_std=0.1,
    survived_only=False,
    seed=3,
)


@pytest.fixture(scope="module")
def params():
    return E.make_params(E.EnvConfig(gaits=("forward",), max_steps=8))


@pytest.fixture(scope="module")
def policy():
    obs = np.random.default_rng(0).normal(size=(64, E.OBS_SIZE)).astype(np.float32)
    actor = networks.actor_net((16, 16)).init(jax.random.PRNGKey(0), jp.zeros((1, E.OBS_SIZE)))
    actor = jax.tree.map(lambda w: 0.3 * w, actor)  # small actions: the robot stays up for a few steps
    return networks.Policy(actor, networks.fitted_normalizer(obs), jp.full((10,), -2.0), (16, 16))


@pytest.fixture(scope="module")
def collected(params, policy):
    source = {"expert": "random-test-policy", "expert_checksum": "abc"}
    noisy = dass.collect(params, policy, COLLECT, source)
    clean = dass.collect(params, policy, dataclasses.replace(COLLECT, action_std=0.0), source)
    return noisy, clean


def synthetic(n=12, source_name="a", seed=0, obs_size=E.OBS_SIZE):
    rng = np.random.default_rng(seed)
    return dass.make_dataset(
        [{"expert": source_name}],
        obs=rng.normal(size=(n, obs_size)),
        action=rng.normal(size=(n, 10)),
        speed=np.full(n, 0.4),
        phase=np.arange(n) % 28,
        episode=np.arange(n) // 4,
        step=np.arange(n) % 4,
        episode_fell=np.zeros(n, bool),
        source=np.zeros(n),
    )


# ---------------------------------------------------------------------------------------------
# Collection


def test_actions_are_the_deterministic_mean_at_the_stored_states(collected, policy):
    for data in collected:
        np.testing.assert_allclose(supervised.predict(policy, data.obs), data.action, atol=1e-5)


def test_states_come_from_the_noisy_rollout(collected):
    noisy, clean = collected
    # Same seed: same resets and the same selected (robot, step) slots; only the action noise differs.
    np.testing.assert_array_equal(noisy.speed, clean.speed)
    first = (noisy.step == 0) & (clean.step == 0) & (noisy.episode < 4) & (clean.episode < 4)
    later = (noisy.step > 0) & (clean.step > 0)
    assert first.any() and later.any()
    np.testing.assert_allclose(noisy.obs[first], clean.obs[first], atol=1e-6)
    assert np.all(np.abs(noisy.obs[later] - clean.obs[later]).max(axis=1) > 1e-5)


def test_exactly_n_tuples_per_speed_with_metadata(collected):
    noisy, clean = collected
    for data, mode, std in ((noisy, "dass", 0.1), (clean, "behaviour_cloning", 0.0)):
        assert len(data) == len(SPEEDS) * COLLECT.tuples_per_speed
        np.testing.assert_allclose(data.speed, np.repeat(SPEEDS, COLLECT.tuples_per_speed))
        src = data.sources[0]
        assert src["mode"] == mode and src["expert_checksum"] == "abc" and src["seed"] == 3
        assert src["obs_layout"] == dass.OBS_LAYOUT and src["speeds"] == list(SPEEDS)
        np.testing.assert_allclose(src["action_std"], std)
        assert data.step.max() < 8 and data.phase.max() < E.PHASES  # env max_steps 8: episodes restart


def test_survived_only_drops_fallen_episodes_or_says_too_few(params, policy):
    # Strong action noise makes the robots fall within the 12 steps (same shapes: no new compile).
    shaky = dataclasses.replace(COLLECT, action_std=0.5)
    everything = dass.collect(params, policy, shaky)
    kept = dass.collect(params, policy, dataclasses.replace(shaky, survived_only=True))
    assert everything.episode_fell.any() and not kept.episode_fell.any()
    assert len(kept) == len(everything) and all(k < 24 for k in kept.sources[0]["kept_per_speed"])
    with pytest.raises(dass.CollectionError, match="too few kept tuples"):
        dass.collect(params, policy, dataclasses.replace(shaky, action_std=1.0, survived_only=True))


def test_too_few_survivors_are_pooled_over_more_rollouts(params, policy):
    # Noise 1.0 leaves fewer than 16 survivors per speed in one rollout (the test above); more
    # rollouts of the same program, pooled, give the 16 (same shapes: no new compile).
    shaky = dataclasses.replace(COLLECT, action_std=1.0, survived_only=True)
    pooled = dass.collect(params, policy, shaky, max_rollouts=8)
    meta = pooled.sources[0]
    assert 1 < meta["rollouts"] <= 8 and all(k >= 16 for k in meta["kept_per_speed"])
    assert len(pooled) == 2 * 16 and not pooled.episode_fell.any()
    np.testing.assert_allclose(pooled.speed, np.repeat(SPEEDS, 16))
    np.testing.assert_allclose(supervised.predict(policy, pooled.obs), pooled.action, atol=1e-5)
    # Episode ids of different rollouts do not collide: each (episode, step) names one state.
    pairs = set(zip(pooled.episode.tolist(), pooled.step.tolist()))
    assert len(pairs) == len(pooled)
    assert pooled.episode.max() >= 2 * 2 * (COLLECT.steps + 1)  # some tuples from a later rollout
    # Without survived_only one rollout always suffices; max_rollouts is then never used.
    assert (
        dass.collect(params, policy, dataclasses.replace(shaky, survived_only=False), max_rollouts=8).sources[
            0
        ]["rollouts"]
        == 1
    )
    with pytest.raises(dass.CollectionError, match="max_rollouts"):
        dass.collect(params, policy, shaky, max_rollouts=0)


def test_a_speeds_tuples_depend_on_its_seed_alone_so_speeds_can_roll_out_side_by_side(params, policy):
    """Speed i of a grid draws from seed + i only: the same speed at another place in a grid of
    other speeds, with the seed that gives it the same key, has the same tuples. So a grid rolled
    out side by side, one policy per speed (a stack, padded to 3 speeds), gives each speed what its
    own policy's collection gives it (one new program: the stack; the grids share the fixtures')."""
    grid = dass.collect(params, policy, COLLECT)
    moved = dass.collect(
        params, policy, dataclasses.replace(COLLECT, speeds=SPEEDS[::-1], seed=COLLECT.seed + 1)
    )
    at = lambda d, s: d.take(np.flatnonzero(np.isclose(d.speed, s)))  # noqa: E731
    np.testing.assert_array_equal(at(moved, SPEEDS[1]).obs, at(grid, SPEEDS[1]).obs)
    assert not np.array_equal(at(moved, SPEEDS[0]).obs, at(grid, SPEEDS[0]).obs)  # its key moved

    other = policy.replace(actor=jax.tree.map(lambda w: -0.5 * w, policy.actor))
    each = dass.collect_each(params, [policy, other], COLLECT, {"expert": "e"}, pad_to=3)
    assert len(each) == len(SPEEDS)
    for i, (speed, p) in enumerate(zip(SPEEDS, (policy, other))):
        own = at(dass.collect(params, p, COLLECT), speed)
        meta = each[i].sources[0]
        assert meta["seed"] == COLLECT.seed + i and meta["speeds"] == [speed] and meta["expert"] == "e"
        assert meta["kept_per_speed"] == [COLLECT.envs_per_speed * COLLECT.steps] and meta["rollouts"] == 1
        for name in ("speed", "phase", "step", "episode_fell"):
            np.testing.assert_array_equal(getattr(each[i], name), getattr(own, name))
        np.testing.assert_allclose(each[i].obs, own.obs, atol=1e-4)
        np.testing.assert_allclose(each[i].action, own.action, atol=1e-4)
        np.testing.assert_allclose(supervised.predict(p, each[i].obs), each[i].action, atol=1e-5)
        # episode ids as a collection of this speed alone names them: unique, within its robots
        assert len(set(zip(each[i].episode.tolist(), each[i].step.tolist()))) == len(each[i])
        assert each[i].episode.max() < COLLECT.envs_per_speed * (COLLECT.steps + 1)
    assert not np.allclose(each[0].action, each[1].action, atol=1e-3)  # each speed acted with its own policy
    with pytest.raises(dass.CollectionError, match="1 policies for the 2 speeds"):
        dass.collect_each(params, [policy], COLLECT)


def test_selection_takes_n_kept_tuples_per_speed_in_robot_step_order():
    steps, speeds, envs = 5, 2, 3
    ids = jp.arange(steps * speeds * envs).reshape(steps, speeds * envs)  # (step, robot)
    keep = (ids % 3) != 0
    keys = jax.random.split(jax.random.PRNGKey(0), speeds)
    out = dass._select_per_speed({"id": ids}, keep, keys, speeds, envs, 4)
    chosen, kept = np.asarray(out["id"]), np.asarray(ids)[np.asarray(keep)]
    assert chosen.shape == (speeds, 4) and np.isin(chosen, kept).all()
    robots = chosen % (speeds * envs)
    assert (robots[0] < envs).all() and (robots[1] >= envs).all()  # robots grouped by speed
    order = robots * steps + chosen // (speeds * envs)  # (robot, step) position
    assert (np.diff(order, axis=1) > 0).all()
    per_speed = np.asarray(keep).reshape(steps, speeds, envs).sum((0, 2))
    np.testing.assert_array_equal(out["kept_per_speed"], per_speed)


def test_episode_outcome_is_carried_back_over_its_steps():
    # One robot: an episode ending by a fall at t=2, then one cut by the time limit at t=4, then
    # one still running at the horizon.
    done = jp.array([[0], [0], [1], [0], [1], [0]], bool)
    fell = jp.array([[0], [0], [1], [0], [0], [0]], bool)
    np.testing.assert_array_equal(np.asarray(dass._episode_fell(done, fell))[:, 0], [1, 1, 1, 0, 0, 0])


def test_collect_config_errors_name_the_field(params):
    with pytest.raises(dass.CollectionError, match="outside"):
        dass.CollectConfig(speeds=(1.5,)).validate(params)
    with pytest.raises(dass.CollectionError, match="tuples_per_speed"):
        dass.CollectConfig(speeds=(0.2,), tuples_per_speed=100, envs_per_speed=2, steps=10).validate()


# ---------------------------------------------------------------------------------------------
# Dataset files


def test_save_load_round_trip(tmp_path, collected):
    noisy, _ = collected
    path = dass.save_dataset(tmp_path / "d.npz", noisy, metadata={"note": "x"})
    back = dass.load_dataset(path)
    for name in dass.TUPLE_FIELDS:
        np.testing.assert_array_equal(getattr(back, name), getattr(noisy, name))
    assert back.sources == noisy.sources and back.sources[0]["env"]["gaits"] == ["forward"]
    assert back.checksum() == noisy.checksum() == dass.dataset_header(path)["checksum"]
    buffer = dass.to_dass_data(back)  # the update's fixed-capacity buffer: the tuples first, then zeros
    assert int(buffer.count) == len(noisy) and buffer.obs.shape[1] == E.OBS_SIZE
    np.testing.assert_array_equal(np.asarray(buffer.obs[: len(noisy)]), noisy.obs)
    np.testing.assert_array_equal(np.asarray(buffer.action[: len(noisy)]), noisy.action)


def _with_checksum(header, flat):
    return {**header, "checksum": networks.checksum(flat)}, flat


BAD_FILES = {
    "truncated": (
        lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]),
        "truncated or corrupted",
    ),
    "garbage": (lambda p: p.write_bytes(b"not a zip file at all"), "not a readable"),
    "checksum": (
        lambda p: rewrite(p, lambda h, f: (h, {**f, "action": f["action"] + 1.0})),
        "checksum mismatch",
    ),
    "schema": (lambda p: rewrite(p, lambda h, f: ({**h, "schema": "other/9"}, f)), "schema"),
    "obs_size": (
        lambda p: rewrite(p, lambda h, f: _with_checksum(h, {**f, "obs": f["obs"][:, :84]})),
        "observation size",
    ),
    "layout": (lambda p: rewrite(p, lambda h, f: ({**h, "obs_size": 84}, f)), "observation layout"),
    "layout_version": (
        lambda p: rewrite(p, lambda h, f: ({**h, "obs_layout": "cassie-obs/0"}, f)),
        "observation layout 'cassie-obs/0'",
    ),
    "blocks": (
        lambda p: rewrite(p, lambda h, f: ({**h, "obs_blocks": h["obs_blocks"][::-1]}, f)),
        "observation blocks differ from cassie_model.policy_layout's: block 0 is 'ref_joint_vel'",
    ),
    "lengths": (
        lambda p: rewrite(p, lambda h, f: _with_checksum(h, {**f, "speed": f["speed"][:-1]})),
        "mismatched array lengths",
    ),
    "missing_array": (
        lambda p: rewrite(p, lambda h, f: _with_checksum(h, {k: v for k, v in f.items() if k != "phase"})),
        "missing arrays",
    ),
}


def test_a_dataset_file_of_before_the_shared_layout_names_loads(tmp_path):
    """Files written before cassie_model.policy_layout: the same blocks, called dass-mjx-obs/1, no obs_blocks."""
    path = dass.save_dataset(tmp_path / "d.npz", synthetic())
    assert dass.dataset_header(path)["obs_blocks"] == [list(b) for b in cm.OBS_BLOCKS]
    assert dass.dataset_header(path)["obs_layout"] == cm.OBS_LAYOUT == dass.OBS_LAYOUT
    rewrite(
        path,
        lambda h, f: (
            {**{k: v for k, v in h.items() if k != "obs_blocks"}, "obs_layout": "dass-mjx-obs/1"},
            f,
        ),
    )
    assert dass.load_dataset(path).checksum() == synthetic().checksum()


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_files_give_clear_errors_and_loading_changes_nothing(tmp_path, case):
    path = dass.save_dataset(tmp_path / "d.npz", synthetic())
    damage, message = BAD_FILES[case]
    damage(path)
    before = path.read_bytes()
    with pytest.raises(dass.DatasetError, match=message):
        dass.load_dataset(path)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["d.npz"]


def test_missing_file(tmp_path):
    with pytest.raises(dass.DatasetError, match="not found"):
        dass.load_dataset(tmp_path / "nope.npz")


def test_failed_save_leaves_the_old_file_untouched(tmp_path):
    path = dass.save_dataset(tmp_path / "d.npz", synthetic())
    before = path.read_bytes()
    good = synthetic()
    bad_shape = dataclasses.replace(good, obs=good.obs[:, :84])
    with pytest.raises(dass.DatasetError, match="observation size"):
        dass.save_dataset(path, bad_shape)
    bad_length = dataclasses.replace(good, phase=good.phase[:-1])
    with pytest.raises(dass.DatasetError, match="mismatched array lengths"):
        dass.save_dataset(path, bad_length)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["d.npz"]


def test_union_keeps_each_tuples_provenance(tmp_path):
    a, b, c = synthetic(6, "forward", 1), synthetic(4, "backward", 2), synthetic(5, "in_place", 3)
    ab = dass.union([a, b])
    both = dass.load_dataset(dass.save_dataset(tmp_path / "u.npz", dass.union([ab, c])))
    assert len(both) == 15 and [s["expert"] for s in both.sources] == ["forward", "backward", "in_place"]
    for part, name in ((a, "forward"), (b, "backward"), (c, "in_place")):
        rows = [i for i in range(len(both)) if both.sources[both.source[i]]["expert"] == name]
        np.testing.assert_array_equal(both.obs[rows], part.obs)
        np.testing.assert_array_equal(both.episode[rows], part.episode)


def test_split_is_deterministic_and_disjoint():
    data = synthetic(40)
    train, val = dass.split(data, 10, seed=5)
    train2, val2 = dass.split(data, 10, seed=5)
    assert len(train) == 30 and len(val) == 10
    np.testing.assert_array_equal(val.obs, val2.obs)
    rows = lambda d: {r.tobytes() for r in d.obs}  # noqa: E731
    assert rows(train).isdisjoint(rows(val)) and rows(train) | rows(val) == rows(data)
    assert not np.array_equal(dass.split(data, 10, seed=6)[1].obs, val.obs)
    with pytest.raises(dass.DatasetError, match="num_validation"):
        dass.split(data, 40)


# ---------------------------------------------------------------------------------------------
# Supervised compression


def teacher_data(n):
    rng = np.random.default_rng(0)
    obs = (2.0 * rng.normal(size=(n, E.OBS_SIZE)) + 1.0).astype(np.float32)
    actor = networks.actor_net((8, 8)).init(jax.random.PRNGKey(1), jp.zeros((1, E.OBS_SIZE)))
    teacher = networks.Policy(actor, networks.fitted_normalizer(obs), jp.full((10,), -2.0), (8, 8))
    return obs, supervised.predict(teacher, obs)


def test_trainer_recovers_a_small_teacher(tmp_path):
    obs, act = teacher_data(5000)
    cfg = supervised.SupervisedConfig(hidden=(64, 64), learning_rate=3e-3, max_iterations=20_000)
    log_std = jp.full((10,), -1.5)
    student, fit = supervised.train_policy(
        obs[:4000], act[:4000], cfg, validation=(obs[4000:], act[4000:]), log_std=log_std
    )
    scale = float(np.mean(np.sum((act - act.mean(0)) ** 2, axis=1)))  # the loss of predicting the mean
    assert fit.train_loss < 0.01 * scale and fit.validation_loss < 0.02 * scale
    held_out = supervised.predict(student, obs[4000:])
    assert np.abs(held_out - act[4000:]).mean() < 0.03
    path = supervised.save_student(tmp_path / "s.npz", student, fit, cfg, "deadbeef", command="test")
    loaded, header = networks.load_policy(path)
    np.testing.assert_allclose(supervised.predict(loaded, obs[4000:]), held_out, atol=1e-6)
    np.testing.assert_allclose(loaded.log_std, log_std)
    assert header["hidden"] == [64, 64] and header["metadata"]["dataset_checksum"] == "deadbeef"
    assert header["metadata"]["iterations"] == fit.iterations


def test_trainer_stops_by_tolerance_or_max_iterations():
    obs, act = teacher_data(300)
    loose = supervised.SupervisedConfig(hidden=(8, 8), tolerance=1e9, window=100, max_iterations=10_000)
    _, fit = supervised.train_policy(obs, act, loose)
    assert fit.stopped_by == "tolerance" and fit.iterations == 200
    capped = dataclasses.replace(loose, tolerance=0.0, max_iterations=250)
    _, fit = supervised.train_policy(obs, act, capped)
    assert fit.stopped_by == "max_iterations" and fit.iterations == 250 and fit.validation_loss is None
    with pytest.raises(supervised.ConfigError, match="batch_size"):
        supervised.SupervisedConfig(batch_size=0).validate()


# ---------------------------------------------------------------------------------------------
# Robustness over seeds


def test_condition_summary_over_episodes_and_seeds():
    cum = np.array([[1.0, 3.0], [5.0, 7.0]])
    s = ev.condition_summary(cum, np.array([[True, False], [False, False]]))
    assert s["mean"] == 4.0 and s["mean_of_seed_means"] == 4.0 and s["seed_means"] == [2.0, 6.0]
    assert s["std_across_seeds"] == 2.0 and s["std"] == pytest.approx(np.std(cum)) and s["fall_rate"] == 0.25


def test_robustness_runs_all_conditions_and_seeds(params, policy):
    out = ev.robustness(params, policy, jax.random.PRNGKey(0), episodes=1, seeds=2, speeds=(0.4,), steps=4)
    assert set(out) == set(ev.ROBUSTNESS_CONDITIONS)
    for r in out.values():
        assert r["episodes"] == 2 and r["seeds"] == 2 and len(r["seed_means"]) == 2 and np.isfinite(r["mean"])


def test_stacked_policies_meet_the_same_robots_as_each_alone(tmp_path, params, policy):
    """robustness_many runs policies of different widths side by side in one program (zero-padded
    to the widest, an exact function for ReLU MLPs); each must score what it scores alone. The
    narrow one comes from a file, as compress stacks them (its normalizer differs in type)."""
    actor = networks.actor_net((8, 8)).init(jax.random.PRNGKey(5), jp.zeros((1, E.OBS_SIZE)))
    narrow = networks.Policy(
        jax.tree.map(lambda w: 0.3 * w, actor), policy.normalizer, policy.log_std, (8, 8)
    )
    narrow, _ = networks.load_policy(networks.save_policy(tmp_path / "narrow.npz", narrow))
    key, kw = jax.random.PRNGKey(0), dict(episodes=1, seeds=2, speeds=(0.4,), steps=4)
    together = ev.robustness_many(params, [policy, narrow], key, **kw)
    for alone, both in zip(
        (ev.robustness(params, policy, key, **kw), ev.robustness(params, narrow, key, **kw)), together
    ):
        for name in ev.ROBUSTNESS_CONDITIONS:
            np.testing.assert_allclose(
                both[name]["seed_means"], alone[name]["seed_means"], rtol=1e-4, atol=1e-5
            )
            assert both[name]["fall_rate"] == alone[name]["fall_rate"]
    # different policies do differ on those robots (the stack is not one policy twice)
    assert together[0]["no_noise"]["seed_means"] != together[1]["no_noise"]["seed_means"]
    # each at its own speeds (the report's robustness rows of every policy in one run)
    own = dict(episodes=1, seeds=2, steps=4)
    each = ev.robustness_many(params, [policy, narrow], key, speeds_each=[(0.4,), (0.2,)], **own)
    alone = ev.robustness(params, narrow, key, speeds=(0.2,), **own)
    for name in ev.ROBUSTNESS_CONDITIONS:
        np.testing.assert_allclose(
            each[1][name]["seed_means"], alone[name]["seed_means"], rtol=1e-4, atol=1e-5
        )
    assert (
        each[0] == together[0] and each[1]["no_noise"]["seed_means"] != together[1]["no_noise"]["seed_means"]
    )
    # episodes over a speed list, both policies side by side in each batch (the report's grid runs)
    speeds = [0.4, 0.2, 0.4]
    both = design.episodes_at_many(params, [policy, narrow], speeds, batch=8, steps=4, stacked=True)
    for p, got in zip((policy, narrow), both):
        want = design.episodes_at(params, p, speeds, batch=8, steps=4)
        assert set(got) == set(want) and got["foot_height"].shape == (4, 3, 2)
        np.testing.assert_array_equal(got["speed_command"], np.float32(speeds))
        for k in ("cumulative_reward", "mean_speed", "foot_height"):
            np.testing.assert_allclose(got[k], want[k], rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="depths"):
        networks.stack_policies(
            [policy, networks.Policy(actor, policy.normalizer, policy.log_std, (8, 8, 8))]
        )
