"""A model whose manifest asks for per-session normalisation of the log spectrum
(MODELS.md, "Normalisation"): the server's frames, through `animate` and through gRPC,
match the training code's reference (features.py's normalised columns, window.onnx under
onnxruntime) within 1e-4, at 30 fps and at 10 fps (where frames skip columns that must
still move the running mean), and differ from the same graphs without normalisation."""

import json
import shutil
import subprocess
import wave

import numpy as np
import pytest

from conftest import BIN, ROOT, spawn_server, stop_server
from facestream_train import features, vectors

NAME = "normalised-test"


@pytest.fixture(scope="module")
def normalised_model(tmp_path_factory):
    """The default model's graphs with a normalisation whose prior sits 6 dB under the
    test speech and whose prior weight is short, so it moves the columns a lot and its
    step reaches `max_columns` within the test vectors' signals."""
    speech = vectors.signals(np.random.default_rng(0), _speech())["speech"] / 32768.0
    prior = tuple(v - 6.0 for v in features.speech_mean_db([speech]))
    folder = tmp_path_factory.mktemp("models") / NAME
    shutil.copytree(ROOT / "models" / "default", folder, ignore=shutil.ignore_patterns("test_vectors.json"))
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["name"] = NAME
    # Another model: the default's bfloat16 measurement is not this one's, so it runs in f32.
    manifest.pop("reduced_precision", None)
    norm = features.Normalisation(prior_db=prior, prior_columns=20.0, max_columns=60.0)
    manifest["features"] = features.DEFAULT.with_normalisation(norm).to_manifest()
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return folder


def _speech():
    raw = subprocess.run(["espeak-ng", "--stdout", "Where were you when the lights went out?"],
                         check=True, capture_output=True).stdout
    import io
    with wave.open(io.BytesIO(raw)) as w:
        x = np.frombuffer(w.readframes(w.getnframes()), "<i2") / 32768.0
        from facestream_train import corpus
        return corpus.to_44k(x, w.getframerate())


def _wav(path, samples_s16):
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(44100)
        w.writeframes(np.asarray(samples_s16, "<i2").tobytes())


def _worst(frames, expected):
    worst = 0.0
    for f, e in zip(frames, expected):
        worst = max(worst, np.abs(np.asarray(f["weights"]) - e["expression"]).max(),
                    np.abs(np.asarray([f["rotation"][k] for k in "xyz"]) - e["rotation"]).max())
    return worst


def _animate(model_dir, wav, fps, model):
    out = wav.with_suffix(f".{model}.{fps}.json")
    subprocess.run([str(BIN), "animate", str(wav), "-o", str(out), "--fps", str(fps),
                    "--models", f"{ROOT / 'models' / 'default'},{model_dir}", "--model", model],
                   check=True, capture_output=True, timeout=120)
    return json.loads(out.read_text())["frames"]


@pytest.mark.parametrize("fps", [30.0, 10.0])
def test_animate_matches_the_training_codes_normalised_frames(normalised_model, tmp_path, fps):
    ref = vectors.make(normalised_model, _speech(), fps=fps)
    assert {s["name"] for s in ref["signals"]} == {"chirp", "bursts", "speech"}
    for s in ref["signals"]:
        wav = tmp_path / f"{s['name']}.wav"
        _wav(wav, s["samples_s16"])
        frames = _animate(normalised_model, wav, fps, NAME)
        assert len(frames) == s["frames"]
        worst = _worst(frames, s["expected"])
        assert worst < 1e-4, f"{s['name']} at {fps} fps: frames differ from the reference by {worst}"
        plain = _animate(normalised_model, wav, fps, "default")
        if s["name"] == "speech":
            # The normalisation moves the speech's columns by up to 6 dB: the face must show it.
            moved = _worst(plain, s["expected"])
            assert moved > 1e-2, f"the default model's frames are within {moved} of the normalised ones"


def test_grpc_streams_the_normalised_frames(normalised_model, pb):
    import grpc
    facestream_pb2, facestream_pb2_grpc = pb
    ref = vectors.make(normalised_model, _speech(), fps=30.0)
    speech = next(s for s in ref["signals"] if s["name"] == "speech")
    pcm = np.asarray(speech["samples_s16"], "<i2").tobytes()
    proc, found = spawn_server(["--models", str(normalised_model), "--max-sessions", "2"], ("grpc",))
    try:
        def requests():
            yield facestream_pb2.AnimateRequest(config=facestream_pb2.SessionConfig(
                sample_rate=44100, encoding=facestream_pb2.AUDIO_ENCODING_PCM_S16LE, model=NAME))
            for i in range(0, len(pcm), 1764):  # 20 ms pieces
                yield facestream_pb2.AnimateRequest(audio=facestream_pb2.AudioChunk(pcm=pcm[i:i + 1764]))
            yield facestream_pb2.AnimateRequest(end=facestream_pb2.EndOfAudio())

        with grpc.insecure_channel(found["grpc"]) as ch:
            responses = list(facestream_pb2_grpc.FaceAnimationStub(ch).Animate(requests(), timeout=60))
    finally:
        stop_server(proc)
    frames = [{"weights": list(r.frame.weights),
               "rotation": {k: getattr(r.frame.rotation, k) for k in "wxyz"}}
              for r in responses if r.WhichOneof("kind") == "frame"]
    assert len(frames) == speech["frames"]
    worst = _worst(frames, speech["expected"])
    assert worst < 1e-4, f"gRPC frames differ from the reference by {worst}"
