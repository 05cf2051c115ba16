"""What a policy's gait looks like against its reference, at one commanded speed:

    python -m experiments.diagnose_gait --policy dass_mjx/data/experts/backward.npz --speed -0.2

A few robots run the deterministic policy from reference states (heading 0, no early termination)
and print, after a settling time: travel speed against the command, per-motor joint error, how
often each foot is on the ground, swing apex and how far the feet reach fore and aft of the
pelvis against the reference stride. Written to find out why the backward expert lagged its
reference (it shuffled: both feet on the ground all the time, strides a quarter of the reference's).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np

import cassie_model as cm
from dass_mjx import env as env_lib
from dass_mjx import networks
from dass_mjx import reference as ref_lib

_L = cm.layout()
GROUND = 0.01  # m above the foot's rest height: the foot counts as on the ground


@dataclasses.dataclass
class Args:
    policy: Path
    speed: float
    robots: int = 4
    steps: int = 240
    settle: int = 60  # control steps left out of the statistics
    seed: int = 0


def rollout(params, policy, robots: int, steps: int, seed: int) -> dict:
    state = jax.vmap(env_lib.reset, in_axes=(None, 0))(
        params, jax.random.split(jax.random.PRNGKey(seed), robots)
    )
    step = jax.vmap(env_lib.step, in_axes=(None, 0, 0))
    ref = jax.vmap(env_lib.reference_state, in_axes=(None, 0, 0, 0, 0, 0))

    def one(s, _):
        nxt = step(params, s, policy.mean_action(s.obs))
        ref_q, _ = ref(params, nxt.task.speed, nxt.phase, nxt.cycle, nxt.yaw, nxt.origin)
        return nxt, dict(
            x=nxt.data.qpos[:, 0],
            motors=nxt.data.qpos[:, _L.motor_qpos],
            ref_x=ref_q[:, 0],
            ref_motors=ref_q[:, _L.motor_qpos],
            feet=nxt.data.site_xpos[:, _L.foot_sites],
        )

    return jax.device_get(jax.jit(lambda s: jax.lax.scan(one, s, None, length=steps)[1])(state))


def gait_stats(r: dict, settle: int, control_dt: float) -> dict:
    x, feet = r["x"][settle:], r["feet"][settle:]
    ref_x = r["ref_x"][settle:]
    err = r["motors"][settle:] - r["ref_motors"][settle:]
    height = feet[..., 2] - cm.FOOT_SITE_REST_HEIGHT
    reach = feet[..., 0] - x[..., None]  # heading 0: world x is forward
    span = (len(x) - 1) * control_dt
    return {
        "speed": float(np.mean(x[-1] - x[0]) / span),
        "reference_speed": float(np.mean(ref_x[-1] - ref_x[0]) / span),
        "joint_rms_error_rad": [round(float(e), 3) for e in np.sqrt((err**2).mean((0, 1)))],
        "foot_on_ground_fraction": float((height < GROUND).mean()),
        "swing_apex_m": float(height.max(0).mean()),
        "foot_reach_m": [float(reach.min()), float(reach.max())],
    }


def gait_for(speed: float, gaits) -> str:
    """The first of the policy's gaits (all gaits if it records none) whose range holds `speed`."""
    for g in gaits or ref_lib.GAITS:
        lo, hi = ref_lib.GAITS[g].speed_range
        if lo <= speed <= hi:
            return g
    raise SystemExit(f"--speed {speed}: none of the gaits {list(gaits or ref_lib.GAITS)} serves it")


def main(args: Args) -> dict:
    policy, header = networks.load_policy(args.policy)
    gait = gait_for(args.speed, header.get("metadata", {}).get("config", {}).get("env", {}).get("gaits"))
    cfg = env_lib.EnvConfig(gaits=(gait,), speeds=(args.speed,), random_yaw=False, min_reward=None).validate()
    params = env_lib.make_params(cfg)
    stats = gait_stats(
        rollout(params, policy, args.robots, args.steps, args.seed), args.settle, cfg.control_dt
    )
    spec = ref_lib.GAITS[gait]
    out = {
        "policy": str(args.policy),
        "gait": gait,
        "command": args.speed,
        "reference_stride_m": spec.step_length * 2,
        **stats,
    }
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    from experiments import parse_cli

    main(parse_cli(Args))
