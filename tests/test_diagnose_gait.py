"""experiments.diagnose_gait's statistics on a made-up record whose answers are known."""

import numpy as np
import pytest

import cassie_model as cm
from experiments import diagnose_gait as dg


def test_gait_stats_of_a_known_record():
    steps, robots, dt = 41, 2, 0.03
    t = np.arange(steps)[:, None] * dt * np.ones((1, robots))
    x = -0.2 * t  # walks backward at 0.2 m/s
    lift = np.where(np.arange(steps) % 4 == 0, 0.08, 0.0)  # each foot off the ground one step in four
    feet = np.zeros((steps, robots, 2, 3))
    feet[..., 0] = x[..., None] + np.array([-0.05, 0.1])
    feet[..., 2] = cm.FOOT_SITE_REST_HEIGHT + lift[:, None, None]
    motors = np.zeros((steps, robots, 10))
    ref_motors = motors + 0.1
    r = dict(x=x, ref_x=2 * x, motors=motors, ref_motors=ref_motors, feet=feet)
    s = dg.gait_stats(r, settle=1, control_dt=dt)
    assert s["speed"] == pytest.approx(-0.2) and s["reference_speed"] == pytest.approx(-0.4)
    assert s["joint_rms_error_rad"] == [0.1] * 10
    assert s["foot_on_ground_fraction"] == pytest.approx(30 / 40) and s["swing_apex_m"] == pytest.approx(0.08)
    assert s["foot_reach_m"] == pytest.approx([-0.05, 0.1])


def test_gait_for_picks_the_policys_gait_or_fails_clearly():
    assert dg.gait_for(-0.2, ["backward"]) == "backward" and dg.gait_for(1.0, None) == "fast"
    with pytest.raises(SystemExit, match="none of the gaits"):
        dg.gait_for(0.5, ["backward"])
