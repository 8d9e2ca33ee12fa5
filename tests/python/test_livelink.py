"""The bundled client as a live pipeline to Unreal: raw PCM on standard input, Live Link
Face datagrams out, decoded by pylivelinkface (an independent implementation)."""

import json
import os
import socket
import struct
import subprocess
import time
from pathlib import Path

from pylivelinkface import FaceBlendShape, PyLiveLinkFace

ROOT = Path(__file__).resolve().parents[2]
CLIENT = Path(os.environ.get("FACESTREAM_CLIENT_BIN", ROOT / "target" / "debug" / "facestream-client"))


def f32(x):
    return struct.unpack("f", struct.pack("f", x))[0]


def test_stdin_pcm_to_live_link_packets(server, speech16k, tmp_path):
    pcm, n = speech16k
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(20)
    port = sock.getsockname()[1]
    frames_out = tmp_path / "frames.jsonl"
    proc = subprocess.Popen(
        [str(CLIENT), "--target", f"grpc://{server['grpc']}", "--json", "stream", "-", "--rate", "16000",
         "--live-link", f"127.0.0.1:{port}", "--subject", "speaker", "-o", str(frames_out)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    # Standard input arrives all at once, as from a file: the client still sends the
    # datagrams at the frame cadence.
    proc.stdin.write(pcm)
    proc.stdin.close()
    packets, arrivals = [], []
    expected = -(-n * 30 // 16000)
    while len(packets) < expected:
        data, _ = sock.recvfrom(65536)
        packets.append(data)
        arrivals.append(time.monotonic())
    out, err = proc.stdout.read(), proc.stderr.read()
    proc.wait(timeout=60)
    assert proc.returncode == 0, err.decode()
    summary = json.loads(out)
    assert summary["frames_received"] == expected == summary["frames_expected"]
    assert summary["live_link_packets"] == expected
    frames = [json.loads(line) for line in frames_out.read_text().splitlines()]
    assert len(frames) == expected

    device_ids = set()
    for i, (data, frame) in enumerate(zip(packets, frames)):
        # Byte layout: u8 version 6, then length-prefixed device id and subject.
        assert data[0] == 6
        ok, face = PyLiveLinkFace.decode(data)
        assert ok
        assert face.name == "speaker"
        assert face._frames == i, "frame numbers count up from 0 without gaps"
        assert face.fps == 30 and face._denominator == 1
        device_ids.add(face.uuid)
        assert len(face._blend_shapes) == 61
        assert len(frame["weights"]) == 52, "the client asked for ARKit's rig"
        for k, w in enumerate(frame["weights"]):
            assert face._blend_shapes[k] == f32(w)
        assert face.get_blendshape(FaceBlendShape.JawOpen) == f32(frame["weights"][17])
        yaw, pitch, roll = (frame["head_angles"][k] for k in ("yaw", "pitch", "roll"))
        assert face.get_blendshape(FaceBlendShape.HeadYaw) == f32(yaw)
        assert face.get_blendshape(FaceBlendShape.HeadPitch) == f32(pitch)
        assert face.get_blendshape(FaceBlendShape.HeadRoll) == f32(roll)
        assert all(face._blend_shapes[k] == 0 for k in range(55, 61)), "eye angles are 0"
    assert len(device_ids) == 1, "one device for the whole session"
    assert max(f["weights"][17] for f in frames) > 0.2, "the jaw moves in the packets"
    span = arrivals[-1] - arrivals[0]
    assert span >= 0.9 * (expected - 1) / 30, f"{expected} packets in {span:.2f} s: not paced"


def test_stdin_needs_a_rate_and_live_link_needs_arkit(server):
    r = subprocess.run([str(CLIENT), "--target", f"grpc://{server['grpc']}", "stream", "-"],
                       input=b"", capture_output=True, timeout=30)
    assert r.returncode == 2 and b"--rate" in r.stderr
    r = subprocess.run([str(CLIENT), "--target", f"grpc://{server['grpc']}", "--rig", "facewarehouse46",
                        "stream", "-", "--rate", "16000", "--live-link", "127.0.0.1:11111"],
                       input=b"", capture_output=True, timeout=30)
    assert r.returncode == 2 and b"leave out --rig facewarehouse46" in r.stderr
