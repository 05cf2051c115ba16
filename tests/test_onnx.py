"""ONNX export (dass_mjx.onnx_export, experiments.export --format onnx): the graph run in
onnxruntime gives the numpy runtime's network output, carries its metadata, passes onnx.checker,
and the export refuses to overwrite its policy or to run without the onnx extra."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np
import pytest

onnx = pytest.importorskip("onnx", reason='the onnx extra: pip install -e ".[onnx]"')
ort = pytest.importorskip("onnxruntime", reason='the onnx extra: pip install -e ".[onnx]"')

import cassie_model as cm  # noqa: E402 (after the importorskips)
from dass_mjx import export, networks, onnx_export  # noqa: E402 (after the importorskips)
from dass_mjx import runtime as R  # noqa: E402 (after the importorskips)
from experiments import export as export_cli  # noqa: E402 (after the importorskips)

EXPERT = Path(__file__).resolve().parent.parent / "dass_mjx" / "data" / "experts" / "in_place.npz"
RANDOM_HIDDEN = (48, 24, 16)  # another width and depth than the experts' (256, 256)


def _random_policy_file(path, seed=3):
    rng = np.random.default_rng(seed)
    obs = (rng.normal(size=(256, R.OBS_SIZE)) * rng.uniform(0.1, 5.0, size=R.OBS_SIZE)).astype(np.float32)
    actor = networks.actor_net(RANDOM_HIDDEN).init(jax.random.PRNGKey(seed), jp.zeros((1, R.OBS_SIZE)))
    policy = networks.Policy(actor, networks.fitted_normalizer(obs), jp.full((10,), -2.0), RANDOM_HIDDEN)
    return networks.save_policy(path, policy, {"command": "tests/test_onnx.py"})


@pytest.fixture(scope="module", params=["expert", "random"])
def exported(request, tmp_path_factory):
    """(policy file, ONNX file, the numpy runtime's DeployedPolicy of the same policy)."""
    folder = tmp_path_factory.mktemp(request.param)
    policy = EXPERT if request.param == "expert" else _random_policy_file(folder / "random.npz")
    onnx_path = folder / "policy.onnx"
    summary = export_cli.main(export_cli.Args(policy=policy, out=onnx_path, format="onnx"))
    assert summary["max_abs_diff_vs_numpy_runtime"] < 1e-5 and summary["out"] == str(onnx_path)
    deployed = R.DeployedPolicy.load(export.export_policy(policy, folder / "policy.deploy.npz"))
    return policy, onnx_path, deployed


def _observations(deployed, n=64, seed=0):
    """Half around the normalizer's mean, half far outside the +-clip (z up to about +-100)."""
    rng = np.random.default_rng(seed)
    far = np.r_[np.ones(n // 2), 40 * np.ones(n - n // 2)][:, None]
    obs = deployed.obs_mean + deployed.obs_std * rng.normal(size=(n, R.OBS_SIZE)) * far
    z = np.abs((obs - deployed.obs_mean) / deployed.obs_std)
    assert (z[: n // 2] < deployed.obs_clip).mean() > 0.99 and (z[n // 2 :] > deployed.obs_clip).mean() > 0.7
    return obs.astype(np.float32)


def _session(path):
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def test_onnx_matches_the_numpy_runtime(exported):
    _, onnx_path, deployed = exported
    obs = _observations(deployed)
    got = _session(onnx_path).run(["action"], {"obs": obs})[0]
    expected = np.stack([deployed.mean_action(o) for o in obs])
    assert got.shape == (len(obs), R.ACTION_SIZE) and got.dtype == np.float32
    np.testing.assert_allclose(got, expected, atol=1e-5, rtol=0)
    assert np.abs(expected).max() > 0.5  # the outputs are not all near zero: the comparison means something
    unclipped = (obs - deployed.obs_mean) / deployed.obs_std  # the clip acts on the far half
    for i, (w, b) in enumerate(deployed.layers):
        unclipped = unclipped @ w + b
        unclipped = np.maximum(unclipped, 0) if i < len(deployed.layers) - 1 else np.tanh(unclipped)
    assert np.abs(unclipped - got)[len(obs) // 2 :].max() > 1e-2
    one = _session(onnx_path).run(["action"], {"obs": obs[:1]})[0]  # dynamic batch: one robot at a time
    np.testing.assert_allclose(one[0], expected[0], atol=1e-5, rtol=0)


def test_graph_io_metadata_and_checker(exported):
    policy, onnx_path, deployed = exported
    model = onnx.load(str(onnx_path))
    onnx.checker.check_model(model, full_check=True)
    assert [i.name for i in model.graph.input] == ["obs"] and [o.name for o in model.graph.output] == [
        "action"
    ]

    def dims(v):
        return [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]

    assert dims(model.graph.input[0]) == ["batch", 85] and dims(model.graph.output[0]) == ["batch", 10]
    assert model.opset_import[0].version == onnx_export.OPSET and model.ir_version == onnx_export.IR_VERSION
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta == onnx_export.read_metadata(onnx_path)
    _, header = networks.load_policy(policy)
    assert meta["schema"] == "dass-mjx-onnx/1" and meta["obs_size"] == "85" and meta["action_size"] == "10"
    assert meta["policy_checksum"] == header["checksum"] == deployed.header["source"]["policy_checksum"]
    assert meta["policy_schema"] == header["schema"] and meta["policy_file"] == Path(policy).name
    assert meta["obs_layout"] == R.OBS_LAYOUT and meta["action_layout"] == R.ACTION_LAYOUT
    assert json.loads(meta["obs_blocks"]) == deployed.header["obs_blocks"] == [list(b) for b in cm.OBS_BLOCKS]
    assert float(meta["obs_clip"]) == deployed.obs_clip and json.loads(meta["hidden"]) == list(
        header["hidden"]
    )
    assert (meta["input"], meta["output"]) == ("obs", "action")


def test_documented_caller_loop_gives_the_runtime_pd_targets(exported):
    """docs/deployment.md: observation and mirroring from the runtime, the action from ONNX, then
    unmirror and add the next phase's reference motor positions: the runtime's pd_targets."""
    _, onnx_path, deployed = exported
    session, rng, g = _session(onnx_path), np.random.default_rng(1), deployed.gaits[0]
    motors = deployed.tables["motor_qpos"]
    for phase in (0, 13, 14, 27):  # both halves of the cycle; 27 -> 0 wraps
        qpos = g.qpos[phase] + 0.05 * rng.normal(size=g.qpos.shape[1])
        qpos[3:7] /= np.linalg.norm(qpos[3:7])
        qvel, accel = rng.normal(size=g.qvel.shape[1]), 3.0 * rng.normal(size=3)
        yaw, speed, cycle, origin = 0.7, g.design_speed, 2, np.array([0.3, -0.1])
        obs = deployed.observation(qpos, qvel, accel, phase, cycle, yaw, origin, speed)
        action = session.run(["action"], {"obs": obs[None].astype(np.float32)})[0][0]
        nxt, ncycle = deployed.next_phase(phase, cycle)
        target = (
            deployed.unmirror_action(action, phase)
            + deployed.reference_state(speed, nxt, ncycle, yaw, origin)[0][motors]
        )
        expected = deployed.pd_targets(qpos, qvel, accel, phase, cycle, yaw, origin, speed)
        np.testing.assert_allclose(target, expected, atol=1e-5, rtol=0)


def test_export_refuses_to_overwrite_its_policy(tmp_path):
    policy = tmp_path / "in_place.npz"
    policy.write_bytes(EXPERT.read_bytes())
    before = policy.read_bytes()
    with pytest.raises(SystemExit, match=r"--out .*in_place.npz is the file given as --policy"):
        export_cli.main(export_cli.Args(policy=policy, out=tmp_path / "." / "in_place.npz", format="onnx"))
    with pytest.raises(ValueError, match="would replace the policy file it reads"):
        onnx_export.export_onnx(policy, policy)
    assert policy.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["in_place.npz"]


def test_missing_onnx_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx now raises ImportError
    with pytest.raises(SystemExit, match=r'pip install -e "\.\[onnx\]"'):
        export_cli.main(export_cli.Args(policy=EXPERT, out=tmp_path / "p.onnx", format="onnx"))
    assert list(tmp_path.iterdir()) == []


def test_importing_the_exporters_needs_no_onnx():
    code = (
        "import sys; sys.modules['onnx'] = None; sys.modules['onnxruntime'] = None\n"
        "import dass_mjx, dass_mjx.onnx_export, experiments.export"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parent.parent)
