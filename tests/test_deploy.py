"""Deployment: export file, numpy runtime (against the JAX policy and env), file checks, and the
sim-to-sim run in native MuJoCo against the MJX evaluation of the same policy."""

import json
import subprocess
import sys
from pathlib import Path

import jax.numpy as jp
import numpy as np
import pytest

import cassie_model as cm
from dass_mjx import env as E
from dass_mjx import networks, rewards
from dass_mjx import runtime as R
from dass_mjx import sim2sim as S
from experiments import export as export_cli

EXPERT = Path(__file__).resolve().parent.parent / "dass_mjx" / "data" / "experts" / "forward.npz"
L = cm.layout()


@pytest.fixture(scope="module")
def deploy_path(tmp_path_factory):
    out = tmp_path_factory.mktemp("deploy") / "forward.deploy.npz"
    export_cli.main(export_cli.Args(policy=EXPERT, out=out))
    return out


@pytest.fixture(scope="module")
def deployed(deploy_path):
    return R.DeployedPolicy.load(deploy_path)


@pytest.fixture(scope="module")
def env_params():
    return E.make_params(E.EnvConfig(gaits=("forward",)))  # no compile: observe runs eagerly below


def _random_state(deployed, rng, phase):
    g = deployed.gaits[0]
    qpos = g.qpos[phase] + 0.05 * rng.normal(size=L.nq)
    qpos[3:7] /= np.linalg.norm(qpos[3:7])
    return qpos, rng.normal(size=L.nv), 3.0 * rng.normal(size=3)


def test_file_header_and_tables(deployed):
    h = deployed.header
    assert h["schema"] == R.DEPLOY_SCHEMA and h["obs_layout"] == R.OBS_LAYOUT
    assert h["network"]["hidden"] == [256, 256] and h["control_dt"] == 0.03 and h["mirror"] is True
    assert [g.name for g in deployed.gaits] == ["forward"] and deployed.gaits[0].qpos.shape == (28, L.nq)
    np.testing.assert_array_equal(deployed.tables["kp"], cm.KP)
    np.testing.assert_array_equal(deployed.tables["motor_mirror_perm"], cm.MIRROR_MOTOR_PERM)


def test_numpy_mlp_matches_jax_policy(deployed):
    policy, _ = networks.load_policy(EXPERT)
    rng = np.random.default_rng(0)
    # Around the normalizer's mean, and far out (the +-10 clip must act the same way).
    obs = (
        np.asarray(policy.normalizer.mean)
        + np.asarray(policy.normalizer.std)
        * rng.normal(size=(32, 85))
        * np.r_[np.ones(16), 20 * np.ones(16)][:, None]
    )
    obs = obs.astype(np.float32)
    expected = np.asarray(policy.mean_action(jp.asarray(obs)))
    got = np.stack([deployed.mean_action(o) for o in obs])
    np.testing.assert_allclose(got, expected, atol=1e-5)


@pytest.mark.parametrize("phase", [0, 6, 13, 14, 21, 27])  # 13 -> 14 and 27 -> 0 cross the half/cycle
def test_observation_matches_env_observe(deployed, env_params, phase):
    rng = np.random.default_rng(phase)
    for _ in range(3):
        qpos, qvel, accel = _random_state(deployed, rng, phase)
        yaw, speed, cycle = rng.uniform(-np.pi, np.pi), rng.uniform(0.0, 0.8), int(rng.integers(5))
        origin = rng.normal(size=2)
        f32 = lambda x: jp.asarray(x, jp.float32)  # noqa: E731
        robot = E.robot_observation(f32(qpos), f32(qvel), f32(accel), f32(yaw))
        expected = E.observe(
            env_params, robot, jp.int32(phase), jp.int32(cycle), f32(yaw), f32(origin), f32(speed)
        )
        got = deployed.observation(qpos, qvel, accel, phase, cycle, yaw, origin, speed)
        np.testing.assert_allclose(got, np.asarray(expected), atol=2e-5)
        # The reference the sim-to-sim reward and targets use, against the env's.
        eq, ev = E.reference_state(
            env_params, f32(speed), jp.int32(phase), jp.int32(cycle), f32(yaw), f32(origin)
        )
        rq, rv = deployed.reference_state(speed, phase, cycle, yaw, origin)
        np.testing.assert_allclose(rq, np.asarray(eq), atol=1e-4)
        np.testing.assert_allclose(rv, np.asarray(ev), atol=1e-4)


def test_pd_targets_unmirror_the_action(deployed):
    rng = np.random.default_rng(1)
    for phase in (3, 17):
        qpos, qvel, accel = _random_state(deployed, rng, phase)
        obs = deployed.observation(qpos, qvel, accel, phase, 0, 0.2, np.zeros(2), 0.4)
        action = deployed.mean_action(obs)
        if phase >= 14:
            action = cm.mirror_motor(action)
        ref = deployed.gaits[0].qpos[phase + 1, L.motor_qpos]
        np.testing.assert_allclose(
            deployed.pd_targets(qpos, qvel, accel, phase, 0, 0.2, np.zeros(2), 0.4), action + ref, atol=1e-6
        )
    ctrl = R.Controller(deployed, speed=0.4, yaw=0.2)
    ctrl.reset(phase=27)
    ctrl.act(qpos, qvel, accel)
    assert (ctrl.phase, ctrl.cycle) == (0, 1)


def test_pd_torque_matches_cassie_model(deployed):
    rng = np.random.default_rng(2)
    for _ in range(20):
        target, pos, vel = rng.normal(size=10), rng.normal(size=10), 20 * rng.normal(size=10)
        np.testing.assert_allclose(
            deployed.pd_torque(target, pos, vel),
            cm.pd_motor_command(target, pos, vel),
            rtol=1e-12,
            atol=1e-12,
        )


def test_tracking_reward_matches_rewards_tracking(deployed):
    rng = np.random.default_rng(3)
    for i in range(20):
        qpos, qvel, _ = _random_state(deployed, rng, i % 28)
        ref_qpos, _ = deployed.reference_state(0.4, (i + 1) % 28, 0, 0.5, np.zeros(2))
        qpos[0:2] = ref_qpos[0:2] + 0.3 * rng.normal(size=2)
        yaw = rng.uniform(-np.pi, np.pi)
        inputs = rewards.RewardInputs(
            qpos=jp.asarray(qpos),
            qvel=jp.asarray(qvel),
            ref_qpos=jp.asarray(ref_qpos),
            ref_qvel=jp.zeros(L.nv),
            yaw=jp.asarray(yaw),
            speed=jp.asarray(0.4),
            motor_accel=jp.zeros(10),
            touchdown=jp.zeros(2, bool),
            swing_apex=jp.zeros(2),
            cycle_end=jp.bool_(False),
            cycle_lift=jp.zeros(2),
        )
        expected = float(rewards.tracking(inputs))
        assert deployed.tracking_reward(qpos, qvel, ref_qpos, yaw) == pytest.approx(expected, abs=1e-5)


# ---------------------------------------------------------------------------------------------
# Bad files and bad inputs


def _rewrite(src, dst, edit_arrays=None, edit_header=None, fix_checksum=False):
    with np.load(src) as f:
        arrays = {k: f[k] for k in f.files}
    header = json.loads(bytes(arrays.pop("header")).decode())
    if edit_arrays:
        edit_arrays(arrays)
    if edit_header:
        edit_header(header)
    if fix_checksum:
        header["checksum"] = R.content_checksum(arrays, header)
    with open(dst, "wb") as f:
        np.savez(f, header=np.frombuffer(json.dumps(header).encode(), dtype=np.uint8), **arrays)
    return dst


def test_tampered_weights_fail_the_checksum(deploy_path, tmp_path):
    def nudge(arrays):
        arrays["layer_0/weight"] = arrays["layer_0/weight"] + np.float32(1e-3)

    bad = _rewrite(deploy_path, tmp_path / "bad.npz", edit_arrays=nudge)
    with pytest.raises(R.DeployFileError, match="checksum mismatch"):
        R.DeployedPolicy.load(bad)


def test_tampered_settings_fail_the_checksum(deploy_path, tmp_path):
    bad = _rewrite(deploy_path, tmp_path / "bad.npz", edit_header=lambda h: h.update(control_dt=0.025))
    with pytest.raises(R.DeployFileError, match="checksum mismatch"):
        R.DeployedPolicy.load(bad)


def test_wrong_schema_and_layout_are_named(deploy_path, tmp_path):
    bad = _rewrite(
        deploy_path,
        tmp_path / "s.npz",
        edit_header=lambda h: h.update(schema="dass-mjx-deploy/2"),
        fix_checksum=True,
    )
    with pytest.raises(R.DeployFileError, match="schema 'dass-mjx-deploy/2'"):
        R.DeployedPolicy.load(bad)
    bad = _rewrite(
        deploy_path,
        tmp_path / "o.npz",
        edit_header=lambda h: h.update(obs_layout="cassie-obs/0"),
        fix_checksum=True,
    )
    with pytest.raises(R.DeployFileError, match="obs_layout"):
        R.DeployedPolicy.load(bad)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(R.DeployFileError, match="not a readable deployment file"):
        R.DeployedPolicy.load(tmp_path / "junk.npz")
    with pytest.raises(R.DeployFileError, match="not found"):
        R.DeployedPolicy.load(tmp_path / "missing.npz")


def test_obs_blocks_are_written_and_checked_and_older_files_without_them_load(
    deploy_path, deployed, tmp_path
):
    assert deployed.header["obs_blocks"] == [[name, size] for name, size in cm.OBS_BLOCKS]
    assert (deployed.header["obs_size"], deployed.header["action_size"]) == (cm.OBS_SIZE, cm.ACTION_SIZE)

    def swapped(h):
        b = h["obs_blocks"]
        b[2], b[3] = b[3], b[2]

    bad = _rewrite(deploy_path, tmp_path / "b.npz", edit_header=swapped, fix_checksum=True)
    with pytest.raises(
        R.DeployFileError,
        match=r"obs_blocks: block 2 is 'pelvis_lin_vel' of size 3, this layout "
        r"has 'motor_pos' of size 10",
    ):
        R.DeployedPolicy.load(bad)
    bad = _rewrite(
        deploy_path, tmp_path / "n.npz", edit_header=lambda h: h["obs_blocks"].pop(), fix_checksum=True
    )
    with pytest.raises(
        R.DeployFileError,
        match=r"obs_blocks: 14 blocks, this layout has 15 \(the file lacks "
        r"\['ref_joint_vel'\]\)",
    ):
        R.DeployedPolicy.load(bad)
    bad = _rewrite(
        deploy_path, tmp_path / "s.npz", edit_header=lambda h: h.update(obs_size=84), fix_checksum=True
    )
    with pytest.raises(R.DeployFileError, match="obs_size 84, this runtime expects 85"):
        R.DeployedPolicy.load(bad)
    # A file written before obs_blocks existed (same schema, same obs_layout) loads and acts the same.
    old = R.DeployedPolicy.load(
        _rewrite(
            deploy_path, tmp_path / "old.npz", edit_header=lambda h: h.pop("obs_blocks"), fix_checksum=True
        )
    )
    assert "obs_blocks" not in old.header
    rng = np.random.default_rng(0)
    qpos, qvel, accel = _random_state(deployed, rng, 17)
    np.testing.assert_array_equal(
        old.pd_targets(qpos, qvel, accel, 17, 0, 0.3, np.zeros(2), 0.4),
        deployed.pd_targets(qpos, qvel, accel, 17, 0, 0.3, np.zeros(2), 0.4),
    )


def test_observation_blocks_hold_what_their_names_say(deployed):
    """The layout's slices pick the named quantities out of the runtime's observation (robot part
    unmirrored, at phase 0)."""
    rng = np.random.default_rng(3)
    qpos, qvel, accel = _random_state(deployed, rng, 0)
    obs = deployed.observation(qpos, qvel, accel, 0, 0, 0.0, np.zeros(2), 0.4)
    s = cm.OBS_SLICES
    np.testing.assert_allclose(obs[s["pelvis_height"]], qpos[2:3])
    np.testing.assert_allclose(obs[s["motor_pos"]], qpos[L.motor_qpos])
    np.testing.assert_allclose(obs[s["motor_vel"]], qvel[L.motor_qvel])
    np.testing.assert_allclose(obs[s["pelvis_ang_vel"]], qvel[3:6])
    np.testing.assert_allclose(obs[s["pelvis_accel"]], accel)
    np.testing.assert_allclose(obs[s["passive_pos"]], qpos[L.passive_qpos])
    assert (
        obs.shape == (cm.OBS_SIZE,)
        and s["reference"].stop
        == cm.OBS_SIZE
        == len(E.REF_QPOS_OBS) + len(E.REF_QVEL_OBS) + cm.ROBOT_OBS_SIZE
    )


def test_wrong_input_sizes_and_speeds_are_named(deployed):
    with pytest.raises(R.ObservationError, match=r"observation must have shape \(85,\), got \(84,\)"):
        deployed.mean_action(np.zeros(84))
    with pytest.raises(R.ObservationError, match=r"qpos must have shape \(35,\)"):
        deployed.observation(np.zeros(34), np.zeros(32), np.zeros(3), 0, 0, 0.0, np.zeros(2), 0.4)
    with pytest.raises(R.ObservationError, match="outside every exported gait's range"):
        R.Controller(deployed, speed=2.0)


def test_runtime_and_sim2sim_import_without_jax():
    code = (
        "import sys; import dass_mjx.runtime, dass_mjx.sim2sim; "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'flax')]; assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parent.parent)
    # The runtime alone (the robot computer's side) needs numpy only: no MuJoCo either.
    code = (
        "import sys; import dass_mjx.runtime; "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'flax', 'mujoco')]; assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parent.parent)


# ---------------------------------------------------------------------------------------------
# Sim-to-sim in native MuJoCo


def test_sim2sim_options_run(deployed):
    start = S.EpisodeStart(speed=0.4, phase=5, yaw=0.7)
    for cfg in (
        S.Sim2SimConfig(steps=3, sim_dt=0.0005, action_latency_ms=2.0),
        S.Sim2SimConfig(steps=3, model=cm.MODEL_XML, action_latency_ms=1.0),
    ):
        model = S.load_model(deployed, cfg)
        ep = S.run_episode(model, deployed, start, cfg, record=True)
        assert ep["steps"] == 3 and ep["qpos"].shape == (4, L.nq) and np.all(ep["tracking"] > 0.3)
    with pytest.raises(S.Sim2SimError, match="not a multiple"):
        S.substeps(deployed, S.load_model(deployed, S.Sim2SimConfig(sim_dt=0.0007)))


def test_sim2sim_result_file_names_the_policy_it_checked(deploy_path, tmp_path):
    """--out without --compare: the command, the summary, and the checksum of the trained policy the
    deployment file came from (a check's policy file is often not shipped beside its result)."""
    from experiments import sim2sim as cli

    out = tmp_path / "check.json"
    cli.main(cli.Args(deploy=deploy_path, compare=False, episodes=1, steps=3, out=out))
    record = json.loads(out.read_text())
    assert record["policy_checksum"] == networks.load_policy(EXPERT)[1]["checksum"]
    assert record["sim2sim"]["episodes"] == 1 and record["command"].startswith(
        "python -m experiments.sim2sim"
    )


def _claims_walking(metadata: dict) -> bool:
    """True once the expert's file records that it met the walking goal of the PPO issue."""
    evaluation = metadata.get("evaluation", {})
    return bool(metadata.get("goal_passed") or evaluation.get("goal_passed"))


EXPERT_WALKS = _claims_walking(networks.load_policy(EXPERT)[1].get("metadata", {}))


@pytest.fixture(scope="module")
def comparison(deploy_path):
    # One MJX compile. Episodes of the current (falling) expert end within ~70 steps, so 100
    # steps cover them; a walking expert is checked over the full 400.
    steps = 400 if EXPERT_WALKS else 100
    return S.compare_with_mjx(EXPERT, deploy_path, episodes=4, seed=0, cfg=S.Sim2SimConfig(steps=steps))


def test_sim2sim_agrees_with_mjx_evaluation(comparison):
    mjx, sim = comparison["mjx"], comparison["sim2sim"]
    assert comparison["paired_starts"], "the episode starts could not be replayed from the MJX evaluation"
    assert sim["fall_rate"] == mjx["fall_rate"]
    assert abs(sim["mean_episode_steps"] - mjx["mean_episode_steps"]) <= 0.15 * mjx["mean_episode_steps"] + 2
    assert comparison["tracking_relative_difference"] <= 0.10


@pytest.mark.skipif(
    not EXPERT_WALKS,
    reason="the shipped forward expert does not meet the walking goal yet "
    "(its metadata has no goal_passed); it falls after ~45 steps",
)
def test_walking_expert_survives_sim2sim(comparison):
    assert comparison["sim2sim"]["fall_rate"] == 0.0 and comparison["same_survival"]
    assert min(comparison["per_episode_steps"]["sim2sim"]) == comparison["steps"] == 400


# ---------------------------------------------------------------------------------------------
# Non-finite inputs and contents


def test_non_finite_inputs_raise_naming_the_input(deployed):
    rng = np.random.default_rng(4)
    qpos, qvel, accel = _random_state(deployed, rng, 3)
    bad_qvel = qvel.copy()
    bad_qvel[[4, 9]] = np.nan, np.inf
    with pytest.raises(
        R.ObservationError, match=r"non-finite input \(NaN or inf\): qvel at indices \[4, 9\]$"
    ):
        deployed.observation(qpos, bad_qvel, accel, 3, 0, 0.0, np.zeros(2), 0.4)
    bad_accel = accel.copy()
    bad_accel[2] = np.nan
    with pytest.raises(R.ObservationError, match=r"accel at indices \[2\]"):
        deployed.pd_targets(qpos, qvel, bad_accel, 3, 0, 0.0, np.zeros(2), 0.4)
    with pytest.raises(R.ObservationError, match=r"observation at indices \[0\]"):
        deployed.mean_action(np.r_[np.nan, np.zeros(84)])
    with pytest.raises(R.ObservationError, match="yaw must be finite, got nan"):
        deployed.observation(qpos, qvel, accel, 3, 0, float("nan"), np.zeros(2), 0.4)
    with pytest.raises(R.ObservationError, match="speed must be finite, got nan"):
        R.Controller(deployed, speed=float("nan"))
    ctrl = R.Controller(deployed, speed=0.4)
    ctrl.reset(phase=5)
    bad_qpos = qpos.copy()
    bad_qpos[0] = np.nan
    with pytest.raises(R.ObservationError, match=r"qpos at indices \[0\]"):
        ctrl.act(bad_qpos, qvel, accel)
    assert (ctrl.phase, ctrl.cycle) == (5, 0)  # the failed call did not advance the clock
    with pytest.raises(R.ObservationError, match="origin must be 2 finite numbers"):
        ctrl.reset(origin=(np.nan, 0.0))


def _nan_first_weight(arrays):
    w = arrays["layer_0/weight"].copy()
    w[0, 0] = np.nan
    arrays["layer_0/weight"] = w


DEPLOY_CONTENT = {
    "NaN weight": (_nan_first_weight, "array layer_0/weight has 1 non-finite values"),
    "zero obs_std": (
        lambda a: a.update(obs_std=np.zeros_like(a["obs_std"])),
        r"array obs_std has values <= 0 at \[0, 1,",
    ),
    "short bias": (
        lambda a: a.update({"layer_1/bias": a["layer_1/bias"][:-1]}),
        r"array layer_1/bias has shape \(255,\), the header says \(256,\)",
    ),
    "missing gait": (
        lambda a: a.pop("gait/forward/qvel"),
        r"array gait/forward/qvel is missing \(expected shape \(28, 32\)\)",
    ),
    "NaN gait": (
        lambda a: a["gait/forward/qpos"].__setitem__((3, 3), np.nan),
        "array gait/forward/qpos has 1 non-finite",
    ),
    "zero gear": (lambda a: a.update(gear=np.zeros_like(a["gear"])), "array gear has values <= 0"),
}


@pytest.mark.parametrize("case", sorted(DEPLOY_CONTENT))
def test_deploy_contents_are_checked_even_with_a_valid_checksum(deploy_path, tmp_path, case):
    edit, message = DEPLOY_CONTENT[case]
    bad = _rewrite(deploy_path, tmp_path / "bad.npz", edit_arrays=edit, fix_checksum=True)
    with pytest.raises(R.DeployFileError, match=message) as err:
        R.DeployedPolicy.load(bad)
    assert str(bad) in str(err.value)


def test_header_unlike_the_arrays_is_named(deploy_path, tmp_path):
    def wider(h):
        h["network"] = {**h["network"], "hidden": [256, 128]}

    bad = _rewrite(deploy_path, tmp_path / "h.npz", edit_header=wider, fix_checksum=True)
    with pytest.raises(
        R.DeployFileError, match=r"layer_1/weight has shape \(256, 256\), the header says \(256, 128\)"
    ):
        R.DeployedPolicy.load(bad)


def test_export_refuses_to_overwrite_its_policy(tmp_path):
    policy = tmp_path / "forward.npz"
    policy.write_bytes(EXPERT.read_bytes())
    before = policy.read_bytes()
    with pytest.raises(SystemExit, match=r"--out .*forward.npz is the file given as --policy"):
        export_cli.main(export_cli.Args(policy=policy, out=tmp_path / "." / "forward.npz"))
    from dass_mjx import export

    with pytest.raises(ValueError, match="would replace the policy file it reads"):
        export.export_policy(policy, policy)
    assert policy.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["forward.npz"]


def test_export_refuses_an_edited_schema_2_header(tmp_path):
    from npz_edit import rewrite

    policy, header = networks.load_policy(EXPERT)
    path = networks.save_policy(tmp_path / "p.npz", policy, header["metadata"])

    def other_gait(h, f):
        env = {**h["metadata"]["config"]["env"], "gaits": ["backward"]}
        return {**h, "metadata": {**h["metadata"], "config": {**h["metadata"]["config"], "env": env}}}, f

    rewrite(path, other_gait)
    with pytest.raises(networks.PolicyFileError, match="checksum mismatch"):
        export_cli.main(export_cli.Args(policy=path, out=tmp_path / "p.deploy.npz"))
    assert not (tmp_path / "p.deploy.npz").exists()


def test_sim2sim_counts_a_nan_policy_as_non_finite(deploy_path):
    arrays, header = R.read_deploy_file(deploy_path)
    _nan_first_weight(arrays)  # past the file checks: a policy built in memory
    policy = R.DeployedPolicy.from_arrays(arrays, header)
    cfg = S.Sim2SimConfig(steps=5)
    episodes = S.run_episodes(policy, S.sample_starts(policy, 2, seed=0), cfg)
    assert [(e["end"], e["steps"], e["fell"]) for e in episodes] == [("non_finite", 0, True)] * 2
    summary = S.summarize(episodes)
    assert summary["ends"] == {"max_steps": 0, "fell": 0, "low_reward": 0, "non_finite": 2}
    assert summary["non_finite_episodes"] == 2 and summary["mean_step_tracking_reward"] == 0.0


def test_sim2sim_counts_a_refused_torque_command_as_non_finite(deployed, monkeypatch, tmp_path):
    """MuJoCo replaces a NaN ctrl by 0 and warns: the state stays finite, the robot would just fall."""
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its warning to MUJOCO_LOG.TXT in the working directory
    monkeypatch.setattr(R.DeployedPolicy, "pd_torque", lambda self, target, pos, vel: np.full(10, np.nan))
    (episode,) = S.run_episodes(
        deployed, [S.EpisodeStart(speed=0.4, phase=0, yaw=0.0)], S.Sim2SimConfig(steps=5)
    )
    assert episode["end"] == "non_finite" and episode["steps"] == 1 and episode["tracking"].tolist() == [0.0]


def test_sim2sim_counts_a_diverged_solve_as_non_finite(deployed, monkeypatch, tmp_path):
    """One Newton iteration makes the shipped expert's simulation diverge within a few control
    steps (or its tracking drop first); MuJoCo flags the huge accelerations but, without its
    auto-reset, goes on with finite absurd values. Those episodes end as non_finite with finite
    figures; four iterations walk on."""
    monkeypatch.chdir(tmp_path)  # MuJoCo's warnings go to MUJOCO_LOG.TXT in the working directory
    starts = S.sample_starts(deployed, 2, seed=0)
    one = S.run_episodes(deployed, starts, S.Sim2SimConfig(steps=40, solver_iterations=1))
    ends = [e["end"] for e in one]
    assert "non_finite" in ends and "max_steps" not in ends  # the other may first drop below min_reward
    summary = S.summarize(one)
    assert summary["non_finite_episodes"] >= 1 and abs(summary["mean_speed"]) < 5.0
    four = S.run_episodes(deployed, starts, S.Sim2SimConfig(steps=40, solver_iterations=4, ls_iterations=8))
    assert [e["end"] for e in four] == ["max_steps"] * 2
    assert (
        S.load_model(deployed, S.Sim2SimConfig(solver_iterations=2, ls_iterations=4)).opt.ls_iterations == 4
    )
