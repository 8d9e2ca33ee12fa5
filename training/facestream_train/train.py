"""Training with the column trick and truncated back-propagation through time.

Each batch holds whole utterances. Conv1-5 run once over all of an utterance's columns
and the 32-column windows of its frames are gathered from their output (model.FaceNet.
sequence), which is how serving computes them too. Recurrent models start every
utterance from a zero state (as a session does) and cut gradients every `tbptt` frames.

Batches are crops of `crop_frames` frames (a share of them from each utterance's start,
where sessions start); evaluation runs whole utterances.

Loss: squared error on the 49 outputs (paper eq. 3), plus two optional terms on
frame-to-frame differences:
- `velocity_weight`: squared error between the predicted and the teacher's differences;
- `smooth_weight`: the squared predicted differences themselves. Much of the teacher's
  frame-to-frame motion cannot be predicted from the audio (excess jitter is larger than
  the teacher's own), and a model that tries follows it with noise. This term makes the
  model move only where the audio says it should.
The pipeline trains in two stages: squared error + velocity term from scratch, then a
short fine-tune (`init`) with squared error + smoothness term. Adam(W). A checkpoint is
written after every epoch and a run resumes from it.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from . import corpus as corpus_mod
from . import features
from .model import FaceNet


def prepare(corpus: Path, records: list[dict]) -> list[dict]:
    items = []
    for r in records:
        audio, targets = corpus_mod.load_utterance(corpus, r["id"])
        cols, index = features.utterance_columns(audio, corpus_mod.FPS, len(targets))
        items.append({"id": r["id"], "actor": r["actor"], "emotion": r["emotion"], "cols": cols,
                      "index": index, "targets": targets})
    return items


def collate(items: list[dict]):
    b = len(items)
    c = max(len(it["cols"]) for it in items)
    t = max(len(it["targets"]) for it in items)
    cols = np.zeros((b, 1, features.BINS, c), np.float32)
    index = np.zeros((b, t, features.WINDOW_COLUMNS), np.int64)
    targets = np.zeros((b, t, 49), np.float32)
    mask = np.zeros((b, t), np.float32)
    for i, it in enumerate(items):
        n = len(it["targets"])
        cols[i, 0, :, : len(it["cols"])] = it["cols"].T
        index[i, :n] = it["index"]
        targets[i, :n] = it["targets"]
        mask[i, :n] = 1
    return (torch.from_numpy(cols), torch.from_numpy(index), torch.from_numpy(targets), torch.from_numpy(mask))


def crop(it: dict, frames: int, rng: np.random.Generator, from_start: float = 0.3) -> dict:
    """A run of `frames` consecutive frames with just the columns their windows need.

    Whole utterances cost much more per step than the gradient they give; crops make
    more, cheaper steps. A share of crops starts at frame 0, where a session starts.
    """
    n = len(it["targets"])
    if n <= frames:
        return it
    s = 0 if rng.random() < from_start else int(rng.integers(0, n - frames + 1))
    index = it["index"][s : s + frames]
    lo, hi = int(index[0, 0]), int(index[-1, -1]) + 1
    return {**it, "cols": it["cols"][lo:hi], "index": index - lo, "targets": it["targets"][s : s + frames]}


def init_heads(net: FaceNet, items: list[dict]) -> None:
    """Output biases at the data's mean, so training starts from the mean face and spends
    its steps on what varies (a sigmoid at 0.5 far from small targets learns slowly)."""
    all_t = np.concatenate([it["targets"] for it in items])
    m = all_t[:, 3:].mean(0).clip(1e-3, 1 - 1e-3)
    r = all_t[:, :3].mean(0).clip(-0.99, 0.99)
    with torch.no_grad():
        net.frame.expression.bias.copy_(torch.from_numpy(np.log(m / (1 - m))).float())
        net.frame.rotation.bias.copy_(torch.from_numpy(np.arctanh(r)).float())
        net.frame.expression.weight.mul_(0.1)
        net.frame.rotation.weight.mul_(0.1)


def loss_fn(rot, expr, targets, mask, velocity_weight: float, smooth_weight: float = 0.0):
    pred = torch.cat([rot, expr], dim=2)
    m = mask.unsqueeze(2)
    se = ((pred - targets) ** 2 * m).sum() / (m.sum() * 49)
    mv = (mask[:, 1:] * mask[:, :-1]).unsqueeze(2)
    dp = pred[:, 1:] - pred[:, :-1]
    if velocity_weight > 0:
        dv = dp - (targets[:, 1:] - targets[:, :-1])
        se = se + velocity_weight * (dv**2 * mv).sum() / (mv.sum() * 49 + 1e-9)
    if smooth_weight > 0:
        se = se + smooth_weight * (dp**2 * mv).sum() / (mv.sum() * 49 + 1e-9)
    return se


def train(arch: str, corpus: Path, out: Path, epochs: int, batch_size: int = 4, lr: float = 1e-3,
          tbptt: int = 50, seed: int = 0, velocity_weight: float = 1.0, dropout: float = 0.1,
          max_utterances: int | None = None, crop_frames: int = 64, max_minutes: float | None = None,
          smooth_weight: float = 0.0, init: Path | None = None, progress=print) -> dict:
    """Trains `arch` into `out` (resuming from its checkpoint), from scratch or, with
    `init`, from the weights of the run in that folder (a fine-tune: fresh optimizer)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    index, records = corpus_mod.load(corpus)
    train_recs = [r for r in records if r["split"] == "train"][: max_utterances or None]
    items = prepare(corpus, train_recs)
    frames_total = sum(len(it["targets"]) for it in items)
    net = FaceNet(arch, dropout=dropout)
    if init is not None:
        net.load_state_dict(torch.load(Path(init) / "checkpoint.pt", weights_only=False)["model"])
    else:
        init_heads(net, items)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "checkpoint.pt"
    state = {"epoch": 0, "history": [], "seconds": 0.0}
    if ckpt.exists():
        saved = torch.load(ckpt, weights_only=False)
        net.load_state_dict(saved["model"])
        opt.load_state_dict(saved["opt"])
        state = saved["state"]
        progress(f"train {arch} ({out.name}): resuming after epoch {state['epoch']}")
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(epochs, 1), last_epoch=state["epoch"] - 1) \
        if state["epoch"] else torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(epochs, 1))
    for epoch in range(state["epoch"], epochs):
        if max_minutes is not None and state["seconds"] > max_minutes * 60:
            progress(f"train {arch}: time budget of {max_minutes} min used after {epoch} epochs")
            break
        t0 = time.time()
        net.train()
        # Similar lengths together, so padding stays small; batches in random order.
        order = np.argsort([len(it["targets"]) + rng.uniform(0, 20) for it in items])
        batches = [order[i : i + batch_size] for i in range(0, len(order), batch_size)]
        rng.shuffle(batches)
        total, count = 0.0, 0
        for k, bidx in enumerate(batches):
            cols, idx, targets, mask = collate([crop(items[i], crop_frames, rng) for i in bidx])
            rot, expr = net.sequence(cols, idx, tbptt=tbptt if arch != "static" else 0)
            loss = loss_fn(rot, expr, targets, mask, velocity_weight, smooth_weight)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
            opt.step()
            total += loss.item() * len(bidx)
            count += len(bidx)
            if (k + 1) % 50 == 0:
                progress(f"train {arch} ({out.name}): epoch {epoch + 1}/{epochs} batch {k + 1}/{len(batches)} loss {total / count:.5f}")
        sched.step()
        dt = time.time() - t0
        state["epoch"] = epoch + 1
        state["seconds"] += dt
        state["history"].append({"epoch": epoch + 1, "loss": total / max(count, 1), "seconds": dt})
        torch.save({"model": net.state_dict(), "opt": opt.state_dict(), "state": state}, ckpt)
        progress(f"train {arch} ({out.name}): epoch {epoch + 1}/{epochs} loss {total / max(count, 1):.5f} ({dt:.0f} s)")
    (out / "history.json").write_text(json.dumps(state, indent=1))
    return {"net": net.eval(), "state": state, "train_frames": frames_total, "train_utterances": len(items)}


def load_trained(arch: str, out: Path) -> FaceNet:
    net = FaceNet(arch)
    net.load_state_dict(torch.load(out / "checkpoint.pt", weights_only=False)["model"])
    return net.eval()
