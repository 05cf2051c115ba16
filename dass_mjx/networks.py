"""Actor and critic MLPs, and the one policy format shared by PPO and supervised training.

A `Policy` is what evaluation, DASS collection and export consume, whoever trained it:
the actor's weights, the observation normalizer it was trained with, and the action std.
Policies are saved as .npz (plain arrays + a JSON header with a schema version and a checksum).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jp
import numpy as np
from brax.training.acme import running_statistics
from flax import struct

import cassie_model as cm
from dass_mjx import npzfile

# Schema 2: the checksum covers the behaviour fields of the header too (see behaviour_fields);
# schema-1 files (checksum over the arrays alone, e.g. the shipped experts) still load.
POLICY_SCHEMA = "dass-mjx-policy/2"
POLICY_SCHEMA_1 = "dass-mjx-policy/1"
READABLE_POLICY_SCHEMAS = (POLICY_SCHEMA_1, POLICY_SCHEMA)
OBS_CLIP = 10.0  # z-scored observations are clipped to +-10, as the authors did


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    out_tanh: bool = False

    @nn.compact
    def __call__(self, x):
        for i, h in enumerate(self.hidden):
            x = nn.relu(nn.Dense(h, name=f"hidden_{i}")(x))
        x = nn.Dense(self.out, name="out")(x)
        return jp.tanh(x) if self.out_tanh else x


def actor_net(hidden: Sequence[int], action_size: int = cm.ACTION_SIZE) -> MLP:
    # tanh bounds the mean action (a PD-target offset, in rad) to +-1.
    return MLP(tuple(hidden), action_size, out_tanh=True)


def critic_net(hidden: Sequence[int]) -> MLP:
    return MLP(tuple(hidden), 1)


def normalize(obs, normalizer):
    return running_statistics.normalize(obs, normalizer, max_abs_value=OBS_CLIP)


@struct.dataclass
class Policy:
    actor: Any  # flax params of actor_net(hidden)
    normalizer: running_statistics.RunningStatisticsState
    log_std: jax.Array  # (cm.ACTION_SIZE,)
    hidden: tuple[int, ...] = struct.field(pytree_node=False)

    def mean_action(self, obs):
        """The deterministic action mu(s) for raw (unnormalized) observations."""
        return actor_net(self.hidden).apply(self.actor, normalize(obs, self.normalizer))


def pad_policy(policy: Policy, hidden: tuple[int, ...]) -> Policy:
    """The same function as a wider MLP: extra units get zero weights in and out (ReLU(0) = 0)."""
    if len(hidden) != len(policy.hidden) or any(h < p for h, p in zip(hidden, policy.hidden)):
        raise ValueError(f"cannot pad hidden sizes {policy.hidden} to {hidden}")
    params = dict(policy.actor["params"])
    padded, prev_in = {}, None
    for i, h in enumerate(hidden):
        layer = params[f"hidden_{i}"]
        k, b = np.asarray(layer["kernel"]), np.asarray(layer["bias"])
        kp = np.zeros((k.shape[0] if prev_in is None else prev_in, h), k.dtype)
        kp[: k.shape[0], : k.shape[1]] = k
        bp = np.zeros((h,), b.dtype)
        bp[: b.shape[0]] = b
        padded[f"hidden_{i}"] = {"kernel": jp.asarray(kp), "bias": jp.asarray(bp)}
        prev_in = h
    k, b = np.asarray(params["out"]["kernel"]), np.asarray(params["out"]["bias"])
    kp = np.zeros((prev_in, k.shape[1]), k.dtype)
    kp[: k.shape[0]] = k
    padded["out"] = {"kernel": jp.asarray(kp), "bias": jp.asarray(b)}
    return policy.replace(actor={"params": padded}, hidden=tuple(hidden))


def stack_policies(policies: Sequence[Policy]) -> Policy:
    """G policies as one, every leaf with a leading axis G, zero-padded to the widest hidden sizes:
    one compiled rollout then runs all of them side by side (see grouped_mean_action)."""
    depths = {len(p.hidden) for p in policies}
    if len(depths) != 1:
        raise ValueError(f"policies of different depths cannot share a stack: {[p.hidden for p in policies]}")
    hidden = tuple(max(sizes) for sizes in zip(*(p.hidden for p in policies)))
    # One normalizer type for all (PPO's count is brax's UInt64, a loaded file's a float); the
    # count is not used to normalize.
    padded = [
        pad_policy(p, hidden).replace(normalizer=p.normalizer.replace(count=jp.zeros(()))) for p in policies
    ]
    return jax.tree.map(lambda *leaves: jp.stack([jp.asarray(x) for x in leaves]), *padded)


def policy_groups(policy: Policy) -> int:
    """How many policies this one holds: G for a stack of G (stack_policies), else 1."""
    return policy.log_std.shape[0] if jp.ndim(policy.log_std) == 2 else 1


def grouped_mean_action(policy: Policy, obs):
    """mu(s) for a batch of envs. With a stack of G policies the batch is G equal, contiguous
    groups and group g acts with policy g; a single policy acts for every env."""
    groups = policy_groups(policy)
    if groups == 1:
        return policy.mean_action(obs)
    if obs.shape[0] % groups:
        raise ValueError(f"{obs.shape[0]} envs do not split into {groups} equal policy groups")
    act = jax.vmap(lambda p, o: p.mean_action(o))(policy, obs.reshape(groups, -1, obs.shape[-1]))
    return act.reshape(obs.shape[:-1] + act.shape[-1:])


def init_normalizer(obs_size: int):
    state = running_statistics.init_state(jax.ShapeDtypeStruct((obs_size,), jp.float32))
    # Brax leaves std_eps a Python float, which a restored checkpoint turns into a float32 array: a
    # different jit signature, so a resumed run would compile its training step again.
    return state.replace(std_eps=jp.asarray(state.std_eps, jp.float32))


def fitted_normalizer(observations) -> running_statistics.RunningStatisticsState:
    """A normalizer fitted once to a set of observations (supervised training)."""
    obs = jp.asarray(observations, jp.float32)
    return running_statistics.update(init_normalizer(obs.shape[-1]), obs)


# ---------------------------------------------------------------------------------------------
# Saving and loading.


class PolicyFileError(ValueError):
    """A policy file is missing, corrupted, or of another schema/shape."""


def _flatten(tree, prefix=""):
    out = {}
    for k, v in tree.items():
        name = f"{prefix}{k}"
        out.update(_flatten(v, name + "/") if isinstance(v, dict) else {name: np.asarray(v)})
    return out


def _unflatten(flat: dict[str, np.ndarray]):
    tree: dict = {}
    for name, v in flat.items():
        node = tree
        *path, leaf = name.split("/")
        for p in path:
            node = node.setdefault(p, {})
        node[leaf] = jp.asarray(v)
    return tree


def checksum(arrays: dict[str, np.ndarray]) -> str:
    """sha256 over the arrays alone (name, dtype, shape, bytes): datasets, and policy files of schema 1."""
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        (
            h.update(k.encode()),
            h.update(str(a.dtype).encode()),
            h.update(str(a.shape).encode()),
            h.update(a.tobytes()),
        )
    return h.hexdigest()


def behaviour_fields(header: dict) -> dict:
    """The header fields that change what a policy does: every top-level field (schema, hidden,
    activation, obs_clip, sizes) and metadata["config"], which holds the env the policy is evaluated
    and exported with (gaits, speed range, control_dt, mirror). The rest of the metadata (command,
    device, training curves, evaluations, notes) only says where the file came from and how it
    scored, so recording an evaluation keeps the checksum."""
    fields = {k: v for k, v in header.items() if k not in ("checksum", "metadata")}
    fields["config"] = header.get("metadata", {}).get("config")
    return fields


def policy_checksum(arrays: dict[str, np.ndarray], header: dict) -> str:
    """sha256 over the arrays and the behaviour fields of the header (schema 2)."""
    settings = json.dumps(behaviour_fields(header), sort_keys=True)
    return hashlib.sha256(f"{checksum(arrays)}\n{settings}".encode()).hexdigest()


def policy_arrays(policy: Policy) -> dict[str, np.ndarray]:
    arrays = {f"actor/{k}": v for k, v in _flatten(jax.device_get(policy.actor)).items()}
    arrays["obs_mean"] = np.asarray(policy.normalizer.mean, np.float32)
    arrays["obs_std"] = np.asarray(policy.normalizer.std, np.float32)
    arrays["log_std"] = np.asarray(policy.log_std, np.float32)
    return arrays


def save_policy(path: str | Path, policy: Policy, metadata: dict | None = None) -> Path:
    """Write a schema-2 file; its checksum covers the arrays and the behaviour fields."""
    arrays = policy_arrays(policy)
    header = {
        "schema": POLICY_SCHEMA,
        "hidden": list(policy.hidden),
        "activation": "relu",
        "out": "tanh",
        "obs_size": int(arrays["obs_mean"].shape[0]),
        "action_size": int(arrays["log_std"].shape[0]),
        "obs_clip": OBS_CLIP,
        "metadata": metadata or {},
    }
    header = json.loads(json.dumps(header))  # the checksum must see the header as it will be read back
    check_contents(path, arrays, header)  # never write a file that would not load
    remove_stale_temps(path)
    return npzfile.write(path, arrays, {**header, "checksum": policy_checksum(arrays, header)})


def remove_stale_temps(path: str | Path) -> None:
    """Remove the temporary files that killed atomic writes of exactly `path` left beside it: the
    atomic writers (npzfile.write, provenance.write_text_atomic, provenance.write_bytes_atomic)
    name them .{name}.{pid}.tmp. One of a process still running (a concurrent write) is kept."""
    path = Path(path)
    prefix = f".{path.name}."
    try:
        names = [p.name for p in path.parent.iterdir()]
    except OSError:  # no folder yet: nothing left over
        return
    for name in names:
        pid = name[len(prefix) : -len(".tmp")] if name.startswith(prefix) and name.endswith(".tmp") else ""
        if pid.isdigit() and not _other_live_process(int(pid)) and (path.parent / name).is_file():
            (path.parent / name).unlink(missing_ok=True)


def _other_live_process(pid: int) -> bool:
    import os

    if pid == os.getpid():
        return False  # this process writes one file at a time: its own is a leftover
    if os.name != "posix":
        return True  # no cheap liveness check: keep it
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except OSError:  # exists, of another user
        return True
    return True


def load_policy(path: str | Path) -> tuple[Policy, dict]:
    """The policy and header of a file of schema 1 or 2, after its checksum, every array's shape
    (against the header) and every value (finite, obs_std > 0) check out."""
    flat, header = _read_policy_file(path)
    check_contents(path, flat, header)
    actor = _unflatten({k[len("actor/") :]: v for k, v in flat.items() if k.startswith("actor/")})
    mean, std = jp.asarray(flat["obs_mean"]), jp.asarray(flat["obs_std"])
    normalizer = running_statistics.RunningStatisticsState(
        count=jp.ones(()), mean=mean, summed_variance=std**2, std=std, std_eps=jp.zeros((), jp.float32)
    )  # as init_normalizer
    policy = Policy(
        actor=actor,
        normalizer=normalizer,
        log_std=jp.asarray(flat["log_std"]),
        hidden=tuple(header["hidden"]),
    )
    return policy, header


def _read_policy_file(path) -> tuple[dict[str, np.ndarray], dict]:
    """npzfile.read with the checksum of the file's own schema. The schema-2 checksum needs the
    header, which npzfile.read does not pass on: it is read first, and must be the one read with
    the arrays (a file replaced in between is refused)."""
    first = _header_or_empty(path)
    schema = first.get("schema")
    if schema not in READABLE_POLICY_SCHEMAS:
        schema = POLICY_SCHEMA  # npzfile.read names the unreadable file or the unknown schema
    checksum_of = checksum if schema == POLICY_SCHEMA_1 else (lambda arrays: policy_checksum(arrays, first))
    flat, header = npzfile.read(
        path, schema=schema, checksum=checksum_of, error=PolicyFileError, what="dass-mjx policy file"
    )
    if header != first:
        raise PolicyFileError(f"{path}: the file changed while it was read; load it again")
    return flat, header


def _header_or_empty(path) -> dict:
    try:
        return npzfile.read_header(path)
    except Exception:  # unreadable: npzfile.read reports why, in its words
        return {}


def expected_shapes(header: dict) -> dict[str, tuple[int, ...]]:
    """Every array a policy file must hold, with its shape, from the header's sizes."""
    sizes = [header["obs_size"], *header["hidden"], header["action_size"]]
    names = [f"hidden_{i}" for i in range(len(header["hidden"]))] + ["out"]
    shapes = {}
    for name, n_in, n_out in zip(names, sizes, sizes[1:]):
        shapes[f"actor/params/{name}/kernel"] = (n_in, n_out)
        shapes[f"actor/params/{name}/bias"] = (n_out,)
    shapes.update(
        obs_mean=(header["obs_size"],), obs_std=(header["obs_size"],), log_std=(header["action_size"],)
    )
    return shapes


def check_contents(path, arrays: dict[str, np.ndarray], header: dict) -> None:
    """Header settings this code can run, each array's shape as the header says, finite values,
    and a positive observation std; PolicyFileError names the file and the field or array."""
    for key, supported in (("activation", "relu"), ("out", "tanh"), ("obs_clip", OBS_CLIP)):
        if header.get(key) != supported:
            raise PolicyFileError(
                f"{path}: header {key} is {header.get(key)!r}, this code runs {supported!r}"
            )
    try:
        shapes = expected_shapes(header)
    except (KeyError, TypeError) as err:
        raise PolicyFileError(
            f"{path}: header sizes (obs_size, hidden, action_size) unreadable: {type(err).__name__}: {err}"
        ) from err
    extra = sorted(set(arrays) - set(shapes))
    if extra:
        raise PolicyFileError(
            f"{path}: arrays {extra} are not part of a policy of hidden sizes {header['hidden']}"
        )
    for name, shape in shapes.items():
        if name not in arrays:
            raise PolicyFileError(f"{path}: array {name} is missing (expected shape {shape})")
        if arrays[name].shape != shape:
            raise PolicyFileError(
                f"{path}: array {name} has shape {arrays[name].shape}, the header says {shape}"
            )
        if not np.all(np.isfinite(arrays[name])):
            raise PolicyFileError(
                f"{path}: array {name} has {int(np.sum(~np.isfinite(arrays[name])))} non-finite "
                "values (NaN or inf)"
            )
    not_positive = np.flatnonzero(~(arrays["obs_std"] > 0)).tolist()
    if not_positive:
        raise PolicyFileError(
            f"{path}: array obs_std has values <= 0 at {not_positive}; an observation std must be positive"
        )


def record_metadata(path: str | Path, **entries) -> Path:
    """Add entries to a policy file's metadata (e.g. its evaluation); the weights are untouched.

    The file is validated first and rewritten atomically, so a failure leaves it as it was. A
    schema-1 file is rewritten as schema 2 (its checksum then covers the header too).
    """
    policy, header = load_policy(path)
    return save_policy(path, policy, {**header.get("metadata", {}), **entries})
