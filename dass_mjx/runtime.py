"""Run an exported Cassie policy with numpy alone (the robot computer's side of deployment).

    policy = DeployedPolicy.load("walk.deploy.npz")        # checks schema and checksum
    ctrl = Controller(policy, speed=0.4, yaw=heading)       # phase clock + reference
    ctrl.reset(phase=0, origin=xy)                          # per episode / start of walking
    target = ctrl.act(qpos, qvel, accel)                    # every 30 ms: PD targets (10,)
    torque = policy.pd_torque(target, motor_pos, motor_vel) # every sim/servo tick: motor ctrl

This file needs only numpy, the standard library and cassie_model/policy_layout.py (the names and
sizes of the observation's blocks, itself standard library only): it carries its own quaternion
helpers and reads every number (joint addresses, mirror tables, gains, reference gaits) from the
deployment file, so it can be copied onto the robot with cassie_model/__init__.py and
policy_layout.py beside it. It must never import jax (a test checks).

Conventions, identical to dass_mjx.env (tests compare both):
  * qpos (35) / qvel (32) are MuJoCo's Cassie layout; the pelvis angular velocity in qvel[3:6] is
    in the pelvis (local) frame; accel is the pelvis IMU accelerometer (3).
  * phase 0..27 counts policy steps within the walking cycle; the observation holds the reference
    at the *next* phase, and the PD targets are the action plus the next phase's motor positions.
  * in the second half cycle (phase >= 14) the observation is mirrored (legs swapped, lateral
    signs flipped) before the MLP and the action is mirrored back after it.

Bad input raises, it is never turned into an action: a qpos, qvel or accel of the wrong size or
with a NaN or inf, a non-finite yaw or speed, raises ObservationError naming the input and the
indices (act() then leaves the phase where it was). The runtime does not guess a safe action for a
broken sensor reading; the robot's control loop catches ObservationError and does what is safe on
that robot (hold the last targets, damp, stop).
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cassie_model import policy_layout as layout

DEPLOY_SCHEMA = "dass-mjx-deploy/1"
# The observation's blocks (robot values, then the reference's qpos and qvel) and the action (PD-target
# offsets in rad, left leg then right leg) are cassie_model.policy_layout's. A deployment file carries
# the block list as obs_blocks (files written before it was added carry none: their obs_layout
# names the same blocks).
OBS_LAYOUT = layout.OBS_LAYOUT
ACTION_LAYOUT = layout.ACTION_LAYOUT
OBS_SIZE = layout.OBS_SIZE
ROBOT_OBS_SIZE = layout.ROBOT_OBS_SIZE
REFERENCE_OBS_SIZE = layout.REFERENCE_OBS_SIZE
ACTION_SIZE = layout.ACTION_SIZE
# Where the heading rotation acts in the robot values: the pelvis quaternion, the x, y of its velocity.
_QUAT = layout.ROBOT_OBS_SLICES["pelvis_orientation"]
_VXY = slice(
    layout.ROBOT_OBS_SLICES["pelvis_lin_vel"].start, layout.ROBOT_OBS_SLICES["pelvis_lin_vel"].start + 2
)
SPEED_TOLERANCE = 1e-6  # m/s, slack on a gait's speed range (as the env allows)


class DeployFileError(ValueError):
    """A deployment file is missing, corrupted, or of another schema or layout."""


class ObservationError(ValueError):
    """An input to the runtime has the wrong size or value."""


# ---------------------------------------------------------------------------------------------
# File format: one .npz, plain arrays plus a JSON header (uint8 bytes); no pickles.


def content_checksum(arrays: dict[str, np.ndarray], header: dict) -> str:
    """sha256 over every array (name, dtype, shape, bytes) and the header without its checksum,
    so that neither the numbers nor the settings can change unnoticed."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        for part in (name, str(a.dtype), str(a.shape)):
            h.update(part.encode())
        h.update(a.tobytes())
    settings = {k: v for k, v in header.items() if k != "checksum"}
    h.update(json.dumps(settings, sort_keys=True).encode())
    return h.hexdigest()


def write_deploy_file(path, arrays: dict[str, np.ndarray], header: dict) -> Path:
    """Write arrays + header with its checksum; atomic, so a crash leaves no half file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {**header, "schema": DEPLOY_SCHEMA}
    header["checksum"] = content_checksum(arrays, header)
    blob = np.frombuffer(json.dumps(header, sort_keys=True).encode(), dtype=np.uint8)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:  # a file object keeps the name exact (np.savez would add .npz)
        np.savez(f, header=blob, **arrays)
    tmp.replace(path)
    return path


def read_deploy_file(path) -> tuple[dict[str, np.ndarray], dict]:
    """Arrays and header of a deployment file, after checking schema and checksum."""
    path = Path(path)
    if not path.is_file():
        raise DeployFileError(f"deployment file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
        header = json.loads(bytes(arrays.pop("header")).decode())
    except Exception as err:  # zip, npy and JSON errors all mean "not a deployment file"
        raise DeployFileError(
            f"{path} is not a readable deployment file: {type(err).__name__}: {err}"
        ) from err
    if header.get("schema") != DEPLOY_SCHEMA:
        raise DeployFileError(
            f"{path}: schema {header.get('schema')!r}, this runtime reads {DEPLOY_SCHEMA!r}"
        )
    if header.get("checksum") != content_checksum(arrays, header):
        raise DeployFileError(f"{path}: checksum mismatch, the file was modified or corrupted")
    for key, expected in (("obs_layout", OBS_LAYOUT), ("action_layout", ACTION_LAYOUT)):
        if header.get(key) != expected:
            raise DeployFileError(f"{path}: {key} {header.get(key)!r}, this runtime expects {expected!r}")
    check_layout(path, header)
    check_arrays(path, arrays, header)
    return arrays, header


def check_layout(path, header: dict) -> None:
    """The header's observation blocks and sizes are this runtime's (cassie_model.policy_layout);
    DeployFileError names what differs. A file without obs_blocks (written before the field) is
    taken at its obs_layout, which check_arrays then holds to the sizes."""
    if "obs_blocks" in header:
        mismatch = layout.obs_blocks_mismatch(header["obs_blocks"])
        if mismatch:
            raise DeployFileError(f"{path}: obs_blocks: {mismatch}")
    for key, expected in (("obs_size", OBS_SIZE), ("action_size", ACTION_SIZE)):
        if key in header and header[key] != expected:
            raise DeployFileError(f"{path}: {key} {header[key]!r}, this runtime expects {expected}")


def expected_shapes(header: dict) -> dict[str, tuple[int, ...]]:
    """The shape of every array the runtime reads, from the header's network, gaits and sizes."""
    net, nq, nv, phases = header["network"], int(header["nq"]), int(header["nv"]), int(header["phases"])
    sizes = [OBS_SIZE, *net["hidden"], ACTION_SIZE]
    if net["num_layers"] != len(sizes) - 1:
        raise DeployFileError(f"network num_layers {net['num_layers']} does not match hidden {net['hidden']}")
    shapes = {}
    for i, (n_in, n_out) in enumerate(zip(sizes, sizes[1:])):
        shapes[f"layer_{i}/weight"], shapes[f"layer_{i}/bias"] = (n_in, n_out), (n_out,)
    for g in header["gaits"]:
        shapes[f"gait/{g['name']}/qpos"], shapes[f"gait/{g['name']}/qvel"] = (phases, nq), (phases, nv)
    per_motor = (
        "action_scale",
        "motor_qpos",
        "motor_qvel",
        "motor_mirror_perm",
        "motor_mirror_sign",
        "kp",
        "kd",
        "gear",
        "motor_torque_limit",
        "no_load_speed",
        "tracking_joint_weights",
    )
    shapes.update({name: (ACTION_SIZE,) for name in per_motor})
    shapes.update(
        obs_mean=(OBS_SIZE,),
        obs_std=(OBS_SIZE,),
        robot_obs_mirror_perm=(ROBOT_OBS_SIZE,),
        robot_obs_mirror_sign=(ROBOT_OBS_SIZE,),
        ref_obs_mirror_perm=(REFERENCE_OBS_SIZE,),
        ref_obs_mirror_sign=(REFERENCE_OBS_SIZE,),
        qpos_mirror_perm=(nq,),
        qpos_mirror_sign=(nq,),
        qvel_mirror_perm=(nv,),
        qvel_mirror_sign=(nv,),
    )
    return shapes


# Tables divided by, or that must be > 0 for the PD law and the normalizer to mean anything.
POSITIVE_TABLES = ("obs_std", "gear", "no_load_speed")


def check_arrays(path, arrays: dict[str, np.ndarray], header: dict) -> None:
    """Each array's shape as the header says, every value finite, and the std, gears and motor
    speeds positive; DeployFileError names the file and the array."""
    try:
        shapes = expected_shapes(header)
    except DeployFileError as err:
        raise DeployFileError(f"{path}: {err}") from err
    except (KeyError, TypeError, ValueError) as err:
        raise DeployFileError(f"{path}: header sizes unreadable: {type(err).__name__}: {err}") from err
    for name, shape in shapes.items():
        if name not in arrays:
            raise DeployFileError(f"{path}: array {name} is missing (expected shape {shape})")
        if arrays[name].shape != shape:
            raise DeployFileError(
                f"{path}: array {name} has shape {arrays[name].shape}, the header says {shape}"
            )
    for name, a in arrays.items():
        if np.issubdtype(a.dtype, np.number) and not np.all(np.isfinite(a)):
            raise DeployFileError(
                f"{path}: array {name} has {int(np.sum(~np.isfinite(a)))} non-finite values (NaN or inf)"
            )
    for name in POSITIVE_TABLES:
        if not np.all(arrays[name] > 0):
            raise DeployFileError(
                f"{path}: array {name} has values <= 0 at "
                f"{np.flatnonzero(arrays[name] <= 0).tolist()}; it must be positive"
            )


# ---------------------------------------------------------------------------------------------
# Quaternions (w, x, y, z) and heading frames, for float64 numpy arrays.


def quat_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def yaw_quat(yaw: float):
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def rotate_z(v, yaw: float):
    """v (2 or 3,) rotated by yaw about the vertical axis."""
    c, s = math.cos(yaw), math.sin(yaw)
    out = np.array(v, dtype=np.float64)
    out[0], out[1] = c * v[0] - s * v[1], s * v[0] + c * v[1]
    return out


def quat_yaw(q) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def wrap_angle(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


# ---------------------------------------------------------------------------------------------
# The deployed policy: tables from the file, pure methods.


@dataclass(frozen=True)
class Gait:
    """One reference walking cycle at the policy rate."""

    name: str
    qpos: np.ndarray  # (phases, nq)
    qvel: np.ndarray  # (phases, nv)
    design_speed: float
    speed_range: tuple[float, float]


def _index(arrays, name) -> np.ndarray:
    return np.asarray(arrays[name], dtype=np.intp)


@dataclass(frozen=True, eq=False)
class DeployedPolicy:
    header: dict
    layers: list  # [(W (in, out) float32, b (out,) float32)], the last one with tanh
    obs_mean: np.ndarray
    obs_std: np.ndarray
    obs_clip: float
    action_scale: np.ndarray  # (ACTION_SIZE,) multiplies the network output
    gaits: list  # [Gait], in the order the env picks them (first whose range holds the speed)
    tables: dict = field(repr=False)  # index, sign and gain arrays by name

    @classmethod
    def load(cls, path) -> DeployedPolicy:
        arrays, header = read_deploy_file(path)
        try:
            policy = cls.from_arrays(arrays, header)
            policy.prepare()
            return policy
        except DeployFileError:
            raise
        except (KeyError, ValueError, IndexError) as err:
            raise DeployFileError(f"{path}: inconsistent contents: {type(err).__name__}: {err}") from err

    @classmethod
    def from_arrays(cls, arrays: dict, header: dict) -> DeployedPolicy:
        net = header["network"]
        if net["activation"] != "relu" or net["output"] != "tanh":
            raise DeployFileError(
                f"network activation {net['activation']!r}/{net['output']!r}, "
                "this runtime evaluates relu hidden layers with a tanh output"
            )
        layers = [
            (
                np.asarray(arrays[f"layer_{i}/weight"], np.float32),
                np.asarray(arrays[f"layer_{i}/bias"], np.float32),
            )
            for i in range(net["num_layers"])
        ]
        if layers[0][0].shape[0] != OBS_SIZE or layers[-1][0].shape[1] != ACTION_SIZE:
            raise DeployFileError(
                f"network maps {layers[0][0].shape[0]} -> {layers[-1][0].shape[1]}, "
                f"expected {OBS_SIZE} -> {ACTION_SIZE}"
            )
        gaits = [
            Gait(
                g["name"],
                np.asarray(arrays[f"gait/{g['name']}/qpos"], np.float64),
                np.asarray(arrays[f"gait/{g['name']}/qvel"], np.float64),
                float(g["design_speed"]),
                (float(g["speed_range"][0]), float(g["speed_range"][1])),
            )
            for g in header["gaits"]
        ]
        int_tables = (
            "motor_qpos",
            "motor_qvel",
            "passive_qpos",
            "passive_qvel",
            "ref_qpos_obs",
            "ref_qvel_obs",
            "robot_obs_mirror_perm",
            "ref_obs_mirror_perm",
            "motor_mirror_perm",
            "qpos_mirror_perm",
            "qvel_mirror_perm",
        )
        float_tables = (
            "robot_obs_mirror_sign",
            "ref_obs_mirror_sign",
            "motor_mirror_sign",
            "qpos_mirror_sign",
            "qvel_mirror_sign",
            "kp",
            "kd",
            "gear",
            "motor_torque_limit",
            "no_load_speed",
            "tracking_joint_weights",
        )
        tables = {k: _index(arrays, k) for k in int_tables}
        tables.update({k: np.asarray(arrays[k], np.float64) for k in float_tables})
        f32 = lambda name: np.asarray(arrays[name], np.float32)  # noqa: E731
        return cls(
            header,
            layers,
            f32("obs_mean"),
            f32("obs_std"),
            float(header["obs_clip"]),
            f32("action_scale"),
            gaits,
            tables,
        )

    def prepare(self) -> None:
        """Build the fast-path tables now: a bad table fails at load, and the first control call
        costs no more than the others."""
        self._reference_observation_tables, self._robot_gather, self._pd_constants  # noqa: B018

    # -- timing ---------------------------------------------------------------------------------

    @property
    def control_dt(self) -> float:
        return float(self.header["control_dt"])

    @property
    def phases(self) -> int:
        return int(self.header["phases"])

    @property
    def cycle_time(self) -> float:
        return self.phases * self.control_dt

    @property
    def mirror(self) -> bool:
        return bool(self.header["mirror"])

    def is_mirrored(self, phase: int) -> bool:
        return self.mirror and phase >= self.phases // 2

    def next_phase(self, phase: int, cycle: int) -> tuple[int, int]:
        nxt = phase + 1
        return nxt % self.phases, cycle + nxt // self.phases

    # -- reference ------------------------------------------------------------------------------

    def gait_for(self, speed: float) -> Gait:
        _check_finite_scalar("speed", speed)
        for g in self.gaits:
            if g.speed_range[0] - SPEED_TOLERANCE <= speed <= g.speed_range[1] + SPEED_TOLERANCE:
                return g
        ranges = {g.name: g.speed_range for g in self.gaits}
        raise ObservationError(f"speed {speed} m/s is outside every exported gait's range: {ranges}")

    def reference_state(
        self, speed: float, phase: int, cycle: int, yaw: float, origin
    ) -> tuple[np.ndarray, np.ndarray]:
        """World-frame reference qpos, qvel at (phase, cycle) for the commanded speed and heading;
        translation scaled by speed / design speed as in the paper."""
        g = self.gait_for(speed)
        return _scaled_reference(g, phase, self._scale(g, speed), self.cycle_time, speed, cycle, yaw, origin)

    # -- observation ----------------------------------------------------------------------------
    # The definitions first (reference_observation), then the fast path built from them at load:
    # the robot computer calls observation() every 30 ms, so it gathers with precomputed indices.

    def reference_observation(self, ref_qpos, ref_qvel, yaw: float, mirrored: bool) -> np.ndarray:
        """The reference values (REFERENCE_OBS_SIZE): qpos without pelvis x/y, qvel, in the heading frame."""
        t = self.tables
        q = ref_qpos.copy()
        q[3:7] = quat_mul(yaw_quat(-yaw), ref_qpos[3:7])
        v = ref_qvel.copy()
        v[0:3] = rotate_z(ref_qvel[0:3], -yaw)
        ref = np.concatenate([q[t["ref_qpos_obs"]], v[t["ref_qvel_obs"]]])
        return t["ref_obs_mirror_sign"] * ref[t["ref_obs_mirror_perm"]] if mirrored else ref

    @functools.cached_property
    def _reference_observation_tables(self) -> dict:
        """Per gait: (mirrored, phase) -> (base, slope) with reference obs = base + scale * slope.

        In the heading frame the yaw cancels (the reference is rotated by yaw, then back), the
        origin and the cycle only move x/y (not observed), and the speed scaling only multiplies
        the forward velocity: so the reference values are affine in scale = speed / design speed."""
        tables = {}
        for g in self.gaits:
            base = np.zeros((2, self.phases, REFERENCE_OBS_SIZE))
            slope = np.zeros((2, self.phases, REFERENCE_OBS_SIZE))
            for mirrored in (0, 1):
                for p in range(self.phases):
                    q0, v0 = _scaled_reference(g, p, 0.0, self.cycle_time, 0.0, 0, 0.0, np.zeros(2))
                    q1, v1 = _scaled_reference(g, p, 1.0, self.cycle_time, 0.0, 0, 0.0, np.zeros(2))
                    base[mirrored, p] = self.reference_observation(q0, v0, 0.0, bool(mirrored))
                    slope[mirrored, p] = (
                        self.reference_observation(q1, v1, 0.0, bool(mirrored)) - base[mirrored, p]
                    )
            tables[g.name] = (base, slope, g.qpos[:, self.tables["motor_qpos"]].copy())
        return tables

    @functools.cached_property
    def _robot_gather(self) -> np.ndarray:
        """Indices into concat(qpos, qvel, accel) of the robot values (before the heading
        rotation), in the layout's (and env.robot_observation's) order."""
        t, nq, nv = self.tables, self.header["nq"], self.header["nv"]
        blocks = {
            "pelvis_height": [2],
            "pelvis_orientation": [3, 4, 5, 6],
            "motor_pos": t["motor_qpos"],
            "pelvis_lin_vel": nq + np.arange(3),
            "pelvis_ang_vel": nq + np.arange(3, 6),
            "motor_vel": nq + t["motor_qvel"],
            "pelvis_accel": nq + nv + np.arange(3),
            "passive_pos": t["passive_qpos"],
            "passive_vel": nq + t["passive_qvel"],
        }
        if [(n, len(blocks.get(n, ()))) for n, _ in layout.ROBOT_OBS_BLOCKS] != list(layout.ROBOT_OBS_BLOCKS):
            raise DeployFileError(
                f"robot observation tables {[(n, len(b)) for n, b in blocks.items()]} do not "
                f"match the layout {layout.ROBOT_OBS_BLOCKS}"
            )
        return np.concatenate([blocks[n] for n, _ in layout.ROBOT_OBS_BLOCKS]).astype(np.intp)

    def robot_observation(self, qpos, qvel, accel, yaw: float) -> np.ndarray:
        """The robot values (ROBOT_OBS_SIZE), in the heading frame, not mirrored. Raises
        ObservationError for a wrong size or a non-finite value."""
        inputs = {
            "qpos": _checked(qpos, "qpos", self.header["nq"]),
            "qvel": _checked(qvel, "qvel", self.header["nv"]),
            "accel": _checked(accel, "accel", 3),
        }
        raw = np.concatenate(tuple(inputs.values()))
        if not np.isfinite(raw).all():  # one check on the fast path; the message finds the culprit
            raise ObservationError(_non_finite_message(inputs))
        _check_finite_scalar("yaw", yaw)
        o = raw[self._robot_gather]
        # Orientation relative to the heading: yaw_quat(-yaw) * q, written out (x=y=0 in yaw_quat).
        c, s = math.cos(yaw / 2), math.sin(yaw / 2)
        w, x, y, z = o[_QUAT].tolist()
        o[_QUAT] = (c * w + s * z, c * x + s * y, c * y - s * x, c * z - s * w)
        # World linear velocity in the heading frame: rotate x, y by -yaw.
        c, s = math.cos(yaw), math.sin(yaw)
        vx, vy = o[_VXY].tolist()
        o[_VXY] = (c * vx + s * vy, c * vy - s * vx)
        return o

    def _scale(self, g: Gait, speed: float) -> float:
        return speed / g.design_speed if abs(g.design_speed) > 1e-6 else 0.0

    def observation(
        self, qpos, qvel, accel, phase: int, cycle: int, yaw: float, origin, speed: float
    ) -> np.ndarray:
        """The policy's OBS_SIZE inputs, exactly as dass_mjx.env.observe builds them. (cycle and origin
        do not enter: the observation holds no world x/y; they are kept for one signature.)"""
        t = self.tables
        mirrored = self.is_mirrored(phase)
        robot = self.robot_observation(qpos, qvel, accel, yaw)
        if mirrored:
            robot = t["robot_obs_mirror_sign"] * robot[t["robot_obs_mirror_perm"]]
        g = self.gait_for(speed)
        base, slope, _ = self._reference_observation_tables[g.name]
        nphase = (phase + 1) % self.phases
        half = int(mirrored)
        return np.concatenate((robot, base[half, nphase] + self._scale(g, speed) * slope[half, nphase]))

    # -- network --------------------------------------------------------------------------------

    def mean_action(self, obs) -> np.ndarray:
        """The deterministic action for one raw observation (OBS_SIZE,), in the policy's (possibly
        mirrored) frame: z-score, clip, relu MLP, tanh, action scale."""
        obs = np.asarray(obs)
        if obs.shape != (OBS_SIZE,):
            raise ObservationError(f"observation must have shape ({OBS_SIZE},), got {obs.shape}")
        if not np.isfinite(obs).all():
            raise ObservationError(_non_finite_message({"observation": obs}))
        x = (obs.astype(np.float32) - self.obs_mean) / self.obs_std
        np.minimum(np.maximum(x, -self.obs_clip, out=x), self.obs_clip, out=x)  # np.clip costs more here
        for w, b in self.layers[:-1]:
            x = x @ w
            x += b
            np.maximum(x, 0.0, out=x)
        w, b = self.layers[-1]
        return np.tanh(x @ w + b) * self.action_scale

    def unmirror_action(self, action, phase: int) -> np.ndarray:
        t = self.tables
        return t["motor_mirror_sign"] * action[t["motor_mirror_perm"]] if self.is_mirrored(phase) else action

    def pd_targets(
        self, qpos, qvel, accel, phase: int, cycle: int, yaw: float, origin, speed: float
    ) -> np.ndarray:
        """Joint-side PD targets (ACTION_SIZE,) for the control period that starts now: action (back in the
        robot's frame) plus the next phase's reference motor positions (which no speed, heading
        or origin changes)."""
        obs = self.observation(qpos, qvel, accel, phase, cycle, yaw, origin, speed)
        action = self.unmirror_action(self.mean_action(obs), phase)
        ref_motors = self._reference_observation_tables[self.gait_for(speed).name][2]
        return action + ref_motors[(phase + 1) % self.phases]

    # -- PD at the servo rate -------------------------------------------------------------------

    @functools.cached_property
    def _pd_constants(self):
        t = self.tables
        return (
            t["kp"],
            t["kd"],
            1.0 / t["gear"],
            t["gear"] / t["no_load_speed"],
            2.0 * t["motor_torque_limit"],
            t["motor_torque_limit"],
        )

    def pd_torque(self, target, motor_pos, motor_vel) -> np.ndarray:
        """Motor-side torque command (MuJoCo ctrl) for joint-side targets: P/D on the output side,
        divided by the gear, limited by the motor's torque-speed line; the formula of
        cassie_model.pd_motor_command, no feed-forward."""
        kp, kd, inv_gear, speed_ratio, twice_limit, limit_max = self._pd_constants
        motor_torque = (kp * (target - motor_pos) - kd * motor_vel) * inv_gear
        # limit = clip(2 tau_max (1 - |w_motor| / w_max), 0, tau_max)
        limit = np.minimum(np.maximum(twice_limit * (1.0 - np.abs(motor_vel) * speed_ratio), 0.0), limit_max)
        return np.minimum(np.maximum(motor_torque, -limit), limit)

    # -- the 2019 tracking reward (for sim-to-sim checks) ---------------------------------------

    def tracking_reward(self, qpos, qvel, ref_qpos, yaw: float) -> float:
        """r = 0.5 exp(-J) + 0.3 exp(-C) + 0.2 exp(-10 O), as dass_mjx.rewards.tracking."""
        m = self.tables["motor_qpos"]
        joint = 30.0 * float(np.sum(self.tables["tracking_joint_weights"] * (ref_qpos[m] - qpos[m]) ** 2))
        com = (qpos[0] - ref_qpos[0]) ** 2 + (qpos[1] - ref_qpos[1]) ** 2 + qvel[2] ** 2
        rel = quat_mul(yaw_quat(-yaw), qpos[3:7])
        orient = rel[1] ** 2 + rel[2] ** 2 + wrap_angle(quat_yaw(qpos[3:7]) - yaw) ** 2
        return float(0.5 * math.exp(-joint) + 0.3 * math.exp(-com) + 0.2 * math.exp(-10.0 * orient))


def _scaled_reference(
    g: Gait, phase: int, scale: float, cycle_time: float, speed: float, cycle: int, yaw: float, origin
) -> tuple[np.ndarray, np.ndarray]:
    """As dass_mjx.env.reference_state, for one gait and its speed scale."""
    qpos, qvel = g.qpos[phase].copy(), g.qvel[phase].copy()
    x = qpos[0] * scale + cycle * speed * cycle_time
    qpos[0:2] = rotate_z((x, qpos[1]), yaw) + np.asarray(origin, dtype=np.float64)
    qpos[3:7] = quat_mul(yaw_quat(yaw), qpos[3:7])
    qvel[0:2] = rotate_z((qvel[0] * scale, qvel[1]), yaw)
    return qpos, qvel


def _non_finite_message(inputs: dict[str, np.ndarray]) -> str:
    bad = {
        name: np.flatnonzero(~np.isfinite(x)).tolist()
        for name, x in inputs.items()
        if not np.isfinite(x).all()
    }
    return "non-finite input (NaN or inf): " + "; ".join(
        f"{name} at indices {idx}" for name, idx in bad.items()
    )


def _check_finite_scalar(name: str, value) -> None:
    if not math.isfinite(value):
        raise ObservationError(f"{name} must be finite, got {value}")


def _checked(x, name: str, size: int) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.shape != (size,):
        raise ObservationError(f"{name} must have shape ({size},), got {x.shape}")
    return x


# ---------------------------------------------------------------------------------------------
# The control loop's state on the robot: phase clock, commanded speed and heading.


@dataclass
class Controller:
    """Holds what changes between policy calls: phase, completed cycles, heading, reference origin.

    act() is called once per control period with the latest robot state and advances the phase."""

    policy: DeployedPolicy
    speed: float
    yaw: float = 0.0
    phase: int = 0
    cycle: int = 0
    origin: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def __post_init__(self):
        self.policy.gait_for(self.speed)  # fail now on a speed no exported gait serves
        _check_finite_scalar("yaw", self.yaw)

    def reset(self, phase: int = 0, origin=(0.0, 0.0), yaw: float | None = None) -> None:
        if not 0 <= phase < self.policy.phases:
            raise ObservationError(f"phase must be in [0, {self.policy.phases}), got {phase}")
        origin = np.asarray(origin, dtype=np.float64)
        if origin.shape != (2,) or not np.isfinite(origin).all():
            raise ObservationError(f"origin must be 2 finite numbers (world x, y), got {origin.tolist()}")
        if yaw is not None:
            _check_finite_scalar("yaw", yaw)
            self.yaw = float(yaw)
        self.phase, self.cycle, self.origin = int(phase), 0, origin

    def observation(self, qpos, qvel, accel) -> np.ndarray:
        return self.policy.observation(
            qpos, qvel, accel, self.phase, self.cycle, self.yaw, self.origin, self.speed
        )

    def act(self, qpos, qvel, accel) -> np.ndarray:
        """PD targets for the next control period; the phase moves on by one. A bad input raises
        ObservationError (see the module docstring) and leaves the phase as it was."""
        target = self.policy.pd_targets(
            qpos, qvel, accel, self.phase, self.cycle, self.yaw, self.origin, self.speed
        )
        self.phase, self.cycle = self.policy.next_phase(self.phase, self.cycle)
        return target

    def reference(self) -> tuple[np.ndarray, np.ndarray]:
        """The reference the robot should be at now (after act(): the period's target)."""
        return self.policy.reference_state(self.speed, self.phase, self.cycle, self.yaw, self.origin)
