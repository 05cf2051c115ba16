"""Physics cost per control step under cheaper solver settings: raw MJX physics steps/s and env
control steps/s (PD at the sim rate, 30 ms control steps) for the model's settings against fewer
Newton / line-search iterations, a longer timestep (fewer substeps) and the matmul precision, all
on one device in one run, so the rows compare as ratios.

    python -m benchmarks.solver_settings                 # GPU: 8192 envs
    python -m benchmarks.solver_settings --settings "dt 3 ms (10 substeps)"   # the model's row and this one
    python -m benchmarks.solver_settings --quick         # smoke run: 2 envs, 1 control step

A setting is only a candidate here: adopting one needs experts trained with it to pass the
sim-to-sim check in MuJoCo C (2 kHz, every capsule colliding, 2 ms latency) and the loop closures
of benchmarks.timestep_study to stay within 5 mm. This benchmark measures speed and the share of
robots that fell holding the PD pose with zero actions, nothing more.
"""

from __future__ import annotations

import argparse
import json

import jax

from benchmarks import common, env_overhead
from dass_mjx import xla_cpu

# (name, Newton iterations, line-search iterations, timestep s, matmul precision); the first row is
# the model file's settings (cassie_model/cassie.xml): the baseline of every ratio.
SETTINGS = (
    ("model (newton 4, ls 8, dt 2 ms)", 4, 8, 0.002, "default"),
    ("newton 2, ls 8", 2, 8, 0.002, "default"),
    ("newton 1, ls 8", 1, 8, 0.002, "default"),
    ("newton 2, ls 4", 2, 4, 0.002, "default"),
    ("newton 1, ls 4", 1, 4, 0.002, "default"),
    ("dt 2.5 ms (12 substeps)", 4, 8, 0.0025, "default"),
    ("dt 3 ms (10 substeps)", 4, 8, 0.003, "default"),
    ("newton 2, ls 4, dt 3 ms", 2, 4, 0.003, "default"),
    ("matmul precision highest", 4, 8, 0.002, "highest"),
)


def parse_args(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="2 envs, 1 control step, 1 repeat, two settings")
    parser.add_argument("--batch", type=int, default=8192)
    parser.add_argument("--control-steps", type=int, default=10, help="control steps per timed scan")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--settings",
        nargs="+",
        metavar="NAME",
        help="these rows of SETTINGS only (the model's row is always measured first); default all",
    )
    args = parser.parse_args(argv)
    unknown = sorted(set(args.settings or ()) - {row[0] for row in SETTINGS})
    if unknown:
        parser.error(f"unknown --settings {unknown}; known: {[row[0] for row in SETTINGS]}")
    if args.quick:
        args.batch, args.control_steps, args.repeats = 2, 1, 1
    if min(args.batch, args.control_steps, args.repeats) < 1:
        parser.error("--batch, --control-steps and --repeats must be >= 1")
    return args


def selected(args) -> tuple:
    """The settings to measure, the model's first."""
    if args.settings:
        return (SETTINGS[0], *(row for row in SETTINGS[1:] if row[0] in args.settings))
    return SETTINGS[:2] if args.quick else SETTINGS


def described(setting: tuple) -> dict:
    """A row of SETTINGS as the leading fields of a result row."""
    name, iterations, ls_iterations, timestep, precision = setting
    return {
        "setting": name,
        "newton_iterations": iterations,
        "ls_iterations": ls_iterations,
        "timestep": timestep,
        "matmul_precision": precision,
    }


def measure_setting(setting: tuple, args) -> dict:
    """One row of SETTINGS: env and raw physics speed at args.batch envs."""
    from cassie_model import robot
    from dass_mjx import env as env_lib

    _, iterations, ls_iterations, timestep, precision = setting
    cfg = env_lib.EnvConfig(
        gaits=("forward",), sim_dt=timestep, solver_iterations=iterations, ls_iterations=ls_iterations
    )
    mj = robot.load_mj_model(cfg.model_variant, timestep, iterations=iterations, ls_iterations=ls_iterations)
    params = env_lib.make_params(cfg)
    ns = argparse.Namespace(
        control_steps=args.control_steps, repeats=args.repeats, actions="zero", hidden=[256, 256], seed=0
    )
    with jax.default_matmul_precision(None if precision == "default" else precision):
        row = env_overhead.measure(params, mj, args.batch, ns)
    return {**described(setting), **row}


def adopted() -> str:
    """The row of SETTINGS that the gpu expert presets train with (dass_mjx.presets.experts)."""
    from dass_mjx.presets.experts import GPU_PHYSICS

    model = dict(zip(("solver_iterations", "ls_iterations", "sim_dt"), SETTINGS[0][1:4], strict=True))
    want = tuple({**model, **GPU_PHYSICS}.values())
    name = next(row[0] for row in SETTINGS if row[1:4] == want and row[4] == "default")
    return f"{name}: the gpu expert presets' training physics (dass_mjx.presets.experts.GPU_PHYSICS)"


def with_ratios(rows: list[dict]) -> list[dict]:
    """rows with their speeds as ratios to the first row's (the model's settings, same run)."""
    base = rows[0]
    return [
        {
            **r,
            "control_steps_per_s_vs_model": r["control_steps_per_s"] / base["control_steps_per_s"],
            "raw_physics_steps_per_s_vs_model": r["raw_physics_steps_per_s"]
            / base["raw_physics_steps_per_s"],
        }
        for r in rows
    ]


def main(argv=None) -> dict:
    args = parse_args(argv)
    xla_cpu.configure()  # before the first JAX computation (dass_mjx.xla_cpu)
    info = common.print_device()
    name = "solver-settings" + ("-smoke" if args.quick else "")
    path = common.result_path(name, info=info)
    # Each run keeps its own baseline row, so ratios only ever compare rows of one process.
    earlier = json.loads(path.read_text())["runs"] if path.exists() and not args.quick else []
    run = {"config": vars(args), "commit": info.get("git_commit"), "rows": []}
    for setting in selected(args):  # the result is written after each row: a run cut short keeps its rows
        rows = with_ratios([*run["rows"], measure_setting(setting, args)])
        run["rows"] = rows
        r = rows[-1]
        print(
            f"{r['setting']:32s} env {r['control_steps_per_s']:10.0f} control steps/s "
            f"({r['control_steps_per_s_vs_model']:.2f}x), raw physics {r['raw_physics_steps_per_s_vs_model']:.2f}x, "
            f"fell {r['fell_fraction']:.2f}",
            flush=True,
        )
        record = {
            "config": vars(args),
            "runs": [*earlier, run],
            "adopted": adopted(),
            "note": "speed only; a setting is adopted only after experts trained with it pass sim2sim",
        }
        common.write_result(name, record)
    return record


if __name__ == "__main__":
    main()
