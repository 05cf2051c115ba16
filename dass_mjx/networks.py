"""Actor and critic MLPs, and the one policy format shared by PPO and supervised training.

A `Policy` is what evaluation, DASS collection and export consume, whoever trained it:
the actor's weights, the observation normalizer it was trained with, and the action std.
Policies are saved as .npz (plain arrays + a JSON header with a schema version and a checksum).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jp
import numpy as np
from brax.training.acme import running_statistics
from flax import struct

from dass_mjx import npzfile

POLICY_SCHEMA = "dass-mjx-policy/1"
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


def actor_net(hidden: Sequence[int], action_size: int = 10) -> MLP:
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
    log_std: jax.Array  # (10,)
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
    padded = [pad_policy(p, hidden).replace(normalizer=p.normalizer.replace(count=jp.zeros(()))) for p in policies]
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
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(k.encode()), h.update(str(a.dtype).encode()), h.update(str(a.shape).encode()), h.update(a.tobytes())
    return h.hexdigest()


def policy_arrays(policy: Policy) -> dict[str, np.ndarray]:
    arrays = {f"actor/{k}": v for k, v in _flatten(jax.device_get(policy.actor)).items()}
    arrays["obs_mean"] = np.asarray(policy.normalizer.mean, np.float32)
    arrays["obs_std"] = np.asarray(policy.normalizer.std, np.float32)
    arrays["log_std"] = np.asarray(policy.log_std, np.float32)
    return arrays


def save_policy(path: str | Path, policy: Policy, metadata: dict | None = None) -> Path:
    arrays = policy_arrays(policy)
    header = {"schema": POLICY_SCHEMA, "hidden": list(policy.hidden), "activation": "relu", "out": "tanh",
              "obs_size": int(arrays["obs_mean"].shape[0]), "action_size": int(arrays["log_std"].shape[0]),
              "obs_clip": OBS_CLIP, "checksum": checksum(arrays), "metadata": metadata or {}}
    return npzfile.write(path, arrays, header)


def load_policy(path: str | Path) -> tuple[Policy, dict]:
    flat, header = npzfile.read(path, schema=POLICY_SCHEMA, checksum=checksum,
                                error=PolicyFileError, what="dass-mjx policy file")
    actor = _unflatten({k[len("actor/"):]: v for k, v in flat.items() if k.startswith("actor/")})
    mean, std = jp.asarray(flat["obs_mean"]), jp.asarray(flat["obs_std"])
    normalizer = running_statistics.RunningStatisticsState(count=jp.ones(()), mean=mean, summed_variance=std**2, std=std,
                                                           std_eps=jp.zeros((), jp.float32))  # as init_normalizer
    policy = Policy(actor=actor, normalizer=normalizer, log_std=jp.asarray(flat["log_std"]), hidden=tuple(header["hidden"]))
    return policy, header


def record_metadata(path: str | Path, **entries) -> Path:
    """Add entries to a policy file's metadata (e.g. its evaluation); the weights are untouched.

    The file is validated first and rewritten atomically, so a failure leaves it as it was.
    """
    policy, header = load_policy(path)
    return save_policy(path, policy, {**header.get("metadata", {}), **entries})
