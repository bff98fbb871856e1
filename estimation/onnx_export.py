"""A trained LSTM model directory as a single-step ONNX graph, for C++/C#/JS control loops.

    export_onnx("runs/model", "roll.onnx")        # writes roll.onnx and roll.json

The graph is one 40 Hz update of `estimation.lstm.LSTMEstimator`, with the recurrent state
passed in and out (B insertions, K ensemble members, H hidden units; float32):

    inputs   features (B, 8)       X = [p/z_max, η, sin α, cos α] (see the JSON's `features`)
             h, c     (K, B, H)    the state; zeros at the first sample of an insertion
    outputs  sincos   (B, 2)       ensemble mean of (sin θ, cos θ)
             h_out, c_out (K, B, H) the state for the next sample
             member_sincos (K, B, 2) each member's output (its spread is a confidence)

The caller computes θ̃ = atan2(sin, cos) and unwraps it along the insertion, the first
value onto α's branch, exactly as `LSTMEstimator.update` does.

Why onnx.helper and not torch.onnx.export: the graph is built from the safetensors weights
alone, so exporting needs neither torch nor onnxscript (torch 2.13's default dynamo
exporter needs the latter), it is deterministic (the same model gives the same bytes), and
the operator set is the plain one (MatMul, Add, Split, Sigmoid, Tanh, Mul, ReduceMean) that
every runtime implements. tests/estimation/test_onnx_export.py checks it in onnxruntime
against the numpy online step over whole insertions.

The sidecar JSON (FILE with the suffix .json) holds the feature definition and z_max, the
target definition, the input/output names and shapes, the opset, the architecture and the
SHA-256 of the source model's config.json and weights.safetensors.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np

from estimation.lstm import FEATURE_SPEC, N_FEATURES, N_OUTPUTS, TARGET_SPEC

OPSET = 17
"""ONNX opset of the graph (ReduceMean's axes are an attribute up to 17; onnxruntime ≥ 1.13)."""
EXPORT_SCHEMA = "needle-mj/onnx-estimator/1"
INPUTS = ("features", "h", "c")
OUTPUTS = ("sincos", "h_out", "c_out", "member_sincos")
_GRAPH_NAME = "needle_mj_lstm_step"


def model_fingerprint(model_dir: str | Path) -> str:
    """SHA-256 over the source model's config.json and weights.safetensors (what fixes the graph)."""
    from estimation.modeldir import CONFIG_FILE, WEIGHTS_FILE

    h = hashlib.sha256()
    for name in (CONFIG_FILE, WEIGHTS_FILE):
        h.update(name.encode())
        h.update((Path(model_dir) / name).read_bytes())
    return h.hexdigest()


def build_graph(arch, members) -> "onnx.ModelProto":  # noqa: F821
    """The single-step ModelProto for an `Architecture` and its K members' float32 weights
    (dicts under the names of `estimation.lstm.weight_shapes`, PyTorch gate order i, f, g, o)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    K, H = arch.n_members, arch.hidden_size
    st = lambda k: np.stack([np.asarray(m[k], dtype=np.float32) for m in members])  # noqa: E731
    inits = [
        numpy_helper.from_array(np.ascontiguousarray(np.swapaxes(st("lstm.weight_ih"), 1, 2)), "Wx_t"),   # (K, 8, 4H)
        numpy_helper.from_array(np.ascontiguousarray(np.swapaxes(st("lstm.weight_hh"), 1, 2)), "Wh_t"),   # (K, H, 4H)
        numpy_helper.from_array((st("lstm.bias_ih") + st("lstm.bias_hh"))[:, None, :], "b_gates"),        # (K, 1, 4H)
        numpy_helper.from_array(np.ascontiguousarray(np.swapaxes(st("fc.weight"), 1, 2)), "W1_t"),        # (K, H, F)
        numpy_helper.from_array(st("fc.bias")[:, None, :], "b1"),                                         # (K, 1, F)
        numpy_helper.from_array(np.ascontiguousarray(np.swapaxes(st("out.weight"), 1, 2)), "W2_t"),       # (K, F, 2)
        numpy_helper.from_array(st("out.bias")[:, None, :], "b2"),                                        # (K, 1, 2)
        numpy_helper.from_array(np.array([H, H, H, H], dtype=np.int64), "gate_split"),
    ]
    N = helper.make_node
    nodes = [
        # x (B, 8) broadcasts against (K, 8, 4H): one product per member
        N("MatMul", ["features", "Wx_t"], ["zx"]),
        N("MatMul", ["h", "Wh_t"], ["zh"]),
        N("Add", ["zx", "zh"], ["z0"]),
        N("Add", ["z0", "b_gates"], ["z"]),
        N("Split", ["z", "gate_split"], ["zi", "zf", "zg", "zo"], axis=2),
        N("Sigmoid", ["zi"], ["gi"]),
        N("Sigmoid", ["zf"], ["gf"]),
        N("Tanh", ["zg"], ["gg"]),
        N("Sigmoid", ["zo"], ["go"]),
        N("Mul", ["gf", "c"], ["fc_"]),
        N("Mul", ["gi", "gg"], ["ig"]),
        N("Add", ["fc_", "ig"], ["c_out"]),
        N("Tanh", ["c_out"], ["tc"]),
        N("Mul", ["go", "tc"], ["h_out"]),
        N("MatMul", ["h_out", "W1_t"], ["a0"]),
        N("Add", ["a0", "b1"], ["a1"]),
    ]
    act = {"none": None, "tanh": "Tanh", "relu": "Relu"}[arch.fc_activation]
    a = "a1"
    if act is not None:
        nodes.append(N(act, ["a1"], ["a2"]))
        a = "a2"
    nodes += [
        N("MatMul", [a, "W2_t"], ["y0"]),
        N("Add", ["y0", "b2"], ["member_sincos"]),
        N("ReduceMean", ["member_sincos"], ["sincos"], axes=[0], keepdims=0),
    ]
    f32 = TensorProto.FLOAT
    graph = helper.make_graph(
        nodes,
        _GRAPH_NAME,
        inputs=[
            helper.make_tensor_value_info("features", f32, ["B", N_FEATURES]),
            helper.make_tensor_value_info("h", f32, [K, "B", H]),
            helper.make_tensor_value_info("c", f32, [K, "B", H]),
        ],
        outputs=[
            helper.make_tensor_value_info("sincos", f32, ["B", N_OUTPUTS]),
            helper.make_tensor_value_info("h_out", f32, [K, "B", H]),
            helper.make_tensor_value_info("c_out", f32, [K, "B", H]),
            helper.make_tensor_value_info("member_sincos", f32, [K, "B", N_OUTPUTS]),
        ],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="needle-mj")
    model.ir_version = 8  # readable by onnxruntime ≥ 1.10
    onnx.checker.check_model(model, full_check=True)
    return model


def sidecar(arch, source: str | Path | None, fingerprint: str | None) -> dict[str, Any]:
    """The JSON written beside the graph."""
    K, H = arch.n_members, arch.hidden_size
    return {
        "schema_version": EXPORT_SCHEMA,
        "opset": OPSET,
        "dtype": "float32",
        "features": FEATURE_SPEC,
        "z_max_m": FEATURE_SPEC["z_max_m"],
        "target": TARGET_SPEC,
        "architecture": arch.model_dump(mode="json"),
        "inputs": {"features": ["B", N_FEATURES], "h": [K, "B", H], "c": [K, "B", H]},
        "outputs": {"sincos": ["B", N_OUTPUTS], "h_out": [K, "B", H], "c_out": [K, "B", H],
                    "member_sincos": [K, "B", N_OUTPUTS]},
        "state_init": "h = c = 0 at the first sample of an insertion",
        "postprocess": "theta = atan2(sincos[:, 0], sincos[:, 1]), unwrapped along the insertion; the first value on alpha's branch",
        "rate_hz": 40.0,
        "source_model": None if source is None else str(source),
        "source_model_sha256": fingerprint,
    }


def sidecar_path(out: str | Path) -> Path:
    return Path(out).with_suffix(".json")


def export_onnx(model_dir: str | Path, out: str | Path) -> tuple[Path, Path]:
    """Validate `model_dir` (estimation.modeldir: ModelDirError, one line) and write the graph
    to `out` and its JSON to `out` with the suffix .json, each atomically. Returns both paths."""
    from estimation.modeldir import load_model_dir
    from needle_mj.io import write_bytes_atomic, write_json_atomic

    out = Path(out)
    if out.suffix.lower() == ".json":
        raise ValueError(f"--out {out} would be overwritten by its own JSON sidecar; name it FILE.onnx")
    if out.is_dir() and not out.is_symlink():
        raise ValueError(f"--out {out} is a directory; give a file name such as model.onnx")
    if not out.parent.is_dir():
        raise ValueError(f"the directory of --out {out} does not exist")
    check_export_out(out)
    bundle = load_model_dir(model_dir)
    model = build_graph(bundle.architecture, bundle.members)
    meta = sidecar(bundle.architecture, model_dir, model_fingerprint(model_dir))
    check_export_out(out)  # again, just before writing: the build took a while
    write_bytes_atomic(out, model.SerializeToString())
    js = sidecar_path(out)
    write_json_atomic(js, meta)
    return out, js


MAX_GRAPH_BYTES = 256 << 20
"""An existing --out larger than this is not read to see whether export wrote it (a 64-member
ensemble of 1024 units is about 1 GiB; the paper's network is 40 KiB)."""


def check_export_out(out: Path) -> None:
    """needle_mj.io's rule for the graph and its sidecar: each may be replaced only if
    export wrote it (a graph needle-mj produced, a sidecar of our schema), and neither is
    a symbolic link. Raises OutputError (one line)."""
    from needle_mj.io import check_output_path

    check_output_path(out, kind="file", ours=_not_our_graph)
    check_output_path(sidecar_path(out), "the sidecar", kind="file", ours=_not_our_sidecar)


_NOT_OURS = "exists and was not written by needle-mj export"


def _not_our_graph(p: Path) -> str | None:
    import onnx

    if p.stat().st_size > MAX_GRAPH_BYTES:
        return _NOT_OURS
    try:
        m = onnx.load_model_from_string(p.read_bytes())
    except Exception:  # whatever the parser makes of a foreign file, it is not ours
        return _NOT_OURS
    return None if (m.producer_name, m.graph.name) == ("needle-mj", _GRAPH_NAME) else _NOT_OURS


def _not_our_sidecar(p: Path) -> str | None:
    import json

    try:
        ok = json.loads(p.read_bytes()).get("schema_version") == EXPORT_SCHEMA
    except (OSError, ValueError, AttributeError):
        ok = False
    return None if ok else _NOT_OURS


class OnnxStep:
    """The exported graph in onnxruntime, one sample at a time (a reference runner and what
    the latency benchmark times). step(x (B, 8)) → (B, 2), carrying (h, c)."""

    def __init__(self, path: str | Path, threads: int = 1):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        shape = self.session.get_inputs()[1].shape
        self.K, self.H = int(shape[0]), int(shape[2])
        self.reset(1)

    def reset(self, batch: int) -> None:
        self.h = np.zeros((self.K, batch, self.H), dtype=np.float32)
        self.c = np.zeros((self.K, batch, self.H), dtype=np.float32)

    def step(self, x: np.ndarray) -> np.ndarray:
        y, self.h, self.c, _ = self.session.run(
            None, {"features": np.asarray(x, dtype=np.float32).reshape(-1, N_FEATURES), "h": self.h, "c": self.c}
        )
        return y


__all__ = ["EXPORT_SCHEMA", "INPUTS", "OPSET", "OUTPUTS", "OnnxStep", "build_graph", "export_onnx", "model_fingerprint",
           "sidecar", "sidecar_path"]
