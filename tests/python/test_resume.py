"""Resuming with clients we did not write: websockets drops its TCP connection mid-session
and resumes by token; grpcio takes a drained session's snapshot to a second server;
websockets keeps the last of the snapshots it asked for and, after `kill -9` of its
server, goes on from it on another. Each gets every frame of the audio, once, in order."""

import asyncio
import base64
import json
import math
import queue
import threading

import grpc

from conftest import grpc_reason, spawn_server, stop_server

KEY = "python-replicas-share-this-key"
CHUNK = 640  # 20 ms at 16 kHz s16


def queued(q):
    """The requests put on `q`, as a request iterator for grpcio, until a None."""
    while True:
        r = q.get()
        if r is None:
            return
        yield r


def first_half(fs, pcm):
    """A queue holding a 16 kHz s16 session's config and the first half of `pcm` in
    chunks (the rest is for the resume), and where that half ends, in bytes."""
    requests = queue.Queue()
    requests.put(fs.AnimateRequest(config=fs.SessionConfig(
        sample_rate=16000, encoding=fs.AUDIO_ENCODING_PCM_S16LE)))
    half = len(pcm) // 2 // CHUNK * CHUNK
    for i in range(0, half, CHUNK):
        requests.put(fs.AnimateRequest(audio=fs.AudioChunk(pcm=pcm[i:i + CHUNK])))
    return requests, half


def owed(samples):
    return math.ceil(samples * 30 / 16000 - 1e-9)


def test_websockets_resumes_by_token_after_its_connection_drops(speech16k):
    import websockets
    pcm, samples = speech16k
    proc, found = spawn_server([])
    url = f"ws://{found['http']}/v1/animate"
    config = {"type": "config", "sample_rate": 16000, "encoding": "pcm_s16le"}

    async def scenario():
        indices = []
        ws = await websockets.connect(url, open_timeout=10)
        await ws.send(json.dumps(config))
        started = json.loads(await ws.recv())
        token = started["resume_token"]
        assert len(token) == 32 and started["next_frame"] == 0
        half = len(pcm) // 2 // CHUNK * CHUNK
        for i in range(0, half, CHUNK):
            await ws.send(pcm[i:i + CHUNK])
        # Take some frames, then the network fails: no close frame, no end.
        while len(indices) < 10:
            m = json.loads(await ws.recv())
            if m["type"] == "frame":
                indices.append(m["index"])
        ws.transport.abort()
        await asyncio.sleep(0.3)
        resumed = None
        for _ in range(20):
            ws = await websockets.connect(url, open_timeout=10)
            await ws.send(json.dumps({"type": "config", "resume_token": token,
                                      "resume_from_frame": indices[-1] + 1}))
            m = json.loads(await ws.recv())
            if m["type"] == "started":
                resumed = m
                break
            assert m.get("reason") == "RESUME_TOKEN_UNKNOWN", m
            await ws.close()
            await asyncio.sleep(0.2)
        assert resumed and resumed["resumed"] and resumed["next_frame"] == indices[-1] + 1
        # The audio goes on from where the server has it.
        at = resumed["audio_samples"] * 2
        assert 0 < at <= half
        for i in range(at, len(pcm), CHUNK):
            await ws.send(pcm[i:i + CHUNK])
        await ws.send(json.dumps({"type": "end"}))
        ended = None
        async for m in ws:
            m = json.loads(m)
            if m["type"] == "frame":
                indices.append(m["index"])
            elif m["type"] == "ended":
                ended = m
        assert ended["reason"] == "completed" and ws.close_code == 1000
        return indices, ended

    try:
        indices, ended = asyncio.run(scenario())
    finally:
        stop_server(proc)
    assert indices == list(range(owed(samples))), indices
    assert ended["frames"] == owed(samples)


def test_grpcio_resumes_a_drained_session_on_another_server(pb, speech16k):
    fs, fs_grpc = pb
    pcm, samples = speech16k
    flags = ["--resume-key", KEY, "--shutdown-timeout-secs", "0.5"]
    a, found_a = spawn_server(flags)
    b, found_b = spawn_server(flags)
    try:
        requests, half = first_half(fs, pcm)

        indices, snapshot = [], None
        with grpc.insecure_channel(found_a["grpc"]) as channel:
            responses = fs_grpc.FaceAnimationStub(channel).Animate(queued(requests), timeout=30)
            threading.Timer(0.5, a.terminate).start()
            try:
                for r in responses:
                    kind = r.WhichOneof("kind")
                    if kind == "frame":
                        indices.append(r.frame.index)
                    elif kind == "snapshot":
                        snapshot = r.snapshot
                    elif kind == "ended":
                        assert r.ended.reason == fs.END_REASON_DRAINING
                raise AssertionError("a drained session ends with UNAVAILABLE")
            except grpc.RpcError as e:
                assert e.code() == grpc.StatusCode.UNAVAILABLE, e
            finally:
                requests.put(None)
        assert snapshot is not None and snapshot.next_frame == len(indices)
        assert indices == list(range(len(indices)))
        rest = [fs.AnimateRequest(config=fs.SessionConfig(
            resume_snapshot=snapshot.data, resume_from_frame=snapshot.next_frame))]
        at = snapshot.audio_samples * 2
        rest += [fs.AnimateRequest(audio=fs.AudioChunk(pcm=pcm[i:i + CHUNK]))
                 for i in range(at, len(pcm), CHUNK)]
        rest.append(fs.AnimateRequest(end=fs.EndOfAudio()))
        with grpc.insecure_channel(found_b["grpc"]) as channel:
            got = list(fs_grpc.FaceAnimationStub(channel).Animate(iter(rest), timeout=30))
        assert got[0].started.resumed and got[0].started.next_frame == snapshot.next_frame
        indices += [r.frame.index for r in got if r.WhichOneof("kind") == "frame"]
        assert got[-1].ended.reason == fs.END_REASON_COMPLETED
        assert indices == list(range(owed(samples)))
        assert got[-1].ended.frames == owed(samples)
    finally:
        a.wait(timeout=20)
        stop_server(b)


def test_websockets_goes_on_from_its_last_snapshot_after_its_server_is_killed(speech16k):
    import websockets
    pcm, samples = speech16k
    a, found_a = spawn_server(["--resume-key", KEY])
    b, found_b = spawn_server(["--resume-key", KEY])

    async def scenario():
        frames, snapshots = {}, []
        ws = await websockets.connect(f"ws://{found_a['http']}/v1/animate", open_timeout=10)
        await ws.send(json.dumps({"type": "config", "sample_rate": 16000,
                                  "encoding": "pcm_s16le", "snapshot_interval_ms": 500}))
        assert json.loads(await ws.recv())["type"] == "started"
        most = len(pcm) * 3 // 4 // CHUNK * CHUNK
        for i in range(0, most, CHUNK):
            await ws.send(pcm[i:i + CHUNK])
        # Frames past a snapshot, then the server dies.
        while not snapshots or len(frames) < snapshots[-1]["next_frame"] + 5:
            m = json.loads(await asyncio.wait_for(ws.recv(), 10))
            if m["type"] == "frame":
                frames[m["index"]] = m["weights"]
            elif m["type"] == "snapshot":
                assert m["next_frame"] == len(frames)
                snapshots.append(m)
        a.kill()
        a.wait(timeout=10)
        last = snapshots[-1]
        assert [s["next_frame"] for s in snapshots] == [15 * (k + 1) for k in range(len(snapshots))]
        ws = await websockets.connect(f"ws://{found_b['http']}/v1/animate", open_timeout=10)
        await ws.send(json.dumps({"type": "config", "resume_snapshot": last["data"],
                                  "resume_from_frame": last["next_frame"]}))
        started = json.loads(await ws.recv())
        assert started["resumed"] and started["next_frame"] == last["next_frame"], started
        assert started["audio_samples"] == last["audio_samples"]
        for i in range(last["audio_samples"] * 2, len(pcm), CHUNK):
            await ws.send(pcm[i:i + CHUNK])
        await ws.send(json.dumps({"type": "end"}))
        again, ended = [], None
        async for m in ws:
            m = json.loads(m)
            if m["type"] == "frame":
                again.append((m["index"], m["weights"]))
            elif m["type"] == "ended":
                ended = m
        return frames, last, again, ended

    try:
        frames, last, again, ended = asyncio.run(scenario())
    finally:
        stop_server(b)
    assert len(base64.b64decode(last["data"])) > 0
    # The frames after the snapshot come again, equal; then the rest, to ceil(D·fps).
    assert [i for i, _ in again] == list(range(last["next_frame"], owed(samples)))
    for i, w in again:
        if i in frames:
            assert max(abs(x - y) for x, y in zip(w, frames[i])) <= 1e-5, i
    assert ended["reason"] == "completed" and ended["frames"] == owed(samples)


def test_grpcio_cancel_parks_the_session_and_refused_resumes_leave_it_parked(pb, speech16k):
    """A request stream that ends in RST_STREAM(CANCEL) (grpcio's `cancel()`, a deadline,
    a proxy whose client went away) is a lost connection, not the end of the audio: the
    session is parked under its token. Resumes that are refused (a frame out of reach, a
    config that differs) leave it parked, and the right one then takes it back."""
    fs, fs_grpc = pb
    pcm, samples = speech16k
    proc, found = spawn_server([])
    try:
        requests, half = first_half(fs, pcm)

        indices, token = [], None
        with grpc.insecure_channel(found["grpc"]) as channel:
            stub = fs_grpc.FaceAnimationStub(channel)
            call = stub.Animate(queued(requests), timeout=30)
            try:
                for r in call:
                    kind = r.WhichOneof("kind")
                    if kind == "started":
                        token = r.started.resume_token
                    elif kind == "frame":
                        indices.append(r.frame.index)
                        if len(indices) == 10:
                            call.cancel()
            except grpc.RpcError as e:
                assert e.code() == grpc.StatusCode.CANCELLED, e
            finally:
                requests.put(None)
            assert token and indices == list(range(10))

            def resume(**config):
                return list(stub.Animate(iter([fs.AnimateRequest(config=fs.SessionConfig(
                    resume_token=token, **config))]), timeout=30))

            # The server parks the session once it has read the cancel: wait for that.
            for _ in range(50):
                try:
                    resume(resume_from_frame=10**6)
                except grpc.RpcError as e:
                    assert e.code() == grpc.StatusCode.INVALID_ARGUMENT, e
                    if grpc_reason(e) == "RESUME_TOKEN_UNKNOWN":
                        continue
                    assert "out of reach" in e.details(), e.details()
                    break
            else:
                raise AssertionError("the cancelled session was never parked")
            for wrong, needle in (({"resume_from_frame": 10**6}, "out of reach"),
                                  ({"resume_from_frame": 10, "sample_rate": 8000}, "sample_rate differs"),
                                  ({"resume_from_frame": 10, "model": "lookahead"}, "model differs")):
                try:
                    resume(**wrong)
                    raise AssertionError(f"{wrong} was not refused")
                except grpc.RpcError as e:
                    assert e.code() == grpc.StatusCode.INVALID_ARGUMENT and needle in e.details(), e.details()
            # The right resume, with the rest of the audio: every frame, once, in order.
            first = fs.AnimateRequest(config=fs.SessionConfig(resume_token=token, resume_from_frame=10))
            audio_from = queue.Queue()

            def tail():
                yield first
                at = audio_from.get(timeout=30)
                for i in range(at, len(pcm), CHUNK):
                    yield fs.AnimateRequest(audio=fs.AudioChunk(pcm=pcm[i:i + CHUNK]))
                yield fs.AnimateRequest(end=fs.EndOfAudio())

            ended = None
            for r in stub.Animate(tail(), timeout=30):
                kind = r.WhichOneof("kind")
                if kind == "started":
                    assert r.started.resumed and r.started.next_frame == 10
                    assert 0 < r.started.audio_samples * 2 <= half
                    audio_from.put(r.started.audio_samples * 2)
                elif kind == "frame":
                    indices.append(r.frame.index)
                elif kind == "ended":
                    ended = r.ended
            assert ended is not None and ended.reason == fs.END_REASON_COMPLETED
            assert indices == list(range(owed(samples))), indices
    finally:
        stop_server(proc)


def test_a_churning_tenant_never_evicts_another_tenants_parked_session(speech16k, tmp_path):
    """A tenant capped at 3 live sessions that drops 45 connections keeps at most 3 of
    them parked, its own oldest giving way; another tenant's parked session stays and
    resumes. The parked table is the size of --max-sessions (8 here), so before the fix
    the churn filled it and evicted the other tenant's session."""
    import websockets
    pcm, samples = speech16k
    keys = tmp_path / "keys.txt"
    keys.write_text("quiet:quiet-key-0123456789abcdef\nnoisy:noisy-key-0123456789abcdef:3\n")
    proc, found = spawn_server(["--api-keys-file", str(keys), "--max-sessions", "8"])
    url = f"ws://{found['http']}/v1/animate"
    config = {"type": "config", "sample_rate": 16000, "encoding": "pcm_s16le"}

    async def drop_one(key):
        """A session that gets its first frame, then loses its connection (no close frame)."""
        ws = await websockets.connect(url, open_timeout=10, additional_headers={"Authorization": f"Bearer {key}"})
        await ws.send(json.dumps(config))
        started = json.loads(await ws.recv())
        assert started["type"] == "started", started
        for i in range(0, 16000 * 2, CHUNK):
            await ws.send(pcm[i:i + CHUNK])
        while json.loads(await ws.recv())["type"] != "frame":
            pass
        ws.transport.abort()
        return started["resume_token"]

    async def resume(key, token):
        """The resume's first answer: `started`, or the error's message."""
        for _ in range(50):
            ws = await websockets.connect(url, open_timeout=10, additional_headers={"Authorization": f"Bearer {key}"})
            await ws.send(json.dumps({"type": "config", "resume_token": token, "resume_from_frame": 0}))
            m = json.loads(await ws.recv())
            await ws.close()
            if m["type"] == "started" or m.get("reason") != "RESUME_TOKEN_UNKNOWN":
                return m
            await asyncio.sleep(0.1)
        return m

    async def scenario():
        quiet = await drop_one("quiet-key-0123456789abcdef")
        noisy = []
        for _ in range(45):
            noisy.append(await drop_one("noisy-key-0123456789abcdef"))
        # The churning tenant's newest is parked; its oldest gave way to its own.
        assert (await resume("noisy-key-0123456789abcdef", noisy[-1]))["type"] == "started"
        old = await resume("noisy-key-0123456789abcdef", noisy[0])
        assert old["type"] == "error" and old.get("reason") == "RESUME_TOKEN_UNKNOWN", old
        # Another tenant's key cannot take the quiet tenant's session, and trying leaves it.
        other = await resume("noisy-key-0123456789abcdef", quiet)
        assert other["type"] == "error" and "another API key's tenant" in other["message"], other
        return await resume("quiet-key-0123456789abcdef", quiet)

    try:
        got = asyncio.run(scenario())
    finally:
        stop_server(proc)
    assert got["type"] == "started" and got["resumed"], got


def test_key_tenants_come_from_the_keys_not_their_lines(speech16k, tmp_path):
    """An unnamed key's tenant is derived from the key, so removing the line above it and
    reloading (SIGHUP) does not hand it the parked session of the key that was there; and
    a '#' inside a key is part of the key, not the start of a comment."""
    import signal
    import websockets
    pcm, samples = speech16k
    keys = tmp_path / "keys.txt"
    first, second, hashy = "first-key-0123456789abcdef", "second-key-0123456789abcdef", "abc#defghijklmnopqrstuvwxyz0123"
    keys.write_text(f"{first}\n{second}\nacme:{hashy}\n")
    proc, found = spawn_server(["--api-keys-file", str(keys)])
    url = f"ws://{found['http']}/v1/animate"
    config = {"type": "config", "sample_rate": 16000, "encoding": "pcm_s16le"}

    def auth(key):
        return {"Authorization": f"Bearer {key}"}

    async def first_message(key, message):
        """The server's first answer: its message, or the close it sent (a refused key is
        answered at once, maybe before the config is read)."""
        ws = await websockets.connect(url, open_timeout=10, additional_headers=auth(key))
        try:
            await ws.send(json.dumps(message))
            m = json.loads(await ws.recv())
        except websockets.exceptions.ConnectionClosed as e:
            return {"type": "error", "code": e.rcvd.code, "message": e.rcvd.reason}
        await ws.close()
        if m["type"] == "error":
            m["code"] = ws.close_code
        return m

    async def scenario():
        # The whole key with a '#' in it works; what a comment rule would cut it to does not.
        assert (await first_message(hashy, config))["type"] == "started"
        cut = await first_message("abc", config)
        assert cut["type"] == "error" and cut["code"] == 4401, cut
        ws = await websockets.connect(url, open_timeout=10, additional_headers=auth(first))
        await ws.send(json.dumps(config))
        token = json.loads(await ws.recv())["resume_token"]
        for i in range(0, 16000 * 2, CHUNK):
            await ws.send(pcm[i:i + CHUNK])
        while json.loads(await ws.recv())["type"] != "frame":
            pass
        ws.transport.abort()
        keys.write_text(f"{second}\nacme:{hashy}\n")
        proc.send_signal(signal.SIGHUP)
        # The reload has happened once the removed key is refused.
        for _ in range(100):
            m = await first_message(first, config)
            if m["type"] == "error" and m["code"] == 4401:
                break
            await asyncio.sleep(0.1)
        else:
            raise AssertionError("the reload never took the first key away")
        for _ in range(50):
            m = await first_message(second, {"type": "config", "resume_token": token, "resume_from_frame": 0})
            if m["type"] != "error" or m.get("reason") != "RESUME_TOKEN_UNKNOWN":
                return m
            await asyncio.sleep(0.1)
        return m

    try:
        got = asyncio.run(scenario())
    finally:
        stop_server(proc)
    assert got["type"] == "error" and "another API key's tenant" in got["message"], got


def test_max_session_secs_counts_a_resumed_sessions_whole_life(speech16k):
    """--max-session-secs 3: a session that streams in real time for about 2 s, loses its
    connection and resumes by token ends with max_duration about 3 s after it began, not
    3 s after the resume (before the fix each connection got a fresh cap)."""
    import time
    import websockets
    pcm, samples = speech16k
    proc, found = spawn_server(["--max-session-secs", "3"])
    url = f"ws://{found['http']}/v1/animate"

    async def send_paced(ws, start, stop_at):
        """Audio from byte `start` at the real-time rate until `stop_at` (monotonic) or the
        end of the clip (then from the start again); returns the byte offset reached."""
        at, t0, sent = start, time.monotonic(), 0
        while time.monotonic() < stop_at:
            chunk = pcm[at % len(pcm):at % len(pcm) + CHUNK]
            if len(chunk) < CHUNK:
                chunk = pcm[:CHUNK]
            await ws.send(chunk)
            at += CHUNK
            sent += CHUNK
            ahead = t0 + sent / 2 / 16000 - time.monotonic()
            if ahead > 0:
                await asyncio.sleep(ahead)
        return at

    async def scenario():
        begun = time.monotonic()
        ws = await websockets.connect(url, open_timeout=10)
        await ws.send(json.dumps({"type": "config", "sample_rate": 16000, "encoding": "pcm_s16le"}))
        token = json.loads(await ws.recv())["resume_token"]
        await send_paced(ws, 0, begun + 2.0)
        last = -1
        while True:  # the frames made so far, up to the audio sent
            try:
                m = json.loads(await asyncio.wait_for(ws.recv(), timeout=0.5))
            except asyncio.TimeoutError:
                break
            if m["type"] == "frame":
                last = m["index"]
        ws.transport.abort()
        for _ in range(50):
            ws = await websockets.connect(url, open_timeout=10)
            await ws.send(json.dumps({"type": "config", "resume_token": token, "resume_from_frame": last + 1}))
            started = json.loads(await ws.recv())
            if started["type"] == "started":
                break
            await ws.close()
            await asyncio.sleep(0.1)
        assert started["type"] == "started" and started["resumed"], started
        sender = asyncio.ensure_future(send_paced(ws, started["audio_samples"] * 2, begun + 30))
        ended = None
        try:
            async for m in ws:
                m = json.loads(m)
                if m["type"] == "ended":
                    ended = m
        except websockets.exceptions.ConnectionClosed:
            pass
        sender.cancel()
        return ended, time.monotonic() - begun

    try:
        ended, lived = asyncio.run(scenario())
    finally:
        stop_server(proc)
    assert ended is not None and ended["reason"] == "max_duration", ended
    # Its audio ends near 3 s of the session's life; a fresh cap would have given about 5.
    assert ended["audio_seconds"] < 4.0, (ended, lived)


def test_every_snapshot_the_largest_config_makes_resumes(pb):
    """The largest valid config for a session's state (96 kHz f32, 8 channels, 1 fps: a
    second of input audio waits at its own rate for the next frame): its interval snapshots
    and its drain's snapshot are accepted back by another replica, which goes on to the
    frame count one unbroken session gives."""
    import numpy as np
    fs, fs_grpc = pb
    rate, channels, fps = 96000, 8, 1.0
    rng = np.random.default_rng(3)
    seconds = 4.5
    audio = (rng.standard_normal((int(rate * seconds), channels)) * 0.1).astype("<f4").tobytes()
    chunk = rate // 10 * channels * 4  # 100 ms
    flags = ["--resume-key", KEY, "--shutdown-timeout-secs", "0.5"]
    a, found_a = spawn_server(flags)
    b, found_b = spawn_server(flags)
    owed_frames = math.ceil(seconds * fps - 1e-9)
    config = dict(sample_rate=rate, encoding=fs.AUDIO_ENCODING_PCM_F32LE, channels=channels, fps=fps)
    try:
        # Interval snapshots, every 1000 ms, as the session goes.
        # Chunks of 300 ms, near the 1 MiB chunk limit at this rate: the most input a
        # message leaves waiting past the frame it completes.
        big = rate * 3 // 10 * channels * 4
        reqs = [fs.AnimateRequest(config=fs.SessionConfig(snapshot_interval_ms=1000, **config))]
        reqs += [fs.AnimateRequest(audio=fs.AudioChunk(pcm=audio[i:i + big])) for i in range(0, len(audio), big)]
        reqs.append(fs.AnimateRequest(end=fs.EndOfAudio()))
        with grpc.insecure_channel(found_a["grpc"]) as channel:
            got = list(fs_grpc.FaceAnimationStub(channel).Animate(iter(reqs), timeout=60))
        snapshots = [r.snapshot for r in got if r.WhichOneof("kind") == "snapshot"]
        assert len(snapshots) >= 3, [r.WhichOneof("kind") for r in got]
        biggest = max(len(s.data) for s in snapshots)
        print(f"interval snapshots at 96 kHz f32 x8, 1 fps: {len(snapshots)}, largest {biggest} bytes")
        with grpc.insecure_channel(found_b["grpc"]) as channel:
            stub = fs_grpc.FaceAnimationStub(channel)
            for s in snapshots:
                rest = [fs.AnimateRequest(config=fs.SessionConfig(resume_snapshot=s.data, resume_from_frame=s.next_frame))]
                at = s.audio_samples * channels * 4
                rest += [fs.AnimateRequest(audio=fs.AudioChunk(pcm=audio[i:i + chunk])) for i in range(at, len(audio), chunk)]
                rest.append(fs.AnimateRequest(end=fs.EndOfAudio()))
                back = list(stub.Animate(iter(rest), timeout=60))
                assert back[0].started.resumed and back[0].started.next_frame == s.next_frame
                assert back[-1].ended.frames == owed_frames, back[-1]
        # A drain's snapshot, taken with as much audio waiting as a frame allows.
        requests = queue.Queue()
        requests.put(fs.AnimateRequest(config=fs.SessionConfig(**config)))
        part = int(rate * 2.9) * channels * 4 // chunk * chunk
        for i in range(0, part, chunk):
            requests.put(fs.AnimateRequest(audio=fs.AudioChunk(pcm=audio[i:i + chunk])))

        drained = None
        with grpc.insecure_channel(found_a["grpc"]) as channel:
            responses = fs_grpc.FaceAnimationStub(channel).Animate(queued(requests), timeout=60)
            try:
                for r in responses:
                    kind = r.WhichOneof("kind")
                    if kind == "frame" and r.frame.index == 1:
                        a.terminate()  # frames 0 and 1 are out: all of the audio is in
                    elif kind == "snapshot":
                        drained = r.snapshot
            except grpc.RpcError as e:
                assert e.code() == grpc.StatusCode.UNAVAILABLE, e
            finally:
                requests.put(None)
        assert drained is not None, "the drain sent no snapshot"
        print(f"drain snapshot: {len(drained.data)} bytes")
        rest = [fs.AnimateRequest(config=fs.SessionConfig(resume_snapshot=drained.data, resume_from_frame=drained.next_frame))]
        at = drained.audio_samples * channels * 4
        rest += [fs.AnimateRequest(audio=fs.AudioChunk(pcm=audio[i:i + chunk])) for i in range(at, len(audio), chunk)]
        rest.append(fs.AnimateRequest(end=fs.EndOfAudio()))
        with grpc.insecure_channel(found_b["grpc"]) as channel:
            back = list(fs_grpc.FaceAnimationStub(channel).Animate(iter(rest), timeout=60))
        assert back[0].started.resumed and back[-1].ended.frames == owed_frames, back[-1]
    finally:
        stop_server(a)
        stop_server(b)
