"""The main job on the embedded default: python -m experiments.main [--out results/main]

A few minutes on a CPU, with the shipped experts (dass_mjx/data/experts/), every number measured
in the run:

1. physics self-check: Cassie held in the air under PD and dropped in MuJoCo C, and the same start
   stepped in MJX (loop closure, tracking error, MJX/C agreement);
2. DASS tuples of the stepping-in-place expert (in_place.npz, its own action noise, 0 m/s), and a
   (16, 16) student fitted to them (Table I's "600 samples" row: experiments.compress);
3. robustness of expert and student side by side: Table I's four conditions, 400-step episodes,
   a few per condition, both policies in one batched MJX run (cumulative reward, falls);
4. the student exported to the numpy-only runtime (dass_mjx.export) and run in MuJoCo C
   (dass_mjx.sim2sim), beside its MJX numbers;
5. a picture of that MuJoCo C rollout (experiments.render's drawing; needs EGL or OSMesa);
6. where to look next.

Writes to --out (default results/main): summary.json (everything printed), student.npz (policy
file), student.deploy.npz (deployment file), dass.npz (the tuples), rollout.png.

The design pipeline A-F is `python -m experiments.pipeline --preset cpu-smoke` (its CPU smoke
scale trains policies too small to walk) or `--preset gpu` on a GPU.
"""

# ruff: noqa: I001
from __future__ import annotations

# First: experiments.render picks MuJoCo's OpenGL backend (MUJOCO_GL=egl unless set), which must
# happen before mujoco is imported.
from experiments import render

import concurrent.futures
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jp
import mujoco
import numpy as np
from mujoco import mjx

import cassie_model as cm
from dass_mjx import dass
from dass_mjx import env as env_lib
from dass_mjx import evaluate as eval_lib
from dass_mjx import compile_cache, export, networks, provenance, sim2sim, supervised
from dass_mjx.cli_checks import require_positive
from dass_mjx.runtime import DeployedPolicy
from dass_mjx.presets.compress import PRESETS as TABLE_I_PRESETS
from dass_mjx.presets.compress import Preset
from experiments import compress

# The run's scale: Table I's "600 samples" row (dass_mjx.presets.compress, preset cpu) with one seed, 8
# collecting robots (2400 states visited for 900 tuples) and three episodes per robustness condition.
MAIN = dataclasses.replace(
    TABLE_I_PRESETS["cpu"], seeds=1, small_samples=600, envs_per_speed=8, eval_episodes=3, relabel_rounds=0
)
HIDDEN = (16, 16)
STUDENT = "student (16, 16)"

NEXT = {
    "the design pipeline A-F (CPU smoke scale: runs every stage, its policies are too small to walk)": "python -m experiments.pipeline --preset cpu-smoke --out results/pipeline",
    "on a GPU: train an expert": "python -m experiments.train_expert --expert forward --preset gpu --out runs/forward --policy-out forward.npz",
    "on a GPU: Table I at the paper's scale": "python -m experiments.compress --preset full --out results/compress",
    "on a GPU: policies A-F at the paper's scale": "python -m experiments.pipeline --preset gpu --out results/pipeline-gpu --time-budget-s 1500",
    "results and findings": "docs/table1/, docs/distill/, docs/pipeline-cpu/, docs/pipeline-gpu/, benchmarks/results/SUMMARY.md",
    "deploying a policy": "docs/deployment.md; python -m experiments.export, python -m experiments.sim2sim",
}


@dataclasses.dataclass
class Args:
    out: Path = Path("results/main")
    expert: Path = compress.DEFAULT_EXPERT  # the stepping-in-place expert
    samples: int = MAIN.samples  # DASS training tuples for the student
    validation: int = MAIN.validation  # held-out DASS tuples (validation loss)
    envs: int = MAIN.envs_per_speed  # robots of the DASS collection
    rollout_steps: int = MAIN.rollout_steps  # their horizon, control steps
    max_iterations: int = MAIN.max_iterations  # of the student's fit (it stops earlier on its tolerance)
    episodes: int = MAIN.eval_episodes  # robustness episodes per condition and policy
    steps: int = MAIN.eval_steps  # control steps per episode (robustness and MuJoCo C)
    sim2sim_episodes: int = 4
    frames: int = 6  # of the rollout picture
    seed: int = 0


# ---------------------------------------------------------------------------------------------
# 1. Physics self-check


def closure_error(model, data) -> float:
    rows = data.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY
    return float(np.abs(data.efc_pos[rows][:12]).max()) if rows.any() else 0.0


def mjx_step_program():
    """mjx.step of Cassie at its keyframe, traced in the caller's thread (a trace beside another
    thread's trace misses the persistent cache: dass_mjx.compile_cache); simulate compiles it."""
    model = cm.load_mj_model()
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, 0)
    mujoco.mj_forward(model, d)
    mx, dx = mjx.put_model(model), mjx.put_data(model, d)
    return jax.jit(mjx.step).lower(mx, dx), mx, dx


def simulate(program) -> dict:
    """PD hold and drop in MuJoCo C, and 100 steps of MJX against C from the keyframe (program:
    mjx_step_program's, traced ahead in the caller's thread)."""
    lowered, mx, dx = program
    lay = cm.layout()
    target = lay.home_qpos[lay.motor_qpos]
    held = cm.load_mj_model(hold_pelvis=True)
    d = mujoco.MjData(held)
    mujoco.mj_resetDataKeyframe(held, d, 0)
    for _ in range(1000):  # 2 s of PD hold, pelvis held in the air
        d.ctrl[:] = cm.pd_motor_command(target, d.qpos[lay.motor_qpos], d.qvel[lay.motor_qvel])
        mujoco.mj_step(held, d)
    hold = {
        "motor_error_rad": float(np.abs(d.qpos[lay.motor_qpos] - target).max()),
        "closure_m": closure_error(held, d),
    }

    model = cm.load_mj_model()
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, 0)
    worst = 0.0
    for _ in range(250):  # 0.5 s drop without control
        mujoco.mj_step(model, d)
        worst = max(worst, closure_error(model, d))
    drop = {"max_closure_m": worst, "finite": bool(np.isfinite(d.qpos).all())}

    mujoco.mj_resetDataKeyframe(model, d, 0)
    mujoco.mj_forward(model, d)
    t0 = time.perf_counter()
    step = lowered.compile()
    for _ in range(100):
        mujoco.mj_step(model, d)
        dx = step(mx, dx)
    agree = {
        "qpos_max_abs_diff": float(np.abs(np.asarray(dx.qpos) - d.qpos).max()),
        "seconds_incl_compile": time.perf_counter() - t0,
    }
    return {
        "pd_hold_in_air": hold,
        "drop": drop,
        "mjx_vs_c_100_steps": agree,
        "mass_kg": float(model.body_mass.sum()),
    }


# ---------------------------------------------------------------------------------------------
# 2-5. Expert -> DASS tuples -> student -> robustness -> numpy runtime -> MuJoCo C -> picture


def preset_of(args: Args) -> Preset:
    """Args as Table I's preset record (compress.robustness_rows reads it)."""
    return dataclasses.replace(
        MAIN,
        small_samples=args.samples,
        samples=args.samples,
        validation=args.validation,
        envs_per_speed=args.envs,
        rollout_steps=args.rollout_steps,
        eval_episodes=args.episodes,
        eval_steps=args.steps,
        max_iterations=args.max_iterations,
    )


def env_config(header: dict, preset: Preset) -> env_lib.EnvConfig:
    """The expert's gaits, as experiments.compress sets them up."""
    return env_lib.EnvConfig(
        gaits=compress.expert_gaits(header), max_steps=max(preset.rollout_steps, preset.eval_steps)
    )


def compress_expert(env_params, expert, source, preset: Preset, out: Path, seed: int) -> dict:
    """DASS tuples of the expert at 0 m/s (its own action noise), a validation split held out, and
    the (16, 16) student fitted to the rest; the student saved as a policy file that records its env."""
    cfg = dass.CollectConfig(
        speeds=(0.0,),
        tuples_per_speed=preset.samples + preset.validation,
        envs_per_speed=preset.envs_per_speed,
        steps=preset.rollout_steps,
        seed=seed,
    )
    data = dass.collect(env_params, expert, cfg, source)
    dass.save_dataset(out / "dass.npz", data)
    train, val = dass.split(data, preset.validation, seed)
    sup = supervised.SupervisedConfig(
        hidden=HIDDEN, max_iterations=preset.max_iterations, window=preset.window, seed=seed
    )
    student, fit = supervised.train_on_dataset(train, sup, validation=val, log_std=expert.log_std)
    path = supervised.save_student(
        out / "student.npz",
        student,
        fit,
        sup,
        train.checksum(),
        command=" ".join(["python -m experiments.main", *sys.argv[1:]]),
        # config.env: the env the student is evaluated and exported with (the expert's gaits)
        extra={
            "expert": source,
            "config": {**dataclasses.asdict(sup), "env": dataclasses.asdict(env_params.cfg)},
        },
    )
    return {
        "student": student,
        "file": str(path),
        "dataset": str(out / "dass.npz"),
        "tuples": len(data),
        "train_tuples": len(train),
        "validation_tuples": len(val),
        "train_loss": fit.train_loss,
        "validation_loss": fit.validation_loss,
        "iterations": fit.iterations,
        "stopped_by": fit.stopped_by,
        "fit_wall_s": fit.wall_s,
    }


def robustness_table(env_params, expert, student, preset: Preset, seed: int) -> dict:
    """Policy -> condition -> {cumulative_reward, falls, episodes}: Table I's robustness protocol at
    0 m/s, both policies in one batched run (compress.robustness_rows)."""
    rows = compress.robustness_rows(env_params, {"expert": expert, STUDENT: student}, seed, preset, 0.0)
    return {
        policy: {
            c: {
                "cumulative_reward": r[c],
                "falls": round(r[f"{c}/fall_rate"] * preset.eval_episodes),
                "episodes": preset.eval_episodes,
                "fall_rate": r[f"{c}/fall_rate"],
            }
            for c in eval_lib.ROBUSTNESS_CONDITIONS
        }
        for policy, r in rows.items()
    }


def robustness_program(env_params, policies, preset: Preset) -> tuple:
    """The arguments of the one program robustness_table runs (eval_lib.robustness_many: the
    policies stacked, every condition's robots of every policy; their shapes are what counts)."""
    speeds = jp.zeros(preset.eval_episodes, jp.float32)
    tasks = [eval_lib.condition_tasks(env_params, c, speeds) for c in eval_lib.ROBUSTNESS_CONDITIONS]
    tasks = jax.tree.map(lambda *xs: jp.concatenate(xs * len(policies)), *tasks)
    num_envs = preset.eval_episodes * len(eval_lib.ROBUSTNESS_CONDITIONS) * len(policies)
    return (
        env_lib.program_params(env_params),
        networks.stack_policies(policies),
        jax.random.PRNGKey(0),
        num_envs,
        preset.eval_steps,
        tasks,
        0.0,
    )


def signature(args: tuple):
    return jax.tree.map(lambda x: jax.typeof(x) if isinstance(x, jax.Array) else x, args)


def compile_robustness_ahead(pool, env_params, expert, preset: Preset):
    """Compile robustness_table's program in the background while the DASS tuples are collected and
    the student fitted, into the persistent compilation cache, where robustness_table's own call
    finds it (as train.AheadEvaluator does for training). The student's place is taken by the
    expert: stacked, both are padded to the widest network, so the program is the same (checked in
    the summary, "ahead_compile_matched"). None without a cache."""
    if not jax.config.jax_compilation_cache_dir:
        return None
    args = robustness_program(env_params, [expert, expert], preset)
    lowered = eval_lib._run.lower(*args)  # here: only compiles run beside other work (compile_cache)

    def ahead():
        lowered.compile()
        return signature(args)

    return pool.submit(ahead)


def in_mujoco_c(deploy_file: Path, episodes: int, steps: int, seed: int) -> tuple[dict, dict]:
    """The deployment file read back by the numpy runtime and run in MuJoCo C from random phases
    and headings; (summary, one recorded episode for the picture). No JAX: it runs in a background
    thread while the main thread traces (dass_mjx.compile_cache)."""
    deployed = DeployedPolicy.load(deploy_file)
    cfg = sim2sim.Sim2SimConfig(steps=steps)
    episodes_ = sim2sim.run_episodes(deployed, sim2sim.sample_starts(deployed, episodes, seed), cfg)
    summary = {
        "deploy_file": str(deploy_file),
        "bytes": deploy_file.stat().st_size,
        **sim2sim.summarize(episodes_),
    }
    model = sim2sim.load_model(deployed, cfg)
    start = sim2sim.EpisodeStart(speed=deployed.gaits[0].design_speed, phase=0, yaw=0.0)
    return summary, {
        **sim2sim.run_episode(model, deployed, start, cfg, record=True),
        "model": model,
        "start": start,
    }


def picture(recorded: dict, path: Path, frames: int) -> dict:
    """An image strip of the recorded MuJoCo C rollout (experiments.render's drawing)."""
    shown = render.frame_indices(len(recorded["qpos"]), frames)
    try:
        strip = render.render_strip(
            recorded["model"], recorded["qpos"][shown], recorded["start"].yaw, 360, 420
        )
    except SystemExit as err:  # no OpenGL context: say so, keep the run's other results
        return {"file": None, "error": str(err)}
    render.save_image(path, strip)
    return {
        "file": str(path),
        "control_steps_shown": shown.tolist(),
        "episode_steps": recorded["steps"],
        "end": recorded["end"],
        "mean_tracking": float(recorded["tracking"].mean()),
    }


# ---------------------------------------------------------------------------------------------
# Report


def table_markdown(table: dict) -> str:
    conditions = list(eval_lib.ROBUSTNESS_CONDITIONS)
    lines = ["| policy | " + " | ".join(conditions) + " |", "|---" * (len(conditions) + 1) + "|"]
    for policy, row in table.items():
        cells = [
            f"{row[c]['cumulative_reward']:.1f} ({row[c]['falls']}/{row[c]['episodes']} fell)"
            for c in conditions
        ]
        lines.append(f"| {policy} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def report(summary: dict) -> str:
    s = summary
    sim, comp, c = s["simulation"], s["compression"], s["mujoco_c"]
    return "\n".join(
        [
            f"Physics: PD hold in the air {sim['pd_hold_in_air']['motor_error_rad']:.4f} rad, loop closure "
            f"{sim['drop']['max_closure_m'] * 1000:.2f} mm through a drop, MJX vs MuJoCo C after 100 steps "
            f"{sim['mjx_vs_c_100_steps']['qpos_max_abs_diff']:.1e}.",
            f"Compression: {comp['train_tuples']} DASS tuples of {s['expert']} into a {list(HIDDEN)} student "
            f"(training loss {comp['train_loss']:.2e}, validation {comp['validation_loss']:.2e}, "
            f"{comp['iterations']} iterations): {comp['file']}",
            f"Robustness at 0 m/s, mean cumulative reward over {s['settings']['steps']} control steps "
            f"(episodes that fell):",
            "",
            table_markdown(s["robustness"]),
            "",
            f"MuJoCo C (numpy runtime, {c['deploy_file']}): {c['episodes']} episodes, mean step tracking reward "
            f"{c['mean_step_tracking_reward']:.3f} (MJX, no noise: "
            f"{s['robustness'][STUDENT]['no_noise']['cumulative_reward'] / s['settings']['steps']:.3f} per step), "
            f"{round(c['fall_rate'] * c['episodes'])} fell, mean {c['mean_episode_steps']:.0f} steps.",
            f"Picture: {s['picture']['file'] or s['picture']['error']}",
            "",
            "Next:",
            *[f"  {what}: {where}" for what, where in NEXT.items()],
            "",
            f"Wall time {s['wall_s']['total']:.0f} s; everything above is in {s['out']}/summary.json.",
        ]
    )


def timed(walls: dict, name: str, fn, *a, **kw):
    t0 = time.perf_counter()
    out = fn(*a, **kw)
    walls[name] = time.perf_counter() - t0
    print(f"[{name}: {walls[name]:.0f} s]", flush=True)
    return out


def run(args: Args) -> dict:
    """Everything above; returns what summary.json holds. The physics self-check and the compile of
    the robustness program run in background threads beside the collection (a 2-core CPU spends
    most of a cold run compiling, one program per core)."""
    start = time.perf_counter()
    walls: dict = {}
    preset = preset_of(args)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    with concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="main-bg") as pool:
        physics = pool.submit(timed, walls, "physics", simulate, mjx_step_program())
        expert, header, source = compress.load_expert(args.expert)
        env_params = env_lib.make_params(env_config(header, preset))
        ahead = compile_robustness_ahead(pool, env_params, expert, preset)
        comp = timed(
            walls, "dass_and_student", compress_expert, env_params, expert, source, preset, out, args.seed
        )
        student = comp.pop("student")
        simulation = physics.result()
        print(json.dumps({"simulation": simulation}, indent=1), flush=True)
        deploy_file = out / "student.deploy.npz"
        timed(walls, "export", export.export_policy, Path(comp["file"]), deploy_file)  # JAX: this thread
        c_part = pool.submit(
            timed, walls, "mujoco_c", in_mujoco_c, deploy_file, args.sim2sim_episodes, args.steps, args.seed
        )
        ahead_sig = timed(walls, "robustness_compile_wait", ahead.result) if ahead is not None else None
        table = timed(walls, "robustness", robustness_table, env_params, expert, student, preset, args.seed)
        c_summary, recorded = c_part.result()
    pic = timed(walls, "picture", picture, recorded, out / "rollout.png", args.frames)
    walls["total"] = time.perf_counter() - start
    summary = {
        "out": str(out),
        "expert": str(args.expert),
        "settings": {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(args).items()},
        "simulation": simulation,
        "compression": comp,
        "robustness": table,
        "mujoco_c": c_summary,
        "picture": pic,
        "next": NEXT,
        "device": provenance.device_description(),
        "compile_cache": jax.config.jax_compilation_cache_dir,
        # the program compiled ahead (with the expert in the student's place) is the one that ran
        "ahead_compile_matched": bool(
            signature(robustness_program(env_params, [expert, expert], preset))
            == signature(robustness_program(env_params, [expert, student], preset))
        ),
        "ahead_compiled": ahead_sig is not None,
        "wall_s": walls,
    }
    compress.write_json(out / "summary.json", summary)
    return summary


def check_args(args: Args) -> None:
    """Counts positive and the collection able to give its tuples, before anything compiles."""
    for field in (
        "samples",
        "validation",
        "envs",
        "rollout_steps",
        "max_iterations",
        "episodes",
        "steps",
        "sim2sim_episodes",
        "frames",
    ):
        require_positive(f"--{field.replace('_', '-')}", getattr(args, field))
    if args.samples + args.validation > args.envs * args.rollout_steps:
        raise SystemExit(
            f"--samples + --validation ({args.samples + args.validation}) exceed the --envs * "
            f"--rollout-steps = {args.envs * args.rollout_steps} states the collection visits"
        )
    if not args.expert.is_file():
        raise SystemExit(f"--expert {args.expert}: no such file")


def main(argv=None) -> dict:
    args = parse(argv)
    check_args(args)
    from dass_mjx import xla_cpu

    xla_cpu.configure()  # before the first computation (XLA's CPU thread-pool wedge on big vmaps)
    compile_cache.enable()
    summary = run(args)
    print(report(summary), flush=True)
    return summary


def parse(argv) -> Args:
    import tyro

    return tyro.cli(Args, args=argv, description=__doc__)


if __name__ == "__main__":
    main()
