"""One connection of a session, over gRPC (grpc.aio) or WebSocket (websockets), each
turned into the same events: ("started", Started), ("frame", Frame), ("snapshot",
Snapshot), ("ended", Ended), ("error", FacestreamError) and ("closed", None) for a
connection that went away without a word. The session (`session.py`) decides what to do
with them; nothing here retries."""

from __future__ import annotations

import asyncio
import base64
import json
import ssl
from dataclasses import dataclass
from typing import AsyncIterator, Optional, Tuple
from urllib.parse import urlsplit

from . import _messages as m
from .errors import FacestreamError, from_close, from_code
from .types import Ended, Frame, Snapshot, Started

Event = Tuple[str, object]


@dataclass(frozen=True)
class Target:
    """Where a server is: grpc://, grpcs:// (TLS), ws:// or wss:// (TLS), host:port."""
    scheme: str
    host: str
    port: int

    @property
    def tls(self) -> bool:
        return self.scheme in ("grpcs", "wss")

    @property
    def websocket(self) -> bool:
        return self.scheme in ("ws", "wss")

    @staticmethod
    def parse(text: str) -> "Target":
        u = urlsplit(text)
        if u.scheme not in ("grpc", "grpcs", "ws", "wss") or not u.hostname:
            raise ValueError(f"{text!r} is not grpc://, grpcs://, ws:// or wss:// host:port")
        default = {"grpc": 50051, "grpcs": 50051, "ws": 8080, "wss": 8080}[u.scheme]
        return Target(u.scheme, u.hostname, u.port or default)

    def __str__(self) -> str:
        return f"{self.scheme}://{self.host}:{self.port}"


@dataclass(frozen=True)
class Credentials:
    """An API key (sent as `authorization: Bearer KEY`) and TLS files: `ca` to trust the
    server's certificate (else the system's roots), `cert` and `key` for a client
    certificate (servers with --tls-client-ca)."""
    api_key: Optional[str] = None
    ca: Optional[str] = None
    cert: Optional[str] = None
    key: Optional[str] = None

    def read(self, path: Optional[str]) -> Optional[bytes]:
        if path is None:
            return None
        with open(path, "rb") as f:
            return f.read()

    def ssl_context(self) -> ssl.SSLContext:
        ctx = ssl.create_default_context(cafile=self.ca)
        if self.cert:
            ctx.load_cert_chain(self.cert, self.key)
        return ctx


def started_from(s) -> Started:
    return Started(s.session_id, s.model, tuple(s.channels), s.fps, s.look_ahead_ms, s.resampler_delay_ms,
                   s.sample_rate, s.resume_token, s.resumed, s.next_frame, s.audio_samples)


def event_from(resp, channels: Tuple[str, ...]) -> Event:
    kind = resp.WhichOneof("kind")
    if kind == "frame":
        f = resp.frame
        r, a = f.rotation, f.head_angles
        return "frame", Frame(f.index, f.timestamp, (r.w, r.x, r.y, r.z), (a.yaw, a.pitch, a.roll), tuple(f.weights),
                              f.latency, channels)
    if kind == "started":
        return "started", started_from(resp.started)
    if kind == "snapshot":
        s = resp.snapshot
        return "snapshot", Snapshot(bytes(s.data), s.next_frame, s.audio_samples)
    if kind == "ended":
        e = resp.ended
        reason = m.enum_name("EndReason", e.reason).replace("END_REASON_", "").lower()
        return "ended", Ended(e.frames, e.audio_seconds, reason)
    raise ValueError(f"an AnimateResponse without a kind ({kind!r})")


def _varint(b: bytes, i: int) -> Tuple[int, int]:
    shift = value = 0
    while True:
        c = b[i]
        i += 1
        value |= (c & 0x7F) << shift
        shift += 7
        if not c & 0x80:
            return value, i


def _fields(b: bytes):
    """(field number, wire type, value) of a protobuf message's top level."""
    i = 0
    while i < len(b):
        tag, i = _varint(b, i)
        wire = tag & 7
        if wire == 0:
            v, i = _varint(b, i)
        elif wire == 2:
            n, i = _varint(b, i)
            v, i = b[i:i + n], i + n
        elif wire == 1:
            v, i = b[i:i + 8], i + 8
        elif wire == 5:
            v, i = b[i:i + 4], i + 4
        else:
            return
        yield tag >> 3, wire, v


def status_reason(trailing) -> Optional[str]:
    """The `reason` of the google.rpc.ErrorInfo in a status's grpc-status-details-bin
    (google.rpc.Status: details = 3, each an Any: type_url = 1, value = 2; ErrorInfo:
    reason = 1, domain = 2), read by hand so the package needs no googleapis stubs."""
    for key, value in trailing or ():
        if key != "grpc-status-details-bin":
            continue
        try:
            for num, wire, any_bytes in _fields(bytes(value)):
                if num != 3 or wire != 2:
                    continue
                parts = {n: v for n, w, v in _fields(any_bytes) if w == 2}
                if parts.get(1, b"").endswith(b"google.rpc.ErrorInfo"):
                    info = {n: v for n, w, v in _fields(parts.get(2, b"")) if w == 2}
                    if info.get(2, b"") == b"facestream":
                        return info.get(1, b"").decode()
        except (IndexError, UnicodeDecodeError):
            return None
    return None


REPLICA_HEADER = "x-facestream-replica"


def route_headers(resume_token: str) -> Tuple[Tuple[str, str], ...]:
    """What a resume by token carries for a balancer to route it back to its replica: the
    replica's name in front of the token (`NAME.HEX`; PROTOCOL.md, "Resuming a session")."""
    name, dot, _ = resume_token.partition(".")
    return ((REPLICA_HEADER, name),) if dot else ()


class GrpcConnection:
    """One Animate call. Requests go through a queue that the call's own request iterator
    drains, so a call the server has already ended (a refusal) shows its status on the
    read side instead of failing a write."""

    def __init__(self, target: Target, creds: Credentials, headers: Tuple[Tuple[str, str], ...] = ()) -> None:
        import grpc
        self._grpc = grpc
        addr = f"{target.host}:{target.port}"
        options = [("grpc.max_receive_message_length", 8 << 20)]
        if target.tls:
            cc = grpc.ssl_channel_credentials(creds.read(creds.ca), creds.read(creds.key), creds.read(creds.cert))
            self._channel = grpc.aio.secure_channel(addr, cc, options=options)
        else:
            self._channel = grpc.aio.insecure_channel(addr, options=options)
        self._metadata = ((("authorization", f"Bearer {creds.api_key}"),) if creds.api_key else ()) + tuple(headers)
        self._out: "asyncio.Queue" = asyncio.Queue()
        self._call = None
        self._channels: Tuple[str, ...] = ()
        self._aborted = False
        self._over = False

    async def _requests(self):
        while True:
            item = await self._out.get()
            if item is None:
                return  # the half-close: the end of the audio
            yield item

    def _put(self, request) -> None:
        if self._over:
            raise ConnectionError("the call has ended")
        self._out.put_nowait(request)

    async def send_config(self, config) -> None:
        self._call = self._channel.stream_stream(
            m.ANIMATE, request_serializer=m.AnimateRequest.SerializeToString,
            response_deserializer=m.AnimateResponse.FromString)(self._requests(), metadata=self._metadata or None)
        self._put(m.AnimateRequest(config=config))

    async def send_audio(self, pcm: bytes) -> None:
        self._put(m.AnimateRequest(audio={"pcm": pcm}))

    async def send_update(self, update) -> None:
        self._put(m.AnimateRequest(update=update))

    async def send_end(self) -> None:
        self._put(m.AnimateRequest(end={}))
        self._put(None)

    async def events(self) -> AsyncIterator[Event]:
        grpc = self._grpc
        try:
            while True:
                resp = await self._call.read()
                if resp is grpc.aio.EOF:
                    self._over = True
                    return
                ev = event_from(resp, self._channels)
                if ev[0] == "started":
                    self._channels = ev[1].channels
                yield ev
        except asyncio.CancelledError:
            self._over = True
            if not self._aborted:
                raise
            yield "closed", None
        except grpc.aio.AioRpcError as e:
            self._over = True
            if self._aborted:
                yield "closed", None
                return
            code = e.code().name
            if code in ("UNKNOWN",) and not e.details():
                yield "closed", None
                return
            yield "error", from_code(code, e.details() or "", status_reason(e.trailing_metadata()))

    async def abort(self) -> None:
        """Drops the connection without ending the session (it stays resumable)."""
        self._aborted = True
        self._call.cancel()

    async def close(self) -> None:
        await self._channel.close()


class WsConnection:
    """One /v1/animate WebSocket; frames asked for as binary protobuf."""

    def __init__(self, target: Target, creds: Credentials, headers: Tuple[Tuple[str, str], ...] = ()) -> None:
        self._target, self._creds, self._headers = target, creds, headers
        self._ws = None
        self._channels: Tuple[str, ...] = ()

    async def send_config(self, config) -> None:
        from websockets.asyncio.client import connect
        scheme = "wss" if self._target.tls else "ws"
        headers = dict(self._headers)
        if self._creds.api_key:
            headers["Authorization"] = f"Bearer {self._creds.api_key}"
        self._ws = await connect(f"{scheme}://{self._target.host}:{self._target.port}/v1/animate",
                                 additional_headers=headers or None, ssl=self._creds.ssl_context() if self._target.tls else None,
                                 max_size=None, open_timeout=10)
        from websockets.exceptions import ConnectionClosed
        try:
            await self._ws.send(json.dumps(config_json(config)))
        except ConnectionClosed:
            pass  # refused at once (a key, a full tenant): `events` reads the server's error

    async def send_audio(self, pcm: bytes) -> None:
        await self._ws.send(pcm)

    async def send_update(self, update) -> None:
        from google.protobuf.json_format import MessageToDict
        await self._ws.send(json.dumps({"type": "update", **MessageToDict(update, preserving_proto_field_name=True)}))

    async def send_end(self) -> None:
        await self._ws.send('{"type":"end"}')

    async def events(self) -> AsyncIterator[Event]:
        from websockets.exceptions import ConnectionClosed
        error: Optional[FacestreamError] = None
        ended = False
        try:
            async for msg in self._ws:
                if isinstance(msg, bytes):
                    ev = event_from(m.AnimateResponse.FromString(msg), self._channels)
                    if ev[0] == "started":
                        self._channels = ev[1].channels
                    ended = ended or ev[0] == "ended"
                    yield ev
                    continue
                j = json.loads(msg)
                if j.get("type") == "error":
                    error = from_code(j.get("code", "UNKNOWN"), j.get("message", ""), j.get("reason"))
                    yield "error", error
                elif j.get("type") == "ended":
                    ended = True
                    yield "ended", Ended(j["frames"], j["audio_seconds"], j["reason"])
        except ConnectionClosed:
            pass
        if error is not None:
            return
        code, reason = self._ws.close_code, self._ws.close_reason
        if code == 1000 and ended:
            return
        if code is not None and code not in (1000, 1006):
            yield "error", from_close(code, reason or f"closed with code {code}")
            return
        yield "closed", None

    async def abort(self) -> None:
        if self._ws is not None:
            self._ws.transport.abort()

    async def close(self) -> None:
        if self._ws is not None:
            await self._ws.close()


def config_json(c) -> dict:
    """A SessionConfig as the WebSocket's config message (PROTOCOL.md): proto field
    names, enums by their short names, the snapshot in base64, frames as protobuf."""
    out = {"type": "config", "sample_rate": c.sample_rate,
           "encoding": m.enum_name("AudioEncoding", c.encoding).replace("AUDIO_ENCODING_", "").lower(),
           "channels": c.channels or 1, "fps": c.fps or 30.0, "model": c.model,
           "rig": m.enum_name("OutputRig", c.rig).replace("OUTPUT_RIG_", "").lower() if c.rig else "facewarehouse_46",
           "smoothing": c.smoothing, "frame_encoding": "protobuf", "client_label": c.client_label}
    if c.HasField("output"):
        from google.protobuf.json_format import MessageToDict
        out["output"] = MessageToDict(c.output, preserving_proto_field_name=True)
    if c.resume_token:
        out["resume_token"] = c.resume_token
    if c.resume_snapshot:
        out["resume_snapshot"] = base64.b64encode(c.resume_snapshot).decode()
    if c.resume_token or c.resume_snapshot:
        out["resume_from_frame"] = c.resume_from_frame
    if c.snapshot_interval_ms:
        out["snapshot_interval_ms"] = c.snapshot_interval_ms
    return out


def open_connection(target: Target, creds: Credentials, headers: Tuple[Tuple[str, str], ...] = ()):
    return WsConnection(target, creds, headers) if target.websocket else GrpcConnection(target, creds, headers)


async def list_models(target: Target, creds: Credentials):
    """ListModels over gRPC, or /v1/models over HTTP for a ws:// target; the
    ListModelsResponse either way."""
    if target.websocket:
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(None, _http_models, target, creds)
    conn = GrpcConnection(target, creds)
    try:
        import grpc
        md = (("authorization", f"Bearer {creds.api_key}"),) if creds.api_key else None
        call = conn._channel.unary_unary(m.LIST_MODELS, request_serializer=m.ListModelsRequest.SerializeToString,
                                         response_deserializer=m.ListModelsResponse.FromString)
        try:
            return await call(m.ListModelsRequest(), metadata=md, timeout=30)
        except grpc.aio.AioRpcError as e:
            raise from_code(e.code().name, e.details() or "", status_reason(e.trailing_metadata())) from None
    finally:
        await conn.close()


def _http_models(target: Target, creds: Credentials):
    import urllib.error
    import urllib.request
    from google.protobuf.json_format import ParseDict
    scheme = "https" if target.tls else "http"
    req = urllib.request.Request(f"{scheme}://{target.host}:{target.port}/v1/models")
    if creds.api_key:
        req.add_header("Authorization", f"Bearer {creds.api_key}")
    try:
        with urllib.request.urlopen(req, timeout=30, context=creds.ssl_context() if target.tls else None) as r:
            body = json.loads(r.read())
    except urllib.error.HTTPError as e:
        j = json.loads(e.read() or b"{}")
        raise from_code(j.get("code", "UNKNOWN"), j.get("message", str(e)), j.get("reason")) from None
    return ParseDict({"models": [{k: v for k, v in x.items() if k in _MODEL_FIELDS} for x in body["models"]],
                      "default_model": body.get("default_model", "")}, m.ListModelsResponse(), ignore_unknown_fields=True)


_MODEL_FIELDS = ("name", "architecture", "channels", "split", "state_size", "description", "look_ahead_ms")
