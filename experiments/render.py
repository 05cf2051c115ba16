"""Render an image strip of one sim-to-sim rollout: python -m experiments.render --deploy FILE

Runs the deployed policy in native MuJoCo (dass_mjx.sim2sim) from one reference start and renders
evenly spaced frames side by side, offscreen, into a PNG (default docs/rollout.png).

Needs an OpenGL context: MUJOCO_GL=egl (GPU or Mesa EGL) or MUJOCO_GL=osmesa (CPU, needs
libOSMesa). The variable must be set before mujoco is imported, so this module sets
MUJOCO_GL=egl unless the caller chose. On a machine with neither, the command fails with a
message that says so. The committed docs/rollout.png was rendered on the project's 2-core CPU
machine through Mesa's EGL (software rendering, no GPU; OSMesa is not installed there).

    --deploy FILE    a deployment file (python -m experiments.export); numpy + mujoco only
    --policy FILE    or a policy file, exported on the fly (needs JAX)
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from dass_mjx import sim2sim  # noqa: E402
from dass_mjx.cli_checks import (  # noqa: E402
    refuse_overwriting_inputs,
    require_finite,
    require_non_negative,
    require_positive,  # noqa: E402
)
from dass_mjx.runtime import DeployedPolicy  # noqa: E402
from experiments.sim2sim import check_sim_args, deploy_file  # noqa: E402


@dataclasses.dataclass
class Args:
    deploy: Path | None = None
    policy: Path | None = None
    out: Path = Path("docs/rollout.png")
    frames: int = 6
    speed: float | None = None  # default: the first gait's design speed
    phase: int = 0
    steps: int | None = None  # default: the training env's 400 (the episode may end sooner)
    model: Path | None = None
    sim_dt: float | None = None
    width: int = 360
    height: int = 420


def check_args(args: Args) -> None:
    """Sizes, counts and the start in range, and --out no input file, before anything is loaded."""
    for flag, value in (("--frames", args.frames), ("--width", args.width), ("--height", args.height)):
        require_positive(flag, value)
    require_non_negative("--phase", args.phase)
    if args.speed is not None:
        require_finite("--speed", args.speed)
    check_sim_args(args)
    refuse_overwriting_inputs(
        {"--out": args.out}, {"--deploy": args.deploy, "--policy": args.policy, "--model": args.model}
    )


def frame_indices(n_states: int, frames: int) -> np.ndarray:
    """Evenly spaced control steps from the start to the last state of the rollout."""
    return np.unique(np.linspace(0, n_states - 1, frames).round().astype(int))


def make_renderer(model: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer:
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    context = getattr(mujoco, "GLContext", None)  # chosen when mujoco was first imported
    backend = context.__module__.rsplit(".", 1)[-1] if context else "none"
    if backend == "glfw" and sys.platform == "linux" and not os.environ.get("DISPLAY"):
        # GLFW needs an X display: without one it can take the process down instead of raising.
        raise SystemExit(
            "no OpenGL context: mujoco was imported with its GLFW backend (MUJOCO_GL unset before the "
            "first `import mujoco`) and there is no DISPLAY. Set MUJOCO_GL=egl or MUJOCO_GL=osmesa."
        )
    try:
        return mujoco.Renderer(model, height, width)
    except Exception as err:  # EGL/OSMesa raise their own types; all mean "no GL context here"
        raise SystemExit(
            f"no OpenGL context with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} ({type(err).__name__}: "
            f"{err}). Run where EGL (a GPU driver or Mesa EGL) or OSMesa exists, or set MUJOCO_GL "
            "to the one that does."
        ) from err


def side_camera(pelvis_xy, yaw: float) -> mujoco.MjvCamera:
    """Looks at the pelvis from its left side, whatever the heading."""
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = (pelvis_xy[0], pelvis_xy[1], 0.7)
    cam.distance, cam.elevation = 3.0, -10.0
    cam.azimuth = np.degrees(yaw) + 90.0
    return cam


def render_strip(
    model: mujoco.MjModel, qpos_frames: np.ndarray, yaw: float, width: int, height: int
) -> np.ndarray:
    renderer = make_renderer(model, width, height)
    data = mujoco.MjData(model)
    images = []
    for qpos in qpos_frames:
        data.qpos[:] = qpos
        mujoco.mj_forward(model, data)
        renderer.update_scene(data, camera=side_camera(qpos[0:2], yaw))
        images.append(renderer.render().copy())
    renderer.close()
    return np.concatenate(images, axis=1)


def save_image(path: Path, image: np.ndarray) -> Path:
    """Atomic: a crash leaves the earlier image, not half a file."""
    import matplotlib.image

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        matplotlib.image.imsave(tmp, image, format=path.suffix.lstrip(".") or "png")
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def main(args: Args) -> dict:
    check_args(args)
    with tempfile.TemporaryDirectory() as tmp:
        policy = DeployedPolicy.load(deploy_file(args, Path(tmp)))
    if args.phase >= policy.phases:
        raise SystemExit(f"--phase must be in [0, {policy.phases}), got {args.phase}")
    cfg = sim2sim.Sim2SimConfig(model=args.model, sim_dt=args.sim_dt, steps=args.steps)
    model = sim2sim.load_model(policy, cfg)
    speed = args.speed if args.speed is not None else policy.gaits[0].design_speed
    start = sim2sim.EpisodeStart(speed=speed, phase=args.phase, yaw=0.0)
    episode = sim2sim.run_episode(model, policy, start, cfg, record=True)
    steps = frame_indices(len(episode["qpos"]), args.frames)
    strip = render_strip(model, episode["qpos"][steps], start.yaw, args.width, args.height)
    save_image(args.out, strip)
    summary = {
        "out": str(args.out),
        "control_steps_shown": steps.tolist(),
        "episode_steps": episode["steps"],
        "end": episode["end"],
        "mean_tracking": float(episode["tracking"].mean()),
        "speed": speed,
    }
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    from experiments import parse_cli

    main(parse_cli(Args))
