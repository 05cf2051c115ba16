"""python -m experiments.main at a tiny size: the shipped in-place expert, DASS tuples, a (16, 16)
student, the robustness table, the numpy export run in MuJoCo C, the picture, summary.json."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported (as experiments.render sets it)

import json  # noqa: E402
import math  # noqa: E402
import re  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from dass_mjx import evaluate as eval_lib  # noqa: E402
from dass_mjx import networks  # noqa: E402
from dass_mjx.runtime import DeployedPolicy  # noqa: E402
from experiments import main as job  # noqa: E402

TINY = {
    "samples": 40,
    "validation": 20,
    "envs": 4,
    "rollout_steps": 20,
    "max_iterations": 400,
    "episodes": 1,
    "steps": 20,
    "sim2sim_episodes": 2,
    "frames": 2,
}


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    """One tiny run; what each piece returned (spied), and summary.json as read back. The physics
    self-check (its own MJX compile) is replaced by a stand-in: experiments.main's other pieces are
    under test here, the check itself in test_model."""
    returned = {}
    patch = pytest.MonkeyPatch()

    def spy(name):
        real = getattr(job, name)

        def wrapped(*a, **kw):
            returned[name] = real(*a, **kw)
            return returned[name]

        patch.setattr(job, name, wrapped)

    for name in ("compress_expert", "robustness_table", "in_mujoco_c", "picture"):
        spy(name)
    patch.setattr(job, "simulate", lambda program: {"stand_in": True})
    patch.setattr(job, "mjx_step_program", lambda: None)
    out = tmp_path_factory.mktemp("main")
    try:
        summary = job.run(job.Args(out=out, **TINY))
    finally:
        patch.undo()
    return {
        "out": out,
        "summary": summary,
        "returned": returned,
        "file": json.loads((out / "summary.json").read_text()),
    }


def test_student_file_exists_and_loads_with_the_experts_env(ran):
    path = ran["out"] / "student.npz"
    student, header = networks.load_policy(path)
    assert student.hidden == (16, 16)
    assert header["metadata"]["config"]["env"]["gaits"] == ["in_place"]
    comp = ran["file"]["compression"]
    assert comp["file"] == str(path) and comp["train_tuples"] == TINY["samples"]
    assert comp["validation_tuples"] == TINY["validation"] and math.isfinite(comp["train_loss"])


def test_robustness_table_has_every_condition_for_both_policies(ran):
    table = ran["file"]["robustness"]
    assert set(table) == {"expert", job.STUDENT}
    for row in table.values():
        assert set(row) == set(eval_lib.ROBUSTNESS_CONDITIONS)
        for cell in row.values():
            assert cell["episodes"] == TINY["episodes"] and 0 <= cell["falls"] <= cell["episodes"]
            assert 0.0 <= cell["cumulative_reward"] <= TINY["steps"]
    # the shipped expert stands its 20 steps unperturbed
    assert table["expert"]["no_noise"]["falls"] == 0 and table["expert"]["no_noise"]["cumulative_reward"] > 10


def test_student_runs_in_mujoco_c_from_its_deployment_file(ran):
    c = ran["file"]["mujoco_c"]
    assert c["episodes"] == TINY["sim2sim_episodes"] and math.isfinite(c["mean_step_tracking_reward"])
    assert 0.0 < c["mean_step_tracking_reward"] <= 1.0 and c["non_finite_episodes"] == 0
    deployed = DeployedPolicy.load(c["deploy_file"])
    assert deployed.header["training_env"]["gaits"] == ["in_place"]  # exported with the expert's gait


def test_picture_is_written_or_says_why_not(ran):
    pic = ran["file"]["picture"]
    if pic["file"] is None:
        assert "OpenGL" in pic["error"]
    else:
        import matplotlib.image

        image = matplotlib.image.imread(pic["file"])
        assert image.shape[1] == 360 * len(pic["control_steps_shown"]) and np.ptp(image) > 0


def test_summary_json_holds_what_the_pieces_returned(ran):
    r, f = ran["returned"], ran["file"]
    comp = {k: v for k, v in r["compress_expert"].items() if k != "student"}
    assert f["compression"] == json.loads(json.dumps(comp))
    assert f["robustness"] == json.loads(json.dumps(r["robustness_table"]))
    assert f["mujoco_c"] == json.loads(json.dumps(r["in_mujoco_c"][0]))
    assert f["picture"] == json.loads(json.dumps(r["picture"]))
    assert f["simulation"] == {"stand_in": True} and f["settings"]["steps"] == TINY["steps"]
    # the robustness program compiled ahead is the one the run used (else it compiles twice)
    assert f["ahead_compile_matched"] is True and isinstance(f["ahead_compiled"], bool)
    assert set(f["wall_s"]) >= {
        "physics",
        "dass_and_student",
        "robustness",
        "export",
        "mujoco_c",
        "picture",
        "total",
    }


def test_report_names_the_numbers_of_the_summary(ran):
    s = dict(
        ran["summary"],
        simulation={
            "pd_hold_in_air": {"motor_error_rad": 0.01},
            "drop": {"max_closure_m": 0.003},
            "mjx_vs_c_100_steps": {"qpos_max_abs_diff": 1e-5},
        },
    )
    text = job.report(s)
    assert f"{s['mujoco_c']['mean_step_tracking_reward']:.3f}" in text
    assert "experiments.pipeline --preset cpu-smoke" in text and "docs/" in text


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--episodes", "0"], "--episodes must be > 0"),
        (["--samples", "5000"], "exceed the --envs * --rollout-steps"),
        (["--expert", "/no/such.npz"], "no such file"),
    ],
)
def test_bad_flags_are_refused_before_anything_compiles(argv, message):
    with pytest.raises(SystemExit, match=re.escape(message)):
        job.check_args(job.parse(argv))


QUIET_CHECK = """
import sys
from dass_mjx import quiet
quiet.install()
import mujoco
from mujoco import mjx
import numpy as np
m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><body><joint name='j'/><geom size='1'/></body></worldbody>"
                                   "<actuator><motor joint='j'/></actuator></mujoco>")
d = mujoco.MjData(m)
d.ctrl[:] = np.nan
mujoco.mj_step(m, d)
print("warp installed:", mjx.warp.WARP_INSTALLED, "bad ctrl warnings:", d.warning[mujoco.mjtWarning.mjWARN_BADCTRL].number)
"""


def test_no_warp_message_and_no_mujoco_log_file(tmp_path):
    """mujoco.mjx's "Failed to import warp" lines are not printed, and a MuJoCo C warning goes to
    stderr through logging, not into MUJOCO_LOG.TXT of the working directory; MuJoCo still counts it."""
    repo = Path(__file__).resolve().parent.parent
    done = subprocess.run(
        [sys.executable, "-c", QUIET_CHECK],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=False,
        env={**os.environ, "PYTHONPATH": str(repo)},
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "Failed to import" not in done.stdout + done.stderr
    assert "bad ctrl warnings: 1" in done.stdout and "Nan, Inf or huge value in CTRL" in done.stderr
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
