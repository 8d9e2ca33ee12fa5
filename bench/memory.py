"""Bytes per session: the server's RSS over N WebSocket sessions, idle and then active.

    python3 bench/memory.py [--sessions 1000] [--audio-ms 200] [--server target/debug/facestream-server]
                            [-- server flags]

Starts the server on 127.0.0.1 port 0, reads its RSS (/proc/PID/status VmRSS), opens N
sessions that send their config and no audio ("idle"), then sends each of them 200 ms
(`--audio-ms`) of 16 kHz audio in 20 ms chunks and waits for their frames ("active": rings, state and DSP
buffers in use), and prints the growth per session in KiB at each step. The sessions
stay open until the end, so each step's figure includes everything the server holds.

Sessions turn active in two halves. "Active" divides all growth by N, so it also counts
what the server allocates once, on first use (the engine's batch buffers, the first
resampler instances). "Marginal" is what the second half of the sessions added, per
session, on top of their idle cost: what one more active session costs.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import time
from pathlib import Path

import websockets

from serverproc import rss_kib, start

ROOT = Path(__file__).resolve().parents[1]


def settle(pid: int) -> int:
    """RSS once it stops moving (allocators return memory lazily)."""
    last = rss_kib(pid)
    for _ in range(20):
        time.sleep(0.25)
        now = rss_kib(pid)
        if abs(now - last) < 64:
            return now
        last = now
    return last


async def main_async(args) -> dict:
    proc, found = start(args.server, args.server_args)
    http = found["http"]
    try:
        await asyncio.sleep(0.5)
        base = settle(proc.pid)
        socks = []
        for i in range(args.sessions):
            ws = await websockets.connect(f"ws://{http}/v1/animate", max_size=None, compression=None)
            await ws.send(json.dumps({"type": "config", "sample_rate": 16000, "encoding": "pcm_s16le",
                                      "channels": 1, "fps": 30}))
            started = json.loads(await ws.recv())
            assert started["type"] == "started", started
            socks.append(ws)
        idle = settle(proc.pid)
        # --audio-ms (200) of a 220 Hz tone per session, in 20 ms chunks; 6 frames each
        # come back at 200 ms.
        chunk = b"".join(int(8000 * math.sin(2 * math.pi * 220 * t / 16000)).to_bytes(2, "little", signed=True)
                         for t in range(320))
        frames = math.ceil(args.audio_ms / 1000 * 30 - 1e-9)

        async def drain(ws):
            got = 0
            while got < frames - 1:  # the last frame's window needs audio not yet sent
                m = json.loads(await ws.recv())
                if m["type"] == "frame":
                    got += 1

        async def activate(group):
            for _ in range(max(1, round(args.audio_ms / 20))):
                await asyncio.gather(*(ws.send(chunk) for ws in group))
            await asyncio.wait_for(asyncio.gather(*(drain(ws) for ws in group)), 120)

        half = len(socks) // 2
        await activate(socks[:half])
        first_half = settle(proc.pid)
        await activate(socks[half:])
        active = settle(proc.pid)
        for ws in socks:
            await ws.close()
        n = args.sessions
        idle_per = (idle - base) / n
        return {"sessions": n, "base_kib": base, "idle_kib_per_session": idle_per,
                "active_kib_per_session": (active - base) / n,
                "marginal_active_kib_per_session": idle_per + (active - first_half) / (n - half)}
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sessions", type=int, default=1000)
    p.add_argument("--audio-ms", type=float, default=200.0,
                   help="audio each session sends to turn active, ms (in 20 ms chunks)")
    p.add_argument("--server", default=str(ROOT / "target" / "debug" / "facestream-server"))
    p.add_argument("server_args", nargs="*", help="extra server flags (after --)")
    args = p.parse_args()
    r = asyncio.run(main_async(args))
    print(f"{r['sessions']} WebSocket sessions: {r['idle_kib_per_session']:.1f} KiB per idle session, "
          f"{r['active_kib_per_session']:.1f} KiB per active session, {r['marginal_active_kib_per_session']:.1f} KiB "
          f"marginal (server base RSS {r['base_kib'] / 1024:.0f} MiB)", flush=True)
    print(json.dumps(r))


if __name__ == "__main__":
    main()
