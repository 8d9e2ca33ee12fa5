"""Three server replicas behind Debian's nginx running deploy/nginx/facestream.conf, all on
127.0.0.1: sessions opened over a few HTTP/2 connections and over WebSocket spread across
the replicas (each within 25% of the mean), every session's frames exact."""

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
    replicas = [spawn_server(["--max-sessions", "64"]) for _ in range(3)]
    d = tmp_path_factory.mktemp("nginx")
    grpc_port, http_port = free_port(), free_port()
    conf = (ROOT / "deploy" / "nginx" / "facestream.conf").read_text()
    # The shipped file, pointed at these replicas and ports.
    for k, (_, found) in enumerate(replicas):
        conf = conf.replace(f"server facestream-{k}:50051;", f"server {found['grpc']};")
        conf = conf.replace(f"server facestream-{k}:8080;", f"server {found['http']};")
    conf = conf.replace("listen 50051 http2;", f"listen 127.0.0.1:{grpc_port} http2;")
    conf = conf.replace("listen 8080;", f"listen 127.0.0.1:{http_port};")
    assert "facestream-" not in conf
    (d / "facestream.conf").write_text(conf)
    (d / "nginx.conf").write_text(
        f"daemon off;\nworker_processes 1;\npid {d}/nginx.pid;\nerror_log stderr warn;\n"
        f"events {{ worker_connections 1024; }}\n"
        f"http {{\n access_log off;\n client_body_temp_path {d}/body;\n proxy_temp_path {d}/proxy;\n"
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
           "replicas": [found for _, found in replicas]}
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
