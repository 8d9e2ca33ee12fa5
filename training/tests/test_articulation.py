"""The articulation measure and the real-speech preparation it rests on."""

import re

import numpy as np
import pytest

from facestream_train import articulation, corpus, realspeech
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


def test_closure_by_phone_tells_a_late_closure_from_a_missing_one():
    it = item(np.random.default_rng(2))
    t = it["targets"][:, 3:]
    perfect = articulation.score(lambda audio, n: t, [it])["closure_by_phone"]
    assert set(perfect) == {"m", "p"} and perfect["m"]["frames"] == 6
    assert all(abs(perfect[ph][k] - 1) < 1e-6 for ph in perfect for k in ("1", "2", "3", "4+", "all"))
    # One frame late: each closure's first frame is missed, the rest is the teacher's (less
    # the closure now shown on each open vowel's first frame, which lifts the baseline).
    late = articulation.score(lambda audio, n: np.concatenate([t[:1], t[:-1]]), [it])["closure_by_phone"]
    assert late["m"]["1"] < 0.05 and late["p"]["1"] < 0.05
    assert all(0.75 < late[ph][k] < 0.9 for ph in late for k in ("2", "3", "4+"))
    # Never closing on /p/ (a sound not recognised): every place of it at zero.
    deaf = t.copy()
    deaf[24:30, INDEX["LipsTogether"]] = deaf[12:18, INDEX["LipsTogether"]].mean()
    missed = articulation.score(lambda audio, n: deaf, [it])["closure_by_phone"]
    assert abs(missed["m"]["all"] - 1) < 1e-6 and all(abs(missed["p"][k]) < 0.05 for k in ("1", "2", "4+", "all"))
    text = articulation.closure_table({"m1": {"real": {"closure_by_phone": late}}})
    assert "| m1 | Allison vm-* + ARCTIC slt | /m/ (6) |" in text


def test_the_readers_in_training_are_scored_only_when_asked_and_only_from_training(tmp_path):
    import json
    (tmp_path / "utt").mkdir()
    recs = []
    for k, (split, actor, voice) in enumerate([("train", 1001, "libri-19")] * 5 + [("train", 1002, "libri-26")] * 3
                                              + [("real_test", 1688, "libri-1688"), ("train", 3, "synthetic-3"),
                                                 ("test", 4, "synthetic-4")]):
        it = item(np.random.default_rng(k))
        corpus._save(tmp_path, f"u{k}", it["audio"], it["targets"], it["phones"])
        recs.append({"id": f"u{k}", "split": split, "actor": actor, "voice": voice})
    (tmp_path / "index.json").write_text(json.dumps({"utterances": recs}))
    plain = articulation.corpus_sets(tmp_path)
    assert "trained" not in plain and [len(plain[k]) for k in ("synthetic", "real", "speakers")] == [1, 0, 1]
    sets = articulation.corpus_sets(tmp_path, trained=4)
    ids = [it["id"] for it in sets["trained"]]
    assert len(ids) == 4 and set(ids) <= {f"u{k}" for k in range(8)}, "training readers' clips only"
    assert articulation.corpus_sets(tmp_path, trained=4)["trained"][0]["id"] == ids[0], "a fixed draw"
    assert len(articulation.corpus_sets(tmp_path, trained=50)["trained"]) == 8
    res = articulation.score(lambda audio, n: np.zeros((n, 46), np.float32), sets["trained"])
    assert "by_speaker" not in res, "scored pooled"
    text = articulation.table({"m": {"trained": res, "quiet_jaw_open": 0.0}})
    assert "| m | real readers in training, pooled (4 utt.) |" in text
    for k in range(8):
        recs[k]["actor"] = 5  # synthetic actors only: nothing to score
    (tmp_path / "index.json").write_text(json.dumps({"utterances": recs}))
    with pytest.raises(ValueError, match="no real readers in training"):
        articulation.corpus_sets(tmp_path, trained=4)


def _fake_resemblyzer(root, clips):
    """Resemblyzer's audio_data layout, its clips spoken by espeak-ng and stored as FLAC."""
    import subprocess
    train, test = root / "librispeech_train-clean-100", root / "librispeech_test-other"
    train.mkdir(parents=True)
    lines = [";ID  |SEX| SUBSET           |MINUTES| NAME"]
    for spk, sex, held_out, text in clips:
        folder = test / spk if held_out else train
        folder.mkdir(parents=True, exist_ok=True)
        wav = root / f"{spk}.wav"
        subprocess.run(["espeak-ng", "-v", "en-us", "-w", str(wav), text], check=True)
        subprocess.run(["sox", str(wav), "-r", "16000", str(folder / f"{spk}-100-0000.flac")], check=True)
        lines.append(f"{spk:<5}| {sex} | {'test-other' if held_out else 'train-clean-100'} | 1.00 | reader")
    (train / "SPEAKERS.TXT").write_text("\n".join(lines) + "\n")


def test_clips_without_transcripts_are_transcribed_aligned_and_held_out_by_speaker(tmp_path):
    root = tmp_path / "audio_data"
    _fake_resemblyzer(root, [("19", "F", False, "the boat sailed past the big bay"),
                             ("1688", "M", True, "my mother bought a blue balloon")])
    prompts = realspeech.librispeech_prompts(root)
    by = {p.speaker: p for p in prompts}
    assert set(by) == {"libri-19", "libri-1688"}
    assert not by["libri-19"].held_out and by["libri-1688"].held_out, "held out by speaker: test-other's readers"
    assert (by["libri-19"].gender, by["libri-1688"].gender) == ("F", "M")
    doc = realspeech.align(by["libri-1688"], tmp_path / "align")
    assert "failed" not in doc, doc
    # Whisper's words, then the aligner's phones: the bilabials of "my mother bought ... blue balloon".
    assert {"mother", "balloon"} <= set(doc["words"].split()), doc["words"]
    names = [p[0] for p in doc["phones"]]
    assert names.count("b") >= 2 and "m" in names
    assert doc["transcript_source"].startswith("Whisper tiny.en")
    # Cached: the second time needs neither Whisper nor the aligner.
    import json
    assert realspeech.align(by["libri-1688"], tmp_path / "align") == json.loads(json.dumps(doc))


def test_missing_clips_say_how_to_get_them(tmp_path):
    import pytest
    with pytest.raises(FileNotFoundError, match="Resemblyzer"):
        realspeech.librispeech_prompts(tmp_path / "nothing")


def test_anyones_recordings_get_the_table_per_speaker(tmp_path, capsys):
    import subprocess
    from pathlib import Path
    from facestream_train import cli
    rec = tmp_path / "rec"
    for spk, voice, text in (("anna", "en-us", "my mother bought a blue balloon at the market"),
                             ("bob", "en-us+m3", "put the boat by the pool and wave")):
        (rec / spk).mkdir(parents=True)
        subprocess.run(["espeak-ng", "-v", voice, "-w", str(rec / spk / "one.wav"), text], check=True)
        (rec / spk / "one.txt").write_text(text + "\n")
    # bob's second file comes with phone times instead of a transcript.
    doc = realspeech.align(realspeech.Prompt("t", "b", rec / "bob" / "one.wav", "put the boat by the pool and wave", True),
                           tmp_path / "cache")
    subprocess.run(["cp", str(rec / "bob" / "one.wav"), str(rec / "bob" / "two.wav")], check=True)
    (rec / "bob" / "two.phones").write_text("".join(f"{s:.3f} {e:.3f} {p.upper()}\n" for p, s, e in doc["phones"]))
    subprocess.run(["espeak-ng", "-w", str(rec / "unlabelled.wav"), "hello"], check=True)
    model = Path(__file__).resolve().parents[2] / "models" / "default"
    out_json = tmp_path / "a.json"
    assert cli.main(["articulation", str(model), "--audio", str(rec), "--work", str(tmp_path / "work"),
                     "--json", str(out_json)]) == 0
    printed = capsys.readouterr()
    assert "unlabelled.wav skipped" in printed.err + printed.out
    import json
    res = next(iter(json.loads(out_json.read_text()).values()))
    assert res["yours"]["utterances"] == 3
    assert set(res["yours"]["by_speaker"]) == {"anna", "bob"}
    assert res["yours"]["by_speaker"]["bob"]["utterances"] == 2
    assert "| anna (1 utt.) |" in printed.out and "| bob (2 utt.) |" in printed.out
    # The same recordings as a call hears them: pink noise and babble at 10 dB SNR.
    assert res["pink 10 dB"]["utterances"] == 3 and res["babble 10 dB"]["utterances"] == 3
    assert "your recordings + babble 10 dB (3 utt.)" in printed.out
    # The ARKit output through the built-in map, its corrective held on every frame.
    a = res["yours"]["arkit"]
    assert a["mouth_close_over_jaw_frames"] == 0 and 0 <= a["mouth_close_open"] <= 1
    assert {"closure_fraction", "jaw_fraction", "rounding_fraction"} <= set(a)
    assert "The ARKit output" in printed.out and "| anna |" in printed.out
    assert "Lip closure by bilabial phone" in printed.out and "| your recordings, pooled | /b/ (" in printed.out
    # The training corpus's readers cannot be drawn from someone's own folder.
    with pytest.raises(SystemExit, match="--trained-readers draws clips from the training corpus"):
        cli.main(["articulation", str(model), "--audio", str(rec), "--trained-readers", "5",
                  "--work", str(tmp_path / "work")])


def test_noise_is_mixed_at_the_snr_asked():
    rng = np.random.default_rng(1)
    speech = np.concatenate([np.zeros(44100), np.sin(np.arange(44100) * 0.05)]).astype(np.float32)
    other = (rng.standard_normal(88200) * 0.3).astype(np.float32)
    sets = {"speakers": [{"audio": speech, "speaker": "a"}, {"audio": other, "speaker": "b"}]}
    noisy = articulation.noisy_sets(sets, snr_db=10)
    for name in ("pink 10 dB", "babble 10 dB"):
        added = noisy[name][0]["audio"].astype(np.float64) - speech
        # Against the speech's active level (its tone), not its silent half.
        snr = 20 * np.log10(corpus.active_rms(speech) / np.sqrt(np.mean(added**2)))
        assert abs(snr - 10) < 0.5, (name, snr)


def test_voice_perturbation_moves_the_phones_with_the_speed_and_keeps_the_level():
    from facestream_train import corpus
    sr = 44100
    # A burst from 1.0 s to 1.5 s: where it lands after the perturbation is where the
    # scaled phone times must say it is.
    x = np.zeros(3 * sr)
    x[sr: sr + sr // 2] = np.sin(np.arange(sr // 2) * 0.2)
    seen = set()
    for seed in range(40):
        audio, scale, done = corpus.perturb_voice(x, np.random.default_rng(seed), [x[::-1].copy()])
        assert abs(len(audio) / len(x) - scale) < 1e-3, (seed, done)
        envelope = np.abs(audio) > 0.5
        onset = np.argmax(envelope) / sr
        assert abs(onset - 1.0 * scale) < 0.01, (seed, done, onset, scale)
        rms = lambda a: np.sqrt(np.mean(a**2))  # noqa: E731
        assert 0.5 < rms(audio) / rms(x) < 2.5, (seed, done)
        seen.update(d.split()[0] for d in done)
    assert {"speed", "reverb", "babble", "mu-law"} <= seen, seen


def test_call_noise_mixes_a_calls_background_at_the_snr_it_says():
    from facestream_train import corpus
    sr = corpus.features.SAMPLE_RATE
    rng0 = np.random.default_rng(3)
    x = np.sin(np.arange(2 * sr) * 0.07) * 0.2 * (1 + 0.5 * np.sin(np.arange(2 * sr) * 1e-3))
    others = [rng0.standard_normal(3 * sr) * 0.1 for _ in range(4)]
    # Off, the voice augmentation draws exactly what it drew before the option existed.
    for seed in range(10):
        a, _, done_a = corpus.perturb_voice(x, np.random.default_rng(seed), others)
        b, _, done_b = corpus.perturb_voice(x, np.random.default_rng(seed), others, 0.0)
        assert done_a == done_b and np.array_equal(a, b)
    kinds, checked = set(), 0
    for seed in range(60):
        rng = np.random.default_rng(seed)
        audio, scale, done = corpus.perturb_voice(x, rng, others, call_noise=1.0)
        calls = [d for d in done if d.startswith("call ")]
        assert len(calls) == 1, done
        kinds.add(calls[0].split()[1])
        if done == calls:  # nothing but the call's background: its level is the one named
            snr = float(calls[0].split()[-2])
            added = audio - x
            measured = 20 * np.log10(corpus.active_rms(x) / corpus.active_rms(added))
            assert 0 <= snr <= 20 and abs(measured - snr) < 0.75, (done, measured)
            checked += 1
    assert kinds == {"pink", "babble"} and checked >= 2, (kinds, checked)


def test_mu_law_keeps_speech_within_its_quantisation():
    from facestream_train import corpus
    x = np.sin(np.arange(4410) * 0.05) * 0.3
    y = corpus.mu_law(x)
    assert np.max(np.abs(y - x)) < 0.3 * 0.04
    assert not np.allclose(y, x, atol=1e-6)


def test_the_arkit_map_reads_as_the_server_reads_it():
    from facestream_train import retarget
    src = ["A", "B"]
    m = retarget.RigMap("jawOpen = 0.5 * A + 0.5*B # both\nmouthClose = A + B\ncheekPuff = 0.25\n"
                        "mouthFunnel = min(A, jawOpen) - 0.1\nmouthPucker = A * (1 - B)\n"
                        "mouthRollLower = max(B - A, 0.05, 0.5 * B)\nmouthLeft = B - A", src)
    out = m.apply(np.array([[0.8, 0.4]]))
    want = {"jawOpen": 0.6, "mouthClose": 1.0, "cheekPuff": 0.25, "mouthFunnel": 0.5, "mouthPucker": 0.48,
            "mouthRollLower": 0.2, "mouthLeft": 0.0}
    assert {k: round(float(v[0]), 5) for k, v in out.items()} == want
    for text, msg in (("jawOpen = 4.5 * A", "t:1: jawOpen: the number 4.5 is past 4"),
                      ("jawOpen = -0.5 * A", "t:1: jawOpen: '-' cannot start a term"),
                      ("jawOpen = A +", "the formula ends where a term should be"),
                      ("jawOpen = A A", "'A' where the formula should end"),
                      ("jawOpen = min(A, 0.5", "min( is not closed"),
                      ("mouthClose = jawOpen\njawOpen = A", "t:1: mouthClose: 'jawOpen' is not a channel"),
                      ("jawOpen = A\njawOpen = B", "t:2: jawOpen is mapped a second time")):
        with pytest.raises(ValueError, match=re.escape(msg)):
            retarget.RigMap(text, src, "t")


def test_the_teachers_face_through_the_built_in_map_closes_with_the_jaw():
    """The teacher's own faces through the built-in map score 1 in ARKit space; a flat
    face 0; mouthClose stays under jawOpen and near 0 on open vowels."""
    from facestream_train import retarget
    from facestream_train.rig import FACEWAREHOUSE_46
    rng = np.random.default_rng(3)
    phones = [("p", 0.0, 0.12), ("aa", 0.12, 0.4), ("m", 0.4, 0.5), ("uw", 0.5, 0.8), ("b", 0.8, 0.9), ("ae", 0.9, 1.2)]
    audio = np.zeros(int(1.2 * 44100), np.float32)
    frames = 36
    targets = corpus.face_targets(phones, audio, 44100, "neutral", 30, frames, rng)
    builtin = retarget.load(None, FACEWAREHOUSE_46)
    classes = articulation.frame_classes(phones, frames)
    own = articulation.arkit_score(targets[:, 3:], targets[:, 3:], classes, (builtin, builtin))
    assert own["closure_fraction"] == pytest.approx(1.0) and own["rounding_fraction"] == pytest.approx(1.0)
    # Every vowel here borders a p, b or m: the lips part over the vowel's first frames.
    assert own["mouth_close_over_jaw_frames"] == 0 and own["mouth_close_open"] <= 0.1
    assert own["mouth_close_open"] < own["jaw"] / 4
    flat = np.tile(targets[:, 3:].mean(0), (frames, 1))
    zero = articulation.arkit_score(flat, targets[:, 3:], classes, (builtin, builtin))
    assert abs(zero["closure_fraction"]) < 1e-6 and abs(zero["rounding_fraction"]) < 1e-6


def test_a_model_s_own_map_carries_its_weaker_contrasts_onto_the_teacher_s():
    """Gains measured on one set: a face that does half the teacher's articulation on a
    raised floor, through its fitted map, shows the teacher's ARKit face."""
    from facestream_train import retarget
    from facestream_train.rig import FACEWAREHOUSE_46
    rng = np.random.default_rng(5)
    phones = [("p", 0.0, 0.15), ("aa", 0.15, 0.6), ("m", 0.6, 0.75), ("uw", 0.75, 1.2), ("b", 1.2, 1.35),
              ("ae", 1.35, 1.8)]
    frames = 54
    teacher = corpus.face_targets(phones, np.zeros(int(1.8 * 44100), np.float32), 44100, "neutral", 30, frames, rng)[:, 3:]
    weak = 0.5 * teacher + 0.1
    classes = articulation.frame_classes(phones, frames)
    gains = retarget.fit_gains(weak, teacher, classes, FACEWAREHOUSE_46, articulation.CLASSES)
    for name in retarget.FITTED:
        assert gains[name] == pytest.approx((2.0, -0.2), abs=2e-3), name
    text = retarget.with_gains(retarget.BUILTIN.read_text(), gains)
    assert "jawOpen = min(max(2 * JawOpen - 0.2, 0), 1) * (1 - 0.7 * min(max(2 * LipsTogether - 0.2, 0), 1))" in text
    own, builtin = retarget.RigMap(text, FACEWAREHOUSE_46), retarget.load(None, FACEWAREHOUSE_46)
    a = articulation.arkit_score(weak, teacher, classes, (own, builtin))
    assert a["closure_fraction"] == pytest.approx(1.0, abs=0.02) and a["rounding_fraction"] == pytest.approx(1.0, abs=0.02)
    assert a["mouth_close_over_jaw_frames"] == 0
    before = articulation.arkit_score(weak, teacher, classes, (builtin, builtin))
    assert before["rounding_fraction"] == pytest.approx(0.5, abs=0.02)
    # A channel the model does not move keeps the built-in reading.
    flat = weak.copy()
    flat[:, FACEWAREHOUSE_46.index("LipsPucker")] = 0.2
    assert retarget.fit_gains(flat, teacher, classes, FACEWAREHOUSE_46, articulation.CLASSES)["LipsPucker"] == (1.0, 0.0)
