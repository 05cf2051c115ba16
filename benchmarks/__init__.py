from dass_mjx import quiet

quiet.install()  # no "Failed to import warp" from mujoco.mjx, no MUJOCO_LOG.TXT from MuJoCo C
