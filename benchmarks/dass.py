"""DASS throughput: tuples collected per second across batch sizes, and the time to compress
600 tuples into a (16, 16) policy.

    python -m benchmarks.dass [--batch-sizes 4 16] [--steps 50] [--policy FILE]

Collection: one jitted dass.collect call over `batch` envs (spread over the speed grid) for
`steps` control steps; every env-step visits one candidate tuple, so the rate is
batch * steps / wall (after a compile-and-warm-up call of the same shape). Compression: the
supervised trainer on 600 of the collected tuples with the paper's stopping rule (capped at
--max-iterations), timed including its one compile. Writes benchmarks/results/dass-<device>.json.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from benchmarks import common
from dass_mjx import xla_cpu


@dataclasses.dataclass
class Args:
    batch_sizes: tuple[int, ...] = (4, 16)
    steps: int = 50
    speeds: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8)
    policy: Path = Path("dass_mjx/data/experts/forward.npz")
    compress_tuples: int = 600
    max_iterations: int = 20_000
    repeats: int = 2


def time_collection(env_params, policy, speeds, batch: int, steps: int, repeats: int) -> dict:
    from dass_mjx import dass

    per_speed = max(1, batch // len(speeds))
    cfg = dass.CollectConfig(
        speeds=tuple(speeds),
        tuples_per_speed=per_speed * steps,
        envs_per_speed=per_speed,
        steps=steps,
        survived_only=False,
    )
    start = time.perf_counter()
    data = dass.collect(env_params, policy, cfg)  # compile + first run
    first = time.perf_counter() - start
    walls = []
    for r in range(repeats):
        start = time.perf_counter()
        dass.collect(env_params, policy, dataclasses.replace(cfg, seed=r + 1))
        walls.append(time.perf_counter() - start)
    envs = per_speed * len(speeds)
    wall = min(walls)
    print(f"batch {envs:6d}: {envs * steps / wall:10.0f} tuples/s (compile+first {first:.1f} s)", flush=True)
    return {
        "envs": envs,
        "steps": steps,
        "tuples": envs * steps,
        "wall_s": wall,
        "walls_s": walls,
        "tuples_per_s": envs * steps / wall,
        "compile_and_first_s": first,
    }, data


def time_compression(data, n: int, max_iterations: int) -> dict:
    from dass_mjx import dass, supervised

    train = dass.subset(data, min(n, len(data)), seed=0)
    cfg = supervised.SupervisedConfig(hidden=(16, 16), max_iterations=max_iterations)
    start = time.perf_counter()
    _, fit = supervised.train_on_dataset(train, cfg)
    wall = time.perf_counter() - start
    print(
        f"compress {len(train)} tuples into (16, 16): {wall:.1f} s, {fit.iterations} iterations "
        f"({fit.stopped_by}), train loss {fit.train_loss:.2e}",
        flush=True,
    )
    return {
        "tuples": len(train),
        "hidden": [16, 16],
        "wall_s_incl_compile": wall,
        "iterations": fit.iterations,
        "stopped_by": fit.stopped_by,
        "train_loss": fit.train_loss,
        "iterations_per_s": fit.iterations / wall,
    }


def check(args: Args) -> None:
    """Before any compile: a bad argument fails here, by name."""
    if not args.batch_sizes or min(args.batch_sizes) < 1:
        raise ValueError(f"--batch-sizes needs at least one size >= 1, got {args.batch_sizes}")
    if args.steps < 1 or args.repeats < 1 or args.compress_tuples < 1:
        raise ValueError(
            f"--steps, --repeats and --compress-tuples must be >= 1, got {args.steps}, "
            f"{args.repeats}, {args.compress_tuples}"
        )
    if not args.speeds:
        raise ValueError("--speeds needs at least one speed")


def main(args: Args) -> Path:
    check(args)
    xla_cpu.configure()  # before the first JAX computation (dass_mjx.xla_cpu)
    common.print_device()
    from dass_mjx import env as env_lib
    from dass_mjx import networks

    policy, header = networks.load_policy(args.policy)
    env_params = env_lib.make_params(env_lib.EnvConfig(gaits=("forward",), max_steps=400))
    payload = {
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(args).items()},
        "policy_checksum": header.get("checksum"),
        "collection": [],
    }
    for batch in args.batch_sizes:  # written after each batch, so a run cut short keeps what it measured
        result, data = time_collection(env_params, policy, args.speeds, batch, args.steps, args.repeats)
        payload["collection"].append(result)
        common.write_result("dass", payload)
    payload["compression"] = time_compression(data, args.compress_tuples, args.max_iterations)
    return common.write_result("dass", payload)


if __name__ == "__main__":
    import tyro

    main(tyro.cli(Args))
