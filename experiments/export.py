"""Export a policy for deployment: python -m experiments.export --policy FILE --out FILE.npz

Any policy in the dass_mjx.networks format (PPO expert or supervised student) becomes one
deployment file (schema dass-mjx-deploy/1) that dass_mjx.runtime runs with numpy alone.
Prints a short JSON summary of what was written. --out must not be the --policy file.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path


from dass_mjx import export
from dass_mjx import runtime
from dass_mjx.cli_checks import refuse_overwriting_inputs


@dataclasses.dataclass
class Args:
    policy: Path  # a dass-mjx-policy file (schema 1 or 2)
    out: Path  # the deployment .npz to write


def main(args: Args) -> dict:
    refuse_overwriting_inputs({"--out": args.out}, {"--policy": args.policy})
    path = export.export_policy(args.policy, args.out)
    deployed = runtime.DeployedPolicy.load(path)  # read it back: the file must load as written
    h = deployed.header
    summary = {"out": str(path), "schema": h["schema"], "checksum": h["checksum"], "hidden": h["network"]["hidden"],
               "gaits": [g["name"] for g in h["gaits"]], "control_dt": h["control_dt"], "bytes": path.stat().st_size}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    from experiments import parse_cli

    main(parse_cli(Args))
