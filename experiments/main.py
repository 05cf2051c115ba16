"""The main job on the embedded default: python -m experiments.main

1. loads Cassie, simulates a PD hold in the air and a drop in MuJoCo C, and the same PD hold in
   MJX, and prints what it measured (loop closure, tracking error, MJX/C agreement);
2. runs the design pipeline (experiments.pipeline, policies A to F) at its cpu-smoke scale from the
   shipped experts into results/pipeline (resumable: stages already done are skipped), and prints
   where its summary is.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import mujoco
import numpy as np
from mujoco import mjx

import cassie_model as cm
from experiments import pipeline


def closure_error(model, data) -> float:
    rows = data.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY
    return float(np.abs(data.efc_pos[rows][:12]).max()) if rows.any() else 0.0


def simulate() -> dict:
    lay = cm.layout()
    target = lay.home_qpos[lay.motor_qpos]
    held = cm.load_mj_model(hold_pelvis=True)
    d = mujoco.MjData(held)
    mujoco.mj_resetDataKeyframe(held, d, 0)
    for _ in range(1000):  # 2 s of PD hold, pelvis held in the air
        d.ctrl[:] = cm.pd_motor_command(target, d.qpos[lay.motor_qpos], d.qvel[lay.motor_qvel])
        mujoco.mj_step(held, d)
    hold = {"motor_error_rad": float(np.abs(d.qpos[lay.motor_qpos] - target).max()), "closure_m": closure_error(held, d)}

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
    mx, dx = mjx.put_model(model), mjx.put_data(model, d)
    step = jax.jit(mjx.step)
    t0 = time.perf_counter()
    for _ in range(100):
        mujoco.mj_step(model, d)
        dx = step(mx, dx)
    agree = {"qpos_max_abs_diff": float(np.abs(np.asarray(dx.qpos) - d.qpos).max()),
             "seconds_incl_compile": time.perf_counter() - t0}
    return {"pd_hold_in_air": hold, "drop": drop, "mjx_vs_c_100_steps": agree, "mass_kg": float(model.body_mass.sum())}


def main(argv=None):
    # No options (the embedded default is the point), but --help answers and a stray argument is an
    # error rather than the start of a 10-minute run.
    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                            epilog="Options of the pipeline: python -m experiments.pipeline --help").parse_args(argv)
    pipeline.setup_jax()
    print(json.dumps({"simulation": simulate()}, indent=1))
    pipeline.main(pipeline.Args(preset="cpu-smoke"))


if __name__ == "__main__":
    main()
