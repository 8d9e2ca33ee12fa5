"""Test vectors: short signals with the columns and frames the server must reproduce.

Columns come from features.py (numpy, float64); frames from window.onnx under
onnxruntime, frame by frame with the state carried, the reference path. The server's
tests feed the same samples and compare (columns within 1e-4, frames within 1e-4).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import features


def signals(rng: np.random.Generator, speech: np.ndarray | None) -> dict[str, np.ndarray]:
    sr = features.SAMPLE_RATE
    t = np.arange(int(0.4 * sr)) / sr
    chirp = 0.5 * np.sin(2 * np.pi * (100 * t + 0.5 * (8000 - 100) / 0.4 * t**2)) * np.minimum(1, t / 0.05)
    n = int(0.37 * sr)  # not a whole number of frames: the last one is partial
    bursts = np.zeros(n)
    for start in (0.03, 0.15, 0.27):
        a, b = int(start * sr), int((start + 0.06) * sr)
        bursts[a:b] = rng.standard_normal(b - a) * 0.2
    out = {"chirp": chirp, "bursts": bursts}
    if speech is not None:
        out["speech"] = speech[: int(0.6 * sr)]
    return {k: np.clip(np.round(v * 32767), -32768, 32767).astype(np.int16) for k, v in out.items()}


def make(model_dir: Path, speech: np.ndarray | None, fps: float = 30.0, seed: int = 0, columns_kept: int = 48) -> dict:
    import onnxruntime as ort

    manifest = json.loads((model_dir / "manifest.json").read_text())
    s = manifest["state_size"]
    cfg = features.FeatureConfig.from_manifest(manifest["features"])
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    win = ort.InferenceSession(str(model_dir / "window.onnx"), opts, providers=["CPUExecutionProvider"])
    result = {"fps": fps, "sample_rate": features.SAMPLE_RATE, "model": manifest["name"], "signals": []}
    for name, pcm in signals(np.random.default_rng(seed), speech).items():
        x = pcm.astype(np.float64) / 32768.0
        frames = features.frame_count(len(x), features.SAMPLE_RATE, fps)
        windows = features.frame_windows(x.astype(np.float32), fps, frames, cfg,
                                         look_ahead_samples=int(manifest.get("look_ahead_samples", 0)))
        state = np.zeros((1, s), np.float32)
        outs = []
        for f in range(frames):
            feeds = {"spectrogram": windows[f : f + 1]}
            if s:
                feeds["state"] = state
            r = win.run(None, feeds)
            if s:
                state = r[2]
            outs.append({"rotation": r[0][0].tolist(), "expression": r[1][0].tolist()})
        cols = features.columns(x, 1, columns_kept, cfg)
        result["signals"].append({
            "name": name,
            "samples_s16": pcm.tolist(),
            "frames": frames,
            "columns": {"first": 1, "values": cols.tolist()},
            "expected": outs,
        })
    return result


def write(model_dir: Path, speech: np.ndarray | None) -> Path:
    path = model_dir / "test_vectors.json"
    path.write_text(json.dumps(make(model_dir, speech)))
    return path
