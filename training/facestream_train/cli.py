"""`python -m facestream_train …`: corpus, train, export, evaluate, vectors, pipeline."""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from . import corpus, evaluate, export, features, vectors
from .train import load_trained, train


# The fine-tune's smoothness weight, chosen on held-out jitter and on real recorded speech
# (training/EVALUATION.md).
SMOOTH_WEIGHT = 60.0


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def speech_sample() -> np.ndarray | None:
    try:
        audio, rate, _ = corpus.synthesize(0, "neutral", "Kids are talking by the door.")
        return corpus.to_44k(audio, rate)
    except (OSError, subprocess.CalledProcessError, RuntimeError) as e:
        log(f"no speech for the test vectors ({e}); using synthetic signals only")
        return None


def loss_description(velocity_weight: float, smooth, sigma: float | None) -> str:
    """The manifest's account of a model's loss, stage by stage."""
    text = "stage 1: squared error (paper eq. 3)"
    if velocity_weight > 0:
        text += f" + {velocity_weight:g} x squared error of frame-to-frame differences against the teacher's"
    if smooth is not None:
        text += f"; stage 2 (fine-tune, {smooth.smooth_epochs} epochs): squared error + {smooth.smooth_weight:g} x mean squared frame-to-frame change of the prediction"
        if smooth.smooth_where == "steady":
            text += f", each change weighted by exp(-|dL| / {sigma:.5f}), L the mean of the window's newest 4 feature columns"
    return text


def pipeline(args) -> int:
    known = ("gru", "static", "lstm")
    for flag, value in (("--archs", args.archs), ("--smooth-archs", args.smooth_archs)):
        unknown = [a for a in value.split(",") if a and a not in known]
        if unknown:
            log(f"{flag}: unknown architecture(s) {', '.join(unknown)} (known: {', '.join(known)})")
            return 2
    work = Path(args.work)
    cdir = work / "corpus"
    torch.set_num_threads(args.threads)
    if args.small:
        actors, per_emotion, silences = [0, corpus.HELD_OUT[0]], 1, 4
    else:
        actors, per_emotion, silences = None, args.sentences_per_emotion, 24
    if not (cdir / "index.json").exists() or args.regenerate:
        t = time.time()
        recs = corpus.generate(cdir, seed=args.seed, sentences_per_emotion=per_emotion, actors=actors,
                               silences=silences, progress=log)
        log(f"corpus: {len(recs)} utterances, {sum(r.seconds for r in recs) / 60:.1f} min of audio in {time.time() - t:.0f} s")
    index, records = corpus.load(cdir)
    epochs = {"gru": args.epochs, "static": args.epochs_other, "lstm": args.epochs_other}
    minutes = {"gru": args.minutes, "static": args.minutes_other, "lstm": args.minutes_other}
    # The paper trains every architecture on squared error alone (eq. 3). The recurrent
    # models also get the velocity term: it teaches them the teacher's motion, which
    # they can carry in their state. A static model cannot, and the term only costs it
    # accuracy (held-out 0.01382 with it, 0.01327 without), so CNN-static is trained
    # as the paper trains it.
    velocity = {"gru": args.velocity_weight, "lstm": args.velocity_weight, "static": args.static_velocity_weight}
    smooth_archs = [a for a in args.smooth_archs.split(",") if a] if args.smooth_epochs > 0 else []
    nets, runs, stage1 = {}, {}, {}
    for arch in args.archs.split(","):
        run = train(arch, cdir, work / "runs" / arch, epochs=epochs[arch], seed=args.seed, velocity_weight=velocity[arch],
                    max_utterances=args.max_utterances, max_minutes=minutes[arch], progress=log)
        run["stage1"] = run["state"]
        if arch in smooth_archs:
            stage1[arch] = run["net"]
            # No dropout in the fine-tune: the smoothness term would read dropout's
            # frame-to-frame noise as motion to damp, and the model would come out
            # stiffer than the weight asks for.
            run2 = train(arch, cdir, work / "runs" / f"{arch}-smooth", epochs=args.smooth_epochs, seed=args.seed,
                         lr=args.smooth_lr, dropout=0.0, velocity_weight=0.0, smooth_weight=args.smooth_weight,
                         smooth_where=args.smooth_where, init=work / "runs" / arch,
                         max_utterances=args.max_utterances, progress=log)
            run = {**run2, "stage1": run["state"]}
        nets[arch], runs[arch] = run["net"], run
    log("evaluating")
    test = evaluate.evaluate(nets, cdir, "test")
    trainerr = evaluate.evaluate(nets, cdir, "train")
    test1 = evaluate.evaluate(stage1, cdir, "test") if stage1 else None
    table = evaluate.tables(test, trainerr, test1)
    print(table)
    (work / "EVALUATION.md").write_text(table + "\n")
    audio_min = sum(r["seconds"] for r in records) / 60
    for arch, net in nets.items():
        name = args.name if arch == "gru" else f"{args.name}-{arch}"
        out = (Path(args.models_out) / name) if arch == "gru" or args.export_all else (work / "export" / name)
        if out.exists():
            shutil.rmtree(out)
        extra = {
            "training": {
                "data": "synthetic RAVDESS-shaped corpus (flite + espeak-ng voices, rule-based face teacher); see training/README.md",
                "corpus_seed": index["seed"], "seed": args.seed, "utterances": runs[arch]["train_utterances"],
                "train_frames": runs[arch]["train_frames"], "corpus_minutes": round(audio_min, 2),
                "epochs": runs[arch]["stage1"]["epoch"], "fine_tune_epochs": args.smooth_epochs if arch in smooth_archs else 0,
                "train_seconds": round(runs[arch]["stage1"]["seconds"] + (runs[arch]["state"]["seconds"] if arch in smooth_archs else 0), 1),
                "loss": loss_description(velocity[arch], args if arch in smooth_archs else None,
                                         runs[arch]["state"].get("steady_sigma")),
                "optimizer": "AdamW lr 1e-3 cosine" + (f"; fine-tune lr {args.smooth_lr:g} cosine" if arch in smooth_archs else ""),
                "batches": "4 crops of 64 frames", "architecture": arch,
                "machine": f"{os.cpu_count()} cores ({platform.machine()}), {args.threads} torch threads, torch {torch.__version__}",
                "held_out_actors": list(corpus.HELD_OUT), "command": "PYTHONPATH=training python3 -m facestream_train " + " ".join(sys.argv[1:]),
            },
            "evaluation": {"held_out": test[arch], "train": {k: trainerr[arch][k] for k in ("expression_mse", "rotation_mse", "jitter")},
                           "teacher_jitter": test["teacher_jitter"],
                           **({"held_out_stage1": {k: test1[arch][k] for k in ("expression_mse", "rotation_mse", "jitter", "excess_jitter")}}
                              if test1 and arch in test1 else {})},
        }
        export.export(net, out, name, extra)
        parity = export.check(net, out)
        manifest = json.loads((out / "manifest.json").read_text())
        manifest["evaluation"]["parity"] = parity
        export.write_manifest(out, manifest)
        log(f"exported {arch} to {out}: parity {parity}")
        if arch == "gru":
            vectors.write(out, speech_sample())
            log(f"test vectors written to {out / 'test_vectors.json'}")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="facestream_train", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    pp = sub.add_parser("pipeline", help="corpus -> train -> evaluate -> export -> parity -> test vectors")
    pp.add_argument("--work", default="training/work", help="corpus, checkpoints and reports go here")
    pp.add_argument("--models-out", default="models", help="the GRU model is exported here as NAME")
    pp.add_argument("--name", default="default")
    pp.add_argument("--archs", default="gru,static,lstm")
    pp.add_argument("--epochs", type=int, default=12, help="epochs of the CNN+GRU model")
    pp.add_argument("--epochs-other", type=int, default=6, help="epochs of CNN-static and CNN+LSTM")
    pp.add_argument("--velocity-weight", type=float, default=1.0,
                    help="stage 1 of the recurrent models: weight of the squared error of frame-to-frame differences")
    pp.add_argument("--static-velocity-weight", type=float, default=0.0,
                    help="the same for CNN-static (0: the paper's loss, which gives it its best held-out error)")
    pp.add_argument("--smooth-epochs", type=int, default=5,
                    help="epochs of a fine-tune with the smoothness term after stage 1 (0: none)")
    pp.add_argument("--smooth-archs", default="gru", help="architectures that get the fine-tune (comma-separated)")
    pp.add_argument("--smooth-weight", type=float, default=SMOOTH_WEIGHT,
                    help="weight of the mean squared frame-to-frame change of the prediction in the fine-tune")
    pp.add_argument("--smooth-where", choices=["steady", "everywhere"], default="steady",
                    help="steady: damp motion where the audio holds, not where it changes (keeps the jaw in step "
                         "with real speech); everywhere: every frame alike")
    pp.add_argument("--smooth-lr", type=float, default=3e-4, help="learning rate of the fine-tune")
    pp.add_argument("--minutes", type=float, default=None, help="training time budget of CNN+GRU")
    pp.add_argument("--minutes-other", type=float, default=None, help="training time budget of the others")
    pp.add_argument("--sentences-per-emotion", type=int, default=4)
    pp.add_argument("--max-utterances", type=int, default=None)
    pp.add_argument("--seed", type=int, default=0)
    pp.add_argument("--threads", type=int, default=2)
    pp.add_argument("--small", action="store_true", help="tiny corpus and run, for tests")
    pp.add_argument("--regenerate", action="store_true")
    pp.add_argument("--export-all", action="store_true", help="export static and lstm next to the GRU model too")
    pc = sub.add_parser("corpus", help="generate the synthetic corpus only")
    pc.add_argument("--out", required=True)
    pc.add_argument("--seed", type=int, default=0)
    pc.add_argument("--sentences-per-emotion", type=int, default=4)
    pr = sub.add_parser("ravdess", help="convert a RAVDESS-layout folder with tracked targets")
    pr.add_argument("root")
    pr.add_argument("--out", required=True)
    args = p.parse_args(argv)
    if args.cmd == "pipeline":
        return pipeline(args)
    if args.cmd == "corpus":
        recs = corpus.generate(Path(args.out), seed=args.seed, sentences_per_emotion=args.sentences_per_emotion, progress=log)
        log(f"{len(recs)} utterances")
        return 0
    if args.cmd == "ravdess":
        recs = corpus.load_ravdess(Path(args.root), Path(args.out))
        log(f"{len(recs)} utterances")
        return 0
    return 2


if __name__ == "__main__":
    sys.exit(main())
