"""The project's reference walking motions for Cassie: one periodic cycle per gait, offline, numpy.

A gait is built from a plan and inverse kinematics, not from recorded data:
  * the pelvis moves forward at the design speed, upright, yaw 0, at a constant height;
  * each leg is in stance for one half cycle and in swing for the other, so the feet alternate;
    the stance foot stays fixed in the world, flat on the floor; the swing foot lifts by
    `step_height`, moves forward by two step lengths in the world and lands with zero velocity;
  * every sample of the first half cycle (left stance, right swing) is solved through the
    closed-chain leg kinematics (damped Gauss-Newton in MuJoCo C, loop closures as residuals),
    and the second half is the first one mirrored with the pelvis advanced (exact symmetry);
  * qvel comes from periodic central differences of qpos (mj_differentiatePos, so the free
    joint's angular velocity is in the local frame, as MuJoCo uses it).

Two file formats: the project's own .npz (schema version + metadata) and the authors' raw
float64 rows of 98 columns.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from cassie_model import robot

CONTROL_DT = 0.03  # s, one policy step
CYCLE_PHASES = 28  # policy steps per walking cycle
CYCLE_TIME = CONTROL_DT * CYCLE_PHASES  # 0.84 s
HALF_PHASES = CYCLE_PHASES // 2
SIM_DT = 0.0005  # s, the authors' trajectory rate (2 kHz)

DATA_DIR = Path(__file__).resolve().parent / "data"
SCHEMA = "dass-mjx/reference-trajectory"
SCHEMA_VERSION = 1
AUTHORS_COLUMNS = 1 + 35 + 32 + 10 + 10 + 10  # time, qpos, qvel, torque, motor position, motor velocity
NQ, NV, NU = 35, 32, 10

# The leg joints the IK moves, per side (ball joint included); hip roll and yaw are set by the
# gait, shin and heel spring stay at their rest value 0 (springs unloaded in the reference).
IK_JOINT_PARTS = ("hip-pitch", "achilles-rod", "knee", "tarsus", "foot-crank", "plantar-rod", "foot")
IK_TOL = 1e-10  # m (and rad for the foot tilt), max |residual| at which a sample counts as solved
IK_DAMPING = 1e-6  # Levenberg term; only regularises the redundant loop-closure rows


@dataclass(frozen=True)
class GaitSpec:
    """What a gait should look like; everything else follows from the plan and the IK."""

    name: str
    design_speed: float  # m/s, pelvis forward speed the motion is built for
    speed_range: tuple[float, float]  # commanded speeds this gait serves (the env scales within it)
    step_height: float = 0.10  # m, swing foot apex above the floor
    pelvis_height: float = 1.0  # m, pelvis origin above the floor (home keyframe: 1.006)
    hip_roll: float = 0.0045  # rad, left leg (right is mirrored); the home keyframe's value
    foot_x: float = 0.0  # m, middle of the stride relative to the pelvis origin (home: about 0)

    @property
    def step_length(self) -> float:
        """Pelvis travel per half cycle, which is also the stance foot's travel under the pelvis."""
        return self.design_speed * CYCLE_TIME / 2.0


GAITS: dict[str, GaitSpec] = {
    g.name: g
    for g in (
        GaitSpec("in_place", 0.0, (0.0, 0.0)),
        GaitSpec("forward", 0.4, (0.0, 0.8)),
        GaitSpec("backward", -0.2, (-0.4, 0.0)),
        GaitSpec("fast", 1.0, (0.8, 1.2)),
    )
}


def _readonly(a, columns, what) -> np.ndarray:
    """A float64 copy of a (N, columns) table that nobody can change in place."""
    a = np.array(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != columns or a.shape[0] < 2:
        raise ValueError(f"{what} must have shape (N>=2, {columns}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} has non-finite values")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class ReferenceTrajectory:
    """One periodic cycle at a high rate. Row i is time i*dt; row N would be row 0 with the pelvis
    advanced by design_speed * N * dt (the cycle's displacement)."""

    name: str
    design_speed: float
    dt: float
    qpos: np.ndarray  # (N, 35)
    qvel: np.ndarray  # (N, 32)
    metadata: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be > 0, got {self.dt}")
        qpos = _readonly(self.qpos, NQ, "qpos")
        qvel = _readonly(self.qvel, NV, "qvel")
        if len(qpos) != len(qvel):
            raise ValueError(f"qpos has {len(qpos)} rows but qvel has {len(qvel)}")
        object.__setattr__(self, "qpos", qpos)
        object.__setattr__(self, "qvel", qvel)
        object.__setattr__(self, "design_speed", float(self.design_speed))
        object.__setattr__(self, "dt", float(self.dt))
        object.__setattr__(self, "metadata", dict(self.metadata))

    @property
    def n(self) -> int:
        return len(self.qpos)

    @property
    def period(self) -> float:
        return self.n * self.dt

    @property
    def time(self) -> np.ndarray:
        return np.arange(self.n) * self.dt

    @property
    def cycle_displacement(self) -> float:
        """Pelvis x travel per cycle: x(row N) - x(row 0)."""
        return self.design_speed * self.period

    def policy_rate(self, control_dt: float = CONTROL_DT) -> tuple[np.ndarray, np.ndarray]:
        """(phases, 35) qpos and (phases, 32) qvel at phase * control_dt (28 phases for 0.03 s)."""
        stride = control_dt / self.dt
        if abs(stride - round(stride)) > 1e-6 or round(stride) < 1:
            raise ValueError(f"control_dt {control_dt} is not a whole multiple of dt {self.dt}")
        stride = int(round(stride))
        phases = int(round(self.period / control_dt))
        rows = np.arange(phases) * stride
        if rows[-1] >= self.n:
            raise ValueError(f"{phases} phases of {control_dt} s do not fit {self.n} rows of {self.dt} s")
        return self.qpos[rows].copy(), self.qvel[rows].copy()

    # -- own format -----------------------------------------------------------------------------

    def save_npz(self, path) -> None:
        with open(path, "wb") as f:  # a file object keeps the path exact (np.savez would add .npz)
            np.savez_compressed(
                f,
                schema=np.array(SCHEMA),
                schema_version=np.array(SCHEMA_VERSION),
                name=np.array(self.name),
                design_speed=np.array(self.design_speed),
                dt=np.array(self.dt),
                qpos=self.qpos,
                qvel=self.qvel,
                metadata=np.array(json.dumps(self.metadata, sort_keys=True)),
            )

    @classmethod
    def load_npz(cls, path) -> ReferenceTrajectory:
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as f:
                arrays = {k: f[k] for k in f.files}
        except FileNotFoundError:
            raise
        except Exception as err:  # zipfile, pickle and format errors all mean "not our file"
            raise ValueError(f"{path}: not a readable reference .npz ({type(err).__name__}: {err})") from err
        required = ("schema", "schema_version", "name", "design_speed", "dt", "qpos", "qvel", "metadata")
        missing = [k for k in required if k not in arrays]
        if missing:
            raise ValueError(f"{path}: missing keys {missing} (expected {list(required)})")
        if str(arrays["schema"]) != SCHEMA:
            raise ValueError(f"{path}: schema {str(arrays['schema'])!r}, expected {SCHEMA!r}")
        if int(arrays["schema_version"]) != SCHEMA_VERSION:
            raise ValueError(
                f"{path}: schema version {int(arrays['schema_version'])}, this code reads {SCHEMA_VERSION}"
            )
        try:
            metadata = json.loads(str(arrays["metadata"]))
            return cls(
                str(arrays["name"]),
                float(arrays["design_speed"]),
                float(arrays["dt"]),
                arrays["qpos"],
                arrays["qvel"],
                metadata,
            )
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from err

    # -- the authors' format --------------------------------------------------------------------

    def authors_rows(self) -> np.ndarray:
        """(N, 98): time, qpos, qvel, torque (zeros, see save_authors), motor position,
        motor velocity."""
        lay = robot.layout()
        torque = np.zeros((self.n, NU))
        return np.hstack(
            [
                self.time[:, None],
                self.qpos,
                self.qvel,
                torque,
                self.qpos[:, lay.motor_qpos],
                self.qvel[:, lay.motor_qvel],
            ]
        )

    def save_authors(self, path) -> None:
        """Raw float64 rows of 98 columns, no header. The torque columns are written as zeros: this
        reference is kinematic (no contact forces are planned), and the authors' environment does not
        use the reference torque (no feed-forward)."""
        np.ascontiguousarray(self.authors_rows(), dtype="<f8").tofile(path)

    @classmethod
    def load_authors(
        cls, path, name: str = "authors", design_speed: float | None = None
    ) -> ReferenceTrajectory:
        """Read the authors' raw rows. Without design_speed it is inferred from the pelvis travel
        over the file (rounded to 1e-6 m/s); the file does not store it."""
        path = Path(path)
        size = path.stat().st_size
        row_bytes = AUTHORS_COLUMNS * 8
        if size == 0 or size % row_bytes:
            raise ValueError(
                f"{path}: {size} bytes is not a positive multiple of {row_bytes} "
                f"({AUTHORS_COLUMNS} float64 columns per row)"
            )
        rows = np.fromfile(path, dtype="<f8").reshape(-1, AUTHORS_COLUMNS)
        if len(rows) < 2:
            raise ValueError(f"{path}: needs at least 2 rows, found {len(rows)}")
        if not np.all(np.isfinite(rows)):
            raise ValueError(f"{path}: non-finite values")
        time, qpos, qvel = rows[:, 0], rows[:, 1 : 1 + NQ], rows[:, 1 + NQ : 1 + NQ + NV]
        steps = np.diff(time)
        dt = float(steps[0])
        if not dt > 0 or np.max(np.abs(steps - dt)) > 1e-9:
            raise ValueError(
                f"{path}: time column is not uniformly increasing (steps {steps.min()}..{steps.max()})"
            )
        lay = robot.layout()
        motor_pos = rows[:, 1 + NQ + NV + NU : 1 + NQ + NV + 2 * NU]
        if np.max(np.abs(motor_pos - qpos[:, lay.motor_qpos])) > 1e-6:
            raise ValueError(f"{path}: motor position columns disagree with qpos; not the 98-column layout?")
        if design_speed is None:
            design_speed = round(float((qpos[-1, 0] - qpos[0, 0]) / (time[-1] - time[0])), 6)
        return cls(name, design_speed, dt, qpos, qvel, {"source": str(path.name), "format": "authors"})


# ---------------------------------------------------------------------------------------------
# The plan: pure functions of the gait and the time within a half cycle.


def min_jerk(s):
    """0 -> 1 with zero velocity and acceleration at both ends."""
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def lift(s):
    """0 -> 1 -> 0 over the swing, zero vertical velocity at lift-off and touchdown."""
    return np.sin(np.pi * s) ** 2


def half_cycle_plan(spec: GaitSpec, s: float, floor_z: float):
    """Pelvis position and world foot targets (x, z) at fraction s in [0, 1) of the first half
    cycle: left foot in stance, right foot in swing. Pelvis x starts at 0."""
    L = spec.step_length
    pelvis = np.array([L * s, 0.0, spec.pelvis_height])
    # Stance foot: put down L/2 ahead of the stride middle, stays there while the pelvis passes.
    left = np.array([spec.foot_x + L / 2.0, floor_z])
    # Swing foot: lifted L/2 behind, lands L/2 ahead of the pelvis at the end of the half cycle.
    right = np.array([spec.foot_x - L / 2.0 + 2.0 * L * min_jerk(s), floor_z + spec.step_height * lift(s)])
    return pelvis, left, right


# ---------------------------------------------------------------------------------------------
# Closed-chain IK in MuJoCo C.


@dataclass
class _Chain:
    """Addresses the IK needs, looked up once per model."""

    model: mujoco.MjModel
    data: mujoco.MjData
    dofs: np.ndarray  # IK columns, both legs
    foot_sites: np.ndarray
    foot_bodies: np.ndarray
    foot_axis: np.ndarray  # (2, 3) foot capsule axis in each foot body frame
    foot_radius: float
    connects: list  # (body1, anchor1, body2, anchor2)
    balls: list  # (qpos address, dof address) of the achilles-rod ball joints


def _chain(model: mujoco.MjModel) -> _Chain:
    dofs = []
    for side in robot.SIDES:
        for part in IK_JOINT_PARTS:
            j = model.joint(f"{side}-{part}")
            n = 3 if model.jnt_type[j.id] == mujoco.mjtJoint.mjJNT_BALL else 1
            dofs.extend(range(model.jnt_dofadr[j.id], model.jnt_dofadr[j.id] + n))
    axes, radius = [], None
    for side in robot.SIDES:
        g = model.geom(f"{side}-foot")
        # The capsule axis is the geom's local z; express it in the foot body's frame.
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, g.quat)
        axes.append(rot.reshape(3, 3)[:, 2])
        radius = float(g.size[0])
    connects = []
    for e in range(model.neq):
        if model.eq_type[e] != mujoco.mjtEq.mjEQ_CONNECT:
            raise ValueError("the IK expects only connect equalities")
        # eq_data holds the anchor in body1's frame and, compiled from qpos0, the one in body2's frame.
        connects.append(
            (
                model.eq_obj1id[e],
                model.eq_data[e, :3].copy(),
                model.eq_obj2id[e],
                model.eq_data[e, 3:6].copy(),
            )
        )
    rods = [model.joint(f"{s}-achilles-rod").id for s in robot.SIDES]
    balls = [(model.jnt_qposadr[j], model.jnt_dofadr[j]) for j in rods]
    lay = robot.layout()
    return _Chain(
        model,
        mujoco.MjData(model),
        np.array(dofs),
        lay.foot_sites,
        lay.foot_bodies,
        np.array(axes),
        radius,
        connects,
        balls,
    )


def _point_jac(c: _Chain, body, local):
    d = c.data
    world = d.xpos[body] + d.xmat[body].reshape(3, 3) @ local
    jacp = np.zeros((3, c.model.nv))
    mujoco.mj_jac(c.model, d, jacp, None, world, body)
    return world, jacp


def _residuals(c: _Chain, qpos, targets):
    """Residual vector and its Jacobian (all dofs) for the IK: per foot the site's x and z against
    the target, the capsule axis's world z (0 = flat); per achilles rod its twist; then every
    connect constraint (3 each)."""
    m, d = c.model, c.data
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    res, jac = [], []
    for k in range(2):
        site, body = c.foot_sites[k], c.foot_bodies[k]
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jacp, None, site)
        pos = d.site_xpos[site]
        res += [pos[0] - targets[k][0], pos[2] - targets[k][1]]
        jac += [jacp[0], jacp[2]]
        axis = d.xmat[body].reshape(3, 3) @ c.foot_axis[k]
        mujoco.mj_jacBody(m, d, None, jacr, body)
        res.append(axis[2])
        jac.append(axis[1] * jacr[0] - axis[0] * jacr[1])  # z of (omega x axis)
    for qa, va in c.balls:
        # The rod's spin about its own axis (local x, where the connect anchor lies) moves nothing:
        # pin it to zero twist, quaternion x = 0, so both legs (and their mirror images) agree.
        w, x, y, z = qpos[qa : qa + 4]
        row = np.zeros(m.nv)
        row[va : va + 3] = 0.5 * np.array([w, -z, y])  # d(quat x)/d(local angular velocity)
        res.append(x)
        jac.append(row)
    for b1, a1, b2, a2 in c.connects:
        p1, j1 = _point_jac(c, b1, a1)
        p2, j2 = _point_jac(c, b2, a2)
        res.extend(p1 - p2)
        jac.extend(j1 - j2)
    return np.array(res), np.array(jac)


def solve_ik(c: _Chain, qpos_guess, targets, tol=IK_TOL, max_iter=200, damping=IK_DAMPING, max_step=0.2):
    """Damped Gauss-Newton on the IK columns. Returns (qpos, max |residual|, iterations)."""
    q = np.array(qpos_guess, dtype=np.float64)
    for it in range(max_iter):
        r, jac = _residuals(c, q, targets)
        err = np.max(np.abs(r))
        if err < tol:
            return q, err, it
        a = jac[:, c.dofs]
        step = -np.linalg.solve(a.T @ a + damping * np.eye(a.shape[1]), a.T @ r)
        step *= min(1.0, max_step / np.max(np.abs(step)))  # keep big first moves in the linear range
        dq = np.zeros(c.model.nv)
        dq[c.dofs] = step
        mujoco.mj_integratePos(c.model, q, dq, 1.0)
    r, _ = _residuals(c, q, targets)
    return q, np.max(np.abs(r)), max_iter


def _set_fixed(qpos, spec: GaitSpec, pelvis):
    """Pelvis pose and the joints the IK does not move (hip roll/yaw, springs at rest)."""
    lay = robot.layout()
    qpos[0:3] = pelvis
    qpos[3:7] = (1.0, 0.0, 0.0, 0.0)  # upright, yaw 0
    left_roll, right_roll = lay.motor_qpos[0], lay.motor_qpos[5]
    qpos[left_roll], qpos[right_roll] = spec.hip_roll, -spec.hip_roll
    qpos[lay.motor_qpos[[1, 6]]] = 0.0  # hip yaw
    qpos[lay.spring_qpos] = 0.0
    return qpos


def check_joint_ranges(model: mujoco.MjModel, qpos: np.ndarray, margin: float = 0.0) -> list[str]:
    """Names of hinge joints whose value leaves their range (by more than -margin) in any row."""
    bad = []
    for j in range(model.njnt):
        if model.jnt_limited[j] and model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
            lo, hi = model.jnt_range[j]
            v = qpos[:, model.jnt_qposadr[j]]
            if v.min() < lo + margin or v.max() > hi - margin:
                bad.append(
                    f"{model.joint(j).name} [{v.min():.3f}, {v.max():.3f}] outside [{lo:.3f}, {hi:.3f}]"
                )
    return bad


def periodic_qvel(model: mujoco.MjModel, qpos: np.ndarray, dt: float, cycle_dx: float) -> np.ndarray:
    """Central differences around the cycle; the neighbours across the seam are shifted by the
    cycle's pelvis displacement."""
    after, before = np.roll(qpos, -1, axis=0), np.roll(qpos, 1, axis=0)
    after[-1, 0] += cycle_dx
    before[0, 0] -= cycle_dx
    qvel = np.zeros((len(qpos), model.nv))
    for i in range(len(qpos)):
        mujoco.mj_differentiatePos(model, qvel[i], 2.0 * dt, before[i], after[i])
    return qvel


def generate_gait(spec: GaitSpec, dt: float = SIM_DT) -> ReferenceTrajectory:
    half = CYCLE_TIME / 2.0 / dt
    if abs(half - round(half)) > 1e-6:
        raise ValueError(f"dt {dt} does not divide the half cycle {CYCLE_TIME / 2} s")
    half = int(round(half))
    model = robot.load_mj_model()
    c = _chain(model)
    lay = robot.layout()
    floor_z = c.foot_radius  # site on the capsule axis: flat capsule touching the floor
    q = _set_fixed(lay.home_qpos.copy(), spec, [0.0, 0.0, spec.pelvis_height])
    first = np.zeros((half, model.nq))
    worst = 0.0
    for i in range(half):
        pelvis, left, right = half_cycle_plan(spec, i / half, floor_z)
        q = _set_fixed(q, spec, pelvis)
        q, err, _ = solve_ik(c, q, (left, right))
        if err > 1e-7:
            raise RuntimeError(f"{spec.name}: IK did not converge at sample {i} (residual {err:.2e} m)")
        worst = max(worst, err)
        first[i] = q
    second = robot.mirror_qpos(first)
    second[:, 0] += spec.step_length
    qpos = np.vstack([first, second])
    bad = check_joint_ranges(model, qpos)
    if bad:
        raise RuntimeError(f"{spec.name}: joint ranges violated: {bad}")
    qvel = periodic_qvel(model, qpos, dt, spec.design_speed * CYCLE_TIME)
    metadata = {
        "spec": dataclasses.asdict(spec),
        "generator": "dass_mjx.reference.generate_gait",
        "dt": dt,
        "cycle_time": CYCLE_TIME,
        "floor_z_of_foot_site": floor_z,
        "ik": {
            "method": "damped Gauss-Newton",
            "damping": IK_DAMPING,
            "tol": IK_TOL,
            "max_ik_residual": worst,
            "joints": list(IK_JOINT_PARTS),
            "fixed": "hip roll/yaw from spec, shin and heel spring 0",
        },
        "mujoco_version": mujoco.__version__,
        "torque_columns": "zeros (kinematic reference)",
    }
    return ReferenceTrajectory(spec.name, spec.design_speed, dt, qpos, qvel, metadata)


def gait_path(name: str, data_dir: Path | str = DATA_DIR) -> Path:
    if name not in GAITS:
        raise ValueError(f"unknown gait {name!r}; expected one of {sorted(GAITS)}")
    return Path(data_dir) / f"gait_{name}.npz"


def load_gait(name: str) -> ReferenceTrajectory:
    path = gait_path(name)
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing; generate it with `python -m experiments.make_gaits`")
    return ReferenceTrajectory.load_npz(path)


# ---------------------------------------------------------------------------------------------
# Checks in the simulator, used by the generator script and the tests.


def check_trajectory(traj: ReferenceTrajectory, model: mujoco.MjModel | None = None) -> dict[str, float]:
    """Kinematic checks with mj_forward on every row: loop closures, feet, pelvis, displacement.

    Stance is by design: left foot in the first half cycle, right foot in the second."""
    model = model if model is not None else robot.load_mj_model()
    d = mujoco.MjData(model)
    lay = robot.layout()
    radius = float(model.geom_size[model.geom("left-foot").id, 0])
    n, half = traj.n, traj.n // 2
    loop, feet, level = np.zeros(n), np.zeros((n, 2, 3)), np.zeros((n, 2))
    for i in range(n):
        d.qpos[:], d.qvel[:] = traj.qpos[i], traj.qvel[i]
        mujoco.mj_forward(model, d)
        eq = d.efc_type[: d.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY
        loop[i] = np.max(np.abs(d.efc_pos[: d.nefc][eq]))
        feet[i] = d.site_xpos[lay.foot_sites]
        for k, side in enumerate(robot.SIDES):
            level[i, k] = abs(d.geom(f"{side}-foot").xmat.reshape(3, 3)[2, 2])  # capsule axis z
    stance = [feet[:half, 0], feet[half:, 1]]
    swing = [feet[half:, 0], feet[:half, 1]]
    clearance = [f[:, 2] - radius for f in stance]
    slip = [np.max(np.linalg.norm(f[:, :2] - f[0, :2], axis=1)) for f in stance]
    return {
        "max_loop_residual": float(loop.max()),
        "stance_height_min": float(min(c.min() for c in clearance)),
        "stance_height_max": float(max(c.max() for c in clearance)),
        "stance_slip": float(max(slip)),
        "foot_tilt_max": float(level.max()),
        "swing_apex": float(min(f[:, 2].max() for f in swing) - radius),
        "pelvis_height_min": float(traj.qpos[:, 2].min()),
        "pelvis_height_max": float(traj.qpos[:, 2].max()),
        "cycle_displacement": float(traj.qpos[-1, 0] - traj.qpos[0, 0] + traj.qvel[-1, 0] * traj.dt),
        "design_displacement": traj.design_speed * traj.period,
    }
