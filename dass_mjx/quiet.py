"""MuJoCo's stray output, kept out of the terminal and out of the working tree.

* mujoco.mjx.warp prints "Failed to import warp: ..." and "Failed to import mujoco_warp: ..."
  on every import of mujoco.mjx where NVIDIA Warp is not installed, whether or not the warp
  backend is used. While that module runs, those two lines go to the logger "mujoco.mjx" at
  DEBUG instead; anything else it prints passes through. Nothing else changes: mjx still finds
  warp missing (mjx.warp.WARP_INSTALLED), and asking for impl="warp" fails as before.
* MuJoCo C's default warning handler prints each warning ("Nan, Inf or huge value in QACC ...")
  and appends it to MUJOCO_LOG.TXT in the current directory. Once mujoco is imported, its
  mju_user_warning is set (unless the caller set one) to send the warning to the logger "mujoco"
  at WARNING instead: stderr unless logging is configured, and no file. The simulation's own
  record of it (MjData.warning) is untouched.

install() imports neither mujoco nor jax: an import hook acts when they are imported, so a
MUJOCO_GL chosen later (experiments.render) still counts. The entry points call it
(experiments/__init__.py, benchmarks/__init__.py), and so does the tests' conftest.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import importlib.machinery
import io
import logging
import sys

WARP_MODULE = "mujoco.mjx.warp"
QUIET_LINES = ("Failed to import warp:", "Failed to import mujoco_warp:")


def mujoco_warning(message: str) -> None:
    logging.getLogger("mujoco").warning("MuJoCo warning: %s", message)


def set_warning_handler(mujoco) -> None:
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(mujoco_warning)


class _LineFilter(io.TextIOBase):
    """Passes whole lines to `target`, except QUIET_LINES, which go to the debug log."""

    def __init__(self, target):
        self.target, self.pending = target, ""

    def write(self, text: str) -> int:
        *lines, self.pending = (self.pending + text).split("\n")
        for line in lines:
            self._emit(line + "\n")
        return len(text)

    def flush(self) -> None:
        if self.pending:
            self._emit(self.pending)
            self.pending = ""

    def _emit(self, line: str) -> None:
        if line.startswith(QUIET_LINES):
            logging.getLogger("mujoco.mjx").debug(line.rstrip())
        else:
            self.target.write(line)


class _Loader(importlib.abc.Loader):
    """The module's own loader, with something done around its execution."""

    def __init__(self, loader, name: str):
        self._loader, self._name = loader, name

    def __getattr__(self, attr):  # get_resource_reader, is_package, ...: the real loader's
        return getattr(self._loader, attr)

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module) -> None:
        if self._name == WARP_MODULE:
            quiet = _LineFilter(sys.stdout)
            with contextlib.redirect_stdout(quiet):
                self._loader.exec_module(module)
            quiet.flush()
        else:
            self._loader.exec_module(module)
            set_warning_handler(module)


class _Hook(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name not in ("mujoco", WARP_MODULE):
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is not None and spec.loader is not None:
            spec.loader = _Loader(spec.loader, name)
        return spec


def install() -> None:
    """Idempotent. Where mujoco is imported already, its warning handler is set now."""
    if "mujoco" in sys.modules:
        set_warning_handler(sys.modules["mujoco"])
    if not any(isinstance(f, _Hook) for f in sys.meta_path):
        sys.meta_path.insert(0, _Hook())
