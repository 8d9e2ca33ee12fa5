"""Spectrogram features exactly as MODELS.md ("Features") describes; the server's DSP must match these.

Everything here is plain numpy so the same code makes training inputs, evaluation inputs
and the test vectors the Rust server is checked against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, asdict

import numpy as np

SAMPLE_RATE = 44_100
HOP = 128
FFT_SIZE = 256
BINS = 128
WINDOW_COLUMNS = 32


@dataclass(frozen=True)
class FeatureConfig:
    """The constants training and serving must share; written into every manifest."""

    sample_rate: int = SAMPLE_RATE
    fft_size: int = FFT_SIZE
    hop: int = HOP
    bins: int = BINS
    window_columns: int = WINDOW_COLUMNS
    window: str = "hann_periodic"
    # Log power is taken against a fixed reference (not per window) so loudness survives.
    power_floor: float = 1e-10
    db_min: float = -60.0
    db_max: float = 40.0

    def to_manifest(self) -> dict:
        return asdict(self)


DEFAULT = FeatureConfig()


def hann_periodic(n: int = FFT_SIZE) -> np.ndarray:
    k = np.arange(n, dtype=np.float64)
    return (0.5 - 0.5 * np.cos(2.0 * np.pi * k / n)).astype(np.float64)


def frame_window_end(t: int, fps: float) -> int:
    """Sample index (exclusive) where frame t's window ends, snapped down to the hop grid."""
    centre = math.floor(t * SAMPLE_RATE / fps + 0.5)
    return HOP * (centre // HOP)


def frame_count(input_samples: int, input_rate: int, fps: float) -> int:
    """ceil(D * fps) for D = input_samples / input_rate, robust to float fps."""
    return max(0, math.ceil(input_samples * fps / input_rate - 1e-9))


def scale_power(power: np.ndarray, cfg: FeatureConfig = DEFAULT) -> np.ndarray:
    db = 10.0 * np.log10(power + cfg.power_floor)
    return np.clip((db - cfg.db_min) / (cfg.db_max - cfg.db_min), 0.0, 1.0)


def columns(signal: np.ndarray, first: int, last: int, cfg: FeatureConfig = DEFAULT) -> np.ndarray:
    """Scaled columns first..=last as [last-first+1, 128] float32.

    Column c covers samples [128c - 256, 128c); samples outside the signal are silence.
    """
    signal = np.asarray(signal, dtype=np.float64)
    count = last - first + 1
    start = cfg.hop * first - cfg.fft_size
    stop = cfg.hop * last
    padded = np.zeros(stop - start, dtype=np.float64)
    lo, hi = max(start, 0), min(stop, len(signal))
    if hi > lo:
        padded[lo - start : hi - start] = signal[lo:hi]
    idx = np.arange(count)[:, None] * cfg.hop + np.arange(cfg.fft_size)[None, :]
    frames = padded[idx] * hann_periodic(cfg.fft_size)[None, :]
    spectrum = np.fft.rfft(frames, axis=1)[:, : cfg.bins]
    power = spectrum.real**2 + spectrum.imag**2
    return scale_power(power, cfg).astype(np.float32)


# The most look-ahead a model may declare (MODELS.md: at most 100 ms), in 44.1 kHz samples.
MAX_LOOK_AHEAD_SAMPLES = 4410


def check_look_ahead(look_ahead_samples: int, cfg: FeatureConfig = DEFAULT) -> int:
    """A look-ahead is whole hops (windows stay on the column grid) of at most 100 ms."""
    if look_ahead_samples < 0 or look_ahead_samples % cfg.hop or look_ahead_samples > MAX_LOOK_AHEAD_SAMPLES:
        raise ValueError(f"look_ahead_samples {look_ahead_samples}: must be a multiple of {cfg.hop} "
                         f"from 0 to {MAX_LOOK_AHEAD_SAMPLES} (100 ms)")
    return look_ahead_samples


def utterance_columns(signal: np.ndarray, fps: float, frames: int, cfg: FeatureConfig = DEFAULT,
                      look_ahead_samples: int = 0):
    """All columns the given frames need, and each frame's window as indices into them.

    Returns (cols [C,128], window_index [frames, 32]) so that the 32-column window of
    frame t is cols[window_index[t]]; the column trick of training runs Conv1-5 on cols once.
    With a look-ahead, frame t's window ends `look_ahead_samples` after its usual end
    (samples past the signal are silence, as at a session's end).
    """
    shift = check_look_ahead(look_ahead_samples, cfg) // cfg.hop
    ends = np.array([frame_window_end(t, fps) // cfg.hop + shift for t in range(frames)], dtype=np.int64)
    first = -(cfg.window_columns - 1)
    last = int(ends.max()) if frames else 0
    cols = columns(signal, first, last, cfg)
    window_index = ends[:, None] - first - (cfg.window_columns - 1) + np.arange(cfg.window_columns)[None, :]
    return cols, window_index


def frame_windows(signal: np.ndarray, fps: float, frames: int, cfg: FeatureConfig = DEFAULT,
                  look_ahead_samples: int = 0) -> np.ndarray:
    """[frames, 1, 128, 32] windows, the input of window.onnx (frequency x time)."""
    cols, index = utterance_columns(signal, fps, frames, cfg, look_ahead_samples)
    win = cols[index]  # [T, 32, 128]
    return np.ascontiguousarray(win.transpose(0, 2, 1)[:, None, :, :])
