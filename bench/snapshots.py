"""What snapshots as a session goes (`snapshot_interval_ms`) cost the server.

    python3 bench/snapshots.py [--sessions 16] [--seconds 10] [--rounds 3]
                               [--intervals 0,1,0.5] [--bin-dir target/debug] [--json]

One server (`--resume-key`, 127.0.0.1 port 0) takes, in turn and `--rounds` times over, a
`facestream-client load` of `--sessions` real-time sessions of `--seconds` each, once per
`--intervals` value (seconds between snapshots; 0: none). For each load it reads the
server's CPU time (/proc/PID/stat utime + stime) before and after, and the
`facestream_snapshots_total{cause="interval"}` counter, and takes the load report's
server-side p99. It prints, per interval, the median over the rounds of the CPU seconds
per second of session audio, its ratio to no snapshots in the same run, the snapshots
made per session-second and the p99. Interleaving the loads keeps a noisy machine's
drift out of the ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import urllib.request
from pathlib import Path

from serverproc import start

ROOT = Path(__file__).resolve().parents[1]


def cpu_seconds(pid: int) -> float:
    """User plus system CPU time of a process, seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def interval_snapshots(http: str) -> float:
    text = urllib.request.urlopen(f"http://{http}/metrics", timeout=10).read().decode()
    m = re.search(r'^facestream_snapshots_total\{cause="interval"\} (\S+)$', text, re.M)
    return float(m.group(1)) if m else 0.0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sessions", type=int, default=16)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--intervals", default="0,1,0.5",
                   help="seconds between snapshots, comma-separated; 0 asks for none")
    p.add_argument("--bin-dir", type=Path, default=ROOT / "target" / "debug")
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    intervals = [float(x) for x in a.intervals.split(",")]
    if 0.0 not in intervals:
        intervals.insert(0, 0.0)
    proc, found = start(a.bin_dir / "facestream-server",
                        ["--resume-key", "bench-snapshots-key-of-16-bytes", "--max-sessions", str(a.sessions)])
    runs: dict[float, list[dict]] = {i: [] for i in intervals}
    try:
        for r in range(a.rounds):
            for interval in intervals:
                flags = ["--snapshot-interval-secs", str(interval)] if interval > 0 else []
                cpu0, snaps0 = cpu_seconds(proc.pid), interval_snapshots(found["http"])
                out = subprocess.run(
                    [str(a.bin_dir / "facestream-client"), "--target", f"grpc://{found['grpc']}",
                     *flags, "--json", "load", "--sessions", str(a.sessions),
                     "--duration", str(a.seconds), "--quiet"],
                    capture_output=True, text=True, timeout=a.seconds * 4 + 60)
                rep = json.loads(out.stdout)
                if out.returncode != 0 or rep["failed"] or rep["frames_missing"]:
                    raise SystemExit(f"the load failed: {out.stdout}{out.stderr}")
                audio = a.sessions * a.seconds
                runs[interval].append({
                    "cpu_per_audio_second": (cpu_seconds(proc.pid) - cpu0) / audio,
                    "snapshots_per_session_second": (interval_snapshots(found["http"]) - snaps0) / audio,
                    "server_p99_ms": rep["server"]["p99_ms"],
                })
                if not a.json:
                    print(f"round {r + 1}/{a.rounds}, interval {interval:g} s: "
                          f"{runs[interval][-1]['cpu_per_audio_second'] * 1000:.2f} ms CPU per audio second",
                          file=sys.stderr)
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    base = statistics.median(x["cpu_per_audio_second"] for x in runs[0.0])
    table = []
    for interval in intervals:
        cpu = statistics.median(x["cpu_per_audio_second"] for x in runs[interval])
        table.append({
            "interval_secs": interval,
            "cpu_ms_per_audio_second": round(cpu * 1000, 3),
            "cpu_ratio": round(cpu / base, 4),
            "snapshots_per_session_second": round(
                statistics.median(x["snapshots_per_session_second"] for x in runs[interval]), 3),
            "server_p99_ms": statistics.median(x["server_p99_ms"] for x in runs[interval]),
        })
    if a.json:
        print(json.dumps({"sessions": a.sessions, "seconds": a.seconds, "rounds": a.rounds, "runs": table}))
    else:
        print("| interval | CPU ms per audio s | ratio | snapshots per session-s | server p99 ms |")
        print("|---|---|---|---|---|")
        for t in table:
            name = "none" if t["interval_secs"] == 0 else f"{t['interval_secs']:g} s"
            print(f"| {name} | {t['cpu_ms_per_audio_second']:.2f} | {t['cpu_ratio']:.3f} | "
                  f"{t['snapshots_per_session_second']:.2f} | {t['server_p99_ms']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
