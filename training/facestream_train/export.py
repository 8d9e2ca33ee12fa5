"""Export a trained FaceNet to the model folder MODELS.md describes, and check it.

The folder holds column.onnx (Conv1-5), frame.onnx (Pool5 onward, with the recurrent state
as an explicit [N,S] input and output), window.onnx (the whole network, the reference) and
manifest.json. The recurrent state is always an input: tract cannot run a GRU whose
initial state is implicit under a symbolic batch axis.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from . import features, rig
from .model import FaceNet, WindowNet, multiply_adds, state_size

FORMAT_VERSION = 1
OPSET = 17


class _FrameGraph(torch.nn.Module):
    def __init__(self, net: FaceNet) -> None:
        super().__init__()
        self.frame = net.frame

    def forward(self, feats, state=None):
        return self.frame(feats, state)


def _export(module, args, path: Path, inputs, outputs, dynamic) -> None:
    torch.onnx.export(
        module, args, str(path), input_names=inputs, output_names=outputs,
        dynamic_axes=dynamic, opset_version=OPSET, dynamo=False, do_constant_folding=True,
    )


def io_names(arch: str) -> dict:
    stateful = state_size(arch) > 0
    state_in = ["state"] if stateful else []
    state_out = ["state_out"] if stateful else []
    return {
        "column": {"inputs": ["spectrogram"], "outputs": ["features"]},
        "frame": {"inputs": ["features"] + state_in, "outputs": ["rotation", "expression"] + state_out},
        "window": {"inputs": ["spectrogram"] + state_in, "outputs": ["rotation", "expression"] + state_out},
    }


def export(net: FaceNet, out_dir: Path, name: str, extra: dict | None = None,
           cfg: features.FeatureConfig = features.DEFAULT) -> dict:
    """Write the three graphs and the manifest (with the features `net` trained on);
    returns the manifest."""
    net = net.eval()
    out_dir.mkdir(parents=True, exist_ok=True)
    arch, s = net.arch, state_size(net.arch)
    names = io_names(arch)
    batch = {0: "N"}
    spec_cols = torch.rand(2, 1, features.BINS, 20)
    _export(net.column, (spec_cols,), out_dir / "column.onnx", names["column"]["inputs"],
            names["column"]["outputs"], {"spectrogram": {0: "N", 3: "C"}, "features": {0: "N", 3: "C"}})
    feats = torch.rand(2, 256, 1, 32)
    spec = torch.rand(2, 1, features.BINS, 32)
    state = torch.zeros(2, s)
    frame_args = (feats, state) if s else (feats,)
    window_args = (spec, state) if s else (spec,)
    dyn = {k: batch for k in names["frame"]["inputs"] + names["frame"]["outputs"]}
    _export(_FrameGraph(net), frame_args, out_dir / "frame.onnx", names["frame"]["inputs"],
            names["frame"]["outputs"], dyn)
    dyn = {k: batch for k in names["window"]["inputs"] + names["window"]["outputs"]}
    _export(WindowNet(net), window_args, out_dir / "window.onnx", names["window"]["inputs"],
            names["window"]["outputs"], dyn)
    manifest = {
        "format_version": FORMAT_VERSION,
        "name": name,
        "architecture": arch,
        "paper": "Pham, Wang, Pavlovic 2018, End-to-end learning for 3D facial animation from speech",
        "features": cfg.to_manifest(),
        "state_size": s,
        "look_ahead_samples": 0,
        "outputs": {
            "rotation": {"parameters": rig.ROTATION_PARAMS, "activation": "tanh",
                         "meaning": "vector part of a unit quaternion; w = sqrt(1 - |v|^2)"},
            "expression": {"rig": "facewarehouse46", "activation": "sigmoid",
                           "channels": rig.FACEWAREHOUSE_46},
        },
        "graphs": {
            "column": {"file": "column.onnx", **names["column"]},
            "frame": {"file": "frame.onnx", **names["frame"]},
            "window": {"file": "window.onnx", **names["window"]},
        },
        "multiply_adds": multiply_adds(),
    }
    if extra:
        manifest.update(extra)
    write_manifest(out_dir, manifest)
    return manifest


def write_manifest(out_dir: Path, manifest: dict) -> None:
    tmp = out_dir / "manifest.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    os.replace(tmp, out_dir / "manifest.json")


def _session(path: Path):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def check(net: FaceNet, out_dir: Path, frames: int = 24, seed: int = 0) -> dict:
    """Parity: onnxruntime column->frame vs window (<= 1e-5) and window vs PyTorch (<= 1e-4).

    Runs a short real signal through all three paths, carrying the state frame by frame.
    """
    net = net.eval()
    rng = np.random.default_rng(seed)
    n = int(frames / 30 * features.SAMPLE_RATE) + 2000
    t = np.arange(n) / features.SAMPLE_RATE
    signal = 0.3 * np.sin(2 * np.pi * 220 * t) * (0.5 + 0.5 * np.sin(2 * np.pi * 3 * t)) + 0.01 * rng.standard_normal(n)
    cols, index = features.utterance_columns(signal, 30.0, frames)
    windows = features.frame_windows(signal, 30.0, frames)
    col_s, frame_s, win_s = (_session(out_dir / g) for g in ("column.onnx", "frame.onnx", "window.onnx"))
    s = state_size(net.arch)
    col_feats = col_s.run(None, {"spectrogram": cols.T[None, None, :, :].astype(np.float32)})[0]
    st_split = np.zeros((1, s), np.float32)
    st_win = np.zeros((1, s), np.float32)
    st_torch = torch.zeros(1, s) if s else None
    split_vs_window = window_vs_torch = 0.0
    for f in range(frames):
        feats = np.ascontiguousarray(col_feats[:, :, :, index[f]])
        a = frame_s.run(None, {"features": feats, **({"state": st_split} if s else {})})
        b = win_s.run(None, {"spectrogram": windows[f : f + 1], **({"state": st_win} if s else {})})
        with torch.no_grad():
            rt, et, st_next = WindowNet(net)(torch.from_numpy(windows[f : f + 1]), st_torch)
        split_vs_window = max(split_vs_window, *(float(np.abs(x - y).max()) for x, y in zip(a, b)))
        window_vs_torch = max(window_vs_torch, float(np.abs(b[0] - rt.numpy()).max()),
                              float(np.abs(b[1] - et.numpy()).max()))
        if s:
            st_split, st_win, st_torch = a[2], b[2], st_next
    result = {"split_vs_window_max_abs": split_vs_window, "onnxruntime_vs_torch_max_abs": window_vs_torch,
              "frames": frames}
    if split_vs_window > 1e-5:
        raise AssertionError(f"column->frame differs from window.onnx by {split_vs_window:.3g} (> 1e-5)")
    if window_vs_torch > 1e-4:
        raise AssertionError(f"onnxruntime differs from PyTorch by {window_vs_torch:.3g} (> 1e-4)")
    return result
