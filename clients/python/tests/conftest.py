"""The package's own tests that need Pipecat, run in an environment of their own
(Pipecat pins a protobuf the rest of the tests cannot share; scripts/install-test-deps
makes it), against the server binary of this checkout on 127.0.0.1 port 0."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
BIN = Path(os.environ.get("FACESTREAM_SERVER_BIN", ROOT / "target" / "debug" / "facestream-server"))
sys.path.insert(0, str(ROOT / "bench"))
# The package as this checkout has it (scripts/test also installs it here, for the example).
sys.path.insert(0, str(ROOT / "clients" / "python"))
import serverproc  # noqa: E402


def spawn(extra=()):
    return serverproc.start(BIN, list(extra), env={"FACESTREAM_DRAIN_GRACE_SECS": "0"})


def stop(proc):
    proc.terminate()
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()


@pytest.fixture(scope="module")
def server():
    proc, found = spawn()
    yield found
    stop(proc)


@pytest.fixture(scope="module")
def speech(tmp_path_factory):
    """Real-voice-like speech, 16 kHz mono s16: espeak-ng, resampled by sox."""
    d = tmp_path_factory.mktemp("speech")
    raw, out = d / "raw.wav", d / "s.wav"
    subprocess.run(["espeak-ng", "-w", str(raw), "Bob may pour the blue water, please, and then the boat moves on."],
                   check=True)
    subprocess.run(["sox", str(raw), "-r", "16000", "-c", "1", "-b", "16", str(out)], check=True)
    import wave
    with wave.open(str(out)) as w:
        return w.readframes(w.getnframes())
