"""The single home of Cassie's numbers: model loading, joint layout, gains, limits, motor model.

Nothing else in the project repeats a joint index, a gain or a limit; it imports them from here.
The policy's observation blocks and action size are cassie_model.policy_layout's (re-exported by
cassie_model), which needs no MuJoCo.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path

import mujoco
import numpy as np

# The joint names the policy's observation and action are made of live with that layout (standard
# library only, for the numpy runtime); they are Cassie's names as well.
from cassie_model.policy_layout import MOTOR_NAMES, MOTOR_PARTS, OBSERVED_PASSIVE_PARTS, SIDES  # noqa: F401

MODEL_DIR = Path(__file__).resolve().parent
MODEL_XML = MODEL_DIR / "cassie.xml"

# Model variants: which geoms collide. "feet" is the training model; "full" turns every
# capsule of the legs and pelvis on against the floor (left and right legs also collide).
VARIANTS = ("feet", "full")

SPRING_PARTS = ("shin", "heel-spring")

# PD gains of the paper, per leg: hip roll, hip yaw, hip pitch, knee, foot (output side, Nm/rad).
KP_LEG = (100.0, 100.0, 88.0, 96.0, 50.0)
KD_LEG = (10.0, 10.0, 8.0, 9.6, 5.0)
KP = np.array(KP_LEG * 2)
KD = np.array(KD_LEG * 2)

# Transmission and motor figures (FACTS.md), per leg.
GEAR_LEG = (25.0, 25.0, 16.0, 16.0, 50.0)
MOTOR_TORQUE_LIMIT_LEG = (4.5, 4.5, 12.2, 12.2, 0.9)  # motor side, Nm
NO_LOAD_SPEED_RPM_LEG = (2900.0, 2900.0, 1300.0, 1300.0, 5500.0)
GEAR = np.array(GEAR_LEG * 2)
MOTOR_TORQUE_LIMIT = np.array(MOTOR_TORQUE_LIMIT_LEG * 2)
NO_LOAD_SPEED = np.array(NO_LOAD_SPEED_RPM_LEG * 2) * 2.0 * math.pi / 60.0  # motor side, rad/s
OUTPUT_TORQUE_LIMIT = MOTOR_TORQUE_LIMIT * GEAR

TOTAL_MASS = 33.3  # kg, published figure
HOME_PELVIS_HEIGHT = 1.0059301
FOOT_SITE_REST_HEIGHT = 0.0196  # m, foot site above the floor when standing (home keyframe)
HOLD_LIFT = 0.3  # m, pelvis lift of the held-in-the-air checks


class ModelError(ValueError):
    """The model file or variant asked for cannot be loaded."""


def load_mj_model(
    variant: str = "feet",
    timestep: float | None = None,
    xml_path: Path | str | None = None,
    hold_pelvis: bool = False,
    iterations: int | None = None,
    ls_iterations: int | None = None,
) -> mujoco.MjModel:
    """MuJoCo C model of Cassie. `variant` picks the collision set; `timestep`, `iterations` (the
    Newton solver's) and `ls_iterations` (its line search's) override the file's.

    hold_pelvis welds the pelvis to the world HOLD_LIFT above its home pose, feet in the air (for
    checks of the legs; qpos/qvel keep their layout, and the keyframe is lifted to match).
    """
    if variant not in VARIANTS:
        raise ModelError(f"unknown model variant {variant!r}; expected one of {VARIANTS}")
    path = Path(xml_path) if xml_path is not None else MODEL_XML
    if not path.is_file():
        raise ModelError(f"Cassie model file not found: {path}")
    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except Exception as err:  # mujoco raises ValueError with the parser's message
        raise ModelError(f"invalid Cassie model file {path}: {err}") from err
    if variant == "full":
        _enable_all_collisions(spec)
    if hold_pelvis:
        # The weld's relative pose is taken from qpos0, i.e. from the pelvis body's position.
        spec.body("cassie-pelvis").pos = [0.0, 0.0, HOME_PELVIS_HEIGHT + HOLD_LIFT]
        spec.key("home").qpos[2] = HOME_PELVIS_HEIGHT + HOLD_LIFT
        spec.add_equality(
            type=mujoco.mjtEq.mjEQ_WELD,
            name1="cassie-pelvis",
            objtype=mujoco.mjtObj.mjOBJ_BODY,
            name="pelvis-hold",
            solref=[0.005, 1.0],
        )
    if timestep is not None:
        if not timestep > 0:
            raise ModelError(f"timestep must be > 0, got {timestep}")
        spec.option.timestep = timestep
    for name, value in (("iterations", iterations), ("ls_iterations", ls_iterations)):
        if value is not None:
            if not (isinstance(value, int) and value >= 1):
                raise ModelError(f"{name} must be an integer >= 1, got {value!r}")
            setattr(spec.option, name, value)
    model = spec.compile()
    _check_layout(model, path)
    return model


def _enable_all_collisions(spec: mujoco.MjSpec) -> None:
    # Left-leg geoms collide with the floor and the right leg, never with themselves (bit 2 and 4),
    # mirroring the collision classes of the published model.
    for geom in spec.geoms:
        if geom.name == "floor":
            geom.contype, geom.conaffinity = 1, 15
            continue
        body = geom.parent.name
        if body.startswith("left"):
            geom.contype, geom.conaffinity = 2, 4
        elif body.startswith("right"):
            geom.contype, geom.conaffinity = 4, 2
        else:
            geom.contype, geom.conaffinity = 1, 0
        geom.condim = 3
    for pair in list(spec.pairs):
        spec.delete(pair)


def _check_layout(model: mujoco.MjModel, path: Path) -> None:
    missing = [n for n in MOTOR_NAMES if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) < 0]
    for name in ("cassie-pelvis",):
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) < 0:
            missing.append(name)
    for name in ("imu", "left-foot", "right-foot"):
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name) < 0:
            missing.append(f"site {name}")
    if missing:
        raise ModelError(f"{path} is not a Cassie model with the expected names; missing: {missing}")
    if model.nu != len(MOTOR_NAMES):
        raise ModelError(f"{path}: expected {len(MOTOR_NAMES)} actuators, found {model.nu}")


def load_mjx_model(
    variant: str = "feet",
    timestep: float | None = None,
    xml_path: Path | str | None = None,
    hold_pelvis: bool = False,
    iterations: int | None = None,
    ls_iterations: int | None = None,
):
    """MJX model built from the same MuJoCo C model (one source for both engines)."""
    from mujoco import mjx

    return mjx.put_model(load_mj_model(variant, timestep, xml_path, hold_pelvis, iterations, ls_iterations))


@dataclasses.dataclass(frozen=True)
class Layout:
    """Addresses of Cassie's joints, bodies and sites in qpos/qvel and the model's id tables."""

    nq: int
    nv: int
    motor_qpos: np.ndarray  # (10,) int
    motor_qvel: np.ndarray
    passive_qpos: np.ndarray  # (6,) shin, tarsus, foot per leg (observation)
    passive_qvel: np.ndarray
    spring_qpos: np.ndarray  # (4,) shin and heel spring per leg
    pelvis_body: int
    imu_site: int
    foot_sites: np.ndarray  # (2,) left, right
    foot_bodies: np.ndarray
    home_qpos: np.ndarray

    @property
    def motor_ranges(self) -> np.ndarray:
        return _motor_ranges()


def _joint_addr(model, names, which):
    ids = [model.joint(n).id for n in names]
    table = model.jnt_qposadr if which == "qpos" else model.jnt_dofadr
    return np.array([table[i] for i in ids], dtype=np.int32)


@functools.cache
def layout(xml_path: str | None = None) -> Layout:
    model = load_mj_model(xml_path=xml_path)
    passive = [f"{s}-{p}" for s in SIDES for p in OBSERVED_PASSIVE_PARTS]
    springs = [f"{s}-{p}" for s in SIDES for p in SPRING_PARTS]
    return Layout(
        nq=model.nq,
        nv=model.nv,
        motor_qpos=_joint_addr(model, MOTOR_NAMES, "qpos"),
        motor_qvel=_joint_addr(model, MOTOR_NAMES, "qvel"),
        passive_qpos=_joint_addr(model, passive, "qpos"),
        passive_qvel=_joint_addr(model, passive, "qvel"),
        spring_qpos=_joint_addr(model, springs, "qpos"),
        pelvis_body=model.body("cassie-pelvis").id,
        imu_site=model.site("imu").id,
        foot_sites=np.array([model.site(f"{s}-foot").id for s in SIDES], dtype=np.int32),
        foot_bodies=np.array([model.body(f"{s}-foot").id for s in SIDES], dtype=np.int32),
        home_qpos=model.key("home").qpos.copy(),
    )


@functools.cache
def _motor_ranges() -> np.ndarray:
    model = load_mj_model()
    return np.array([model.jnt_range[model.joint(n).id] for n in MOTOR_NAMES])


# ---------------------------------------------------------------------------------------------
# Motor model: pure functions of arrays; `xp` is numpy or jax.numpy, so MJX and numpy share them.


def torque_speed_limit(joint_velocity, xp=np):
    """Motor-side torque limit at the current speed: clip(2 tau_max (1 - |w| / w_max), 0, tau_max)."""
    motor_speed = xp.abs(joint_velocity) * GEAR
    limit = 2.0 * MOTOR_TORQUE_LIMIT * (1.0 - motor_speed / NO_LOAD_SPEED)
    return xp.clip(limit, 0.0, MOTOR_TORQUE_LIMIT)


def pd_motor_command(target, position, velocity, kp=KP, kd=KD, xp=np):
    """PD control at the sim rate -> actuator ctrl (motor-side torque), speed-limited and saturated.

    target, position, velocity: joint-side motor values (10,). The output feeds `data.ctrl` directly.
    """
    output_torque = kp * (target - position) - kd * velocity
    limit = torque_speed_limit(velocity, xp)
    return xp.clip(output_torque / GEAR, -limit, limit)


# ---------------------------------------------------------------------------------------------
# Mirror symmetry about the pelvis's sagittal (x-z) plane: legs swap; lateral position, roll and
# yaw change sign. Expressed as index permutations and signs, so mirroring is `sign * x[perm]`.


def _mirror_tables():
    model = load_mj_model()
    qpos_perm, qpos_sign = np.arange(model.nq), np.ones(model.nq)
    qvel_perm, qvel_sign = np.arange(model.nv), np.ones(model.nv)
    qpos_sign[[1, 4, 6]] = -1.0  # pelvis y; quaternion x (roll) and z (yaw)
    qvel_sign[[1, 3, 5]] = -1.0  # pelvis vy, wx, wz
    for j in range(model.njnt):
        name = model.joint(j).name
        if not name.startswith("left-"):
            continue
        k = model.joint("right-" + name[5:]).id
        qa, qb, va, vb = model.jnt_qposadr[j], model.jnt_qposadr[k], model.jnt_dofadr[j], model.jnt_dofadr[k]
        nq_j = 4 if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_BALL else 1
        nv_j = 3 if nq_j == 4 else 1
        qpos_perm[qa : qa + nq_j], qpos_perm[qb : qb + nq_j] = (
            np.arange(qb, qb + nq_j),
            np.arange(qa, qa + nq_j),
        )
        qvel_perm[va : va + nv_j], qvel_perm[vb : vb + nv_j] = (
            np.arange(vb, vb + nv_j),
            np.arange(va, va + nv_j),
        )
        part = name[5:]
        if part in ("hip-roll", "hip-yaw"):
            qpos_sign[[qa, qb]] = qvel_sign[[va, vb]] = -1.0
        elif nq_j == 4:  # ball joint of the achilles rod: (w, x, y, z) -> (w, -x, -y, z)
            qpos_sign[[qa + 1, qa + 2, qb + 1, qb + 2]] = -1.0
            qvel_sign[[va, va + 1, vb, vb + 1]] = -1.0
    return qpos_perm, qpos_sign, qvel_perm, qvel_sign


MIRROR_QPOS_PERM, MIRROR_QPOS_SIGN, MIRROR_QVEL_PERM, MIRROR_QVEL_SIGN = _mirror_tables()
# Motor vectors (positions, velocities, actions, PD targets): swap legs, negate hip roll and yaw.
MIRROR_MOTOR_PERM = np.array([5, 6, 7, 8, 9, 0, 1, 2, 3, 4])
MIRROR_MOTOR_SIGN = np.array([-1.0, -1.0, 1.0, 1.0, 1.0] * 2)
# Observed passive joints (shin, tarsus, foot per leg): swap legs only.
MIRROR_PASSIVE_PERM = np.array([3, 4, 5, 0, 1, 2])


def mirror_qpos(qpos):
    return MIRROR_QPOS_SIGN * qpos[..., MIRROR_QPOS_PERM]


def mirror_qvel(qvel):
    return MIRROR_QVEL_SIGN * qvel[..., MIRROR_QVEL_PERM]


def mirror_motor(x):
    return MIRROR_MOTOR_SIGN * x[..., MIRROR_MOTOR_PERM]
