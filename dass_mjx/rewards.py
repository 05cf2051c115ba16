"""Reward terms. A reward is a weighted sum of named terms, chosen by config, so each design
iteration can redefine the reward completely: EnvConfig(reward=(("stable_pelvis", 1.0),)).
"""

from __future__ import annotations

import jax
import jax.numpy as jp
import numpy as np
from flax import struct

import cassie_model as cm
from dass_mjx.geometry import quat_mul, quat_yaw, wrap_angle, yaw_quat

_L = cm.layout()
# Joint-error weights of the 2019 tracking reward, per leg: hip roll, yaw, pitch, knee, foot.
TRACKING_JOINT_WEIGHTS = np.array([0.15, 0.15, 0.1, 0.05, 0.05] * 2)
# Scale of the joint-acceleration reward: exp(-scale * sum qdd^2). Walking gaits show motor
# accelerations of tens of rad/s^2; this scale gives about 0.5 for an rms of 80 rad/s^2.
JOINT_ACCEL_SCALE = 1e-5
# Width of the speed-tracking kernel, (m/s)^2: 0.1 m/s off the command gives 0.82, 0.2 m/s 0.45.
SPEED_KERNEL = 0.05


@struct.dataclass
class RewardInputs:
    qpos: jax.Array
    qvel: jax.Array
    ref_qpos: jax.Array
    ref_qvel: jax.Array
    yaw: jax.Array  # target heading
    speed: jax.Array  # commanded forward speed
    motor_accel: jax.Array  # (10,) over the last control step
    touchdown: jax.Array  # (2,) feet that landed in this control step after a swing
    swing_apex: jax.Array  # (2,) highest foot height of the current/last swing
    cycle_end: jax.Array  # a gait cycle ended with this control step
    cycle_lift: jax.Array  # (2,) highest foot height over the gait cycle so far (inf: not judged)
    clearance_height: jax.Array | float = 0.2


def _heading_velocity(x: RewardInputs):
    c, s = jp.cos(x.yaw), jp.sin(x.yaw)
    vx, vy = x.qvel[0], x.qvel[1]
    return c * vx + s * vy, -s * vx + c * vy


def _orientation_error(x: RewardInputs):
    """qx^2 + qy^2 of the orientation relative to the heading, plus the squared yaw error."""
    rel = quat_mul(yaw_quat(-x.yaw), x.qpos[3:7])
    return rel[1] ** 2 + rel[2] ** 2 + wrap_angle(quat_yaw(x.qpos[3:7]) - x.yaw) ** 2


def tracking(x: RewardInputs):
    """2019 tracking reward: 0.5 exp(-J) + 0.3 exp(-C) + 0.2 exp(-10 O)."""
    err = x.ref_qpos[_L.motor_qpos] - x.qpos[_L.motor_qpos]
    joint = 30.0 * jp.sum(TRACKING_JOINT_WEIGHTS * err**2)
    com = (x.qpos[0] - x.ref_qpos[0]) ** 2 + (x.qpos[1] - x.ref_qpos[1]) ** 2 + x.qvel[2] ** 2
    return 0.5 * jp.exp(-joint) + 0.3 * jp.exp(-com) + 0.2 * jp.exp(-10.0 * _orientation_error(x))


def _velocity_error(x: RewardInputs):
    """Squared distance of the heading-frame velocity from (command, 0)."""
    vx, vy = _heading_velocity(x)
    return (vx - x.speed) ** 2 + vy**2


def velocity(x: RewardInputs):
    """Forward speed at the command, no sideways drift (the paper's r_rp)."""
    return jp.exp(-_velocity_error(x))


def speed(x: RewardInputs):
    """The velocity term with a kernel narrow enough to tell 0.2 m/s apart (exp(-dv^2) gives
    0.96 there)."""
    return jp.exp(-_velocity_error(x) / SPEED_KERNEL)


def stable_pelvis(x: RewardInputs):
    """r = 0.5 exp(-|w_pelvis|^2) + 0.5 r_velocity."""
    return 0.5 * jp.exp(-jp.sum(x.qvel[3:6] ** 2)) + 0.5 * velocity(x)


def joint_accel(x: RewardInputs):
    """Low motor accelerations only."""
    return jp.exp(-JOINT_ACCEL_SCALE * jp.sum(x.motor_accel**2))


def foot_clearance(x: RewardInputs):
    """Penalty at each touchdown for a swing apex below the asked height (m short of it)."""
    shortfall = jp.maximum(x.clearance_height - x.swing_apex, 0.0)
    return -jp.sum(jp.where(x.touchdown, shortfall, 0.0))


def foot_lift(x: RewardInputs):
    """Penalty at the end of each gait cycle for each foot whose highest point over the cycle is
    below the asked height (m short of it). Each foot swings once per cycle, so this judges every
    step; unlike foot_clearance, shuffling low or standing still pays it in full."""
    shortfall = jp.maximum(x.clearance_height - x.cycle_lift, 0.0)
    return -jp.where(x.cycle_end, jp.sum(shortfall), 0.0)


def zero(x: RewardInputs):
    """Pure imitation: no reward at all."""
    return jp.float32(0.0)


TERMS = {
    "tracking": tracking,
    "stable_pelvis": stable_pelvis,
    "velocity": velocity,
    "speed": speed,
    "joint_accel": joint_accel,
    "foot_clearance": foot_clearance,
    "foot_lift": foot_lift,
    "zero": zero,
}


def evaluate(spec: tuple[tuple[str, float], ...], x: RewardInputs) -> dict[str, jax.Array]:
    return {name: TERMS[name](x) for name, _ in spec}


def evaluate_all(x: RewardInputs) -> dict[str, jax.Array]:
    """Every known term. The env weighs them with traced weights, so a new reward is a new array,
    not a new program; the terms cost little beside the physics."""
    return {name: term(x) for name, term in TERMS.items()}


def with_speed_term(spec: tuple[tuple[str, float], ...], w: float) -> tuple[tuple[str, float], ...]:
    """(1 - w) x the reward's terms + w x the speed term (the backward expert's w is 0.25)."""
    terms = {name: (1.0 - w) * weight for name, weight in spec}
    terms["speed"] = terms.get("speed", 0.0) + w
    return tuple((name, weight) for name, weight in terms.items() if weight > 0)


def weight_vector(spec: tuple[tuple[str, float], ...]) -> np.ndarray:
    """The reward spec as one weight per known term (in TERMS order), 0 where unused."""
    weights = dict(spec)
    return np.array([weights.get(name, 0.0) for name in TERMS], np.float32)


def weighted_sum(weights: jax.Array, terms: dict[str, jax.Array]) -> jax.Array:
    return sum(weights[i] * terms[name] for i, name in enumerate(TERMS))
