"""A real facestream-server (the debug binary of this checkout) on 127.0.0.1 port 0."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(os.environ.get("FACESTREAM_SERVER_BIN", ROOT / "target" / "debug" / "facestream-server"))
sys.path.insert(0, str(ROOT / "bench"))
import serverproc  # noqa: E402  (the bench scripts' way to start the server, shared)


def grpc_reason(error):
    """The reason of a failed gRPC call, as grpcio-status reads it: the ErrorInfo of domain
    `facestream` in the status details (PROTOCOL.md, "Reasons"), else None."""
    from google.rpc import error_details_pb2
    from grpc_status import rpc_status

    status = rpc_status.from_call(error)
    for detail in status.details if status else ():
        info = error_details_pb2.ErrorInfo()
        if detail.Unpack(info) and info.domain == "facestream":
            return info.reason
    return None


def spawn_server(extra, listeners=("grpc", "http"), env=None, at=None):
    """The server binary on port 0 (or at the {"grpc", "http"} addresses `at`) with `extra`
    flags (and `env` added to the environment); (process, {listener: address})."""
    # Tests stop servers often: no drain grace (the wait a load balancer needs) unless asked.
    env = {"FACESTREAM_DRAIN_GRACE_SECS": "0", **(env or {})}
    try:
        return serverproc.start(BIN, extra, listeners, env, **({"grpc": at["grpc"], "http": at["http"]} if at else {}))
    except SystemExit as e:
        pytest.fail(str(e))


def stop_server(proc):
    proc.terminate()
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()


@pytest.fixture(scope="session")
def server():
    proc, found = spawn_server(["--a2f-addr", "127.0.0.1:0", "--max-sessions", "8"], ("grpc", "http", "a2f"))
    yield found
    stop_server(proc)


@pytest.fixture(scope="session")
def pb(tmp_path_factory):
    """facestream.v1 compiled by grpc_tools.protoc (no system protoc needed)."""
    from grpc_tools import protoc
    out = tmp_path_factory.mktemp("pb")
    proto_dir = ROOT / "proto" / "proto"
    rc = protoc.main(["protoc", f"-I{proto_dir}", f"--python_out={out}", f"--grpc_python_out={out}",
                      str(proto_dir / "facestream" / "v1" / "facestream.proto")])
    assert rc == 0
    # Imported as top-level modules: the name `facestream` is the Python client package's
    # (clients/python), which would shadow a generated `facestream/v1/` folder.
    gen = out / "facestream" / "v1"
    grpc_stub = gen / "facestream_pb2_grpc.py"
    grpc_stub.write_text(grpc_stub.read_text().replace("from facestream.v1 import facestream_pb2",
                                                       "import facestream_pb2"))
    sys.path.insert(0, str(gen))
    import facestream_pb2
    import facestream_pb2_grpc
    return facestream_pb2, facestream_pb2_grpc


@pytest.fixture(scope="session")
def speech16k(tmp_path_factory):
    d = tmp_path_factory.mktemp("speech")
    raw, out = d / "raw.wav", d / "speech16k.wav"
    subprocess.run(["espeak-ng", "-w", str(raw), "Where were you when the lights went out?"], check=True)
    subprocess.run(["sox", str(raw), "-r", "16000", "-b", "16", str(out)], check=True)
    import wave
    with wave.open(str(out)) as w:
        return w.readframes(w.getnframes()), w.getnframes()
