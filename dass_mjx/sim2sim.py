"""Sim-to-sim: run an exported policy in native MuJoCo (C bindings, no MJX, no JAX).

The loop is the env's, rebuilt from the deployment file and dass_mjx.runtime:
  * reference state initialization as env.reset: a phase, a heading and a commanded speed, the
    state taken from the reference there, and the reference's origin put under the robot;
  * every control period (the file's control_dt, 30 ms) the runtime turns (qpos, qvel,
    accelerometer, phase) into PD targets; the PD torque is recomputed at every sim step of the
    model's timestep (cassie.xml: 2 ms; pass sim_dt=0.0005 for the paper's 2 kHz);
  * the same termination as the env: pelvis height < min_height, tracking reward < min_reward,
    max_steps control steps; or a non-finite action, state or accelerometer, or a torque command
    MuJoCo refused, which ends the episode as "non_finite" (a fall, counted apart);
  * the same 2019 tracking reward, computed by the runtime in numpy.

Latency (action_latency_ms): the new PD targets reach the motors that long after the start of the
control period; until then the previous period's targets stay active. This is the delay of the
policy computation and the bus on the robot. (The env's obs_delay_ms models the other kind, an
observation older than the period's end; its MJX evaluation can be run with it for comparison.)

This module imports neither jax nor dass_mjx.env; only compare_with_mjx does, when called.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import mujoco
import numpy as np

import cassie_model as cm
from dass_mjx.runtime import DeployedPolicy


class Sim2SimError(ValueError):
    """A sim-to-sim setting does not fit the model or the policy."""


@dataclasses.dataclass(frozen=True)
class Sim2SimConfig:
    model: Path | None = None  # another MJCF of Cassie with the same joint/body/site names
    model_variant: str | None = None  # collision set; None: the policy's training variant
    sim_dt: float | None = None  # None: the model file's timestep
    solver_iterations: int | None = None  # None: the model file's (Newton, 4)
    ls_iterations: int | None = None  # None: the model file's line-search iterations (8)
    action_latency_ms: float = 0.0
    steps: int | None = None  # None: the training env's max_steps (400)
    min_height: float | None = None  # None: the training env's value (0.4 m)
    min_reward: float | None = None  # None: the training env's value (0.3)


@dataclasses.dataclass(frozen=True)
class EpisodeStart:
    speed: float
    phase: int
    yaw: float


# ---------------------------------------------------------------------------------------------
# Model and settings


def load_model(policy: DeployedPolicy, cfg: Sim2SimConfig) -> mujoco.MjModel:
    variant = cfg.model_variant or policy.header["training_env"].get("model_variant", "feet")
    model = cm.load_mj_model(
        variant, cfg.sim_dt, cfg.model, iterations=cfg.solver_iterations, ls_iterations=cfg.ls_iterations
    )
    # A diverging simulation must show up as a fall, not be silently reset by MuJoCo.
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET
    return model


def accelerometer_rows(model: mujoco.MjModel) -> slice:
    """sensordata rows of the pelvis accelerometer, found by type (so other MJCFs work)."""
    ids = [i for i in range(model.nsensor) if model.sensor_type[i] == mujoco.mjtSensor.mjSENS_ACCELEROMETER]
    if len(ids) != 1:
        raise Sim2SimError(
            f"the model needs exactly one accelerometer sensor (the pelvis IMU), found {len(ids)}"
        )
    adr = int(model.sensor_adr[ids[0]])
    return slice(adr, adr + 3)


def substeps(policy: DeployedPolicy, model: mujoco.MjModel) -> int:
    ratio = policy.control_dt / model.opt.timestep
    if abs(ratio - round(ratio)) > 1e-6:
        raise Sim2SimError(
            f"control_dt {policy.control_dt} s is not a multiple of the sim timestep {model.opt.timestep} s"
        )
    return int(round(ratio))


def latency_substeps(cfg: Sim2SimConfig, policy: DeployedPolicy, model: mujoco.MjModel) -> int:
    if not 0.0 <= cfg.action_latency_ms < 1000.0 * policy.control_dt:
        raise Sim2SimError(
            f"action_latency_ms must be in [0, {1000 * policy.control_dt}), got {cfg.action_latency_ms}"
        )
    return int(round(cfg.action_latency_ms / 1000.0 / model.opt.timestep))


def _setting(cfg_value, policy: DeployedPolicy, key: str):
    return cfg_value if cfg_value is not None else policy.header["training_env"][key]


def speed_range(policy: DeployedPolicy) -> tuple[float, float]:
    """The commanded speeds the policy was trained on (as experiments.evaluate samples them)."""
    saved = policy.header["training_env"].get("speed_range")
    if saved:
        return float(saved[0]), float(saved[1])
    return min(g.speed_range[0] for g in policy.gaits), max(g.speed_range[1] for g in policy.gaits)


def sample_starts(policy: DeployedPolicy, n: int, seed: int) -> list[EpisodeStart]:
    """Random speed (uniform over the training range), phase and heading, as env.reset draws them."""
    rng = np.random.default_rng(seed)
    lo, hi = speed_range(policy)
    return [
        EpisodeStart(
            float(rng.uniform(lo, hi)),
            int(rng.integers(policy.phases)),
            float(rng.uniform(-math.pi, math.pi)),
        )
        for _ in range(n)
    ]


# ---------------------------------------------------------------------------------------------
# One episode


def reset_data(
    model: mujoco.MjModel, policy: DeployedPolicy, start: EpisodeStart
) -> tuple[mujoco.MjData, np.ndarray]:
    """MjData at the reference state of the start, and the reference origin (world x/y)."""
    qpos, qvel = policy.reference_state(start.speed, start.phase, 0, start.yaw, np.zeros(2))
    origin = -qpos[0:2]  # the robot starts at the world origin; the reference is shifted to it
    qpos[0:2] = 0.0
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = qpos, qvel
    mujoco.mj_forward(model, data)  # sensors (accelerometer) of the initial state
    return data, origin


def run_episode(
    model: mujoco.MjModel,
    policy: DeployedPolicy,
    start: EpisodeStart,
    cfg: Sim2SimConfig,
    record: bool = False,
) -> dict:
    """One episode; per-step tracking reward and forward speed, why it ended, and (record) qpos."""
    n_sub, n_late = substeps(policy, model), latency_substeps(cfg, policy, model)
    max_steps = int(_setting(cfg.steps, policy, "max_steps"))
    min_height = float(_setting(cfg.min_height, policy, "min_height"))
    min_reward = _setting(cfg.min_reward, policy, "min_reward")
    accel_rows = accelerometer_rows(model)
    motor_q, motor_v = policy.tables["motor_qpos"], policy.tables["motor_qvel"]

    data, origin = reset_data(model, policy, start)
    phase, cycle = start.phase, 0
    previous_target = data.qpos[motor_q].copy()  # before the first action: hold the start pose
    rewards, speeds, frames, end = [], [], [data.qpos.copy()] if record else [], "max_steps"
    for _ in range(max_steps):
        target = policy.pd_targets(
            data.qpos, data.qvel, data.sensordata[accel_rows], phase, cycle, start.yaw, origin, start.speed
        )
        if not np.isfinite(target).all():  # a NaN action ends the episode here, before MuJoCo ignores it
            end = "non_finite"
            break
        phase, cycle = policy.next_phase(phase, cycle)
        for i in range(n_sub):
            active = previous_target if i < n_late else target
            data.ctrl[:] = policy.pd_torque(active, data.qpos[motor_q], data.qvel[motor_v])
            mujoco.mj_step(model, data)
        previous_target = target
        if record:
            frames.append(data.qpos.copy())
        if not is_finite_step(data, accel_rows):
            rewards.append(0.0), speeds.append(0.0)
            end = "non_finite"
            break
        ref_qpos, _ = policy.reference_state(start.speed, phase, cycle, start.yaw, origin)
        reward = policy.tracking_reward(data.qpos, data.qvel, ref_qpos, start.yaw)
        rewards.append(reward)
        c, s = math.cos(start.yaw), math.sin(start.yaw)
        speeds.append(c * data.qvel[0] + s * data.qvel[1])
        if data.qpos[2] < min_height:
            end = "fell"
            break
        if min_reward is not None and reward < min_reward:
            end = "low_reward"
            break
    out = {
        "steps": len(rewards),
        "end": end,
        "fell": end != "max_steps",
        "tracking": np.array(rewards),
        "speed": np.array(speeds),
        "start": dataclasses.asdict(start),
    }
    if record:
        out["qpos"] = np.array(frames)
    return out


_W = mujoco.mjtWarning
_BAD_STATE_WARNINGS = (_W.mjWARN_BADCTRL, _W.mjWARN_BADQPOS, _W.mjWARN_BADQVEL, _W.mjWARN_BADQACC)


def is_finite_step(data: mujoco.MjData, accel_rows: slice) -> bool:
    """State and accelerometer finite, no torque command MuJoCo refused (it replaces a NaN or huge
    ctrl by zero with a warning, so the robot would seem to fall, not to fail), and no position,
    velocity or acceleration MuJoCo flagged as NaN or huge: without its auto-reset a diverged
    solve goes on with finite but absurd values (1e11 m/s)."""
    return bool(
        np.isfinite(data.qpos).all()
        and np.isfinite(data.qvel).all()
        and np.isfinite(data.sensordata[accel_rows]).all()
        and all(data.warning[w].number == 0 for w in _BAD_STATE_WARNINGS)
    )


def run_episodes(policy: DeployedPolicy, starts: list[EpisodeStart], cfg: Sim2SimConfig) -> list[dict]:
    model = load_model(policy, cfg)
    return [run_episode(model, policy, s, cfg) for s in starts]


def summarize(episodes: list[dict]) -> dict:
    """The metrics of dass_mjx.evaluate.summarize that sim-to-sim can compare (tracking reward is
    the reward here, as in the MJX evaluation)."""
    steps = np.array([e["steps"] for e in episodes])
    cumulative = np.array([e["tracking"].sum() for e in episodes])
    commands = np.array([e["start"]["speed"] for e in episodes])
    mean_speed = np.array([e["speed"].mean() if e["steps"] else 0.0 for e in episodes])
    return {
        "episodes": len(episodes),
        "fall_rate": float(np.mean([e["fell"] for e in episodes])),
        "mean_step_tracking_reward": float(np.mean(cumulative / np.maximum(steps, 1))),
        "mean_cumulative_reward": float(cumulative.mean()),
        "std_cumulative_reward": float(cumulative.std()),
        "mean_speed_error": float(np.mean(np.abs(mean_speed - commands))),
        "mean_speed": float(mean_speed.mean()),
        "mean_speed_command": float(commands.mean()),
        "mean_episode_steps": float(steps.mean()),
        "ends": {
            k: int(sum(e["end"] == k for e in episodes))
            for k in ("max_steps", "fell", "low_reward", "non_finite")
        },
        "non_finite_episodes": int(sum(e["end"] == "non_finite" for e in episodes)),  # as evaluate.summarize
    }


# ---------------------------------------------------------------------------------------------
# Side by side with the MJX evaluation (imports JAX; only for the comparison)


def mjx_starts(env_params, key, n: int) -> list[EpisodeStart]:
    """The (speed, phase, yaw) that dass_mjx.evaluate.run_episodes(env_params, policy, key, n) draws:
    its reset keys through env.reset's own sampling, replayed without building MJX data."""
    import jax

    from dass_mjx import env as env_lib

    k_reset, _ = jax.random.split(key)
    starts = []
    for k in jax.random.split(k_reset, n):
        k_speed, k_phase, k_yaw, _ = jax.random.split(k, 4)
        speed = env_lib.sample_speed(env_params, k_speed)
        phase = jax.random.randint(k_phase, (), 0, env_lib.PHASES)
        yaw = jax.random.uniform(k_yaw, (), minval=-np.pi, maxval=np.pi) if env_params.cfg.random_yaw else 0.0
        starts.append(EpisodeStart(float(speed), int(phase), float(yaw)))
    return starts


def compare_with_mjx(
    policy_path, deploy_path, episodes: int = 16, seed: int = 0, cfg: Sim2SimConfig | None = None
) -> dict:
    """Run the MJX evaluation of the policy file and the sim-to-sim run of its deployment file
    from the same episode starts; both summaries and their differences."""
    import jax

    from dass_mjx import env as env_lib
    from dass_mjx import evaluate as eval_lib
    from dass_mjx import networks

    cfg = cfg or Sim2SimConfig()
    deployed = DeployedPolicy.load(deploy_path)
    policy, _ = networks.load_policy(policy_path)
    train = deployed.header["training_env"]
    steps = int(_setting(cfg.steps, deployed, "max_steps"))
    speeds = tuple(train["speed_range"]) if train["speed_range"] else None
    env_cfg = env_lib.EnvConfig(
        gaits=tuple(train["gaits"]),
        speed_range=speeds,
        max_steps=steps,
        model_variant=train["model_variant"],
        sim_dt=train["sim_dt"],
        min_height=train["min_height"],
        min_reward=train["min_reward"],
        mirror=train["mirror"],
    )
    params = env_lib.make_params(env_cfg)
    key = jax.random.PRNGKey(seed)
    mjx_ep = eval_lib.run_episodes(params, policy, key, episodes, steps)
    starts = mjx_starts(params, key, episodes)
    # The pairing holds only while evaluate draws starts as replayed here; check it on the speeds.
    paired = bool(np.allclose([s.speed for s in starts], np.asarray(mjx_ep["speed_command"]), atol=1e-6))
    if not paired:
        starts = sample_starts(deployed, episodes, seed)
    sim_ep = run_episodes(deployed, starts, cfg)
    mjx_sum, sim_sum = eval_lib.summarize(mjx_ep), summarize(sim_ep)
    mjx_tr, sim_tr = mjx_sum["mean_step_tracking_reward"], sim_sum["mean_step_tracking_reward"]
    return {
        "policy": str(policy_path),
        "deploy_file": str(deploy_path),
        "paired_starts": paired,
        "steps": steps,
        "mjx": {"sim_dt": float(params.sim_dt), **mjx_sum},
        "sim2sim": {
            "sim_dt": float(load_model(deployed, cfg).opt.timestep),
            "model": str(cfg.model or cm.MODEL_XML),
            "action_latency_ms": cfg.action_latency_ms,
            **sim_sum,
        },
        "per_episode_steps": {
            "mjx": np.asarray(mjx_ep["steps"]).tolist(),
            "sim2sim": [e["steps"] for e in sim_ep],
        },
        "tracking_relative_difference": abs(sim_tr - mjx_tr) / max(abs(mjx_tr), 1e-9),
        "same_survival": bool(
            np.array_equal(np.asarray(mjx_ep["fell"]), np.array([e["fell"] for e in sim_ep]))
        ),
    }
