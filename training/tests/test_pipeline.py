"""The whole model side, small: corpus -> train -> evaluate -> export -> parity -> vectors,
and a RAVDESS-layout folder read and trained on."""

import json

import numpy as np
import pytest
from scipy.io import wavfile

from facestream_train import cli, corpus, train


def test_small_pipeline_end_to_end(tmp_path):
    rc = cli.main(["pipeline", "--work", str(tmp_path / "work"), "--models-out", str(tmp_path / "models"),
                   "--small", "--no-librispeech", "--epochs", "1", "--epochs-other", "1", "--smooth-epochs", "1", "--threads", "2",
                   "--gesture-weight", "2", "--spread-weight", "1"])
    assert rc == 0
    m = json.loads((tmp_path / "models" / "default" / "manifest.json").read_text())
    assert m["architecture"] == "gru" and m["state_size"] == 256
    assert len(m["outputs"]["expression"]["channels"]) == 46
    parity = m["evaluation"]["parity"]
    assert parity["split_vs_window_max_abs"] <= 1e-5 and parity["onnxruntime_vs_torch_max_abs"] <= 1e-4
    for g in ("column.onnx", "frame.onnx", "window.onnx", "test_vectors.json"):
        assert (tmp_path / "models" / "default" / g).exists()
    for arch in ("static", "lstm"):
        assert (tmp_path / "work" / "export" / f"default-{arch}" / "window.onnx").exists()
    assert m["training"]["epochs"] == 1 and m["training"]["fine_tune_epochs"] == 1
    assert set(m["evaluation"]["held_out_stage1"]) >= {"expression_mse", "jitter"}
    assert (tmp_path / "work" / "runs" / "gru-smooth" / "checkpoint.pt").exists()
    tables = (tmp_path / "work" / "EVALUATION.md").read_text()
    assert "Table II" in tables and "CNN+GRU" in tables and "CNN-static" in tables
    assert "CNN+GRU, stage 1 only" in tables and "CNN+GRU, fine-tuned" in tables
    assert "CNN+GRU against CNN-static, held out" in tables
    assert "stage 2 (fine-tune, 1 epochs)" in m["training"]["loss"] and "exp(-|dL|" in m["training"]["loss"]
    assert "weighted 1 + 2 x the teacher's lip closure" in m["training"]["loss"] and "+ 1 x squared" in m["training"]["loss"]
    assert m["training"]["recipe"]["gesture_weight"] == 2.0 and m["training"]["recipe"]["spread_weight"] == 1.0
    v = json.loads((tmp_path / "models" / "default" / "test_vectors.json").read_text())
    assert {s["name"] for s in v["signals"]} >= {"chirp", "bursts"}
    # The look-ahead model: same network, windows shifted, shipped beside the default.
    la = json.loads((tmp_path / "models" / "lookahead" / "manifest.json").read_text())
    assert la["look_ahead_samples"] == 4352 and m["look_ahead_samples"] == 0
    assert (tmp_path / "models" / "lookahead" / "test_vectors.json").exists()
    # Articulation on held-out synthetic and real speech, in both manifests and the report.
    for man in (m, la):
        art = man["evaluation"]["articulation"]
        assert {"synthetic", "real", "quiet_jaw_open"} <= set(art)
        assert art["real"]["utterances"] > 0 and art["real"]["frames_by_class"]["bilabial"] > 0
        assert {"closure_fraction", "jaw_fraction", "rounding_fraction", "mouth_mse", "jitter_ratio"} <= set(art["real"])
    assert "Articulation" in tables and "lookahead (CNN+GRU, look-ahead 99 ms)" in tables
    real = json.loads((tmp_path / "work" / "corpus" / "index.json").read_text())["real"]
    assert real["train_utterances"] > 0 and real["held_out_utterances"] > 0


def test_a_normalised_pipeline_ships_its_prior_and_the_vectors_made_with_it(tmp_path):
    """--normalise: the prior reaches the manifest, the vectors are the normalised columns,
    and the parity checks hold."""
    from facestream_train import features
    rc = cli.main(["pipeline", "--work", str(tmp_path / "work"), "--models-out", str(tmp_path / "models"),
                   "--small", "--no-librispeech", "--archs", "gru", "--look-ahead-samples", "0",
                   "--epochs", "1", "--threads", "2", "--normalise"])
    assert rc == 0
    m = json.loads((tmp_path / "models" / "default" / "manifest.json").read_text())
    cfg = features.FeatureConfig.from_manifest(m["features"])
    assert cfg.normalisation is not None and len(cfg.normalisation.prior_db) == 128
    ckpt = train.torch.load(tmp_path / "work" / "runs" / "gru" / "checkpoint.pt", weights_only=False)
    assert ckpt["state"]["features"] == m["features"] and ckpt["state"]["recipe"]["normalise"]
    parity = m["evaluation"]["parity"]
    assert parity["split_vs_window_max_abs"] <= 1e-5 and parity["onnxruntime_vs_torch_max_abs"] <= 1e-4
    v = json.loads((tmp_path / "models" / "default" / "test_vectors.json").read_text())
    moved = 0.0
    for s in v["signals"]:
        x = np.asarray(s["samples_s16"], np.float64) / 32768.0
        got = np.asarray(s["columns"]["values"])
        assert np.allclose(got, features.columns(x, 1, len(got), cfg), atol=1e-6)
        moved = max(moved, np.abs(got - features.columns(x, 1, len(got))).max())
    # The chirp and the noise bursts are speech to the gate: the normalisation moves them.
    assert moved > 1e-2


def fake_ravdess(tmp_path):
    """A RAVDESS-layout folder of 4 noise utterances with random targets, converted."""
    root = tmp_path / "ravdess"
    rng = np.random.default_rng(0)
    for actor in (1, 21):
        d = root / f"Actor_{actor:02d}"
        d.mkdir(parents=True)
        for emotion in (1, 3):
            stem = f"03-01-{emotion:02d}-01-01-01-{actor:02d}"
            audio = (rng.standard_normal(48000) * 3000).astype(np.int16)
            wavfile.write(d / f"{stem}.wav", 48000, audio)
            np.save(d / f"{stem}.targets.npy", rng.uniform(0, 1, (30, 49)).astype(np.float32))
    out = tmp_path / "converted"
    return corpus.load_ravdess(root, out), out


def test_ravdess_layout_is_read_and_trains(tmp_path):
    recs, out = fake_ravdess(tmp_path)
    assert len(recs) == 4
    assert {r.split for r in recs} == {"train", "test"}
    assert {r.emotion for r in recs} == {"neutral", "happy"}
    run = train.train("gru", out, tmp_path / "run", epochs=1, batch_size=2, progress=lambda m: None)
    assert run["train_utterances"] == 2 and run["state"]["epoch"] == 1


def test_ravdess_layout_errors_name_the_file(tmp_path):
    d = tmp_path / "r" / "Actor_01"
    d.mkdir(parents=True)
    wavfile.write(d / "03-01-01-01-01-01-01.wav", 16000, np.zeros(1600, np.int16))
    with pytest.raises(FileNotFoundError, match="03-01-01-01-01-01-01.targets.npy"):
        corpus.load_ravdess(tmp_path / "r", tmp_path / "o")


def test_smoothness_term_is_the_mean_squared_predicted_change():
    import torch
    t = 6
    targets = torch.zeros(1, t, 49)
    mask = torch.ones(1, t)
    still = torch.full((1, t, 3), 0.2), torch.full((1, t, 46), 0.5)
    base = train.loss_fn(*still, targets, mask, 0.0, 0.0)
    assert torch.isclose(train.loss_fn(*still, targets, mask, 0.0, 30.0), base)
    # Expression weights alternating by 0.1 each frame: every difference is +-0.1 on 46 of 49.
    flick = torch.tensor([0.5, 0.6] * (t // 2)).view(1, t, 1).expand(1, t, 46)
    a = train.loss_fn(still[0], flick, targets, mask, 0.0, 0.0)
    b = train.loss_fn(still[0], flick, targets, mask, 0.0, 30.0)
    assert torch.isclose(b - a, torch.tensor(30.0 * 0.01 * 46 / 49), rtol=1e-4)


def test_steady_weights_damp_motion_only_where_the_sound_holds():
    import torch
    t, c = 5, 40
    # Quiet until column 20, loud after; the windows end at columns 3, 7, 11, 15 (quiet)
    # and 23 (loud).
    cols = torch.zeros(1, 1, 128, c)
    cols[..., 20:] = 0.8
    index = torch.stack([torch.arange(e - 32 + 1, e + 1).clamp(min=0) for e in (3, 7, 11, 15, 23)]).unsqueeze(0)
    w = train.steadiness(cols, index, sigma=0.01)
    assert w.shape == (1, t - 1)
    assert torch.allclose(w[0, :3], torch.ones(3)) and w[0, 3] < 1e-6

    targets, mask = torch.zeros(1, t, 49), torch.ones(1, t)
    rot = torch.zeros(1, t, 3)
    flick = torch.tensor([0.5, 0.6, 0.5, 0.6, 0.5]).view(1, t, 1).expand(1, t, 46)
    base = train.loss_fn(rot, flick, targets, mask, 0.0, 0.0)
    everywhere = train.loss_fn(rot, flick, targets, mask, 0.0, 30.0)
    steady = train.loss_fn(rot, flick, targets, mask, 0.0, 30.0, w)
    # Three of the four changes are where the sound holds: three quarters of the term.
    assert torch.isclose(steady - base, 0.75 * (everywhere - base), rtol=1e-4)
    assert torch.isclose(train.loss_fn(rot, flick, targets, mask, 0.0, 30.0, torch.ones(1, t - 1)), everywhere)


def test_a_run_does_not_resume_a_checkpoint_trained_with_another_loss(tmp_path):
    _, out = fake_ravdess(tmp_path)
    quiet = dict(batch_size=2, progress=lambda m: None)
    train.train("static", out, tmp_path / "run", epochs=1, velocity_weight=0.0, **quiet)
    with pytest.raises(ValueError, match="resuming would mix two losses"):
        train.train("static", out, tmp_path / "run", epochs=2, velocity_weight=1.0, **quiet)
    run = train.train("static", out, tmp_path / "run", epochs=2, velocity_weight=0.0, **quiet)
    assert run["state"]["epoch"] == 2


def test_unknown_architectures_are_refused_before_any_work(tmp_path, capsys):
    rc = cli.main(["pipeline", "--work", str(tmp_path / "work"), "--archs", "gru,cnn", "--small", "--no-librispeech"])
    assert rc == 2 and not (tmp_path / "work").exists()
    assert "unknown architecture(s) cnn" in capsys.readouterr().err


def test_saturation_penalises_only_what_leaves_tanhs_working_range():
    import torch
    inside = [torch.tensor([[-1.9, 0.0, 1.5]])]
    assert train.saturation(inside).item() == 0.0
    outside = [torch.tensor([[3.0, -4.0]]), torch.tensor([[0.0, 0.0]])]
    # (1^2 + 2^2) / 2 for the first, 0 for the second, averaged over the two layers
    assert abs(train.saturation(outside).item() - 1.25) < 1e-6


def test_cross_entropy_is_zero_at_the_target_and_pulls_rare_channels_harder():
    import torch
    t = torch.full((1, 2, 49), 0.05)
    m = torch.ones(1, 2)
    exact = train.loss_fn(t[:, :, :3], t[:, :, 3:], t, m, 0.0, expression_loss="bce")
    assert abs(exact.item()) < 1e-6
    # The same error of 0.05 costs more where the target rests near 0 than near 0.5.
    low = train.loss_fn(t[:, :, :3], t[:, :, 3:] + 0.05, t, m, 0.0, expression_loss="bce")
    mid_t = torch.full((1, 2, 49), 0.5)
    mid = train.loss_fn(mid_t[:, :, :3], mid_t[:, :, 3:] + 0.05, mid_t, m, 0.0, expression_loss="bce")
    assert low.item() > 2 * mid.item() > 0


def test_fit_probe_reports_the_contrasts_of_its_fit(tmp_path):
    cdir = tmp_path / "corpus"
    corpus.generate(cdir, sentences_per_emotion=1, actors=[0], silences=1, progress=lambda m: None)
    r = train.fit_probe(cdir, utterances=2, steps=2, progress=lambda m: None)
    assert r["utterances"] == 2 and {"closure_fraction", "jaw_fraction", "rounding_fraction"} <= set(r)


def test_a_shipped_model_folder_is_read_back_exactly_and_fine_tuned(tmp_path):
    """`train --init models/default`: the ONNX weights come back as a FaceNet equal to
    onnxruntime's, batch norms calibrated so training mode starts where eval mode is; a
    fine-tune runs from it; a folder with another look-ahead is refused."""
    import torch
    from pathlib import Path
    from facestream_train import from_onnx
    shipped = Path(__file__).resolve().parents[2] / "models" / "default"
    specs = [torch.rand(1, 1, 128, 120, generator=torch.Generator().manual_seed(k)) for k in range(3)]
    net, manifest = from_onnx.load(shipped, specs)
    assert manifest["name"] == "default"
    assert from_onnx.max_difference(net, shipped) <= from_onnx.TOLERANCE
    # Uncalibrated, the batch norms in training mode would renormalise each layer's input.
    raw, _ = from_onnx.read_window(shipped)
    x = torch.cat([s[..., :32] for s in specs])
    with torch.no_grad():
        net.eval()
        want = net.frame(net.column(x))[1]
        net.train()
        raw.train()
        calibrated = (net.frame(net.column(x))[1] - want).abs().max().item()
        uncalibrated = (raw.frame(raw.column(x))[1] - want).abs().max().item()
    assert calibrated < uncalibrated / 3, (calibrated, uncalibrated)

    _, out = fake_ravdess(tmp_path)
    quiet = dict(batch_size=2, progress=lambda m: None)
    run = train.train("gru", out, tmp_path / "run", epochs=1, init=shipped, **quiet)
    assert run["state"]["epoch"] == 1
    with pytest.raises(ValueError, match="look-ahead 4352 samples, not 0"):
        train.train("gru", out, tmp_path / "run2", epochs=1, init=shipped.parent / "lookahead", **quiet)


def test_spread_asks_the_mouth_to_move_as_much_as_the_teachers_without_placing_it():
    import torch
    from facestream_train.articulation import MOUTH
    g = torch.Generator().manual_seed(0)
    targets = torch.rand(2, 20, 49, generator=g)
    mask = torch.ones(2, 20)
    mask[1, 15:] = 0
    same = targets[:, :, 3:].clone()
    assert train.spread(same, targets, mask).item() < 1e-6
    # Moving as much at other times costs nothing: the term does not place the movement.
    shuffled = same[:, torch.randperm(20, generator=g)]
    shuffled[1] = same[1]
    assert train.spread(shuffled[:1], targets[:1], mask[:1]).item() < 1e-6
    flat = same.mean(dim=1, keepdim=True).expand_as(same).clone().requires_grad_(True)
    loss = train.spread(flat + 0.01 * torch.rand(flat.shape, generator=g), targets, mask)
    assert loss.item() > 0.01
    loss.backward()
    assert flat.grad[:, :, [c for c in range(46) if c not in MOUTH]].abs().max() == 0, "only the mouth channels"


def test_gesture_weights_make_a_missed_closure_cost_more_than_a_missed_rest():
    import torch
    from facestream_train.articulation import CLOSE, PUCKER
    targets = torch.zeros(1, 4, 49)
    targets[0, 1, 3 + CLOSE] = 1.0  # a closure
    targets[0, 2, 3 + PUCKER] = 0.5  # a half-rounded vowel
    w = train.gesture_weights(targets, 4.0)
    assert w.tolist() == [[1.0, 5.0, 3.0, 1.0]]
    assert train.gesture_weights(targets, 4.0, 2.0).tolist() == [[1.0, 5.0, 4.0, 1.0]]
    assert train.gesture_weights(targets, 4.0, 0.0, 8.0).tolist() == [[1.0, 13.0, 3.0, 1.0]]
    mask = torch.ones(1, 4)
    rot = targets[:, :, :3].clone()
    # The same error on a closure frame and on a resting frame: the closure's costs 5 times.
    on_closure, at_rest = targets[:, :, 3:].clone(), targets[:, :, 3:].clone()
    on_closure[0, 1, CLOSE] -= 0.5
    at_rest[0, 0, CLOSE] += 0.5
    lc = train.loss_fn(rot, on_closure, targets, mask, 0.0, frame_weights=w)
    lr = train.loss_fn(rot, at_rest, targets, mask, 0.0, frame_weights=w)
    assert abs(lc.item() / lr.item() - 5.0) < 1e-5
    assert train.loss_fn(rot, at_rest, targets, mask, 0.0).item() == pytest.approx(lr.item())


def test_warping_moves_every_formant_by_one_factor_and_a_masked_band_loses_its_time_course():
    import torch
    bins, columns = 128, 40
    cols = torch.zeros(3, 1, bins, columns)
    cols[:, 0, 40] = 1.0  # a formant at bin 40
    cols[:, 0, 80] = torch.linspace(0, 1, columns)  # one at bin 80, rising over the crop
    never = train.warp_and_mask(cols, np.random.default_rng(0), max_warp=0.0, mask_share=0.0)
    assert torch.equal(never, cols)
    rng = np.random.default_rng(3)
    for _ in range(20):
        state = rng.bit_generator.state
        got = train.warp_and_mask(cols, rng, mask_share=0.0)
        replay = np.random.default_rng()
        replay.bit_generator.state = state
        for i in range(3):
            a = replay.uniform(0.88, 1.12)
            replay.random()  # the masking draw, never taken at mask_share 0
            peak40 = float((got[i, 0, :, 0] * torch.arange(bins)).sum() / got[i, 0, :, 0].sum())
            assert abs(peak40 - 40 * a) < 0.02 * 40, (a, peak40)
            # The rising formant keeps its time course wherever it moved.
            band = got[i, 0, int(80 * a) - 2 : int(80 * a) + 3].sum(dim=0)
            assert torch.all(band[1:] >= band[:-1] - 1e-6) and band[-1] > 0.8
    masked = train.warp_and_mask(cols, np.random.default_rng(5), max_warp=0.0, max_band=bins, mask_share=1.0)
    flat_rows = [f for f in range(bins) if torch.all(masked[0, 0, f] == masked[0, 0, f, 0])]
    changed = [f for f in range(bins) if not torch.equal(masked[0, 0, f], cols[0, 0, f])]
    assert changed and set(changed) <= set(flat_rows)
    assert masked.mean().item() == pytest.approx(cols.mean().item(), abs=1e-6)  # held at its mean, not zeroed


def test_an_epoch_draws_the_real_readers_clips_as_often_as_asked_and_the_rest_once():
    items = [{"actor": a} for a in (3, -1, 1001, 1002, 7)]
    assert train.epoch_pool(items) == [0, 1, 2, 3, 4]
    pool = train.epoch_pool(items, 3)
    assert sorted(pool) == [0, 1, 2, 2, 2, 3, 3, 3, 4]
    with pytest.raises(ValueError, match="at least 1"):
        train.epoch_pool(items, 0)


def test_a_run_can_keep_only_some_readers_and_keeps_everyone_else():
    records = [{"actor": a, "id": str(i)} for i, a in enumerate([3, 100, 1001, 1001, 1002, 1003, -1])]
    assert train.keep_readers(records, None) == records
    none = train.keep_readers(records, 0)
    assert [r["actor"] for r in none] == [3, 100, -1]
    two = train.keep_readers(records, 2, seed=4)
    kept = {r["actor"] for r in two if r["actor"] >= 1000}
    assert len(kept) == 2 and [r for r in two if r["actor"] < 1000] == none
    assert sum(r["actor"] == 1001 for r in two) in (0, 2), "a reader comes with all of their clips or none"
    assert train.keep_readers(records, 2, seed=4) == two, "the draw is fixed"
    with pytest.raises(ValueError, match="between 0 and the corpus's 3"):
        train.keep_readers(records, 4)


def test_frames_are_labelled_with_the_viseme_heard_and_unlabelled_clips_are_left_out():
    phones = [("pau", 0.0, 0.1), ("m", 0.1, 0.2), ("aa", 0.2, 0.3)]
    got = train.frame_visemes(phones, 12)
    names = [train.VISEME_NAMES[k] for k in got]
    assert names == ["sil"] * 3 + ["PP"] * 3 + ["aa"] * 3 + ["sil"] * 3
    assert train.frame_visemes(None, 5).tolist() == [train.IGNORE] * 5
    items = [{"targets": np.zeros((4, 49)), "visemes": got[:4]}, {"targets": np.zeros((2, 49)), "visemes": got[4:6]}]
    batch = train.collate_visemes(items)
    assert batch.tolist()[1] == got[4:6].tolist() + [train.IGNORE] * 2
    frame_numbers = np.repeat(np.arange(12.0)[:, None], 49, axis=1)
    for seed in range(5):
        cropped = train.crop({"targets": frame_numbers, "visemes": got, "cols": np.zeros((60, 128)),
                              "index": np.arange(12)[:, None] + np.arange(32)[None]}, 6,
                             np.random.default_rng(seed), 0.0)
        s = int(cropped["targets"][0, 0])
        assert cropped["visemes"].tolist() == got[s : s + 6].tolist()


def test_the_viseme_head_learns_through_the_network_and_ignores_unlabelled_frames():
    import torch
    from facestream_train.model import FaceNet
    torch.manual_seed(0)
    net, head = FaceNet("gru"), train.viseme_head()
    g = torch.Generator().manual_seed(0)
    cols = torch.randn(2, 1, 128, 60, generator=g)
    index = (torch.arange(20)[:, None] + torch.arange(32)[None]).expand(2, 20, 32).contiguous()
    targets, mask = torch.rand(2, 20, 49, generator=g), torch.ones(2, 20)
    visemes = torch.randint(0, len(train.VISEME_NAMES), (2, 20), generator=g)
    visemes[1, 10:] = train.IGNORE
    _, _, h = net.sequence(cols, index, hidden=True)
    before = train.viseme_loss(head, h, visemes).item()
    # Frames marked IGNORE do not count, whatever the network made of them.
    other = h.detach().clone()
    other[1, 10:] = torch.randn(10, 256, generator=g) * 5
    assert train.viseme_loss(head, other, visemes).item() == pytest.approx(before)
    assert train.viseme_loss(head, other[:, :10], visemes[:, :10]).item() != pytest.approx(before)
    assert train.viseme_loss(head, h, torch.full_like(visemes, train.IGNORE)).item() == 0.0
    opt = torch.optim.AdamW(list(net.parameters()) + list(head.parameters()), lr=3e-3)
    conv_before = net.column.layers[0][0].weight.detach().clone()
    for _ in range(30):
        train.step(net, opt, (cols, index, targets, mask), 50, head=head, visemes=visemes, viseme_weight=1.0)
    _, _, h = net.sequence(cols, index, hidden=True)
    assert train.viseme_loss(head, h, visemes).item() < 0.5 * before
    assert not torch.equal(conv_before, net.column.layers[0][0].weight), "the gradient reaches the convolutions"


def test_a_finished_run_exports_as_a_model_folder_the_server_can_load(tmp_path):
    import torch
    recs, out = fake_ravdess(tmp_path)
    work = tmp_path / "work"
    work.mkdir()
    (work / "corpus").symlink_to(out)
    train.train("gru", out, tmp_path / "run", epochs=1, batch_size=2, spread_weight=1.0, gesture_weight=2.0,
                viseme_weight=0.1, progress=lambda m: None)
    saved = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert saved["viseme_head"]["weight"].shape == (len(train.VISEME_NAMES), 256)
    again = train.train("gru", out, tmp_path / "run", epochs=2, batch_size=2, spread_weight=1.0,
                        gesture_weight=2.0, viseme_weight=0.1, progress=lambda m: None)
    assert again["state"]["epoch"] == 2  # resumed with its head
    assert cli.main(["export", str(tmp_path / "run"), "--out", str(tmp_path / "m"), "--name", "mine",
                     "--work", str(work), "--threads", "1"]) == 0
    m = json.loads((tmp_path / "m" / "manifest.json").read_text())
    assert m["name"] == "mine" and m["look_ahead_samples"] == 0
    assert m["training"]["recipe"]["spread_weight"] == 1.0 and m["training"]["epochs"] == 2
    assert m["training"]["recipe"]["gesture_weight"] == 2.0 and m["training"]["recipe"]["viseme_weight"] == 0.1
    assert m["evaluation"]["parity"]["onnxruntime_vs_torch_max_abs"] <= 1e-4
    assert (tmp_path / "m" / "test_vectors.json").exists()
    with pytest.raises(SystemExit, match="no corpus"):
        cli.main(["export", str(tmp_path / "run"), "--out", str(tmp_path / "m2"), "--name", "x", "--work", str(tmp_path)])
