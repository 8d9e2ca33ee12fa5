"""facestream inside a Pipecat pipeline (`pip install "./clients/python[pipecat]"`).

`FacestreamAnimator` sits where the audio to animate flows: after the TTS service for the
bot's face (`TTSAudioRawFrame`, the default), or after the input transport for the
user's (`source="user"`: `InputAudioRawFrame`). It passes every frame on unchanged,
streams that audio to facestream as it comes, and pushes one `FaceAnimationFrame` per
video frame downstream, with its `pts` on the audio's clock when the audio has one:

- a bot utterance is one session: the first audio frame after a stop opens it,
  `TTSStoppedFrame` ends its audio, and its last face frames follow;
- an interruption (`InterruptionFrame`) ends the session at once: the frames not yet
  pushed are dropped with the audio they belonged to, and the next audio opens a new one;
- `EndFrame` waits for every frame owed before it goes on; `CancelFrame` does not wait;
- with `rtvi=True` each face frame also goes to the client as an RTVI server message
  (`{"type": "facestream-frame", "index", "timestamp", "weights": {name: w},
  "rotation": [w, x, y, z], "head_angles": [yaw, pitch, roll]}`), so a web page can drive
  a face.

The sessions are `facestream.connect`'s, so a drained server's sessions go on, with
their frames, on the next target (`others`).
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from typing import Dict, Optional, Sequence, Tuple

from pipecat.frames.frames import (CancelFrame, DataFrame, EndFrame, Frame, InputAudioRawFrame, InterruptionFrame,
                                   TTSAudioRawFrame, TTSStoppedFrame)
from pipecat.processors.frame_processor import FrameDirection, FrameProcessor

from . import session as _session


@dataclass
class FaceAnimationFrame(DataFrame):
    """One video frame of the face, for the audio it was made from."""
    #: 0, 1, 2, ... within its session (an utterance, for the bot).
    index: int = 0
    #: Seconds into its session's audio.
    timestamp: float = 0.0
    #: Weights by channel name (ARKit's on the ARKit rig).
    weights: Dict[str, float] = field(default_factory=dict)
    #: Unit quaternion (w, x, y, z).
    rotation: Tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    #: (yaw, pitch, roll), radians.
    head_angles: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    session_id: str = ""


class FacestreamAnimator(FrameProcessor):
    """Animates the audio that flows through it; see the module docs."""

    def __init__(self, target: str, *, source: str = "bot", rig: str = "arkit_52", model: str = "", fps: float = 30.0,
                 api_key: Optional[str] = None, others: Sequence[str] = (), rtvi: bool = False, **options) -> None:
        super().__init__()
        if source not in ("bot", "user"):
            raise ValueError(f"source {source!r}: 'bot' (TTS audio) or 'user' (input audio)")
        self._audio_type = TTSAudioRawFrame if source == "bot" else InputAudioRawFrame
        self._options = dict(rig=rig, model=model, fps=fps, api_key=api_key, others=others, **options)
        self._target = target
        self._rtvi = rtvi
        self._session: Optional[_session.Session] = None
        self._reader: Optional[asyncio.Task] = None
        self._format: Optional[Tuple[int, int]] = None
        self._first_pts: Optional[int] = None
        #: Sessions opened and face frames pushed, for the application's logs and metrics.
        self.sessions = 0
        self.frames_pushed = 0
        #: Resumes of its sessions (a dropped connection, a drain).
        self.reconnects = 0

    async def process_frame(self, frame: Frame, direction: FrameDirection) -> None:
        await super().process_frame(frame, direction)
        if isinstance(frame, self._audio_type) and direction == FrameDirection.DOWNSTREAM:
            await self.push_frame(frame, direction)
            await self._animate(frame)
        elif isinstance(frame, InterruptionFrame):
            await self._stop(wait=False)
            await self.push_frame(frame, direction)
        elif isinstance(frame, TTSStoppedFrame) and self._audio_type is TTSAudioRawFrame:
            await self.push_frame(frame, direction)
            await self._stop(wait=True)
        elif isinstance(frame, EndFrame):
            await self._stop(wait=True)
            await self.push_frame(frame, direction)
        elif isinstance(frame, CancelFrame):
            await self._stop(wait=False)
            await self.push_frame(frame, direction)
        else:
            await self.push_frame(frame, direction)

    async def _animate(self, frame) -> None:
        fmt = (frame.sample_rate, frame.num_channels)
        if self._session is not None and fmt != self._format:
            await self._stop(wait=True)  # a new format is a new session
        if self._session is None:
            self._format = fmt
            self._first_pts = frame.pts
            self._session = await _session.connect(self._target, sample_rate=frame.sample_rate,
                                                   channels=frame.num_channels, **self._options)
            self.sessions += 1
            self._reader = self.create_task(self._push_faces(self._session))
        await self._session.send(frame.audio)

    async def _push_faces(self, s: _session.Session) -> None:
        try:
            async for f in s:
                face = FaceAnimationFrame(index=f.index, timestamp=f.timestamp, weights=f.named(), rotation=f.rotation,
                                          head_angles=f.head_angles, session_id=s.started.session_id)
                if self._first_pts is not None:
                    face.pts = self._first_pts + int(f.timestamp * 1e9)
                await self.push_frame(face)
                self.frames_pushed += 1
                if self._rtvi:
                    from pipecat.processors.frameworks.rtvi.frames import RTVIServerMessageFrame
                    await self.push_frame(RTVIServerMessageFrame(data={
                        "type": "facestream-frame", "index": f.index, "timestamp": f.timestamp,
                        "weights": face.weights, "rotation": list(f.rotation), "head_angles": list(f.head_angles)}))
        except asyncio.CancelledError:
            raise
        except Exception as e:
            await self.push_error(f"facestream: {e}", exception=e)

    async def _stop(self, *, wait: bool) -> None:
        """Ends the session: with `wait`, after its last frames are pushed."""
        s, reader = self._session, self._reader
        self._session = self._reader = None
        if s is None:
            return
        try:
            await self._finish(s, reader, wait)
        finally:
            self.reconnects += s.reconnects

    async def _finish(self, s: _session.Session, reader: asyncio.Task, wait: bool) -> None:
        if wait:
            try:
                await s.end()
                await reader
            finally:
                await s.close()
        else:
            await self.cancel_task(reader)
            await s.close()  # ends the audio first: the server ends the session, nothing is parked

    async def cleanup(self) -> None:
        await self._stop(wait=False)
        await super().cleanup()
