"""Where an artifact came from: the command, config, device and metrics stored beside it."""

from __future__ import annotations

import dataclasses
import platform
from pathlib import Path

import jax

from dass_mjx import networks


def device_description() -> str:
    d = jax.devices()[0]
    if d.platform == "cpu":
        return f"CPU {platform.processor() or platform.machine()} x{jax.device_count()}"
    return f"{d.device_kind} x{jax.device_count()}"


def save_trained_policy(path, policy: networks.Policy, cfg, history: list[dict], command: str,
                        extra: dict | None = None) -> Path:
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
