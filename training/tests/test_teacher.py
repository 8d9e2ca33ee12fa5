import numpy as np

from facestream_train.rig import INDEX
from facestream_train.teacher import face_targets, viseme_of


def test_silence_is_a_closed_neutral_mouth():
    rng = np.random.default_rng(0)
    t = face_targets([("pau", 0.0, 2.0)], np.zeros(88200), 44100, "neutral", 30, 60, rng)
    mouth = [INDEX[k] for k in ("JawOpen", "LipsFunnel", "LipsPucker", "MouthSmile_L", "LipsStretch_L")]
    assert np.abs(t[:, 3:][:, mouth]).max() < 1e-6


def test_vowels_open_the_jaw_and_closures_close_the_lips():
    rng = np.random.default_rng(0)
    phones = [("pau", 0, 0.3), ("m", 0.3, 0.4), ("aa", 0.4, 0.6), ("p", 0.6, 0.7), ("pau", 0.7, 1.0)]
    t = face_targets(phones, np.zeros(44100), 44100, "neutral", 30, 30, rng)[:, 3:]
    assert t[15, INDEX["JawOpen"]] > 0.5  # mid "aa" at 0.5 s
    assert t[11, INDEX["LipsTogether"]] > 0.5  # mid "m" at 0.35 s
    # Coarticulation: smooth, no step changes.
    assert np.abs(np.diff(t[:, INDEX["JawOpen"]])).max() < 0.35


def test_phone_names_of_both_synthesisers_map_to_visemes():
    assert viseme_of("aa") == "aa" and viseme_of("pau") == "sil" and viseme_of("b") == "PP"
    assert viseme_of("A@") == "aa" and viseme_of("O:") == "O" and viseme_of("_:") == "sil" and viseme_of("tS") == "CH"
