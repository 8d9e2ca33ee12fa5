"""Keyed sessions under a flood of connections that carry nothing.

    python3 bench/idle_flood.py [--sessions 20] [--seconds 10] [--flood 400]
                                [--max-connections 200] [--rounds 2] [--bin-dir target/debug] [--json]

One server (an API key file, `--max-connections`, 127.0.0.1 port 0) takes, in turn and
`--rounds` times over, a keyed `facestream-client load` of `--sessions` real-time gRPC
sessions of `--seconds` each: alone; then after `--max-connections` keyless bare HTTP/2
connections (the preface and an empty SETTINGS frame, then nothing) took every place on
the gRPC and HTTP listeners (`held`: the reproduction of issue 25, connections that
would stay open forever); then while `--flood` of them are held open and each is
reopened as soon as the server closes it (`reconnecting`: more than the table holds, so
it is full of them throughout). It prints, per case, the median over the rounds of the load's
server-side and end-to-end p99, the sessions that failed or were refused and the frames
missing, the flood connections the server closed to make room (its
`facestream_connections_closed_total{reason="evicted"}`), and whether `/healthz` and
`/metrics` answered during the flood. It exits 1 when a session fails or a frame is
missing alone or beside the held flood.
"""

from __future__ import annotations

import argparse
import json
import re
import socket
import statistics
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

from serverproc import start

ROOT = Path(__file__).resolve().parents[1]
KEY = "idle-flood-bench-key-0123456789"
PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"


def evictions(http: str) -> float:
    text = urllib.request.urlopen(f"http://{http}/metrics", timeout=10).read().decode()
    return sum(float(v) for v in re.findall(
        r'^facestream_connections_closed_total\{[^}]*reason="evicted"[^}]*\} (\S+)$', text, re.M))


class Flood:
    """`n` bare HTTP/2 connections held open; with `reconnect`, each reopened when the
    server closes it."""

    def __init__(self, targets: list[tuple[str, int]], n: int, reconnect: bool):
        self.targets, self.n, self.reconnect = targets, n, reconnect
        self.stop = threading.Event()
        self.opened = 0
        self.threads = [threading.Thread(target=self.hold, args=(k,), daemon=True) for k in range(n)]

    def hold(self, k: int) -> None:
        host, port = self.targets[k % len(self.targets)]
        while not self.stop.is_set():
            try:
                with socket.create_connection((host, port), timeout=5) as s:
                    s.sendall(PREFACE)
                    self.opened += 1
                    s.settimeout(0.5)
                    while not self.stop.is_set():
                        try:
                            if not s.recv(4096):
                                break  # closed by the server
                        except socket.timeout:
                            continue
            except OSError:
                self.stop.wait(0.05)
                continue
            if not self.reconnect:
                return

    def __enter__(self):
        for t in self.threads:
            t.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        for t in self.threads:
            t.join(timeout=5)


def answers(url: str) -> bool:
    try:
        return urllib.request.urlopen(url, timeout=5).status == 200
    except OSError:
        return False


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sessions", type=int, default=20)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--flood", type=int, default=400, help="bare HTTP/2 connections held open")
    p.add_argument("--max-connections", type=int, default=200)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--bin-dir", type=Path, default=ROOT / "target" / "debug")
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    if a.flood <= a.max_connections:
        raise SystemExit("--flood must exceed --max-connections, or the table is never full")
    keys = Path("/tmp") / f"facestream-idle-flood-{__import__('os').getpid()}.keys"
    keys.write_text(f"bench:{KEY}\n")
    proc, found = start(a.bin_dir / "facestream-server",
                        ["--api-keys-file", str(keys), "--max-connections", str(a.max_connections),
                         "--max-sessions", str(a.sessions)])
    grpc, http = found["grpc"], found["http"]
    targets = [(h, int(port)) for h, port in (x.rsplit(":", 1) for x in (grpc, http))]
    runs: dict[str, list[dict]] = {"alone": [], "held": [], "reconnecting": []}
    try:
        for r in range(a.rounds):
            for case in runs:
                evicted0 = evictions(http)
                flood = None
                if case != "alone":
                    flood = Flood(targets, a.flood if case == "reconnecting" else a.max_connections,
                                  reconnect=case == "reconnecting")
                    flood.__enter__()
                    deadline = time.monotonic() + 30
                    while flood.opened < a.max_connections and time.monotonic() < deadline:
                        time.sleep(0.05)
                load = subprocess.Popen(
                    [str(a.bin_dir / "facestream-client"), "--target", f"grpc://{grpc}", "--api-key", KEY,
                     "--json", "load", "--sessions", str(a.sessions), "--duration", str(a.seconds), "--quiet"],
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                probes = []
                while load.poll() is None:
                    probes.append(answers(f"http://{http}/healthz") and answers(f"http://{http}/metrics"))
                    time.sleep(1.0)
                out, err = load.communicate(timeout=a.seconds * 4 + 60)
                if flood:
                    flood.__exit__(None, None, None)
                rep = json.loads(out)
                runs[case].append({
                    "server_p99_ms": rep["server"]["p99_ms"],
                    "end_to_end_p99_ms": rep["end_to_end"]["p99_ms"],
                    "failed": rep["failed"] + rep.get("refused", 0),
                    "frames_missing": rep["frames_missing"],
                    "evicted": evictions(http) - evicted0,
                    "probes_answered": f"{sum(probes)}/{len(probes)}",
                })
                if not a.json:
                    print(f"round {r + 1}/{a.rounds}, {case}: {runs[case][-1]}", file=sys.stderr)
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        keys.unlink(missing_ok=True)
    table = []
    for case, xs in runs.items():
        table.append({
            "case": case,
            "server_p99_ms": statistics.median(x["server_p99_ms"] for x in xs),
            "end_to_end_p99_ms": statistics.median(x["end_to_end_p99_ms"] for x in xs),
            "failed": sum(x["failed"] for x in xs),
            "frames_missing": sum(x["frames_missing"] for x in xs),
            "evicted": sum(x["evicted"] for x in xs),
            "probes_answered": ", ".join(x["probes_answered"] for x in xs),
        })
    if a.json:
        print(json.dumps({"sessions": a.sessions, "seconds": a.seconds, "flood": a.flood,
                          "max_connections": a.max_connections, "rounds": a.rounds, "runs": table}))
    else:
        print("| case | server p99 ms | end-to-end p99 ms | sessions failed | frames missing | evicted | /healthz and /metrics answered |")
        print("|---|---|---|---|---|---|---|")
        for t in table:
            print(f"| {t['case']} | {t['server_p99_ms']:.2f} | {t['end_to_end_p99_ms']:.2f} | {t['failed']} | "
                  f"{t['frames_missing']} | {t['evicted']:.0f} | {t['probes_answered']} |")
    # A reconnecting flood may cost sessions (BENCHMARKS.md says why); idle ones must not.
    bad = any(t["failed"] or t["frames_missing"] for t in table if t["case"] != "reconnecting")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
