"""A synthetic, RAVDESS-shaped corpus: 24 actors x 8 emotions, speech from flite and
espeak-ng with phoneme timings, face targets from the teacher, augmentation.

SYNTHETIC: the voices are speech synthesisers and the faces come from a rule-based
teacher (teacher.py), not from tracked actors. What a model can learn here: lip-sync
from phoneme acoustics (jaw opening with syllables, closures on p/b/m, rounding on o/u/w),
silence -> neutral closed mouth, loudness -> head nods, prosody -> emotion offsets.
What it cannot: real actors' idiosyncratic expressions, emotion as humans show it, or
anything the rules do not contain. Its figures measure agreement with the teacher.

Layout written to `out/`: `index.json` (one record per utterance) and `utt/<id>.npz`
with `audio` (int16, 44.1 kHz mono) and `targets` (float32 [frames, 49] at 30 fps:
3 rotation parameters, then the 46 weights).

A real RAVDESS-layout folder with tracked targets can be read by `load_ravdess`.
"""

from __future__ import annotations

import ctypes
import json
import math
import re
import subprocess
import tempfile
from dataclasses import dataclass, asdict
from pathlib import Path

import numpy as np
from scipy.io import wavfile
from scipy.signal import fftconvolve, resample_poly

from . import features
from .teacher import EMOTIONS, face_targets

FPS = 30.0

SENTENCES = [
    "Kids are talking by the door.", "Dogs are sitting by the door.",
    "The birch canoe slid on the smooth planks.", "Glue the sheet to the dark blue background.",
    "It's easy to tell the depth of a well.", "These days a chicken leg is a rare dish.",
    "Rice is often served in round bowls.", "The juice of lemons makes fine punch.",
    "The box was thrown beside the parked truck.", "The hogs were fed chopped corn and garbage.",
    "Four hours of steady work faced us.", "A large size in stockings is hard to sell.",
    "The boy was there when the sun rose.", "A rod is used to catch pink salmon.",
    "The source of the huge river is the clear spring.", "Kick the ball straight and follow through.",
    "Help the woman get back to her feet.", "A pot of tea helps to pass the evening.",
    "Smoky fires lack flame and heat.", "The soft cushion broke the man's fall.",
    "The salt breeze came across from the sea.", "The girl at the booth sold fifty bonds.",
    "The small pup gnawed a hole in the sock.", "The fish twisted and turned on the bent hook.",
    "Press the pants and sew a button on the vest.", "The swan dive was far short of perfect.",
    "The beauty of the view stunned the young boy.", "Two blue fish swam in the tank.",
    "Her purse was full of useless trash.", "The colt reared and threw the tall rider.",
    "We talked of the movie over a cup of coffee.", "Where were you when the lights went out?",
    "Open the window, please, it is warm in here.", "Nobody knows who will win the match.",
    "My mother bought plums and apples at the market.", "Would you like to go for a walk?",
    "Oh, that is wonderful news!", "Why would anyone do such a thing?",
    "Move the boat away from the beach.", "Bring me the book that lies on the table.",
]

# (engine, voice, base pitch): flite pitch in Hz, espeak pitch 0-99
ACTORS = [
    ("flite", "slt", 175), ("flite", "slt", 215), ("flite", "rms", 95), ("flite", "rms", 120),
    ("flite", "awb", 105), ("flite", "awb", 135), ("flite", "kal16", 100), ("flite", "kal16", 125),
    ("espeak", "en-us+f1", 55), ("espeak", "en-GB-x-gbclan+f2", 60), ("espeak", "en-us+f3", 50), ("espeak", "en-us+f4", 65),
    ("espeak", "en-us+m1", 40), ("espeak", "en-us+m2", 45), ("espeak", "en-us+m3", 35), ("espeak", "en-US-nyc+m4", 50),
    ("espeak", "en-us+m5", 30), ("espeak", "en-us+m6", 45), ("espeak", "en-us+m7", 40), ("espeak", "en+f5", 60),
    ("espeak", "en-GB-x-rp+m3", 40), ("espeak", "en-gb-scotland+f2", 55), ("espeak", "en-us+klatt", 45), ("espeak", "en+klatt2", 55),
]
HELD_OUT = (3, 11, 17, 22)  # one flite and three espeak voices, two female, two male

# emotion -> (speed factor, pitch factor, pitch range factor, gain dB)
PROSODY = {
    "neutral": (1.0, 1.0, 1.0, 0.0), "calm": (0.88, 0.95, 0.6, -4.0), "happy": (1.06, 1.15, 1.5, 2.0),
    "sad": (0.78, 0.88, 0.45, -7.0), "angry": (1.12, 1.1, 1.6, 6.0), "fearful": (1.18, 1.25, 1.3, -1.0),
    "disgust": (0.9, 0.92, 0.9, 0.0), "surprised": (1.0, 1.3, 1.9, 3.0),
}


@dataclass
class Utterance:
    id: str
    actor: int
    emotion: str
    sentence: str
    split: str
    voice: str
    seconds: float
    frames: int
    band_hz: int
    snr_db: float | None


class _Espeak:
    """libespeak-ng through ctypes, with phoneme events (start sample of each phoneme)."""

    class _Event(ctypes.Structure):
        _fields_ = [("type", ctypes.c_int), ("unique_identifier", ctypes.c_uint), ("text_position", ctypes.c_int),
                    ("length", ctypes.c_int), ("audio_position", ctypes.c_int), ("sample", ctypes.c_int),
                    ("user_data", ctypes.c_void_p), ("id", ctypes.c_char * 8)]

    def __init__(self) -> None:
        self.lib = ctypes.CDLL("libespeak-ng.so.1")
        self.rate = self.lib.espeak_Initialize(2, 0, None, 1)  # synchronous, phoneme events
        if self.rate <= 0:
            raise RuntimeError("espeak_Initialize failed")
        proto = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int, ctypes.POINTER(self._Event))
        self._cb = proto(self._callback)
        self.lib.espeak_SetSynthCallback(self._cb)
        self._chunks: list[np.ndarray] = []
        self._events: list[tuple[int, str]] = []

    def _callback(self, wav, n, ev):
        if n > 0:
            self._chunks.append(np.ctypeslib.as_array(wav, shape=(n,)).copy())
        i = 0
        while ev[i].type != 0:
            if ev[i].type == 7:
                self._events.append((ev[i].sample, ev[i].id.decode("ascii", "replace")))
            i += 1
        return 0

    def synth(self, text: str, voice: str, pitch: int, rng_range: int, rate_wpm: int):
        self._chunks, self._events = [], []
        if self.lib.espeak_SetVoiceByName(voice.encode()) != 0:
            raise RuntimeError(f"espeak-ng has no voice {voice}")
        self.lib.espeak_SetParameter(1, rate_wpm, 0)
        self.lib.espeak_SetParameter(3, pitch, 0)
        self.lib.espeak_SetParameter(4, rng_range, 0)
        b = text.encode()
        self.lib.espeak_Synth(b, len(b) + 1, 0, 1, 0, 0, None, None)
        self.lib.espeak_Synchronize()
        audio = (np.concatenate(self._chunks) if self._chunks else np.zeros(0, np.int16)).astype(np.float32) / 32768.0
        starts = [(s, p) for s, p in self._events]
        phones = []
        for i, (s, p) in enumerate(starts):
            e = starts[i + 1][0] if i + 1 < len(starts) else len(audio)
            phones.append((p, s / self.rate, max(e, s + 1) / self.rate))
        return audio, self.rate, phones


_ESPEAK: _Espeak | None = None


def _flite(text: str, voice: str, f0: float, f0_std: float, stretch: float):
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "s.wav"
        cmd = ["flite", "-voice", voice, "-psdur", "--setf", f"duration_stretch={stretch:.3f}",
               "--setf", f"int_f0_target_mean={f0:.1f}", "--setf", f"int_f0_target_stddev={f0_std:.1f}",
               "-t", text, "-o", str(out)]
        res = subprocess.run(cmd, capture_output=True, text=True, check=True)
        rate, audio = wavfile.read(out)
    audio = audio.astype(np.float32) / 32768.0
    phones, start = [], 0.0
    for tok in res.stdout.split():
        m = re.match(r"(.+):([0-9.]+)$", tok)
        if m:
            end = float(m.group(2))
            phones.append((m.group(1), start, end))
            start = end
    return audio, rate, phones


def synthesize(actor: int, emotion: str, text: str):
    """Speech at its native rate, with phoneme (name, start s, end s)."""
    global _ESPEAK
    engine, voice, pitch = ACTORS[actor]
    speed, pf, rf, _ = PROSODY[emotion]
    if engine == "flite":
        return _flite(text, voice, pitch * pf, pitch * 0.12 * rf, 1.0 / speed)
    if _ESPEAK is None:
        _ESPEAK = _Espeak()
    return _ESPEAK.synth(text, voice, int(np.clip(pitch * pf, 0, 99)), int(np.clip(50 * rf, 0, 99)), int(165 * speed))


def to_44k(audio: np.ndarray, rate: int) -> np.ndarray:
    if rate == features.SAMPLE_RATE:
        return audio.astype(np.float64)
    g = math.gcd(rate, features.SAMPLE_RATE)
    return resample_poly(audio.astype(np.float64), features.SAMPLE_RATE // g, rate // g)


def band_limit(audio: np.ndarray, band_rate: int) -> np.ndarray:
    """Down to `band_rate` and back: the band a telephone or a 16 kHz mic would keep."""
    g = math.gcd(band_rate, features.SAMPLE_RATE)
    down = resample_poly(audio, band_rate // g, features.SAMPLE_RATE // g)
    up = resample_poly(down, features.SAMPLE_RATE // g, band_rate // g)
    return up[: len(audio)] if len(up) >= len(audio) else np.pad(up, (0, len(audio) - len(up)))


def augment(audio: np.ndarray, emotion: str, rng: np.random.Generator, band: int | None = None):
    """Level, silence gaps, band limit, noise. Returns (audio, lead seconds, band, snr)."""
    sr = features.SAMPLE_RATE
    rms = np.sqrt(np.mean(audio**2) + 1e-12)
    level_db = -22.0 + PROSODY[emotion][3] + rng.uniform(-10, 8)
    audio = audio * (10 ** (level_db / 20) / rms)
    lead, tail = rng.uniform(0.1, 0.8), rng.uniform(0.2, 0.8)
    audio = np.concatenate([np.zeros(int(lead * sr)), audio, np.zeros(int(tail * sr))])
    if band is None:
        band = int(rng.choice([44100, 44100, 22050, 16000, 16000, 11025, 8000]))
    if band != sr:
        audio = band_limit(audio, band)
    snr = None
    if rng.random() < 0.6:
        snr = float(rng.uniform(12, 40))
        sig = 10 ** (level_db / 20)
        noise = rng.standard_normal(len(audio))
        if rng.random() < 0.5:  # pink-ish: integrate white noise a little
            noise = np.convolve(noise, np.exp(-np.arange(32) / 6.0), mode="same")
            noise /= noise.std() + 1e-12
        audio = audio + noise * sig * 10 ** (-snr / 20)
    peak = np.abs(audio).max()
    if peak > 0.99:
        audio *= 0.99 / peak
    return audio, lead, band, snr


def pink_noise(n: int, rng: np.random.Generator) -> np.ndarray:
    """Noise whose power falls 3 dB an octave (1/f), unit RMS: an FFT-shaped white noise."""
    spectrum = np.fft.rfft(rng.standard_normal(n))
    f = np.arange(len(spectrum), dtype=np.float64)
    f[0] = 1.0
    x = np.fft.irfft(spectrum / np.sqrt(f), n)
    return x / (x.std() + 1e-12)


def active_rms(x: np.ndarray) -> float:
    """RMS over the loudest half of 20 ms blocks: speech's level, not its pauses'."""
    block = features.SAMPLE_RATE // 50
    n = len(x) // block
    if n == 0:
        return float(np.sqrt(np.mean(x**2) + 1e-20))
    power = np.sort((x[: n * block].reshape(n, block) ** 2).mean(axis=1))
    return float(np.sqrt(power[n // 2:].mean() + 1e-20))


SPEEDS = ((9, 10), (19, 20), (1, 1), (21, 20), (11, 10))
"""Speed perturbation as Kaldi's recipes do it, as resampling ratios (new length over
old): 0.9x to 1.1x tempo, and with it pitch and formants shifted by the same ratio, which
is a vocal-tract-length change of up to 10 %."""


def room_response(rng: np.random.Generator, rt60: float, sr: int = features.SAMPLE_RATE) -> np.ndarray:
    """A synthetic room impulse response: the direct path, then exponentially decaying
    noise reaching -60 dB at `rt60` seconds (no measured rooms are available here)."""
    n = int(rt60 * sr)
    t = np.arange(n) / sr
    tail = rng.standard_normal(n) * np.exp(-6.9 * t / rt60)
    tail[: int(0.003 * sr)] = 0.0  # the first reflections come a few ms after the direct sound
    h = tail * 10 ** (rng.uniform(-12, -4) / 20) / (np.sqrt(np.sum(tail**2)) + 1e-12)
    h[0] = 1.0
    return h


def mu_law(audio: np.ndarray, mu: float = 255.0) -> np.ndarray:
    """G.711-style 8-bit mu-law companding and back: a telephone codec's quantisation."""
    peak = np.abs(audio).max() + 1e-12
    x = audio / peak
    y = np.sign(x) * np.log1p(mu * np.abs(x)) / np.log1p(mu)
    y = np.round(y * 127) / 127
    return np.sign(y) * ((1 + mu) ** np.abs(y) - 1) / mu * peak


def babble_of(n: int, rng: np.random.Generator, babble: list[np.ndarray]) -> np.ndarray:
    """`n` samples of three of the `babble` recordings at once, each from a random start
    and at unit RMS."""
    mix = np.zeros(n)
    for k in rng.choice(len(babble), size=min(3, len(babble)), replace=False):
        other = babble[int(k)]
        start = int(rng.integers(0, max(1, len(other) - n)))
        piece = other[start:start + n]
        mix[: len(piece)] += piece / (np.sqrt(np.mean(piece**2)) + 1e-12)
    return mix


def perturb_voice(clean: np.ndarray, rng: np.random.Generator, babble: list[np.ndarray],
                  call_noise: float = 0.0):
    """What a new voice and a real call change, on a real training recording before the
    corpus's usual augmentation: speed (tempo, pitch and vocal-tract length together),
    reverberation, a telephone codec, babble of other speakers. With `call_noise` > 0 that
    share of the recordings also gets a call's background at 0-20 dB SNR against the
    speech's active level, pink noise or babble of three other speakers by turns (the
    conditions `articulation` scores at 10 dB). Returns (audio, time scale of the phone
    times, what was done)."""
    sr = features.SAMPLE_RATE
    done = []
    up, down = SPEEDS[int(rng.integers(len(SPEEDS)))]
    audio = clean if up == down else resample_poly(clean, up, down)
    scale = up / down
    if up != down:
        done.append(f"speed {down / up:.2f}")
    if rng.random() < 0.3:
        rt60 = float(rng.uniform(0.15, 0.7))
        audio = fftconvolve(audio, room_response(rng, rt60))[: len(audio)]
        done.append(f"reverb {rt60:.2f} s")
    if babble and rng.random() < 0.25:
        snr = float(rng.uniform(5, 20))
        mix = babble_of(len(audio), rng, babble)
        rms = np.sqrt(np.mean(audio**2)) + 1e-12
        audio = audio + mix * rms * 10 ** (-snr / 20) / (np.sqrt(np.mean(mix**2)) + 1e-12)
        done.append(f"babble {snr:.0f} dB")
    if call_noise > 0 and rng.random() < call_noise:
        snr = float(rng.uniform(0, 20))
        if babble and rng.random() < 0.5:
            mix = babble_of(len(audio), rng, babble)
            kind = "babble"
        else:
            mix = pink_noise(len(audio), rng)
            kind = "pink noise"
        audio = audio + mix * active_rms(audio) * 10 ** (-snr / 20) / (active_rms(mix) + 1e-12)
        done.append(f"call {kind} {snr:.0f} dB")
    if rng.random() < 0.15:
        audio = mu_law(band_limit(audio, 8000))
        done.append("mu-law 8 kHz")
    return audio, scale, done


def make_utterance(actor: int, emotion: str, text: str, rng: np.random.Generator, band: int | None = None):
    audio, rate, phones = synthesize(actor, emotion, text)
    audio = to_44k(audio, rate)
    audio, lead, band, snr = augment(audio, emotion, rng, band)
    total = len(audio) / features.SAMPLE_RATE
    shifted = [("pau", 0.0, lead)] + [(p, s + lead, e + lead) for p, s, e in phones]
    shifted.append(("pau", shifted[-1][2], total))
    frames = features.frame_count(len(audio), features.SAMPLE_RATE, FPS)
    targets = face_targets(shifted, audio, features.SAMPLE_RATE, emotion, FPS, frames, rng)
    return audio.astype(np.float32), targets, band, snr, shifted


def make_silence(rng: np.random.Generator, seconds: float):
    """Silence or faint noise only: the face must stay neutral with its mouth closed."""
    n = int(seconds * features.SAMPLE_RATE)
    audio = np.zeros(n)
    if rng.random() < 0.7:
        audio = rng.standard_normal(n) * 10 ** (rng.uniform(-75, -45) / 20)
    frames = features.frame_count(n, features.SAMPLE_RATE, FPS)
    phones = [("pau", 0.0, seconds)]
    targets = face_targets(phones, audio, features.SAMPLE_RATE, "neutral", FPS, frames, rng)
    return audio.astype(np.float32), targets, phones


def generate(out: Path, seed: int = 0, sentences_per_emotion: int = 4, actors: list[int] | None = None,
             silences: int = 24, progress=print) -> list[Utterance]:
    """Writes the corpus; reproducible from `seed` (the synthesisers are deterministic)."""
    rng = np.random.default_rng(seed)
    (out / "utt").mkdir(parents=True, exist_ok=True)
    records: list[Utterance] = []
    actors = list(range(len(ACTORS))) if actors is None else actors
    total = len(actors) * len(EMOTIONS) * sentences_per_emotion
    done = 0
    for a in actors:
        split = "test" if a in HELD_OUT else "train"
        for e in EMOTIONS:
            picks = rng.choice(len(SENTENCES), size=sentences_per_emotion, replace=False)
            for k, si in enumerate(picks):
                uid = f"a{a:02d}-{e}-{k}"
                audio, targets, band, snr, phones = make_utterance(a, e, SENTENCES[si], rng)
                _save(out, uid, audio, targets, phones)
                records.append(Utterance(uid, a, e, SENTENCES[si], split, ACTORS[a][1], len(audio) / features.SAMPLE_RATE,
                                         len(targets), band, snr))
                done += 1
                if done % 50 == 0 or done == total:
                    progress(f"corpus: {done}/{total} utterances")
    for k in range(silences):
        uid = f"silence-{k}"
        audio, targets, phones = make_silence(rng, float(rng.uniform(1.0, 3.0)))
        _save(out, uid, audio, targets, phones)
        records.append(Utterance(uid, -1, "neutral", "", "train" if k % 4 else "test", "none",
                                 len(audio) / features.SAMPLE_RATE, len(targets), 44100, None))
    (out / "index.json").write_text(json.dumps({"seed": seed, "fps": FPS, "utterances": [asdict(r) for r in records]}, indent=1))
    return records


def _save(out: Path, uid: str, audio: np.ndarray, targets: np.ndarray, phones=None) -> None:
    """`phones` (name, start s, end s) are kept for the articulation evaluation, which
    scores the face frame by frame against the phone heard at that frame."""
    pcm = np.clip(np.round(audio * 32767), -32768, 32767).astype(np.int16)
    extra = {} if phones is None else {"phones": np.array(json.dumps([list(p) for p in phones]))}
    np.savez(out / "utt" / f"{uid}.npz", audio=pcm, targets=targets, **extra)


def add_real_speech(out: Path, prompts: list, copies: int = 2, seed: int = 0, progress=print,
                    copies_by_source: dict[str, int] | None = None,
                    voice_augment: bool = False, call_noise: float = 0.0) -> list[Utterance]:
    """Real recordings with aligned phones (realspeech.aligned) into the corpus at `out`.

    Training prompts go in `copies` times, each copy with its own augmentation (level,
    silence gaps, noise: the synthetic corpus's; band limits narrower than the recording
    itself), teacher targets from their aligned phones. Held-out prompts go in once,
    clean, as the `real_test` split: no training reads them. `copies_by_source` overrides
    `copies` for a source (the many LibriSpeech speakers need no second copy to be varied).
    Each real speaker is an actor of its own (100 Allison, 101 ARCTIC slt, 1000 + the
    LibriSpeech speaker id), so figures can be given per speaker. With `voice_augment`
    every training copy also goes through `perturb_voice` first (speed, reverberation,
    codec, babble of other training speakers), its phone times scaled with its speed, and
    `call_noise` of them a call's background (`perturb_voice`).
    """
    from . import realspeech
    rng = np.random.default_rng(seed + 1)
    index = json.loads((out / "index.json").read_text())
    records = [r for r in index["utterances"] if not r["id"].startswith("real-")]
    added: list[Utterance] = []
    actor_of = {"allison": 100, "arctic": 101}

    def actor(prompt) -> int:
        if prompt.source == "librispeech":
            return 1000 + int(prompt.speaker.rsplit("-", 1)[1])
        return actor_of[prompt.source]

    babble: list[np.ndarray] = []
    if call_noise and not voice_augment:
        raise ValueError("call noise is part of the voice augmentation: ask for both")
    if voice_augment:  # other training speakers, the babble of a call's background
        pool = [p for p, _ in prompts if not p.held_out and p.source == "librispeech"]
        for k in rng.choice(len(pool), size=min(24, len(pool)), replace=False) if pool else []:
            x, rate = realspeech.read_audio(pool[int(k)].path)
            babble.append(to_44k(x, rate))
    perturbed = 0
    for k, (prompt, phones) in enumerate(prompts):
        x, rate = realspeech.read_audio(prompt.path)
        clean = to_44k(x, rate)
        n_copies = (copies_by_source or {}).get(prompt.source, copies)
        for c in range(1 if prompt.held_out else n_copies):
            scale = 1.0
            if prompt.held_out:
                audio, lead, band = clean, 0.0, rate
                snr = None
            else:
                source = clean
                if voice_augment:
                    source, scale, done = perturb_voice(clean, rng, babble, call_noise)
                    perturbed += bool(done)
                bands = [b for b in (16000, 11025, 8000) if b < rate] + [features.SAMPLE_RATE]
                audio, lead, band, snr = augment(source, "neutral", rng, band=int(rng.choice(bands)))
                band = min(band, rate)
            total = len(audio) / features.SAMPLE_RATE
            shifted = [(p, s * scale + lead, e * scale + lead) for p, s, e in phones]
            if lead > 0:
                shifted = [("pau", 0.0, lead)] + shifted
            if shifted[-1][2] < total:
                shifted.append(("pau", shifted[-1][2], total))
            frames = features.frame_count(len(audio), features.SAMPLE_RATE, FPS)
            targets = face_targets(shifted, audio, features.SAMPLE_RATE, "neutral", FPS, frames, rng)
            uid = f"real-{prompt.source}-{prompt.name.replace('/', '_')}-{c}"
            _save(out, uid, audio.astype(np.float32), targets, shifted)
            added.append(Utterance(uid, actor(prompt), "neutral", prompt.text or "",
                                   "real_test" if prompt.held_out else "train", prompt.speaker or prompt.source,
                                   total, frames, band, snr))
        if (k + 1) % 100 == 0 or k + 1 == len(prompts):
            progress(f"corpus: {k + 1}/{len(prompts)} real prompts")
    index["utterances"] = records + [asdict(r) for r in added]
    train = [r for r in added if r.split == "train"]
    speakers = sorted({r.voice for r in train})
    held = sorted({r.voice for r in added if r.split != "train"})
    index["real"] = {"copies": copies, "copies_by_source": copies_by_source or {}, "voice_augment": voice_augment,
                     "call_noise": call_noise, "perturbed_copies": perturbed, "train_utterances": len(train),
                     "train_speakers": len(speakers), "held_out_speakers": held,
                     "train_minutes": round(sum(r.seconds for r in train) / 60, 2),
                     "held_out_utterances": len(added) - len(train),
                     "held_out_minutes": round(sum(r.seconds for r in added if r.split != "train") / 60, 2)}
    (out / "index.json").write_text(json.dumps(index, indent=1))
    return added


def load_phones(corpus: Path, uid: str) -> list[tuple[str, float, float]] | None:
    z = np.load(corpus / "utt" / f"{uid}.npz")
    if "phones" not in z:
        return None
    return [tuple(p) for p in json.loads(str(z["phones"]))]


def load(corpus: Path) -> tuple[dict, list[dict]]:
    index = json.loads((corpus / "index.json").read_text())
    return index, index["utterances"]


def load_utterance(corpus: Path, uid: str) -> tuple[np.ndarray, np.ndarray]:
    z = np.load(corpus / "utt" / f"{uid}.npz")
    return z["audio"].astype(np.float32) / 32768.0, z["targets"]


RAVDESS_EMOTIONS = {1: "neutral", 2: "calm", 3: "happy", 4: "sad", 5: "angry", 6: "fearful", 7: "disgust", 8: "surprised"}


def load_ravdess(root: Path, out: Path, held_out: tuple[int, ...] = (21, 22, 23, 24)) -> list[Utterance]:
    """Converts a RAVDESS-layout folder with tracked targets into this corpus format.

    Layout: `root/Actor_NN/MM-VV-EE-II-SS-RR-NN.wav` (RAVDESS names: modality, vocal
    channel, emotion 01-08, intensity, statement, repetition, actor), each with a
    `<same stem>.targets.npy` beside it: float32 [frames, 49] at 30 fps (3 rotation
    parameters, then the 46 FaceWarehouse weights). Actors in `held_out` form the test split.
    """
    (out / "utt").mkdir(parents=True, exist_ok=True)
    records = []
    for wav in sorted(root.glob("Actor_*/*.wav")):
        parts = wav.stem.split("-")
        if len(parts) != 7:
            raise ValueError(f"{wav}: not a RAVDESS file name (MM-VV-EE-II-SS-RR-AA.wav)")
        emotion = RAVDESS_EMOTIONS[int(parts[2])]
        actor = int(parts[6])
        tpath = wav.with_suffix(".targets.npy")
        if not tpath.exists():
            raise FileNotFoundError(f"{wav}: no tracked targets at {tpath.name}")
        rate, audio = wavfile.read(wav)
        audio = audio.astype(np.float32)
        if audio.ndim == 2:
            audio = audio.mean(axis=1)
        if np.issubdtype(np.asarray(wavfile.read(wav)[1]).dtype, np.integer):
            audio /= 32768.0
        audio = to_44k(audio, rate).astype(np.float32)
        targets = np.load(tpath).astype(np.float32)
        frames = features.frame_count(len(audio), features.SAMPLE_RATE, FPS)
        if targets.shape[1] != 49:
            raise ValueError(f"{tpath}: targets have {targets.shape[1]} columns, expected 49")
        if targets.shape[0] < frames:
            targets = np.concatenate([targets, np.repeat(targets[-1:], frames - targets.shape[0], 0)])
        targets = targets[:frames]
        uid = wav.stem
        _save(out, uid, audio, targets)
        records.append(Utterance(uid, actor, emotion, parts[4], "test" if actor in held_out else "train", f"actor{actor}",
                                 len(audio) / features.SAMPLE_RATE, frames, rate, None))
    (out / "index.json").write_text(json.dumps({"seed": None, "fps": FPS, "source": str(root),
                                                "utterances": [asdict(r) for r in records]}, indent=1))
    return records
