"""Training curves from metrics.jsonl logs: python -m experiments.plot_training LOG... --out FILE.png

Plots mean step reward and mean length of the episodes that ended against env steps, and that
length against wall-clock (compile included), one line per log (labelled by its file name, or by its
folder for a run's metrics.jsonl). A log resumed in several sittings is read as one run;
its wall-clock restarts at each sitting, so the sittings are laid end to end.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import tyro


def read_log(path: Path) -> dict[str, list[float]]:
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    wall, offset, prev = [], 0.0, 0.0
    for r in rows:
        if r["wall_s"] < prev:  # a new sitting (resume) started its clock again
            offset += prev
        prev = r["wall_s"]
        wall.append(offset + r["wall_s"])
    # An iteration in which no episode ended logs length 0: a gap in the curve, not a length.
    length = [r["episode_length"] if r["episode_length"] > 0 else float("nan") for r in rows]
    return {
        "env_steps": [r["env_steps"] for r in rows],
        "wall_s": wall,
        "reward": [r["reward"] for r in rows],
        "episode_length": length,
    }


def label_of(path: Path) -> str:
    """'forward-metrics.jsonl' -> 'forward'; a run folder's 'B_rl/metrics.jsonl' -> 'B_rl'."""
    if path.name == "metrics.jsonl":
        return path.parent.name
    return path.name.replace("-metrics.jsonl", "").replace(".jsonl", "")


@dataclasses.dataclass
class Args:
    logs: tyro.conf.Positional[tuple[Path, ...]]
    out: Path = Path("docs/training-curves.png")
    title: str = ""


def main(args: Args) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for path in args.logs:
        log, label = read_log(path), label_of(path)
        steps_m = [s / 1e6 for s in log["env_steps"]]
        axes[0].plot(steps_m, log["reward"], label=label)
        axes[1].plot(steps_m, log["episode_length"], label=label)
        axes[2].plot([w / 60 for w in log["wall_s"]], log["episode_length"], label=label)
    axes[0].set(xlabel="env steps (M)", ylabel="mean step reward")
    axes[1].set(xlabel="env steps (M)", ylabel="episode length (control steps, max 400)")
    axes[2].set(xlabel="wall-clock incl. compile (min)", ylabel="episode length")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend()
    if args.title:
        fig.suptitle(args.title)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    return args.out


if __name__ == "__main__":
    from experiments import parse_cli

    print(main(parse_cli(Args)))
