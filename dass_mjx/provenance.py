"""Where an artifact came from: the command, config, device and metrics stored beside it."""

from __future__ import annotations

import dataclasses
import json
import os
import platform
from pathlib import Path

import jax

from dass_mjx import networks


def device_description() -> str:
    d = jax.devices()[0]
    if d.platform == "cpu":
        return f"CPU {platform.processor() or platform.machine()} x{jax.device_count()}"
    return f"{d.device_kind} x{jax.device_count()}"


def save_trained_policy(
    path, policy: networks.Policy, cfg, history: list[dict], command: str, extra: dict | None = None
) -> Path:
    last = history[-1] if history else {}
    metadata = {
        "command": command,
        "config": dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else cfg,
        "device": device_description(),
        "iterations": last.get("iteration"),
        "env_steps": last.get("env_steps"),
        "wall_s": last.get("wall_s"),
        "final_metrics": last,
        **(extra or {}),
    }
    return networks.save_policy(path, policy, metadata)


# ---------------------------------------------------------------------------------------------
# Evaluations of a policy file, kept beside it: recording one never rewrites the policy.


def evaluations_path(policy_path) -> Path:
    """P.npz -> P.npz.evaluations.json"""
    policy_path = Path(policy_path)
    return policy_path.with_name(policy_path.name + ".evaluations.json")


def read_evaluations(policy_path) -> list[dict]:
    """The evaluations recorded beside a policy file, oldest first ([] when none)."""
    path = evaluations_path(policy_path)
    if not path.is_file():
        return []
    try:
        record = json.loads(path.read_text())
        evaluations = record["evaluations"]
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise ValueError(
            f"{path}: not an evaluations file ({type(err).__name__}: {err}); move it away to start a new one"
        ) from err
    if not isinstance(evaluations, list):
        raise ValueError(f"{path}: 'evaluations' is {type(evaluations).__name__}, expected a list")
    return evaluations


def record_evaluation(policy_path, evaluation: dict, in_place: bool = False) -> Path:
    """Append an evaluation, stamped with the checksum of the policy it measured, to the file's
    sidecar (evaluations_path), keeping the earlier ones; returns the path written. in_place
    stores it in the policy file's own metadata instead ("evaluation" the latest, earlier ones
    under "earlier_evaluations"): the file is rewritten, its weights and checksum kept."""
    _, header = networks.load_policy(policy_path)  # refuse to record for a file that does not load
    entry = {**evaluation, "policy_checksum": header["checksum"]}
    if in_place:
        meta = header.get("metadata", {})
        earlier = meta.get("earlier_evaluations", []) + ([meta["evaluation"]] if "evaluation" in meta else [])
        return networks.record_metadata(policy_path, evaluation=entry, earlier_evaluations=earlier)
    evaluations = read_evaluations(policy_path) + [entry]
    record = {"policy": Path(policy_path).name, "evaluations": evaluations}
    return write_text_atomic(evaluations_path(policy_path), json.dumps(record, indent=1) + "\n")


def write_text_atomic(path, text: str) -> Path:
    """The file is complete or, after a crash or an error, as it was before (as npzfile.write)."""
    return write_bytes_atomic(path, text.encode())


def write_bytes_atomic(path, data: bytes) -> Path:
    """The file is complete or, after a crash or an error, as it was before: a temporary file
    beside it, then a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    networks.remove_stale_temps(path)  # left by a killed write
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(data)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


# ---------------------------------------------------------------------------------------------
# One result file per seed of a multi-seed table (out/seeds/seed<k>.json): a run cut short resumes
# at the first missing seed, and a table's seeds can run as separate processes (on one card or on
# several machines) into one folder. A file counts only for the run that wrote it: same key.

SEED_RESULT_SCHEMA = 1


def seed_result_path(out, seed: int) -> Path:
    return Path(out) / "seeds" / f"seed{seed}.json"


def save_seed_result(out, seed: int, key: dict, result) -> Path:
    record = {"schema": SEED_RESULT_SCHEMA, "seed": seed, "key": key, "result": result}
    return write_text_atomic(seed_result_path(out, seed), json.dumps(record, indent=1, default=str) + "\n")


def load_seed_result(out, seed: int, key: dict):
    """The seed's result, None when it has not run; a file of another schema, seed or run (key)
    raises, naming what differs, rather than mixing two runs in one table."""
    path = seed_result_path(out, seed)
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
        schema, saved_seed, saved_key = record["schema"], record["seed"], record["key"]
        result = record["result"]
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: not a seed result ({type(err).__name__}: {err}); move it away") from err
    if schema != SEED_RESULT_SCHEMA or saved_seed != seed:
        raise ValueError(
            f"{path}: schema {schema}, seed {saved_seed}; expected schema {SEED_RESULT_SCHEMA}, seed {seed}"
        )
    key = json.loads(json.dumps(key, default=str))
    if saved_key != key:
        differ = sorted(k for k in set(key) | set(saved_key) if key.get(k) != saved_key.get(k))
        raise ValueError(
            f"{path}: written by another run (differs in {differ}); use another --out or move the folder away"
        )
    return result


# ---------------------------------------------------------------------------------------------
# A checksum manifest of shipped files (docs/MANIFEST.sha256): one line per file, in the format of
# `sha256sum` ("<hex digest>  <path relative to the folder>"), so `cd docs && sha256sum -c
# MANIFEST.sha256` checks it too.

MANIFEST = "MANIFEST.sha256"


def file_sha256(path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def manifest_files(folder) -> list[str]:
    """Every file under folder, as sorted POSIX paths relative to it, the manifest itself left out."""
    folder = Path(folder)
    return sorted(
        p.relative_to(folder).as_posix()
        for p in folder.rglob("*")
        if p.is_file() and p.relative_to(folder).as_posix() != MANIFEST
    )


def write_manifest(folder, name: str = MANIFEST) -> Path:
    """FOLDER/name: the sha256 of every file under folder."""
    folder = Path(folder)
    lines = [f"{file_sha256(folder / rel)}  {rel}\n" for rel in manifest_files(folder)]
    return write_text_atomic(folder / name, "".join(lines))


def read_manifest(path) -> dict[str, str]:
    """path -> sha256 of a manifest file; a line that is not '<64 hex digits>  <path>' is an error."""
    entries = {}
    for n, line in enumerate(Path(path).read_text().splitlines(), start=1):
        digest, sep, rel = line.partition("  ")
        if not sep or len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest) or not rel:
            raise ValueError(f"{path}:{n}: expected '<sha256 hex>  <path>', found {line!r}")
        if rel in entries:
            raise ValueError(f"{path}:{n}: {rel} is listed twice")
        entries[rel] = digest
    return entries


def check_manifest(folder, name: str = MANIFEST) -> list[str]:
    """What differs between the files under folder and FOLDER/name, one line each ('missing: P',
    'changed: P', 'not listed: P'); [] when every file is listed with its checksum."""
    folder = Path(folder)
    listed, present = read_manifest(folder / name), set(manifest_files(folder))
    out = [f"missing: {rel}" for rel in sorted(set(listed) - present)]
    out += [
        f"changed: {rel}" for rel in sorted(set(listed) & present) if file_sha256(folder / rel) != listed[rel]
    ]
    out += [f"not listed: {rel}" for rel in sorted(present - set(listed))]
    return out
