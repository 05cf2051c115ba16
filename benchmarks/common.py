"""Shared pieces of the benchmarks: device description, result files, and the MuJoCo C checks
(PD hold in the air, drop onto the floor, loop-closure error) that tests and the timestep study share.
"""

from __future__ import annotations

import datetime
import importlib.metadata
import json
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

import mujoco
import numpy as np

from cassie_model import robot

RESULTS_DIR = Path(__file__).resolve().parent / "results"
RESULTS_DIR_ENV = "DASS_MJX_RESULTS_DIR"  # smoke runs (CI) point this elsewhere, keeping committed results
REPO_DIR = Path(__file__).resolve().parent.parent


# ---------------------------------------------------------------------------------------------
# Device and result files


def time_compiled(fn, args_for, state, repeats: int, stat=np.median):
    """Compile jitted `fn` for args_for(state), run it once (warm-up), then time `repeats` runs,
    each continuing from the last one's output state. Returns (compile_s, stat of the run times,
    final state)."""
    import jax

    t0 = time.perf_counter()
    compiled = fn.lower(*args_for(state)).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(*args_for(state)))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args_for(out)))
        times.append(time.perf_counter() - t0)
    return compile_s, float(stat(times)), out


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO_DIR, capture_output=True, text=True, timeout=5
        )
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def device_info() -> dict:
    """What ran the benchmark: jax backend and device kind, CPU, core count, package versions."""
    import jax

    from dass_mjx import program_store, train

    devices = jax.devices()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {
        "backend": jax.default_backend(),
        "device_kind": devices[0].device_kind,
        "device_count": len(devices),
        "cpu": _cpu_model(),
        "cpu_cores": cores,
        "python": platform.python_version(),
        "jax": _version("jax"),
        "jaxlib": _version("jaxlib"),
        "mujoco": _version("mujoco"),
        "mujoco_mjx": _version("mujoco-mjx"),
        "project": _version("dass-mjx"),
        "git_commit": _git_commit(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "overlap_compiles": train.overlap_compiles(),  # the iteration compiled beside the reset
        "program_store": program_store.enabled(),  # traced programs read from disk, not traced
        # Set: compile times may be persistent-cache hits rather than compiles.
        "compilation_cache": jax.config.jax_compilation_cache_dir
        or os.environ.get("JAX_COMPILATION_CACHE_DIR"),
    }


def device_slug(info: dict | None = None) -> str:
    """'cpu' on CPU, else the accelerator kind, e.g. 'nvidia-h100-80gb-hbm3'."""
    info = info or device_info()
    if info["backend"] == "cpu":
        return "cpu"
    return re.sub(r"[^a-z0-9]+", "-", info["device_kind"].lower()).strip("-")


def print_device() -> dict:
    info = device_info()
    print(
        f"device: {info['backend']} {info['device_kind']} x{info['device_count']} | cpu: {info['cpu']} "
        f"({info['cpu_cores']} cores) | jax {info['jax']} mujoco {info['mujoco']}",
        flush=True,
    )
    return info


def results_dir() -> Path:
    """Where results go: $DASS_MJX_RESULTS_DIR if set (subprocess benchmarks inherit it), else
    benchmarks/results."""
    override = os.environ.get(RESULTS_DIR_ENV)
    return Path(override) if override else RESULTS_DIR


def result_path(name: str, suffix: str = ".json", info: dict | None = None) -> Path:
    return results_dir() / f"{name}-{device_slug(info)}{suffix}"


def peak_memory() -> dict:
    """Peak memory of this process so far: the accelerator's peak_bytes_in_use where the backend
    reports it, and the host's max resident set size (Linux reports KiB)."""
    import resource

    import jax

    out = {"host_maxrss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}
    stats = jax.devices()[0].memory_stats() if jax.default_backend() != "cpu" else None
    if stats and "peak_bytes_in_use" in stats:
        out["device_peak_bytes"] = int(stats["peak_bytes_in_use"])
    return out


class CompileLog:
    """Every program this process traces, lowers to MLIR and compiles (or loads from the persistent
    cache), by name, from jax.monitoring's events: where a cold start's minutes go. Events come
    from every thread, so programs compiled in the background are in it too."""

    PARTS = {
        "jaxpr_trace_duration": "trace_s",
        "jaxpr_to_mlir_module_duration": "lower_s",
        "backend_compile_duration": "compile_s",
    }
    MIN_S = 0.05  # shorter events (eager ops' small programs) are left out

    def __init__(self):
        import jax

        self.t0 = time.perf_counter()
        self.events: list[tuple[float, str, str, float]] = []  # (ended at, program, part, seconds)
        jax.monitoring.register_event_duration_secs_listener(self._on_duration)

    def _on_duration(self, event: str, duration: float, fun_name: str | None = None, **_):
        part = self.PARTS.get(event.rsplit("/", 1)[-1])
        if part is not None and duration >= self.MIN_S:
            self.events.append((time.perf_counter() - self.t0, fun_name or "?", part, float(duration)))

    def mark(self) -> int:
        return len(self.events)

    def summary(self, since: int = 0) -> dict:
        """{program: {trace_s, lower_s, compile_s, count, ended_at_s}} for the events after mark
        `since`, programs in the order they finished; ended_at_s counts from this log's start."""
        out: dict[str, dict] = {}
        for ended, name, part, seconds in self.events[since:]:
            row = out.setdefault(name, {"trace_s": 0.0, "lower_s": 0.0, "compile_s": 0.0, "count": 0})
            row[part] += seconds
            row["count"] += part == "compile_s"
            row["ended_at_s"] = round(ended, 2)
        return {
            name: {k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}
            for name, row in out.items()
        }


_COMPILE_LOG: CompileLog | None = None


def compile_log() -> CompileLog:
    """This process's CompileLog, started on first use: start it before the first compile."""
    global _COMPILE_LOG
    if _COMPILE_LOG is None:
        _COMPILE_LOG = CompileLog()
    return _COMPILE_LOG


def last_tagged(lines, tag: str) -> dict | None:
    """The JSON a child process printed after TAG on the last line starting with it; None if none."""
    tagged = [ln for ln in lines if ln.startswith(tag)]
    return json.loads(tagged[-1][len(tag) :]) if tagged else None


def run_phase(module: str, args: list[str], cache: Path, tag: str, env_extra: dict | None = None) -> dict:
    """`python -m MODULE ARGS` in a fresh process on the persistent compilation cache CACHE (and
    ENV_EXTRA in its environment): the JSON it printed after TAG on its last such line. A process
    that fails or prints none raises RuntimeError with the end of its output."""
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache), **(env_extra or {})}
    proc = subprocess.run([sys.executable, "-m", module, *args], env=env, stdout=subprocess.PIPE, text=True)
    result = last_tagged(proc.stdout.splitlines(), tag)
    if proc.returncode or result is None:
        raise RuntimeError(f"{module} {' '.join(args)} failed (rc {proc.returncode}):\n{proc.stdout[-3000:]}")
    return result


def write_result(name: str, payload: dict) -> Path:
    """Write <results dir>/<name>-<device-slug>.json: the payload (with its 'config') plus device
    info and a timestamp."""
    info = device_info()
    record = {
        "name": name,
        "timestamp": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "device": info,
        **payload,
    }
    path = result_path(name, info=info)
    from dass_mjx.provenance import write_text_atomic  # a crash must not leave half a committed result

    write_text_atomic(path, json.dumps(record, indent=2, default=_to_json) + "\n")
    print(f"wrote {path}", flush=True)
    return path


def merged_rows(name: str, rows: list[dict], key) -> list[dict]:
    """--append: rows of the existing result file whose key this run did not redo, then this run's."""
    path = result_path(name)
    old = json.loads(path.read_text())["results"] if path.exists() else []
    redone = {key(r) for r in rows}
    return [r for r in old if key(r) not in redone] + rows


def _to_json(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serializable: {type(x)}")


# ---------------------------------------------------------------------------------------------
# MuJoCo C checks of the model


def home_data(model: mujoco.MjModel) -> mujoco.MjData:
    """MjData at the home keyframe, with auto-reset off so that a divergence stays visible as NaN."""
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    mujoco.mj_forward(model, data)
    return data


def closure_error(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    """Largest loop-closure violation (m): norm of the efc_pos rows of each connect constraint.
    The pelvis-hold weld of hold_pelvis models is left out."""
    rows = np.flatnonzero(data.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY)
    rows = rows[model.eq_type[data.efc_id[rows]] == mujoco.mjtEq.mjEQ_CONNECT]  # efc_id: equality id here
    pos = data.efc_pos[rows].reshape(-1, 3)  # connect constraints have 3 rows each
    return float(np.linalg.norm(pos, axis=1).max()) if len(pos) else 0.0


def is_finite(data: mujoco.MjData) -> bool:
    return bool(np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all())


def simulate(model: mujoco.MjModel, seconds: float, pd_hold: bool, settle_s: float = 0.5) -> dict:
    """Run MuJoCo C from the home keyframe for `seconds`, with PD hold of the home motor positions
    (pd_hold) or ctrl 0. Returns finiteness, loop-closure errors, final motor error and state."""
    lay = robot.layout()
    data = home_data(model)
    target = data.qpos[lay.motor_qpos].copy()
    nstep = int(round(seconds / model.opt.timestep))
    settle_from = nstep - int(round(settle_s / model.opt.timestep))
    closures = np.full(nstep + 1, np.nan)  # closures[i]: state after i steps
    finite = True
    for i in range(nstep):
        if pd_hold:
            data.ctrl[:] = robot.pd_motor_command(
                target, data.qpos[lay.motor_qpos], data.qvel[lay.motor_qvel]
            )
        mujoco.mj_step(model, data)
        if not is_finite(data):
            finite = False
            break
        closures[i] = closure_error(model, data)  # efc_* describe the state this step started from
    if finite:
        mujoco.mj_forward(model, data)
        closures[nstep] = closure_error(model, data)
    return {
        "finite": finite,
        "steps": nstep,
        "max_closure": float(np.nanmax(closures)) if finite else float("nan"),
        "settled_closure": float(np.max(closures[settle_from:])) if finite else float("nan"),
        "motor_error": float(np.abs(data.qpos[lay.motor_qpos] - target).max()) if finite else float("nan"),
        "final_speed": float(np.abs(data.qvel).max()),  # ~0 once a PD hold has settled
        "pelvis_height": float(data.qpos[2]),
        "qpos": data.qpos.copy(),
        "qvel": data.qvel.copy(),
    }
