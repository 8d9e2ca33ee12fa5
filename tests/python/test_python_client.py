"""The Python client package (clients/python, installed as `facestream` by scripts/test)
against a real server on 127.0.0.1: both transports give the same frames, the blocking
wrapper the async API's, errors come as their classes with the server's reasons, and a
dropped connection or a drain is resumed with every frame once."""

import asyncio
import base64
import os
import signal
import subprocess

import sys

import pytest

from conftest import ROOT, spawn_server, stop_server

# The package as this checkout has it (scripts/test also installs it, proving it installs).
sys.path.insert(0, str(ROOT / "clients" / "python"))
import facestream  # noqa: E402
from facestream import sync  # noqa: E402


def speech(tmp_path, rate=16000, text="Bob may pour the blue water, please."):
    raw, out = tmp_path / "raw.wav", tmp_path / f"s{rate}.wav"
    subprocess.run(["espeak-ng", "-w", str(raw), text], check=True)
    subprocess.run(["sox", str(raw), "-r", str(rate), "-c", "1", "-b", "16", str(out)], check=True)
    import wave
    with wave.open(str(out)) as w:
        return w.readframes(w.getnframes()), w.getnframes()


def expected_frames(samples, rate=16000, fps=30):
    return -(-samples * fps // rate)


async def stream(target, pcm, chunk=640, **options):
    async with facestream.connect(target, sample_rate=16000, **options) as s:
        async def sender():
            for i in range(0, len(pcm), chunk):
                await s.send(pcm[i:i + chunk])
            await s.end()
        task = asyncio.ensure_future(sender())
        frames = await s.frames()
        await task
        return s, frames


def test_the_compiled_schema_is_the_repositorys_proto():
    import importlib.util
    spec = importlib.util.spec_from_file_location("make_schema", ROOT / "clients" / "python" / "make_schema.py")
    make = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make)
    from facestream import _schema
    assert base64.b64decode(_schema.FILE_DESCRIPTOR) == make.compiled(), \
        "clients/python/facestream/_schema.py is stale: run python3 clients/python/make_schema.py"


def test_both_transports_and_the_blocking_wrapper_give_the_same_frames(server, tmp_path):
    pcm, n = speech(tmp_path)
    s_grpc, grpc_frames = asyncio.run(stream(f"grpc://{server['grpc']}", pcm, rig="arkit_52"))
    s_ws, ws_frames = asyncio.run(stream(f"ws://{server['http']}", pcm, rig="arkit_52"))
    want = expected_frames(n)
    assert [f.index for f in grpc_frames] == list(range(want))
    assert s_grpc.ended.frames == want and s_grpc.ended.reason == "completed"
    assert s_grpc.started.channels[17] == "jawOpen" and len(s_grpc.started.channels) == 52
    for a, b in zip(grpc_frames, ws_frames):
        assert a.weights == b.weights and a.rotation == b.rotation and a.index == b.index
    assert max(f.named()["jawOpen"] for f in grpc_frames) > 0.1
    assert all(abs(sum(q * q for q in f.rotation) - 1) < 1e-5 for f in grpc_frames)
    with sync.connect(f"grpc://{server['grpc']}", sample_rate=16000, rig="arkit_52") as s:
        s.send(pcm)
        s.end()
        blocking = s.frames()
    assert [f.weights for f in blocking] == [f.weights for f in grpc_frames]
    models = sync.list_models(f"grpc://{server['grpc']}")
    assert models["default_model"] == "default" and {"default", "lookahead"} <= {x["name"] for x in models["models"]}


def test_errors_are_their_classes_with_the_servers_reasons(server):
    async def bad(target, **options):
        async with facestream.connect(target, sample_rate=16000, **options) as s:
            await s.end()
            await s.frames()
    for target in (f"grpc://{server['grpc']}", f"ws://{server['http']}"):
        with pytest.raises(facestream.InvalidArgument) as e:
            asyncio.run(bad(target, model="no-such-model"))
        assert e.value.reason == "BAD_REQUEST" and "no-such-model" in e.value.message
        with pytest.raises(facestream.InvalidArgument) as e:
            asyncio.run(bad(target, multipliers={"notAChannel": 2.0}))
        assert "notAChannel" in e.value.message
    with pytest.raises(ValueError, match="encoding"):
        facestream.connect("grpc://x:1", sample_rate=16000, encoding="mp3")
    with pytest.raises(ValueError, match="not grpc://"):
        facestream.connect("http://x:1", sample_rate=16000)


def test_a_full_server_and_a_wrong_key_are_said_by_class(tmp_path):
    keys = tmp_path / "keys"
    keys.write_text("team:sekrit:1\n")
    proc, found = spawn_server(["--api-keys-file", str(keys)])
    try:
        async def run():
            for target in (f"grpc://{found['grpc']}", f"ws://{found['http']}"):
                with pytest.raises(facestream.Unauthenticated) as e:
                    async with facestream.connect(target, sample_rate=16000, api_key="wrong"):
                        pass
                assert e.value.reason == "UNAUTHENTICATED"
                async with facestream.connect(target, sample_rate=16000, api_key="sekrit") as held:
                    with pytest.raises(facestream.ResourceExhausted) as e:
                        async with facestream.connect(target, sample_rate=16000, api_key="sekrit"):
                            pass
                    assert e.value.reason == "TENANT_FULL"
                    await held.end()
                    await held.frames()
        asyncio.run(run())
    finally:
        stop_server(proc)


def test_a_refused_key_reaches_every_grpcio_asyncio_call_as_unauthenticated(tmp_path):
    """grpcio's asyncio client turns a write that meets an ended call into INTERNAL
    "Internal error from Core" (grpc/grpc#36066); a refusal sent before the client's
    config raced into that for one call in four. Forty bare grpcio calls, each writing
    its config as the call opens: every one gets the server's own status and reason."""
    import grpc
    from facestream import _messages as m
    from facestream._transport import status_reason
    keys = tmp_path / "keys"
    keys.write_text("team:sekrit:1\n")
    proc, found = spawn_server(["--api-keys-file", str(keys)])

    async def one():
        async with grpc.aio.insecure_channel(found["grpc"]) as channel:
            async def requests():
                yield m.AnimateRequest(config=m.SessionConfig(sample_rate=16000))
                await asyncio.sleep(30)
            call = channel.stream_stream(m.ANIMATE, request_serializer=m.AnimateRequest.SerializeToString,
                                         response_deserializer=m.AnimateResponse.FromString)(
                requests(), metadata=(("authorization", "Bearer wrong"),))
            try:
                await call.read()
            except grpc.aio.AioRpcError as e:
                return e.code().name, status_reason(e.trailing_metadata())
            return "no error", None
    try:
        got = [asyncio.run(asyncio.wait_for(one(), 20)) for _ in range(40)]
    finally:
        stop_server(proc)
    assert got == [("UNAUTHENTICATED", "UNAUTHENTICATED")] * 40, sorted(set(got))


def test_a_dropped_connection_resumes_by_token_with_every_frame_once(server, tmp_path):
    pcm, n = speech(tmp_path, text="Bob may pour the blue water, please, and then the boat moves on.")

    async def run(target):
        async with facestream.connect(target, sample_rate=16000) as s:
            frames = []
            half = len(pcm) // 2 // 640 * 640
            for i in range(0, half, 640):
                await s.send(pcm[i:i + 640])
            async for f in s:
                frames.append(f)
                if f.index >= 20:
                    break
            await s.drop_connection()
            for i in range(half, len(pcm), 640):
                await s.send(pcm[i:i + 640])
            await s.end()
            frames += await s.frames()
            return s, frames

    for target in (f"grpc://{server['grpc']}", f"ws://{server['http']}"):
        s, frames = asyncio.run(asyncio.wait_for(run(target), 60))
        assert s.reconnects == 1, target
        assert [f.index for f in frames] == list(range(expected_frames(n))), target
        assert s.ended.frames == expected_frames(n)
    # The frames are those of one unbroken session.
    _, whole = asyncio.run(stream(f"grpc://{server['grpc']}", pcm))
    assert [f.weights for f in frames] == [f.weights for f in whole]


def test_a_drain_resumes_from_its_snapshot_on_the_next_server(tmp_path):
    pcm, n = speech(tmp_path, text="Bob may pour the blue water, please, and then the boat moves on.")
    flags = ["--resume-key", base64.b16encode(os.urandom(16)).decode(), "--shutdown-timeout-secs", "0.5"]
    first, a = spawn_server(flags)
    second, b = spawn_server(flags)
    try:
        async def run():
            async with facestream.connect(f"grpc://{a['grpc']}", sample_rate=16000, others=[f"ws://{b['http']}"]) as s:
                frames = []
                for i in range(0, len(pcm) // 2 // 640 * 640, 640):
                    await s.send(pcm[i:i + 640])
                async for f in s:
                    frames.append(f)
                    if f.index >= 20:
                        break
                first.send_signal(signal.SIGTERM)
                # The drain's snapshot moves the session to the second server.
                for _ in range(300):
                    if s.reconnects:
                        break
                    await asyncio.sleep(0.05)
                for i in range(len(pcm) // 2 // 640 * 640, len(pcm), 640):
                    await s.send(pcm[i:i + 640])
                await s.end()
                frames += await s.frames()
                return s, frames
        s, frames = asyncio.run(asyncio.wait_for(run(), 60))
        assert s.reconnects == 1
        assert [f.index for f in frames] == list(range(expected_frames(n)))
        assert s.ended.reason == "completed" and s.ended.frames == expected_frames(n)
    finally:
        stop_server(first)
        stop_server(second)


def test_the_readme_examples_run(server, tmp_path, monkeypatch):
    import re
    import runpy
    text = (ROOT / "clients" / "python" / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert len(blocks) == 2
    pcm, _ = speech(tmp_path)
    import wave
    with wave.open(str(tmp_path / "speech16k.wav"), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(16000)
        w.writeframes(pcm)
    monkeypatch.chdir(tmp_path)
    first = blocks[0].replace("127.0.0.1:50051", server["grpc"])
    (tmp_path / "first.py").write_text(first)
    runpy.run_path(str(tmp_path / "first.py"), run_name="__main__")
    second = blocks[1].replace("127.0.0.1:8080", server["http"]).replace("127.0.0.1:50051", server["grpc"])
    scope = {"pcm": pcm}
    exec(compile(second, "README second example", "exec"), scope)
    assert len(scope["frames"]) == expected_frames(len(pcm) // 2)


def test_the_load_script_counts_every_frame_and_reports_its_cpu(server):
    r = subprocess.run([sys.executable, "-m", "facestream.load", f"grpc://{server['grpc']}", "--sessions", "4",
                        "--seconds", "1", "--json"], capture_output=True, text=True, timeout=120,
                       cwd=ROOT / "clients" / "python")
    assert r.returncode == 0, r.stderr
    import json
    res = json.loads(r.stdout)
    assert res["failed"] == 0 and res["missing"] == 0 and res["frames"] == 4 * 30
    assert 0 <= res["late_fraction"] <= 1 and res["client_cpu_seconds"] > 0 and res["e2e_ms_p99"] >= res["e2e_ms_p50"]
    bad = subprocess.run([sys.executable, "-m", "facestream.load", f"grpc://{server['grpc']}", "--sessions", "0"],
                         capture_output=True, text=True, timeout=60, cwd=ROOT / "clients" / "python")
    assert bad.returncode == 2 and "--sessions must be at least 1" in bad.stderr


def test_tls_with_a_client_certificate_on_both_transports(tmp_path):
    from test_tls import PKI_BIN
    d = tmp_path / "pki"
    d.mkdir()
    subprocess.run([str(PKI_BIN), str(d)], check=True, capture_output=True, timeout=30)
    pem = {name: str(d / f"{name}.pem") for name in ("ca", "server", "server-key", "client", "client-key")}
    proc, found = spawn_server(["--tls-cert", pem["server"], "--tls-key", pem["server-key"],
                                "--tls-client-ca", pem["ca"]])
    try:
        pcm = b"\x00\x10" * 16000
        for target in (f"grpcs://{found['grpc']}", f"wss://{found['http']}"):
            _, frames = asyncio.run(stream(target, pcm, ca=pem["ca"], cert=pem["client"], key=pem["client-key"]))
            assert [f.index for f in frames] == list(range(30)), target

            async def without_cert():
                async with facestream.connect(target, sample_rate=16000, ca=pem["ca"], resume=False):
                    pass
            with pytest.raises(facestream.FacestreamError):
                asyncio.run(asyncio.wait_for(without_cert(), 30))
    finally:
        stop_server(proc)
