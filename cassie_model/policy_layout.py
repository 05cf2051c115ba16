"""The policy's interface with Cassie, named once: the observation's blocks (name, size, order) and
the action's size. The env builds the observation in this order, the numpy runtime reads it back,
DASS datasets, exports and design measures slice it by these names, and the deployment file
carries the block list (checked when it is loaded).

Standard library only: dass_mjx.runtime runs on the robot computer with numpy alone and imports
this module; importing it loads neither MuJoCo nor JAX (cassie_model loads robot.py, and MuJoCo
with it, on the first use of one of robot.py's names).

Observation, OBS_SIZE numbers: the robot part (what the robot's sensors give, env.robot_observation;
mirrored in the second half cycle), then the reference part (the reference motion at the next
phase, env.reference_observation). Orientations and linear velocities are relative to the target
heading; angular velocities are in the pelvis frame (MuJoCo's free-joint qvel[3:6]).

Action, ACTION_SIZE numbers: PD-target offsets (rad) of the motors in MOTOR_NAMES' order, added to
the reference's motor positions.
"""

from __future__ import annotations

SIDES = ("left", "right")
MOTOR_PARTS = ("hip-roll", "hip-yaw", "hip-pitch", "knee", "foot")
# Passive joints the observation carries (per leg), in the order of the authors' environment.
OBSERVED_PASSIVE_PARTS = ("shin", "tarsus", "foot")
MOTOR_NAMES = tuple(f"{s}-{p}" for s in SIDES for p in MOTOR_PARTS)
# Joints whose reference position and velocity the observation holds, per leg: the motors, then the
# observed passive joints, each joint once (the foot motor drives the joint named "foot").
REFERENCE_JOINT_PARTS = (
    *(p for p in MOTOR_PARTS if p not in OBSERVED_PASSIVE_PARTS),
    *OBSERVED_PASSIVE_PARTS,
)

_MOTORS = len(MOTOR_NAMES)
_PASSIVE = len(SIDES) * len(OBSERVED_PASSIVE_PARTS)
_REF_JOINTS = len(SIDES) * len(REFERENCE_JOINT_PARTS)

# (name, size) in the observation's order.
ROBOT_OBS_BLOCKS = (
    ("pelvis_height", 1),  # qpos[2] (state estimator)
    ("pelvis_orientation", 4),  # quaternion (w, x, y, z) relative to the target heading (IMU filter)
    ("motor_pos", _MOTORS),  # motor encoders
    ("pelvis_lin_vel", 3),  # world linear velocity in the heading frame (state estimator)
    ("pelvis_ang_vel", 3),  # pelvis frame (IMU gyro)
    ("motor_vel", _MOTORS),
    ("pelvis_accel", 3),  # IMU accelerometer
    ("passive_pos", _PASSIVE),  # OBSERVED_PASSIVE_PARTS per leg (joint encoders)
    ("passive_vel", _PASSIVE),
)
REFERENCE_OBS_BLOCKS = (  # qpos without pelvis x/y, then qvel, at REFERENCE_JOINT_PARTS
    ("ref_pelvis_height", 1),
    ("ref_pelvis_orientation", 4),
    ("ref_joint_pos", _REF_JOINTS),
    ("ref_pelvis_lin_vel", 3),
    ("ref_pelvis_ang_vel", 3),
    ("ref_joint_vel", _REF_JOINTS),
)
OBS_BLOCKS = ROBOT_OBS_BLOCKS + REFERENCE_OBS_BLOCKS
# Reference blocks taken from qpos, the rest from qvel.
REFERENCE_QPOS_BLOCKS = ("ref_pelvis_height", "ref_pelvis_orientation", "ref_joint_pos")

ROBOT_OBS_SIZE = sum(size for _, size in ROBOT_OBS_BLOCKS)
REFERENCE_OBS_SIZE = sum(size for _, size in REFERENCE_OBS_BLOCKS)
OBS_SIZE = ROBOT_OBS_SIZE + REFERENCE_OBS_SIZE
ACTION_SIZE = _MOTORS

# Layout versions, written into deployment files, ONNX models and DASS datasets: bump when a block
# changes meaning (the block list itself is also written and checked).
OBS_LAYOUT = "cassie-obs/1"
ACTION_LAYOUT = "cassie-pd-offset/1"


def _slices() -> dict[str, slice]:
    out, start = {}, 0
    for name, size in OBS_BLOCKS:
        out[name], start = slice(start, start + size), start + size
    out["robot"], out["reference"] = slice(0, ROBOT_OBS_SIZE), slice(ROBOT_OBS_SIZE, OBS_SIZE)
    return out


# Block name (or "robot", "reference") -> its slice of the observation: obs[..., OBS_SLICES["motor_pos"]].
OBS_SLICES = _slices()
# The same within the robot part (the first blocks) and within the reference part alone.
ROBOT_OBS_SLICES = {name: OBS_SLICES[name] for name, _ in ROBOT_OBS_BLOCKS}
REFERENCE_OBS_SLICES = {
    name: slice(OBS_SLICES[name].start - ROBOT_OBS_SIZE, OBS_SLICES[name].stop - ROBOT_OBS_SIZE)
    for name, _ in REFERENCE_OBS_BLOCKS
}


def obs_blocks_record() -> list[list]:
    """The block list as a file header holds it (JSON): [[name, size], ...]."""
    return [[name, size] for name, size in OBS_BLOCKS]


def obs_blocks_mismatch(blocks) -> str | None:
    """None if `blocks` (a header's [[name, size], ...]) is this layout; else what differs, naming
    the first block that does."""
    try:
        theirs = [(str(name), int(size)) for name, size in blocks]
    except (TypeError, ValueError) as err:
        return f"unreadable ({type(err).__name__}: {err}): expected [[name, size], ...]"
    for i, (got, want) in enumerate(zip(theirs, OBS_BLOCKS)):
        if got != want:
            return f"block {i} is {got[0]!r} of size {got[1]}, this layout has {want[0]!r} of size {want[1]}"
    if len(theirs) != len(OBS_BLOCKS):
        extra = theirs[len(OBS_BLOCKS) :] or OBS_BLOCKS[len(theirs) :]
        which = "the file adds" if len(theirs) > len(OBS_BLOCKS) else "the file lacks"
        return f"{len(theirs)} blocks, this layout has {len(OBS_BLOCKS)} ({which} {[n for n, _ in extra]})"
    return None
