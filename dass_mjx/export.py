"""Export a trained policy (PPO or supervised, both in the dass_mjx.networks format) to one
deployment file that dass_mjx.runtime runs with numpy alone.

The file holds everything the robot side needs and nothing it must look up elsewhere: the MLP
weights, the observation normalizer, the action scaling, the observation/action layout versions and
the observation's block list (obs_blocks: [[name, size], ...], checked by the runtime), the mirror
tables, control period, PD gains and motor limits, and the reference gait tables of the gaits the
policy was trained on, plus a checksum and the schema "dass-mjx-deploy/1".

Every table is read from its single home (cassie_model for the robot's numbers and the observation
layout, dass_mjx.env for the observation's joint addresses and mirroring, dass_mjx.reference for the
gaits), and the mirror tables of the observation are read off env's own mirror functions, so the
runtime cannot drift from the env.
"""

from __future__ import annotations

import importlib.metadata
from pathlib import Path

import jax.numpy as jp
import numpy as np

import cassie_model as cm
from dass_mjx import env as env_lib
from dass_mjx import networks, rewards, runtime
from dass_mjx import reference as ref_lib

DEFAULT_GAITS = ("forward",)


def signed_permutation(linear_map, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(perm, sign) with linear_map(x) == sign * x[perm], read off the map's action on the unit
    vectors; fails if the map is not a signed permutation."""
    columns = np.stack([np.asarray(linear_map(jp.asarray(e))) for e in np.eye(size, dtype=np.float32)])
    out = columns.T  # out[j, i]: weight of input i in output j
    perm = np.argmax(np.abs(out), axis=1)
    sign = out[np.arange(size), perm]
    rebuilt = np.zeros_like(out)
    rebuilt[np.arange(size), perm] = sign
    if not (np.allclose(out, rebuilt) and np.allclose(np.abs(sign), 1.0)):
        raise ValueError("the mirror map is not a signed permutation")
    return perm.astype(np.int32), sign.astype(np.float64)


def reference_mirror_tables() -> tuple[np.ndarray, np.ndarray]:
    """Mirror of the reference values, as a signed permutation of the unmirrored ones. At yaw 0
    env.reference_observation is a selection of (qpos, qvel), so both variants are linear maps."""
    nq, nv = cm.layout().nq, cm.layout().nv
    size = cm.REFERENCE_OBS_SIZE
    assert len(env_lib.REF_QPOS_OBS) + len(env_lib.REF_QVEL_OBS) == size

    # Place a reference-observation vector back into (qpos, qvel) at its observed entries.
    def lift(ref_obs):
        q = jp.zeros(nq).at[env_lib.REF_QPOS_OBS].set(ref_obs[: len(env_lib.REF_QPOS_OBS)])
        v = jp.zeros(nv).at[env_lib.REF_QVEL_OBS].set(ref_obs[len(env_lib.REF_QPOS_OBS) :])
        return q, v

    def mirrored(ref_obs):
        q, v = lift(ref_obs)
        return env_lib.reference_observation(q, v, jp.float32(0.0), True)

    return signed_permutation(mirrored, size)


def layout_tables() -> dict[str, np.ndarray]:
    L = cm.layout()
    robot_perm, robot_sign = signed_permutation(env_lib.mirror_robot_observation, cm.ROBOT_OBS_SIZE)
    ref_perm, ref_sign = reference_mirror_tables()
    i32 = lambda a: np.asarray(a, dtype=np.int32)  # noqa: E731
    return {
        "motor_qpos": i32(L.motor_qpos),
        "motor_qvel": i32(L.motor_qvel),
        "passive_qpos": i32(L.passive_qpos),
        "passive_qvel": i32(L.passive_qvel),
        "ref_qpos_obs": i32(env_lib.REF_QPOS_OBS),
        "ref_qvel_obs": i32(env_lib.REF_QVEL_OBS),
        "robot_obs_mirror_perm": robot_perm,
        "robot_obs_mirror_sign": robot_sign,
        "ref_obs_mirror_perm": ref_perm,
        "ref_obs_mirror_sign": ref_sign,
        "motor_mirror_perm": i32(cm.MIRROR_MOTOR_PERM),
        "motor_mirror_sign": np.asarray(cm.MIRROR_MOTOR_SIGN, float),
        # Whole-state mirror tables: not needed to act, kept for tools that mirror logged states.
        "qpos_mirror_perm": i32(cm.MIRROR_QPOS_PERM),
        "qpos_mirror_sign": np.asarray(cm.MIRROR_QPOS_SIGN, float),
        "qvel_mirror_perm": i32(cm.MIRROR_QVEL_PERM),
        "qvel_mirror_sign": np.asarray(cm.MIRROR_QVEL_SIGN, float),
        "kp": np.asarray(cm.KP, float),
        "kd": np.asarray(cm.KD, float),
        "gear": np.asarray(cm.GEAR, float),
        "motor_torque_limit": np.asarray(cm.MOTOR_TORQUE_LIMIT, float),
        "no_load_speed": np.asarray(cm.NO_LOAD_SPEED, float),
        "tracking_joint_weights": np.asarray(rewards.TRACKING_JOINT_WEIGHTS, float),
    }


def network_arrays(policy: networks.Policy) -> tuple[dict[str, np.ndarray], dict]:
    """Dense layers in order (hidden_0.., out) as layer_i/weight (in, out) and layer_i/bias."""
    params = policy.actor["params"]
    names = [f"hidden_{i}" for i in range(len(policy.hidden))] + ["out"]
    arrays = {}
    for i, name in enumerate(names):
        arrays[f"layer_{i}/weight"] = np.asarray(params[name]["kernel"], np.float32)
        arrays[f"layer_{i}/bias"] = np.asarray(params[name]["bias"], np.float32)
    arrays["obs_mean"] = np.asarray(policy.normalizer.mean, np.float32)
    arrays["obs_std"] = np.asarray(policy.normalizer.std, np.float32)
    # The env adds the tanh output directly to the reference motor positions (scale 1 rad).
    arrays["action_scale"] = np.ones(cm.ACTION_SIZE, np.float32)
    info = {"hidden": list(policy.hidden), "num_layers": len(names), "activation": "relu", "output": "tanh"}
    return arrays, info


def gait_tables(gaits, control_dt: float) -> tuple[dict[str, np.ndarray], list[dict]]:
    arrays, info = {}, []
    for name in gaits:
        qpos, qvel = ref_lib.load_gait(name).policy_rate(control_dt)
        spec = ref_lib.GAITS[name]
        arrays[f"gait/{name}/qpos"], arrays[f"gait/{name}/qvel"] = qpos, qvel
        info.append({"name": name, "design_speed": spec.design_speed, "speed_range": list(spec.speed_range)})
    return arrays, info


def training_env_config(policy_header: dict) -> dict:
    """The env settings the policy was trained with (its file's metadata), defaults filled in."""
    saved = policy_header.get("metadata", {}).get("config", {}).get("env", {})
    defaults = env_lib.EnvConfig()
    keys = (
        "gaits",
        "speed_range",
        "control_dt",
        "model_variant",
        "sim_dt",
        "min_reward",
        "min_height",
        "max_steps",
        "mirror",
        "obs_delay_ms",
    )
    cfg = {k: saved.get(k, getattr(defaults, k)) for k in keys}
    cfg["gaits"] = list(cfg["gaits"] or DEFAULT_GAITS)
    return cfg


def export_policy(policy_path, out_path) -> Path:
    """Read a networks.Policy file and write its deployment file; returns the path written."""
    if Path(out_path).resolve() == Path(policy_path).resolve():
        raise ValueError(
            f"export to {out_path} would replace the policy file it reads; write to another path"
        )
    policy, policy_header = networks.load_policy(policy_path)
    if policy_header.get("obs_size") != cm.OBS_SIZE or policy_header.get("action_size") != cm.ACTION_SIZE:
        raise networks.PolicyFileError(
            f"{policy_path}: obs/action size {policy_header.get('obs_size')}/"
            f"{policy_header.get('action_size')}, expected {cm.OBS_SIZE}/"
            f"{cm.ACTION_SIZE}"
        )
    train_env = training_env_config(policy_header)
    net_arrays, net_info = network_arrays(policy)
    gait_arrays, gait_info = gait_tables(train_env["gaits"], train_env["control_dt"])
    L = cm.layout()
    header = {
        "obs_layout": cm.OBS_LAYOUT,
        "action_layout": cm.ACTION_LAYOUT,
        "obs_size": cm.OBS_SIZE,
        "action_size": cm.ACTION_SIZE,
        "obs_blocks": cm.obs_blocks_record(),
        "network": net_info,
        "obs_clip": float(policy_header.get("obs_clip", networks.OBS_CLIP)),
        "control_dt": float(train_env["control_dt"]),
        "phases": ref_lib.CYCLE_PHASES,
        "mirror": bool(train_env["mirror"]),
        "nq": int(L.nq),
        "nv": int(L.nv),
        "motor_names": list(cm.MOTOR_NAMES),
        "pd": "ctrl = clip((kp (target - q) - kd qdot) / gear, -limit, limit), "
        "limit = clip(2 tau_max (1 - |qdot| gear / w_max), 0, tau_max); no feed-forward",
        "gaits": gait_info,
        "training_env": train_env,
        "source": {
            "policy_file": Path(policy_path).name,
            "policy_schema": policy_header["schema"],
            "policy_checksum": policy_header["checksum"],
            "metadata": policy_header.get("metadata", {}),
        },
        "exporter": {
            "module": "dass_mjx.export",
            "project": _version("dass-mjx"),
            "mujoco": _version("mujoco"),
            "numpy": np.__version__,
        },
    }
    return runtime.write_deploy_file(out_path, {**net_arrays, **gait_arrays, **layout_tables()}, header)


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None
