"""`articulation --engine`: the server's own engine (`facestream-server animate`) as the
predictor the articulation measures score, so a precision or kernel path of the server is
judged on the same speech as the ONNX graphs. In f32 it gives onnxruntime's frames within
1e-4; with `--bf16` (on a CPU with AVX512-BF16) within 0.02 and not the same; elsewhere
`--bf16` is refused, and the predictor says why."""

import io
import subprocess
import wave

import numpy as np
import pytest

from conftest import BIN, ROOT
from facestream_train import articulation, corpus

MODEL = ROOT / "models" / "default"


def _speech():
    raw = subprocess.run(["espeak-ng", "--stdout", "Bring the blue map to Paul, please."],
                         check=True, capture_output=True).stdout
    with wave.open(io.BytesIO(raw)) as w:
        x = np.frombuffer(w.readframes(w.getnframes()), "<i2") / 32768.0
        return corpus.to_44k(x, w.getframerate()).astype(np.float32)


def _has_bf16() -> bool:
    flags = next((line for line in open("/proc/cpuinfo") if line.startswith("flags")), "").split()
    return "avx512f" in flags and "avx512_bf16" in flags


def test_the_engine_predictor_gives_the_onnx_frames_and_bfloat16_close_to_them():
    audio = _speech()
    frames = int(len(audio) / 44100 * 30)
    reference, _ = articulation.onnx_predictor(MODEL)
    # In f32 (the shipped models run in bfloat16 by default where the CPU has it).
    engine, manifest = articulation.engine_predictor(BIN, MODEL, ["--bf16", "none"])
    assert manifest["name"] == "default"
    want = reference(audio, frames)
    got = engine(audio, frames)
    assert got.shape == want.shape
    assert np.abs(got - want).max() < 1e-4
    bf16, _ = articulation.engine_predictor(BIN, MODEL, ["--bf16", "default"])
    if not _has_bf16():
        print("this CPU has no AVX512-BF16: the predictor must report the refusal")
        with pytest.raises(RuntimeError, match="--bf16 needs"):
            bf16(audio, frames)
        return
    print("this CPU has AVX512-BF16: bfloat16 frames tested")
    low = bf16(audio, frames)
    assert 1e-5 < np.abs(low - want).max() < 0.02


def test_the_bf16_check_measures_drift_as_its_docs_say():
    # Shares of the reference's value, or of 0.1 nearer zero; every *_fraction compared.
    ref = {"speakers": {"closure_fraction": 0.5, "jaw_fraction": 0.02, "frames": 10,
                        "by_speaker": {"a": {"rounding_fraction": 0.4}}}}
    other = {"speakers": {"closure_fraction": 0.51, "jaw_fraction": 0.025, "frames": 99,
                          "by_speaker": {"a": {"rounding_fraction": 0.4}}}}
    worst, where, count = articulation.fraction_drift(ref, other)
    assert count == 3
    assert where == "speakers/jaw_fraction" and abs(worst - 0.05) < 1e-9
    # The test vectors against the engine's own f32 frames: onnxruntime's within 1e-4.
    engine, _ = articulation.engine_predictor(BIN, MODEL, ["--bf16", "none"])
    assert articulation.test_vector_drift(engine, MODEL) < 1e-4
