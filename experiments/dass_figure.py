"""The paper's Fig. 4: the left knee over the states of a behaviour-cloning and a DASS dataset.

    python -m experiments.dass_figure --dass results/compress/dass-seed0.npz \
        --bc results/compress/bc-seed0.npz --out results/compress/figure4.png

Behaviour cloning only visits states near the limit cycle; DASS, run with the expert's noise,
also visits states around it. Left: left knee motor angle against the reference phase. Right:
the knee's phase portrait (angle against angular velocity).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

import cassie_model as cm
from dass_mjx import dass
from dass_mjx import env as env_lib

# Where the motors' positions and velocities start in the observation (cassie_model.policy_layout).
MOTOR_POS, MOTOR_VEL = cm.OBS_SLICES["motor_pos"].start, cm.OBS_SLICES["motor_vel"].start
LEFT_KNEE = cm.MOTOR_NAMES.index("left-knee")


def left_knee(dataset: dass.Dataset) -> tuple[np.ndarray, np.ndarray]:
    """(angle, velocity) of the real left knee. In the second half cycle the observation is
    mirrored (left and right swapped), so the left knee is read from the right knee's slot there."""
    mirror_on = np.array([s["env"].get("mirror", True) for s in dataset.sources])[dataset.source]
    mirrored = mirror_on & (dataset.phase >= env_lib.HALF)
    # mirror_motor puts x[PERM[i]] * SIGN[i] in slot i: the left knee lands in the slot whose PERM is it.
    slot = np.where(mirrored, int(np.flatnonzero(cm.MIRROR_MOTOR_PERM == LEFT_KNEE)[0]), LEFT_KNEE)
    sign = np.where(mirrored, cm.MIRROR_MOTOR_SIGN[slot], 1.0)
    rows = np.arange(len(dataset))
    return (dataset.obs[rows, MOTOR_POS + slot] * sign, dataset.obs[rows, MOTOR_VEL + slot] * sign)


def spread_around_cycle(dataset: dass.Dataset) -> dict:
    """How far the left knee's states lie from the limit cycle: the standard deviation of its angle
    and velocity among the tuples of each reference phase, averaged over the phases (0 for a
    dataset that only visits the cycle)."""
    angle, vel = left_knee(dataset)
    phases = [p for p in np.unique(dataset.phase) if np.count_nonzero(dataset.phase == p) > 1]
    return {
        "angle_std_rad": float(np.mean([angle[dataset.phase == p].std() for p in phases])),
        "velocity_std_rad_s": float(np.mean([vel[dataset.phase == p].std() for p in phases])),
        "tuples": len(dataset),
    }


def plot_knee(dass_set: dass.Dataset, bc_set: dass.Dataset, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_phase, ax_portrait) = plt.subplots(1, 2, figsize=(11, 4))
    for data, label, color in (
        (dass_set, "DASS (expert noise)", "tab:green"),
        (bc_set, "behaviour cloning", "tab:blue"),
    ):
        angle, vel = left_knee(data)
        ax_phase.scatter(data.phase, angle, s=6, alpha=0.5, label=label, color=color)
        ax_portrait.scatter(angle, vel, s=6, alpha=0.5, label=label, color=color)
    ax_phase.set_xlabel("reference phase"), ax_phase.set_ylabel("left knee angle (rad)")
    ax_portrait.set_xlabel("left knee angle (rad)"), ax_portrait.set_ylabel("left knee velocity (rad/s)")
    ax_phase.legend(fontsize=8)
    fig.suptitle("left knee over the expert's dataset states")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


@dataclasses.dataclass
class Args:
    dass: Path
    bc: Path
    out: Path = Path("results/compress/figure4.png")


def main(args: Args) -> Path:
    path = plot_knee(dass.load_dataset(args.dass), dass.load_dataset(args.bc), args.out)
    print(f"wrote {path}")
    return path


if __name__ == "__main__":
    from experiments import parse_cli

    main(parse_cli(Args))
