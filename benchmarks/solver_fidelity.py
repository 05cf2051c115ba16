"""The shipped experts in MuJoCo C under each cheaper solver setting of benchmarks.solver_settings:
does a policy trained with the model's settings (Newton 4, line search 8, dt 2 ms) still walk the
same when the physics is cheaper? Written to benchmarks/results/solver-fidelity-<device>.json.

    python -m benchmarks.solver_fidelity              # 4 experts x 7 settings x 32 episodes (CPU)
    python -m benchmarks.solver_fidelity --quick      # smoke run: one expert, two settings, 2 short episodes

Each expert runs from the same starts (speed, phase, heading) under every setting, in its training
collision set (feet only) without latency, so a row differs from the model's row in the solver
alone. This is a proxy, not the adoption test: a setting whose physics a walking policy notices
(more falls, another speed) is ruled out cheaply, but adopting one still needs experts trained with
it to pass the sim-to-sim check. MuJoCo C's Newton solver is MJX's algorithm, not its code.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from benchmarks import common
from benchmarks.solver_settings import SETTINGS, described

EXPERTS = ("in_place", "forward", "backward", "fast")
EXPERT_DIR = common.REPO_DIR / "dass_mjx" / "data" / "experts"
COMPARED = ("fall_rate", "mean_step_tracking_reward", "mean_speed_error", "mean_speed")


def physics_settings(quick: bool) -> list[tuple]:
    """SETTINGS without the matmul-precision rows (MuJoCo C has none), the model's first."""
    rows = [row for row in SETTINGS if row[4] == "default"]
    return rows[:2] if quick else rows


def parse_args(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--quick", action="store_true", help="one expert, two settings, 2 episodes of 20 steps"
    )
    parser.add_argument("--experts", nargs="+", choices=EXPERTS, default=list(EXPERTS))
    parser.add_argument("--episodes", type=int, default=32)
    parser.add_argument(
        "--steps", type=int, default=None, help="control steps per episode; default the env's 400"
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.quick:
        args.experts, args.episodes, args.steps = args.experts[:1], 2, 20
    if args.episodes < 1 or (args.steps is not None and args.steps < 1):
        parser.error("--episodes and --steps must be >= 1")
    return args


def measure(policy, starts, setting: tuple, steps: int | None) -> dict:
    """One expert under one setting: sim2sim.summarize's figures."""
    from dass_mjx import sim2sim

    _, iterations, ls_iterations, timestep, _ = setting
    cfg = sim2sim.Sim2SimConfig(
        sim_dt=timestep, solver_iterations=iterations, ls_iterations=ls_iterations, steps=steps
    )
    return {**described(setting), **sim2sim.summarize(sim2sim.run_episodes(policy, starts, cfg))}


def with_differences(rows: list[dict]) -> list[dict]:
    """One expert's rows with each compared figure's difference to its first (the model's) row."""
    base = rows[0]
    return [{**r, **{f"{k}_vs_model": r[k] - base[k] for k in COMPARED}} for r in rows]


def main(argv=None) -> dict:
    args = parse_args(argv)
    from dass_mjx import export, sim2sim
    from dass_mjx.runtime import DeployedPolicy

    common.print_device()
    experts = {}
    with tempfile.TemporaryDirectory() as tmp:
        for expert in args.experts:
            deployed = export.export_policy(EXPERT_DIR / f"{expert}.npz", Path(tmp) / f"{expert}.deploy.npz")
            policy = DeployedPolicy.load(deployed)
            starts = sim2sim.sample_starts(policy, args.episodes, args.seed)
            rows = []
            for setting in physics_settings(args.quick):
                rows = with_differences([*rows, measure(policy, starts, setting, args.steps)])
                r = rows[-1]
                print(
                    f"{expert:9s} {r['setting']:32s} falls {r['fall_rate']:.2f} ({r['fall_rate_vs_model']:+.2f}) "
                    f"tracking {r['mean_step_tracking_reward']:.3f} ({r['mean_step_tracking_reward_vs_model']:+.3f}) "
                    f"speed {r['mean_speed']:+.3f} m/s ({r['mean_speed_vs_model']:+.3f})",
                    flush=True,
                )
            experts[expert] = rows
    record = {
        "config": vars(args),
        "experts": experts,
        "note": "MuJoCo C, the experts' training collision set, no latency; a proxy, not the adoption test",
    }
    common.write_result("solver-fidelity" + ("-smoke" if args.quick else ""), record)
    return record


if __name__ == "__main__":
    main()
