"""The fused PPO + DASS update: GAE, the one loss for PPO / DASS / imitation, config errors, resume."""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np
import pytest

from dass_mjx import env as env_lib
from dass_mjx import networks, ppo, train


def test_gae_matches_a_plain_loop():
    cfg = ppo.PPOConfig(gamma=0.9, gae_lambda=0.8)
    T, N = 6, 3
    rng = np.random.default_rng(0)
    reward, value = rng.normal(size=(T, N)).astype(np.float32), rng.normal(size=(T, N)).astype(np.float32)
    done = np.zeros((T, N), bool)
    done[2, 0] = True
    done[4, 1] = True
    trunc = np.zeros((T, N), bool)
    trunc[4, 1] = True
    last = rng.normal(size=N).astype(np.float32)
    tr = ppo.Transition(
        obs=None,
        action=None,
        log_prob=None,
        value=jp.asarray(value),
        reward=jp.asarray(reward),
        done=jp.asarray(done),
        truncated=jp.asarray(trunc),
    )
    adv, target = ppo.gae(ppo.HParams.of(cfg), tr, jp.asarray(last))
    expected = np.zeros((T, N))
    for n in range(N):
        a = 0.0
        for t in reversed(range(T)):
            nxt = last[n] if t == T - 1 else value[t + 1, n]
            if done[t, n]:
                nxt = value[t, n] if trunc[t, n] else 0.0
            a = (
                reward[t, n]
                + cfg.gamma * nxt
                - value[t, n]
                + cfg.gamma * cfg.gae_lambda * (1 - done[t, n]) * a
            )
            expected[t, n] = a
    np.testing.assert_allclose(np.asarray(adv), expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(target), expected + value, rtol=1e-5, atol=1e-5)


def _loss_setup(**cfg_changes):
    cfg = ppo.PPOConfig(actor_hidden=(16,), critic_hidden=(16,), **cfg_changes)
    k = jax.random.PRNGKey(0)
    obs = jax.random.normal(k, (32, env_lib.OBS_SIZE))
    actor = networks.actor_net(cfg.actor_hidden).init(k, obs)
    critic = networks.critic_net(cfg.critic_hidden).init(jax.random.fold_in(k, 1), obs)
    log_std = jp.full((10,), -2.0)
    norm = networks.fitted_normalizer(obs)
    mean = networks.actor_net(cfg.actor_hidden).apply(actor, networks.normalize(obs, norm))
    action = mean + 0.1 * jax.random.normal(jax.random.fold_in(k, 2), mean.shape)
    mb = {
        "obs": obs,
        "action": action,
        "log_prob": ppo.gaussian_log_prob(action, mean, log_std),
        "advantage": jax.random.normal(jax.random.fold_in(k, 3), (32,)),
        "target": jp.zeros(32),
    }
    dass = ppo.DassData(obs[:8], jp.zeros((8, 10)), jp.int32(8))
    return cfg, (actor, log_std), critic, norm, mb, dass


def test_approx_kl_stays_finite_when_the_ratio_underflows():
    """Actions far more likely under the sampling policy (log-ratio -200, a ratio of 0 in float32)
    give the KL estimate (r - 1) - log r = 199, not infinity, and a finite loss."""
    cfg, a, c, norm, mb, dass = _loss_setup()
    far = {**mb, "log_prob": mb["log_prob"].at[0].add(200.0)}
    total, m = ppo.loss_fn(cfg, ppo.HParams.of(cfg), a, c, norm, far, dass)
    assert np.isfinite(float(total))
    assert float(m["approx_kl"]) == pytest.approx(199.0 / 32, rel=1e-3)


def test_one_loss_for_ppo_dass_and_imitation():
    cfg, a, c, norm, mb, dass = _loss_setup(rl_weight=1.0, dass_weight=0.0)
    ppo_only, m = ppo.loss_fn(cfg, ppo.HParams.of(cfg), a, c, norm, mb, dass)
    # On-policy (ratio 1): the surrogate is -mean(advantage) and the KL is 0.
    assert float(m["surrogate"]) == pytest.approx(-float(mb["advantage"].mean()), abs=1e-5)
    assert float(m["approx_kl"]) == pytest.approx(0.0, abs=1e-6)
    rl = float(m["surrogate"] + cfg.vf_coef * m["value_loss"])
    assert float(ppo_only) == pytest.approx(rl, rel=1e-5)
    # The DASS term is mean ||mu(s_D) - a_D||^2, weighted by w, added to the same loss.
    cfg_w = dataclasses.replace(cfg, dass_weight=10.0)
    fused, m2 = ppo.loss_fn(cfg_w, ppo.HParams.of(cfg_w), a, c, norm, mb, dass)
    mu = networks.actor_net(cfg.actor_hidden).apply(a[0], networks.normalize(dass.obs, norm))
    expected_dass = float(jp.mean(jp.sum(mu**2, -1)))
    assert float(m2["dass_loss"]) == pytest.approx(expected_dass, rel=1e-5)
    assert float(fused) == pytest.approx(rl + 10.0 * expected_dass, rel=1e-5)
    # rl_weight 0: pure imitation, the gradient comes from the DASS term alone.
    cfg_im = dataclasses.replace(cfg, rl_weight=0.0, dass_weight=1.0)
    imitation, _ = ppo.loss_fn(cfg_im, ppo.HParams.of(cfg_im), a, c, norm, mb, dass)
    assert float(imitation) == pytest.approx(expected_dass, rel=1e-5)
    g_critic = jax.grad(lambda cr: ppo.loss_fn(cfg_im, ppo.HParams.of(cfg_im), a, cr, norm, mb, dass)[0])(c)
    assert all(float(jp.abs(x).max()) == 0.0 for x in jax.tree.leaves(g_critic))


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(num_envs=10, unroll_length=3, num_minibatches=4), "must divide the batch"),
        (dict(actor_lr=-1e-3), "actor_lr must be > 0"),
        (dict(rl_weight=0.0, dass_weight=0.0), "nothing to learn"),
        (dict(gamma=1.5), "gamma"),
    ],
)
def test_bad_hyperparameters_fail_before_compile(change, match):
    with pytest.raises(ppo.ConfigError, match=match):
        dataclasses.replace(ppo.PPOConfig(), **change).validate()


def test_unknown_preset_and_expert():
    from dass_mjx.presets import experts
    from experiments import train_expert

    with pytest.raises(ppo.ConfigError, match="unknown preset"):
        experts.preset_config("forward", "tpu-giant")
    with pytest.raises(ppo.ConfigError, match="unknown expert"):
        experts.preset_config("sideways", "cpu-smoke")
    assert train_expert.preset_config is experts.preset_config  # the CLI trains the library's presets


def test_gpu_presets_train_on_newton_2_and_the_paper_preset_on_the_model_files_physics():
    from dass_mjx.presets import experts

    for name in experts.EXPERTS:
        for preset in ("gpu", "gpu-small"):
            cfg = experts.preset_config(name, preset)
            assert cfg.env.solver_iterations == 2
            # the rest of the expert's env (gaits, reward) is the expert's own
            assert dataclasses.replace(cfg.env, solver_iterations=None) == experts.EXPERTS[name]
        assert experts.preset_config(name, "paper").env == experts.EXPERTS[name]
        assert experts.preset_config(name, "cpu-smoke").env.solver_iterations is None
    assert "physics" in experts.PRESETS["gpu"]  # the preset dict itself is left as it is


TINY = train.TrainConfig(
    env=env_lib.EnvConfig(gaits=("in_place",), max_steps=20),
    ppo=ppo.PPOConfig(
        num_envs=4,
        unroll_length=4,
        num_minibatches=2,
        update_epochs=1,
        actor_hidden=(16,),
        critic_hidden=(16,),
    ),
    iterations=3,
    checkpoint_every=1,
    eval_every=0,
)


def test_resume_continues_exactly_and_rejects_other_configs(tmp_path):
    """Run 3 iterations straight; run 2, resume for the 3rd: same metrics and parameters."""
    ts_full, hist_full = train.train(TINY, tmp_path / "full", progress=False)
    train.train(dataclasses.replace(TINY, iterations=2), tmp_path / "split", progress=False)
    ts_res, hist_res = train.train(TINY, tmp_path / "split", resume=True, progress=False)
    assert [h["iteration"] for h in hist_res] == [3]
    for key in ("loss", "reward", "surrogate", "value_loss"):
        assert hist_res[-1][key] == pytest.approx(hist_full[-1][key], rel=1e-5, abs=1e-6)
    for a, b in zip(jax.tree.leaves(ts_full.actor), jax.tree.leaves(ts_res.actor)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    lines = (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["iteration"] for x in lines] == [1, 2, 3]
    # A checkpoint from another config is refused with a clear error.
    other = dataclasses.replace(TINY, ppo=dataclasses.replace(TINY.ppo, actor_lr=1e-3))
    with pytest.raises(train.CheckpointMismatch, match="actor_lr"):
        train.train(other, tmp_path / "split", resume=True, progress=False)


def test_portable_checkpoint_leaves_out_the_env_state(tmp_path):
    """A portable checkpoint restores the learner exactly and starts fresh episodes from the template."""
    cfg = dataclasses.replace(TINY, iterations=2, checkpoint_env_state=False)
    ts, _ = train.train(cfg, tmp_path / "portable", progress=False)
    template = ppo.init(cfg.ppo, env_lib.make_params(cfg.env), jax.random.PRNGKey(123))
    restored = train.Run(cfg, tmp_path / "portable", resume=True).restore(template)
    assert int(restored.iteration) == 2
    for a, b in zip(
        jax.tree.leaves((ts.actor, ts.critic, ts.actor_opt, ts.normalizer)),
        jax.tree.leaves((restored.actor, restored.critic, restored.actor_opt, restored.normalizer)),
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(
        np.asarray(restored.env_state.data.qpos), np.asarray(template.env_state.data.qpos)
    )
    assert not np.array_equal(np.asarray(ts.env_state.data.qpos), np.asarray(template.env_state.data.qpos))
    # Resuming training spreads the fresh episodes over the episode length, so they do not all reach
    # the time limit (and restart) together (a full checkpoint resumes its env state as saved: the
    # split-run test above).
    resumed = train.restore_for_training(train.Run(cfg, tmp_path / "portable", resume=True), template)
    counts = np.asarray(resumed.env_state.step_count)
    assert (
        np.all(template.env_state.step_count == 0) and counts.min() >= 0 and counts.max() < cfg.env.max_steps
    )
    assert len(set(counts.tolist())) > 1
    np.testing.assert_array_equal(
        np.asarray(resumed.env_state.data.qpos), np.asarray(template.env_state.data.qpos)
    )

    # Same jit signature as a fresh state (dtypes, weak types): a resumed run reuses the compiled step.
    def signature(tree):
        return [(a.shape, a.dtype, a.weak_type) for a in map(jax.typeof, jax.tree.leaves(tree))]

    assert signature(resumed) == signature(template)


def test_stop_when_ends_training_with_a_checkpoint(tmp_path):
    """stop_when returning True (e.g. a goal met: benchmarks.time_to_walk) stops there and checkpoints."""
    cfg = dataclasses.replace(TINY, iterations=5, checkpoint_every=100)
    seen = []

    def stop_when(record):
        seen.append(record["iteration"])
        return record["iteration"] == 2

    ts, history = train.train(cfg, tmp_path / "stop", progress=False, stop_when=stop_when)
    assert seen == [1, 2] and int(ts.iteration) == 2 and [h["iteration"] for h in history] == [1, 2]
    template = ppo.init(cfg.ppo, env_lib.make_params(cfg.env), jax.random.PRNGKey(0))
    assert int(train.Run(cfg, tmp_path / "stop", resume=True).restore(template).iteration) == 2
    # Out of time after the first iteration: stop_when still sees that iteration's record (a slow
    # compile must not hide the record a caller times from).
    seen.clear()
    late = dataclasses.replace(cfg, time_budget_s=0.0)
    _, history = train.train(late, tmp_path / "late", progress=False, stop_when=stop_when)
    assert seen == [1] and [h["iteration"] for h in history] == [1]


def _cache_size(cfg: train.TrainConfig) -> int:
    """Programs of the config's train iteration in this process: compiled ahead, or by the jitted
    function itself (its fallback)."""
    jitted = train.jitted_iteration(cfg.ppo, train.make_mesh(cfg.num_devices))
    return train.compiled_iterations(jitted) + jitted._cache_size()


def test_one_compiled_iteration_serves_every_reward_guide_and_hyperparameter(tmp_path):
    """Iterations after the first, and a run with another reward, termination threshold, speed
    command, learning rates (and a schedule of the actor's), guide (another size, a schedule of its
    weight, a hook that grows it)
    reuse the first run's compiled program, and give what a program jitted for that run alone gives."""
    before, resets_before = _cache_size(TINY), ppo._reset_batch._cache_size()
    train.train(dataclasses.replace(TINY, iterations=3), tmp_path / "a", progress=False)
    after_a = _cache_size(TINY)
    assert after_a - before <= 1  # the second and third iterations compiled nothing new
    # every iteration's reset pool came from the initial state's program
    assert ppo._reset_batch._cache_size() - resets_before <= 1

    env_b = dataclasses.replace(
        TINY.env, reward=(("tracking", 0.75), ("speed", 0.25)), min_reward=0.2, speeds=(0.0,)
    )
    ppo_b = dataclasses.replace(TINY.ppo, actor_lr=6e-4, critic_lr=3e-3, gamma=0.95, dass_weight=3.0)
    cfg_b = dataclasses.replace(
        TINY, env=env_b, ppo=ppo_b, iterations=2, dass_weight_final=1.0, actor_lr_final=2e-4
    )
    obs = jax.random.normal(jax.random.PRNGKey(5), (24, env_lib.OBS_SIZE))
    guide = ppo.DassData.padded(obs[:12], jp.zeros((12, 10)))
    grown = ppo.DassData.padded(obs, 0.1 * jp.ones((24, 10)))
    hook_calls = []

    def grow(ts, record):
        hook_calls.append(record["iteration"])
        return grown

    ts_b, hist_b = train.train(cfg_b, tmp_path / "b", dass=guide, progress=False, dass_hook=grow)
    mesh = train.make_mesh(None)
    assert train.jitted_iteration(ppo_b, mesh) is train.jitted_iteration(
        TINY.ppo, mesh
    )  # one jitted function
    assert _cache_size(TINY) == after_a  # and one compiled program in it
    assert hook_calls == [1] and [h["dass_weight"] for h in hist_b] == pytest.approx([3.0, 1.0])
    assert [h["actor_lr"] for h in hist_b] == pytest.approx([6e-4, 2e-4])

    # The same two iterations through a program jitted for run B alone (its own closure and cache).
    env_params = env_lib.make_params(env_b)
    ts = ppo.init(ppo_b, env_params, jax.random.PRNGKey(cfg_b.seed))
    alone = jax.jit(ppo.make_train_iteration(ppo_b))
    for i, data in enumerate((guide, grown)):
        hp = ppo.HParams.of(ppo_b, dass_weight=(3.0, 1.0)[i], actor_lr=(6e-4, 2e-4)[i])
        fresh = ppo.reset_pool(env_params, ppo.reset_pool_key(cfg_b.seed, i), ppo_b.num_envs)
        ts, metrics = alone(env_params, hp, ts, data, fresh)
        for key in ("loss", "reward", "dass_loss"):
            assert hist_b[i][key] == pytest.approx(float(metrics[key]), rel=1e-5, abs=1e-6)
    for a, b in zip(jax.tree.leaves(ts.actor), jax.tree.leaves(ts_b.actor)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_the_iteration_compiled_beside_the_initial_state_gives_the_same_run(tmp_path, monkeypatch):
    """DASS_MJX_OVERLAP_COMPILES=1: the iteration traced from shapes and compiled in a thread while
    the env reset compiles, the evaluation traced in a thread beside the second iteration; the same
    history and evaluations, and a later run reuses the program."""
    cfg = dataclasses.replace(TINY, iterations=2, eval_every=1, eval_envs=2)
    _, plain = train.train(cfg, tmp_path / "plain", progress=False)
    monkeypatch.setenv(train.OVERLAP_COMPILES_ENV, "1")
    jitted = train.jitted_iteration(cfg.ppo, train.make_mesh(cfg.num_devices))
    before = (train.compiled_iterations(jitted), jitted._cache_size())
    _, ahead = train.train(cfg, tmp_path / "ahead", progress=False)
    after = (train.compiled_iterations(jitted), jitted._cache_size())
    assert after[0] - before[0] <= 1 and after[1] == before[1]  # compiled ahead, not by the jit
    for a, b in zip(plain, ahead, strict=True):
        for key in ("loss", "reward", "tracking", "eval/fall_rate", "eval/mean_step_tracking_reward"):
            assert a[key] == pytest.approx(b[key], rel=1e-6, abs=1e-7)
    train.train(cfg, tmp_path / "again", progress=False)
    assert (train.compiled_iterations(jitted), jitted._cache_size()) == after


def test_a_run_compiled_ahead_of_its_guide_compiles_no_iteration_of_its_own(tmp_path, monkeypatch):
    """train.compile_ahead(cfg, capacity) before the guide exists (a design iteration collecting
    it), then train(cfg) with a guide of that capacity: the program compiled ahead serves the run."""
    monkeypatch.setenv(train.OVERLAP_COMPILES_ENV, "1")
    cfg = dataclasses.replace(TINY, iterations=1, ppo=dataclasses.replace(TINY.ppo, dass_weight=1.0))
    obs = jax.random.normal(jax.random.PRNGKey(5), (12, env_lib.OBS_SIZE))
    guide = ppo.DassData.padded(obs, jp.zeros((12, 10)))
    jitted = train.jitted_iteration(cfg.ppo, train.make_mesh(cfg.num_devices))
    train.compile_ahead(cfg, guide.obs.shape[0])
    ahead = (train.compiled_iterations(jitted), jitted._cache_size())
    assert ahead[0] >= 1
    train.train(cfg, tmp_path / "run", dass=guide, progress=False)
    assert (train.compiled_iterations(jitted), jitted._cache_size()) == ahead


def test_overlapped_compiles_default_to_the_gpu_and_reject_other_values(monkeypatch):
    monkeypatch.delenv(train.OVERLAP_COMPILES_ENV, raising=False)
    assert train.overlap_compiles() is (jax.default_backend() == "gpu")
    for value, expected in (("1", True), ("0", False)):
        monkeypatch.setenv(train.OVERLAP_COMPILES_ENV, value)
        assert train.overlap_compiles() is expected
    monkeypatch.setenv(train.OVERLAP_COMPILES_ENV, "yes")
    with pytest.raises(ppo.ConfigError, match="DASS_MJX_OVERLAP_COMPILES must be 0 or 1"):
        train.overlap_compiles()


def test_init_has_no_weakly_typed_leaves():
    """The iteration's outputs are strongly typed; a weak input leaf would compile a second program."""
    ts = ppo.init(TINY.ppo, env_lib.make_params(TINY.env), jax.random.PRNGKey(0))
    weak = [
        jax.tree_util.keystr(p)
        for p, x in jax.tree_util.tree_flatten_with_path(ts)[0]
        if jax.typeof(x).weak_type
    ]
    assert weak == []


def test_dass_buffer_pads_to_a_shared_capacity_and_samples_only_valid_rows():
    small, large = (
        ppo.DassData.padded(jp.ones((3, 4)), jp.ones((3, 2))),
        ppo.DassData.padded(jp.ones((900, 4)), jp.ones((900, 2))),
    )
    assert small.obs.shape == large.obs.shape == (ppo.MIN_DASS_CAPACITY, 4) and int(small.count) == 3
    assert ppo.dass_capacity(ppo.MIN_DASS_CAPACITY + 1) == 2 * ppo.MIN_DASS_CAPACITY
    assert float(small.obs[3:].sum()) == 0.0 and float(small.obs[:3].sum()) == 12.0
    with pytest.raises(ppo.ConfigError, match="smaller than its 3 tuples"):
        ppo.DassData.padded(jp.ones((3, 4)), jp.ones((3, 2)), capacity=2)


def test_guide_weight_schedule_is_linear_and_validated():
    cfg = dataclasses.replace(
        TINY, iterations=5, ppo=dataclasses.replace(TINY.ppo, dass_weight=10.0), dass_weight_final=2.0
    )
    assert [cfg.dass_weight_at(i) for i in range(5)] == pytest.approx([10.0, 8.0, 6.0, 4.0, 2.0])
    assert dataclasses.replace(cfg, dass_weight_final=None).dass_weight_at(3) == 10.0
    with pytest.raises(ppo.ConfigError, match="dass_weight_final"):
        dataclasses.replace(cfg, dass_weight_final=-1.0).validate()


def test_actor_learning_rate_schedule_is_linear_then_flat_and_validated():
    cfg = dataclasses.replace(
        TINY, iterations=9, ppo=dataclasses.replace(TINY.ppo, actor_lr=6e-4), actor_lr_final=2e-4
    )
    assert [cfg.actor_lr_at(i) for i in (0, 4, 8)] == pytest.approx([6e-4, 4e-4, 2e-4])  # over the run
    short = dataclasses.replace(cfg, actor_lr_decay_iterations=2)
    assert [short.actor_lr_at(i) for i in range(4)] == pytest.approx([6e-4, 4e-4, 2e-4, 2e-4])
    assert dataclasses.replace(cfg, actor_lr_final=None).actor_lr_at(5) == 6e-4
    # a population member's rate starts its own schedule; its guide weight, where it sets one, stays
    hp = short.hparams_at(1, actor_lr=1e-3, dass_weight=5.0)
    assert (float(hp.actor_lr), float(hp.dass_weight)) == pytest.approx((6e-4, 5.0))
    assert float(short.hparams_at(1).actor_lr) == pytest.approx(4e-4)
    for change, named in (
        ({"actor_lr_final": 0.0}, "actor_lr_final"),
        ({"actor_lr_decay_iterations": 0}, "actor_lr_decay_iterations"),
        ({"actor_lr_final": None, "actor_lr_decay_iterations": 5}, "needs actor_lr_final"),
    ):
        with pytest.raises(ppo.ConfigError, match=named):
            dataclasses.replace(cfg, **change).validate()


def test_the_evaluation_compiled_ahead_is_traced_in_the_callers_thread(monkeypatch):
    """Only its compile runs in the background: JAX names a program's functions by what its tracing
    caches hold, so a trace beside another thread's trace gets other text in every run and the
    persistent compilation cache never finds it."""
    import threading

    from dass_mjx import evaluate as eval_lib

    threads = {}

    class Lowered:
        def compile(self):
            threads["compile"] = threading.current_thread()
            return lambda *args: {"fall_rate": jp.float32(0.25)}

    class Run:
        def lower(self, *args):
            threads["lower"] = threading.current_thread()
            return Lowered()

    monkeypatch.setattr(eval_lib, "_run", Run())
    evaluator = train.AheadEvaluator(jp.zeros(3), jp.ones(2), jax.random.PRNGKey(0), num_envs=4, steps=5)
    assert threads["lower"] is threading.current_thread()
    assert evaluator(jp.zeros(3), jp.ones(2), jax.random.PRNGKey(1)) == {"fall_rate": 0.25}
    assert threads["compile"] is not threading.current_thread()
    # Where train() overlaps compiles, it is traced in the background too, and waited for
    evaluator = train.AheadEvaluator(
        jp.zeros(3), jp.ones(2), jax.random.PRNGKey(0), num_envs=4, steps=5, trace_in_background=True
    )
    evaluator.wait_traced()
    assert threads["lower"] is not threading.current_thread()
    assert evaluator(jp.zeros(3), jp.ones(2), jax.random.PRNGKey(1)) == {"fall_rate": 0.25}


TRAIN_TWICE = textwrap.dedent("""
    import dataclasses, json, sys
    from dass_mjx import xla_cpu
    xla_cpu.configure()
    import jax
    jax.config.update("jax_compilation_cache_dir", sys.argv[2])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    sys.path.insert(0, sys.argv[3])
    from test_ppo import TINY
    from dass_mjx import train
    cfg = dataclasses.replace(TINY, iterations=4, eval_every=4, eval_envs=2, checkpoint_every=2)
    _, history = train.train(cfg, sys.argv[1], progress=False)
    print(json.dumps(history[-1]["eval/fall_rate"]))
""")


@pytest.mark.slow
def test_a_second_process_finds_every_program_in_the_persistent_cache(tmp_path):
    """With compiles overlapped and the evaluation traced in the background, a second identical
    process compiles nothing new: every program it traces has the first one's cache key."""
    cache = tmp_path / "cache"
    env = {**os.environ, train.OVERLAP_COMPILES_ENV: "1"}

    def run(name):
        out = subprocess.run(
            [sys.executable, "-c", TRAIN_TWICE, str(tmp_path / name), str(cache), str(Path(__file__).parent)],
            cwd=Path(__file__).parent.parent,
            env=env,
            capture_output=True,
            text=True,
            timeout=900,
        )
        assert out.returncode == 0, out.stderr[-3000:]
        return json.loads(out.stdout.strip().splitlines()[-1]), sorted(p.name for p in cache.iterdir())

    falls, entries = run("first")
    assert len(entries) >= 3  # the reset, the iteration and the evaluation at least
    again, entries_again = run("second")
    assert entries_again == entries and again == falls
