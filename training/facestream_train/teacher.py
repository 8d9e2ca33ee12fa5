"""The synthetic face teacher: phoneme timings + emotion -> 46 weights and head rotation.

Speech animation here follows the classic dominance model of coarticulation (Cohen and
Massaro 1993): every phoneme pulls the face toward its viseme's target with a dominance
that rises and falls smoothly around the phoneme, so neighbours overlap and blend rather
than switch. Bilabial closures and labiodentals dominate strongly (lips must close), vowels
less. Emotions add expression offsets and scale articulation; blinks come at pauses and
at random; head motion follows the loudness envelope (nods on stress) plus slow drift.
"""

from __future__ import annotations

import numpy as np

from .rig import INDEX

# viseme -> ({channel: weight}, dominance strength)
VISEMES: dict[str, tuple[dict[str, float], float]] = {
    "sil": ({}, 0.6),
    "PP": ({"LipsTogether": 1.0, "MouthPress_L": 0.35, "MouthPress_R": 0.35, "JawOpen": 0.03}, 3.0),
    "FF": ({"LipsLowerClose": 0.7, "LipsUpperUp_L": 0.2, "LipsUpperUp_R": 0.2, "JawOpen": 0.08}, 2.5),
    "TH": ({"JawOpen": 0.15, "LipsUpperUp_L": 0.1, "LipsUpperUp_R": 0.1}, 1.2),
    "DD": ({"JawOpen": 0.2, "LipsStretch_L": 0.1, "LipsStretch_R": 0.1}, 1.0),
    "kk": ({"JawOpen": 0.25}, 0.8),
    "CH": ({"LipsFunnel": 0.55, "LipsPucker": 0.25, "JawOpen": 0.15}, 1.8),
    "SS": ({"LipsStretch_L": 0.3, "LipsStretch_R": 0.3, "JawOpen": 0.08}, 1.5),
    "RR": ({"LipsPucker": 0.35, "LipsFunnel": 0.25, "JawOpen": 0.15}, 1.2),
    "aa": ({"JawOpen": 0.7, "LipsLowerDown_L": 0.3, "LipsLowerDown_R": 0.3, "LipsUpperUp_L": 0.1, "LipsUpperUp_R": 0.1}, 1.0),
    "E": ({"JawOpen": 0.4, "LipsStretch_L": 0.3, "LipsStretch_R": 0.3, "LipsLowerDown_L": 0.15, "LipsLowerDown_R": 0.15}, 1.0),
    "I": ({"JawOpen": 0.18, "LipsStretch_L": 0.5, "LipsStretch_R": 0.5, "MouthSmile_L": 0.1, "MouthSmile_R": 0.1}, 1.0),
    "O": ({"JawOpen": 0.5, "LipsFunnel": 0.6, "LipsPucker": 0.2}, 1.1),
    "U": ({"JawOpen": 0.15, "LipsPucker": 0.8, "LipsFunnel": 0.3}, 1.3),
    "ax": ({"JawOpen": 0.35, "LipsLowerDown_L": 0.1, "LipsLowerDown_R": 0.1}, 0.7),
    "hh": ({"JawOpen": 0.25}, 0.5),
}

# flite (CMU ARPAbet, lower case) and espeak-ng mnemonics -> viseme
_ARPA = {
    "pau": "sil", "h#": "sil", "brth": "sil",
    "p": "PP", "b": "PP", "m": "PP", "f": "FF", "v": "FF", "th": "TH", "dh": "TH",
    "t": "DD", "d": "DD", "n": "DD", "l": "DD", "k": "kk", "g": "kk", "ng": "kk",
    "ch": "CH", "jh": "CH", "sh": "CH", "zh": "CH", "s": "SS", "z": "SS", "r": "RR", "er": "RR",
    "aa": "aa", "ae": "aa", "ah": "aa", "ay": "aa", "aw": "aa", "eh": "E", "ey": "E",
    "ih": "I", "iy": "I", "y": "I", "ao": "O", "ow": "O", "oy": "O", "uh": "U", "uw": "U", "w": "U",
    "ax": "ax", "hh": "hh",
}


def viseme_of(phone: str) -> str:
    p = phone.strip().lower()
    if p in _ARPA:
        return _ARPA[p]
    # espeak-ng mnemonics: strip stress and length marks, then classify by shape.
    q = p.strip("'\",:;_!#%=") or "_"
    if q in ("_", "", "||", "|"):
        return "sil"
    head = q[0]
    table = {
        "p": "PP", "b": "PP", "m": "PP", "f": "FF", "v": "FF", "t": "DD", "d": "DD", "n": "DD",
        "l": "DD", "k": "kk", "g": "kk", "s": "SS", "z": "SS", "r": "RR", "w": "U", "j": "I",
        "h": "hh", "a": "aa", "e": "E", "i": "I", "o": "O", "u": "U", "@": "ax", "3": "RR",
        "0": "O", "v": "FF", "x": "kk", "c": "kk", "q": "kk",
    }
    if q.startswith(("tS", "dZ", "S", "Z")) or q in ("ts", "dz"):
        return "CH"
    if q.startswith(("T", "D")):
        return "TH"
    if q.startswith("N"):
        return "kk"
    if q.startswith(("A", "a", "V", "&")):
        return "aa"
    if q.startswith(("E",)):
        return "E"
    if q.startswith(("I", "y", "Y")):
        return "I"
    if q.startswith(("O", "Q")):
        return "O"
    if q.startswith(("U",)):
        return "U"
    return table.get(head.lower(), "ax")


EMOTIONS = ["neutral", "calm", "happy", "sad", "angry", "fearful", "disgust", "surprised"]

# emotion -> (expression offsets, articulation scale)
EMOTION_FACE: dict[str, tuple[dict[str, float], float]] = {
    "neutral": ({}, 1.0),
    "calm": ({"MouthSmile_L": 0.06, "MouthSmile_R": 0.06, "EyeSquint_L": 0.05, "EyeSquint_R": 0.05}, 0.8),
    "happy": ({"MouthSmile_L": 0.5, "MouthSmile_R": 0.5, "MouthDimple_L": 0.2, "MouthDimple_R": 0.2,
               "EyeSquint_L": 0.3, "EyeSquint_R": 0.3, "BrowsU_C": 0.1}, 1.1),
    "sad": ({"MouthFrown_L": 0.4, "MouthFrown_R": 0.4, "BrowsU_C": 0.45, "EyeDown_L": 0.2, "EyeDown_R": 0.2,
             "ChinUpperRaise": 0.15}, 0.7),
    "angry": ({"BrowsD_L": 0.6, "BrowsD_R": 0.6, "EyeSquint_L": 0.25, "EyeSquint_R": 0.25, "MouthPress_L": 0.15,
               "MouthPress_R": 0.15, "LipsUpperUp_L": 0.1, "LipsUpperUp_R": 0.1}, 1.2),
    "fearful": ({"BrowsU_C": 0.5, "BrowsU_L": 0.3, "BrowsU_R": 0.3, "EyeOpen_L": 0.4, "EyeOpen_R": 0.4,
                 "LipsStretch_L": 0.3, "LipsStretch_R": 0.3}, 0.9),
    "disgust": ({"LipsUpperUp_L": 0.4, "LipsUpperUp_R": 0.3, "BrowsD_L": 0.3, "BrowsD_R": 0.3, "EyeSquint_L": 0.3,
                 "EyeSquint_R": 0.3, "ChinLowerRaise": 0.2}, 0.9),
    "surprised": ({"BrowsU_L": 0.6, "BrowsU_R": 0.6, "BrowsU_C": 0.4, "EyeOpen_L": 0.5, "EyeOpen_R": 0.5,
                   "JawOpen": 0.1}, 1.1),
}


def _vec(weights: dict[str, float]) -> np.ndarray:
    v = np.zeros(46, np.float64)
    for k, w in weights.items():
        v[INDEX[k]] = w
    return v


def face_targets(phones: list[tuple[str, float, float]], audio: np.ndarray, rate: int, emotion: str,
                 fps: float, frames: int, rng: np.random.Generator) -> np.ndarray:
    """[frames, 49]: 3 rotation parameters then 46 weights, at frame times t / fps.

    `phones` holds (phone, start s, end s) for the whole utterance, silences included.
    """
    t = np.arange(frames) / fps
    offsets, scale = EMOTION_FACE[emotion]
    num = np.zeros((frames, 46))
    den = np.full((frames, 1), 1e-3)  # a faint pull to neutral where no phoneme dominates
    for phone, start, end in phones:
        vis = viseme_of(phone)
        target, strength = VISEMES[vis]
        centre = 0.5 * (start + end)
        # Dominance spreads beyond the phoneme itself (anticipation and carry-over).
        width = 0.5 * (end - start) + 0.035
        dom = strength * np.exp(-(((t - centre) / width) ** 2))[:, None]
        num += dom * (_vec(target) * (scale if vis != "PP" else 1.0))
        den += dom
    weights = num / den
    # Emotion shows throughout, easing in over the first 300 ms.
    ease = np.clip(t / 0.3, 0, 1)[:, None]
    weights = weights + ease * _vec(offsets)
    # Blinks: at pauses longer than 200 ms, and every 2-6 s otherwise.
    blink = np.zeros(frames)
    times = [0.5 * (s + e) for p, s, e in phones if viseme_of(p) == "sil" and e - s > 0.2 and s > 0.1]
    tt = rng.uniform(0.5, 3.0)
    while tt < t[-1] if frames else False:
        times.append(tt)
        tt += rng.uniform(2.0, 6.0)
    for bt in times:
        blink = np.maximum(blink, np.exp(-(((t - bt) / 0.06) ** 2)))
    weights[:, INDEX["EyeBlink_L"]] += blink
    weights[:, INDEX["EyeBlink_R"]] += blink
    weights = np.clip(weights, 0.0, 1.0)

    # Head: nod with the loudness envelope (stress), sway slowly, roll a little.
    hop = rate / fps
    env = np.array([np.sqrt(np.mean(audio[int(i * hop): int(i * hop + hop)] ** 2) + 1e-12) if int(i * hop) < len(audio) else 0.0
                    for i in range(frames)])
    env = env / (env.max() + 1e-9)
    kernel = np.exp(-0.5 * (np.arange(-6, 7) / 3.0) ** 2)
    env_s = np.convolve(env, kernel / kernel.sum(), mode="same")
    phase = rng.uniform(0, 2 * np.pi, 3)
    energy = {"angry": 1.5, "happy": 1.2, "surprised": 1.3, "sad": 0.6, "calm": 0.6}.get(emotion, 1.0)
    qx = 0.035 * energy * env_s + 0.01 * np.sin(2 * np.pi * 0.3 * t + phase[0])
    qy = 0.02 * energy * np.sin(2 * np.pi * 0.17 * t + phase[1]) + 0.01 * env_s
    qz = 0.01 * np.sin(2 * np.pi * 0.11 * t + phase[2])
    rotation = np.stack([qx, qy, qz], axis=1)
    return np.concatenate([rotation, weights], axis=1).astype(np.float32)
