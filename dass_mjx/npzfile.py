"""The file shape of policies and DASS datasets: named arrays plus a JSON header (schema,
checksum, metadata) in an .npz, written atomically and read back only after its schema and
checksum check out. Deployment files have the same shape, but dass_mjx.runtime reads and writes
them itself: it must stay one file that can be copied alone onto the robot.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np


def write(path: str | Path, arrays: dict[str, np.ndarray], header: dict) -> Path:
    """Atomic: the file is complete or, after a crash or an error, as it was before."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = np.frombuffer(json.dumps(header, sort_keys=True).encode(), dtype=np.uint8)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:  # a file object keeps the name exact (np.savez would add .npz)
            np.savez(f, header=blob, **arrays)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def read(
    path: str | Path, *, schema: str, checksum: Callable[[dict], str], error: type[Exception], what: str
) -> tuple[dict[str, np.ndarray], dict]:
    """Arrays and header of a file of `schema`; anything else raises `error` naming the file and
    what is wrong with it. `checksum(arrays)` must reproduce the header's checksum."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
        header = json.loads(bytes(arrays.pop("header")).decode())
    except Exception as err:  # zip, CRC, npy, missing-header and JSON errors alike
        raise error(
            f"{path} is not a readable {what} (truncated or corrupted?): {type(err).__name__}: {err}"
        ) from err
    if header.get("schema") != schema:
        raise error(f"{path}: schema {header.get('schema')!r}, expected {schema!r}")
    if header.get("checksum") != checksum(arrays):
        raise error(f"{path}: checksum mismatch, the file was modified or corrupted")
    return arrays, header


def read_header(path: str | Path) -> dict:
    """The JSON header alone, unchecked (provenance of files already loaded once)."""
    with np.load(Path(path), allow_pickle=False) as f:
        return json.loads(bytes(f["header"]).decode())
