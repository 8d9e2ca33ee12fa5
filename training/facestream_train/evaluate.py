"""Evaluation on held-out actors, in the shape of the paper's Tables II-IV.

- Table II: expression-weight MSE by emotion, per architecture;
- Table III: expression-weight MSE by held-out actor, per architecture;
- Table IV: training error, held-out error and smoothness: jitter, the mean absolute
  frame-to-frame change of the predicted weights (the teacher's own figure beside it),
  and excess jitter, the mean absolute difference between the predicted and the
  teacher's frame-to-frame changes, which counts only motion the teacher does not make
  (a model can have less jitter than the teacher just by moving too little).
Landmark RMSE is not reported: it needs a 3D face basis, and none is built here.
"""

from __future__ import annotations

import numpy as np
import torch

from . import corpus as corpus_mod
from . import features
from .teacher import EMOTIONS
from .train import collate, prepare


def predict(net, items):
    out = []
    with torch.no_grad():
        for it in items:
            cols, idx, _, _ = collate([it])
            rot, expr = net.sequence(cols, idx)
            out.append((rot[0].numpy(), expr[0].numpy()))
    return out


def evaluate(nets: dict, corpus, split: str = "test", look_ahead_samples: int = 0, most: int | None = None,
             cfg: features.FeatureConfig = features.DEFAULT) -> dict:
    """`most`: at most this many utterances, spread evenly over the split (the training
    split is large, and its error is a check on fitting, not a result)."""
    _, records = corpus_mod.load(corpus)
    recs = [r for r in records if r["split"] == split]
    if most is not None and len(recs) > most:
        recs = [recs[i] for i in np.linspace(0, len(recs) - 1, most).astype(int)]
    items = prepare(corpus, recs, look_ahead_samples, cfg)
    result = {}
    teacher_jitter = float(np.mean([np.abs(np.diff(it["targets"][:, 3:], axis=0)).mean() for it in items]))
    for arch, net in nets.items():
        preds = predict(net, items)
        by_emotion: dict[str, list] = {}
        by_actor: dict[int, list] = {}
        mses, rot_mses, jitters, excess = [], [], [], []
        for it, (rot, expr) in zip(items, preds):
            mse = float(np.mean((expr - it["targets"][:, 3:]) ** 2))
            mses.append(mse)
            rot_mses.append(float(np.mean((rot - it["targets"][:, :3]) ** 2)))
            jitters.append(float(np.abs(np.diff(expr, axis=0)).mean()))
            excess.append(float(np.abs(np.diff(expr, axis=0) - np.diff(it["targets"][:, 3:], axis=0)).mean()))
            if it["actor"] >= 0:
                by_emotion.setdefault(it["emotion"], []).append(mse)
                by_actor.setdefault(it["actor"], []).append(mse)
        result[arch] = {
            "expression_mse": float(np.mean(mses)),
            "rotation_mse": float(np.mean(rot_mses)),
            "jitter": float(np.mean(jitters)),
            "excess_jitter": float(np.mean(excess)),
            "by_emotion": {e: float(np.mean(v)) for e, v in sorted(by_emotion.items(), key=lambda kv: EMOTIONS.index(kv[0]))},
            "by_actor": {str(a): float(np.mean(v)) for a, v in sorted(by_actor.items())},
        }
    result["teacher_jitter"] = teacher_jitter
    result["utterances"] = len(items)
    return result


def tables(test: dict, train: dict, stage1: dict | None = None) -> str:
    """Tables II-IV for the final models; with `stage1` (held-out results of the models
    before the smoothness fine-tune), Table IV gets their rows too."""
    archs = [a for a in ("static", "lstm", "gru") if a in test]
    names = {"static": "CNN-static", "lstm": "CNN+LSTM", "gru": "CNN+GRU"}
    lines = ["Table II - expression MSE by emotion (held-out actors)", "",
             "| emotion | " + " | ".join(names[a] for a in archs) + " |", "|---|" + "---|" * len(archs)]
    for e in EMOTIONS:
        if e in test[archs[0]]["by_emotion"]:
            lines.append(f"| {e} | " + " | ".join(f"{test[a]['by_emotion'][e]:.5f}" for a in archs) + " |")
    lines += ["", "Table III - expression MSE by held-out actor", "",
              "| actor | voice | " + " | ".join(names[a] for a in archs) + " |", "|---|---|" + "---|" * len(archs)]
    for actor in test[archs[0]]["by_actor"]:
        voice = corpus_mod.ACTORS[int(actor)][1]
        lines.append(f"| {actor} | {voice} | " + " | ".join(f"{test[a]['by_actor'][actor]:.5f}" for a in archs) + " |")
    lines += ["", "Table IV - training error, held-out error, smoothness", "",
              "| model | train expr MSE | held-out expr MSE | held-out rotation MSE | jitter (mean abs dw/frame) | excess jitter |",
              "|---|---|---|---|---|---|"]
    for a in archs:
        label = f"{names[a]}, fine-tuned" if stage1 and a in stage1 else names[a]
        lines.append(f"| {label} | {train[a]['expression_mse']:.5f} | {test[a]['expression_mse']:.5f} | "
                     f"{test[a]['rotation_mse']:.6f} | {test[a]['jitter']:.5f} | {test[a]['excess_jitter']:.5f} |")
    if stage1:
        for a in archs:
            if a in stage1:
                lines.append(f"| {names[a]}, stage 1 only | | {stage1[a]['expression_mse']:.5f} | "
                             f"{stage1[a]['rotation_mse']:.6f} | {stage1[a]['jitter']:.5f} | {stage1[a]['excess_jitter']:.5f} |")
    lines.append(f"| teacher (targets) | | | | {test['teacher_jitter']:.5f} | 0 |")
    if "gru" in test and "static" in test:
        g, st = test["gru"], test["static"]
        ratio = g["jitter"] / max(st["jitter"], 1e-12)
        met = g["expression_mse"] < st["expression_mse"] and ratio <= 1 / 3
        lines += ["", f"CNN+GRU against CNN-static, held out: expression MSE {g['expression_mse']:.5f} against "
                      f"{st['expression_mse']:.5f}, jitter {ratio:.2f} of CNN-static's (the bar: lower MSE and at most "
                      f"a third of the jitter): {'met' if met else 'not met'}"]
    return "\n".join(lines)
