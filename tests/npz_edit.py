"""Test helper: damage a policy or dataset file on purpose, bypassing the checks of its writer."""

import json

import numpy as np


def rewrite(path, mutate):
    """Re-write the .npz at `path` with (header, arrays) = mutate(header, arrays)."""
    with np.load(path) as f:
        flat = {k: f[k] for k in f.files}
    header = json.loads(bytes(flat.pop("header")).decode())
    header, flat = mutate(header, flat)
    with open(path, "wb") as f:  # a file object keeps the name exact
        np.savez(f, header=np.frombuffer(json.dumps(header).encode(), np.uint8), **flat)
