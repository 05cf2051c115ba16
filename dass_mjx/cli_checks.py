"""Checks of command-line values, shared by the entry points in experiments/: each runs before
anything compiles and, like a bad flag in tyro or argparse, ends the command with a message that
names the flag, what it expected and what it got. No JAX here: a refusal costs no import time."""

from __future__ import annotations

import math
from pathlib import Path

from dass_mjx.errors import ConfigError
from dass_mjx.presets import preset_of


def require_preset(flag: str, name: str, presets: dict):
    """presets[name] (dass_mjx.presets.preset_of); another name ends the command with a message
    naming the flag and the valid presets."""
    try:
        return preset_of(name, presets, flag)
    except ConfigError as err:
        raise SystemExit(str(err)) from None


def require_positive(flag: str, value) -> None:
    """value > 0 (a count of episodes, steps, seeds; a spacing)."""
    if not _is_number(value) or not math.isfinite(value) or value <= 0:
        raise SystemExit(f"{flag} must be > 0, got {value!r}")


def require_non_negative(flag: str, value) -> None:
    if not _is_number(value) or not math.isfinite(value) or value < 0:
        raise SystemExit(f"{flag} must be >= 0, got {value!r}")


def require_finite(flag: str, *values) -> None:
    """Every value a finite number (no NaN, no inf)."""
    if not all(_is_number(v) and math.isfinite(v) for v in values):
        raise SystemExit(f"{flag} must be finite numbers, got {' '.join(map(repr, values))}")


def require_range(flag: str, pair) -> None:
    """(lo, hi), both finite, lo <= hi."""
    require_finite(flag, *pair)
    lo, hi = pair
    if lo > hi:
        raise SystemExit(f"{flag} must be LO HI with LO <= HI, got {lo!r} {hi!r}")


def require_not_empty(flag: str, values) -> None:
    if values is not None and len(values) == 0:
        raise SystemExit(f"{flag} needs at least one value, got none")


def refuse_overwriting_inputs(outputs: dict[str, Path | None], inputs: dict[str, Path | None]) -> None:
    """No output flag may name a file that an input flag names (the command would destroy its own
    input): flags map to paths, None for flags not given."""
    given = {flag: Path(p).resolve() for flag, p in inputs.items() if p is not None}
    for out_flag, out in outputs.items():
        if out is None:
            continue
        clash = [flag for flag, p in given.items() if p == Path(out).resolve()]
        if clash:
            raise SystemExit(
                f"{out_flag} {out} is the file given as {clash[0]}: the command would overwrite its "
                "own input; write to another path"
            )


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)
