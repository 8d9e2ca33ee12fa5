"""The server's own TLS against clients we did not write: grpcio and websockets, with a
private CA made by rcgen (the facestream-test-pki binary), and mutual TLS: a client
without a certificate of the CA named by --tls-client-ca is refused at the handshake."""

import asyncio
import json
import ssl
import subprocess

import grpc
import pytest

from conftest import ROOT, spawn_server, stop_server

PKI_BIN = ROOT / "target" / "debug" / "facestream-test-pki"


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    subprocess.run([str(PKI_BIN), str(d)], check=True, capture_output=True, timeout=30)
    return {name: d / f"{name}.pem" for name in ("ca", "server", "server-key", "client", "client-key")}


@pytest.fixture(scope="module")
def mtls_server(pki):
    proc, found = spawn_server(["--tls-cert", str(pki["server"]), "--tls-key", str(pki["server-key"]),
                                "--tls-client-ca", str(pki["ca"]), "--max-sessions", "8"])
    yield found
    stop_server(proc)


def grpc_credentials(pki, with_client_cert):
    ca = pki["ca"].read_bytes()
    if not with_client_cert:
        return grpc.ssl_channel_credentials(root_certificates=ca)
    return grpc.ssl_channel_credentials(root_certificates=ca, private_key=pki["client-key"].read_bytes(),
                                        certificate_chain=pki["client"].read_bytes())


def grpc_session(server, pb, pki, with_client_cert):
    facestream_pb2, facestream_pb2_grpc = pb
    pcm = b"\x00\x10" * 16000  # one second at 16 kHz

    def requests():
        yield facestream_pb2.AnimateRequest(config=facestream_pb2.SessionConfig(
            sample_rate=16000, encoding=facestream_pb2.AUDIO_ENCODING_PCM_S16LE))
        yield facestream_pb2.AnimateRequest(audio=facestream_pb2.AudioChunk(pcm=pcm))
        yield facestream_pb2.AnimateRequest(end=facestream_pb2.EndOfAudio())

    with grpc.secure_channel(server["grpc"], grpc_credentials(pki, with_client_cert)) as ch:
        stub = facestream_pb2_grpc.FaceAnimationStub(ch)
        return list(stub.Animate(requests(), timeout=30))


def test_grpcio_with_a_client_certificate_streams_every_frame(mtls_server, pb, pki):
    responses = grpc_session(mtls_server, pb, pki, with_client_cert=True)
    assert sum(1 for r in responses if r.WhichOneof("kind") == "frame") == 30
    assert responses[-1].WhichOneof("kind") == "ended"


def test_grpcio_without_a_client_certificate_is_refused(mtls_server, pb, pki):
    with pytest.raises(grpc.RpcError) as e:
        grpc_session(mtls_server, pb, pki, with_client_cert=False)
    assert e.value.code() == grpc.StatusCode.UNAVAILABLE


def ssl_context(pki, with_client_cert):
    ctx = ssl.create_default_context(cafile=str(pki["ca"]))
    if with_client_cert:
        ctx.load_cert_chain(str(pki["client"]), str(pki["client-key"]))
    return ctx


async def ws_session(server, pki, with_client_cert):
    import websockets
    async with websockets.connect(f"wss://{server['http']}/v1/animate", ssl=ssl_context(pki, with_client_cert),
                                  open_timeout=10) as ws:
        await ws.send(json.dumps({"type": "config", "sample_rate": 16000, "encoding": "AUDIO_ENCODING_PCM_S16LE"}))
        await ws.send(b"\x00\x10" * 16000)
        await ws.send(json.dumps({"type": "end"}))
        msgs = [json.loads(m) async for m in ws]
        return msgs, ws.close_code


def test_websockets_with_a_client_certificate_streams_every_frame(mtls_server, pki):
    msgs, code = asyncio.run(asyncio.wait_for(ws_session(mtls_server, pki, True), 30))
    assert sum(1 for m in msgs if m["type"] == "frame") == 30
    assert msgs[-1]["type"] == "ended" and code == 1000


def test_websockets_without_a_client_certificate_is_refused(mtls_server, pki):
    import websockets
    # TLS 1.3 sends the server's refusal of a missing certificate after the client's
    # handshake is done, so it surfaces at the first read or at the upgrade.
    with pytest.raises((ssl.SSLError, websockets.exceptions.WebSocketException, OSError)):
        asyncio.run(asyncio.wait_for(ws_session(mtls_server, pki, False), 30))


def test_websockets_refuse_a_server_of_another_ca(mtls_server, tmp_path):
    other = tmp_path / "other"
    subprocess.run([str(PKI_BIN), str(other)], check=True, capture_output=True, timeout=30)
    pki = {name: other / f"{name}.pem" for name in ("ca", "client", "client-key")}
    with pytest.raises(ssl.SSLCertVerificationError):
        asyncio.run(asyncio.wait_for(ws_session(mtls_server, pki, True), 30))
