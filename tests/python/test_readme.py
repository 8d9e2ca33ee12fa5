"""The README's commands, taken from the README itself and run as a new user pastes them:
the server as `cargo run -p facestream-server` (its default ports), then every client and
`animate` example against it, from the repository root with a `speech.wav` there.

`cargo run -p PACKAGE --` runs the binary the suite already built from the same sources
(`target/debug`, with the workspace's features): `cargo run` of one package alone would
build the server a second time, with that package's features only, and overwrite the
binary other tests are using."""

import json
import os
import re
import signal
import socket
import subprocess
import time

import pytest

from conftest import BIN, ROOT

# Commands the README shows that this test does not run, and why.
NOT_RUN = {
    "scripts/test": "runs every test, this one included",
    "PYTHONPATH=training python3 -m facestream_train pipeline": "retrains the models: an hour per model",
    "PYTHONPATH=training python3 -m facestream_train articulation": "aligns and scores 570 real prompts: minutes; the training tests run it small",
}


def readme_commands():
    """Every line of the README's ```sh blocks, comments cut."""
    text = (ROOT / "README.md").read_text()
    out = []
    for block in re.findall(r"```sh\n(.*?)```", text, flags=re.S):
        for line in block.splitlines():
            line = re.sub(r"\s+#.*$", "", line.strip())
            if line and not line.startswith("#"):
                out.append(line)
    return out


def as_built(cmd):
    """`cmd` with `cargo run -p facestream-{server,client} [--]` as the binary built."""
    for package in ("facestream-server", "facestream-client"):
        binary = str(BIN.parent / package)
        cmd = re.sub(rf"cargo run -p {package}(?: --(?= |$))?", binary, cmd)
    return cmd


def free(port):
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) != 0


def test_the_readme_commands_work_as_written(tmp_path):
    commands = readme_commands()
    serve = [c for c in commands if c == "cargo run -p facestream-server"]
    assert serve, "the README's first command serves the default model"
    rest = [c for c in commands if c not in serve]
    skipped = [c for c in rest if any(c.startswith(k) for k in NOT_RUN)]
    runnable = [c for c in rest if c not in skipped]
    assert runnable, commands
    if not (free(50051) and free(8080)):
        pytest.fail("ports 50051 and 8080 are taken: the README's server cannot start here")

    speech = ROOT / "speech.wav"
    made = [speech, ROOT / "frames.jsonl", ROOT / "frames.csv", ROOT / "frames.json"]
    assert not any(p.exists() for p in made), "the test would overwrite a file of yours"
    raw = tmp_path / "raw.wav"
    subprocess.run(["espeak-ng", "-w", str(raw), "The rain in Spain stays mainly in the plain."], check=True)
    subprocess.run(["sox", str(raw), "-r", "16000", "-b", "16", str(speech)], check=True)
    pcm = subprocess.run(["sox", str(speech), "-t", "raw", "-"], check=True, capture_output=True).stdout

    server = subprocess.Popen(as_built(serve[0]), shell=True, cwd=ROOT, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    try:
        deadline = time.time() + 60
        while free(50051) or free(8080):
            assert time.time() < deadline and server.poll() is None, "the server did not start"
            time.sleep(0.2)
        for cmd in map(as_built, runnable):
            if "|" in cmd:
                # A live pipe (`arecord … | …`): the microphone's place taken by the same PCM.
                left, right = cmd.split("|", 1)
                assert left.strip().startswith("arecord") and "-r 16000" in left and "S16_LE" in left, cmd
                r = subprocess.run(right.strip(), shell=True, cwd=ROOT, input=pcm, capture_output=True, timeout=300)
            else:
                r = subprocess.run(cmd, shell=True, cwd=ROOT, capture_output=True, timeout=300)
            assert r.returncode == 0, f"{cmd}\n{r.stderr.decode()[-2000:]}"
        lines = (ROOT / "frames.jsonl").read_text().splitlines()
        assert len(lines) == -(-len(pcm) // 2 * 30 // 16000)
        assert len(json.loads(lines[0])["weights"]) == 46
        # The client's files and animate's are one format (facestream_proto::output).
        header = "index,timestamp,qw,qx,qy,qz,yaw,pitch,roll,latency,EyeBlink_L,"
        assert (ROOT / "frames.csv").read_text().startswith(header)
        animated = json.loads((ROOT / "frames.json").read_text())["frames"]
        assert len(animated) == len(lines)
        assert json.loads(lines[0]).keys() == animated[0].keys() >= {"rotation", "head_angles", "weights"}
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=30)
        for p in made:
            p.unlink(missing_ok=True)
