import math

import numpy as np
import pytest

from facestream_train import features as F


def test_columns_follow_the_definition():
    rng = np.random.default_rng(1)
    x = rng.standard_normal(5000) * 0.1
    cols = F.columns(x, -2, 30)
    w = F.hann_periodic()
    for c in (-2, 0, 1, 2, 17, 30):
        seg = np.zeros(256)
        for i, s in enumerate(range(128 * c - 256, 128 * c)):
            if 0 <= s < len(x):
                seg[i] = x[s]
        p = np.abs(np.fft.rfft(seg * w)[:128]) ** 2
        want = np.clip((10 * np.log10(p + 1e-10) + 60) / 100, 0, 1)
        np.testing.assert_allclose(cols[c + 2], want, atol=1e-6)


def test_silence_is_zero_and_loudness_is_kept():
    assert F.columns(np.zeros(2000), 1, 10).max() == 0.0
    t = np.arange(4096) / F.SAMPLE_RATE
    loud = F.columns(0.5 * np.sin(2 * np.pi * 1000 * t), 20, 20)
    quiet = F.columns(0.05 * np.sin(2 * np.pi * 1000 * t), 20, 20)
    # Fixed reference: 20 dB quieter is 0.2 lower at the peak, not normalised away.
    assert abs((loud.max() - quiet.max()) - 0.2) < 0.01


def test_frame_timing():
    assert F.frame_window_end(0, 30) == 0
    assert F.frame_window_end(1, 30) == 1408
    assert F.frame_count(16000, 16000, 30) == 30
    assert F.frame_count(16001, 16000, 30) == 31
    cols, index = F.utterance_columns(np.zeros(44100), 30, 30)
    assert index.shape == (30, 32)
    # frame 1's newest column is 11 (ends at sample 1408); its window holds columns -20..11
    first = -31
    assert index[1, -1] + first == 11 and index[1, 0] + first == -20


def test_windows_are_the_columns_transposed():
    rng = np.random.default_rng(2)
    x = rng.standard_normal(20000) * 0.1
    win = F.frame_windows(x, 30, 10)
    assert win.shape == (10, 1, 128, 32)
    end = F.frame_window_end(7, 30) // 128
    np.testing.assert_allclose(win[7, 0, :, -1], F.columns(x, end, end)[0], atol=1e-6)
    assert math.isclose(win[0].max(), 0.0)


def _normalised(signal, shift_db=0.0, **kw):
    prior = tuple(v + shift_db for v in F.speech_mean_db([signal]))
    return F.DEFAULT.with_normalisation(F.Normalisation(prior_db=prior, **kw))


def test_normalisation_is_causal_and_moves_a_voice_onto_the_prior():
    rng = np.random.default_rng(1)
    x = rng.standard_normal(44100) * 0.05
    cfg = _normalised(x, prior_columns=20.0, max_columns=60.0)
    full = F.columns(x, 1, 300, cfg)
    # No column depends on audio after it.
    assert np.array_equal(full[:150], F.columns(x[: 128 * 150], 1, 150, cfg))
    # The same voice 12 dB louder is moved back onto the prior as the session goes.
    loud = F.columns(x * 4, 1, 300, cfg)
    plain_loud = F.columns(x * 4, 1, 300)
    assert abs(plain_loud[250:].mean() - full[250:].mean()) > 0.1
    assert abs(loud[250:].mean() - full[250:].mean()) < 0.01


def test_normalisation_leaves_silence_alone_and_round_trips_through_the_manifest():
    cfg = _normalised(np.random.default_rng(2).standard_normal(22050) * 0.1, shift_db=-6.0)
    silence = np.zeros(44100)
    assert np.all(F.columns(silence, -31, 200, cfg) == 0.0)
    assert F.FeatureConfig.from_manifest(cfg.to_manifest()).normalisation.gate_db == cfg.normalisation.gate_db
    assert "normalisation" not in F.DEFAULT.to_manifest()
    assert F.FeatureConfig.from_manifest(F.DEFAULT.to_manifest()) == F.DEFAULT
    with pytest.raises(ValueError, match="starts at or before column 1"):
        F.columns(silence, 5, 10, cfg)
