"""Export a policy for deployment: python -m experiments.export --policy FILE --out FILE.npz

Any policy in the dass_mjx.networks format (PPO expert or supervised student) becomes one
deployment file (schema dass-mjx-deploy/1) that dass_mjx.runtime runs with numpy alone (the
default, --format numpy). With --format onnx, --out is an ONNX model of the policy's network
alone (dass_mjx.onnx_export: the runtime's mean_action, observation in, action out; needs
pip install -e ".[onnx]"); the observation, mirroring and PD logic stay with the caller.
Prints a short JSON summary of what was written. --out must not be the --policy file.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Literal

import numpy as np

from dass_mjx import export, runtime
from dass_mjx.cli_checks import refuse_overwriting_inputs


@dataclasses.dataclass
class Args:
    policy: Path  # a dass-mjx-policy file (schema 1 or 2)
    out: Path  # the deployment .npz (or, with --format onnx, the .onnx) to write
    # numpy: the deployment file for dass_mjx.runtime; onnx: the policy network alone (dass_mjx.onnx_export)
    format: Literal["numpy", "onnx"] = "numpy"


def main(args: Args) -> dict:
    refuse_overwriting_inputs({"--out": args.out}, {"--policy": args.policy})
    if args.format == "onnx":
        return export_onnx(args)
    path = export.export_policy(args.policy, args.out)
    deployed = runtime.DeployedPolicy.load(path)  # read it back: the file must load as written
    h = deployed.header
    summary = {
        "out": str(path),
        "schema": h["schema"],
        "checksum": h["checksum"],
        "hidden": h["network"]["hidden"],
        "gaits": [g["name"] for g in h["gaits"]],
        "control_dt": h["control_dt"],
        "bytes": path.stat().st_size,
    }
    print(json.dumps(summary))
    return summary


def export_onnx(args: Args) -> dict:
    from dass_mjx import onnx_export

    try:
        path = onnx_export.export_onnx(args.policy, args.out)
    except ImportError as err:
        raise SystemExit(f"--format onnx: {err}") from err
    meta = onnx_export.read_metadata(path)  # read it back: the file must load and pass onnx.checker
    # Against the numpy runtime's network, on observations around the normalizer and far outside its clip.
    net = onnx_export.numpy_network(args.policy)
    far = np.r_[np.ones(8), 30 * np.ones(8)][:, None]
    obs = net.obs_mean + net.obs_std * np.random.default_rng(0).normal(size=(16, runtime.OBS_SIZE)) * far
    summary = {
        "out": str(path),
        "format": "onnx",
        "schema": meta["schema"],
        "policy_checksum": meta["policy_checksum"],
        "hidden": json.loads(meta["hidden"]),
        "input": meta["input"],
        "output": meta["output"],
        "opset": onnx_export.OPSET,
        "max_abs_diff_vs_numpy_runtime": onnx_export.max_difference(path, net, obs),  # None: no ORT
        "bytes": path.stat().st_size,
    }
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    from experiments import parse_cli

    main(parse_cli(Args))
