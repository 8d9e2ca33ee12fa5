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
    t = np.arange(frames) / FPS
    out = np.full(frames, "sil", dtype=object)
    for name, start, end in phones:
        out[(t >= start) & (t < end)] = viseme_of(name)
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


def score(predict: Predictor, items: list[dict]) -> dict:
    """`items`: {"audio", "targets" [T,49], "phones"} each; the contrasts pooled over all
    frames of all items."""
    preds, teach, classes, jit, tjit = [], [], [], [], []
    for it in items:
        n = len(it["targets"])
        w = predict(it["audio"], n)
        preds.append(w)
        teach.append(it["targets"][:, 3:])
        classes.append(frame_classes(it["phones"], n))
        if n > 1:
            jit.append(np.abs(np.diff(w, axis=0)).mean())
            tjit.append(np.abs(np.diff(it["targets"][:, 3:], axis=0)).mean())
    p, t, c = np.concatenate(preds), np.concatenate(teach), np.concatenate(classes)
    mine, ref = contrasts(p, c), contrasts(t, c)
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


def evaluate(predict: Predictor, sets: dict[str, list[dict]]) -> dict:
    result = {name: score(predict, items) for name, items in sets.items() if items}
    result["quiet_jaw_open"] = quiet_jaw(predict)
    return result


def corpus_sets(corpus: Path, max_items: int | None = None) -> dict[str, list[dict]]:
    """The held-out sets of a corpus: `synthetic` (held-out actors, speech only) and
    `real` (the real_test split: Allison vm-* and ARCTIC)."""
    _, records = corpus_mod.load(corpus)
    sets = {"synthetic": [], "real": []}
    for r in records:
        name = "synthetic" if r["split"] == "test" and r["actor"] >= 0 else "real" if r["split"] == "real_test" else None
        if name is None:
            continue
        phones = corpus_mod.load_phones(corpus, r["id"])
        if phones is None:
            raise ValueError(f"{corpus}: utterance {r['id']} has no phones; regenerate the corpus (pipeline --regenerate)")
        audio, targets = corpus_mod.load_utterance(corpus, r["id"])
        sets[name].append({"id": r["id"], "audio": audio, "targets": targets, "phones": phones})
    if max_items:
        sets = {k: v[:max_items] for k, v in sets.items()}
    return sets


def torch_predictor(net, look_ahead_samples: int = 0) -> Predictor:
    import torch

    def predict(audio: np.ndarray, frames: int) -> np.ndarray:
        cols, index = features.utterance_columns(audio, FPS, frames, look_ahead_samples=look_ahead_samples)
        with torch.no_grad():
            c = torch.from_numpy(np.ascontiguousarray(cols.T[None, None]))
            _, expr = net.sequence(c, torch.from_numpy(index[None]))
        return expr[0].numpy()
    return predict


def saturated_fraction(net, items: list[dict], look_ahead_samples: int = 0) -> float:
    """Share of Dense1's units whose pre-activation is beyond |x| = 2 (tanh 0.96) over
    `items`: where it is high, the gradient to the convolutions has vanished."""
    import torch
    net.frame.preactivations = []
    try:
        predict = torch_predictor(net, look_ahead_samples)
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
    graphs = manifest["graphs"]
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = {k: ort.InferenceSession(str(folder / g["file"]), opts, providers=["CPUExecutionProvider"])
            for k, g in graphs.items() if g}
    state_size = manifest["state_size"]

    def predict(audio: np.ndarray, frames: int) -> np.ndarray:
        cols, index = features.utterance_columns(audio, FPS, frames, look_ahead_samples=look)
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


def table(results: dict[str, dict]) -> str:
    """Markdown: one row per model and set."""
    lines = ["| model | set | closure | jaw | rounding | mouth MSE | jitter ÷ teacher's | quiet JawOpen (worst clip) |",
             "|---|---|---|---|---|---|---|---|"]
    for model, res in results.items():
        for name in ("synthetic", "real"):
            if name not in res:
                continue
            r = res[name]
            lines.append(f"| {model} | {name} ({r['utterances']} utt.) | {r['closure_fraction']:.2f} | {r['jaw_fraction']:.2f} | "
                         f"{r['rounding_fraction']:.2f} | {r['mouth_mse']:.4f} | {r['jitter_ratio']:.2f} | {res['quiet_jaw_open']:.3f} |")
    return "\n".join(lines)
