"""Cassie tracking environment as pure functions over pytrees.

    params = make_params(EnvConfig(...))      # validated before anything compiles
    state = reset(params, key)                # one robot; jax.vmap for many
    state = step(params, state, action)       # 30 ms of control, PD at the sim rate
    state = step_autoreset(params, state, a)  # for batched training: resets ended episodes
    state = step_autoreset(params, state, a, fresh)  # ... into states reset ahead

Per-robot settings (commanded speed, action noise, pelvis mass scale, pushes) live in `state.task`,
so one vmapped call can hold different settings per robot; `reset(..., task=...)` sets them.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jp
import numpy as np
from flax import struct
from mujoco import mjx

import cassie_model as cm
from dass_mjx import reference as ref_lib
from dass_mjx import rewards as rewards_lib
from dass_mjx.errors import ConfigError
from dass_mjx.geometry import quat_mul, rotate_z, yaw_quat

PHASES = ref_lib.CYCLE_PHASES
HALF = PHASES // 2
# The observation's blocks and sizes are cassie_model.policy_layout's; the env builds them in its order.
OBS_SIZE = cm.OBS_SIZE
ROBOT_OBS_SIZE = cm.ROBOT_OBS_SIZE
_L = cm.layout()


def _reference_joints(motor_addr, passive_addr) -> np.ndarray:
    """qpos or qvel addresses of cm.REFERENCE_JOINT_PARTS, per leg."""
    per_motor, per_passive = len(cm.MOTOR_PARTS), len(cm.OBSERVED_PASSIVE_PARTS)
    motors = np.array([i for i, p in enumerate(cm.MOTOR_PARTS) if p not in cm.OBSERVED_PASSIVE_PARTS])
    return np.concatenate(
        [
            np.r_[motor_addr[per_motor * s + motors], passive_addr[per_passive * s : per_passive * (s + 1)]]
            for s in range(len(cm.SIDES))
        ]
    )


# Reference part of the observation, as (q)pos/(q)vel addresses per block: qpos without pelvis x/y,
# and qvel, at the reference joints.
_REF_ADDRESSES = {
    "ref_pelvis_height": np.array([2]),
    "ref_pelvis_orientation": np.arange(3, 7),
    "ref_joint_pos": _reference_joints(_L.motor_qpos, _L.passive_qpos),
    "ref_pelvis_lin_vel": np.arange(0, 3),
    "ref_pelvis_ang_vel": np.arange(3, 6),
    "ref_joint_vel": _reference_joints(_L.motor_qvel, _L.passive_qvel),
}
assert [(n, len(_REF_ADDRESSES[n])) for n, _ in cm.REFERENCE_OBS_BLOCKS] == list(cm.REFERENCE_OBS_BLOCKS)
_REF_NAMES = [n for n, _ in cm.REFERENCE_OBS_BLOCKS]
REF_QPOS_OBS = np.concatenate([_REF_ADDRESSES[n] for n in _REF_NAMES if n in cm.REFERENCE_QPOS_BLOCKS])
REF_QVEL_OBS = np.concatenate([_REF_ADDRESSES[n] for n in _REF_NAMES if n not in cm.REFERENCE_QPOS_BLOCKS])


# Fields of EnvConfig that the step reads from arrays of EnvParams, never from params.cfg: a jitted
# function given program_params(params) then serves another reward or speed command unchanged.
TRACED_FIELDS = ("reward", "min_reward", "clearance_height", "speed_range", "speeds")
IN_PARAMS = "<an array of EnvParams>"  # what program_params puts in their place: fails loudly if read
MAX_SPEEDS = 64  # capacity of the discrete speed set (padded, so its size does not shape the program)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The simulated task: reference gaits, commanded speeds, reward, episode end, perturbations."""

    # Reference gaits (names in dass_mjx.reference.GAITS); a commanded speed picks the gait whose
    # speed range holds it.
    gaits: tuple[str, ...] = ("forward",)
    # m/s, (low, high): commanded speeds are drawn uniformly from it; None: from the gaits' lowest
    # to their highest speed.
    speed_range: tuple[float, float] | None = None
    speeds: tuple[float, ...] | None = None  # m/s, a discrete set to draw speeds from instead (DASS grids)
    control_dt: float = ref_lib.CONTROL_DT  # s, one policy step; a multiple of the sim timestep
    model_variant: str = "feet"  # contacts: "feet" (training) or "full" (leg and pelvis capsules too)
    sim_dt: float | None = None  # s, the physics timestep; None: the model's
    # Cheaper physics (benchmarks.solver_settings); a policy trained with it is checked in MuJoCo C
    # at the model file's settings.
    solver_iterations: int | None = None  # the Newton solver's iteration cap; None: the model file's (4)
    ls_iterations: int | None = None  # its line search's iteration cap; None: the model file's (8)
    # (term, weight) pairs: the step reward is their weighted sum (terms: dass_mjx.rewards.TERMS).
    reward: tuple[tuple[str, float], ...] = (("tracking", 1.0),)
    min_reward: float | None = 0.3  # end the episode when the step reward falls below (None: never)
    min_height: float = 0.4  # m, a pelvis below this height is a fall: the episode ends
    max_steps: int = 400  # control steps an episode lasts at most (then it is truncated)
    # The second half of each gait cycle is the first half mirrored left to right: there the policy
    # sees a mirrored observation and its action is mirrored.
    mirror: bool = True
    random_yaw: bool = True  # each episode starts at a random heading (False: heading 0)
    obs_delay_ms: float = 0.0  # ms, the robot observation is taken this long before the control step ends
    obs_noise: float = 0.0  # std of Gaussian noise added to the robot observation
    # Perturbation defaults, copied into each robot's task at reset.
    action_noise: float = 0.0  # rad, std of Gaussian noise added to each action (a PD target offset)
    pelvis_mass_scale: float = 1.0  # multiplies the pelvis mass
    push_force: float = 0.0  # N, pushes on the pelvis, forward in the heading frame (0: none)
    push_duration: float = 0.2  # s, how long each push lasts
    push_period: float = 3.0  # s, a push starts every push_period (the first after one period)
    clearance_height: float = 0.20  # m, the swing apex the foot_clearance and foot_lift rewards ask for

    def validate(self) -> EnvConfig:
        for g in self.gaits:
            if g not in ref_lib.GAITS:
                raise ConfigError(f"gaits: unknown gait {g!r}; expected any of {sorted(ref_lib.GAITS)}")
        if not self.gaits:
            raise ConfigError("gaits: at least one gait is needed")
        lo, hi = self.gait_speed_span()
        for name, value in (("speed_range", self.speed_range), ("speeds", self.speeds)):
            if value is None:
                continue
            if name == "speed_range" and (len(value) != 2 or value[0] > value[1]):
                raise ConfigError(f"speed_range must be (low, high) with low <= high, got {value}")
            if min(value) < lo - 1e-9 or max(value) > hi + 1e-9:
                raise ConfigError(
                    f"{name} {value} lies outside the gaits' speed range [{lo}, {hi}] of {self.gaits}"
                )
        if not self.reward:
            raise ConfigError("reward: at least one (term, weight) pair is needed (('zero', 1.0): no reward)")
        for term, _ in self.reward:
            if term not in rewards_lib.TERMS:
                raise ConfigError(
                    f"reward: unknown term {term!r}; expected any of {sorted(rewards_lib.TERMS)}"
                )
        if len({term for term, _ in self.reward}) != len(self.reward):
            raise ConfigError(f"reward: a term appears twice in {self.reward}")
        if self.speeds is not None and len(self.speeds) > MAX_SPEEDS:
            raise ConfigError(f"speeds: at most {MAX_SPEEDS} commanded speeds, got {len(self.speeds)}")
        if self.model_variant not in cm.VARIANTS:
            raise ConfigError(f"model_variant must be one of {cm.VARIANTS}, got {self.model_variant!r}")
        positive = {
            "control_dt": self.control_dt,
            "max_steps": self.max_steps,
            "push_period": self.push_period,
            "pelvis_mass_scale": self.pelvis_mass_scale,
        }
        for name, value in positive.items():
            if not value > 0:
                raise ConfigError(f"{name} must be > 0, got {value}")
        for name in ("solver_iterations", "ls_iterations"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, int) and value >= 1):
                raise ConfigError(f"{name} must be an integer >= 1 or None (the model file's), got {value!r}")
        non_negative = {
            "push_duration": self.push_duration,
            "action_noise": self.action_noise,
            "obs_noise": self.obs_noise,
            "obs_delay_ms": self.obs_delay_ms,
        }
        for name, value in non_negative.items():
            if value < 0:
                raise ConfigError(f"{name} must be >= 0, got {value}")
        if self.obs_delay_ms > 10.0:
            raise ConfigError(f"obs_delay_ms must be within [0, 10], got {self.obs_delay_ms}")
        sim_dt = self.sim_dt or 0.002
        ratio = self.control_dt / sim_dt
        if abs(ratio - round(ratio)) > 1e-6:
            raise ConfigError(f"control_dt {self.control_dt} must be a multiple of the sim timestep {sim_dt}")
        if self.obs_delay_ms / 1000.0 >= self.control_dt:
            raise ConfigError("obs_delay_ms must be shorter than control_dt")
        return self

    def gait_speed_span(self) -> tuple[float, float]:
        ranges = [ref_lib.GAITS[g].speed_range for g in self.gaits if g in ref_lib.GAITS]
        return min(r[0] for r in ranges), max(r[1] for r in ranges)


@struct.dataclass
class Task:
    """Per-robot settings; batched like the state."""

    speed: jax.Array
    action_noise: jax.Array
    pelvis_mass_scale: jax.Array
    push_force: jax.Array
    push_duration: jax.Array
    push_period: jax.Array


@struct.dataclass
class EnvParams:
    model: mjx.Model
    ref_qpos: jax.Array  # (G, 28, nq): one cycle per gait at the policy rate
    ref_qvel: jax.Array  # (G, 28, nv)
    gait_design_speed: jax.Array  # (G,)
    gait_speed_lo: jax.Array
    gait_speed_hi: jax.Array
    speed_lo: jax.Array
    speed_hi: jax.Array
    speed_set: jax.Array  # (MAX_SPEEDS,): the discrete speed set, padded
    speed_count: jax.Array  # valid entries of speed_set; 0: sample uniformly from [speed_lo, speed_hi]
    reward_weights: jax.Array  # (len(rewards.TERMS),): each term's weight, 0 where unused
    min_reward: jax.Array  # end the episode below this step reward (-inf: never)
    clearance_height: jax.Array  # m, the swing apex the foot rewards ask for
    # Static: part of a jitted function's cache key. program_params(params) keeps only what shapes
    # the program (TRACED_FIELDS replaced by IN_PARAMS), so that key holds no reward.
    cfg: EnvConfig = struct.field(pytree_node=False)
    sim_dt: float = struct.field(pytree_node=False)  # the model's timestep, static for the substep scan

    @property
    def substeps(self) -> int:
        return int(round(self.cfg.control_dt / self.sim_dt))


@struct.dataclass
class EnvState:
    data: mjx.Data
    obs: jax.Array  # (OBS_SIZE,) what the policy sees (mirrored in the second half cycle)
    reward: jax.Array
    done: jax.Array  # episode ended on this step (fall, low reward, time limit or NaN)
    truncated: jax.Array  # ended by the time limit only (for value bootstrapping)
    step_count: jax.Array
    phase: jax.Array  # 0..27, the reference phase the robot is at
    cycle: jax.Array  # completed reference cycles (for the reference's translation)
    yaw: jax.Array  # target heading
    origin: jax.Array  # (2,) world x/y of the reference's origin
    task: Task
    prev_motor_vel: jax.Array
    swing_apex: jax.Array  # (2,) highest foot height since each foot last touched the ground
    cycle_lift: (
        jax.Array
    )  # (2,) highest foot height in this gait cycle; inf in the cycle a reset enters mid-way
    rng: jax.Array
    # Logging: the return/length of the last finished episode of this robot, and counters.
    episode_return: jax.Array
    episode_length: jax.Array
    last_return: jax.Array
    last_length: jax.Array
    episodes_done: jax.Array
    nan_resets: jax.Array
    info: dict[str, Any] = struct.field(default_factory=dict)


def make_params(cfg: EnvConfig) -> EnvParams:
    cfg.validate()
    model = cm.load_mjx_model(
        cfg.model_variant, cfg.sim_dt, iterations=cfg.solver_iterations, ls_iterations=cfg.ls_iterations
    )
    qpos, qvel, design, lo, hi = [], [], [], [], []
    for name in cfg.gaits:
        traj = ref_lib.load_gait(name)
        q, v = traj.policy_rate(cfg.control_dt)
        qpos.append(q), qvel.append(v)
        spec = ref_lib.GAITS[name]
        design.append(spec.design_speed), lo.append(spec.speed_range[0]), hi.append(spec.speed_range[1])
    speed_lo, speed_hi = cfg.speed_range or cfg.gait_speed_span()
    f32 = lambda x: jp.asarray(np.asarray(x, dtype=np.float32))  # noqa: E731
    speeds = np.zeros(MAX_SPEEDS, np.float32)
    speeds[: len(cfg.speeds or ())] = cfg.speeds or ()
    return EnvParams(
        model=model,
        ref_qpos=f32(qpos),
        ref_qvel=f32(qvel),
        gait_design_speed=f32(design),
        gait_speed_lo=f32(lo),
        gait_speed_hi=f32(hi),
        speed_lo=f32(speed_lo),
        speed_hi=f32(speed_hi),
        speed_set=f32(speeds),
        speed_count=jp.int32(len(cfg.speeds or ())),
        reward_weights=f32(rewards_lib.weight_vector(cfg.reward)),
        min_reward=f32(-np.inf if cfg.min_reward is None else cfg.min_reward),
        clearance_height=f32(cfg.clearance_height),
        cfg=cfg,
        sim_dt=float(model.opt.timestep),
    )


def program_config(cfg: EnvConfig) -> EnvConfig:
    """cfg without the fields that EnvParams carries as arrays: the static part of the program."""
    return dataclasses.replace(cfg, **{name: IN_PARAMS for name in TRACED_FIELDS})


def program_params(params: EnvParams) -> EnvParams:
    """params for a jitted function that should be compiled once for every reward, termination
    threshold and speed command (training, evaluation): its static config keeps only the rest."""
    return params.replace(cfg=program_config(params.cfg))


def default_task(params: EnvParams, speed) -> Task:
    cfg = params.cfg
    f = lambda x: jp.asarray(x, dtype=jp.float32)  # noqa: E731
    return Task(
        f(speed),
        f(cfg.action_noise),
        f(cfg.pelvis_mass_scale),
        f(cfg.push_force),
        f(cfg.push_duration),
        f(cfg.push_period),
    )


# ---------------------------------------------------------------------------------------------
# Reference motion at a phase, for a commanded speed, in the world frame.


def gait_index(params: EnvParams, speed):
    inside = (speed >= params.gait_speed_lo - 1e-6) & (speed <= params.gait_speed_hi + 1e-6)
    return jp.argmax(inside)


def reference_state(params: EnvParams, speed, phase, cycle, yaw, origin):
    """qpos, qvel of the reference at `phase` of cycle `cycle`, translation scaled to `speed`."""
    g = gait_index(params, speed)
    qpos, qvel = params.ref_qpos[g, phase], params.ref_qvel[g, phase]
    design = params.gait_design_speed[g]
    # The paper's speed scaling: translation and forward velocity scale with speed / design speed.
    scale = jp.where(jp.abs(design) > 1e-6, speed / jp.where(jp.abs(design) > 1e-6, design, 1.0), 0.0)
    x = qpos[0] * scale + cycle * speed * ref_lib.CYCLE_TIME
    xy = rotate_z(jp.stack([x, qpos[1]]), yaw) + origin
    qpos = qpos.at[0:2].set(xy).at[3:7].set(quat_mul(yaw_quat(yaw), qpos[3:7]))
    vxy = rotate_z(jp.stack([qvel[0] * scale, qvel[1]]), yaw)
    qvel = qvel.at[0:2].set(vxy)
    return qpos, qvel


# ---------------------------------------------------------------------------------------------
# Observation. On hardware: pelvis height and linear velocity come from the state estimator (EKF);
# orientation from the IMU's orientation filter; angular velocity from the IMU gyro; linear
# acceleration from the IMU accelerometer; motor positions/velocities from the motor encoders;
# shin, tarsus and foot from the joint encoders.


def _in_layout_order(blocks: dict, layout) -> jax.Array:
    """The blocks concatenated in the layout's order; fails (at trace time) unless they are exactly
    the layout's blocks with its sizes."""
    sizes = [(n, int(np.prod(np.shape(b)))) for n, b in blocks.items()]
    if sorted(sizes) != sorted(layout):
        raise AssertionError(f"observation blocks {sizes} are not the layout's {layout}")
    return jp.concatenate([blocks[n] for n, _ in layout])


def robot_observation(qpos, qvel, accel, yaw):
    return _in_layout_order(
        {
            "pelvis_height": qpos[2:3],
            "pelvis_orientation": quat_mul(yaw_quat(-yaw), qpos[3:7]),  # relative to the target heading
            "motor_pos": qpos[_L.motor_qpos],
            "pelvis_lin_vel": rotate_z(qvel[0:3], -yaw),  # world velocity in the heading frame
            "pelvis_ang_vel": qvel[3:6],
            "motor_vel": qvel[_L.motor_qvel],
            "pelvis_accel": accel,
            "passive_pos": qpos[_L.passive_qpos],
            "passive_vel": qvel[_L.passive_qvel],
        },
        cm.ROBOT_OBS_BLOCKS,
    )


def mirror_robot_observation(o):
    b = {name: o[cm.ROBOT_OBS_SLICES[name]] for name, _ in cm.ROBOT_OBS_BLOCKS}
    return _in_layout_order(
        {
            "pelvis_height": b["pelvis_height"],
            "pelvis_orientation": b["pelvis_orientation"] * jp.array([1.0, -1.0, 1.0, -1.0]),
            "motor_pos": cm.mirror_motor(b["motor_pos"]),
            "pelvis_lin_vel": b["pelvis_lin_vel"] * jp.array([1.0, -1.0, 1.0]),
            "pelvis_ang_vel": b["pelvis_ang_vel"] * jp.array([-1.0, 1.0, -1.0]),
            "motor_vel": cm.mirror_motor(b["motor_vel"]),
            "pelvis_accel": b["pelvis_accel"] * jp.array([1.0, -1.0, 1.0]),
            "passive_pos": b["passive_pos"][cm.MIRROR_PASSIVE_PERM],
            "passive_vel": b["passive_vel"][cm.MIRROR_PASSIVE_PERM],
        },
        cm.ROBOT_OBS_BLOCKS,
    )


def reference_observation(ref_qpos, ref_qvel, yaw, mirrored):
    # The reference in the heading frame, as the robot's own values are.
    q = ref_qpos.at[3:7].set(quat_mul(yaw_quat(-yaw), ref_qpos[3:7]))
    v = ref_qvel.at[0:3].set(rotate_z(ref_qvel[0:3], -yaw))
    q = jp.where(mirrored, cm.mirror_qpos(q), q)
    v = jp.where(mirrored, cm.mirror_qvel(v), v)
    return jp.concatenate([q[REF_QPOS_OBS], v[REF_QVEL_OBS]])


def is_mirrored(params: EnvParams, phase):
    return jp.asarray(params.cfg.mirror) & (phase >= HALF)


def observe(params, robot_obs, phase, cycle, yaw, origin, speed):
    """The full observation (cm.OBS_BLOCKS): robot values and the reference at the next phase."""
    mirrored = is_mirrored(params, phase)
    nphase, ncycle = next_phase(phase, cycle)
    rq, rv = reference_state(params, speed, nphase, ncycle, yaw, origin)
    robot = jp.where(mirrored, mirror_robot_observation(robot_obs), robot_obs)
    return jp.concatenate([robot, reference_observation(rq, rv, yaw, mirrored)])


def next_phase(phase, cycle):
    nxt = phase + 1
    return nxt % PHASES, cycle + nxt // PHASES


def foot_heights(data):
    return data.site_xpos[_L.foot_sites, 2] - cm.FOOT_SITE_REST_HEIGHT


def foot_heights_batch(data):
    return data.site_xpos[:, _L.foot_sites, 2] - cm.FOOT_SITE_REST_HEIGHT


# ---------------------------------------------------------------------------------------------
# reset / step


def sample_speed(params: EnvParams, key):
    k_set, k_range = jax.random.split(key)
    from_set = params.speed_set[jax.random.randint(k_set, (), 0, jp.maximum(params.speed_count, 1))]
    from_range = jax.random.uniform(k_range, (), minval=params.speed_lo, maxval=params.speed_hi)
    return jp.where(params.speed_count > 0, from_set, from_range)


# MJX's physics behind jit, so that it is traced once per process: every program that steps or
# resets the env (training, evaluation, collection) reuses the first one's trace instead of tracing
# MJX again, and a step reuses the reset's forward (on a 2-core CPU the evaluation program traced in
# 2.0 s instead of 7.2 s after the training iteration). XLA inlines the nested calls: the rollouts
# are bitwise those of mjx.step (a test checks it).
_physics_forward = jax.jit(mjx.forward)
_INTEGRATORS = {
    mjx.IntegratorType.EULER: mjx.euler,
    mjx.IntegratorType.IMPLICITFAST: mjx.implicit,
    mjx.IntegratorType.RK4: mjx.rungekutta4,
}


@jax.jit
def _physics_step(model: mjx.Model, data: mjx.Data) -> mjx.Data:
    """mjx.step as MJX composes it: forward, then the model's integrator."""
    return _INTEGRATORS[model.opt.integrator](model, _physics_forward(model, data))


def reset(params: EnvParams, key, task: Task | None = None) -> EnvState:
    """Reference state initialization: random phase, random heading, state from the reference."""
    k_speed, k_phase, k_yaw, k_next = jax.random.split(key, 4)
    if task is None:
        task = default_task(params, sample_speed(params, k_speed))
    phase = jax.random.randint(k_phase, (), 0, PHASES)
    yaw = (
        jax.random.uniform(k_yaw, (), minval=-jp.pi, maxval=jp.pi)
        if params.cfg.random_yaw
        else jp.float32(0.0)
    )
    cycle, origin = jp.int32(0), jp.zeros(2)
    qpos, qvel = reference_state(params, task.speed, phase, cycle, yaw, origin)
    # Start each episode with the reference's origin under the robot: x offset of this phase removed.
    origin = -qpos[0:2]
    qpos = qpos.at[0:2].set(0.0)
    data = mjx.make_data(params.model).replace(qpos=qpos, qvel=qvel)
    data = _physics_forward(params.model, data)
    robot_obs = robot_observation(data.qpos, data.qvel, data.sensordata[_ACCEL], yaw)
    zero = jp.float32(0.0)
    return EnvState(
        data=data,
        obs=observe(params, robot_obs, phase, cycle, yaw, origin, task.speed),
        reward=zero,
        done=jp.bool_(False),
        truncated=jp.bool_(False),
        step_count=jp.int32(0),
        phase=phase,
        cycle=cycle,
        yaw=yaw,
        origin=origin,
        task=task,
        prev_motor_vel=data.qvel[_L.motor_qvel],
        swing_apex=jp.zeros(2),
        cycle_lift=jp.full(2, jp.inf, jp.float32),
        rng=k_next,
        episode_return=zero,
        episode_length=jp.int32(0),
        last_return=zero,
        last_length=jp.int32(0),
        episodes_done=jp.int32(0),
        nan_resets=jp.int32(0),
        info={"speed_forward": zero, "foot_lift": jp.zeros(2), "tracking": zero},
    )


_ACCEL = slice(7, 10)  # accelerometer rows of sensordata (framequat 4, gyro 3, accelerometer 3)


def _push_force(params, state, t):
    """Forward push (heading frame) on the pelvis for `push_duration` every `push_period` seconds."""
    task = state.task
    in_push = (t >= task.push_period) & ((t % task.push_period) < task.push_duration)
    force = jp.where(in_push, task.push_force, 0.0)
    f = rotate_z(jp.stack([force, 0.0, 0.0]), state.yaw)
    return jp.zeros((params.model.nbody, 6)).at[_L.pelvis_body, 0:3].set(f)


def _model_for(params: EnvParams, task: Task) -> mjx.Model:
    body_mass = params.model.body_mass.at[_L.pelvis_body].multiply(task.pelvis_mass_scale)
    return params.model.replace(body_mass=body_mass)


def step(params: EnvParams, state: EnvState, action: jax.Array) -> EnvState:
    """Apply one policy action (in the policy's, possibly mirrored, frame) for one control period."""
    cfg = params.cfg
    rng, k_act, k_obs = jax.random.split(state.rng, 3)
    action = action + state.task.action_noise * jax.random.normal(k_act, action.shape)
    mirrored = is_mirrored(params, state.phase)
    action = jp.where(mirrored, cm.mirror_motor(action), action)
    phase, cycle = next_phase(state.phase, state.cycle)
    ref_q, ref_v = reference_state(params, state.task.speed, phase, cycle, state.yaw, state.origin)
    target = action + ref_q[_L.motor_qpos]  # PD targets = action + reference motor positions

    model = _model_for(params, state.task)
    n_sub = params.substeps
    t0 = state.step_count * cfg.control_dt
    delay_sub = int(round(cfg.obs_delay_ms / 1000.0 / params.sim_dt))

    def substep(data, i):
        ctrl = cm.pd_motor_command(target, data.qpos[_L.motor_qpos], data.qvel[_L.motor_qvel], xp=jp)
        t = t0 + i * params.sim_dt
        data = data.replace(ctrl=ctrl, xfrc_applied=_push_force(params, state, t))
        data = _physics_step(model, data)
        apex = foot_heights(data)
        return data, (data.qpos, data.qvel, data.sensordata[_ACCEL], apex)

    data, (qs, vs, accs, heights) = jax.lax.scan(substep, state.data, jp.arange(n_sub))
    k = n_sub - 1 - delay_sub  # the (possibly delayed) sample the robot observes
    robot_obs = robot_observation(qs[k], vs[k], accs[k], state.yaw)
    robot_obs = robot_obs + cfg.obs_noise * jax.random.normal(k_obs, robot_obs.shape)

    finite = jp.all(jp.isfinite(data.qpos)) & jp.all(jp.isfinite(data.qvel))
    # Contain a NaN: the state is replaced by the previous finite one, the episode ends and resets.
    data = jax.tree.map(lambda new, old: jp.where(finite, new, old), data, state.data)
    robot_obs = jp.where(finite, robot_obs, 0.0)

    motor_vel = data.qvel[_L.motor_qvel]
    step_high = heights.max(axis=0)  # (2,) each foot's highest point over this control step's substeps
    on_ground = step_high < 0.01  # feet that stayed on the ground through this control step
    apex_now = jp.maximum(state.swing_apex, step_high)
    lift_now = jp.maximum(state.cycle_lift, step_high)
    cycle_end = cycle != state.cycle
    inputs = rewards_lib.RewardInputs(
        qpos=data.qpos,
        qvel=data.qvel,
        ref_qpos=ref_q,
        ref_qvel=ref_v,
        yaw=state.yaw,
        speed=state.task.speed,
        motor_accel=(motor_vel - state.prev_motor_vel) / cfg.control_dt,
        touchdown=on_ground & (state.swing_apex > 0.03),
        swing_apex=apex_now,
        cycle_end=cycle_end,
        cycle_lift=lift_now,
        clearance_height=params.clearance_height,
    )
    terms = rewards_lib.evaluate_all(inputs)
    reward = jp.where(finite, rewards_lib.weighted_sum(params.reward_weights, terms), 0.0)

    step_count = state.step_count + 1
    fell = data.qpos[2] < cfg.min_height
    low_reward = reward < params.min_reward
    truncated = step_count >= cfg.max_steps
    done = fell | low_reward | truncated | ~finite
    episode_return = state.episode_return + reward
    return state.replace(
        data=data,
        obs=observe(params, robot_obs, phase, cycle, state.yaw, state.origin, state.task.speed),
        reward=reward,
        done=done,
        truncated=truncated & ~(fell | low_reward | ~finite),
        step_count=step_count,
        phase=phase,
        cycle=cycle,
        prev_motor_vel=motor_vel,
        swing_apex=jp.where(on_ground, 0.0, apex_now),
        cycle_lift=jp.where(cycle_end, 0.0, lift_now),
        rng=rng,
        episode_return=episode_return,
        episode_length=state.episode_length + 1,
        nan_resets=state.nan_resets + (~finite).astype(jp.int32),
        info={
            "speed_forward": rotate_z(data.qvel[0:3], -state.yaw)[0],
            "foot_lift": apex_now,
            "tracking": terms["tracking"],
        },
    )


def step_autoreset(
    params: EnvParams, state: EnvState, action: jax.Array, fresh: EnvState | None = None
) -> EnvState:
    """step, then reset the robots whose episode ended; the ended episode's return is kept for logging.

    The returned state's reward/done belong to the step just taken; its obs is the new episode's first.
    fresh: the state a new episode starts from, made ahead by reset (the PPO iteration's reset
    pool: its program then holds MJX's forward once, in the step, not also in a reset at every
    step); None resets here with the robot's own task and a new speed.
    """
    nxt = step(params, state, action)
    key, k_reset = jax.random.split(nxt.rng)
    if fresh is None:
        fresh = reset(params, k_reset, task=_resample_speed(params, nxt.task, k_reset))
    keep = dict(
        reward=nxt.reward,
        done=nxt.done,
        truncated=nxt.truncated,
        info=nxt.info,
        last_return=jp.where(nxt.done, nxt.episode_return, nxt.last_return),
        last_length=jp.where(nxt.done, nxt.episode_length, nxt.last_length),
        episodes_done=nxt.episodes_done + nxt.done.astype(jp.int32),
        nan_resets=nxt.nan_resets,
    )
    fresh = fresh.replace(rng=key, **keep)
    merged = jax.tree.map(lambda a, b: jp.where(nxt.done, a, b), fresh, nxt.replace(rng=key, **keep))
    return merged


def _resample_speed(params, task: Task, key) -> Task:
    # A new episode draws a new commanded speed; the other per-robot settings stay.
    return task.replace(speed=sample_speed(params, jax.random.fold_in(key, 1)))
