"""A session: audio in, frames out, over one connection or, when a connection fails or
its server drains, over several, with the rules of PROTOCOL.md ("Resuming a session"):

- a connection that fails (not a session that ends) is resumed on the same server by
  its `resume_token`, from the first frame this client lacks; a token the server does
  not know yet ("not known here", RESUME_TOKEN_UNKNOWN) is tried again, 200 ms apart,
  ten times;
- a drain that sends a `snapshot` is resumed from it on the next target (a load
  balancer's address is its own next target), as is a token no server knows when a
  snapshot was kept (`snapshot_interval_ms` asks for one every so often);
- either way the audio goes again from the sample the server says it holds, and frames
  this client has already got are dropped, so the application sees one unbroken
  session: every index once, in order.
"""

from __future__ import annotations

import asyncio
from typing import AsyncIterator, Dict, List, Optional, Sequence

from . import _messages as m
from ._transport import Credentials, Target, open_connection, route_headers
from .errors import ConnectionLost, FacestreamError
from .types import Ended, Frame, Snapshot, Started

TOKEN_TRIES = 10
RETRY_GAP = 0.2
# gRPC codes that mean the connection failed rather than the session.
CONNECTION_FAILED = ("UNKNOWN", "CANCELLED", "UNAVAILABLE")


def connection_failed(err: FacestreamError) -> bool:
    """Whether `err` is the connection's failure, not the session's: a lost connection, a
    code above, or an INTERNAL without facestream's reason (a proxy between resets the
    stream so when its upstream dies; the server's own INTERNAL carries its reason)."""
    return isinstance(err, ConnectionLost) or err.code in CONNECTION_FAILED \
        or (err.code == "INTERNAL" and err.reason is None)
ENCODINGS = {"pcm_s16le": (1, 2), "pcm_f32le": (2, 4)}
RIGS = {"facewarehouse_46": 1, "arkit_52": 2}


class Session:
    """Made by `connect`; `started` is the server's answer to the config. Send audio
    with `send`, end it with `end`, read frames with `async for frame in session`."""

    def __init__(self, targets: Sequence[Target], creds: Credentials, config, *, resume: bool, max_reconnects: int,
                 resume_buffer_seconds: float) -> None:
        self._targets = list(targets)
        self._creds = creds
        self._config = config
        self._may_resume = resume
        self._max_reconnects = max_reconnects
        self._at = 0
        self._conn = None
        _, width = {1: ENCODINGS["pcm_s16le"], 2: ENCODINGS["pcm_f32le"]}[config.encoding]
        self._frame_bytes = width * max(config.channels, 1)
        self._keep = int(resume_buffer_seconds * config.sample_rate) * self._frame_bytes
        # Audio sent, from sample frame `_base` on, to send again after a resume.
        self._audio = bytearray()
        self._base = 0
        self._partial = b""
        self._ended_audio = False
        self._send_lock = asyncio.Lock()
        self._live = asyncio.Event()
        self._queue: "asyncio.Queue" = asyncio.Queue()
        self._next_frame = 0
        self._token = ""
        self._snapshot: Optional[Snapshot] = None
        self._pump: Optional[asyncio.Task] = None
        self._closed = False
        #: The server's answer to the first config.
        self.started: Optional[Started] = None
        #: How the session ended, once it has.
        self.ended: Optional[Ended] = None
        #: Connections after the first.
        self.reconnects = 0

    # -- the application's side ---------------------------------------------------------

    async def send(self, pcm: bytes) -> None:
        """Sends audio in the config's encoding. Bytes past the last whole sample frame
        wait for the next call."""
        if self._ended_audio:
            raise RuntimeError("send after end()")
        data = self._partial + bytes(pcm)
        whole = len(data) // self._frame_bytes * self._frame_bytes
        data, self._partial = data[:whole], data[whole:]
        if not data:
            return
        async with self._send_lock:
            self._audio += data
            if len(self._audio) > self._keep:
                drop = (len(self._audio) - self._keep) // self._frame_bytes * self._frame_bytes
                del self._audio[:drop]
                self._base += drop // self._frame_bytes
            if self._live.is_set():
                try:
                    await self._conn.send_audio(data)
                except Exception:  # the connection failed: the pump resumes and sends it again
                    self._live.clear()

    async def update(self, *, multipliers: Optional[Dict[str, float]] = None, offsets: Optional[Dict[str, float]] = None,
                     clamp: Optional[bool] = None, smoothing: Optional[float] = None) -> None:
        """Changes the output of the frames the server makes from now on (OutputUpdate):
        controls given replace the session's as a whole."""
        update = m.AnimateRequest().update
        if multipliers is not None or offsets is not None or clamp is not None:
            update.output.SetInParent()
            update.output.multipliers.update(multipliers or {})
            update.output.offsets.update(offsets or {})
            if clamp is not None:
                update.output.clamp = clamp
        if smoothing is not None:
            update.smoothing = smoothing
        while True:
            await self._live.wait()
            async with self._send_lock:
                if self._live.is_set():
                    await self._conn.send_update(update)
                    return

    async def end(self) -> None:
        """Ends the audio: the server makes the frames still owed, then ends. Read on to
        get them."""
        if self._ended_audio:
            return
        self._ended_audio = True
        async with self._send_lock:
            if self._live.is_set():
                try:
                    await self._conn.send_end()
                except Exception:
                    self._live.clear()

    def __aiter__(self) -> AsyncIterator[Frame]:
        return self._frames()

    async def _frames(self) -> AsyncIterator[Frame]:
        while True:
            kind, value = await self._queue.get()
            if kind == "frame":
                yield value
            elif kind == "end":
                return
            else:
                raise value

    async def frames(self) -> List[Frame]:
        """Every frame still to come, until the session ends."""
        return [f async for f in self]

    async def close(self) -> None:
        """Leaves the session: ends the audio if not done and closes the connection."""
        if self._closed:
            return
        self._closed = True
        if not self._ended_audio and self._live.is_set():
            try:
                await asyncio.wait_for(self.end(), 5)
            except Exception:
                pass  # the connection is going anyway
        if self._pump is not None:
            self._pump.cancel()
            try:
                await self._pump
            except (asyncio.CancelledError, Exception):
                pass
        if self._conn is not None:
            await self._conn.close()

    async def drop_connection(self) -> None:
        """Cuts the current connection as a network failure would (the session resumes
        by its token); for testing an application's handling of it."""
        await self._conn.abort()

    # -- connections --------------------------------------------------------------------

    async def _open(self, resume_token: str = "", snapshot: Optional[Snapshot] = None) -> Started:
        """One connection, its config sent and its `started` read; retries a token the
        server does not know yet."""
        config = m.SessionConfig()
        config.CopyFrom(self._config)
        if resume_token:
            config.resume_token = resume_token
            config.resume_from_frame = self._next_frame
        elif snapshot is not None:
            config.resume_snapshot = snapshot.data
            config.resume_from_frame = snapshot.next_frame
        tries = 0
        while True:
            tries += 1
            target = self._targets[self._at % len(self._targets)]
            conn = open_connection(target, self._creds, route_headers(resume_token))
            try:
                await conn.send_config(config)
                events = conn.events().__aiter__()
                kind, value = await events.__anext__()
            except (OSError, StopAsyncIteration) as e:
                kind, value = "error", ConnectionLost(f"{target}: {e or 'closed before the session started'}")
            except Exception as e:  # websockets' handshake errors and the like
                kind, value = "error", ConnectionLost(f"{target}: {e}")
            if kind == "started":
                self._conn, self._events = conn, events
                return value
            await conn.close()
            err = value if isinstance(value, FacestreamError) else ConnectionLost(f"{target}: closed before the session started")
            # A resume (by token or snapshot) may meet a replica going away, or a token's
            # server that has not yet seen the old connection fail: both are tried again.
            failed = connection_failed(err)
            retry = (bool(resume_token) and err.reason == "RESUME_TOKEN_UNKNOWN") \
                or ((bool(resume_token) or snapshot is not None) and failed)
            if retry and tries < TOKEN_TRIES:
                await asyncio.sleep(RETRY_GAP)
                continue
            if retry and resume_token and self._snapshot is not None:
                self._at += 1
                return await self._open(snapshot=self._snapshot)
            raise err

    async def _start(self) -> None:
        self.started = await self._open()
        self._token = self.started.resume_token
        self._live.set()
        self._pump = asyncio.ensure_future(self._run())

    async def _resume(self, token: str = "", snapshot: Optional[Snapshot] = None) -> None:
        """A new connection for the session, then the audio from where the server has it."""
        self._live.clear()
        async with self._send_lock:
            if self._conn is not None:
                await self._conn.close()
            started = await self._open(token, snapshot)
            self.reconnects += 1
            self._token = started.resume_token
            start = started.audio_samples
            if start < self._base:
                raise ConnectionLost(f"the server needs the audio from sample {start}, and this client keeps it only "
                                     f"from {self._base} (resume_buffer_seconds)")
            offset = (start - self._base) * self._frame_bytes
            for i in range(offset, len(self._audio), 64 * 1024):
                await self._conn.send_audio(bytes(self._audio[i:i + 64 * 1024]))
            if self._ended_audio:
                await self._conn.send_end()
            self._live.set()

    async def _run(self) -> None:
        """Reads the connection's events into the frame queue, resuming as the rules say."""
        try:
            drained = False
            while True:
                try:
                    kind, value = await self._events.__anext__()
                except StopAsyncIteration:
                    kind, value = ("end", None) if self.ended is not None else ("closed", None)
                if kind == "frame":
                    if value.index >= self._next_frame:
                        self._next_frame = value.index + 1
                        self._queue.put_nowait(("frame", value))
                elif kind == "snapshot":
                    self._snapshot = value
                elif kind == "ended":
                    self.ended = value
                    drained = value.reason == "draining"
                    if value.reason == "completed":
                        self._queue.put_nowait(("end", None))
                        return
                elif kind == "end":
                    self._queue.put_nowait(("end", None))
                    return
                elif kind in ("error", "closed"):
                    err = value if value is not None else ConnectionLost("the connection closed before the session ended")
                    can = self._may_resume and self.reconnects < self._max_reconnects
                    if can and drained and self._snapshot is not None:
                        self._at += 1
                        self.ended, drained = None, False
                        await self._resume(snapshot=self._snapshot)
                        continue
                    if can and not drained and self._token and (kind == "closed" or connection_failed(err)):
                        await self._resume(token=self._token)
                        continue
                    self._queue.put_nowait(("error", err))
                    return
        except FacestreamError as e:
            self._queue.put_nowait(("error", e))
        except Exception as e:  # a failure of this client: said, not swallowed
            self._queue.put_nowait(("error", ConnectionLost(f"{type(e).__name__}: {e}")))


class connect:
    """`async with facestream.connect("grpc://host:50051", sample_rate=16000) as s:`

    Opens a session (its `started` read) on the first target; `others` are more
    targets for a resume from a snapshot. Both transports: grpc:// and grpcs:// (TLS),
    ws:// and wss:// (TLS). `api_key` is sent as `authorization: Bearer KEY`; `ca`
    trusts a server certificate, `cert` and `key` present a client one. The session
    options are SessionConfig's (facestream.proto, PROTOCOL.md). `resume=False` turns
    the resume rules off: a failed connection is then a `ConnectionLost`.
    """

    def __init__(self, target: str, *, sample_rate: int, encoding: str = "pcm_s16le", channels: int = 1,
                 fps: float = 30.0, model: str = "", rig: str = "facewarehouse_46", smoothing: float = 0.0,
                 multipliers: Optional[Dict[str, float]] = None, offsets: Optional[Dict[str, float]] = None,
                 clamp: Optional[bool] = None, client_label: str = "", api_key: Optional[str] = None,
                 ca: Optional[str] = None, cert: Optional[str] = None, key: Optional[str] = None,
                 others: Sequence[str] = (), resume: bool = True, snapshot_interval_ms: int = 0,
                 max_reconnects: int = 5, resume_buffer_seconds: float = 30.0) -> None:
        if encoding not in ENCODINGS:
            raise ValueError(f"encoding {encoding!r}: expected one of {sorted(ENCODINGS)}")
        if rig not in RIGS:
            raise ValueError(f"rig {rig!r}: expected one of {sorted(RIGS)}")
        config = m.SessionConfig(sample_rate=sample_rate, encoding=ENCODINGS[encoding][0], channels=channels, fps=fps,
                                 model=model, rig=RIGS[rig], smoothing=smoothing, client_label=client_label,
                                 snapshot_interval_ms=snapshot_interval_ms)
        if multipliers or offsets or clamp is not None:
            config.output.multipliers.update(multipliers or {})
            config.output.offsets.update(offsets or {})
            if clamp is not None:
                config.output.clamp = clamp
        self._session = Session([Target.parse(t) for t in (target, *others)], Credentials(api_key, ca, cert, key),
                                config, resume=resume, max_reconnects=max_reconnects,
                                resume_buffer_seconds=resume_buffer_seconds)

    async def __aenter__(self) -> Session:
        await self._session._start()
        return self._session

    async def __aexit__(self, *exc) -> None:
        await self._session.close()

    def __await__(self):
        """`s = await facestream.connect(...)`, then `await s.close()` when done."""
        async def start():
            await self._session._start()
            return self._session
        return start().__await__()


async def list_models(target: str, *, api_key: Optional[str] = None, ca: Optional[str] = None,
                      cert: Optional[str] = None, key: Optional[str] = None) -> dict:
    """The server's models: {"default_model": name, "models": [{name, architecture,
    channels, look_ahead_ms, ...}]}."""
    from google.protobuf.json_format import MessageToDict
    from ._transport import list_models as _list
    resp = await _list(Target.parse(target), Credentials(api_key, ca, cert, key))
    return MessageToDict(resp, preserving_proto_field_name=True, always_print_fields_with_no_presence=True) \
        if _has_always_print() else MessageToDict(resp, preserving_proto_field_name=True, including_default_value_fields=True)


def _has_always_print() -> bool:
    import inspect
    from google.protobuf.json_format import MessageToDict
    return "always_print_fields_with_no_presence" in inspect.signature(MessageToDict).parameters

