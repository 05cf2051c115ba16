"""Cassie, written for MJX: the MJCF (cassie.xml), the robot's numbers (robot.py) and the policy's
observation and action layout (policy_layout.py, standard library only).

The layout's names are here at import. robot.py, and MuJoCo with it, loads on the first use of one
of its names (cm.KP, cm.layout(), ...), so the numpy-only runtime, which imports
cassie_model.policy_layout, loads no MuJoCo.
"""

import importlib

from cassie_model.policy_layout import *  # noqa: F401,F403


def _robot():
    return importlib.import_module("cassie_model.robot")


def __getattr__(name: str):
    if name.startswith("_"):
        raise AttributeError(f"module 'cassie_model' has no attribute {name!r}")
    robot = _robot()
    if name == "robot":
        return robot
    try:
        return getattr(robot, name)
    except AttributeError:
        raise AttributeError(f"module 'cassie_model' has no attribute {name!r}") from None


def __dir__():
    return sorted(set(globals()) | {n for n in dir(_robot()) if not n.startswith("_")})
