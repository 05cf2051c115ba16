"""SUMMARY.md from every result JSON in a results directory (CPU and GPU alike).

    python -m benchmarks.summary [--results-dir DIR] [--readme README.md]

One short table per benchmark; each row names the device and where its numbers came from. A
file this module has no table for is still listed, with its top-level keys. --readme also rewrites
the performance block of README.md (between its perf markers) from the GPU results.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from benchmarks import common
from benchmarks.time_to_walk import summarize as _summarize_time_to_walk


def _num(x, digits: int = 0) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    return f"{x:,.{digits}f}"


def _table(header: list[str], rows: list[list]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return out + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]


def _device(rec: dict) -> str:
    d = rec.get("device", {})
    kind = d.get("device_kind", "?")
    kind = f"CPU {d.get('cpu', '')} ({d.get('cpu_cores', '?')} cores)" if kind == "cpu" else kind
    return f"{kind}; jax {d.get('jax', '?')}, mujoco {d.get('mujoco', '?')}"


def _origin(rec: dict) -> str:
    return (
        rec.get("source")
        or f"measured {rec.get('timestamp', '?')} (commit {rec.get('device', {}).get('git_commit')})"
    )


def physics(rec: dict) -> list[str]:
    res = rec["results"]
    native = {r["batch"]: r["steps_per_s"] for r in res.get("native", [])}
    rows = [
        [r["batch"], _num(r["steps_per_s"]), _num(native.get(r["batch"])), _num(r.get("compile_s"), 1)]
        for r in res["mjx"]
    ]
    head = f"dt {res['timestep']} s, {res['solver']} x{res['iterations']}, native on {res['native_threads']} threads"
    return [head, ""] + _table(["batch", "MJX steps/s", "native MuJoCo steps/s", "MJX compile s"], rows)


def env_overhead(rec: dict) -> list[str]:
    rows = [
        [
            r["batch"],
            _num(r["control_steps_per_s"]),
            _num(r["env_physics_steps_per_s"]),
            _num(r["raw_physics_steps_per_s"]),
            _num(r["ratio"], 3),
            f"{_num(r['env_compile_s'], 1)} / {_num(r['raw_compile_s'], 1)}",
        ]
        for r in rec["results"]
    ]
    cfg = rec["config"]
    head = f"{cfg['actions']} actions, {rec['results'][0]['substeps']} substeps per control step, {cfg['control_steps']} control steps per scan"
    return [head, ""] + _table(
        [
            "envs",
            "control steps/s",
            "= physics steps/s",
            "raw mjx.step steps/s",
            "ratio",
            "compile s env / raw",
        ],
        rows,
    )


def _peak(r: dict) -> str:
    b = r.get("device_peak_bytes", r.get("host_maxrss_bytes"))
    where = "GPU" if "device_peak_bytes" in r else "host RSS"
    return "-" if b is None else f"{b / 2**30:.2f} GiB {where}"


def training(rec: dict) -> list[str]:
    ok = [r for r in rec["results"] if "error" not in r]
    failed = [
        f"{r['impl']} at {r['num_envs']} envs failed: {r['error'][:160]}"
        for r in rec["results"]
        if "error" in r
    ]
    rows = [
        [
            r.get("impl", "ours"),
            r.get("expert", "-"),
            r["num_envs"],
            "x".join(map(str, r["hidden"])),
            f"{r['unroll']}/{r['minibatches']}/{r['epochs']}",
            _num(r["steps_per_s"]),
            _num(r.get("rollout_ratio"), 2),
            _num(r.get("compile_s", r.get("first_iteration_s")), 1),
            _peak(r),
        ]
        for r in ok
    ]
    out = _table(
        [
            "impl",
            "expert",
            "envs",
            "hidden",
            "unroll/minibatches/epochs",
            "env steps/s incl. learning",
            "/ rollout-only env steps/s",
            "compile s (or first iteration)",
            "peak memory",
        ],
        rows,
    )
    out += [""] + failed if failed else []
    if any("rollout_ratio" in r for r in ok):
        out += [
            "",
            "/ rollout-only: divided by env-overhead's control steps/s at the same envs on the same card "
            "(a separate run; `-` where env-overhead has no such case).",
        ]
    return out + _notes(rec)


def _notes(rec: dict) -> list[str]:
    """A result file's note and what it left unmeasured, as paragraphs under its table."""
    return [
        line
        for key, label in (("note", "Note"), ("not_measured", "Not measured"))
        if rec.get(key)
        for line in ("", f"{label}: {rec[key]}")
    ]


def _first_without_falls(run: dict) -> float | None:
    """Wall s of the first timed evaluation with at most 5 % falls (the goal's fall criterion alone)."""
    return next((e["wall_s"] for e in run["evaluations"] if e.get("wall_s") and e["fall_rate"] <= 0.05), None)


def _stopped_at(run: dict) -> str:
    """Where a seed that missed the goal stopped: its last evaluation, or its cap where none ran
    (evaluations wait for the rollouts' tracking to reach the benchmark's gate)."""
    if run["evaluations"]:
        return f"seed {run['seed']} at {_num(run['evaluations'][-1]['wall_s'])} s"
    return f"seed {run['seed']} at iteration {run['iterations']}, before any evaluation"


def _by_setting(rec: dict) -> dict[str, list[dict]]:
    """The runs of each setting (PPO and reward), in the file's order."""
    groups: dict[str, list[dict]] = {}
    for r in rec["runs"]:
        groups.setdefault(r.get("setting", ""), []).append(r)
    return groups


def _time_to_walk_spread(runs: list[dict]) -> str:
    s = _summarize_time_to_walk(runs)
    spread = (
        (f"median {_num(s['median_s'])} s, " if s.get("median_s") is not None else "")
        + f"mean {_num(s['mean_s'])} s, std {_num(s['std_s'])} s, range {_num(s['min_s'])}-{_num(s['max_s'])} s"
        if "mean_s" in s
        else "no seed met the goal"
    )
    stopped = [_stopped_at(r) for r in runs if not r["goal_met"]]
    if stopped and "mean_s" in s:  # censored seeds: their times are only known to be longer
        spread += (
            f" over the seeds that met it; stopped before it: {', '.join(stopped)} (their times to the goal "
            "are longer than these)"
        )
    return f"{s['seeds_meeting_goal']} of {s['seeds']} seeds met the goal: {spread}."


def time_to_walk(rec: dict) -> list[str]:
    rows = [
        [
            r.get("setting", ""),
            r["seed"],
            _num(r["goal_met"]),
            r["iterations"],
            f"{r['env_steps'] / 1e6:.1f} M",
            _num(r["wall_s_to_goal"]),
            _num(_first_without_falls(r)),
            _num(r["first_iteration_s"]),
            r.get(
                "protocol", f"evaluated every {rec['config']['eval_every']} iterations, stopped at the goal"
            ),
        ]
        for r in rec["runs"]
    ]
    spreads = [f"{label}: {_time_to_walk_spread(runs)}" for label, runs in _by_setting(rec).items()]
    return (
        _table(
            [
                "setting",
                "seed",
                "goal met",
                "iterations",
                "env steps",
                "wall s to goal (cold)",
                "wall s to <= 5 % falls",
                "first iteration s",
                "protocol",
            ],
            rows,
        )
        + [""]
        + [f"- {line}" for line in spreads]
        + _notes(rec)
    )


def dass(rec: dict) -> list[str]:
    rows = [
        [r["envs"], r["steps"], _num(r["tuples_per_s"]), _num(r["compile_and_first_s"], 1)]
        for r in rec["collection"]
    ]
    out = _table(["envs", "steps", "tuples/s", "compile + first s"], rows)
    c = rec.get("compression")
    if c:
        out += [
            "",
            f"Compression: {c['tuples']} tuples into {tuple(c['hidden'])} in {c['wall_s_incl_compile']:.1f} s "
            f"incl. compile ({c['iterations']} iterations, {c['stopped_by']}).",
        ]
    return out + _notes(rec)


def policy_latency(rec: dict) -> list[str]:
    rows = [
        [
            size,
            _num(r["pd_targets_mirrored_half"]["median_us"], 1),
            _num(r["mlp_mean_action"]["median_us"], 1),
            _num(r.get("meets_goal")),
        ]
        for size, r in rec["results"].items()
    ]
    return _table(
        ["policy", "full call us (median)", "MLP alone us", f"<= {rec['config']['goal_us']} us"], rows
    )


def timestep(rec: dict) -> list[str]:
    c = rec.get("chosen", {})
    return [
        f"Chosen: dt {c.get('timestep')} s, {c.get('solver')} solver, {c.get('iterations')} iterations "
        f"(largest passing dt {c.get('largest_passing_dt')})."
    ]


def compile_once(rec: dict) -> list[str]:
    """Per phase of the compile-once benchmark: the first iterations and evaluations, and the first
    iteration's time since the process started."""
    rows = [
        [
            phase,
            " / ".join(_num(x, 1) for x in r["iteration_s"][:3]),
            " / ".join(_num(x, 1) for x in r["eval_s"]),
            _num(r["first_iteration_since_process_start_s"], 1),
        ]
        for phase, r in rec["results"].items()
        if phase != "summary"
    ]
    return _table(["phase", "iterations 1 / 2 / 3 s", "evaluations s", "first iteration since start s"], rows)


def compile_flags(rec: dict) -> list[str]:
    """Per invocation of the compile-flags benchmark: each variant's cold-process times and their
    ratios to that invocation's default."""

    def ratio(r, key):
        return f" ({r[key]:.2f}x)" if key in r and r["variant"] != "default" else ""

    rows = [
        [i + 1, r["variant"], r["error"][:80], "", "", ""]
        if "error" in r
        else [
            i + 1,
            r["variant"],
            "",
            _num(r["to_first_iteration_s"], 1) + ratio(r, "to_first_iteration_vs_default"),
            _num(r["first_iteration_s"], 1) + ratio(r, "first_iteration_vs_default"),
            _num(r["steady_iteration_s"], 2) + ratio(r, "steady_iteration_vs_default"),
        ]
        for i, run in enumerate(rec["runs"])
        for r in run["rows"]
    ]
    return _table(
        ["run", "variant", "error", "to first iteration s", "first iteration s", "steady iteration s"], rows
    )


def solver_settings(rec: dict) -> list[str]:
    """Per run of the solver-settings benchmark: each setting's speeds as ratios to that run's model row."""
    rows = [
        [
            i + 1,
            r["setting"],
            f"{_k(r['control_steps_per_s'])} ({r['control_steps_per_s_vs_model']:.2f}x)",
            f"{_k(r['raw_physics_steps_per_s'])} ({r['raw_physics_steps_per_s_vs_model']:.2f}x)",
            _num(r["fell_fraction"], 2),
        ]
        for i, run in enumerate(rec["runs"])
        for r in run["rows"]
    ]
    return _table(
        ["run", "setting", "env control steps/s", "raw physics steps/s", "fell (zero actions)"], rows
    )


def solver_fidelity(rec: dict) -> list[str]:
    """Per expert and setting: its falls, tracking and speed in MuJoCo C, and their change from the
    model's settings."""
    rows = [
        [
            expert,
            r["setting"],
            f"{r['fall_rate']:.2f} ({r['fall_rate_vs_model']:+.2f})",
            f"{r['non_finite_episodes']}",
            f"{r['mean_step_tracking_reward']:.3f} ({r['mean_step_tracking_reward_vs_model']:+.3f})",
            f"{r['mean_speed']:+.3f} ({r['mean_speed_vs_model']:+.3f})",
        ]
        for expert, expert_rows in rec["experts"].items()
        for r in expert_rows
    ]
    head = ["expert", "setting", "falls", "diverged", "step tracking", "speed m/s"]
    return _table(head, rows)


def design_iteration(rec: dict) -> list[str]:
    """Per phase (cold, warm and the baselines run beside them) of one guided design iteration: its parts in seconds."""
    keys = (
        "guide_collection_s",
        "ppo_setup_s",
        "ppo_compile_s",
        "ppo_train_s",
        "ppo_eval_s",
        "compression_s",
    )
    rows = [
        [phase, _num(r["design_iteration_s"], 1), *(_num(r["parts"][k], 1) for k in keys)]
        for phase, r in rec["results"].items()
        if phase != "summary"
    ]
    head = ["phase", "design iteration s", *(k.removesuffix("_s").replace("_", " ") + " s" for k in keys)]
    return _table(head, rows)


FORMATTERS = {
    "physics": physics,
    "env-overhead": env_overhead,
    "training": training,
    "time-to-walk": time_to_walk,
    "dass": dass,
    "policy-latency": policy_latency,
    "timestep": timestep,
    "compile-once": compile_once,
    "compile-flags": compile_flags,
    "solver-settings": solver_settings,
    "solver-fidelity": solver_fidelity,
    "design-iteration": design_iteration,
    "design-iteration-gpu-newton2": design_iteration,
}
TITLES = {
    "physics": "Physics: MJX vs native MuJoCo (steps/s summed over the batch)",
    "env-overhead": "Env overhead: env control steps vs raw physics steps",
    "training": "Training throughput (PPO iteration incl. rollout and learning)",
    "time-to-walk": "Time to walk (forward expert meets the issue-4 goal)",
    "dass": "DASS collection and supervised compression",
    "policy-latency": "Numpy policy latency (one core)",
    "timestep": "Timestep study",
    "compile-once": "Compile once: cold process, the same process with another reward, a warm process",
    "compile-flags": "Cold compile against XLA's compile options (a fresh process per variant, empty cache)",
    "solver-settings": "Physics cost per control step by solver setting (speed only; Newton 2 adopted by the gpu expert presets)",
    "solver-fidelity": "The shipped experts in MuJoCo C under each solver setting (change from the model's)",
    "design-iteration": "One guided design iteration (B_rl's guide, its PPO run, compression B), cold and warm",
    "design-iteration-gpu-newton2": "The same design iteration at the gpu-newton2 variant (Newton 2 training physics)",
}


def load(results_dir: Path) -> list[tuple[Path, dict]]:
    out = []
    for path in sorted(results_dir.glob("*.json")):
        try:
            out.append((path, json.loads(path.read_text())))
        except (OSError, json.JSONDecodeError) as err:
            print(f"skipping {path}: {err}")
    return out


def _base_name(rec: dict, path: Path) -> str:
    return rec.get("name", path.stem).removesuffix("-quick")


def with_rollout_ratios(records: list[tuple[Path, dict]]) -> list[tuple[Path, dict]]:
    """GPU training rows get `rollout_ratio`: their env steps/s over the env-overhead benchmark's
    rollout-only control steps/s at the same number of envs on the same card, where measured. Only on
    GPUs: the two come from separate runs, and on a shared CPU their loads differ too much to divide."""
    rollout = {
        (_device(r), m["batch"]): m["control_steps_per_s"]
        for p, r in records
        if _base_name(r, p) == "env-overhead" and r.get("device", {}).get("backend") == "gpu"
        for m in r.get("results", [])
    }

    def with_ratio(row: dict, device: str) -> dict:
        env_steps_per_s = rollout.get((device, row.get("num_envs")))
        if env_steps_per_s is None or "steps_per_s" not in row:
            return row
        return dict(row, rollout_ratio=row["steps_per_s"] / env_steps_per_s)

    return [
        (
            path,
            dict(rec, results=[with_ratio(row, _device(rec)) for row in rec["results"]])
            if _base_name(rec, path) == "training"
            else rec,
        )
        for path, rec in records
    ]


def render(records: list[tuple[Path, dict]]) -> str:
    records = with_rollout_ratios(records)
    lines = [
        "# Benchmark summary",
        "",
        "Generated by `python -m benchmarks.summary` from every JSON in this directory; "
        "benchmarks/README.md says what each number means.",
        "",
    ]
    order = list(FORMATTERS) + sorted({_base_name(r, p) for p, r in records} - set(FORMATTERS))
    for name in order:
        group = [(p, r) for p, r in records if _base_name(r, p) == name]
        if not group:
            continue
        lines += [f"## {TITLES.get(name, name)}", ""]
        for path, rec in group:
            lines += [f"**{path.name}**: {_device(rec)}. {_origin(rec)}.", ""]
            fmt = FORMATTERS.get(name)
            try:
                lines += fmt(rec) if fmt else [f"Keys: {', '.join(rec)}"]
            except (KeyError, TypeError, IndexError) as err:  # an older layout: still listed
                lines += [f"(no table: unexpected layout, {type(err).__name__} {err})"]
            lines.append("")
    return "\n".join(lines)


def plot_scaling(records: list[tuple[Path, dict]], path: Path) -> Path | None:
    """How throughput grows with the number of envs: env rollout (and raw physics / substeps) and
    PPO training (ours, Brax), one curve per device."""
    env = [r for p, r in records if _base_name(r, p) == "env-overhead"]
    training = [r for p, r in records if _base_name(r, p) == "training"]
    if not env and not training:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    for rec in env:
        rows = sorted(rec["results"], key=lambda r: r["batch"])
        name = _short_device(rec)
        n = [r["batch"] for r in rows]
        left.plot(n, [r["control_steps_per_s"] for r in rows], "o-", label=f"env step, {name}")
        left.plot(
            n,
            [r["raw_physics_steps_per_s"] / r["substeps"] for r in rows],
            "x--",
            label=f"raw mjx.step / substeps, {name}",
        )
    left.set(
        xscale="log",
        yscale="log",
        xlabel="envs",
        ylabel="control steps / s",
        title="Env rollout (no learning)",
    )
    for rec in training:
        name = _short_device(rec)
        for impl in ("ours", "brax"):
            rows = sorted(
                (r for r in rec["results"] if r["impl"] == impl and not r.get("expert")),
                key=lambda r: r["num_envs"],
            )
            if rows:
                right.plot(
                    [r["num_envs"] for r in rows],
                    [r["steps_per_s"] for r in rows],
                    "o-",
                    label=f"{impl}, {name}",
                )
    right.set(
        xscale="log", yscale="log", xlabel="envs", ylabel="env steps / s incl. learning", title="PPO training"
    )
    for ax in (left, right):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}", flush=True)
    return path


def _short_device(rec: dict) -> str:
    d = rec.get("device", {})
    return f"CPU {d.get('cpu_cores', '?')} cores" if d.get("backend") == "cpu" else d.get("device_kind", "?")


def write_summary(results_dir: Path | None = None) -> Path:
    results_dir = Path(results_dir or common.results_dir())
    path = results_dir / "SUMMARY.md"
    records = load(results_dir)
    path.write_text(render(records))
    print(f"wrote {path}", flush=True)
    plot_scaling(records, results_dir / "scaling.png")
    return path


# ---------------------------------------------------------------------------------------------
# README's performance block: headline figures of one accelerator's results.

README_START, README_END = (
    "<!-- perf:start (python -m benchmarks.summary --readme README.md) -->",
    "<!-- perf:end -->",
)


def _k(x: float) -> str:
    return f"{x / 1e6:.2f} M" if x >= 1e6 else f"{x / 1e3:.1f} k"


def readme_block(records: list[tuple[Path, dict]]) -> list[str]:
    """Rows for the README from the accelerators' files; with more than one card, each row names its card."""
    gpu = [(p, r) for p, r in records if r.get("device", {}).get("backend") == "gpu"]
    if not gpu:
        return ["(no GPU results yet)"]
    devices = {
        r["device"]["device_kind"]: r["device"] for _, r in gpu
    }  # card -> its device record, file order
    rows = []
    for card in devices:
        by = {_base_name(r, p): r for p, r in gpu if r["device"]["device_kind"] == card}
        for order, (name, what, figure) in enumerate(_README_ROWS):
            text = figure(by[name]) if name in by else None
            if text:
                rows.append((order, what + (f", {card}" if len(devices) > 1 else ""), text))
    files = ", ".join(f"`*-{common.device_slug(d)}.json` ({card})" for card, d in devices.items())
    return [
        f"Generated from `benchmarks/results/` {files}; every table and its caveats: "
        "`benchmarks/results/SUMMARY.md`.",
        "",
    ] + _table(["what", "figure"], [r[1:] for r in sorted(rows)])


def _physics_figure(rec: dict) -> str:
    r = rec["results"]
    native = max((n["steps_per_s"] for n in r.get("native", [])), default=None)
    return ", ".join(f"{_k(m['steps_per_s'])} at {m['batch']}" for m in r["mjx"]) + (
        f" envs; native MuJoCo on {r.get('native_threads')} threads: {_k(native)}" if native else ""
    )


def _benchmark_rows(rec: dict) -> list[dict]:
    return [r for r in rec["results"] if not r.get("expert") and "error" not in r]


def _training_figure(rec: dict) -> str:
    bench = [r for r in _benchmark_rows(rec) if tuple(r["hidden"]) == (256, 256)]
    return ", ".join(
        f"{r['impl']} {_k(r['steps_per_s'])} at {r['num_envs']} ({_peak(r)})"
        for r in sorted(bench, key=lambda r: (r["num_envs"], r["impl"]))
    )


def _width_figure(rec: dict) -> str | None:
    """Ours at the width sweep's env count (the largest one with a width other than (256, 256)), by
    width; None when no other width was run."""
    ours = [r for r in _benchmark_rows(rec) if r["impl"] == "ours"]
    counts = {r["num_envs"] for r in ours if tuple(r["hidden"]) != (256, 256)}
    if not counts:
        return None
    n = max(counts)
    rows = sorted((r for r in ours if r["num_envs"] == n), key=lambda r: r["hidden"])
    return (
        ", ".join(f"{'x'.join(map(str, r['hidden']))} {_k(r['steps_per_s'])}" for r in rows) + f" at {n} envs"
    )


def _time_to_walk_figure(rec: dict) -> str:
    def one(r):  # a wall time without a timed evaluation is an upper bound (the goal was met by then)
        if not r["goal_met"] and not r["evaluations"]:
            return f"{_stopped_at(r)}: not met"
        if not r["goal_met"]:
            last = r["evaluations"][-1]
            stable = _first_without_falls(r)
            head = f"seed {r['seed']}: not met by its last evaluation at {last['wall_s'] / 60:.1f} min"
            return head + (
                f" (no falls from {stable / 60:.1f} min; then tracking {last['mean_step_tracking_reward']:.2f},"
                f" speed error {last['mean_speed_error']:.2f} m/s)"
                if stable
                else ""
            )
        bound = "<= " if r["evaluations"][0].get("wall_s") is None else ""
        return f"seed {r['seed']}: {bound}{r['wall_s_to_goal'] / 60:.1f} min"

    def group(label, runs):
        s = _summarize_time_to_walk(runs)
        median = s.get("median_s") if len(runs) > 1 else None
        spread = (
            (f"; median {median / 60:.1f} min" if median is not None else "")
            + f"; mean {s['mean_s'] / 60:.1f} min, std {s['std_s'] / 60:.1f} min over the "
            f"{s['seeds_meeting_goal']} seeds that met it"
            if s["seeds_meeting_goal"] > 1
            else ""
        )
        return (f"{label}: " if label else "") + ", ".join(one(r) for r in runs) + spread

    return "; ".join(group(label, runs) for label, runs in _by_setting(rec).items())


def _dass_figure(rec: dict) -> str:
    c = rec["collection"]
    repeated = len({r["envs"] for r in c}) < len(c)  # repeat runs of one size: name each run
    return ", ".join(
        f"{_k(r['tuples_per_s'])} at {r['envs']} envs" + (f" ({r['run']})" if repeated else "") for r in c
    )


def _solver_figure(rec: dict) -> str:
    rows = [r for run in rec["runs"] for r in run["rows"][1:]]
    base = rec["runs"][0]["rows"][0]
    return f"model's settings {_k(base['control_steps_per_s'])} at {base['batch']} envs; " + ", ".join(
        f"{r['setting']} {r['control_steps_per_s_vs_model']:.2f}x" for r in rows
    )


def _design_iteration_figure(rec: dict) -> str | None:
    res = rec["results"]
    if "warm" not in res:
        return None
    warm = res["warm"]
    return (
        f"cold {res['cold']['design_iteration_s']:.0f} s, warm {warm['design_iteration_s']:.0f} s "
        f"(target {res['summary']['target_warm_s']:.0f} s); warm: PPO training {warm['parts']['ppo_train_s']:.0f} s "
        f"({warm['parts']['ppo_iterations']} iterations), guide collection {warm['parts']['guide_collection_s']:.0f} s, "
        f"compression {warm['parts']['compression_s']:.0f} s"
        + "".join(
            f"; warm {what} {res[phase]['design_iteration_s']:.0f} s"
            for phase, what in (
                ("warm-not-ahead", "with the PPO run's programs loaded after the guide"),
                ("warm-unstored", "without stored programs"),
            )
            if phase in res
        )
    )


# (benchmark name, README row label, figure from its record or None); the README table keeps this order
_README_ROWS = [
    ("physics", "MJX physics steps/s (dt 0.002, Newton x4)", _physics_figure),
    (
        "env-overhead",
        "env control steps/s (15 physics steps each) / raw physics",
        lambda rec: ", ".join(
            f"{_k(m['control_steps_per_s'])} = {m['ratio']:.2f} of raw at {m['batch']}"
            for m in rec["results"]
        ),
    ),
    ("training", "PPO env steps/s incl. learning, (256, 256) (peak memory)", _training_figure),
    ("training", "PPO env steps/s incl. learning by network width (ours)", _width_figure),
    ("time-to-walk", "cold start to a forward expert that meets the goal", _time_to_walk_figure),
    ("dass", "DASS tuples/s", _dass_figure),
    (
        "solver-settings",
        "env control steps/s by solver setting, as ratios to the model's (Newton 2 adopted for the gpu expert presets)",
        _solver_figure,
    ),
    (
        "design-iteration",
        "one guided design iteration of the gpu preset (B_rl + B)",
        _design_iteration_figure,
    ),
    (
        "design-iteration-gpu-newton2",
        "the same at the gpu-newton2 variant (Newton 2 training physics)",
        _design_iteration_figure,
    ),
]


def write_readme(readme: Path, results_dir: Path | None = None) -> Path:
    text = readme.read_text()
    if README_START not in text or README_END not in text:
        raise SystemExit(f"{readme}: no performance markers {README_START!r} ... {README_END!r}")
    head, rest = text.split(README_START, 1)
    _, tail = rest.split(README_END, 1)
    block = "\n".join(readme_block(load(Path(results_dir or common.results_dir()))))
    readme.write_text(f"{head}{README_START}\n{block}\n{README_END}{tail}")
    print(f"wrote {readme}", flush=True)
    return readme


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results-dir", type=Path, default=None)
    parser.add_argument(
        "--readme", type=Path, default=None, help="also rewrite this README's performance block"
    )
    args = parser.parse_args(argv)
    path = write_summary(args.results_dir)
    if args.readme is not None:
        write_readme(args.readme, args.results_dir)
    return path


if __name__ == "__main__":
    main()
