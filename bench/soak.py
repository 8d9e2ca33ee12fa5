"""A steady load for a long time: does the server hold its memory and its latency?

    python3 bench/soak.py [--seconds 1800] [--sessions 40] [--transport grpc|websocket]
                          [--bin-dir target/debug] [--json] [--gate] [-- server flags]

Starts the server on 127.0.0.1 port 0 and `facestream-client load` against it: the
sessions start together and each streams real-time speech-like audio for the whole run.
Every `--sample-secs` it reads the server's RSS (/proc/PID/status VmRSS) and scrapes
`facestream_frame_latency_seconds`. The first `--warmup-secs` are left out; of the rest,
the first and last fifths are compared:

- RSS growth: mean RSS of the last fifth over that of the first, less one;
- p99 drift: the p99 of the frames made in the last fifth over that of the first fifth,
  less one (each p99 interpolated within the histogram's buckets, as Prometheus'
  histogram_quantile does);
- frames lost: the client's `frames_missing` (owed and never received), and its
  failed sessions.

`--gate` exits 1 unless RSS growth < 5 %, p99 drift < 20 % and nothing is lost; without
it only lost frames or failed sessions fail the run (what CI checks: a 60-second run
says nothing about timing on a shared machine). BENCHMARKS.md has a 30-minute run.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from serverproc import rss_kib, start

ROOT = Path(__file__).resolve().parents[1]
METRIC = "facestream_frame_latency_seconds_bucket"


def buckets(http: str) -> dict[float, float]:
    """Cumulative counts by upper bound, summed over every label set."""
    text = urllib.request.urlopen(f"http://{http}/metrics", timeout=10).read().decode()
    out: dict[float, float] = {}
    for line in text.splitlines():
        if line.startswith(METRIC):
            le = re.search(r'le="([^"]+)"', line).group(1)
            bound = float("inf") if le == "+Inf" else float(le)
            out[bound] = out.get(bound, 0.0) + float(line.rsplit(" ", 1)[1])
    return out


def quantile(q: float, before: dict[float, float], after: dict[float, float]) -> float | None:
    """The q-quantile of the observations between two scrapes, in ms, interpolated
    linearly within its bucket."""
    bounds = sorted(after)
    counts = [after[b] - before.get(b, 0.0) for b in bounds]
    total = counts[-1] if counts else 0.0
    if total <= 0:
        return None
    rank = q * total
    low, below = 0.0, 0.0
    for bound, cum in zip(bounds, counts):
        if cum >= rank:
            if bound == float("inf"):
                return low * 1000.0
            inside = cum - below
            return (low + (bound - low) * ((rank - below) / inside if inside else 1.0)) * 1000.0
        low, below = bound, cum
    return None


def fmt(ms: float | None) -> str:
    return "n/a" if ms is None else f"{ms:.2f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=1800.0, help="length of the load")
    ap.add_argument("--sessions", type=int, default=40)
    ap.add_argument("--transport", choices=["grpc", "websocket"], default="grpc")
    ap.add_argument("--warmup-secs", type=float, default=None, help="default: a tenth of the run, at most 60")
    ap.add_argument("--sample-secs", type=float, default=5.0)
    ap.add_argument("--bin-dir", type=Path, default=ROOT / "target" / "debug")
    ap.add_argument("--json", action="store_true", help="print the report as JSON")
    ap.add_argument("--gate", action="store_true", help="fail on RSS growth >= 5%% or p99 drift >= 20%% too")
    ap.add_argument("server_flags", nargs="*", help="after --: flags for the server")
    a = ap.parse_args()
    warmup = a.warmup_secs if a.warmup_secs is not None else min(60.0, a.seconds / 10)
    if a.seconds <= warmup + 5 * a.sample_secs:
        ap.error("--seconds must leave at least five samples after the warm-up")

    server, found = start(a.bin_dir / "facestream-server", ["--drain-grace-secs", "0", *a.server_flags])
    target = f"grpc://{found['grpc']}" if a.transport == "grpc" else f"ws://{found['http']}/v1/animate"
    client = subprocess.Popen(
        [str(a.bin_dir / "facestream-client"), "--target", target, "--json", "load",
         "--sessions", str(a.sessions), "--duration", str(a.seconds), "--ramp", "1000", "--quiet",
         "--max-errors", "1000000000"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    samples: list[tuple[float, int, dict[float, float]]] = []
    begin = time.monotonic()
    try:
        next_at = begin + a.sample_secs
        while client.poll() is None:
            time.sleep(max(0.0, next_at - time.monotonic()))
            next_at += a.sample_secs
            t = time.monotonic() - begin
            if t > a.seconds:
                continue  # the sessions are ending: not steady any more
            samples.append((t, rss_kib(server.pid), buckets(found["http"])))
            if not a.json:
                print(f"[{t:7.1f}s] rss {samples[-1][1] / 1024:7.1f} MiB", file=sys.stderr, flush=True)
        out, err = client.communicate(timeout=60)
    finally:
        if client.poll() is None:
            client.kill()
        server.terminate()
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
    try:
        load = json.loads(out)
    except json.JSONDecodeError:
        raise SystemExit(f"the load client printed no report:\n{out}\n{err}")
    steady = [s for s in samples if s[0] >= warmup]
    if len(steady) < 5:
        raise SystemExit(f"only {len(steady)} samples after the warm-up")
    fifth = max(1, len(steady) // 5)
    first, last = steady[:fifth], steady[-fifth:]
    rss_first = sum(s[1] for s in first) / len(first)
    rss_last = sum(s[1] for s in last) / len(last)
    # Frames made within each fifth: the histogram's growth from its start to its end.
    p99_first = quantile(0.99, steady[0][2], first[-1][2])
    p99_last = quantile(0.99, last[0][2] if len(last) > 1 else steady[-2][2], last[-1][2])
    report = {
        "seconds": a.seconds,
        "sessions": a.sessions,
        "transport": a.transport,
        "warmup_seconds": warmup,
        "samples": len(steady),
        "rss_first_mib": rss_first / 1024,
        "rss_last_mib": rss_last / 1024,
        "rss_growth": rss_last / rss_first - 1,
        "p99_first_ms": p99_first,
        "p99_last_ms": p99_last,
        "p99_drift": (p99_last / p99_first - 1) if p99_first and p99_last is not None else None,
        "frames_expected": load["frames_expected"],
        "frames_received": load["frames_received"],
        "frames_lost": load["frames_missing"],
        "sessions_failed": load["failed"],
        "client_server_p99_ms": load["server"]["p99_ms"],
        "client_end_to_end_p99_ms": load["end_to_end"]["p99_ms"],
    }
    failures = []
    if report["frames_lost"] or report["sessions_failed"]:
        failures.append(f"{report['frames_lost']} frames lost, {report['sessions_failed']} sessions failed")
    if a.gate:
        if report["rss_growth"] >= 0.05:
            failures.append(f"RSS grew {report['rss_growth']:.1%}")
        if report["p99_drift"] is None or report["p99_drift"] >= 0.20:
            failures.append(f"p99 drifted {report['p99_drift']}")
    report["failures"] = failures
    if a.json:
        print(json.dumps(report, indent=2))
    else:
        drift = "n/a" if report["p99_drift"] is None else f"{report['p99_drift']:+.1%}"
        print(f"soak: {a.sessions} {a.transport} sessions for {a.seconds:.0f} s (warm-up {warmup:.0f} s, "
              f"{len(steady)} samples)\n"
              f"  RSS    {report['rss_first_mib']:.1f} -> {report['rss_last_mib']:.1f} MiB ({report['rss_growth']:+.1%})\n"
              f"  p99    {fmt(p99_first)} -> {fmt(p99_last)} ms ({drift})\n"
              f"  frames {report['frames_received']} of {report['frames_expected']}, "
              f"{report['frames_lost']} lost, {report['sessions_failed']} sessions failed")
        for f in failures:
            print(f"  FAIL {f}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
