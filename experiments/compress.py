"""The paper's Table I: compress the stepping-in-place expert with DASS into small networks.

    python -m experiments.compress --preset full [--expert FILE] [--out results/compress] [--figure4]

Per seed: collect DASS tuples (expert noise) and behaviour-cloning tuples (no noise) at speed 0,
hold out a validation split, train the students of the table's rows, and run the four robustness
conditions (cumulative reward over the evaluation horizon) on every row. Rows: expert; 300 and 600
samples into (16, 16); (512, 512) and (8, 8) with 600; no noise (behaviour cloning, 600 into
(16, 16)). All rows' validation loss is measured on the DASS validation split, so the no-noise
row shows how its students do off the limit cycle. Mean +- std across seeds.

Beside the paper's rows (not in the paper): the 600 DASS tuples into (16, 16) plus the preset's
rounds of on-policy relabelling (supervised.train_with_relabelling: the student walks with the
expert's action noise, the expert labels the states it visited, a new student fits all tuples so
far), once with the student walking unperturbed and once under the four robustness conditions;
and their control, as many plain DASS tuples into (16, 16) as they fit (600 + rounds x tuples per
round), so the table tells what relabelling adds from what more tuples add. Their training loss is
on the aggregated set; --relabel-rounds 0 leaves these three rows out.

The presets and the table's rows: dass_mjx.presets.compress.

Writes to --out: table.md (also printed), results.json (every seed's numbers), table.png,
config.json (preset, command, device, expert checksum), the seed-0 datasets and all students.
--figure4 also writes figure4.png (left knee over the BC and DASS datasets, the paper's Fig. 4).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from dass_mjx import dass, networks, provenance, supervised
from dass_mjx import env as env_lib
from dass_mjx import evaluate as eval_lib
from dass_mjx.cli_checks import require_preset
from dass_mjx.errors import ConfigError
from dass_mjx.presets.compress import (
    PRESETS,
    RELABEL_HIDDEN,
    RELABEL_ROWS,
    ROWS,
    SAME_SIZE_ROW,
    Preset,
    check_relabelling,
    relabel_visit,
    relabelled_size,
    relabelling_of,
)

DEFAULT_EXPERT = Path("dass_mjx/data/experts/in_place.npz")


@dataclasses.dataclass
class Args:
    preset: str = "cpu-smoke"
    expert: Path = DEFAULT_EXPERT
    out: Path = Path("results/compress")
    speed: float = 0.0  # the stepping-in-place command
    seeds: int | None = None  # override the preset's
    max_iterations: int | None = None
    relabel_rounds: int | None = None  # override the preset's (0: no relabelling rows)
    relabel_tuples: int | None = None  # override the preset's tuples per round
    figure4: bool = False
    # run only these seeds (the others from the folder's seeds/, or later): a table's seeds as
    # separate processes into one --out; the table is written once every seed has its file
    only_seeds: tuple[int, ...] | None = None


# ---------------------------------------------------------------------------------------------
# Shared with experiments.distill


def load_expert(path: Path) -> tuple[networks.Policy, dict, dict]:
    """(policy, header, provenance source) of an expert file."""
    policy, header = networks.load_policy(path)
    return policy, header, dass.expert_source(path, header)


def expert_gaits(header: dict) -> tuple[str, ...]:
    saved = header.get("metadata", {}).get("config", {}).get("env", {})
    return tuple(saved.get("gaits") or ("in_place",))


def write_json(path: Path, payload) -> Path:
    path.write_text(json.dumps(payload, indent=1, default=str) + "\n")
    return path


def run_record(module: str, args, preset, extra: dict) -> dict:
    return {
        "command": " ".join(["python -m", module, *sys.argv[1:]]),
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(args).items()},
        "preset": dataclasses.asdict(preset),
        "device": provenance.device_description(),
        **extra,
    }


def run_key(record: dict, **extra) -> dict:
    """What makes two runs' seeds one table: the record less its command, arguments and device."""
    return {k: v for k, v in record.items() if k not in ("command", "args", "device")} | extra


def run_seeds(out: Path, seeds: int, only, key: dict, run_one) -> list | None:
    """Run the seeds of `only` (every seed when None) that have no result in out/seeds/ yet, each
    saved as it finishes (provenance.save_seed_result), so a run cut short resumes at its first
    missing seed. Returns every seed's result once all `seeds` have one, else None."""
    chosen = range(seeds) if only is None else only
    if bad := [s for s in chosen if not 0 <= s < seeds]:
        raise ConfigError(f"--only-seeds {bad}: this run has seeds 0..{seeds - 1}")
    done = {s for s in range(seeds) if provenance.load_seed_result(out, s, key) is not None}
    for seed in chosen:
        if seed in done:
            print(f"seed {seed}: its result is in {out}/seeds, kept", flush=True)
        else:
            provenance.save_seed_result(out, seed, key, run_one(seed))
    results = [provenance.load_seed_result(out, s, key) for s in range(seeds)]
    if missing := [s for s, r in enumerate(results) if r is None]:
        print(f"seeds {missing} have not run into {out} yet: the table waits for them", flush=True)
        return None
    return results


def mean_std(values) -> tuple[float, float]:
    v = np.asarray(values, float)
    return float(v.mean()), float(v.std())


def fmt(values, digits: int = 2, sci: bool = False) -> str:
    m, s = mean_std(values)
    return f"{m:.2e} +- {s:.1e}" if sci else f"{m:.{digits}f} +- {s:.{digits}f}"


# ---------------------------------------------------------------------------------------------


def collect_pair(env_params, expert, source, preset: Preset, speed: float, seed: int):
    """(DASS, behaviour-cloning) datasets at one speed: validation tuples plus the training tuples
    of the largest row of each (the relabelling rows' control where the preset has rounds)."""
    cfg = dass.CollectConfig(
        speeds=(speed,),
        tuples_per_speed=preset.samples + preset.validation,
        envs_per_speed=preset.envs_per_speed,
        steps=preset.rollout_steps,
        seed=seed,
    )
    dass_cfg = dataclasses.replace(cfg, tuples_per_speed=relabelled_size(preset) + preset.validation)
    return dass.collect(env_params, expert, dass_cfg, source), dass.collect(
        env_params, expert, dataclasses.replace(cfg, action_std=0.0), source
    )


def row_students(dass_set, bc_set, preset: Preset, seed: int):
    """Per row (and SAME_SIZE_ROW where the preset has relabelling rounds): (training set,
    validation set). Validation is the DASS split for every row."""
    pool, val = dass.split(dass_set, preset.validation, seed)
    bc_train, _ = dass.split(bc_set, preset.validation, seed)
    train = dass.subset(pool, preset.samples, seed)
    pools = {
        ("small", "dass"): dass.subset(train, preset.small_samples, seed),
        ("samples", "dass"): train,
        ("samples", "bc"): dass.subset(bc_train, preset.samples, seed),
    }
    splits = {name: (pools[(size, data)], val) for name, _, size, data in ROWS}
    if preset.relabel_rounds:
        splits[SAME_SIZE_ROW] = (pool, val)
    return splits


def robustness_rows(env_params, policies: dict, seed, preset, speed) -> dict:
    """Row name -> the four conditions' mean cumulative reward and fall rate; every row's policy
    meets the same robots, all rows in one batched run (one compiled program for every width)."""
    results = eval_lib.robustness_many(
        env_params,
        list(policies.values()),
        jax.random.PRNGKey(1000 + seed),
        preset.eval_episodes,
        speeds=(speed,),
        steps=preset.eval_steps,
    )
    return {
        row: {name: r["mean"] for name, r in result.items()}
        | {f"{name}/fall_rate": r["fall_rate"] for name, r in result.items()}
        for row, result in zip(policies, results)
    }


def row_slug(name: str) -> str:
    return name.replace(" ", "_").replace("(", "").replace(")", "").replace(",", "").replace("+", "plus")


def keep_student(out: Path, name: str, seed: int, student, fit, cfg, train, source, extra=None) -> dict:
    """Save a row's student with its provenance; its row of losses."""
    supervised.save_student(
        out / "students" / f"{row_slug(name)}-seed{seed}.npz",
        student,
        fit,
        cfg,
        train.checksum(),
        command=" ".join(["python -m experiments.compress", *sys.argv[1:]]),
        extra={"row": name, "expert": source, **(extra or {})},
    )
    return {
        "train_loss": fit.train_loss,
        "validation_loss": fit.validation_loss,
        "iterations": fit.iterations,
        "stopped_by": fit.stopped_by,
    }


def run_seed(env_params, expert, source, preset, args, seed, max_iterations, out: Path) -> dict:
    dass_set, bc_set = collect_pair(env_params, expert, source, preset, args.speed, seed)
    if seed == 0:
        dass.save_dataset(out / "dass-seed0.npz", dass_set), dass.save_dataset(out / "bc-seed0.npz", bc_set)
    rows = {"expert": {"train_loss": 0.0, "validation_loss": 0.0}}
    policies = {"expert": expert}
    splits = row_students(dass_set, bc_set, preset, seed)
    plain_rows = [(name, hidden) for name, hidden, _, _ in ROWS]
    plain_rows += [(SAME_SIZE_ROW, RELABEL_HIDDEN)] if SAME_SIZE_ROW in splits else []
    for name, hidden in plain_rows:
        train, val = splits[name]
        cfg = supervised.SupervisedConfig(
            hidden=hidden, max_iterations=max_iterations, window=preset.window, seed=seed
        )
        student, fit = supervised.train_on_dataset(train, cfg, validation=val, log_std=expert.log_std)
        policies[name] = student
        rows[name] = keep_student(out, name, seed, student, fit, cfg, train, source)
    if SAME_SIZE_ROW in rows:
        rows[SAME_SIZE_ROW]["tuples"] = len(splits[SAME_SIZE_ROW][0])
    for name, perturbed in RELABEL_ROWS if preset.relabel_rounds else ():
        train, val = splits["600 samples"]  # the paper's method is round 0
        cfg = supervised.SupervisedConfig(
            hidden=RELABEL_HIDDEN, max_iterations=max_iterations, window=preset.window, seed=seed
        )
        relabelling = relabelling_of(preset, perturbed)
        student, fit, aggregated = supervised.train_with_relabelling(
            env_params,
            expert,
            train,
            cfg,
            relabelling,
            relabel_visit(preset, args.speed, seed),
            validation=val,
            log_std=expert.log_std,
            teacher_ref=source,
        )
        if seed == 0:
            dass.save_dataset(out / f"{row_slug(name)}-seed0.npz", aggregated)
        policies[name] = student
        rows[name] = keep_student(
            out,
            name,
            seed,
            student,
            fit,
            cfg,
            aggregated,
            source,
            {"relabelling": dataclasses.asdict(relabelling)},
        )
        rows[name]["tuples"] = len(aggregated)
    for name, robust in robustness_rows(env_params, policies, seed, preset, args.speed).items():
        rows[name].update(robust)
        print(
            f"seed {seed} {name}: "
            + json.dumps({k: round(v, 5) if isinstance(v, float) else v for k, v in rows[name].items()}),
            flush=True,
        )
    return rows


def row_label(row: str, preset: Preset) -> str:
    """The paper's row names, with the preset's actual sample counts where they differ."""
    relabelled = dict(RELABEL_ROWS)
    if row == SAME_SIZE_ROW:
        return f"{relabelled_size(preset)} samples (the relabelled rows' size), {RELABEL_HIDDEN}"
    if row in relabelled:
        where = ", perturbed" if relabelled[row] else ""
        return (
            f"{preset.samples} DASS + {preset.relabel_rounds} x {preset.relabel_tuples} relabelled{where}, "
            f"{RELABEL_HIDDEN}"
        )
    return (
        row.replace("300", str(preset.small_samples)).replace("600", str(preset.samples))
        if row.endswith("samples")
        else row
    )


def plot_label(row: str, preset: Preset) -> str:
    """row_label, short enough for a tick label."""
    relabelled = dict(RELABEL_ROWS)
    if row == SAME_SIZE_ROW:
        return f"{relabelled_size(preset)} DASS"
    if row in relabelled:
        rounds = preset.relabel_rounds
        where = " perturbed" if relabelled[row] else ""
        return f"{preset.samples} DASS + {rounds}{where} round{'s' if rounds > 1 else ''}"
    return row_label(row, preset)


def table_markdown(per_seed: list[dict], preset: Preset) -> str:
    conditions = list(eval_lib.ROBUSTNESS_CONDITIONS)
    lines = [
        "| policy | training loss | validation loss | "
        + " | ".join(conditions)
        + " | falls (any condition) |",
        "|---" * (len(conditions) + 4) + "|",
    ]
    for row in per_seed[0]:

        def get(key, row=row):
            return [seed[row][key] for seed in per_seed]

        falls = np.mean([[seed[row][f"{c}/fall_rate"] for c in conditions] for seed in per_seed])
        cells = [
            fmt(get("train_loss"), sci=True),
            fmt(get("validation_loss"), sci=True),
            *[fmt(get(c)) for c in conditions],
            f"{falls:.2f}",
        ]
        lines.append(f"| {row_label(row, preset)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_table(per_seed: list[dict], preset: Preset, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, conditions = list(per_seed[0]), list(eval_lib.ROBUSTNESS_CONDITIONS)
    fig, (ax_r, ax_l) = plt.subplots(1, 2, figsize=(13, 5), gridspec_kw={"width_ratios": [2, 1]})
    width = 0.8 / len(conditions)
    for j, c in enumerate(conditions):
        stats = [mean_std([s[r][c] for s in per_seed]) for r in rows]
        ax_r.bar(
            np.arange(len(rows)) + j * width,
            [m for m, _ in stats],
            width,
            yerr=[s for _, s in stats],
            label=c,
        )
    labels = [plot_label(r, preset) for r in rows]
    ticks = dict(rotation=30, ha="right", rotation_mode="anchor")
    ax_r.set_xticks(np.arange(len(rows)) + width * (len(conditions) - 1) / 2, labels, **ticks)
    (
        ax_r.set_ylabel("cumulative reward"),
        ax_r.legend(fontsize=8),
        ax_r.set_title("robustness (mean +- std over seeds)"),
    )
    students = rows[1:]
    for k, key in enumerate(("train_loss", "validation_loss")):
        stats = [mean_std([s[r][key] for s in per_seed]) for r in students]
        ax_l.bar(
            np.arange(len(students)) + k * 0.4,
            [m for m, _ in stats],
            0.4,
            yerr=[s for _, s in stats],
            label=key,
        )
    ax_l.set_yscale("log"), ax_l.set_xticks(np.arange(len(students)) + 0.2, labels[1:], **ticks)
    ax_l.legend(fontsize=8), ax_l.set_title("supervised loss")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(args: Args) -> dict:
    from dass_mjx import xla_cpu

    xla_cpu.configure()  # before the first computation: avoids XLA's CPU thread-pool wedge on big vmaps
    preset = require_preset("--preset", args.preset, PRESETS)
    overrides = {
        k: getattr(args, k) for k in ("relabel_rounds", "relabel_tuples") if getattr(args, k) is not None
    }
    preset = dataclasses.replace(preset, **overrides)
    seeds = args.seeds or preset.seeds
    max_iterations = args.max_iterations or preset.max_iterations
    expert, header, source = load_expert(args.expert)
    env_cfg = env_lib.EnvConfig(
        gaits=expert_gaits(header), max_steps=max(preset.rollout_steps, preset.eval_steps)
    )
    env_params = env_lib.make_params(env_cfg)
    check_relabelling(env_params, preset, args.speed)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    record = run_record(
        "experiments.compress",
        args,
        preset,
        {
            "expert": source,
            "env": dataclasses.asdict(env_cfg),
            "seeds": seeds,
            "max_iterations": max_iterations,
            "rows": [list(r) for r in ROWS],
            "relabel_rows": [list(r) for r in RELABEL_ROWS] if preset.relabel_rounds else [],
            "same_size_row": SAME_SIZE_ROW if preset.relabel_rounds else None,
        },
    )
    write_json(out / "config.json", record)
    start = time.perf_counter()
    per_seed = run_seeds(
        out,
        seeds,
        args.only_seeds,
        run_key(record, speed=args.speed),
        lambda seed: run_seed(env_params, expert, source, preset, args, seed, max_iterations, out),
    )
    if per_seed is None:
        return {"per_seed": None, "table": None}
    table = table_markdown(per_seed, preset)
    header_line = (
        f"Table I on {args.expert} ({args.preset}, {seeds} seeds, {preset.eval_episodes} episodes per "
        f"condition and seed, {preset.eval_steps} steps); mean +- std across seeds.\n\n"
    )
    (out / "table.md").write_text(header_line + table)
    write_json(out / "results.json", {"per_seed": per_seed, "wall_s": time.perf_counter() - start, **record})
    plot_table(per_seed, preset, out / "table.png")
    if args.figure4:
        from experiments import dass_figure

        sets = {name: dass.load_dataset(out / f"{name}-seed0.npz") for name in ("dass", "bc")}
        dass_figure.plot_knee(sets["dass"], sets["bc"], out / "figure4.png")
        # the figure's claim in numbers: how far each dataset's states lie from the limit cycle
        write_json(
            out / "figure4.json", {name: dass_figure.spread_around_cycle(s) for name, s in sets.items()}
        )
    print(header_line + table, flush=True)
    print(f"wrote {out}/table.md, results.json, table.png, config.json ({time.perf_counter() - start:.0f} s)")
    return {"per_seed": per_seed, "table": table}


if __name__ == "__main__":
    from experiments import parse_cli

    main(parse_cli(Args))
