"""Clients that misbehave at the socket: one that never reads must not hold its place for
long, however large the kernel's buffers would have grown."""

import base64
import json
import math
import os
import socket
import struct
import threading
import time

from conftest import spawn_server, stop_server

CHUNK = 640  # 20 ms at 16 kHz s16


def _frame(opcode, payload):
    """A masked client frame (RFC 6455 5.2)."""
    head = bytes([0x80 | opcode])
    n = len(payload)
    if n < 126:
        head += bytes([0x80 | n])
    elif n < 1 << 16:
        head += bytes([0x80 | 126]) + struct.pack("!H", n)
    else:
        head += bytes([0x80 | 127]) + struct.pack("!Q", n)
    mask = os.urandom(4)
    return head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


def _non_reader(addr, stop):
    """Opens a WebSocket session, then sends real-time audio and never reads a byte."""
    host, port = addr.rsplit(":", 1)
    s = socket.create_connection((host, int(port)), timeout=10)
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f"GET /v1/animate HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    answer = b""
    while b"\r\n\r\n" not in answer:
        answer += s.recv(1)  # the upgrade's answer, byte by byte: nothing past it is read
    assert b" 101 " in answer.split(b"\r\n")[0], answer
    s.sendall(_frame(1, json.dumps({"type": "config", "sample_rate": 16000, "encoding": "pcm_s16le"}).encode()))
    silence_and_tone = bytes(CHUNK)
    t0, sent = time.monotonic(), 0
    try:
        while not stop.is_set():
            s.sendall(_frame(2, silence_and_tone))
            sent += 1
            ahead = t0 + sent * 0.02 - time.monotonic()
            if ahead > 0:
                stop.wait(ahead)
    except OSError:
        pass  # the server closed the session
    finally:
        s.close()


def test_a_websocket_client_that_never_reads_frees_its_place_within_the_send_timeout():
    import asyncio
    import websockets
    send_timeout = 2.0
    proc, found = spawn_server(["--max-sessions", "1", "--send-timeout-secs", str(send_timeout)])
    stop = threading.Event()
    hog = threading.Thread(target=_non_reader, args=(found["http"], stop), daemon=True)

    async def admitted():
        """Whether a new session gets in now (the only place is the non-reader's)."""
        async with websockets.connect(f"ws://{found['http']}/v1/animate", open_timeout=10) as ws:
            await ws.send(json.dumps({"type": "config", "sample_rate": 16000, "encoding": "pcm_s16le"}))
            m = json.loads(await ws.recv())
            return m["type"] == "started"

    try:
        began = time.monotonic()
        hog.start()
        freed = None
        while time.monotonic() - began < 60:
            try:
                if asyncio.run(admitted()):
                    freed = time.monotonic() - began
                    break
            except websockets.exceptions.ConnectionClosed:
                pass
            time.sleep(0.5)
    finally:
        stop.set()
        hog.join(timeout=10)
        stop_server(proc)
    print(f"a non-reading WebSocket client's place was free again after {freed} s (send timeout {send_timeout} s)")
    assert freed is not None, "the non-reading client held its place for a minute"
    # The server pings every send timeout and gives up when none is answered for twice
    # that; waiting for its frames to fill the buffers took 12 s here, and longer the
    # smaller the frames, since the client's kernel grows its receive buffer as they come.
    assert freed < 2 * send_timeout + 3, freed
