"""How many real-time sessions one Python process drives:

    python3 -m facestream.load grpc://127.0.0.1:50051 --sessions 100 --seconds 20

Each session streams the same audio (a WAV file, or a synthetic voice-like signal) in 20
ms chunks at real time and reads its frames as they come, all on one event loop. A frame
is late when it arrives more than one frame interval after the chunk that completed its
audio was sent. Prints (or `--json` writes) the sessions, frames, the share of late
frames, end-to-end latency percentiles, and this process's CPU time against the wall
clock; exits non-zero when a session failed or a frame is missing.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import resource
import sys
import time
from typing import List, Optional

from .session import connect

CHUNK_S = 0.02


def voice_like(seconds: float, rate: int) -> bytes:
    """A buzz at a syllable rate: energy that comes and goes like speech (no file needed)."""
    import array
    n = int(seconds * rate)
    out = array.array("h")
    for i in range(n):
        t = i / rate
        env = 0.5 + 0.5 * math.sin(2 * math.pi * 4 * t)
        s = sum(math.sin(2 * math.pi * f * t) / k for k, f in enumerate((140, 280, 700, 1200), 1))
        out.append(int(6000 * env * s / 2))
    return out.tobytes()


def read_wav(path: str, rate: int) -> bytes:
    import wave
    with wave.open(path) as w:
        if w.getnchannels() != 1 or w.getsampwidth() != 2 or w.getframerate() != rate:
            raise SystemExit(f"{path}: want 16-bit mono at {rate} Hz (sox IN -r {rate} -c 1 -b 16 OUT)")
        return w.readframes(w.getnframes())


async def one(target: str, pcm: bytes, rate: int, fps: float, start: float, options: dict) -> dict:
    chunk = int(rate * CHUNK_S) * 2
    sent_at: List[float] = []  # end time of each chunk, by chunk number
    late = arrivals = 0
    e2e: List[float] = []
    async with connect(target, sample_rate=rate, fps=fps, **options) as s:
        async def sender():
            for k, i in enumerate(range(0, len(pcm), chunk)):
                delay = start + k * CHUNK_S - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
                sent_at.append(time.monotonic())
                await s.send(pcm[i:i + chunk])
            await s.end()
        task = asyncio.ensure_future(sender())
        async for f in s:
            now = time.monotonic()
            arrivals += 1
            # The chunk whose end first covers this frame's time (and the resampler's
            # delay) completed its audio.
            need = f.index / fps + s.started.resampler_delay_ms / 1000
            k = max(int(math.ceil(need / CHUNK_S - 1e-9)) - 1, 0)
            if k < len(sent_at):
                d = now - sent_at[k]
                e2e.append(d)
                late += d > 1 / fps
        await task
        owed = s.ended.frames if s.ended else -1
    return {"frames": arrivals, "owed": owed, "late": late, "e2e": e2e}


async def run(target: str, sessions: int, seconds: float, rate: int, fps: float, wav: Optional[str],
              options: dict) -> dict:
    pcm = read_wav(wav, rate) if wav else voice_like(seconds, rate)
    pcm = pcm[: int(seconds * rate) * 2]
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    wall0 = time.monotonic()
    start = wall0 + 0.5
    results = await asyncio.gather(*(one(target, pcm, rate, fps, start + (k % 50) * CHUNK_S / 50, options)
                                     for k in range(sessions)), return_exceptions=True)
    wall = time.monotonic() - wall0
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    failed = [r for r in results if isinstance(r, BaseException)]
    ok = [r for r in results if not isinstance(r, BaseException)]
    e2e = sorted(d for r in ok for d in r["e2e"])
    frames = sum(r["frames"] for r in ok)
    pct = lambda q: round(1000 * e2e[min(int(q * len(e2e)), len(e2e) - 1)], 2) if e2e else None  # noqa: E731
    cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    return {
        "target": target, "sessions": sessions, "seconds": seconds, "fps": fps,
        "failed": len(failed), "errors": sorted({f"{type(e).__name__}: {e}" for e in failed})[:5],
        "frames": frames, "missing": sum(max(r["owed"] - r["frames"], 0) for r in ok),
        "late_fraction": round(sum(r["late"] for r in ok) / max(len(e2e), 1), 4),
        "e2e_ms_p50": pct(0.5), "e2e_ms_p99": pct(0.99),
        "client_cpu_seconds": round(cpu, 2), "wall_seconds": round(wall, 2),
        "client_cpu_share_of_one_core": round(cpu / wall, 3),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python3 -m facestream.load", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("target", help="grpc://host:port or ws://host:port")
    p.add_argument("--sessions", type=int, default=100)
    p.add_argument("--seconds", type=float, default=20.0, help="audio per session")
    p.add_argument("--rate", type=int, default=16000)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--wav", help="16-bit mono WAV at --rate (default: a synthetic voice-like signal)")
    p.add_argument("--rig", default="arkit_52")
    p.add_argument("--api-key")
    p.add_argument("--json", action="store_true", help="one JSON object instead of lines")
    a = p.parse_args(argv)
    if a.sessions < 1 or a.seconds <= 0:
        p.error("--sessions must be at least 1 and --seconds above 0")
    res = asyncio.run(run(a.target, a.sessions, a.seconds, a.rate, a.fps, a.wav, {"rig": a.rig, "api_key": a.api_key}))
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k}: {v}")
    return 1 if res["failed"] or res["missing"] else 0


if __name__ == "__main__":
    sys.exit(main())
