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

from . import articulation, corpus, evaluate, export, features, realspeech, retarget, vectors
from .model import FaceNet
from .train import fit_probe, load_trained, train


# The fine-tune's smoothness weight, chosen on held-out jitter and on real recorded speech
# (training/EVALUATION.md).
SMOOTH_WEIGHT = 60.0
# The recipe of the shipped models (EVALUATION.md has the runs that led to it): the loss on
# the weights, the mouth channels' weight in it, and the saturation penalty.
EXPRESSION_LOSS = "bce"
MOUTH_WEIGHT = 4.0
SATURATION_WEIGHT = 0.1
# The look-ahead model's window shift: the most whole hops within 100 ms (34 x 128 samples).
LOOK_AHEAD_SAMPLES = 4352
# Table IV's training error is measured on this many training utterances, spread evenly.
TRAIN_ERROR_UTTERANCES = 200


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def speech_sample() -> np.ndarray | None:
    try:
        audio, rate, _ = corpus.synthesize(0, "neutral", "Kids are talking by the door.")
        return corpus.to_44k(audio, rate)
    except (OSError, subprocess.CalledProcessError, RuntimeError) as e:
        log(f"no speech for the test vectors ({e}); using synthetic signals only")
        return None


def loss_description(velocity_weight: float, smooth, sigma: float | None, mouth_weight: float = 1.0,
                     expression_loss: str = "mse", saturation_weight: float = 0.0, spread_weight: float = 0.0,
                     gesture_weight: float = 0.0) -> str:
    """The manifest's account of a model's loss, stage by stage."""
    text = "stage 1: squared error (paper eq. 3)" if expression_loss == "mse" else \
        "stage 1: cross-entropy of the expression weights against the teacher's (less its entropy) + 2 x squared error of the rotation"
    if mouth_weight != 1.0:
        text += f", the 13 mouth channels the visemes drive weighted {mouth_weight:g}x the others"
    if saturation_weight > 0:
        text += f"; + {saturation_weight:g} x mean squared excess of Dense1/Dense2 pre-activations over |x| = 2"
    if velocity_weight > 0:
        text += f" + {velocity_weight:g} x squared error of frame-to-frame differences against the teacher's"
    if gesture_weight > 0:
        text += f"; each frame's error weighted 1 + {gesture_weight:g} x the teacher's lip closure or rounding on it"
    if spread_weight > 0:
        text += f"; + {spread_weight:g} x squared difference of each crop's mouth spread over time from the teacher's"
    if smooth is not None:
        text += f"; stage 2 (fine-tune, {smooth.smooth_epochs} epochs): squared error + {smooth.smooth_weight:g} x mean squared frame-to-frame change of the prediction"
        if smooth.smooth_where == "steady":
            text += f", each change weighted by exp(-|dL| / {sigma:.5f}), L the mean of the window's newest 4 feature columns"
    return text


def articulation_logger(sets, look_ahead_samples: int):
    """An `on_epoch` callback: the articulation of the epoch's model, logged and kept in
    the run's history."""
    def on_epoch(net, cfg=features.DEFAULT):
        res = articulation.evaluate(articulation.torch_predictor(net, look_ahead_samples, cfg), sets)
        res["dense1_saturated"] = articulation.saturated_fraction(net, sets["real"][:20], look_ahead_samples, cfg)
        log(f"Dense1 saturated: {res['dense1_saturated']:.2f}; articulation: " + "; ".join(f"{k} closure {v['closure_fraction']:.2f} jaw {v['jaw_fraction']:.2f} "
                                         f"rounding {v['rounding_fraction']:.2f} jitter {v['jitter_ratio']:.2f}"
                                         for k, v in res.items() if isinstance(v, dict))
            + f"; quiet jaw {res['quiet_jaw_open']:.3f}")
        return {"articulation": res}
    return on_epoch


def pipeline(args) -> int:
    known = ("gru", "static", "lstm")
    for flag, value in (("--archs", args.archs), ("--smooth-archs", args.smooth_archs)):
        unknown = [a for a in value.split(",") if a and a not in known]
        if unknown:
            log(f"{flag}: unknown architecture(s) {', '.join(unknown)} (known: {', '.join(known)})")
            return 2
    try:
        look = features.check_look_ahead(args.look_ahead_samples)
    except ValueError as e:
        log(f"--look-ahead-samples: {e}")
        return 2
    work = Path(args.work)
    torch.set_num_threads(args.threads)
    if args.small:
        actors, per_emotion, silences, real_limit = [0, corpus.HELD_OUT[0]], 1, 4, 6
    else:
        actors, per_emotion, silences, real_limit = None, args.sentences_per_emotion, 24, None
    cdir = ensure_corpus(work, args.seed, per_emotion, actors, silences, args.regenerate, args.real_copies > 0,
                         args.real_copies, real_limit, librispeech_dir(args, work), args.librispeech_copies,
                         args.voice_augment, args.call_noise)
    index, records = corpus.load(cdir)
    sets = articulation.corpus_sets(cdir)
    epochs = {"gru": args.epochs, "static": args.epochs_other, "lstm": args.epochs_other}
    minutes = {"gru": args.minutes, "static": args.minutes_other, "lstm": args.minutes_other}
    # The paper trains every architecture on squared error alone (eq. 3); the velocity
    # term (teacher's frame-to-frame change) is optional for the recurrent models and off
    # by default: it damped the lips (training/EVALUATION.md). CNN-static never gets it.
    velocity = {"gru": args.velocity_weight, "lstm": args.velocity_weight, "static": args.static_velocity_weight}
    smooth_archs = [a for a in args.smooth_archs.split(",") if a] if args.smooth_epochs > 0 else []
    # (arch, look-ahead, run folder, exported name)
    jobs = [(arch, 0, arch, args.name if arch == "gru" else f"{args.name}-{arch}") for arch in args.archs.split(",")]
    if look and "gru" in args.archs.split(","):
        jobs.insert(1, ("gru", look, f"gru-la{look}", args.look_ahead_name))
    nets, runs, stage1 = {}, {}, {}
    for arch, la, run_name, name in jobs:
        on_epoch = articulation_logger(sets, la) if arch == "gru" else None
        run = train(arch, cdir, work / "runs" / run_name, epochs=epochs[arch], seed=args.seed, velocity_weight=velocity[arch],
                    max_utterances=args.max_utterances, max_minutes=minutes[arch], mouth_weight=args.mouth_weight,
                    look_ahead_samples=la, expression_loss=args.expression_loss, saturation_weight=args.saturation_weight,
                    normalise=args.normalise, spread_weight=args.spread_weight, gesture_weight=args.gesture_weight,
                    on_epoch=on_epoch, progress=log)
        run["stage1"] = run["state"]
        if arch in smooth_archs and la == 0:
            stage1[arch] = run["net"]
            # No dropout in the fine-tune: the smoothness term would read dropout's
            # frame-to-frame noise as motion to damp, and the model would come out
            # stiffer than the weight asks for.
            run2 = train(arch, cdir, work / "runs" / f"{arch}-smooth", epochs=args.smooth_epochs, seed=args.seed,
                         lr=args.smooth_lr, dropout=0.0, velocity_weight=0.0, smooth_weight=args.smooth_weight,
                         smooth_where=args.smooth_where, init=work / "runs" / arch, mouth_weight=args.mouth_weight,
                         expression_loss=args.expression_loss, saturation_weight=args.saturation_weight,
                         max_utterances=args.max_utterances, normalise=args.normalise, on_epoch=on_epoch, progress=log)
            run = {**run2, "stage1": run["state"]}
        key = arch if la == 0 else f"{arch}-la"
        nets[key], runs[key] = run["net"], {**run, "look_ahead": la, "name": name, "arch": arch}
        cfg = run["features"]
    log("evaluating")
    plain = {k: v for k, v in nets.items() if not k.endswith("-la")}
    # Every run of one pipeline has the same features (the same training utterances' prior).
    test = evaluate.evaluate(plain, cdir, "test", cfg=cfg)
    trainerr = evaluate.evaluate(plain, cdir, "train", most=TRAIN_ERROR_UTTERANCES, cfg=cfg)
    test1 = evaluate.evaluate(stage1, cdir, "test", cfg=cfg) if stage1 else None
    table = evaluate.tables(test, trainerr, test1)
    audio_min = sum(r["seconds"] for r in records if r["split"] == "train") / 60
    arts = {}
    for key, net in nets.items():
        run = runs[key]
        arch, name, la = run["arch"], run["name"], run["look_ahead"]
        shipped = arch == "gru" or args.export_all
        out = (Path(args.models_out) / name) if shipped else (work / "export" / name)
        if out.exists():
            shutil.rmtree(out)
        held = test.get(key) or evaluate.evaluate({key: net}, cdir, "test", look_ahead_samples=la, cfg=cfg)[key]
        extra = {
            "look_ahead_samples": la,
            "training": {
                "data": "synthetic RAVDESS-shaped corpus (flite + espeak-ng voices, rule-based face teacher)"
                        + (" + real recorded speech (Allison prompts but vm-*, teacher targets from pocketsphinx-aligned phones)"
                           if "real" in index else "") + "; see training/README.md",
                "corpus_seed": index["seed"], "seed": args.seed, "utterances": run["train_utterances"],
                "train_frames": run["train_frames"], "train_minutes": round(audio_min, 2),
                "real_speech": index.get("real"),
                "epochs": run["stage1"]["epoch"], "fine_tune_epochs": args.smooth_epochs if arch in smooth_archs and la == 0 else 0,
                "train_seconds": round(run["stage1"]["seconds"] + (run["state"]["seconds"] if arch in smooth_archs and la == 0 else 0), 1),
                "loss": loss_description(velocity[arch], args if arch in smooth_archs and la == 0 else None,
                                         run["state"].get("steady_sigma"), args.mouth_weight, args.expression_loss,
                                         args.saturation_weight, args.spread_weight, args.gesture_weight),
                "recipe": run["stage1"].get("recipe"),
                "optimizer": "AdamW lr 1e-3 cosine" + (f"; fine-tune lr {args.smooth_lr:g} cosine" if arch in smooth_archs and la == 0 else ""),
                "batches": "4 crops of 64 frames", "architecture": arch,
                "machine": f"{os.cpu_count()} cores ({platform.machine()}), {args.threads} torch threads, torch {torch.__version__}",
                "held_out_actors": list(corpus.HELD_OUT), "command": "PYTHONPATH=training python3 -m facestream_train " + " ".join(sys.argv[1:]),
            },
            "evaluation": {"held_out": held,
                           "teacher_jitter": test["teacher_jitter"],
                           **({"train": {k: trainerr[key][k] for k in ("expression_mse", "rotation_mse", "jitter")}} if key in trainerr else {}),
                           **({"held_out_stage1": {k: test1[arch][k] for k in ("expression_mse", "rotation_mse", "jitter", "excess_jitter")}}
                              if test1 and arch in test1 and la == 0 else {})},
        }
        export.export(net, out, name, extra, runs[key]["features"])
        parity = export.check(net, out)
        manifest = json.loads((out / "manifest.json").read_text())
        manifest["evaluation"]["parity"] = parity
        predict, _ = articulation.onnx_predictor(out)
        label = f"{name} ({['CNN-static', 'CNN+GRU', 'CNN+LSTM'][['static', 'gru', 'lstm'].index(arch)]}, look-ahead {1000 * la / features.SAMPLE_RATE:.0f} ms)"
        arts[label] = manifest["evaluation"]["articulation"] = articulation.evaluate(
            predict, {**sets, **articulation.noisy_sets(sets)})
        export.write_manifest(out, manifest)
        log(f"exported {key} to {out}: parity {parity}")
        if arch == "gru":
            vectors.write(out, speech_sample())
            log(f"test vectors written to {out / 'test_vectors.json'}")
    report = "Articulation (fractions of the teacher's contrast on the same frames)\n\n" + articulation.table(arts) + "\n\n" + table
    print(report)
    (work / "EVALUATION.md").write_text(report + "\n")
    return 0


def librispeech_dir(args, work: Path) -> Path | None:
    """Resemblyzer's `audio_data` (the LibriSpeech clips), or None with --no-librispeech.
    Missing clips are an error that says how to get them, never a silent smaller corpus."""
    if args.no_librispeech:
        return None
    folder = Path(args.librispeech) if args.librispeech else work / "download" / "Resemblyzer" / "audio_data"
    if not (folder / "librispeech_train-clean-100").is_dir():
        raise SystemExit(f"no LibriSpeech clips at {folder}: {realspeech.LIBRISPEECH_HOW}; "
                         "or --no-librispeech to train on Allison and synthetic speech only")
    return folder


def ensure_corpus(work: Path, seed: int, per_emotion: int, actors, silences: int, regenerate: bool,
                  real: bool, real_copies: int, real_limit: int | None = None,
                  librispeech: Path | None = None, librispeech_copies: int = 1,
                  voice_augment: bool = False, call_noise: float = 0.0) -> Path:
    """The corpus under `work`: synthetic speech, then (with `real`) the aligned real
    prompts, each made once and kept. The real part is made again when it was made with
    or without the LibriSpeech clips, or with or without voice augmentation or call noise, and is now
    asked for the other way."""
    if not 0.0 <= call_noise <= 1.0:
        raise SystemExit(f"--call-noise is the share of real training copies that get a call's background, "
                         f"0 to 1: got {call_noise}")
    if call_noise and not voice_augment:
        raise SystemExit("--call-noise is part of the voice augmentation: give --voice-augment too")
    cdir = work / "corpus"
    if not (cdir / "index.json").exists() or regenerate:
        t = time.time()
        recs = corpus.generate(cdir, seed=seed, sentences_per_emotion=per_emotion, actors=actors,
                               silences=silences, progress=log)
        log(f"corpus: {len(recs)} utterances, {sum(r.seconds for r in recs) / 60:.1f} min of audio in {time.time() - t:.0f} s")
    index, _ = corpus.load(cdir)
    if real and ("real" not in index or index["real"].get("librispeech", False) != (librispeech is not None)
                 or index["real"].get("voice_augment", False) != voice_augment
                 or index["real"].get("call_noise", 0.0) != call_noise
                 or index["real"].get("copies_by_source", {}).get("librispeech", 1) != librispeech_copies):
        prompts, skipped = realspeech.aligned(work / "align", work / "download", progress=log, limit=real_limit,
                                              librispeech=librispeech)
        log(f"align: {len(prompts)} prompts aligned, skipped {sum(skipped.values())}: "
            + ", ".join(f"{v} {k}" for k, v in sorted(skipped.items())))
        corpus.add_real_speech(cdir, prompts, copies=real_copies, seed=seed, progress=log,
                               copies_by_source={"librispeech": librispeech_copies}, voice_augment=voice_augment,
                               call_noise=call_noise)
        index, _ = corpus.load(cdir)
        index["real"]["librispeech"] = librispeech is not None
        index["real"]["aligned_prompts"] = len(prompts)
        index["real"]["skipped"] = skipped
        (cdir / "index.json").write_text(json.dumps(index, indent=1))
        log(f"corpus: real speech {index['real']}")
    return cdir


def articulation_cmd(args) -> int:
    if (args.bf16 or args.check_bf16) and not args.engine:
        raise SystemExit("articulation --bf16 and --check-bf16 run the server's engine: give --engine BINARY too")
    if args.audio and args.trained_readers:
        raise SystemExit("articulation --trained-readers draws clips from the training corpus, which --audio "
                         "does not use: give one or the other")
    torch.set_num_threads(args.threads)
    work = Path(args.work)
    if args.audio:
        sets = articulation.audio_sets(Path(args.audio), work / "align", progress=log)
    else:
        cdir = ensure_corpus(work, args.seed, args.sentences_per_emotion, None, 24, False, True, args.real_copies,
                             None, librispeech_dir(args, work), args.librispeech_copies, args.voice_augment, args.call_noise)
        sets = articulation.corpus_sets(cdir, trained=args.trained_readers)
    if args.check_bf16:
        return check_bf16(args, sets)
    results = {}
    for folder in args.models:
        folder = Path(folder)
        if args.engine:
            manifest = json.loads((folder / "manifest.json").read_text())
            extra = ["--bf16", manifest["name"] if args.bf16 else "none"]
            predict, manifest = articulation.engine_predictor(Path(args.engine), folder, extra)
        else:
            predict, manifest = articulation.onnx_predictor(folder)
        look = manifest.get("look_ahead_samples", 0)
        label = f"{manifest['name']} (look-ahead {1000 * look / features.SAMPLE_RATE:.0f} ms)"
        if args.engine:
            label += f", engine {'bf16' if args.bf16 else 'f32'}"
        log(f"articulation: {label}")
        channels = manifest["outputs"]["expression"]["channels"]
        if args.write_map:
            if not sets.get("real"):
                raise SystemExit("articulation --write-map: the gains are measured on the in-speaker real set "
                                 "(Allison vm-* + ARCTIC slt), which this run has not got")
            text, gains = articulation.fit_arkit_map(predict, sets["real"], channels, manifest["name"],
                                                     "the in-speaker real set (Allison vm-* + ARCTIC slt)")
            (folder / "rigs").mkdir(exist_ok=True)
            (folder / "rigs" / "arkit52.map").write_text(text)
            log(f"articulation: wrote {folder / 'rigs' / 'arkit52.map'}: " + ", ".join(f"{k} {a:g}x{b:+g}" for k, (a, b) in gains.items()))
        maps = (retarget.for_model(folder, channels), retarget.load(None, channels))
        results[label] = articulation.evaluate(predict, {**sets, **articulation.noisy_sets(sets)}, maps)
        if args.write_manifest:
            manifest.setdefault("evaluation", {})["articulation"] = results[label]
            export.write_manifest(folder, manifest)
    print(articulation.table(results))
    print("\nThe ARKit output (each model through its map, the teacher through the built-in one; "
          "fractions of the teacher's):\n")
    print(articulation.arkit_table(results))
    print("\nLip closure by bilabial phone and frame within it (fractions of the teacher's):\n")
    print(articulation.closure_table(results))
    print("\nThe teacher's own face shown late (closure / jaw / rounding as fractions of the teacher's):")
    for name, items in sets.items():
        late = articulation.delayed_teacher(items)
        print(f"- {name}: " + "; ".join(f"{lag} frame{'s' if lag > 1 else ''} late {v['closure']:.2f} / {v['jaw']:.2f} / {v['rounding']:.2f}"
                                       for lag, v in late.items()))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


BF16_TOLERANCE = 0.02


def cpu_name() -> str:
    """The CPU a measurement came from: its model name, family and model (Linux), else
    what Python knows."""
    try:
        fields = dict(line.split(":", 1) for line in open("/proc/cpuinfo").read().split("\n\n")[0].splitlines()
                      if ":" in line)
        fields = {k.strip(): v.strip() for k, v in fields.items()}
        return f"{fields['model name']} (family {fields['cpu family']}, model {fields['model']})"
    except (OSError, KeyError, ValueError):
        return platform.processor() or platform.machine()


def check_bf16(args, sets) -> int:
    """Each model through the server's engine in f32 and in bfloat16, on every set (noisy
    ones too) and on its test vectors: bfloat16 holds when every articulation fraction is
    within 2 % of f32's (`articulation.fraction_drift`) and every test-vector weight within
    0.02. With --write-manifest the model's `reduced_precision.bf16` records it (and is
    removed when it does not hold), which is what lets `--bf16 auto` run it so."""
    engine = Path(args.engine)
    every = {**sets, **articulation.noisy_sets(sets)}
    failed = []
    for folder in map(Path, args.models):
        manifest = json.loads((folder / "manifest.json").read_text())
        name = manifest["name"]
        channels = manifest["outputs"]["expression"]["channels"]
        maps = (retarget.for_model(folder, channels), retarget.load(None, channels))
        runs = {}
        for precision, flag in (("f32", "none"), ("bf16", name)):
            log(f"check-bf16: {name} through the engine in {precision}")
            predict, _ = articulation.engine_predictor(engine, folder, ["--bf16", flag])
            runs[precision] = (predict, articulation.evaluate(predict, every, maps))
        drift, where, count = articulation.fraction_drift(runs["f32"][1], runs["bf16"][1])
        vectors_off = articulation.test_vector_drift(runs["bf16"][0], folder)
        holds = drift <= BF16_TOLERANCE and vectors_off <= BF16_TOLERANCE
        log(f"check-bf16: {name}: {count} articulation fractions, the worst {100 * drift:.2f} % off f32 ({where}); "
            f"test vectors at most {vectors_off:.2e} off; {'holds' if holds else 'does NOT hold'} "
            f"(tolerance {100 * BF16_TOLERANCE:.0f} % and {BF16_TOLERANCE})")
        if not holds:
            failed.append(name)
        if args.write_manifest:
            reduced = manifest.setdefault("reduced_precision", {})
            if holds:
                reduced["bf16"] = {
                    "articulation_fractions": count,
                    "articulation_worst_share": round(drift, 5),
                    "articulation_worst_at": where,
                    "test_vectors_max_abs": float(f"{vectors_off:.3g}"),
                    "tolerance": BF16_TOLERANCE,
                    "cpu": cpu_name(),
                    "measured": time.strftime("%Y-%m-%d"),
                    "command": "python3 -m facestream_train articulation --engine BINARY --check-bf16 --write-manifest",
                }
            else:
                reduced.pop("bf16", None)
            if not reduced:
                manifest.pop("reduced_precision")
            export.write_manifest(folder, manifest)
            log(f"check-bf16: {folder / 'manifest.json'} {'records' if holds else 'no longer records'} bfloat16")
    return 1 if failed else 0


def train_cmd(args) -> int:
    """One training run with the articulation of every epoch's model in its history."""
    torch.set_num_threads(args.threads)
    work = Path(args.work)
    cdir = ensure_corpus(work, args.seed, args.sentences_per_emotion, None, 24, False, True, args.real_copies,
                         None, librispeech_dir(args, work), args.librispeech_copies, args.voice_augment, args.call_noise)
    look = features.check_look_ahead(args.look_ahead_samples)
    sets = articulation.corpus_sets(cdir)

    on_epoch = articulation_logger(sets, look)

    corpus_dir = cdir
    if args.synthetic_only:
        corpus_dir = work / "corpus-synthetic"
        if not (corpus_dir / "index.json").exists():
            corpus_dir.mkdir(parents=True, exist_ok=True)
            if not (corpus_dir / "utt").exists():
                (corpus_dir / "utt").symlink_to((cdir / "utt").resolve())
            index, records = corpus.load(cdir)
            index = {k: v for k, v in index.items() if k != "real"}
            index["utterances"] = [r for r in records if not r["id"].startswith("real-") or r["split"] != "train"]
            (corpus_dir / "index.json").write_text(json.dumps(index, indent=1))
    train(args.arch, corpus_dir, Path(args.out), epochs=args.epochs, seed=args.seed, lr=args.lr,
          velocity_weight=args.velocity_weight, dropout=args.dropout, mouth_weight=args.mouth_weight,
          look_ahead_samples=look, max_minutes=args.minutes, on_epoch=on_epoch, progress=log,
          expression_loss=args.expression_loss, saturation_weight=args.saturation_weight,
          smooth_weight=args.smooth_weight, init=Path(args.init) if args.init else None,
          normalise=args.normalise, spread_weight=args.spread_weight,
          gesture_weight=args.gesture_weight, rounding_weight=args.rounding_weight,
          closure_weight=args.closure_weight, warp=args.warp, reader_repeat=args.reader_repeat,
          viseme_weight=args.viseme_weight, readers=args.librispeech_readers)
    return 0


def export_cmd(args) -> int:
    """A finished `train` run exported as a model folder, as `pipeline` exports its own:
    graphs, manifest (its recipe and history, held-out errors, parity, articulation),
    test vectors."""
    torch.set_num_threads(args.threads)
    run = Path(args.run)
    saved = torch.load(run / "checkpoint.pt", weights_only=False)
    state = saved["state"]
    recipe = state.get("recipe", {})
    la = int(recipe.get("look_ahead_samples", 0))
    cfg = features.FeatureConfig.from_manifest(state["features"])
    net = FaceNet("gru")
    net.load_state_dict(saved["model"])
    net.eval()
    # The corpus the run trained on, as it is (never rebuilt here: the held-out errors are
    # of the run's own held-out actors).
    cdir = Path(args.work) / "corpus"
    if not (cdir / "index.json").exists():
        raise SystemExit(f"export: no corpus in {cdir}: pass the --work the run trained with")
    index, _ = corpus.load(cdir)
    held = evaluate.evaluate({"gru": net}, cdir, "test", look_ahead_samples=la, cfg=cfg)
    out = Path(args.out)
    own_map = (out / "rigs" / "arkit52.map").read_text() if (out / "rigs" / "arkit52.map").exists() else None
    if out.exists():
        shutil.rmtree(out)
    extra = {
        "look_ahead_samples": la,
        "training": {
            "data": "synthetic RAVDESS-shaped corpus + real recorded speech (Allison prompts but vm-*, LibriSpeech "
                    "readers but the held-out ten; teacher targets from pocketsphinx-aligned phones); see training/README.md",
            "real_speech": index.get("real"), "recipe": recipe, "epochs": state["epoch"],
            "train_seconds": round(state["seconds"], 1),
            "history": [{k: v for k, v in h.items() if k != "articulation"} for h in state["history"]],
            "machine": f"{os.cpu_count()} cores ({platform.machine()}), {args.threads} torch threads, torch {torch.__version__}",
            "command": args.train_command or f"see {run}",
        },
        "evaluation": {"held_out": held["gru"], "teacher_jitter": held["teacher_jitter"]},
    }
    export.export(net, out, args.name, extra, cfg)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["evaluation"]["parity"] = export.check(net, out)
    export.write_manifest(out, manifest)
    vectors.write(out, speech_sample())
    if own_map is not None:
        log(f"export: {out}'s own ARKit map was from the model it replaces; write it anew with articulation --write-map")
    log(f"exported {run} to {out}: parity {manifest['evaluation']['parity']}")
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
    pp.add_argument("--velocity-weight", type=float, default=0.0,
                    help="stage 1 of the recurrent models: weight of the squared error of frame-to-frame differences")
    pp.add_argument("--mouth-weight", type=float, default=MOUTH_WEIGHT,
                    help="weight of the 13 mouth channels in the squared error, relative to the others")
    pp.add_argument("--saturation-weight", type=float, default=SATURATION_WEIGHT,
                    help="weight of the penalty on Dense1/Dense2 pre-activations beyond |x| = 2 (0: none)")
    pp.add_argument("--expression-loss", choices=["mse", "bce"], default=EXPRESSION_LOSS,
                    help="mse: squared error on the weights (paper eq. 3); bce: cross-entropy on the sigmoid weights")
    pp.add_argument("--look-ahead-samples", type=int, default=LOOK_AHEAD_SAMPLES,
                    help="also train and ship a CNN+GRU whose windows end this far past each frame (whole hops of 128, "
                         "at most 4410 = 100 ms; 0: none)")
    pp.add_argument("--spread-weight", type=float, default=0.0,
                    help="weight of the spread term in stage 1 (train.spread), every architecture")
    pp.add_argument("--gesture-weight", type=float, default=0.0,
                    help="stage 1's frames where the teacher closes or rounds the lips weigh 1 + this much more "
                         "(train.gesture_weights), every architecture")
    pp.add_argument("--look-ahead-name", default="lookahead", help="the look-ahead model's name and folder")
    pp.add_argument("--real-copies", type=int, default=2,
                    help="augmented copies of each real training prompt in the corpus (0: synthetic speech only)")
    pp.add_argument("--static-velocity-weight", type=float, default=0.0,
                    help="the same for CNN-static (0: the paper's loss, which gives it its best held-out error)")
    pp.add_argument("--smooth-epochs", type=int, default=0,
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
    pa = sub.add_parser("articulation", help="articulation of exported model folders on held-out synthetic and real speech")
    pa.add_argument("models", nargs="+", help="model folders (manifest.json + ONNX graphs)")
    pa.add_argument("--work", default="training/work", help="the corpus, alignments and downloads live here")
    pa.add_argument("--json", help="also write the figures here")
    pa.add_argument("--write-manifest", action="store_true", help="store the figures in each model's manifest")
    pa.add_argument("--write-map", action="store_true",
                    help="write each model folder's own rigs/arkit52.map: the built-in map with the model's "
                         "articulators read through gains measured on the in-speaker real set")
    pa.add_argument("--engine", metavar="BINARY",
                    help="run the models through this facestream-server binary's `animate` (the server's own "
                         "engine and kernel) instead of onnxruntime")
    pa.add_argument("--bf16", action="store_true",
                    help="with --engine: the models' products in bfloat16 (`--bf16`; needs AVX512-BF16)")
    pa.add_argument("--check-bf16", action="store_true",
                    help="with --engine: each model in f32 and in bfloat16 on every set and its test vectors; it "
                         "holds when every articulation fraction is within 2%% of f32's and every weight within 0.02 "
                         "(exit 1 when not); with --write-manifest, record it as reduced_precision.bf16, which "
                         "`--bf16 auto` reads")
    pa.add_argument("--audio", metavar="DIR",
                    help="score these recordings instead of the corpus's held-out sets: WAV/FLAC files, each with "
                         "NAME.txt (its transcript, aligned here) or NAME.phones (`start end phone` lines, ARPAbet); "
                         "a subfolder is one speaker")
    pa.add_argument("--trained-readers", type=int, default=0, metavar="N",
                    help="also score N clips of the real readers in training (the corpus's own clips, a fixed draw): "
                         "whether the models fit real readers at all, beside how they carry to new ones")
    pt = sub.add_parser("train", help="one training run, scoring articulation after every epoch")
    pt.add_argument("--work", default="training/work")
    pt.add_argument("--out", required=True, help="run folder (checkpoint, history.json); a run resumes")
    pt.add_argument("--arch", default="gru", choices=["gru", "static", "lstm"])
    pt.add_argument("--epochs", type=int, default=12)
    pt.add_argument("--minutes", type=float, default=None, help="stop after this much training time")
    pt.add_argument("--lr", type=float, default=1e-3)
    pt.add_argument("--dropout", type=float, default=0.1)
    pt.add_argument("--velocity-weight", type=float, default=1.0)
    pt.add_argument("--smooth-weight", type=float, default=0.0)
    pt.add_argument("--mouth-weight", type=float, default=1.0,
                    help="weight of the mouth channels in the squared error, relative to the others")
    pt.add_argument("--look-ahead-samples", type=int, default=0, help="window shift, whole hops of 128, at most 4410")
    pt.add_argument("--saturation-weight", type=float, default=0.0,
                    help="weight of the penalty on the dense layers' pre-activations beyond |x| = 2")
    pt.add_argument("--expression-loss", choices=["mse", "bce"], default="mse",
                    help="mse: squared error (paper eq. 3); bce: cross-entropy on the sigmoid weights")
    pt.add_argument("--synthetic-only", action="store_true", help="train without the real prompts")
    pt.add_argument("--gesture-weight", type=float, default=0.0,
                    help="frames where the teacher closes or rounds the lips weigh 1 + this much more in the "
                         "per-frame error (train.gesture_weights), against a face that never quite closes")
    pt.add_argument("--rounding-weight", type=float, default=0.0,
                    help="frames where the teacher rounds the lips (LipsPucker or LipsFunnel) weigh this much "
                         "more again (train.gesture_weights)")
    pt.add_argument("--closure-weight", type=float, default=0.0,
                    help="frames where the teacher closes the lips (LipsTogether) weigh this much more again "
                         "(train.gesture_weights)")
    pt.add_argument("--warp", action="store_true",
                    help="each crop's spectrum stretched by 0.88-1.12 (vocal-tract length) and, in half of them, "
                         "a band of up to 8 bins held at its mean (train.warp_and_mask); the served features are unchanged")
    pt.add_argument("--reader-repeat", type=int, default=1, metavar="K",
                    help="each clip of a LibriSpeech reader K times per epoch, cropped anew each time "
                         "(train.epoch_pool): the real readers weigh more against Allison and the synthetic actors")
    pt.add_argument("--viseme-weight", type=float, default=0.0,
                    help="weight of a training-only viseme classifier on the recurrent layer's output "
                         "(train.viseme_loss: cross-entropy against the viseme heard at each frame); "
                         "never exported, the served network is unchanged")
    pt.add_argument("--librispeech-readers", type=int, default=None, metavar="N",
                    help="train on only N of the LibriSpeech readers (a fixed draw, train.keep_readers): how the "
                         "held-out figures grow with the number of real voices")
    pt.add_argument("--spread-weight", type=float, default=0.0,
                    help="weight of the spread term: each crop's mouth channels asked to vary over time as much "
                         "as the teacher's (train.spread), against the mean face a per-frame loss settles on")
    pt.add_argument("--init", help="start from this run folder's weights, or from an exported model folder's "
                    "(e.g. models/default: same architecture, features and look-ahead)")
    for q in (pp, pt):
        q.add_argument("--normalise", action="store_true",
                       help="per-session normalisation of the log spectrum: a causal running mean of each bin over "
                            "the session's speech, moved onto the training set's mean (features.Normalisation); "
                            "the manifest carries it and the server applies it")
    pe = sub.add_parser("export", help="export a finished train run as a model folder (graphs, manifest, test vectors)")
    pe.add_argument("run", help="the run folder (checkpoint.pt)")
    pe.add_argument("--out", required=True, help="the model folder to write (replaced)")
    pe.add_argument("--name", required=True, help="the model's name")
    pe.add_argument("--work", default="training/work", help="the corpus it trained on (for the held-out errors)")
    pe.add_argument("--train-command", help="the train command, recorded in the manifest")
    pe.add_argument("--threads", type=int, default=2)
    pf = sub.add_parser("fit-probe", help="can the network fit a few training utterances' articulation at all?")
    pf.add_argument("--work", default="training/work")
    pf.add_argument("--utterances", type=int, default=8)
    pf.add_argument("--steps", type=int, default=100)
    for q in (pp, pa, pt, pf):
        q.add_argument("--librispeech", metavar="DIR",
                       help="Resemblyzer's audio_data folder (LibriSpeech clips of 261 speakers; "
                            "default WORK/download/Resemblyzer/audio_data)")
        q.add_argument("--no-librispeech", action="store_true", help="leave the LibriSpeech clips out")
        q.add_argument("--librispeech-copies", type=int, default=1,
                       help="augmented copies of each LibriSpeech training clip")
        q.add_argument("--voice-augment", action="store_true",
                       help="also perturb each real training copy: speed 0.9-1.1x (tempo, pitch and vocal-tract "
                            "length), reverberation, babble of other training speakers, a mu-law telephone codec")
        q.add_argument("--call-noise", type=float, default=0.0, metavar="P",
                       help="with --voice-augment, mix this share of the real training copies with a call's "
                            "background: pink noise or babble of other training speakers, 0-20 dB SNR")
    for q in (pa, pt, pf):
        q.add_argument("--seed", type=int, default=0)
        q.add_argument("--threads", type=int, default=2)
        q.add_argument("--sentences-per-emotion", type=int, default=4)
        q.add_argument("--real-copies", type=int, default=2, help="augmented copies of each real training prompt")
    args = p.parse_args(argv)
    if args.cmd == "export":
        return export_cmd(args)
    if args.cmd == "articulation":
        return articulation_cmd(args)
    if args.cmd == "train":
        return train_cmd(args)
    if args.cmd == "fit-probe":
        torch.set_num_threads(args.threads)
        cdir = ensure_corpus(Path(args.work), args.seed, args.sentences_per_emotion, None, 24, False, True, args.real_copies,
                             None, librispeech_dir(args, Path(args.work)), args.librispeech_copies,
                             args.voice_augment, args.call_noise)
        r = fit_probe(cdir, args.utterances, args.steps, seed=args.seed, progress=log)
        print(f"fit on {r['utterances']} training utterances after {args.steps} steps: closure {r['closure_fraction']:.2f}, "
              f"jaw {r['jaw_fraction']:.2f}, rounding {r['rounding_fraction']:.2f} of the teacher's")
        return 0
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
