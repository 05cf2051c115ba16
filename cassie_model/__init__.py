"""Cassie, written for MJX: the MJCF (cassie.xml) and the robot's numbers (robot.py)."""

from cassie_model.robot import *  # noqa: F401,F403
from cassie_model.robot import layout, load_mj_model, load_mjx_model, pd_motor_command  # noqa: F401
