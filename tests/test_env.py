"""Behaviour of the Cassie env: determinism, vmap, reward, termination, mirror, perturbations, NaN."""

import dataclasses

import jax
import jax.extend
import jax.numpy as jp
import numpy as np
import pytest

import cassie_model as cm
from dass_mjx import env as E
from dass_mjx import reference as R
from dass_mjx import rewards

L = cm.layout()


@pytest.fixture(scope="module")
def params():
    return E.make_params(E.EnvConfig(gaits=("forward",), speed_range=(0.4, 0.4), random_yaw=True))


@pytest.fixture(scope="module")
def run(params):
    """Jitted vmapped step over a small batch: one compile shared by the tests."""
    reset = jax.jit(jax.vmap(E.reset, in_axes=(None, 0)))
    step = jax.jit(jax.vmap(E.step, in_axes=(None, 0, 0)))
    return reset, step


def test_obs_layout_and_reset_from_reference(params, run):
    reset, _ = run
    s = reset(params, jax.random.split(jax.random.PRNGKey(0), 4))
    assert s.obs.shape == (4, E.OBS_SIZE)
    assert np.all(np.isfinite(np.asarray(s.obs)))
    # Reference state initialization: the pelvis starts at the reference height, upright.
    np.testing.assert_allclose(np.asarray(s.data.qpos[:, 2]), 1.0, atol=1e-3)
    assert len(set(np.asarray(s.phase).tolist())) > 1  # random phases


def test_determinism_and_vmap_equals_single(params, run):
    reset, step = run
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    actions = 0.05 * jax.random.normal(jax.random.PRNGKey(2), (4, 10))
    s1 = step(params, reset(params, keys), actions)
    s2 = step(params, reset(params, keys), actions)
    np.testing.assert_array_equal(np.asarray(s1.data.qpos), np.asarray(s2.data.qpos))
    single_reset, single_step = jax.jit(E.reset), jax.jit(E.step)
    s_single = single_step(params, single_reset(params, keys[2]), actions[2])
    # Same math, other XLA batch shapes: float32 reduction order differs, and the Newton solver
    # (4 iterations, not converged to round-off at contact) carries that into ~1e-3 of the state
    # after 15 substeps; far below the policy's own action noise (0.135 rad).
    np.testing.assert_allclose(np.asarray(s1.data.qpos[2]), np.asarray(s_single.data.qpos), atol=5e-3)
    np.testing.assert_allclose(float(s1.reward[2]), float(s_single.reward), atol=2e-3)
    assert int(s1.phase[2]) == int(s_single.phase)


def _inputs_from_reference(params, phase, joint_error=0.0):
    q, v = E.reference_state(params, jp.float32(0.4), phase, 0, jp.float32(0.3), jp.zeros(2))
    noisy = q.at[L.motor_qpos].add(joint_error)
    return rewards.RewardInputs(
        qpos=noisy,
        qvel=v,
        ref_qpos=q,
        ref_qvel=v,
        yaw=jp.float32(0.3),
        speed=jp.float32(0.4),
        motor_accel=jp.zeros(10),
        touchdown=jp.zeros(2, bool),
        swing_apex=jp.zeros(2),
        cycle_end=jp.bool_(False),
        cycle_lift=jp.zeros(2),
    )


def test_tracking_reward_maximal_on_reference_and_falls_with_error(params):
    r = [float(rewards.tracking(_inputs_from_reference(params, 5, e))) for e in (0.0, 0.05, 0.1, 0.2)]
    # Playing the reference back gives the maximal reward (vz of the reference is ~0).
    assert r[0] == pytest.approx(1.0, abs=1e-3)
    assert r[0] > r[1] > r[2] > r[3]


def test_speed_reward_peaks_at_the_command_in_the_heading_frame(params):
    x = _inputs_from_reference(params, 5)  # heading yaw 0.3, command 0.4 m/s

    def at(vx, vy=0.0):  # velocity given in the heading frame, rotated into the world
        c, s = np.cos(0.3), np.sin(0.3)
        return float(
            rewards.speed(x.replace(qvel=x.qvel.at[0:2].set(jp.array([c * vx - s * vy, s * vx + c * vy]))))
        )

    assert at(0.4) == pytest.approx(1.0, abs=1e-5)
    assert at(0.3) == pytest.approx(np.exp(-0.01 / rewards.SPEED_KERNEL), rel=1e-4)
    assert at(0.2) < 0.5 < at(0.3)  # sharp enough to tell 0.2 m/s apart, unlike the velocity term
    assert rewards.velocity(x.replace(qvel=x.qvel.at[0:2].set(0.0))) > 0.8
    assert at(0.5) == pytest.approx(at(0.3), rel=1e-4) and at(0.4, 0.1) == pytest.approx(at(0.3), rel=1e-4)


def test_mirror_twice_is_identity_and_matches_half_cycle(params):
    o = jax.random.normal(jax.random.PRNGKey(3), (E.ROBOT_OBS_SIZE,))
    np.testing.assert_allclose(E.mirror_robot_observation(E.mirror_robot_observation(o)), o, atol=1e-7)
    a = jax.random.normal(jax.random.PRNGKey(4), (10,))
    np.testing.assert_allclose(cm.mirror_motor(cm.mirror_motor(a)), a)
    # The mirrored reference at phase p is the reference at phase p + 14.
    g = params.ref_qpos[0]
    for p in (0, 5, 13):
        np.testing.assert_allclose(np.asarray(cm.mirror_qpos(g[p]))[2:], np.asarray(g[p + 14])[2:], atol=1e-4)
    v = params.ref_qvel[0]
    np.testing.assert_allclose(np.asarray(cm.mirror_qvel(v[3]))[2:], np.asarray(v[17])[2:], atol=1e-3)


def test_mirrored_observation_of_reference_state(params):
    """At phase p + 14 the policy sees (mirrored) what it sees at phase p: one half-cycle policy."""
    obs = []
    for p in (3, 17):
        q, v = E.reference_state(params, jp.float32(0.4), p, 0, jp.float32(0.0), jp.zeros(2))
        robot = E.robot_observation(q, v, jp.zeros(3), jp.float32(0.0))
        obs.append(np.asarray(E.observe(params, robot, p, 0, jp.float32(0.0), jp.zeros(2), jp.float32(0.4))))
    np.testing.assert_allclose(obs[0], obs[1], atol=2e-3)


def test_terminations(params, run):
    reset, step = run
    s = reset(params, jax.random.split(jax.random.PRNGKey(5), 4))
    # Height below 0.4 m ends the episode.
    low = s.replace(data=s.data.replace(qpos=s.data.qpos.at[:, 2].set(0.3)))
    assert bool(jp.all(step(params, low, jp.zeros((4, 10))).done))
    # The time limit ends it as a truncation.
    late = s.replace(step_count=jp.full(4, params.cfg.max_steps - 1, jp.int32))
    out = step(params, late, jp.zeros((4, 10)))
    assert bool(jp.all(out.done)) and bool(jp.all(out.truncated | (out.reward < 0.3)))
    # A large action makes the step reward drop below 0.3.
    bad = step(params, s, jp.ones((4, 10)))
    assert bool(jp.all(bad.done[bad.reward < 0.3]))


def test_nan_is_contained_and_resets(params, run):
    reset, _ = run
    s = reset(params, jax.random.split(jax.random.PRNGKey(6), 4))
    poisoned = s.replace(data=s.data.replace(qvel=s.data.qvel.at[0, 0].set(jp.nan)))
    out = jax.jit(jax.vmap(E.step_autoreset, in_axes=(None, 0, 0)))(params, poisoned, jp.zeros((4, 10)))
    assert bool(out.done[0]) and int(out.nan_resets[0]) == 1 and np.all(np.asarray(out.nan_resets[1:]) == 0)
    assert np.all(np.isfinite(np.asarray(out.obs))) and np.all(np.isfinite(np.asarray(out.data.qpos)))
    assert int(out.step_count[0]) == 0  # env 0 restarted
    assert np.all(np.asarray(out.step_count[1:]) == 1)  # the others stepped on


def test_an_ended_episode_starts_from_its_reset_pool_state(params, run):
    """step_autoreset with states reset ahead (PPO's reset pool): the robot whose episode ended
    starts from its pool state, with the ended episode's return kept; the others step on as step does."""
    reset, step = run
    s = reset(params, jax.random.split(jax.random.PRNGKey(8), 4))
    s = s.replace(data=s.data.replace(qpos=s.data.qpos.at[0, 2].set(0.3)))  # env 0 ends: too low
    fresh = reset(params, jax.random.split(jax.random.PRNGKey(9), 4))
    action = jp.zeros((4, 10))
    out = jax.jit(jax.vmap(E.step_autoreset, in_axes=(None, 0, 0, 0)))(params, s, action, fresh)
    plain = step(params, s, action)
    assert np.asarray(out.done).tolist() == [True, False, False, False]
    np.testing.assert_array_equal(np.asarray(out.obs[0]), np.asarray(fresh.obs[0]))
    np.testing.assert_array_equal(np.asarray(out.data.qpos[0]), np.asarray(fresh.data.qpos[0]))
    assert float(out.task.speed[0]) == float(fresh.task.speed[0]) and int(out.step_count[0]) == 0
    assert int(out.episodes_done[0]) == int(s.episodes_done[0]) + 1
    assert float(out.last_return[0]) == pytest.approx(float(plain.episode_return[0]))
    np.testing.assert_array_equal(np.asarray(out.obs[1:]), np.asarray(plain.obs[1:]))
    assert np.all(np.asarray(out.step_count[1:]) == 1)


def test_push_and_mass_perturbations(params, run):
    reset, _ = run
    task = E.default_task(params, 0.4).replace(push_force=jp.float32(50.0), push_period=jp.float32(3.0))
    # One robot of the shared compiled reset, given the push task (eager, an MJX reset took 2 minutes here).
    s = jax.tree.map(lambda x: x[0], reset(params, jax.random.split(jax.random.PRNGKey(7), 4))).replace(
        task=task
    )
    f_off = E._push_force(params, s, 1.0)
    f_on = E._push_force(params, s, 3.1)
    assert float(jp.abs(f_off).sum()) == 0.0
    assert float(jp.linalg.norm(f_on[L.pelvis_body, :3])) == pytest.approx(50.0, rel=1e-5)
    heavy = E._model_for(params, task.replace(pelvis_mass_scale=jp.float32(1.2)))
    ratio = heavy.body_mass[L.pelvis_body] / params.model.body_mass[L.pelvis_body]
    assert float(ratio) == pytest.approx(1.2, rel=1e-6)


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(gaits=("forward",), speed_range=(0.0, 1.0)), "outside the gaits' speed range"),
        (dict(reward=(("tracking", 1.0), ("nope", 1.0))), "unknown term 'nope'"),
        (dict(reward=()), "reward: at least one"),
        (dict(push_duration=-0.1), "push_duration must be >= 0"),
        (dict(gaits=("sideways",)), "unknown gait"),
        (dict(obs_delay_ms=20.0), "obs_delay_ms"),
        (dict(solver_iterations=0), "solver_iterations must be an integer >= 1"),
        (dict(ls_iterations=2.5), "ls_iterations must be an integer >= 1"),
    ],
)
def test_bad_env_config_is_rejected(change, match):
    with pytest.raises(E.ConfigError, match=match):
        dataclasses.replace(E.EnvConfig(), **change).validate()


def test_reference_speed_scaling(params):
    q0, _ = E.reference_state(params, jp.float32(0.8), 0, 0, jp.float32(0.0), jp.zeros(2))
    q1, v1 = E.reference_state(params, jp.float32(0.8), 0, 1, jp.float32(0.0), jp.zeros(2))
    assert float(q1[0] - q0[0]) == pytest.approx(0.8 * R.CYCLE_TIME, rel=1e-5)
    assert float(jp.mean(params.ref_qvel[0, :, 0])) * 2 == pytest.approx(0.8, rel=0.05)


def test_brax_adapter_steps_like_the_functional_env(params):
    from dass_mjx.brax_adapter import CassieBraxEnv

    brax_env = CassieBraxEnv(params.cfg)
    key = jax.random.PRNGKey(9)
    s = jax.jit(brax_env.reset)(key)
    native = jax.jit(E.reset)(params, key)
    # Same function, compiled separately: float32 rounding differs in the accelerometer (~1e-5).
    np.testing.assert_allclose(np.asarray(s.obs), np.asarray(native.obs), atol=1e-4)
    assert brax_env.observation_size == E.OBS_SIZE and brax_env.action_size == 10
    s2 = jax.jit(brax_env.step)(s, jp.zeros(10))
    assert s2.obs.shape == (E.OBS_SIZE,) and np.isfinite(float(s2.reward)) and "truncation" in s2.info


def test_foot_lift_penalizes_each_foot_short_of_the_height_once_per_cycle(params):
    x = _inputs_from_reference(params, 5).replace(cycle_lift=jp.array([0.05, 0.25]))
    assert float(rewards.foot_lift(x)) == 0.0  # mid-cycle: nothing
    end = x.replace(cycle_end=jp.bool_(True))
    assert float(rewards.foot_lift(end)) == pytest.approx(-0.15)  # only the low foot, by its shortfall
    assert float(rewards.foot_lift(end.replace(cycle_lift=jp.zeros(2)))) == pytest.approx(
        -0.4
    )  # standing pays in full
    assert (
        float(rewards.foot_lift(end.replace(cycle_lift=jp.full(2, jp.inf)))) == 0.0
    )  # a cycle entered mid-way


def test_foot_lift_reward_is_paid_at_each_cycle_end_from_the_cycles_highest_point(params, run):
    """Stepped with foot_lift as the whole reward: cycle_lift is unjudged (inf) in the cycle a reset
    enters, 0 after each cycle's last step, and rises with the feet in between (never below their
    height at the end of a control step); the reward is 0 except at the end of a judged cycle,
    where it is minus the feet's shortfall from 20 cm, at most that of the cycle's last state."""
    reset, step = run
    lift_params = E.make_params(
        dataclasses.replace(params.cfg, reward=(("foot_lift", 1.0),), min_reward=None)
    )
    s = reset(lift_params, jax.random.split(jax.random.PRNGKey(9), 4))
    assert np.all(np.isinf(np.asarray(s.cycle_lift)))
    judged, prev, paid = np.zeros(4, bool), np.asarray(s.cycle_lift), 0
    for _ in range(2 * E.PHASES + 1):  # two cycle ends each: the first unjudged, the second paid
        cycle = np.asarray(s.cycle)
        s = step(lift_params, s, jp.zeros((4, 10)))
        lift, reward, ended = np.asarray(s.cycle_lift), np.asarray(s.reward), np.asarray(s.cycle) != cycle
        heights = np.asarray(jax.vmap(E.foot_heights)(s.data))
        np.testing.assert_array_equal(lift[ended], 0.0)
        np.testing.assert_array_equal(reward[~(ended & judged)], 0.0)
        short = lift_params.cfg.clearance_height - np.maximum(prev, heights)  # the cycle's max is no lower
        bound = np.maximum(short, 0.0).sum(axis=1)
        paid += int(np.sum(ended & judged))
        assert np.all(reward[ended & judged] < 0) and np.all(
            -reward[ended & judged] <= bound[ended & judged] + 1e-6
        )
        going = ~ended & judged
        assert np.all(lift[going] >= prev[going]) and np.all(lift[going] >= heights[going] - 1e-6)
        assert np.all(np.isinf(lift[~ended & ~judged]))
        judged |= ended
        prev = lift
    assert judged.all() and paid >= 4


def _forward_calls(jaxpr) -> list:
    """The jaxprs of every jit(forward) call in a program, at any depth."""
    found = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name in ("pjit", "jit") and eqn.params.get("name") == "forward":
            found.append(eqn.params["jaxpr"])
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            found += _forward_calls(sub)
    return found


def test_the_env_physics_is_mjx_step_bitwise_and_is_traced_once(params):
    """env steps with forward + integrator behind jit, so that every program shares one trace of
    MJX's forward; the states are exactly mjx.step's."""
    from mujoco import mjx

    model = params.model
    data = mjx.make_data(model).replace(qpos=model.qpos0, ctrl=jp.full(model.nu, 0.3))
    ours, theirs = data, data
    for _ in range(5):
        ours, theirs = E._physics_step(model, ours), jax.jit(mjx.step)(model, theirs)
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(theirs)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    key = jax.random.PRNGKey(0)
    state = E.reset(params, key)
    in_reset = _forward_calls(jax.make_jaxpr(lambda k: E.reset(params, k))(key).jaxpr)
    in_step = _forward_calls(
        jax.make_jaxpr(lambda s: E.step(params, s, jp.zeros(cm.ACTION_SIZE)))(state).jaxpr
    )
    assert len(in_reset) == 1 and in_step and all(f is in_reset[0] for f in in_step)


def test_solver_iterations_reach_the_mjx_model_and_default_to_the_model_files():
    default = E.make_params(E.EnvConfig())
    cheap = E.make_params(E.EnvConfig(solver_iterations=2, ls_iterations=4, sim_dt=0.0025))
    assert (int(default.model.opt.iterations), int(default.model.opt.ls_iterations)) == (4, 8)
    assert (int(cheap.model.opt.iterations), int(cheap.model.opt.ls_iterations)) == (2, 4)
    assert cheap.substeps == 12 and default.substeps == 15
