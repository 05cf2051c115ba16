"""Export a policy for deployment: python -m experiments.export --policy FILE --out FILE.npz

Any policy in the dass_mjx.networks format (PPO expert or supervised student) becomes one
deployment file (schema dass-mjx-deploy/1) that dass_mjx.runtime runs with numpy alone.
Prints a short JSON summary of what was written.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import tyro

from dass_mjx import export
from dass_mjx import runtime


@dataclasses.dataclass
class Args:
    policy: Path  # a dass-mjx-policy/1 file
    out: Path  # the deployment .npz to write


def main(args: Args) -> dict:
    path = export.export_policy(args.policy, args.out)
    deployed = runtime.DeployedPolicy.load(path)  # read it back: the file must load as written
    h = deployed.header
    summary = {"out": str(path), "schema": h["schema"], "checksum": h["checksum"], "hidden": h["network"]["hidden"],
               "gaits": [g["name"] for g in h["gaits"]], "control_dt": h["control_dt"], "bytes": path.stat().st_size}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main(tyro.cli(Args))
