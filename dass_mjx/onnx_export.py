"""Export a policy's network to ONNX, beside the numpy deployment file (dass_mjx.export).

    python -m experiments.export --policy P.npz --out P.onnx --format onnx

What the ONNX graph covers: exactly DeployedPolicy.mean_action of dass_mjx.runtime, for a batch.

    input  "obs"    float32 [batch, 85]  the raw observation (cassie-obs/1), already mirrored in the
                                         second half cycle, as DeployedPolicy.observation returns it
    output "action" float32 [batch, 10]  tanh(MLP(clip((obs - obs_mean) / obs_std, -10, 10)))
                                         * action_scale, in the policy's (possibly mirrored) frame

    graph: Sub(obs_mean) -> Div(obs_std) -> Clip(-obs_clip, obs_clip)
           -> [MatMul -> Add -> Relu] per hidden layer -> MatMul -> Add -> Tanh -> Mul(action_scale)

The weights, normalizer and action scale are the very arrays the numpy deployment file holds
(dass_mjx.export.network_arrays), in float32, and the ops are the runtime's in its order, so both
give the same action to float32 rounding (tests/test_onnx.py: 1e-5).

What the caller still does, outside the graph (DeployedPolicy of the deployment file does it in
numpy): check the inputs (the graph passes NaN and inf through; the runtime raises
ObservationError), build the 85-number observation (heading frame, reference at the next phase),
mirror it in the second half cycle, mirror the action back (unmirror_action), add the next
phase's reference motor positions to get PD targets, advance the phase clock, and run the PD law
at the servo rate (pd_torque). The ONNX file holds no gaits, mirror tables or gains.

metadata_props (all strings): schema (dass-mjx-onnx/1), obs_size, action_size, obs_layout,
obs_blocks (JSON [[name, size], ...], cassie_model.policy_layout's), action_layout, obs_clip, hidden
(JSON), input, output, covers, policy_file, policy_schema and policy_checksum (the source policy's;
a deployment file of the same policy holds the same checksum in header.source.policy_checksum), and
the exporter's versions.

The onnx package is an optional extra (pip install -e ".[onnx]"); it is imported only inside the
functions here, so importing dass_mjx never needs it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

ONNX_SCHEMA = "dass-mjx-onnx/1"
INPUT_NAME = "obs"
OUTPUT_NAME = "action"
# Opset 17 / IR version 8 (onnx 1.12): old enough for the onnxruntime builds of robot computers
# (any onnxruntime >= 1.12 reads it), new enough for every op used here.
OPSET = 17
IR_VERSION = 8
COVERS = (
    "DeployedPolicy.mean_action: z-score with obs_mean/obs_std, clip to +-obs_clip, relu MLP, tanh, "
    "times action_scale; the caller builds and mirrors the observation, unmirrors the action and adds "
    "the reference motor positions (dass_mjx.runtime)"
)
INSTALL_HINT = 'pip install -e ".[onnx]"'


def _import_onnx():
    try:
        import onnx
        from onnx import helper, numpy_helper
    except ImportError as err:
        raise ImportError(
            f"ONNX export needs the optional onnx package: {INSTALL_HINT} "
            f"(or pip install onnx onnxruntime); {type(err).__name__}: {err}"
        ) from err
    return onnx, helper, numpy_helper


def build_model(
    net_arrays: dict[str, np.ndarray], num_layers: int, obs_clip: float, metadata: dict[str, str]
):
    """The onnx.ModelProto of the runtime's network for arrays named as in the deployment file
    (layer_i/weight (in, out), layer_i/bias, obs_mean, obs_std, action_scale); checked with
    onnx.checker (full check, shape inference included) before it is returned."""
    onnx, helper, numpy_helper = _import_onnx()

    def f32(a):
        return np.ascontiguousarray(a, dtype=np.float32)

    obs_size = int(net_arrays["obs_mean"].shape[0])
    action_size = int(net_arrays["action_scale"].shape[0])
    inits = [numpy_helper.from_array(f32(net_arrays[k]), k) for k in ("obs_mean", "obs_std", "action_scale")]
    inits += [
        numpy_helper.from_array(np.float32(-obs_clip), "clip_min"),
        numpy_helper.from_array(np.float32(obs_clip), "clip_max"),
    ]
    nodes = [
        helper.make_node("Sub", [INPUT_NAME, "obs_mean"], ["centered"], name="normalize/sub"),
        helper.make_node("Div", ["centered", "obs_std"], ["z"], name="normalize/div"),
        helper.make_node("Clip", ["z", "clip_min", "clip_max"], ["x_0"], name="normalize/clip"),
    ]
    x = "x_0"
    for i in range(num_layers):
        w, b = f"layer_{i}/weight", f"layer_{i}/bias"
        inits += [numpy_helper.from_array(f32(net_arrays[name]), name) for name in (w, b)]
        nodes += [
            helper.make_node("MatMul", [x, w], [f"layer_{i}/matmul"], name=f"layer_{i}/matmul"),
            helper.make_node("Add", [f"layer_{i}/matmul", b], [f"layer_{i}/pre"], name=f"layer_{i}/add"),
        ]
        last = i == num_layers - 1
        x = "tanh" if last else f"x_{i + 1}"
        nodes.append(
            helper.make_node(
                "Tanh" if last else "Relu",
                [f"layer_{i}/pre"],
                [x],
                name=f"layer_{i}/{'tanh' if last else 'relu'}",
            )
        )
    nodes.append(helper.make_node("Mul", [x, "action_scale"], [OUTPUT_NAME], name="action_scale/mul"))
    obs_doc = (
        f"raw observation ({metadata.get('obs_layout', '')}), mirrored by the caller in the second half cycle"
    )
    action_doc = (
        f"mean action ({metadata.get('action_layout', '')}) in the observation's (possibly mirrored) frame"
    )
    graph = helper.make_graph(
        nodes,
        "dass_mjx_policy",
        [helper.make_tensor_value_info(INPUT_NAME, onnx.TensorProto.FLOAT, ["batch", obs_size], obs_doc)],
        [
            helper.make_tensor_value_info(
                OUTPUT_NAME, onnx.TensorProto.FLOAT, ["batch", action_size], action_doc
            )
        ],
        initializer=inits,
        doc_string=COVERS,
    )
    model = helper.make_model(
        graph,
        producer_name="dass-mjx",
        producer_version=metadata.get("project") or "",
        ir_version=IR_VERSION,
        opset_imports=[helper.make_opsetid("", OPSET)],
        doc_string="dass-mjx Cassie policy network: " + COVERS,
    )
    helper.set_model_props(model, {k: str(v) for k, v in metadata.items()})
    onnx.checker.check_model(model, full_check=True)
    return model


def export_onnx(policy_path, out_path) -> Path:
    """Read a networks.Policy file and write the ONNX model of its network atomically; returns the
    path written. Refuses out_path == policy_path (ValueError) and a policy of another obs/action
    size than the runtime's (networks.PolicyFileError)."""
    if Path(out_path).resolve() == Path(policy_path).resolve():
        raise ValueError(
            f"export to {out_path} would replace the policy file it reads; write to another path"
        )
    _import_onnx()  # fail before loading JAX and the policy when the extra is missing
    from cassie_model import policy_layout as layout
    from dass_mjx import export, networks

    policy, policy_header = networks.load_policy(policy_path)
    sizes = (policy_header.get("obs_size"), policy_header.get("action_size"))
    if sizes != (layout.OBS_SIZE, layout.ACTION_SIZE):
        raise networks.PolicyFileError(
            f"{policy_path}: obs/action size {policy_header.get('obs_size')}/"
            f"{policy_header.get('action_size')}, expected {layout.OBS_SIZE}/"
            f"{layout.ACTION_SIZE}"
        )
    net_arrays, net_info = export.network_arrays(policy)  # the deployment file's arrays, one source
    obs_clip = float(policy_header.get("obs_clip", networks.OBS_CLIP))
    metadata = {
        "schema": ONNX_SCHEMA,
        "obs_size": layout.OBS_SIZE,
        "action_size": layout.ACTION_SIZE,
        "obs_layout": layout.OBS_LAYOUT,
        "obs_blocks": json.dumps(layout.obs_blocks_record()),
        "action_layout": layout.ACTION_LAYOUT,
        "obs_clip": repr(obs_clip),
        "hidden": json.dumps(net_info["hidden"]),
        "input": INPUT_NAME,
        "output": OUTPUT_NAME,
        "covers": COVERS,
        "policy_file": Path(policy_path).name,
        "policy_schema": policy_header["schema"],
        "policy_checksum": policy_header["checksum"],
        "project": export._version("dass-mjx") or "",
        "onnx": export._version("onnx") or "",
        "numpy": np.__version__,
    }
    model = build_model(net_arrays, net_info["num_layers"], obs_clip, metadata)
    from dass_mjx import provenance

    return provenance.write_bytes_atomic(out_path, model.SerializeToString())


def read_metadata(path) -> dict[str, str]:
    """The metadata_props of an ONNX file, after onnx.checker passes on it."""
    onnx, _, _ = _import_onnx()
    model = onnx.load(str(path))
    onnx.checker.check_model(model, full_check=True)
    return {p.key: p.value for p in model.metadata_props}


def numpy_network(policy_path):
    """The numpy runtime's network of a policy file (a runtime.DeployedPolicy holding the network
    alone, no gaits or tables: only mean_action may be called), to check an ONNX export against."""
    from dass_mjx import export, networks, runtime

    policy, policy_header = networks.load_policy(policy_path)
    arrays, info = export.network_arrays(policy)
    layers = [(arrays[f"layer_{i}/weight"], arrays[f"layer_{i}/bias"]) for i in range(info["num_layers"])]
    obs_clip = float(policy_header.get("obs_clip", networks.OBS_CLIP))
    return runtime.DeployedPolicy(
        {"network": info},
        layers,
        arrays["obs_mean"],
        arrays["obs_std"],
        obs_clip,
        arrays["action_scale"],
        gaits=[],
        tables={},
    )


def max_difference(onnx_path, net, observations) -> float | None:
    """Largest |ONNX action - net.mean_action| over observations (n, 85), net a runtime
    DeployedPolicy (numpy_network); None when onnxruntime is not installed."""
    try:
        import onnxruntime
    except ImportError:
        return None
    session = onnxruntime.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    obs = np.asarray(observations, np.float32)
    got = session.run([OUTPUT_NAME], {INPUT_NAME: obs})[0]
    expected = np.stack([net.mean_action(o) for o in obs])
    return float(np.max(np.abs(got - expected)))
