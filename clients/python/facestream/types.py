"""What a session gives back: its start, its frames, its end."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Tuple


@dataclass(frozen=True)
class Started:
    """The server's answer to the config (SessionStarted)."""
    session_id: str
    model: str
    #: Output channel names, in the order of `Frame.weights`.
    channels: Tuple[str, ...]
    fps: float
    #: Audio past a frame's time the model uses (0 for the default model).
    look_ahead_ms: float
    resampler_delay_ms: float
    sample_rate: int
    #: Empty when the session cannot resume.
    resume_token: str
    resumed: bool
    next_frame: int
    audio_samples: int


@dataclass(frozen=True)
class Frame:
    """One video frame."""
    index: int
    #: index / fps, seconds of the session's audio.
    timestamp: float
    #: Unit quaternion (w, x, y, z), w >= 0.
    rotation: Tuple[float, float, float, float]
    #: (yaw, pitch, roll) in radians: the same rotation as angles.
    head_angles: Tuple[float, float, float]
    #: One per channel, in `channels` order.
    weights: Tuple[float, ...]
    #: Server time from the audio that completed this frame to its send, seconds.
    latency: float
    channels: Tuple[str, ...] = field(repr=False, compare=False, default=())

    def named(self) -> Dict[str, float]:
        """The weights by channel name (ARKit's names on the ARKit rig)."""
        return dict(zip(self.channels, self.weights))

    def __getitem__(self, name: str) -> float:
        return self.weights[self.channels.index(name)]


@dataclass(frozen=True)
class Ended:
    """How the session ended (SessionEnded): `reason` completed, draining, idle or
    max_duration."""
    frames: int
    audio_seconds: float
    reason: str


@dataclass(frozen=True)
class Snapshot:
    """A sealed session state to resume from on any replica (opaque)."""
    data: bytes
    next_frame: int
    audio_samples: int
