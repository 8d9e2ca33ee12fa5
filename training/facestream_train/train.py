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
  the teacher's own), and a model that tries follows it with noise. With
  `smooth_where="steady"` each difference is weighted by how steady the audio is there,
  `exp(-|dL| / sigma)`, where L is the mean of the newest 4 feature columns of a frame's
  window and sigma the median |dL| of the training set: motion is damped where the
  sound holds (within a vowel, in silence) and left free where it changes (onsets,
  releases), so the face keeps up with syllables. `"everywhere"` weights every frame
  alike, which also slows the jaw on real speech (training/EVALUATION.md).
A `viseme_weight` adds a training-only classifier of the frame's viseme on the recurrent
output (`viseme_loss`); the exported network does not contain it.
The pipeline trains in two stages: from scratch (squared error, plus the velocity term
for the recurrent models), then for the shipped architecture a short fine-tune (`init`)
with squared error + the smoothness term. Adam(W). A checkpoint is written after every
epoch and a run resumes from it; a run refuses to resume a checkpoint trained with
another loss.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from . import corpus as corpus_mod
from . import features
from .model import HIDDEN, FaceNet
from .teacher import VISEMES, viseme_of

# The classes of the viseme head (`viseme_loss`): the teacher's visemes, "sil" first.
VISEME_NAMES = tuple(VISEMES)
IGNORE = -100


def frame_visemes(phones: list[tuple[str, float, float]] | None, frames: int) -> np.ndarray:
    """[frames] int64: the class (`VISEME_NAMES`) of the viseme heard at each frame's
    timestamp, as articulation labels frames; "sil" outside every phone. No phone times
    (None): every frame IGNORE, so the frames train the face but not the head."""
    if phones is None:
        return np.full(frames, IGNORE, np.int64)
    from .articulation import frame_phones
    names, places = frame_phones(phones, frames)
    return np.array([VISEME_NAMES.index(viseme_of(n)) if k >= 0 else 0 for n, k in zip(names, places)], np.int64)


def prepare(corpus: Path, records: list[dict], look_ahead_samples: int = 0,
            cfg: features.FeatureConfig = features.DEFAULT) -> list[dict]:
    items = []
    for r in records:
        audio, targets = corpus_mod.load_utterance(corpus, r["id"])
        cols, index = features.utterance_columns(audio, corpus_mod.FPS, len(targets), cfg,
                                                 look_ahead_samples=look_ahead_samples)
        items.append({"id": r["id"], "actor": r["actor"], "emotion": r["emotion"], "cols": cols,
                      "index": index, "targets": targets,
                      "visemes": frame_visemes(corpus_mod.load_phones(corpus, r["id"]), len(targets))})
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


def collate_visemes(items: list[dict]) -> torch.Tensor:
    """[B,T] int64: the items' `frame_visemes`, padded with IGNORE as `collate` pads."""
    t = max(len(it["targets"]) for it in items)
    out = np.full((len(items), t), IGNORE, np.int64)
    for i, it in enumerate(items):
        out[i, : len(it["visemes"])] = it["visemes"]
    return torch.from_numpy(out)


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
    out = {**it, "cols": it["cols"][lo:hi], "index": index - lo, "targets": it["targets"][s : s + frames]}
    if "visemes" in it:
        out["visemes"] = it["visemes"][s : s + frames]
    return out


def warp_and_mask(cols: torch.Tensor, rng: np.random.Generator, max_warp: float = 0.12,
                  max_band: int = 8, mask_share: float = 0.5) -> torch.Tensor:
    """Each crop of a `collate`d batch ([B,1,bins,columns]) heard by another vocal tract
    and through another channel: its frequency axis stretched by a factor drawn from
    1 +- `max_warp` (vocal-tract-length perturbation: every formant moves by that factor,
    the pitch does not), and in `mask_share` of crops a band of up to `max_band` bins held
    at its mean over the crop (frequency masking: no one band can carry a sound alone).
    Training only: the served features are unchanged."""
    b, _, bins, _ = cols.shape
    out = cols.clone()
    grid = torch.arange(bins, dtype=torch.float32)
    for i in range(b):
        alpha = float(rng.uniform(1 - max_warp, 1 + max_warp))
        src = (grid / alpha).clamp(0, bins - 1)
        lo = src.floor().long()
        hi = (lo + 1).clamp(max=bins - 1)
        frac = (src - lo.float())[:, None]
        x = cols[i, 0]
        out[i, 0] = x[lo] * (1 - frac) + x[hi] * frac
        if rng.random() < mask_share:
            width = int(rng.integers(1, max_band + 1))
            f0 = int(rng.integers(0, bins - width + 1))
            out[i, 0, f0 : f0 + width] = out[i, 0, f0 : f0 + width].mean(dim=1, keepdim=True)
    return out


def epoch_pool(items: list[dict], reader_repeat: int = 1) -> list[int]:
    """The item indices one epoch draws its crops from: every item once, and each clip of
    a real reader (`actor` >= 1000: the LibriSpeech readers, about one clip each) another
    `reader_repeat - 1` times, each time cropped anew, so the voices the face fits worst
    weigh more than Allison's many prompts and the synthetic actors."""
    if reader_repeat < 1:
        raise ValueError(f"reader_repeat must be at least 1, not {reader_repeat}")
    readers = [i for i, it in enumerate(items) if it["actor"] >= 1000]
    return list(range(len(items))) + readers * (reader_repeat - 1)


def keep_readers(records: list[dict], readers: int | None, seed: int = 0) -> list[dict]:
    """The training records with only `readers` of the LibriSpeech readers (actor >= 1000,
    a fixed seeded draw; None keeps every one): how the held-out figures grow with the
    number of real voices in training."""
    if readers is None:
        return records
    everyone = sorted({r["actor"] for r in records if r["actor"] >= 1000})
    if not 0 <= readers <= len(everyone):
        raise ValueError(f"readers must be between 0 and the corpus's {len(everyone)} LibriSpeech readers, not {readers}")
    kept = set(np.random.default_rng(seed).permutation(everyone)[:readers].tolist())
    return [r for r in records if r["actor"] < 1000 or r["actor"] in kept]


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


STEADY_COLUMNS = 4


def loudness(cols: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """[B,T]: the mean of the newest `STEADY_COLUMNS` feature columns of each frame's
    window, from `collate`'s cols [B,1,128,C] and index [B,T,32]."""
    b, t, _ = index.shape
    c = cols[:, 0]
    newest = index[:, :, -STEADY_COLUMNS:].reshape(b, t * STEADY_COLUMNS)
    g = torch.gather(c, 2, newest.unsqueeze(1).expand(b, c.shape[1], t * STEADY_COLUMNS))
    return g.reshape(b, c.shape[1], t, STEADY_COLUMNS).mean(dim=(1, 3))


def loudness_change(cols: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """[B,T-1]: |dL| between consecutive frames."""
    loud = loudness(cols, index)
    return (loud[:, 1:] - loud[:, :-1]).abs()


def steadiness(cols: torch.Tensor, index: torch.Tensor, sigma: float) -> torch.Tensor:
    """[B,T-1]: exp(-|dL| / sigma) between consecutive frames: 1 where the sound holds,
    near 0 where it changes."""
    return torch.exp(-loudness_change(cols, index) / sigma)


def steadiness_scale(items: list[dict]) -> float:
    """The median loudness change between consecutive frames of the training set."""
    changes = [loudness_change(*collate([it])[:2])[0].numpy() for it in items]
    return max(float(np.median(np.concatenate(changes))), 1e-6)


def output_weights(mouth_weight: float) -> torch.Tensor:
    """[49]: each output's weight in the squared error, normalised to mean 1 (so 1.0
    everywhere is the paper's eq. 3). `mouth_weight` is the weight of the channels the
    visemes drive relative to the others."""
    from .articulation import MOUTH
    w = torch.ones(49)
    w[[3 + c for c in MOUTH]] = mouth_weight
    return w * (49 / w.sum())


SATURATION_KNEE = 2.0


def saturation(preactivations: list) -> torch.Tensor:
    """Mean squared excess of the tanh layers' pre-activations over |x| = 2 (tanh 0.96).

    Conv8 has no batch norm, so nothing bounds what Dense1 receives: within two epochs
    its pre-activations grow to |x| ~ 20, tanh saturates, and the gradient to every
    layer below it (the convolutions that would learn what a /m/ or an /u/ sounds like)
    vanishes; the model is left with loudness. This term is zero in tanh's working
    range and pulls back only what saturates."""
    return sum((torch.relu(p.abs() - SATURATION_KNEE) ** 2).mean() for p in preactivations) / max(len(preactivations), 1)


def gesture_weights(targets: torch.Tensor, gesture_weight: float, rounding_weight: float = 0.0,
                    closure_weight: float = 0.0) -> torch.Tensor:
    """[B,T]: each frame's weight in the per-frame error, 1 + `gesture_weight` times the
    teacher's lip closure or rounding on it (the larger of LipsTogether and LipsPucker),
    + `rounding_weight` times its rounding alone (the larger of LipsPucker and LipsFunnel),
    + `closure_weight` times its closure alone (LipsTogether).

    Bilabials are a few percent of the frames and rounded vowels a few more: in a
    per-frame mean, a face that never quite closes its lips loses little, so on a voice
    it is unsure of it does not close them. Weighting the frames where the teacher
    closes or rounds makes a missed closure cost what it costs the viewer."""
    from .articulation import CLOSE, FUNNEL, PUCKER
    gesture = torch.maximum(targets[:, :, 3 + CLOSE], targets[:, :, 3 + PUCKER]).clamp(0.0, 1.0)
    rounding = torch.maximum(targets[:, :, 3 + PUCKER], targets[:, :, 3 + FUNNEL]).clamp(0.0, 1.0)
    closure = targets[:, :, 3 + CLOSE].clamp(0.0, 1.0)
    return 1.0 + gesture_weight * gesture + rounding_weight * rounding + closure_weight * closure


def loss_fn(rot, expr, targets, mask, velocity_weight: float, smooth_weight: float = 0.0,
            steady: torch.Tensor | None = None, weights: torch.Tensor | None = None,
            expression_loss: str = "mse", frame_weights: torch.Tensor | None = None):
    """`steady` [B,T-1] (from `steadiness`) weights the smoothness term per frame pair;
    None weights every pair alike. The term is normalised by the pair count either way,
    so a weight means the same thing on audio that never changes. `weights` [49] weight
    the outputs (`output_weights`); None weights them alike. `frame_weights` [B,T]
    (`gesture_weights`) weight the frames' squared error; None weights them alike (the
    normalisation stays the frame count, so a weight above 1 adds to the loss).

    `expression_loss`:
    - "mse": squared error on all 49 outputs (paper eq. 3);
    - "bce": the expression weights by binary cross-entropy against the (soft) targets,
      less the targets' own entropy so a perfect prediction scores 0; rotation by twice
      its squared error (what cross-entropy is near p = 0.5). Through a sigmoid, squared
      error's gradient carries a factor p(1-p): 0.05 for a channel that rests near 0.05,
      as LipsTogether and LipsPucker do, so those channels learn twenty times slower
      than JawOpen. Cross-entropy's gradient on the logit is p - t, with no such factor.
    """
    m = mask.unsqueeze(2)
    w = 1.0 if weights is None else weights
    if expression_loss == "bce":
        t = targets[:, :, 3:].clamp(0.0, 1.0)
        p = expr.clamp(1e-6, 1 - 1e-6)
        ent = -(t * torch.log(t.clamp_min(1e-6)) + (1 - t) * torch.log((1 - t).clamp_min(1e-6)))
        ce = -(t * torch.log(p) + (1 - t) * torch.log(1 - p)) - ent
        per = torch.cat([2.0 * (rot - targets[:, :, :3]) ** 2, ce], dim=2)
    elif expression_loss == "mse":
        per = (torch.cat([rot, expr], dim=2) - targets) ** 2
    else:
        raise ValueError(f"expression_loss must be 'mse' or 'bce', not {expression_loss!r}")
    fm = m if frame_weights is None else m * frame_weights.unsqueeze(2)
    se = (per * fm * w).sum() / (m.sum() * 49)
    pred = torch.cat([rot, expr], dim=2)
    dp = pred[:, 1:] - pred[:, :-1]
    pairs = mask[:, 1:] * mask[:, :-1]
    mv = pairs.unsqueeze(2)
    if velocity_weight > 0:
        dv = dp - (targets[:, 1:] - targets[:, :-1])
        se = se + velocity_weight * (dv**2 * mv).sum() / (mv.sum() * 49 + 1e-9)
    if smooth_weight > 0:
        sw = mv if steady is None else (pairs * steady).unsqueeze(2)
        se = se + smooth_weight * (dp**2 * sw).sum() / (mv.sum() * 49 + 1e-9)
    return se


def spread(expr: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared difference between the predicted and the teacher's standard deviation
    over time of each mouth channel (articulation.MOUTH), per crop.

    Against a voice it is unsure of, a per-frame loss is won by the mean face: the mouth
    barely moves, which is what the held-out speakers get. This term asks each crop's
    mouth to move as much as the teacher's does over it, without saying on which frame;
    the per-frame loss still places the movement."""
    from .articulation import MOUTH
    m = mask.unsqueeze(2)
    n = m.sum(dim=1).clamp_min(2.0)
    p, t = expr[:, :, MOUTH], targets[:, :, [3 + c for c in MOUTH]]
    def std(x):
        mean = (x * m).sum(dim=1, keepdim=True) / n.unsqueeze(1)
        return torch.sqrt(((x - mean) ** 2 * m).sum(dim=1) / n + 1e-8)
    return ((std(p) - std(t)) ** 2).mean()


def viseme_head() -> torch.nn.Linear:
    """A linear classifier of the viseme from the recurrent layer's output: training only
    (`viseme_loss`), never exported, so the served network stays the paper's."""
    return torch.nn.Linear(HIDDEN, len(VISEME_NAMES))


def viseme_loss(head: torch.nn.Linear, h: torch.Tensor, visemes: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of `head` on the recurrent output h [B,T,256] against the frames'
    visemes [B,T] (`collate_visemes`; IGNORE frames left out).

    The face targets are the teacher's blend of overlapping visemes: near a short /m/
    they barely differ from a vowel's, and a face that hedges loses little. Naming the
    sound of every frame is a sharper task that only a voice-independent reading of the
    spectrum solves, and the face heads read the same recurrent state: speech
    recognisers learn speaker-independent features from exactly this kind of target."""
    if not bool((visemes != IGNORE).any()):
        return h.sum() * 0.0  # no phone times in this batch: nothing to name
    logits = head(h)
    return torch.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), visemes.reshape(-1),
                                             ignore_index=IGNORE)


def step(net: FaceNet, opt, batch, tbptt: int, velocity_weight: float = 0.0, smooth_weight: float = 0.0,
         steady: torch.Tensor | None = None, weights: torch.Tensor | None = None, expression_loss: str = "mse",
         saturation_weight: float = 0.0, spread_weight: float = 0.0, gesture_weight: float = 0.0,
         rounding_weight: float = 0.0, closure_weight: float = 0.0, head: torch.nn.Linear | None = None,
         visemes: torch.Tensor | None = None, viseme_weight: float = 0.0) -> float:
    """One optimiser step on a `collate`d batch; returns the loss. With `viseme_weight`,
    `head` and the batch's `visemes` (`collate_visemes`) add `viseme_loss`; `opt` must
    hold the head's parameters too."""
    cols, idx, targets, mask = batch
    net.frame.preactivations = [] if saturation_weight > 0 else None
    try:
        if viseme_weight > 0:
            rot, expr, h = net.sequence(cols, idx, tbptt=tbptt, hidden=True)
        else:
            rot, expr = net.sequence(cols, idx, tbptt=tbptt)
        fw = gesture_weights(targets, gesture_weight, rounding_weight, closure_weight) \
            if gesture_weight > 0 or rounding_weight > 0 or closure_weight > 0 else None
        loss = loss_fn(rot, expr, targets, mask, velocity_weight, smooth_weight, steady, weights, expression_loss, fw)
        if saturation_weight > 0:
            loss = loss + saturation_weight * saturation(net.frame.preactivations)
        if spread_weight > 0:
            loss = loss + spread_weight * spread(expr, targets, mask)
        if viseme_weight > 0:
            loss = loss + viseme_weight * viseme_loss(head, h, visemes)
    finally:
        net.frame.preactivations = None
    opt.zero_grad()
    loss.backward()
    params = list(net.parameters()) + (list(head.parameters()) if head is not None else [])
    torch.nn.utils.clip_grad_norm_(params, 5.0)
    opt.step()
    return loss.item()


def train(arch: str, corpus: Path, out: Path, epochs: int, batch_size: int = 4, lr: float = 1e-3,
          tbptt: int = 50, seed: int = 0, velocity_weight: float = 1.0, dropout: float = 0.1,
          max_utterances: int | None = None, crop_frames: int = 64, max_minutes: float | None = None,
          smooth_weight: float = 0.0, smooth_where: str = "steady", init: Path | None = None,
          mouth_weight: float = 1.0, look_ahead_samples: int = 0, expression_loss: str = "mse",
          saturation_weight: float = 0.0, normalise: bool = False, spread_weight: float = 0.0,
          gesture_weight: float = 0.0, rounding_weight: float = 0.0, closure_weight: float = 0.0,
          warp: bool = False, reader_repeat: int = 1, viseme_weight: float = 0.0, readers: int | None = None,
          on_epoch=None, progress=print) -> dict:
    """Trains `arch` into `out` (resuming from its checkpoint), from scratch or, with
    `init`, from the weights of the run in that folder, or of the exported model in that
    folder (manifest.json: `from_model_folder`), as a fine-tune with a fresh optimizer.
    `normalise`: features with a `features.Normalisation` whose prior is the training
    utterances' mean speech spectrum (kept in the checkpoint, so a resumed run and its
    export use the same one). `warp`: each crop through `warp_and_mask`. `reader_repeat`:
    the real readers' clips that many times per epoch (`epoch_pool`). `viseme_weight`:
    a `viseme_head` on the recurrent output trained beside the face (`viseme_loss`),
    kept in the checkpoint, never exported. `readers`: only that many LibriSpeech readers
    in training (`keep_readers`). `on_epoch(net, cfg)` gets the features it trained on."""
    if smooth_where not in ("steady", "everywhere"):
        raise ValueError(f"smooth_where must be 'steady' or 'everywhere', not {smooth_where!r}")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    index, records = corpus_mod.load(corpus)
    train_recs = keep_readers([r for r in records if r["split"] == "train"], readers, seed)[: max_utterances or None]
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "checkpoint.pt"
    cfg = features.DEFAULT
    if normalise:
        saved_cfg = torch.load(ckpt, weights_only=False)["state"].get("features") if ckpt.exists() else None
        if saved_cfg is None or saved_cfg.get("normalisation") is None:
            progress(f"train {arch} ({out.name}): the speech mean of {len(train_recs)} training utterances")
            prior = features.speech_mean_db(corpus_mod.load_utterance(corpus, r["id"])[0] for r in train_recs)
            cfg = cfg.with_normalisation(features.Normalisation(prior_db=prior))
        else:
            cfg = features.FeatureConfig.from_manifest(saved_cfg)
    items = prepare(corpus, train_recs, look_ahead_samples, cfg)
    frames_total = sum(len(it["targets"]) for it in items)
    net = FaceNet(arch, dropout=dropout)
    if init is not None and (Path(init) / "manifest.json").exists():
        if not ckpt.exists():
            net.load_state_dict(from_model_folder(Path(init), arch, items, look_ahead_samples, cfg, progress).state_dict())
    elif init is not None:
        net.load_state_dict(torch.load(Path(init) / "checkpoint.pt", weights_only=False)["model"])
    else:
        init_heads(net, items)
    head = viseme_head() if viseme_weight > 0 else None
    params = list(net.parameters()) + (list(head.parameters()) if head is not None else [])
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    recipe = {"velocity_weight": velocity_weight, "smooth_weight": smooth_weight,
              "smooth_where": smooth_where if smooth_weight > 0 else None, "dropout": dropout,
              "mouth_weight": mouth_weight, "look_ahead_samples": look_ahead_samples,
              "expression_loss": expression_loss, "saturation_weight": saturation_weight}
    if normalise:
        recipe["normalise"] = True
    if spread_weight > 0:
        recipe["spread_weight"] = spread_weight
    if gesture_weight > 0:
        recipe["gesture_weight"] = gesture_weight
    if rounding_weight > 0:
        recipe["rounding_weight"] = rounding_weight
    if closure_weight > 0:
        recipe["closure_weight"] = closure_weight
    if warp:
        recipe["warp_and_mask"] = True
    if reader_repeat != 1:
        recipe["reader_repeat"] = reader_repeat
    if viseme_weight > 0:
        recipe["viseme_weight"] = viseme_weight
    if readers is not None:
        recipe["librispeech_readers"] = readers
    weights = output_weights(mouth_weight) if mouth_weight != 1.0 else None
    state = {"epoch": 0, "history": [], "seconds": 0.0, "recipe": recipe, "features": cfg.to_manifest()}
    if ckpt.exists():
        saved = torch.load(ckpt, weights_only=False)
        had = saved["state"].get("recipe")
        if had is not None and had != recipe:
            raise ValueError(f"{ckpt} was trained with {had}, not {recipe}: resuming would mix two losses; "
                             "delete that run or train into another folder")
        net.load_state_dict(saved["model"])
        if head is not None:
            head.load_state_dict(saved["viseme_head"])
        opt.load_state_dict(saved["opt"])
        state = {**saved["state"], "recipe": recipe, "features": cfg.to_manifest()}
        progress(f"train {arch} ({out.name}): resuming after epoch {state['epoch']}")
    sigma = None
    if smooth_weight > 0 and smooth_where == "steady":
        if "steady_sigma" not in state:
            state["steady_sigma"] = steadiness_scale(items)
        sigma = state["steady_sigma"]
        progress(f"train {arch} ({out.name}): smoothness weighted by steadiness, sigma {sigma:.5f}")
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(epochs, 1), last_epoch=state["epoch"] - 1) \
        if state["epoch"] else torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(epochs, 1))
    for epoch in range(state["epoch"], epochs):
        if max_minutes is not None and state["seconds"] > max_minutes * 60:
            progress(f"train {arch}: time budget of {max_minutes} min used after {epoch} epochs")
            break
        t0 = time.time()
        net.train()
        # Similar lengths together, so padding stays small; batches in random order.
        pool = epoch_pool(items, reader_repeat)
        order = np.array(pool)[np.argsort([len(items[i]["targets"]) + rng.uniform(0, 20) for i in pool])]
        batches = [order[i : i + batch_size] for i in range(0, len(order), batch_size)]
        rng.shuffle(batches)
        total, count = 0.0, 0
        for k, bidx in enumerate(batches):
            crops = [crop(items[i], crop_frames, rng) for i in bidx]
            batch = collate(crops)
            if warp:
                batch = (warp_and_mask(batch[0], rng),) + batch[1:]
            steady = steadiness(batch[0], batch[1], sigma) if sigma is not None else None
            loss = step(net, opt, batch, tbptt if arch != "static" else 0, velocity_weight=velocity_weight,
                        smooth_weight=smooth_weight, steady=steady, weights=weights,
                        expression_loss=expression_loss, saturation_weight=saturation_weight,
                        spread_weight=spread_weight, gesture_weight=gesture_weight,
                        rounding_weight=rounding_weight, closure_weight=closure_weight, head=head,
                        visemes=collate_visemes(crops) if head is not None else None, viseme_weight=viseme_weight)
            total += loss * len(bidx)
            count += len(bidx)
            if (k + 1) % 50 == 0:
                progress(f"train {arch} ({out.name}): epoch {epoch + 1}/{epochs} batch {k + 1}/{len(batches)} loss {total / count:.5f}")
        sched.step()
        dt = time.time() - t0
        state["epoch"] = epoch + 1
        state["seconds"] += dt
        state["history"].append({"epoch": epoch + 1, "loss": total / max(count, 1), "seconds": dt})
        if on_epoch is not None:
            net.eval()
            state["history"][-1].update(on_epoch(net, cfg))
        saved = {"model": net.state_dict(), "opt": opt.state_dict(), "state": state}
        if head is not None:
            saved["viseme_head"] = head.state_dict()
        torch.save(saved, ckpt)
        progress(f"train {arch} ({out.name}): epoch {epoch + 1}/{epochs} loss {total / max(count, 1):.5f} ({dt:.0f} s)")
    (out / "history.json").write_text(json.dumps(state, indent=1))
    return {"net": net.eval(), "state": state, "train_frames": frames_total, "train_utterances": len(items),
            "features": cfg}


CALIBRATION_UTTERANCES = 64


def from_model_folder(folder: Path, arch: str, items: list[dict], look_ahead_samples: int,
                      cfg: features.FeatureConfig, progress=print) -> FaceNet:
    """A shipped model folder's network to fine-tune (`from_onnx`), its batch norms
    calibrated on training utterances. The folder must have been trained on the features,
    architecture and look-ahead this run uses: a fine-tune cannot change what the
    network's input means."""
    from . import from_onnx
    manifest = json.loads((folder / "manifest.json").read_text())
    wrong = []
    if manifest["architecture"] != arch:
        wrong.append(f"architecture {manifest['architecture']!r}, not {arch!r}")
    if manifest.get("look_ahead_samples", 0) != look_ahead_samples:
        wrong.append(f"look-ahead {manifest.get('look_ahead_samples', 0)} samples, not {look_ahead_samples}")
    if json.dumps(manifest["features"], sort_keys=True) != json.dumps(cfg.to_manifest(), sort_keys=True):
        wrong.append("other features (normalisation, bins or hop)")
    if wrong:
        raise ValueError(f"cannot fine-tune {folder}: it has " + "; ".join(wrong))
    step = max(1, len(items) // CALIBRATION_UTTERANCES)
    specs = (torch.from_numpy(np.ascontiguousarray(it["cols"].T))[None, None] for it in items[::step])
    net, _ = from_onnx.load(folder, specs)
    progress(f"train {arch}: starting from {folder} (its ONNX weights, batch norms calibrated on "
             f"{len(items[::step])} training utterances)")
    return net


def load_trained(arch: str, out: Path) -> FaceNet:
    net = FaceNet(arch)
    net.load_state_dict(torch.load(out / "checkpoint.pt", weights_only=False)["model"])
    return net.eval()


def fit_probe(corpus: Path, utterances: int = 8, steps: int = 100, lr: float = 1e-3, mouth_weight: float = 4.0,
              expression_loss: str = "bce", saturation_weight: float = 0.1, seed: int = 0, progress=print) -> dict:
    """Can the network fit a handful of training utterances' articulation at all? Trains a
    fresh CNN+GRU on the first `utterances` synthetic training utterances for `steps`
    steps and returns the contrasts of its fit on them (fractions of the teacher's): a
    capacity and optimiser check, apart from generalisation."""
    from . import articulation
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    _, records = corpus_mod.load(corpus)
    recs = [r for r in records if r["split"] == "train" and 0 <= r["actor"] < 100][:utterances]
    items = prepare(corpus, recs)
    net = FaceNet("gru", dropout=0.1)
    init_heads(net, items)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    weights = output_weights(mouth_weight)
    for k in range(steps):
        batch = collate([crop(items[i], 64, rng) for i in rng.choice(len(items), min(4, len(items)), replace=False)])
        loss = step(net, opt, batch, 50, weights=weights, expression_loss=expression_loss,
                    saturation_weight=saturation_weight)
        if (k + 1) % 25 == 0:
            progress(f"fit-probe: step {k + 1}/{steps} loss {loss:.5f}")
    net.eval()
    fit = [{"audio": corpus_mod.load_utterance(corpus, r["id"])[0], "targets": it["targets"],
            "phones": corpus_mod.load_phones(corpus, r["id"])} for r, it in zip(recs, items)]
    return articulation.score(articulation.torch_predictor(net), fit)
