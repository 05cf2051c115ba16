"""Stored programs (dass_mjx.program_store): the jitted function's results, read back without a
trace, keyed by what shapes them, refused when damaged, never under another trace."""

import dataclasses
import warnings

import jax
import jax.numpy as jp
import numpy as np
import pytest
from test_ppo import TINY as PPO_TINY

from dass_mjx import env as env_lib
from dass_mjx import ppo, program_store, train

TINY = dataclasses.replace(PPO_TINY, iterations=2)


@pytest.fixture
def store(tmp_path, monkeypatch):
    """The store on, in a folder of its own; this process's loaded programs dropped before and after."""
    monkeypatch.setenv(program_store.ENV, "1")
    monkeypatch.setattr(program_store, "folder", lambda: tmp_path / "programs")
    program_store.forget()
    yield tmp_path / "programs"
    program_store.forget()


def _traced_function(calls: list):
    def scaled(n, tree, x):
        calls.append(n)  # runs only while tracing
        return {"sum": tree["w"] * n + x, "parts": (x.sum(), tree["v"] - 1.0)}

    return scaled


def _args(size=3):
    tree = {"w": jp.arange(size, dtype=jp.float32), "v": jp.float32(2.0)}
    return tree, jp.ones(size, jp.float32)


def _assert_same(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_stored_program_gives_the_jitted_results_and_a_new_process_reads_it_without_a_trace(store):
    calls = []
    fun = _traced_function(calls)
    expected = jax.jit(fun, static_argnums=0)(3, *_args())
    calls.clear()
    stored = program_store.StoredJit(fun, static_argnums=(0,))
    _assert_same(stored(3, *_args()), expected)
    assert calls == [3] and len(list(store.iterdir())) == 1  # traced once, to store it
    _assert_same(stored(3, *_args()), expected)
    program_store.forget()  # as a new process: only the file is left
    again = program_store.StoredJit(fun, static_argnums=(0,))
    _assert_same(again(3, *_args()), expected)
    _assert_same(again.lower(3, *_args()).compile()(*_args()), expected)  # compiled: dynamic args only
    shapes = again.eval_shape(3, *_args())
    assert jax.tree.map(lambda s: (s.shape, s.dtype), shapes) == jax.tree.map(
        lambda s: (s.shape, s.dtype), expected
    )
    assert calls == [3]  # none of these traced it
    # Another static argument or other shapes are other programs.
    _assert_same(again(4, *_args()), jax.jit(fun, static_argnums=0)(4, *_args()))
    _assert_same(again(3, *_args(5)), jax.jit(fun, static_argnums=0)(3, *_args(5)))
    assert len(list(store.iterdir())) == 3


def test_a_program_compiled_ahead_serves_the_later_calls(store, monkeypatch):
    """compile_ahead on the arguments' shapes compiles in a background thread; the calls then run
    that program (no second compile, no second trace) and give the jitted results."""
    calls = []
    fun = _traced_function(calls)
    expected = jax.jit(fun, static_argnums=0)(3, *_args())
    calls.clear()
    stored = program_store.StoredJit(fun, static_argnums=(0,))
    jitted = stored._cache_size()  # expected's program: jax.jit shares a function's cache
    shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), _args())
    assert stored.compile_ahead(3, *shapes)
    _assert_same(stored(3, *_args()), expected)
    _assert_same(stored(3, *_args()), expected)
    assert calls == [3] and stored._cache_size() == jitted + 1
    monkeypatch.setenv(program_store.ENV, "0")
    assert not stored.compile_ahead(3, *shapes)  # a jitted function keeps nothing compiled apart


def test_the_key_holds_the_code_the_static_fields_and_the_shapes(store, monkeypatch):
    params = env_lib.make_params(env_lib.EnvConfig(gaits=("in_place",)))
    leaves_tree = jax.tree.structure((params,))
    avals = (((3,), "float32", False),)
    key = program_store.program_key("f", (2,), leaves_tree, avals)
    assert key == program_store.program_key("f", (2,), leaves_tree, avals)
    other_config = jax.tree.structure(
        (env_lib.make_params(env_lib.EnvConfig(gaits=("in_place",), max_steps=7)),)
    )
    others = {
        program_store.program_key("g", (2,), leaves_tree, avals),
        program_store.program_key("f", (3,), leaves_tree, avals),
        program_store.program_key("f", (2,), other_config, avals),
        program_store.program_key("f", (2,), leaves_tree, (((4,), "float32", False),)),
        program_store.program_key("f", (2,), leaves_tree, (((3,), "float32", True),)),
    }
    monkeypatch.setattr(program_store, "code_fingerprint", lambda: "edited source")
    others.add(program_store.program_key("f", (2,), leaves_tree, avals))
    assert key not in others and len(others) == 6


def test_a_damaged_or_foreign_file_is_traced_again_and_replaced(store):
    calls = []
    fun = _traced_function(calls)
    expected = jax.jit(fun, static_argnums=0)(3, *_args())
    program_store.StoredJit(fun, static_argnums=(0,))(3, *_args())
    (path,) = store.iterdir()
    good = path.read_bytes()
    for bad in (good[: len(good) // 2], b"not a program"):
        path.write_bytes(bad)
        program_store.forget()
        with pytest.warns(RuntimeWarning, match=r"not a readable stored program \(.*\); tracing it again"):
            _assert_same(program_store.StoredJit(fun, static_argnums=(0,))(3, *_args()), expected)
        assert path.read_bytes() != bad  # overwritten by the new trace
    with pytest.raises(program_store.ProgramStoreError, match="holds another program"):
        program_store.load(path, "another key")


def test_under_another_trace_or_switched_off_it_is_the_jitted_function(store, monkeypatch):
    calls = []
    stored = program_store.StoredJit(_traced_function(calls), static_argnums=(0,))
    tree, x = _args()
    batched = jax.vmap(lambda x: stored(2, tree, x)["sum"])(jp.stack([x, 2 * x]))
    np.testing.assert_array_equal(np.asarray(batched), np.stack([tree["w"] * 2 + x, tree["w"] * 2 + 2 * x]))
    assert not store.exists()  # nothing stored from inside a trace
    monkeypatch.setenv(program_store.ENV, "0")
    stored(2, tree, x)
    assert not store.exists() and not program_store.enabled()
    monkeypatch.setenv(program_store.ENV, "yes")
    with pytest.raises(ValueError, match="DASS_MJX_PROGRAM_STORE must be 0 or 1"):
        program_store.enabled()
    monkeypatch.delenv(program_store.ENV)
    assert program_store.enabled() is (jax.default_backend() == "gpu")


def test_init_shapes_are_the_initial_states_whether_stored_or_traced(store, monkeypatch):
    env_params = env_lib.program_params(env_lib.make_params(TINY.env))
    key = jax.random.PRNGKey(0)
    real = jax.eval_shape(lambda k: ppo.init(TINY.ppo, env_params, k), key)
    described = lambda tree: jax.tree.map(lambda s: (s.shape, s.dtype, s.weak_type), tree)  # noqa: E731
    assert described(ppo.init_shapes(TINY.ppo, env_params, key)) == described(real)  # stored
    monkeypatch.setenv(program_store.ENV, "0")
    assert described(ppo.init_shapes(TINY.ppo, env_params, key)) == described(real)  # traced


@pytest.mark.slow  # six MJX programs compiled twice: minutes on 2 cores
def test_a_run_from_stored_programs_is_the_plain_run_and_a_warm_start_traces_none(
    store, tmp_path, monkeypatch
):
    """train() with a guide and an evaluation, its iteration, initial state, reset pools and
    evaluation from the store (the first two compiled ahead): the plain run's history; run again as a new process would, none of
    those programs is traced (only the stored text's call of them)."""
    cfg = dataclasses.replace(
        TINY, eval_every=2, eval_envs=2, ppo=dataclasses.replace(TINY.ppo, dass_weight=1.0)
    )
    obs = jax.random.normal(jax.random.PRNGKey(5), (12, env_lib.OBS_SIZE))
    guide = ppo.DassData.padded(obs, jp.zeros((12, 10)))
    monkeypatch.setenv(program_store.ENV, "0")
    _, plain = train.train(cfg, tmp_path / "plain", dass=guide, progress=False)
    monkeypatch.setenv(program_store.ENV, "1")
    monkeypatch.setenv(train.OVERLAP_COMPILES_ENV, "1")  # and compiled ahead, as a design iteration does
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # every program stored, none refused
        train.compile_ahead(cfg, guide.obs.shape[0])
        ahead = ppo._reset_batch._cache_size()
        assert ahead >= 1
        _, stored = train.train(cfg, tmp_path / "stored", dass=guide, progress=False)
    assert ppo._reset_batch._cache_size() == ahead  # the reset compiled ahead served the run
    monkeypatch.delenv(train.OVERLAP_COMPILES_ENV)
    names = {p.name.split("-")[0] for p in store.iterdir()}
    assert {"reset_batch", "init_learner", "make_train_iteration.iteration", "run"} <= names
    program_store.forget()
    traced = []

    def on_event(event, duration, fun_name=None, **_):
        if event.endswith("jaxpr_trace_duration"):
            traced.append(fun_name)

    jax.monitoring.register_event_duration_secs_listener(on_event)
    try:
        _, warm = train.train(cfg, tmp_path / "warm", dass=guide, progress=False)
    finally:
        jax.monitoring.unregister_event_duration_listener(on_event)
    assert not {"iteration", "_reset_batch", "_init_learner", "_run"} & set(traced), traced
    assert "eval/fall_rate" in plain[-1]
    for a, b, c in zip(plain, stored, warm, strict=True):
        for key in (
            "loss",
            "reward",
            "tracking",
            "dass_loss",
            "eval/fall_rate",
            "eval/mean_step_tracking_reward",
        ):
            if key in a:
                assert a[key] == pytest.approx(b[key], rel=1e-6, abs=1e-7) and b[key] == c[key]
