"""Articulation: what the face does at each sound, on held-out synthetic and real speech.

An average error over 46 channels is won by a face that barely moves: most channels are
near zero most of the time. This evaluation looks where a person looks. Every frame is
labelled with the phone heard at its timestamp (the phone whose interval holds t / fps),
grouped by the teacher's viseme, and three contrasts are measured on the model and on
the teacher over the same frames:

- lip closure: LipsTogether on p/b/m minus on open vowels (the teacher's `aa` viseme:
  aa ae ah ay aw);
- jaw: JawOpen on open vowels minus on p/b/m;
- rounding: LipsPucker + LipsFunnel on o/u/w (visemes O and U) minus on open vowels.

Each is reported as a fraction of the teacher's contrast (1 = as much as the teacher, 0 =
a flat face). Beside them: the mouth channels' MSE against the teacher, JawOpen in
silence and noise (clips with no speech, where the mouth must be closed), and jitter
(mean absolute frame-to-frame change of the 46 weights) with the teacher's own.

Models are scored the way a session runs them: causal, from a zero state, frame by
frame, with the window shifted by the model's look-ahead. A model is given either as a
torch `FaceNet` (during training) or as an exported model folder (run with onnxruntime,
the graphs the server serves).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np

from . import corpus as corpus_mod
from . import features
from .rig import INDEX
from .teacher import viseme_of

FPS = corpus_mod.FPS
JAW, CLOSE, PUCKER, FUNNEL = INDEX["JawOpen"], INDEX["LipsTogether"], INDEX["LipsPucker"], INDEX["LipsFunnel"]
# The channels the visemes drive: the mouth, as the teacher moves it.
MOUTH = [INDEX[c] for c in (
    "JawOpen", "LipsTogether", "LipsUpperUp_L", "LipsUpperUp_R", "LipsLowerDown_L", "LipsLowerDown_R",
    "LipsLowerClose", "LipsStretch_L", "LipsStretch_R", "MouthPress_L", "MouthPress_R", "LipsPucker", "LipsFunnel")]
CLASSES = {"bilabial": ("PP",), "open": ("aa",), "rounded": ("O", "U")}

# A predictor: audio at 44.1 kHz and a frame count -> expression weights [frames, 46].
Predictor = Callable[[np.ndarray, int], np.ndarray]


def frame_classes(phones: list[tuple[str, float, float]], frames: int) -> np.ndarray:
    """The viseme heard at each frame's timestamp ("sil" outside every phone)."""
    names, places = frame_phones(phones, frames)
    return np.array([viseme_of(n) if k >= 0 else "sil" for n, k in zip(names, places)], dtype=object)


def frame_phones(phones: list[tuple[str, float, float]], frames: int) -> tuple[np.ndarray, np.ndarray]:
    """The phone heard at each frame's timestamp ("sil" outside every phone) and the
    frame's place within it (0 for the phone's first frame, -1 outside every phone)."""
    t = np.arange(frames) / FPS
    name, place = np.full(frames, "sil", dtype=object), np.full(frames, -1)
    for phone, start, end in phones:
        idx = np.nonzero((t >= start) & (t < end))[0]
        name[idx], place[idx] = phone, np.arange(len(idx))
    return name, place


# The bilabials one by one, and the places within a phone that `closure_by_phone` keeps
# apart: a causal model can know an /m/ from its first frame (the murmur is heard while
# the lips are shut) but a /p/ or /b/ only at its release.
BILABIALS = ("m", "p", "b")
PLACES = (("1", 0, 1), ("2", 1, 2), ("3", 2, 3), ("4+", 3, 10 ** 6))


def closure_by_phone(pred: np.ndarray, teacher: np.ndarray, classes: np.ndarray, names: np.ndarray,
                     places: np.ndarray) -> dict[str, dict]:
    """Lip closure (LipsTogether above its mean on open vowels) on each bilabial's frames
    as a fraction of the teacher's, for the phone's first, second, third and later frames
    and for all of them: whether a face misses a closure at its start (it needs the
    release to know it) or throughout (it does not recognise the sound)."""
    open_ = classes == "aa"
    if not open_.any():
        return {}
    base_p, base_t = pred[open_, CLOSE].mean(), teacher[open_, CLOSE].mean()

    def fraction(sel):
        return float((pred[sel, CLOSE].mean() - base_p) / (teacher[sel, CLOSE].mean() - base_t)) if sel.any() else float("nan")
    out = {}
    for phone in BILABIALS:
        on = names == phone
        if not on.any():
            continue
        row = {label: fraction(on & (places >= lo) & (places < hi)) for label, lo, hi in PLACES}
        row["all"], row["frames"] = fraction(on), int(on.sum())
        out[phone] = row
    return out


def contrasts(weights: np.ndarray, classes: np.ndarray) -> dict[str, float]:
    def mean(ch, group):
        sel = np.isin(classes, CLASSES[group])
        w = weights[:, ch].sum(axis=1) if isinstance(ch, list) else weights[:, ch]
        return float(w[sel].mean()) if sel.any() else float("nan")
    return {
        "closure": mean(CLOSE, "bilabial") - mean(CLOSE, "open"),
        "jaw": mean(JAW, "open") - mean(JAW, "bilabial"),
        "rounding": mean([PUCKER, FUNNEL], "rounded") - mean([PUCKER, FUNNEL], "open"),
    }


def arkit_contrasts(face: dict[str, np.ndarray], classes: np.ndarray) -> dict[str, float]:
    """What an ARKit head shows, from a map's output ({name: [T]}): the lip gap (jawOpen
    less mouthClose, which closes the lips over the open jaw) on open vowels minus on
    p/b/m; the jaw (jawOpen) the same way; rounding (mouthPucker + mouthFunnel) on o/u/w
    minus on open vowels; and mouthClose on open vowels, where the lips are apart."""
    zero = np.zeros(len(classes), np.float32)
    get = lambda n: face.get(n, zero)  # noqa: E731

    def mean(w, group):
        sel = np.isin(classes, CLASSES[group])
        return float(w[sel].mean()) if sel.any() else float("nan")
    gap = get("jawOpen") - get("mouthClose")
    rounding = get("mouthPucker") + get("mouthFunnel")
    return {
        "closure": mean(gap, "open") - mean(gap, "bilabial"),
        "jaw": mean(get("jawOpen"), "open") - mean(get("jawOpen"), "bilabial"),
        "rounding": mean(rounding, "rounded") - mean(rounding, "open"),
        "mouth_close_open": mean(get("mouthClose"), "open"),
        "mouth_close_bilabial": mean(get("mouthClose"), "bilabial"),
    }


ARKIT_MOUTH = ("jawOpen", "mouthClose", "mouthFunnel", "mouthPucker", "mouthPressLeft", "mouthPressRight",
               "mouthRollLower", "mouthRollUpper", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
               "mouthUpperUpRight", "mouthStretchLeft", "mouthStretchRight")


def _arkit_jitter(face: dict[str, np.ndarray], starts: np.ndarray) -> float:
    """Mean absolute frame-to-frame change of the ARKit mouth channels, within utterances
    (`starts`: True on each utterance's first frame)."""
    m = np.stack([face[n] for n in ARKIT_MOUTH if n in face], axis=1)
    d = np.abs(np.diff(m, axis=0))[~starts[1:]]
    return float(d.mean()) if len(d) else float("nan")


def arkit_score(pred: np.ndarray, teacher: np.ndarray, classes: np.ndarray, maps, starts=None) -> dict:
    """The ARKit-space contrasts of a model (through its own map, `maps[0]`) as fractions
    of the teacher's (through the reference map, `maps[1]`), where mouthClose sits, and
    the mouth's jitter against the teacher's (`starts` marks each utterance's first frame)."""
    face, teach = maps[0].apply(pred), maps[1].apply(teacher)
    mine, ref = arkit_contrasts(face, classes), arkit_contrasts(teach, classes)
    out = {f"{k}_fraction": mine[k] / ref[k] for k in ("closure", "jaw", "rounding")}
    out.update({k: mine[k] for k in mine})
    out.update({f"teacher_{k}": ref[k] for k in ref})
    out["mouth_close_over_jaw_frames"] = int((face["mouthClose"] > face["jawOpen"] + 1e-6).sum())
    if starts is None:
        starts = np.zeros(len(pred), bool)
        starts[:1] = True
    out["jitter_ratio"] = _arkit_jitter(face, starts) / _arkit_jitter(teach, starts)
    return out


def fit_arkit_map(predict: Predictor, items: list[dict], channels: list[str], model_name: str,
                  set_name: str) -> tuple[str, dict]:
    """A model's own ARKit map: the built-in map with each articulator (retarget.FITTED)
    read through the gain and offset that give the model's contrast on `items` the
    teacher's. `items` must not be the set the map is then judged on."""
    from . import retarget
    preds, teach, classes = [], [], []
    for it in items:
        n = len(it["targets"])
        preds.append(predict(it["audio"], n))
        teach.append(it["targets"][:, 3:])
        classes.append(frame_classes(it["phones"], n))
    p, t, c = np.concatenate(preds), np.concatenate(teach), np.concatenate(classes)
    gains = retarget.fit_gains(p, t, c, channels, CLASSES)
    said = ", ".join(f"{k} {a:g} x {'-' if b < 0 else '+'} {abs(b):g}" for k, (a, b) in gains.items())
    header = (f"# {model_name}'s own ARKit map, written by `python3 -m facestream_train articulation --write-map`:\n"
              f"# the built-in map (server/rigs/arkit52.map) with each articulator read through the gain and\n"
              f"# offset that carry this model's mean on the frames where it is low and where it is high onto\n"
              f"# the teacher's, measured on {set_name} ({len(items)} utterances, {len(p)} frames):\n"
              f"# {said}.\n#\n")
    text = retarget.BUILTIN.read_text()
    return header + retarget.with_gains(text, gains), gains


def score(predict: Predictor, items: list[dict], arkit=None) -> dict:
    """`items`: {"audio", "targets" [T,49], "phones"} each; the contrasts pooled over all
    frames of all items. `arkit`: (the model's map, the reference map) to score the ARKit
    output too (`arkit_score`)."""
    preds, teach, classes, names, places, jit, tjit = [], [], [], [], [], [], []
    for it in items:
        n = len(it["targets"])
        w = predict(it["audio"], n)
        preds.append(w)
        teach.append(it["targets"][:, 3:])
        classes.append(frame_classes(it["phones"], n))
        name, place = frame_phones(it["phones"], n)
        names.append(name)
        places.append(place)
        if n > 1:
            jit.append(np.abs(np.diff(w, axis=0)).mean())
            tjit.append(np.abs(np.diff(it["targets"][:, 3:], axis=0)).mean())
    p, t, c = np.concatenate(preds), np.concatenate(teach), np.concatenate(classes)
    starts = np.concatenate([np.arange(len(w)) == 0 for w in preds])
    mine, ref = contrasts(p, c), contrasts(t, c)
    who = np.concatenate([[it.get("speaker", "")] * len(w) for it, w in zip(items, preds)])
    speakers = sorted(set(who))
    by_speaker = {}
    if len(speakers) > 1:
        for spk in speakers:
            sel = who == spk
            m, r = contrasts(p[sel], c[sel]), contrasts(t[sel], c[sel])
            by_speaker[spk] = {f"{k}_fraction": m[k] / r[k] for k in m}
            by_speaker[spk]["utterances"] = sum(1 for it in items if it.get("speaker", "") == spk)
            if arkit is not None:
                by_speaker[spk]["arkit"] = arkit_score(p[sel], t[sel], c[sel], arkit, starts[sel])
    out = {f"{k}_fraction": mine[k] / ref[k] for k in mine}
    out.update({k: mine[k] for k in mine})
    out.update({f"teacher_{k}": ref[k] for k in ref})
    out["mouth_mse"] = float(np.mean((p[:, MOUTH] - t[:, MOUTH]) ** 2))
    out["jitter"] = float(np.mean(jit))
    out["teacher_jitter"] = float(np.mean(tjit))
    out["jitter_ratio"] = out["jitter"] / out["teacher_jitter"]
    out["frames"] = int(len(p))
    out["utterances"] = len(items)
    out["frames_by_class"] = {k: int(np.isin(c, v).sum()) for k, v in CLASSES.items()}
    out["closure_by_phone"] = closure_by_phone(p, t, c, np.concatenate(names), np.concatenate(places))
    if by_speaker:
        out["by_speaker"] = by_speaker
    if arkit is not None:
        out["arkit"] = arkit_score(p, t, c, arkit, starts)
    return out


def quiet_clips(seed: int = 7) -> list[np.ndarray]:
    """Silence and noise with no speech (44.1 kHz, 2 s each): digital silence, white noise
    at -60, -45 and -30 dBFS, pink-ish noise at -40 dBFS, and a 50 Hz hum at -35 dBFS."""
    rng = np.random.default_rng(seed)
    n = 2 * features.SAMPLE_RATE
    pink = np.convolve(rng.standard_normal(n), np.exp(-np.arange(32) / 6.0), mode="same")
    pink /= pink.std()
    hum = np.sin(2 * np.pi * 50 * np.arange(n) / features.SAMPLE_RATE) * np.sqrt(2)
    return [np.zeros(n), rng.standard_normal(n) * 10 ** (-60 / 20), rng.standard_normal(n) * 10 ** (-45 / 20),
            rng.standard_normal(n) * 10 ** (-30 / 20), pink * 10 ** (-40 / 20), hum * 10 ** (-35 / 20)]


def quiet_jaw(predict: Predictor) -> float:
    """The highest mean JawOpen over the quiet clips (the mouth must stay closed in each)."""
    worst = 0.0
    for x in quiet_clips():
        n = features.frame_count(len(x), features.SAMPLE_RATE, FPS)
        worst = max(worst, float(predict(x.astype(np.float32), n)[:, JAW].mean()))
    return worst


def noisy_sets(sets: dict[str, list[dict]], snr_db: float = 10.0, seed: int = 11) -> dict[str, list[dict]]:
    """The held-out real speakers as a call hears them: each utterance mixed with pink
    noise, and with babble (three other held-out speakers' utterances at once), at
    `snr_db` against the speech's active level. Targets and phones stay the clean ones."""
    items = sets.get("speakers") or sets.get("yours") or []
    if len(items) < 2:
        return {}
    rng = np.random.default_rng(seed)
    pink, babble = [], []
    for k, it in enumerate(items):
        x = it["audio"].astype(np.float64)
        gain = corpus_mod.active_rms(x) * 10 ** (-snr_db / 20)
        pink.append({**it, "audio": (x + gain * corpus_mod.pink_noise(len(x), rng)).astype(np.float32)})
        others = [o for o in items if o.get("speaker") != it.get("speaker")] or [o for j, o in enumerate(items) if j != k]
        mix = np.zeros(len(x))
        for o in rng.choice(len(others), size=min(3, len(others)), replace=False):
            y = others[o]["audio"].astype(np.float64)
            y = np.resize(y, len(x)) / (corpus_mod.active_rms(y) + 1e-12)
            mix += y
        mix /= corpus_mod.active_rms(mix) + 1e-12
        babble.append({**it, "audio": (x + gain * mix).astype(np.float32)})
    return {f"pink {snr_db:g} dB": pink, f"babble {snr_db:g} dB": babble}


def evaluate(predict: Predictor, sets: dict[str, list[dict]], arkit=None) -> dict:
    result = {name: score(predict, items, arkit) for name, items in sets.items() if items}
    result["quiet_jaw_open"] = quiet_jaw(predict)
    return result


def corpus_sets(corpus: Path, max_items: int | None = None, trained: int = 0) -> dict[str, list[dict]]:
    """The held-out sets of a corpus: `synthetic` (held-out actors, speech only), `real`
    (Allison vm-* and ARCTIC slt: voices whose other prompts, or whose synthetic clone, are
    in training) and `speakers` (real speakers never in training, scored pooled and one by
    one). With `trained`, also `trained`: that many clips (a fixed draw) of the real
    readers the models trained on, the very clips: how well a model fits those voices,
    to tell a face that does not carry to new voices from one that never fitted real
    readers at all."""
    _, records = corpus_mod.load(corpus)
    sets = {"synthetic": [], "real": [], "speakers": []}
    chosen = set()
    if trained:
        fitted = [r for r in records if r["split"] == "train" and r["actor"] >= 1000]
        if not fitted:
            raise ValueError(f"{corpus}: no real readers in training to score (build the corpus with the LibriSpeech clips)")
        sets["trained"] = []
        pick = np.random.default_rng(0).choice(len(fitted), min(trained, len(fitted)), replace=False)
        chosen = {fitted[i]["id"] for i in pick}
    for r in records:
        if r["split"] == "real_test":
            name = "speakers" if r["actor"] >= 1000 else "real"
        elif r["id"] in chosen:
            name = "trained"
        else:
            name = "synthetic" if r["split"] == "test" and r["actor"] >= 0 else None
        if name is None:
            continue
        phones = corpus_mod.load_phones(corpus, r["id"])
        if phones is None:
            raise ValueError(f"{corpus}: utterance {r['id']} has no phones; regenerate the corpus (pipeline --regenerate)")
        audio, targets = corpus_mod.load_utterance(corpus, r["id"])
        # The readers in training are scored pooled only: each has a clip or two here.
        sets[name].append({"id": r["id"], "audio": audio, "targets": targets, "phones": phones,
                           "speaker": "" if name == "trained" else r["voice"]})
    if max_items:
        sets = {k: v[:max_items] for k, v in sets.items()}
    return sets


def audio_sets(folder: Path, cache: Path, progress=print) -> dict[str, list[dict]]:
    """Anyone's recordings as a held-out set: every WAV (or FLAC) under `folder` with its
    phone times in `NAME.phones` (lines `start end phone`, seconds and ARPAbet) or its
    transcript in `NAME.txt` (aligned here with pocketsphinx, cached under `cache`). A
    subfolder is a speaker (its files pooled into one row); a file at the top is its own.
    Files with neither, or whose alignment fails, are skipped and said."""
    from . import realspeech
    rng = np.random.default_rng(0)
    items = []
    files = sorted(f for f in folder.rglob("*") if f.suffix.lower() in (".wav", ".flac"))
    if not files:
        raise FileNotFoundError(f"{folder}: no .wav or .flac files")
    for f in files:
        rel = f.relative_to(folder)
        speaker = rel.parts[0] if len(rel.parts) > 1 else f.stem
        x, rate = realspeech.read_audio(f)
        seconds = len(x) / rate
        phones_file, text_file = f.with_suffix(".phones"), f.with_suffix(".txt")
        try:
            if phones_file.exists():
                phones = []
                for k, line in enumerate(phones_file.read_text().splitlines(), 1):
                    parts = line.split()
                    if not parts or parts[0].startswith("#"):
                        continue
                    if len(parts) != 3:
                        raise ValueError(f"{phones_file.name} line {k}: want `start end phone`, got {line!r}")
                    phones.append((realspeech._phone_name(parts[2]), float(parts[0]), float(parts[1])))
                phones = realspeech._checked(phones, seconds)
            elif text_file.exists():
                prompt = realspeech.Prompt("yours", str(rel.with_suffix("")).replace("/", "_"), f,
                                           text_file.read_text().strip(), True, speaker)
                doc = realspeech.align(prompt, cache)
                if "failed" in doc:
                    raise ValueError(doc["failed"])
                phones = [tuple(p) for p in doc["phones"]]
            else:
                raise ValueError(f"neither {phones_file.name} nor {text_file.name}")
        except ValueError as e:
            progress(f"articulation: {rel} skipped: {e}")
            continue
        audio = corpus_mod.to_44k(x, rate).astype(np.float32)
        frames = features.frame_count(len(audio), features.SAMPLE_RATE, FPS)
        targets = corpus_mod.face_targets(phones, audio, features.SAMPLE_RATE, "neutral", FPS, frames, rng)
        items.append({"id": str(rel), "audio": audio, "targets": targets, "phones": phones, "speaker": speaker})
    progress(f"articulation: {len(items)} of {len(files)} recordings from {folder}")
    if not items:
        raise ValueError(f"{folder}: no recording could be scored")
    return {"yours": items}


def torch_predictor(net, look_ahead_samples: int = 0, cfg: features.FeatureConfig = features.DEFAULT) -> Predictor:
    import torch

    def predict(audio: np.ndarray, frames: int) -> np.ndarray:
        cols, index = features.utterance_columns(audio, FPS, frames, cfg, look_ahead_samples=look_ahead_samples)
        with torch.no_grad():
            c = torch.from_numpy(np.ascontiguousarray(cols.T[None, None]))
            _, expr = net.sequence(c, torch.from_numpy(index[None]))
        return expr[0].numpy()
    return predict


def saturated_fraction(net, items: list[dict], look_ahead_samples: int = 0,
                       cfg: features.FeatureConfig = features.DEFAULT) -> float:
    """Share of Dense1's units whose pre-activation is beyond |x| = 2 (tanh 0.96) over
    `items`: where it is high, the gradient to the convolutions has vanished."""
    import torch
    net.frame.preactivations = []
    try:
        predict = torch_predictor(net, look_ahead_samples, cfg)
        fractions = []
        for it in items:
            net.frame.preactivations.clear()
            predict(it["audio"], len(it["targets"]))
            fractions.append(float((net.frame.preactivations[0].abs() > 2).float().mean()))
    finally:
        net.frame.preactivations = None
    return float(np.mean(fractions))


def onnx_predictor(folder: Path) -> tuple[Predictor, dict]:
    """Runs an exported model folder as the server does: column.onnx once per column,
    frame.onnx frame by frame from a zero state (or window.onnx for window-only models)."""
    import onnxruntime as ort

    manifest = json.loads((folder / "manifest.json").read_text())
    look = int(manifest.get("look_ahead_samples", 0))
    cfg = features.FeatureConfig.from_manifest(manifest["features"])
    graphs = manifest["graphs"]
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = {k: ort.InferenceSession(str(folder / g["file"]), opts, providers=["CPUExecutionProvider"])
            for k, g in graphs.items() if g}
    state_size = manifest["state_size"]

    def predict(audio: np.ndarray, frames: int) -> np.ndarray:
        cols, index = features.utterance_columns(audio, FPS, frames, cfg, look_ahead_samples=look)
        out = np.zeros((frames, len(manifest["outputs"]["expression"]["channels"])), np.float32)
        state = np.zeros((1, state_size), np.float32)
        if "column" in sess:
            g = graphs["column"]
            feats = sess["column"].run([g["outputs"][0]], {g["inputs"][0]: np.ascontiguousarray(cols.T[None, None])})[0]
            graph, window = "frame", lambda t: feats[:, :, :, index[t]]
        else:
            graph, window = "window", lambda t: cols[index[t]].T[None, None]
        g = graphs[graph]
        for t in range(frames):
            feed = {g["inputs"][0]: np.ascontiguousarray(window(t))}
            if state_size:
                feed[g["inputs"][1]] = state
            res = sess[graph].run(g["outputs"], feed)
            out[t] = res[1][0]
            if state_size:
                state = res[2]
        return out
    return predict, manifest


def engine_predictor(binary: Path, folder: Path, extra: list[str] | None = None) -> tuple[Predictor, dict]:
    """Runs an exported model folder through the server's own engine: `binary animate`
    (facestream-server) on each clip, so the frames are the ones the server serves, on
    its kernel path and precision; `extra` are more of animate's flags (e.g. `--bf16
    NAME`). Each clip goes in as a float WAV at the model's rate, so nothing is lost."""
    import subprocess
    import tempfile

    import soundfile

    manifest = json.loads((folder / "manifest.json").read_text())
    channels = len(manifest["outputs"]["expression"]["channels"])

    def predict(audio: np.ndarray, frames: int) -> np.ndarray:
        with tempfile.TemporaryDirectory(prefix="facestream-engine-") as d:
            wav, out = Path(d) / "clip.wav", Path(d) / "frames.json"
            soundfile.write(wav, np.asarray(audio, np.float32), features.SAMPLE_RATE, subtype="FLOAT")
            cmd = [str(binary), "animate", str(wav), "-o", str(out), "--models", str(folder),
                   "--model", manifest["name"], "--workers", "1", *(extra or [])]
            run = subprocess.run(cmd, capture_output=True, text=True)
            if run.returncode != 0:
                raise RuntimeError(f"{' '.join(cmd)} failed: {run.stderr.strip()}")
            got = [f["weights"] for f in json.loads(out.read_text())["frames"]]
        res = np.zeros((frames, channels), np.float32)
        n = min(frames, len(got))
        if n:
            res[:n] = np.asarray(got[:n], np.float32)
            # A clip may end inside a frame the engine does not make: hold its last one.
            res[n:] = res[n - 1]
        return res
    return predict, manifest


def fraction_drift(reference: dict, other: dict) -> tuple[float, str, int]:
    """The largest change of any articulation fraction (closure, jaw, rounding, per set,
    per speaker, ARKit's too) from `reference` to `other` (two `evaluate` results), as a
    share of the reference's value, or of 0.1 for a contrast nearer zero than that (where
    a share of a tiny value says nothing): the worst share, where it was, and how many
    fractions were compared."""
    worst, where, count = 0.0, "", 0

    def walk(a, b, path):
        nonlocal worst, where, count
        if isinstance(a, dict):
            for k in a:
                if k in b:
                    walk(a[k], b[k], path + [k])
        elif isinstance(a, (int, float)) and path[-1].endswith("_fraction"):
            count += 1
            share = abs(b - a) / max(abs(a), 0.1)
            if share > worst:
                worst, where = share, "/".join(path)
    walk(reference, other, [])
    return worst, where, count


def test_vector_drift(predict: Predictor, folder: Path) -> float:
    """The largest difference between `predict`'s expression weights and the folder's
    test vectors (onnxruntime's f32 frames of its test signals)."""
    v = json.loads((folder / "test_vectors.json").read_text())
    worst = 0.0
    for s in v["signals"]:
        audio = np.asarray(s["samples_s16"], np.float32) / 32768.0
        got = predict(audio, int(s["frames"]))
        want = np.asarray([e["expression"] for e in s["expected"]], np.float32)
        worst = max(worst, float(np.abs(got[: len(want)] - want).max()))
    return worst


def delayed_teacher(items: list[dict], lags=(1, 2, 3, 4)) -> dict[int, dict[str, float]]:
    """The contrasts of the teacher's own face shown `lag` frames late: what a face that
    is right but needs `lag` frames of audio to know it would score. Bilabials last 2-3
    frames, so a causal model that needs two frames of a closure to recognise it loses
    about half of the closure contrast however well it knows the face."""
    out = {}
    for lag in lags:
        ps, ts, cs = [], [], []
        for it in items:
            t = it["targets"][:, 3:]
            n = len(t)
            ps.append(np.concatenate([np.repeat(t[:1], lag, 0), t[: n - lag]]) if n > lag else np.repeat(t[:1], n, 0))
            ts.append(t)
            cs.append(frame_classes(it["phones"], n))
        c = np.concatenate(cs)
        mine, ref = contrasts(np.concatenate(ps), c), contrasts(np.concatenate(ts), c)
        out[lag] = {k: mine[k] / ref[k] for k in mine}
    return out


# How the tables name each scored set.
SET_LABELS = {"synthetic": "synthetic", "real": "Allison vm-* + ARCTIC slt", "speakers": "held-out speakers, pooled",
              "trained": "real readers in training, pooled", "yours": "your recordings, pooled"}


def table(results: dict[str, dict]) -> str:
    """Markdown: one row per model and set."""
    lines = ["| model | set | closure | jaw | rounding | mouth MSE | jitter ÷ teacher's | quiet JawOpen (worst clip) |",
             "|---|---|---|---|---|---|---|---|"]
    label = dict(SET_LABELS)
    for model, res in results.items():
        for extra in res:
            if extra.startswith(("pink ", "babble ")):
                label[extra] = f"{'held-out speakers' if 'speakers' in res else 'your recordings'} + {extra}"
        for name in label:
            if name not in res:
                continue
            r = res[name]
            lines.append(f"| {model} | {label[name]} ({r['utterances']} utt.) | {r['closure_fraction']:.2f} | {r['jaw_fraction']:.2f} | "
                         f"{r['rounding_fraction']:.2f} | {r['mouth_mse']:.4f} | {r['jitter_ratio']:.2f} | {res['quiet_jaw_open']:.3f} |")
            if name in ("speakers", "yours"):
                for spk, v in r.get("by_speaker", {}).items():
                    lines.append(f"| {model} | {spk} ({v['utterances']} utt.) | {v['closure_fraction']:.2f} | {v['jaw_fraction']:.2f} | "
                                 f"{v['rounding_fraction']:.2f} | | | |")
    return "\n".join(lines)


def closure_table(results: dict[str, dict]) -> str:
    """Markdown: `closure_by_phone` of each model on the clean real sets."""
    lines = ["| model | set | phone (frames) | 1st frame | 2nd | 3rd | later | all |", "|---|---|---|---|---|---|---|---|"]
    for model, res in results.items():
        for name in ("real", "speakers", "trained", "yours"):
            for phone, row in res.get(name, {}).get("closure_by_phone", {}).items():
                cells = " | ".join("" if np.isnan(row[label]) else f"{row[label]:.2f}" for label, _, _ in PLACES)
                lines.append(f"| {model} | {SET_LABELS[name]} | /{phone}/ ({row['frames']}) | {cells} | {row['all']:.2f} |")
    return "\n".join(lines)


def arkit_table(results: dict[str, dict]) -> str:
    """Markdown: the ARKit output of each model and set (`arkit_score`), where scored."""
    lines = ["| model | set | lip closure (gap) | jaw | rounding | mouth jitter ÷ teacher's | mouthClose on open vowels | mouthClose on p/b/m | frames mouthClose > jawOpen |",
             "|---|---|---|---|---|---|---|---|---|"]
    label = SET_LABELS
    for model, res in results.items():
        for name in label:
            a = res.get(name, {}).get("arkit")
            if a is None:
                continue
            lines.append(f"| {model} | {label[name]} | {a['closure_fraction']:.2f} | {a['jaw_fraction']:.2f} | "
                         f"{a['rounding_fraction']:.2f} | {a['jitter_ratio']:.2f} | {a['mouth_close_open']:.3f} | "
                         f"{a['mouth_close_bilabial']:.3f} | {a['mouth_close_over_jaw_frames']} |")
            if name in ("speakers", "yours"):
                for spk, v in res[name].get("by_speaker", {}).items():
                    b = v.get("arkit")
                    if b is not None:
                        lines.append(f"| {model} | {spk} | {b['closure_fraction']:.2f} | {b['jaw_fraction']:.2f} | "
                                     f"{b['rounding_fraction']:.2f} | {b['jitter_ratio']:.2f} | {b['mouth_close_open']:.3f} | | |")
    return "\n".join(lines)
