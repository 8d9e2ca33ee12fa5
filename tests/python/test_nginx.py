"""Three server replicas behind Debian's nginx running deploy/nginx/facestream.conf, all on
127.0.0.1: sessions opened over a few HTTP/2 connections and over WebSocket spread across
the replicas (each within 25% of the mean), every session's frames exact; the dropped
connections of 30 live sessions all resume by token through the balancer, each straight
on the replica that holds it."""

import asyncio
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import ROOT, spawn_server, stop_server

sys.path.insert(0, str(ROOT / "clients" / "python"))
import facestream  # noqa: E402

NGINX = shutil.which("nginx") or "/usr/sbin/nginx"
SESSIONS = 30


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sessions_total(http_addr: str) -> float:
    import urllib.request
    page = urllib.request.urlopen(f"http://{http_addr}/metrics", timeout=10).read().decode()
    return sum(float(line.rsplit(" ", 1)[1]) for line in page.splitlines()
               if re.match(r"facestream_sessions_total[ {]", line))


@pytest.fixture(scope="module")
def balanced(tmp_path_factory):
    assert Path(NGINX).exists(), "nginx is not installed: run scripts/install-test-deps (Debian's nginx-light)"
    replicas = [spawn_server(["--max-sessions", "64", "--replica-id", f"facestream-{k}"]) for k in range(3)]
    d = tmp_path_factory.mktemp("nginx")
    grpc_port, http_port = free_port(), free_port()
    conf = (ROOT / "deploy" / "nginx" / "facestream.conf").read_text()
    # The shipped file, pointed at these replicas and ports.
    for k, (_, found) in enumerate(replicas):
        conf = conf.replace(f"server facestream-{k}:50051;", f"server {found['grpc']};")
        conf = conf.replace(f"server facestream-{k}:8080;", f"server {found['http']};")
    conf = conf.replace("listen 50051 http2;", f"listen 127.0.0.1:{grpc_port} http2;")
    conf = conf.replace("listen 8080;", f"listen 127.0.0.1:{http_port};")
    assert "server facestream-" not in conf
    (d / "facestream.conf").write_text(conf)
    (d / "nginx.conf").write_text(
        f"daemon off;\nworker_processes 1;\npid {d}/nginx.pid;\nerror_log stderr warn;\n"
        f"events {{ worker_connections 1024; }}\n"
        f"http {{\n log_format route '$http_x_facestream_replica $upstream_addr';\n"
        f" access_log {d}/access.log route;\n client_body_temp_path {d}/body;\n proxy_temp_path {d}/proxy;\n"
        f" fastcgi_temp_path {d}/fcgi;\n uwsgi_temp_path {d}/uwsgi;\n scgi_temp_path {d}/scgi;\n"
        f" include {d}/facestream.conf;\n}}\n")
    nginx = subprocess.Popen([NGINX, "-p", str(d), "-c", str(d / "nginx.conf")], stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 20
    while True:
        try:
            socket.create_connection(("127.0.0.1", http_port), timeout=1).close()
            socket.create_connection(("127.0.0.1", grpc_port), timeout=1).close()
            break
        except OSError:
            assert nginx.poll() is None, nginx.stderr.read()
            assert time.time() < deadline, "nginx did not listen within 20 s"
            time.sleep(0.05)
    yield {"grpc": f"127.0.0.1:{grpc_port}", "http": f"127.0.0.1:{http_port}",
           "replicas": [found for _, found in replicas], "access_log": d / "access.log"}
    nginx.terminate()
    nginx.wait(timeout=20)
    for proc, _ in replicas:
        stop_server(proc)


def client_connections(port: int) -> int:
    out = subprocess.run(["ss", "-Htn", "state", "established", f"( dport = :{port} )"], capture_output=True,
                         text=True, check=True).stdout
    return len([line for line in out.splitlines() if line.strip()])


async def many(target: str, pcm: bytes, sessions: int, opened_hook=None):
    """`sessions` sessions at once, each held open until all have started (so the
    balancer sees them all live), then each streams `pcm`."""
    opened = [facestream.connect(target, sample_rate=16000) for _ in range(sessions)]
    live = [await c.__aenter__() for c in opened]
    if opened_hook is not None:
        opened_hook()
    try:
        async def run(s):
            for i in range(0, len(pcm), 3200):
                await s.send(pcm[i:i + 3200])
            await s.end()
            return await s.frames()
        return await asyncio.gather(*(run(s) for s in live))
    finally:
        for c in opened:
            await c.__aexit__(None, None, None)


def spread(balanced, before):
    counts = [sessions_total(r["http"]) - b for r, b in zip(balanced["replicas"], before)]
    mean = sum(counts) / len(counts)
    return counts, mean


@pytest.mark.parametrize("transport", ["grpc", "ws"])
def test_sessions_spread_across_the_replicas_with_every_frame(balanced, transport):
    pcm = b"".join(int(3000 * ((i // 40) % 2 * 2 - 1)).to_bytes(2, "little", signed=True) for i in range(16000))
    before = [sessions_total(r["http"]) for r in balanced["replicas"]]
    target = f"grpc://{balanced['grpc']}" if transport == "grpc" else f"ws://{balanced['http']}"
    # gRPC: all the sessions over the client's one HTTP/2 connection (grpc.aio shares a
    # channel's connection): a TCP balancer would put them on one replica.
    seen = []
    port = int(target.rsplit(":", 1)[1])
    results = asyncio.run(asyncio.wait_for(many(target, pcm, SESSIONS, lambda: seen.append(client_connections(port))),
                                           120))
    if transport == "grpc":
        assert seen[0] <= 3, f"{seen[0]} connections to the balancer: the sessions were to share a few"
    else:
        assert seen[0] == SESSIONS
    for frames in results:
        assert [f.index for f in frames] == list(range(30))
    counts, mean = spread(balanced, before)
    assert sum(counts) == SESSIONS
    assert all(abs(c - mean) <= 0.25 * mean for c in counts), f"sessions per replica {counts}"


def resumes(http_addr: str, outcome: str) -> float:
    import urllib.request
    page = urllib.request.urlopen(f"http://{http_addr}/metrics", timeout=10).read().decode()
    return sum(float(line.rsplit(" ", 1)[1]) for line in page.splitlines()
               if line.startswith("facestream_resumes_total{") and f'outcome="{outcome}"' in line)


@pytest.mark.parametrize("transport", ["grpc", "ws"])
def test_dropped_connections_resume_through_the_balancer_on_their_replica(balanced, transport):
    pcm = b"".join(int(3000 * ((i // 40) % 2 * 2 - 1)).to_bytes(2, "little", signed=True) for i in range(32000))
    target = f"grpc://{balanced['grpc']}" if transport == "grpc" else f"ws://{balanced['http']}"
    before = {o: [resumes(r["http"], o) for r in balanced["replicas"]] for o in ("resumed", "refused")}
    half = len(pcm) // 2 // 3200 * 3200

    async def one():
        async with facestream.connect(target, sample_rate=16000) as s:
            assert s.started.resume_token.split(".")[0] in {f"facestream-{k}" for k in range(3)}
            for i in range(0, half, 3200):
                await s.send(pcm[i:i + 3200])
            frames = []
            async for f in s:
                frames.append(f)
                if f.index >= 10:
                    break
            await s.drop_connection()
            for i in range(half, len(pcm), 3200):
                await s.send(pcm[i:i + 3200])
            await s.end()
            frames += await s.frames()
            return s.reconnects, [f.index for f in frames]

    async def all_of_them():
        return await asyncio.gather(*(one() for _ in range(SESSIONS)))
    results = asyncio.run(asyncio.wait_for(all_of_them(), 120))
    for reconnects, indices in results:
        assert reconnects == 1 and indices == list(range(60)), (reconnects, indices[:15])
    resumed = sum(resumes(r["http"], "resumed") for r in balanced["replicas"]) - sum(before["resumed"])
    refused = sum(resumes(r["http"], "refused") for r in balanced["replicas"]) - sum(before["refused"])
    assert resumed == SESSIONS and refused == 0, f"{resumed} resumed, {refused} refused on the way"


def routed(balanced, since: int):
    """(replica named by the request, upstream nginx sent it to) of every request that
    named one, in the access log from byte `since`."""
    text = balanced["access_log"].read_bytes()[since:].decode()
    return [tuple(line.split(" ", 1)) for line in text.splitlines() if line and not line.startswith("- ")]


def test_the_bundled_clients_resumes_reach_their_replica_through_the_balancer(balanced):
    """The Rust client's drop may reach the server after its retry (then "not known here",
    and tried again): the access log, not the refusal count, shows where each went."""
    client = ROOT / "target" / "debug" / "facestream-client"
    since = balanced["access_log"].stat().st_size
    resumed_before = sum(resumes(r["http"], "resumed") for r in balanced["replicas"])
    r = subprocess.run([str(client), "--json", "load", "--target", f"grpc://{balanced['grpc']}", "--sessions", "12",
                        "--duration", "2", "--ramp", "0", "--drop-after-secs", "1", "--max-errors", "0"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    resumed = sum(resumes(r_["http"], "resumed") for r_ in balanced["replicas"]) - resumed_before
    assert resumed == 12
    grpc_of = {f"facestream-{k}": found["grpc"] for k, found in enumerate(balanced["replicas"])}
    requests = routed(balanced, since)
    assert len(requests) >= 12, requests
    for name, upstream in requests:
        assert upstream == grpc_of[name], f"a resume of {name}'s session went to {upstream}"
