"""Three server replicas behind Debian's nginx running deploy/nginx/facestream.conf, all on
127.0.0.1: sessions opened over a few HTTP/2 connections and over WebSocket spread across
the replicas (each within 25% of the mean), every session's frames exact; the dropped
connections of 30 live sessions all resume by token through the balancer, each straight
on the replica that holds it; a rolling restart loses no frame, a kill -9 loses none
for sessions with snapshots, and a replica added under load (nginx reloaded) takes new
sessions while the others' go on."""

import asyncio
import re
import shutil
import signal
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


class Fleet:
    """`replicas` replicas (at most three) started with `flags` and nginx in front of them,
    running the shipped config (its lines for the replicas not started left out); a
    replica can be restarted where it was, killed, or added."""

    def __init__(self, d: Path, flags, replicas: int = 3) -> None:
        assert Path(NGINX).exists(), "nginx is not installed: run scripts/install-test-deps (Debian's nginx-light)"
        self.flags, self.dir = flags, d
        self.procs, self.replicas = [], []
        for k in range(replicas):
            proc, found = spawn_server([*flags, "--replica-id", f"facestream-{k}"])
            self.procs.append(proc)
            self.replicas.append(found)
        self.grpc_port, self.http_port = free_port(), free_port()
        self.write_config()
        (d / "nginx.conf").write_text(
            f"daemon off;\nworker_processes 1;\npid {d}/nginx.pid;\nerror_log {d}/error.log warn;\n"
            f"events {{ worker_connections 1024; }}\n"
            f"http {{\n log_format route '$http_x_facestream_replica $upstream_addr';\n"
            f" access_log {d}/access.log route;\n client_body_temp_path {d}/body;\n proxy_temp_path {d}/proxy;\n"
            f" fastcgi_temp_path {d}/fcgi;\n uwsgi_temp_path {d}/uwsgi;\n scgi_temp_path {d}/scgi;\n"
            f" include {d}/facestream.conf;\n}}\n")
        self.nginx = subprocess.Popen([NGINX, "-p", str(d), "-c", str(d / "nginx.conf")], stderr=subprocess.DEVNULL,
                                      text=True)
        grpc_port, http_port = self.grpc_port, self.http_port
        deadline = time.time() + 20
        while True:
            try:
                socket.create_connection(("127.0.0.1", http_port), timeout=1).close()
                socket.create_connection(("127.0.0.1", grpc_port), timeout=1).close()
                break
            except OSError:
                assert self.nginx.poll() is None, (d / "error.log").read_text()
                assert time.time() < deadline, "nginx did not listen within 20 s"
                time.sleep(0.05)
        self.grpc, self.http = f"127.0.0.1:{grpc_port}", f"127.0.0.1:{http_port}"
        self.access_log = d / "access.log"

    def write_config(self) -> None:
        """The shipped file, pointed at the running replicas and this fleet's ports."""
        conf = (ROOT / "deploy" / "nginx" / "facestream.conf").read_text()
        for k, found in enumerate(self.replicas):
            conf = conf.replace(f"server facestream-{k}:50051", f"server {found['grpc']}")
            conf = conf.replace(f"server facestream-{k}:8080", f"server {found['http']}")
        # A replica not (yet) started: its lines out, as an operator leaves them out.
        conf = "\n".join(line for line in conf.splitlines()
                         if not re.search(r"facestream[-_](grpc_|http_)?[0-9]\b", line)
                         or any(f"facestream-{k}" in line or re.search(rf"_(grpc|http)_{k}\b", line)
                                for k in range(len(self.replicas)))) + "\n"
        conf = conf.replace("listen 50051 http2;", f"listen 127.0.0.1:{self.grpc_port} http2;")
        conf = conf.replace("listen 8080;", f"listen 127.0.0.1:{self.http_port};")
        assert "server facestream-" not in conf
        (self.dir / "facestream.conf").write_text(conf)

    def add(self) -> int:
        """One more replica, started and then written into nginx's config, which is
        reloaded (SIGHUP, as `nginx -s reload` does); returns once nginx routes to it."""
        import urllib.request
        k = len(self.replicas)
        proc, found = spawn_server([*self.flags, "--replica-id", f"facestream-{k}"])
        self.procs.append(proc)
        self.replicas.append(found)
        self.write_config()
        self.nginx.send_signal(signal.SIGHUP)
        # The new config's route for the new replica's name is the event: until the reload
        # has taken, that name goes to the balanced upstream like any other.
        deadline = time.time() + 30
        while True:
            since = self.access_log.stat().st_size
            req = urllib.request.Request(f"http://{self.http}/v1/models", headers={"x-facestream-replica": f"facestream-{k}"})
            urllib.request.urlopen(req, timeout=10).read()
            lines = self.access_log.read_bytes()[since:].decode().splitlines()
            if any(line == f"facestream-{k} {found['http']}" for line in lines):
                return k
            assert self.nginx.poll() is None and time.time() < deadline, "nginx did not take the new replica"
            time.sleep(0.05)

    def __getitem__(self, key):
        return getattr(self, key)

    def start(self, k: int) -> None:
        """Replica k again, on its addresses (after it has exited)."""
        self.procs[k], _ = spawn_server([*self.flags, "--replica-id", f"facestream-{k}"], at=self.replicas[k])

    def stop(self) -> None:
        self.nginx.terminate()
        self.nginx.wait(timeout=20)
        for proc in self.procs:
            stop_server(proc)


@pytest.fixture(scope="module")
def balanced(tmp_path_factory):
    fleet = Fleet(tmp_path_factory.mktemp("nginx"), ["--max-sessions", "64"])
    yield fleet
    fleet.stop()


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


KEY = "6a0f3c1d2e4b5a69788796a5b4c3d2e1"


@pytest.fixture()
def fleet(tmp_path):
    f = Fleet(tmp_path, ["--max-sessions", "64", "--resume-key", KEY, "--shutdown-timeout-secs", "0.5"])
    yield f
    f.stop()


def voice(seconds: float) -> bytes:
    return b"".join(int(3000 * ((i // 40) % 2 * 2 - 1)).to_bytes(2, "little", signed=True)
                    for i in range(int(16000 * seconds)))


async def realtime(target: str, pcm: bytes, started: asyncio.Event, count: list, **options):
    """One real-time session; (frames' indices, the error it ended with or None)."""
    indices = []
    try:
        async with facestream.connect(target, sample_rate=16000, **options) as s:
            count.append(1)
            if len(count) == SESSIONS:
                started.set()

            async def sender():
                t0 = time.monotonic()
                for k, i in enumerate(range(0, len(pcm), 640)):
                    await asyncio.sleep(max(0.0, t0 + k * 0.02 - time.monotonic()))
                    await s.send(pcm[i:i + 640])
                await s.end()
            task = asyncio.ensure_future(sender())
            try:
                async for f in s:
                    indices.append(f.index)
            finally:
                task.cancel()
            return indices, None, s.reconnects
    except facestream.FacestreamError as e:
        return indices, e, None


@pytest.mark.parametrize("transport", ["grpc", "ws"])
def test_a_rolling_restart_behind_the_balancer_loses_no_frame(fleet, transport):
    """Each replica in turn drained (SIGTERM) and started again where it was, while 30
    real-time sessions stream through nginx: the drained sessions resume from their
    snapshots on the others, and every session gets every frame once."""
    pcm = voice(6.0)

    async def run():
        started, count = asyncio.Event(), []
        target = f"grpc://{fleet.grpc}" if transport == "grpc" else f"ws://{fleet.http}"
        sessions = [asyncio.ensure_future(realtime(target, pcm, started, count)) for _ in range(SESSIONS)]
        await asyncio.wait_for(started.wait(), 30)
        loop = asyncio.get_running_loop()
        for k in range(3):
            await asyncio.sleep(0.8)  # streaming on between restarts, as a rollout paces them
            fleet.procs[k].send_signal(signal.SIGTERM)
            await loop.run_in_executor(None, fleet.procs[k].wait, 30)
            await loop.run_in_executor(None, fleet.start, k)
        return await asyncio.gather(*sessions)
    results = asyncio.run(asyncio.wait_for(run(), 120))
    for indices, error, _ in results:
        assert error is None and indices == list(range(180)), (error, indices[:5], len(indices))
    assert sum(r[2] for r in results) >= SESSIONS, "every session was drained once at least"


@pytest.mark.parametrize("transport", ["grpc", "ws"])
def test_kill_9_loses_nothing_with_snapshots_and_says_what_was_lost_without(fleet, transport):
    """Replica 0 killed mid-stream: the sessions that asked for snapshots go on elsewhere
    with every frame; of those that did not, the ones on replica 0 fail (ConnectionLost)
    with the frames they got so far, a prefix, and the rest are whole."""
    pcm = voice(5.0)

    async def run():
        started, count = asyncio.Event(), []
        target = f"grpc://{fleet.grpc}" if transport == "grpc" else f"ws://{fleet.http}"
        sessions = [asyncio.ensure_future(realtime(target, pcm, started, count,
                                                   **({"snapshot_interval_ms": 500} if n % 2 else {})))
                    for n in range(SESSIONS)]
        await asyncio.wait_for(started.wait(), 30)
        await asyncio.sleep(2.0)  # past a few snapshots
        fleet.procs[0].kill()
        return await asyncio.gather(*sessions)
    results = asyncio.run(asyncio.wait_for(run(), 120))
    with_snapshots, without = results[1::2], results[0::2]
    for indices, error, _ in with_snapshots:
        assert error is None and indices == list(range(150)), (error, len(indices))
    lost = [r for r in without if r[1] is not None]
    assert 0 < len(lost) < len(without), f"{len(lost)} of {len(without)} failed"
    for indices, error, _ in lost:
        assert isinstance(error, facestream.FacestreamError) and indices == list(range(len(indices)))
        assert len(indices) < 150
    for indices, error, _ in without:
        if error is None:
            assert indices == list(range(150))


@pytest.mark.parametrize("transport", ["grpc", "ws"])
def test_a_replica_added_under_load_takes_new_sessions(tmp_path, transport):
    """Two replicas carry 20 real-time sessions through nginx; a third is started and
    written into the config, nginx reloaded: the 20 go on with every frame, and of 12 new
    sessions opened after the reload the new replica takes its share (nginx's workers of
    the new config count connections afresh: a third, round the three)."""
    fleet = Fleet(tmp_path, ["--max-sessions", "64"], replicas=2)
    try:
        pcm = voice(6.0)
        target = f"grpc://{fleet.grpc}" if transport == "grpc" else f"ws://{fleet.http}"

        async def run():
            started, count = asyncio.Event(), []
            load = [asyncio.ensure_future(realtime(target, pcm, started, count)) for _ in range(20)]
            while len(count) < 20:
                await asyncio.sleep(0.02)
            loop = asyncio.get_running_loop()
            added = await loop.run_in_executor(None, fleet.add)
            before = sessions_total(fleet.replicas[added]["http"])
            fresh = await many(target, voice(1.0), 12)
            taken = sessions_total(fleet.replicas[added]["http"]) - before
            return await asyncio.gather(*load), fresh, taken
        old, fresh, taken = asyncio.run(asyncio.wait_for(run(), 120))
    finally:
        fleet.stop()
    for indices, error, _ in old:
        assert error is None and indices == list(range(180)), (error, len(indices))
    for frames in fresh:
        assert [f.index for f in frames] == list(range(30))
    assert taken >= 3, f"the added replica took {taken:.0f} of 12 new sessions"
