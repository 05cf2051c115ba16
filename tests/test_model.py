"""Checks of the Cassie model and robot.py: sizes, layout, physics sanity in MuJoCo C, MJX agreement,
motor model, mirror tables, loader errors and collision variants.

Only one MJX program is compiled (module fixture `mjx_vs_c`, ~20 s on CPU); the rest is MuJoCo C.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from benchmarks.common import home_data, simulate
from cassie_model import robot
from cassie_model.robot import ModelError

DT = 0.002


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return robot.load_mj_model()


@pytest.fixture(scope="module")
def lay() -> robot.Layout:
    return robot.layout()


# ---------------------------------------------------------------------------------------------
# Sizes and layout


def test_sizes_and_mass(model):
    assert mujoco.mj_getTotalmass(model) == pytest.approx(robot.TOTAL_MASS, abs=0.5)
    assert (model.nq, model.nv, model.nu, model.neq) == (35, 32, 10, 4)
    assert model.opt.timestep == DT
    assert model.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON and model.opt.iterations == 4


def test_mjx_put_model_builds(model):
    mx = mjx.put_model(model)
    assert (mx.nq, mx.nv, mx.nu) == (model.nq, model.nv, model.nu)


def test_layout_matches_joint_names(model, lay):
    def qposadr(name):
        return model.jnt_qposadr[model.joint(name).id]

    def dofadr(name):
        return model.jnt_dofadr[model.joint(name).id]

    assert (lay.nq, lay.nv) == (model.nq, model.nv)
    assert lay.motor_qpos[robot.MOTOR_NAMES.index("left-knee")] == qposadr("left-knee")
    assert list(lay.motor_qpos) == [qposadr(n) for n in robot.MOTOR_NAMES]
    assert list(lay.motor_qvel) == [dofadr(n) for n in robot.MOTOR_NAMES]
    passive = [f"{s}-{p}" for s in robot.SIDES for p in robot.OBSERVED_PASSIVE_PARTS]
    assert list(lay.passive_qpos) == [qposadr(n) for n in passive]
    assert list(lay.passive_qvel) == [dofadr(n) for n in passive]
    assert list(lay.spring_qpos) == [qposadr(f"{s}-{p}") for s in robot.SIDES for p in robot.SPRING_PARTS]
    assert model.body(lay.pelvis_body).name == "cassie-pelvis"
    assert model.site(lay.imu_site).name == "imu"
    assert [model.site(i).name for i in lay.foot_sites] == ["left-foot", "right-foot"]
    assert [model.body(i).name for i in lay.foot_bodies] == ["left-foot", "right-foot"]
    np.testing.assert_array_equal(lay.home_qpos, model.key("home").qpos)
    # Actuator i drives motor joint i, with the gear robot.py uses.
    for i, name in enumerate(robot.MOTOR_NAMES):
        assert model.actuator_trnid[i, 0] == model.joint(name).id
    np.testing.assert_allclose(model.actuator_gear[:, 0], robot.GEAR)


# ---------------------------------------------------------------------------------------------
# Physics in MuJoCo C


def test_pd_hold_in_the_air():
    held = robot.load_mj_model(hold_pelvis=True)
    out = simulate(held, seconds=2.0, pd_hold=True)
    assert out["finite"]
    assert out["motor_error"] < 0.05  # rad; measured 0.041 (steady-state error of P gains vs gravity)
    assert out["settled_closure"] < 1e-3  # m; measured 0.1 mm
    assert out["pelvis_height"] == pytest.approx(robot.HOME_PELVIS_HEIGHT + robot.HOLD_LIFT, abs=0.01)


def test_drop_without_control(model):
    out = simulate(model, seconds=0.5, pd_hold=False)
    assert out["finite"]
    assert out["max_closure"] < 5e-3  # m, through the impact; measured 3.4 mm


# ---------------------------------------------------------------------------------------------
# MJX against MuJoCo C

NSTEP_COMPARE = 100


@pytest.fixture(scope="module")
def mjx_vs_c(model, lay):
    """Both engines from the home keyframe for 100 steps with the same (PD hold) controls: the C
    run computes them from its state, MJX replays them open loop. Returns per-step states."""
    data = home_data(model)
    dx = mjx.put_data(model, data)  # same starting state, before stepping C
    target = data.qpos[lay.motor_qpos].copy()
    ctrls, qpos_c, qvel_c = [], [], []
    for _ in range(NSTEP_COMPARE):
        data.ctrl[:] = robot.pd_motor_command(target, data.qpos[lay.motor_qpos], data.qvel[lay.motor_qvel])
        ctrls.append(data.ctrl.copy())
        mujoco.mj_step(model, data)
        qpos_c.append(data.qpos.copy())
        qvel_c.append(data.qvel.copy())

    mx = mjx.put_model(model)

    def step(d, ctrl):
        d = mjx.step(mx, d.replace(ctrl=ctrl))
        return d, (d.qpos, d.qvel)

    _, (qpos_x, qvel_x) = jax.jit(lambda d, c: jax.lax.scan(step, d, c))(dx, jnp.asarray(np.array(ctrls)))
    return np.array(qpos_c), np.array(qvel_c), np.asarray(qpos_x), np.asarray(qvel_x)


def test_mjx_matches_mujoco_c(mjx_vs_c, lay):
    qpos_c, qvel_c, qpos_x, qvel_x = mjx_vs_c
    assert np.isfinite(qpos_x).all() and np.isfinite(qvel_x).all()
    assert np.abs(qpos_c).max() > 0 and np.abs(qvel_c[-1]).max() > 0.5  # the robot did move
    # Tolerances. MJX runs float32 (eps 1.2e-7) and its Newton solver stops after 4 iterations at
    # a slightly different point than C's (MJX in float64 still differs by ~2e-5 qpos, 4e-4 qvel).
    # Stiff, light parts amplify round-off: the heel spring (1250 Nm/rad) is the worst dof,
    # measured 0.034 rad/s at step 100; pelvis and motor dofs 0.007 rad/s; qpos 1.5e-4 over all
    # steps. The bounds are 3-4x the measurements, far below anything a policy would notice.
    assert np.abs(qpos_x - qpos_c).max() < 5e-4
    assert np.abs(qvel_x - qvel_c).max() < 0.1
    main_dofs = np.concatenate([np.arange(6), lay.motor_qvel])  # pelvis and motors
    assert np.abs(qvel_x - qvel_c)[:, main_dofs].max() < 0.03


# ---------------------------------------------------------------------------------------------
# Motor model


def test_motor_model_numpy_and_jax_agree():
    rng = np.random.default_rng(0)
    target, pos = rng.uniform(-1, 1, (2, 64, 10))
    vel = rng.uniform(-30, 30, (64, 10))
    np_out = robot.pd_motor_command(target, pos, vel)
    jax_out = robot.pd_motor_command(jnp.asarray(target), jnp.asarray(pos), jnp.asarray(vel), xp=jnp)
    np.testing.assert_allclose(np.asarray(jax_out), np_out, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        np.asarray(robot.torque_speed_limit(jnp.asarray(vel), xp=jnp)),
        robot.torque_speed_limit(vel),
        rtol=1e-5,
        atol=1e-5,
    )


def test_motor_model_saturates_at_torque_limit():
    zero = np.zeros(10)
    big = robot.pd_motor_command(zero + 10.0, zero, zero)  # huge error, at rest
    np.testing.assert_allclose(big, robot.MOTOR_TORQUE_LIMIT)
    np.testing.assert_allclose(robot.pd_motor_command(zero - 10.0, zero, zero), -robot.MOTOR_TORQUE_LIMIT)
    small = robot.pd_motor_command(zero + 1e-3, zero, zero)  # unsaturated: kp * e / gear
    np.testing.assert_allclose(small, robot.KP * 1e-3 / robot.GEAR)


def test_torque_limit_vanishes_at_no_load_speed():
    no_load_joint_speed = robot.NO_LOAD_SPEED / robot.GEAR
    for v in (no_load_joint_speed, -no_load_joint_speed, 1.5 * no_load_joint_speed):
        np.testing.assert_allclose(robot.torque_speed_limit(v), 0.0, atol=1e-12)
        np.testing.assert_allclose(
            robot.pd_motor_command(np.full(10, 10.0), np.zeros(10), v), 0.0, atol=1e-12
        )
    # Half the no-load speed is the knee of clip(2 tau_max (1 - |w|/w_max), 0, tau_max).
    np.testing.assert_allclose(robot.torque_speed_limit(0.5 * no_load_joint_speed), robot.MOTOR_TORQUE_LIMIT)
    np.testing.assert_allclose(
        robot.torque_speed_limit(0.75 * no_load_joint_speed), 0.5 * robot.MOTOR_TORQUE_LIMIT
    )


# ---------------------------------------------------------------------------------------------
# Mirror tables


def test_mirror_is_an_involution(model):
    rng = np.random.default_rng(1)
    q, v, u = rng.normal(size=model.nq), rng.normal(size=model.nv), rng.normal(size=10)
    np.testing.assert_array_equal(robot.mirror_qpos(robot.mirror_qpos(q)), q)
    np.testing.assert_array_equal(robot.mirror_qvel(robot.mirror_qvel(v)), v)
    np.testing.assert_array_equal(robot.mirror_motor(robot.mirror_motor(u)), u)


def test_home_keyframe_is_mirror_symmetric(lay):
    home = lay.home_qpos
    assert np.abs(robot.mirror_qpos(home) - home).max() < 0.02
    motors = home[lay.motor_qpos]
    assert np.abs(robot.mirror_motor(motors) - motors).max() < 0.02


# ---------------------------------------------------------------------------------------------
# Loader errors


def test_unknown_variant_raises():
    with pytest.raises(ModelError, match="unknown model variant 'nope'"):
        robot.load_mj_model("nope")


def test_missing_file_raises(tmp_path):
    with pytest.raises(ModelError, match="model file not found"):
        robot.load_mj_model(xml_path=tmp_path / "missing.xml")


def test_invalid_xml_raises(tmp_path):
    broken = tmp_path / "broken.xml"
    broken.write_text("<mujoco><worldbody><body name='x'></worldbody>")  # unclosed body
    with pytest.raises(ModelError, match="invalid Cassie model file"):
        robot.load_mj_model(xml_path=broken)


def test_non_cassie_model_raises(tmp_path):
    other = tmp_path / "box.xml"
    other.write_text("<mujoco><worldbody><geom type='box' size='1 1 1'/></worldbody></mujoco>")
    with pytest.raises(ModelError, match="not a Cassie model"):
        robot.load_mj_model(xml_path=other)


# ---------------------------------------------------------------------------------------------
# Collision variants


def _contact_bodies(model: mujoco.MjModel) -> set[str]:
    """Bodies touching anything with the pelvis lowered to 0.35 m (legs folded into the floor)."""
    data = home_data(model)
    data.qpos[2] = 0.35
    mujoco.mj_forward(model, data)
    names = {
        model.body(model.geom_bodyid[g]).name for c in data.contact[: data.ncon] for g in (c.geom1, c.geom2)
    }
    return names - {"world"}


def test_feet_variant_collides_only_feet(model):
    assert model.npair == 2
    assert not (model.geom_contype | model.geom_conaffinity).any()  # only the explicit pairs
    assert _contact_bodies(model) == {"left-foot", "right-foot"}


def test_full_variant_collides_legs():
    full = robot.load_mj_model("full")
    assert full.npair == 0
    bodies = _contact_bodies(full)
    assert {"left-foot", "right-foot", "left-shin", "right-shin", "left-tarsus", "right-tarsus"} <= bodies
