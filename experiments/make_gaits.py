"""Generate the project's reference gaits and save them as dass_mjx/data/gait_<name>.npz.

    python -m experiments.make_gaits [--out dass_mjx/data] [--dt 0.0005] [--gaits forward fast]

Each file records its generation config and the check numbers below in its metadata. The checks
run every row through mj_forward: loop-closure residual, stance foot height above the floor and
slip, swing apex, pelvis height, pelvis displacement per cycle.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from dass_mjx import reference

COLUMNS = (
    ("max_loop_residual", "loop [m]", "{:.1e}"),
    ("stance_height_max", "stance z [m]", "{:.1e}"),
    ("stance_slip", "slip [m]", "{:.1e}"),
    ("foot_tilt_max", "tilt", "{:.1e}"),
    ("swing_apex", "apex [m]", "{:.4f}"),
    ("pelvis_height_min", "pelvis z [m]", "{:.4f}"),
    ("cycle_displacement", "dx/cycle [m]", "{:+.4f}"),
    ("design_displacement", "v*T [m]", "{:+.4f}"),
)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=reference.DATA_DIR)
    parser.add_argument("--dt", type=float, default=reference.SIM_DT)
    parser.add_argument("--gaits", nargs="*", default=list(reference.GAITS), choices=list(reference.GAITS))
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    print(f"{'gait':10s}" + "".join(f"{title:>14s}" for _, title, _ in COLUMNS) + f"{'time [s]':>10s}")
    for name in args.gaits:
        start = time.perf_counter()
        traj = reference.generate_gait(reference.GAITS[name], dt=args.dt)
        checks = reference.check_trajectory(traj)
        elapsed = time.perf_counter() - start
        # Frozen dataclass: rebuild it with the check numbers added to the generation config.
        traj = reference.ReferenceTrajectory(
            traj.name, traj.design_speed, traj.dt, traj.qpos, traj.qvel, {**traj.metadata, "checks": checks}
        )
        traj.save_npz(args.out / f"gait_{name}.npz")
        print(
            f"{name:10s}"
            + "".join(f"{fmt.format(checks[key]):>14s}" for key, _, fmt in COLUMNS)
            + f"{elapsed:10.1f}"
        )
    print(f"saved to {args.out}")


if __name__ == "__main__":
    main()
