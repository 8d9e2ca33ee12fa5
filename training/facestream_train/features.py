"""Spectrogram features exactly as MODELS.md ("Features") describes; the server's DSP must match these.

Everything here is plain numpy so the same code makes training inputs, evaluation inputs
and the test vectors the Rust server is checked against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, asdict, field

import numpy as np

SAMPLE_RATE = 44_100
HOP = 128
FFT_SIZE = 256
BINS = 128
WINDOW_COLUMNS = 32


@dataclass(frozen=True)
class Normalisation:
    """A causal running mean of each bin's dB over the session's speech, moved onto the
    training corpus's mean (`prior_db`): column `c` is scaled from
    `d[c] - m[c] + prior_db`, where `m` starts at `prior_db` and, for each column whose
    energy `10 log10(mean(|X|^2) + power_floor)` is above `gate_db`, moves towards `d`
    by `1 / min(prior_columns + n, max_columns)` (`n`: such columns so far, this one
    included). A new voice, microphone or room shifts every column of a session by its
    own long-term spectrum; this takes that shift away as the session goes, as
    speaker-independent speech models do, and silence neither updates it nor is moved
    far from silence. It needs nothing after column `c`, so the face stays causal.
    """

    prior_db: tuple[float, ...]
    gate_db: float = -35.0
    prior_columns: float = 345.0
    max_columns: float = 3445.0

    def __post_init__(self):
        if len(self.prior_db) != BINS:
            raise ValueError(f"normalisation.prior_db has {len(self.prior_db)} values, not {BINS}")
        if not (1.0 <= self.prior_columns <= self.max_columns):
            raise ValueError("normalisation: need 1 <= prior_columns <= max_columns")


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
    # None: every column is scaled from its own dB alone (the models before it).
    normalisation: Normalisation | None = None

    def to_manifest(self) -> dict:
        d = asdict(self)
        if self.normalisation is None:
            del d["normalisation"]
        else:
            d["normalisation"]["prior_db"] = [round(v, 3) for v in self.normalisation.prior_db]
        return d

    @staticmethod
    def from_manifest(d: dict) -> "FeatureConfig":
        d = dict(d)
        norm = d.pop("normalisation", None)
        if norm is not None:
            norm = Normalisation(**{**norm, "prior_db": tuple(float(v) for v in norm["prior_db"])})
        return FeatureConfig(**d, normalisation=norm)

    def with_normalisation(self, norm: "Normalisation | None") -> "FeatureConfig":
        from dataclasses import replace
        return replace(self, normalisation=norm)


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


def scale_db(db: np.ndarray, cfg: FeatureConfig = DEFAULT) -> np.ndarray:
    return np.clip((db - cfg.db_min) / (cfg.db_max - cfg.db_min), 0.0, 1.0)


def scale_power(power: np.ndarray, cfg: FeatureConfig = DEFAULT) -> np.ndarray:
    return scale_db(10.0 * np.log10(power + cfg.power_floor), cfg)


def column_energy_db(power: np.ndarray, cfg: FeatureConfig = DEFAULT) -> np.ndarray:
    """[C]: each column's energy in dB, the normalisation's speech gate."""
    return 10.0 * np.log10(power.mean(axis=-1) + cfg.power_floor)


def normalise_db(db: np.ndarray, energy_db: np.ndarray, norm: Normalisation) -> np.ndarray:
    """`db` [C,128] of a session's columns in order from its start, each moved by the
    running mean of the speech columns up to and including it (`Normalisation`)."""
    prior = np.asarray(norm.prior_db, dtype=np.float64)
    mean = prior.copy()
    out = np.empty_like(db)
    n = 0
    for c in range(len(db)):
        if energy_db[c] > norm.gate_db:
            n += 1
            mean += (db[c] - mean) / min(norm.prior_columns + n, norm.max_columns)
        out[c] = db[c] - mean + prior
    return out


def columns(signal: np.ndarray, first: int, last: int, cfg: FeatureConfig = DEFAULT) -> np.ndarray:
    """Scaled columns first..=last as [last-first+1, 128] float32.

    Column c covers samples [128c - 256, 128c); samples outside the signal are silence.
    With a normalisation, `first` must be at or before column 1 (the session's first
    column holding a sample): the running mean starts there.
    """
    if cfg.normalisation is not None and first > 1:
        raise ValueError(f"a normalised column stream starts at or before column 1, not {first}")
    db, energy = column_db(signal, first, last, cfg)
    if cfg.normalisation is not None:
        db = normalise_db(db, energy, cfg.normalisation)
    return scale_db(db, cfg).astype(np.float32)


def column_db(signal: np.ndarray, first: int, last: int, cfg: FeatureConfig = DEFAULT) -> tuple[np.ndarray, np.ndarray]:
    """(dB [C,128], energy dB [C]) of columns first..=last, unscaled."""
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
    return 10.0 * np.log10(power + cfg.power_floor), column_energy_db(power, cfg)


def speech_mean_db(signals, cfg: FeatureConfig = DEFAULT, gate_db: float = -35.0) -> tuple[float, ...]:
    """Each bin's mean dB over the columns of `signals` whose energy is above `gate_db`:
    the prior a `Normalisation` moves every session onto."""
    total, count = np.zeros(cfg.bins), 0
    for x in signals:
        db, energy = column_db(x, 1, len(x) // cfg.hop, cfg)
        speech = energy > gate_db
        total += db[speech].sum(axis=0)
        count += int(speech.sum())
    if count == 0:
        raise ValueError("no column of the signals is above the speech gate")
    return tuple(float(v) for v in total / count)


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
