"""ARKit's meaning on every output: real recorded speech (Allison's voicemail prompts)
through the server's ARKit map, as `animate` writes it, as Live Link packets decoded by
pylivelinkface, as NVIDIA's Audio2Face-3D stubs receive it, and as the demo page's own
socket receives it in Chromium: on every frame `mouthClose` (lips closing over the open
jaw) is at most `jawOpen`. The training package's reader of the map gives the server's
ARKit frames from the server's own FaceWarehouse frames."""

import json
import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import grpc
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "training"))
from facestream_train import retarget  # noqa: E402

SERVER = Path(os.environ.get("FACESTREAM_SERVER_BIN", ROOT / "target" / "debug" / "facestream-server"))
CLIENT = Path(os.environ.get("FACESTREAM_CLIENT_BIN", ROOT / "target" / "debug" / "facestream-client"))
ALLISON = Path("/usr/share/asterisk/sounds/en_US_f_Allison")
PROMPTS = ["vm-intro", "vm-mailboxfull", "vm-youhave", "vm-message", "vm-press", "vm-password"]
JAW, CLOSE = 17, 18  # jawOpen, mouthClose in ARKit's order (Unreal's EARFaceBlendShape)


def real_speech(d: Path, rate: int, prompts: list[str] = PROMPTS) -> Path:
    """These Allison prompts one after the other, at `rate`, 16-bit mono."""
    missing = [p for p in prompts if not (ALLISON / f"{p}.wav").exists()]
    assert not missing, f"{missing} not in {ALLISON}: run scripts/install-test-deps (asterisk-core-sounds-en-wav)"
    out = d / f"allison{rate}-{len(prompts)}.wav"
    subprocess.run(["sox", *[str(ALLISON / f"{p}.wav") for p in prompts], "-r", str(rate), "-c", "1", "-b", "16",
                    str(out)], check=True)
    return out


@pytest.fixture(scope="module")
def speech(tmp_path_factory):
    d = tmp_path_factory.mktemp("allison")
    wav = real_speech(d, 16000)
    import wave
    with wave.open(str(wav)) as w:
        return wav, w.readframes(w.getnframes()), w.getnframes()


def animate(wav: Path, rig: str, out: Path) -> list[dict]:
    subprocess.run([str(SERVER), "animate", str(wav), "--rig", rig, "-o", str(out)], check=True,
                   capture_output=True, timeout=300)
    return json.loads(out.read_text())


def test_animate_applies_the_map_the_training_package_reads(speech, tmp_path):
    wav, _, _ = speech
    fw = animate(wav, "facewarehouse46", tmp_path / "fw.json")
    ak = animate(wav, "arkit52", tmp_path / "ak.json")
    channels = json.loads((ROOT / "models" / "default" / "manifest.json").read_text())["outputs"]["expression"]["channels"]
    import numpy as np
    mine = retarget.for_model(ROOT / "models" / "default", channels).apply(np.array([f["weights"] for f in fw["frames"]]))
    names = ak["channels"]
    assert len(fw["frames"]) == len(ak["frames"]) > 200
    for k, f in enumerate(ak["frames"]):
        for i, name in enumerate(names):
            want = float(mine[name][k]) if name in mine else 0.0
            assert abs(f["weights"][i] - want) < 1e-5, (k, name, f["weights"][i], want)
        assert f["weights"][CLOSE] <= f["weights"][JAW], f"frame {k}"
    assert max(f["weights"][JAW] for f in ak["frames"]) > 0.2, "the jaw moves"


def test_live_link_packets_keep_mouth_close_under_jaw_open(server, speech, tmp_path):
    from pylivelinkface import FaceBlendShape, PyLiveLinkFace
    _, pcm, n = speech
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(30)
    proc = subprocess.Popen(
        [str(CLIENT), "--target", f"grpc://{server['grpc']}", "stream", "-", "--rate", "16000",
         "--live-link", f"127.0.0.1:{sock.getsockname()[1]}"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdin.write(pcm)
    proc.stdin.close()
    expected = -(-n * 30 // 16000)
    faces = []
    while len(faces) < expected:
        ok, face = PyLiveLinkFace.decode(sock.recvfrom(65536)[0])
        assert ok
        faces.append(face)
    proc.stdout.read()
    err = proc.stderr.read()
    proc.wait(timeout=60)
    assert proc.returncode == 0, err.decode()
    for k, face in enumerate(faces):
        assert face.get_blendshape(FaceBlendShape.MouthClose) <= face.get_blendshape(FaceBlendShape.JawOpen), f"packet {k}"
    assert max(f.get_blendshape(FaceBlendShape.JawOpen) for f in faces) > 0.2


def test_a2f_frames_keep_mouth_close_under_jaw_open(server, speech):
    from nvidia_ace import audio_pb2
    from nvidia_audio2face_3d import audio2face_pb2_grpc, messages_pb2
    _, pcm, n = speech
    done = threading.Event()

    def requests():
        yield messages_pb2.AudioWithEmotionStream(audio_stream_header=messages_pb2.AudioWithEmotionStreamHeader(
            audio_header=audio_pb2.AudioHeader(audio_format=audio_pb2.AudioHeader.AUDIO_FORMAT_PCM, channel_count=1,
                                               samples_per_second=16000, bits_per_sample=16)))
        for i in range(0, len(pcm), 3200):
            yield messages_pb2.AudioWithEmotionStream(audio_with_emotion=messages_pb2.AudioWithEmotion(
                audio_buffer=pcm[i:i + 3200]))
        yield messages_pb2.AudioWithEmotionStream(end_of_audio=messages_pb2.AudioWithEmotionStream.EndOfAudio())
        done.wait(timeout=60)

    with grpc.insecure_channel(server["a2f"]) as ch:
        try:
            parts = list(audio2face_pb2_grpc.A2FControllerServiceStub(ch).ProcessAudioStream(requests(), timeout=60))
        finally:
            done.set()
    header = parts[0].animation_data_stream_header
    names = list(header.skel_animation_header.blend_shapes)
    jaw, close = names.index("JawOpen"), names.index("MouthClose")
    frames = [p.animation_data.skel_animation for p in parts
              if p.WhichOneof("stream_part") == "animation_data" and p.animation_data.HasField("skel_animation")]
    assert len(frames) == -(-n * 30 // 16000)
    for k, f in enumerate(frames):
        w = f.blend_shape_weights[0].values
        assert w[close] <= w[jaw], f"frame {k}"


def test_the_demo_page_receives_mouth_close_under_jaw_open(server, tmp_path):
    from playwright.sync_api import sync_playwright
    from test_demo_page import browser
    wav = real_speech(tmp_path, 48000)
    frames, started = [], []

    def on_socket(ws):
        def received(payload):
            if isinstance(payload, str):
                m = json.loads(payload)
                if m["type"] == "started":
                    started.append(m["channels"])
                elif m["type"] == "frame":
                    frames.append(m["weights"])
        ws.on("framereceived", received)

    with sync_playwright() as p:
        b = browser(p, wav)
        page = b.new_page()
        page.on("websocket", on_socket)
        page.goto(f"http://{server['http']}/")
        page.wait_for_function("document.querySelectorAll('#model option').length > 0", timeout=30000)
        page.click("#start")
        page.wait_for_function("window.facestreamDemo.frames > 150", timeout=60000)
        page.click("#stop")
        page.wait_for_function("['ended', 'idle'].includes(window.facestreamDemo.state)", timeout=30000)
        b.close()
    assert started and started[0][JAW] == "jawOpen" and started[0][CLOSE] == "mouthClose", "the page asks for ARKit"
    assert len(frames) > 150
    for k, w in enumerate(frames):
        assert w[CLOSE] <= w[JAW], f"frame {k}"
    assert max(w[JAW] for w in frames) > 0.1
