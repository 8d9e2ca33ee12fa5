"""The articulation measure and the real-speech preparation it rests on."""

import numpy as np

from facestream_train import articulation, realspeech
from facestream_train.rig import INDEX


def test_transcripts_are_normalised_to_words_the_aligner_knows():
    assert realspeech.normalise("Press 7 to delete this message.") == "press seven to delete this message"
    assert realspeech.normalise("press * to toggle, # to exit") == "press star to toggle pound to exit"
    assert realspeech.normalise("Call-Forward on Busy.") == "call forward on busy"
    assert realspeech.normalise("You have 21 messages") == "you have twenty one messages"
    assert realspeech.normalise("[ascending tones]") is None
    assert realspeech.normalise("extension 12345") is None


def test_aligner_phone_names_become_the_teachers():
    assert [realspeech._phone_name(p) for p in ("SIL", "+NSN+", "AH0", "M", "sp")] == ["pau", "pau", "ah", "m", "pau"]


def test_a_broken_alignment_is_refused():
    import pytest
    with pytest.raises(ValueError, match="lasts"):
        realspeech._checked([("pau", 0, 0.2), ("aa", 0.2, 1.5)], 1.5)
    with pytest.raises(ValueError, match="no speech"):
        realspeech._checked([("pau", 0, 1.0)], 1.0)
    assert realspeech._checked([("m", 0.1, 0.2)], 0.5) == [("pau", 0.0, 0.1), ("m", 0.1, 0.2), ("pau", 0.2, 0.5)]


def item(rng):
    """Phones m, aa, uw, p, aa in turn, 200 ms each, and a teacher that acts them out."""
    phones = [("pau", 0.0, 0.2), ("m", 0.2, 0.4), ("aa", 0.4, 0.6), ("uw", 0.6, 0.8), ("p", 0.8, 1.0), ("aa", 1.0, 1.2)]
    frames = 36
    cls = articulation.frame_classes(phones, frames)
    targets = np.zeros((frames, 49), np.float32)
    targets[:, 3 + INDEX["LipsTogether"]] = np.where(cls == "PP", 0.9, 0.0)
    targets[:, 3 + INDEX["JawOpen"]] = np.where(cls == "aa", 0.6, 0.05)
    targets[:, 3 + INDEX["LipsPucker"]] = np.where(cls == "U", 0.7, 0.0)
    targets[:, 3:] += rng.uniform(0, 0.01, (frames, 46))
    return {"audio": np.zeros(44100, np.float32), "targets": targets, "phones": phones}


def test_the_teachers_own_face_scores_one_and_a_flat_face_zero():
    it = item(np.random.default_rng(0))
    classes = articulation.frame_classes(it["phones"], len(it["targets"]))
    assert list(classes[6:12]) == ["PP"] * 6 and classes[0] == "sil"
    perfect = articulation.score(lambda audio, n: it["targets"][:, 3:], [it])
    for k in ("closure", "jaw", "rounding"):
        assert abs(perfect[f"{k}_fraction"] - 1) < 1e-6
    assert perfect["mouth_mse"] == 0 and abs(perfect["jitter_ratio"] - 1) < 1e-6
    flat = articulation.score(lambda audio, n: np.full((n, 46), 0.2, np.float32), [it])
    for k in ("closure", "jaw", "rounding"):
        assert abs(flat[f"{k}_fraction"]) < 1e-6
    assert flat["jitter"] == 0
    half = articulation.score(lambda audio, n: 0.5 * it["targets"][:, 3:], [it])
    assert abs(half["closure_fraction"] - 0.5) < 1e-6


def test_quiet_clips_are_silence_and_noise_only():
    clips = articulation.quiet_clips()
    assert len(clips) == 6 and np.all(clips[0] == 0)
    assert all(np.sqrt(np.mean(c ** 2)) < 0.05 for c in clips)


def test_a_late_teacher_loses_contrast_with_its_lag():
    it = item(np.random.default_rng(1))
    late = articulation.delayed_teacher([it], lags=(1, 2, 6))
    assert 0 < late[2]["closure"] < late[1]["closure"] < 1
    assert late[6]["closure"] < 0.05  # six frames late: never on the p/b/m it belongs to
