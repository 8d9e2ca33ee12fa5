//! Streaming end to end: real server on 127.0.0.1:0, real speech, the bundled client.

use std::collections::HashMap;

use facestream_client::audio;
use facestream_client::conn::Frame;
use facestream_client::session::{self, SessionOptions};
use facestream_tests::*;

fn config(pcm: &audio::Pcm, protobuf: bool) -> facestream_client::conn::ClientConfig {
    facestream_client::conn::ClientConfig {
        channels: pcm.channels,
        protobuf_frames: protobuf,
        ..client_config(pcm.rate)
    }
}

async fn collect(
    target: &str,
    pcm: &audio::Pcm,
    realtime: bool,
    protobuf: bool,
    model: &str,
) -> (session::SessionResult, Vec<Frame>) {
    let mut cfg = config(pcm, protobuf);
    cfg.model = model.into();
    let opts = SessionOptions {
        target: target.parse().unwrap(),
        config: cfg,
        chunk_ms: 20.0,
        realtime,
        others: vec![],
        max_reconnects: 0,
        drop_after: None,
    };
    let mut frames = vec![];
    let r = session::run(&opts, pcm, |f, _| frames.push(f.clone())).await;
    (r, frames)
}

fn check_frames(r: &session::SessionResult, frames: &[Frame], pcm: &audio::Pcm) {
    assert_eq!(r.error, None);
    let expected = ((pcm.frames() as f64 * 30.0 / pcm.rate as f64) - 1e-9).ceil() as u64;
    assert_eq!(r.expected, expected);
    assert_eq!(frames.len() as u64, expected, "frame count");
    assert_eq!(r.ended.unwrap().0, expected, "SessionEnded.frames");
    assert!(
        (r.ended.unwrap().1 - pcm.seconds()).abs() < 1e-9,
        "SessionEnded.audio_seconds"
    );
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.index, i as u64, "indices are contiguous and in order");
        assert!(
            (f.timestamp - i as f64 / 30.0).abs() < 1e-9,
            "timestamp of frame {i}"
        );
        let n: f64 = f
            .rotation
            .to_array()
            .iter()
            .map(|v| v * v)
            .sum::<f64>()
            .sqrt();
        assert!(
            (n - 1.0).abs() < 1e-9 && f.rotation.w >= 0.0,
            "unit quaternion with w >= 0: {:?}",
            f.rotation
        );
        assert_eq!(f.weights.len(), 46);
        assert!(
            f.weights.iter().all(|w| (0.0..=1.0).contains(w)),
            "weights in [0, 1]"
        );
        assert!(
            f.latency > 0.0 && f.latency < 5.0,
            "server latency is reported: {}",
            f.latency
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn speech_at_16k_in_20ms_chunks_gives_every_frame_in_real_time() {
    let dir = tempdir("speech16");
    let wav = espeak_wav(&dir, "The quick brown fox jumps over the lazy dog.", 16_000).unwrap();
    let pcm = audio::read(&wav, None).unwrap();
    let server = TestServer::start(&[]).await.unwrap();
    let (r, frames) = collect(&server.grpc_target(), &pcm, true, false, "").await;
    check_frames(&r, &frames, &pcm);
    let mut lat = r.server_latency.clone();
    lat.sort_by(f64::total_cmp);
    eprintln!(
        "16 kHz espeak speech, {:.2} s, {} frames: server latency p50 {:.3} ms, max {:.3} ms; first frame after {:.1} ms",
        pcm.seconds(),
        frames.len(),
        lat[lat.len() / 2] * 1e3,
        lat[lat.len() - 1] * 1e3,
        r.first_frame.unwrap() * 1e3
    );
    // Speech opens the jaw somewhere; the leading silence keeps it nearly closed.
    let jaw = 19;
    let max_jaw = frames.iter().map(|f| f.weights[jaw]).fold(0.0f32, f32::max);
    assert!(
        max_jaw > frames[0].weights[jaw],
        "jaw never opens beyond the first (silent) frame"
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_and_websocket_give_the_same_frames() {
    let dir = tempdir("same");
    let wav = espeak_wav(&dir, "Dogs are sitting by the door.", 22_050).unwrap();
    let pcm = audio::read(&wav, None).unwrap();
    let server = TestServer::start(&[]).await.unwrap();
    let (rg, fg) = collect(&server.grpc_target(), &pcm, false, false, "").await;
    let (rj, fj) = collect(&server.ws_target(), &pcm, false, false, "").await;
    let (rp, fp) = collect(&server.ws_target(), &pcm, false, true, "").await;
    for (r, f) in [(&rg, &fg), (&rj, &fj), (&rp, &fp)] {
        check_frames(r, f, &pcm);
    }
    for ((a, b), c) in fg.iter().zip(&fj).zip(&fp) {
        assert_eq!(
            a.weights, b.weights,
            "gRPC vs WebSocket JSON, frame {}",
            a.index
        );
        assert_eq!(
            a.weights, c.weights,
            "gRPC vs WebSocket protobuf, frame {}",
            a.index
        );
        assert_eq!(a.rotation, b.rotation);
        assert_eq!(a.rotation, c.rotation);
    }
    server.stop().await.unwrap();
}

#[derive(serde::Deserialize)]
struct Vectors {
    fps: f64,
    model: String,
    signals: Vec<Signal>,
}
#[derive(serde::Deserialize)]
struct Signal {
    name: String,
    samples_s16: Vec<i16>,
    frames: u64,
    columns: Columns,
    expected: Vec<Expected>,
}
#[derive(serde::Deserialize)]
struct Columns {
    first: i64,
    values: Vec<Vec<f32>>,
}
#[derive(serde::Deserialize)]
struct Expected {
    rotation: Vec<f32>,
    expression: Vec<f32>,
}

fn vectors() -> Vectors {
    let text = std::fs::read_to_string(default_model_dir().join("test_vectors.json"))
        .expect("models/default/test_vectors.json (made by the training pipeline)");
    serde_json::from_str(&text).unwrap()
}

/// The test vectors of every shipped model (the default and the look-ahead model).
fn shipped_vectors() -> Vec<Vectors> {
    let mut out: Vec<Vectors> = vec![];
    for entry in std::fs::read_dir(repo_root().join("models")).unwrap() {
        let path = entry.unwrap().path().join("test_vectors.json");
        if path.exists() {
            out.push(serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap());
        }
    }
    assert!(
        out.iter().any(|v| v.model == "default"),
        "models/default has test vectors"
    );
    out
}

#[test]
fn columns_match_the_training_code() {
    use facestream_server::dsp::stft::{ColumnStream, StftPlan};
    use facestream_server::model::Manifest;
    let manifest = Manifest::read(&default_model_dir()).unwrap();
    for s in vectors().signals {
        let samples: Vec<f32> = s
            .samples_s16
            .iter()
            .map(|&v| f32::from(v) / 32768.0)
            .collect();
        let mut stream = ColumnStream::new(
            StftPlan::new(manifest.scaling(), manifest.normalisation()),
            s.columns.first,
        );
        stream.push(&samples);
        let last = s.columns.first + s.columns.values.len() as i64 - 1;
        let mut out = vec![];
        stream.take_columns(last, s.columns.first, &mut out);
        let mut worst = 0.0f32;
        for (c, want) in s.columns.values.iter().enumerate() {
            for (b, w) in want.iter().enumerate() {
                worst = worst.max((out[c * 128 + b] - w).abs());
            }
        }
        assert!(
            worst < 1e-4,
            "{}: columns differ from features.py by {worst}",
            s.name
        );
    }
}

/// For each of `v`'s signals: its name and the worst difference between the frames the
/// server makes from it (over gRPC) and the reference's, after checking the frame count.
async fn worst_against_the_vectors(target: &str, v: &Vectors) -> Vec<(String, f64)> {
    let mut out = vec![];
    for s in &v.signals {
        let bytes: Vec<u8> = s.samples_s16.iter().flat_map(|x| x.to_le_bytes()).collect();
        let pcm = audio::Pcm {
            bytes,
            rate: 44_100,
            channels: 1,
        };
        let (r, frames) = collect(target, &pcm, false, false, &v.model).await;
        assert_eq!(r.error, None);
        assert_eq!(
            frames.len() as u64,
            s.frames,
            "{} {}: frame count",
            v.model,
            s.name
        );
        let mut worst = 0.0f64;
        for (f, e) in frames.iter().zip(&s.expected) {
            for (got, want) in f.weights.iter().zip(&e.expression) {
                worst = worst.max(f64::from((got - want).abs()));
            }
            for (got, want) in f.rotation.to_array()[1..].iter().zip(&e.rotation) {
                worst = worst.max((got - f64::from(*want)).abs());
            }
        }
        eprintln!(
            "{} {}: {} frames at {} fps, look-ahead {} ms, worst difference from onnxruntime {worst:.2e}",
            v.model, s.name, s.frames, v.fps, r.look_ahead_ms
        );
        out.push((s.name.clone(), worst));
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frames_match_the_training_test_vectors() {
    // The server as shipped, in f32: every model under models/, each chosen by name
    // (`--bf16 none`: the shipped models run in bfloat16 where the CPU has it, which
    // `bfloat16_models_stay_within_two_hundredths_of_the_test_vectors` holds to its bound).
    let models = repo_root().join("models");
    let server = TestServer::start(&["--models", models.to_str().unwrap(), "--bf16", "none"])
        .await
        .unwrap();
    for v in shipped_vectors() {
        for (name, worst) in worst_against_the_vectors(&server.grpc_target(), &v).await {
            assert!(
                worst < 1e-4,
                "{} {name}: frames differ from the reference by {worst}",
                v.model
            );
        }
    }
    server.stop().await.unwrap();
}

/// `--bf16` for every shipped model: on a CPU with AVX512-BF16 the frames stay within
/// 0.02 of the f32 reference (and differ from it: bfloat16 ran); on any other CPU the
/// server refuses the flag at start, saying why.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bfloat16_models_stay_within_two_hundredths_of_the_test_vectors() {
    use facestream_server::model::kernel::{self, Isa};
    let models = repo_root().join("models");
    let shipped = shipped_vectors();
    let names = shipped
        .iter()
        .map(|v| v.model.as_str())
        .collect::<Vec<_>>()
        .join(",");
    let args = ["--models", models.to_str().unwrap(), "--bf16", &names];
    let dir = tempdir("bf16");
    let wav = espeak_wav(&dir, "Bring the map.", 16_000).unwrap();
    let refusal = |kernel: &str| {
        let out = std::process::Command::new(binary("facestream-server"))
            .arg("animate")
            .arg(&wav)
            .args([
                "-o",
                dir.join("f.json").to_str().unwrap(),
                "--kernel",
                kernel,
            ])
            .args(args)
            .output()
            .unwrap();
        assert!(!out.status.success(), "--kernel {kernel} took --bf16");
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(
            err.contains("--bf16 needs the kernel's avx512 path"),
            "{err}"
        );
    };
    // The portable path has no bfloat16 on any CPU.
    refusal("portable");
    if !(Isa::Avx512.available() && kernel::bf16_available()) {
        eprintln!("this CPU has no AVX512-BF16: testing that --bf16 is refused");
        refusal("auto");
        return;
    }
    eprintln!("this CPU has AVX512-BF16: testing the bfloat16 frames");
    // `auto` (the default, named so that the suite's rerun with FACESTREAM_KERNEL=off
    // tests it too): the shipped models record bfloat16 in their manifests, so they run
    // in it; a copy of the default without that record stays in f32.
    let plain = dir.join("f32-only");
    std::fs::create_dir_all(&plain).unwrap();
    for f in ["column.onnx", "frame.onnx", "window.onnx"] {
        std::fs::copy(default_model_dir().join(f), plain.join(f)).unwrap();
    }
    let mut manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(default_model_dir().join("manifest.json")).unwrap(),
    )
    .unwrap();
    assert!(
        manifest["reduced_precision"]["bf16"].is_object(),
        "the default model records that bfloat16 holds for it"
    );
    manifest["name"] = "f32-only".into();
    manifest
        .as_object_mut()
        .unwrap()
        .remove("reduced_precision");
    std::fs::write(plain.join("manifest.json"), manifest.to_string()).unwrap();
    let served = format!("{},{}", models.display(), plain.display());
    // A child process: its start-up log is what an operator reads.
    let server =
        ChildServer::spawn(&["--models", &served, "--bf16", "auto", "--kernel", "avx512"]).unwrap();
    let target = format!("grpc://{}", server.grpc);
    // The start-up log says which models run in bfloat16: the two shipped ones.
    let log = server.log.lock().unwrap().clone();
    let loaded: Vec<&String> = log.iter().filter(|l| l.contains("model loaded")).collect();
    assert_eq!(loaded.len(), 3, "{log:#?}");
    for (folder, bf16) in [
        (models.join("default"), true),
        (models.join("lookahead"), true),
        (plain.clone(), false),
    ] {
        let line = loaded
            .iter()
            .find(|l| l.contains(&format!("{} ", folder.display())))
            .unwrap_or_else(|| panic!("no start-up line for {}: {loaded:#?}", folder.display()));
        assert_eq!(line.contains("avx512f bf16"), bf16, "{line}");
    }
    for v in &shipped {
        let worst = worst_against_the_vectors(&target, v).await;
        for (name, w) in &worst {
            assert!(*w < 0.02, "{} {name}: bfloat16 frames off by {w}", v.model);
        }
        assert!(
            worst.iter().any(|(_, w)| *w > 1e-5),
            "{}: frames as in f32, so bfloat16 did not run",
            v.model
        );
    }
    let plain_vectors = Vectors {
        model: "f32-only".into(),
        ..vectors()
    };
    for (name, w) in worst_against_the_vectors(&target, &plain_vectors).await {
        assert!(w < 1e-4, "f32-only {name}: off by {w}: it ran in bfloat16");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn split_and_window_models_give_the_same_frames() {
    let dir = tempdir("window");
    let window = window_only_model(&dir).unwrap();
    let models = format!("{},{}", default_model_dir().display(), window.display());
    // In f32: the window graph runs in tract, never in bfloat16.
    let server = TestServer::start(&["--models", &models, "--bf16", "none"])
        .await
        .unwrap();
    let wav = espeak_wav(&dir, "Rice is often served in round bowls.", 16_000).unwrap();
    let pcm = audio::read(&wav, None).unwrap();
    let (ra, fa) = collect(&server.grpc_target(), &pcm, false, false, "default").await;
    let (rb, fb) = collect(&server.grpc_target(), &pcm, false, false, "window-only").await;
    check_frames(&ra, &fa, &pcm);
    check_frames(&rb, &fb, &pcm);
    let mut worst = 0.0f32;
    for (a, b) in fa.iter().zip(&fb) {
        for (x, y) in a.weights.iter().zip(b.weights.iter()) {
            worst = worst.max((x - y).abs());
        }
    }
    eprintln!(
        "split vs window: worst weight difference {worst:.2e} over {} frames",
        fa.len()
    );
    assert!(worst < 1e-5, "split and window paths differ by {worst}");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_look_ahead_model_is_chosen_by_name_and_keeps_the_frame_count() {
    let dir = tempdir("lookahead");
    let look = look_ahead_model(&dir, 3_840).unwrap();
    let models = format!("{},{}", default_model_dir().display(), look.display());
    let server = TestServer::start(&["--models", &models]).await.unwrap();
    let wav = espeak_wav(&dir, "My mother bought plums.", 16_000).unwrap();
    let pcm = audio::read(&wav, None).unwrap();
    let (rd, fd) = collect(&server.grpc_target(), &pcm, false, false, "").await;
    let (rg, fg) = collect(&server.grpc_target(), &pcm, false, false, "look-ahead-test").await;
    let (rw, fw) = collect(&server.ws_target(), &pcm, false, false, "look-ahead-test").await;
    for (r, f) in [(&rd, &fd), (&rg, &fg), (&rw, &fw)] {
        check_frames(r, f, &pcm);
    }
    assert_eq!(
        rd.look_ahead_ms, 0.0,
        "the default model looks no further than the frame"
    );
    for r in [&rg, &rw] {
        assert!(
            (r.look_ahead_ms - 3_840.0 / 44.1).abs() < 1e-9,
            "look_ahead_ms {}",
            r.look_ahead_ms
        );
    }
    for (a, b) in fg.iter().zip(&fw) {
        assert_eq!(a.weights, b.weights, "gRPC vs WebSocket, frame {}", a.index);
    }
    // Same graphs, windows 87 ms later: the frames must differ where the sound changes.
    let moved = fd
        .iter()
        .zip(&fg)
        .filter(|(a, b)| {
            a.weights
                .iter()
                .zip(b.weights.iter())
                .any(|(x, y)| (x - y).abs() > 1e-3)
        })
        .count();
    let (_, body) = http_get(server.http, "/v1/models").await.unwrap();
    let listed: serde_json::Value = serde_json::from_str(&body).unwrap();
    let ahead: HashMap<String, f64> = listed["models"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| {
            (
                m["name"].as_str().unwrap().to_owned(),
                m["look_ahead_ms"].as_f64().unwrap(),
            )
        })
        .collect();
    assert_eq!(ahead["default"], 0.0);
    assert!(
        (ahead["look-ahead-test"] - 3_840.0 / 44.1).abs() < 1e-9,
        "/v1/models: {listed}"
    );
    assert!(
        moved > fd.len() / 2,
        "only {moved} of {} frames changed with the look-ahead",
        fd.len()
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn http_endpoints_and_metrics() {
    let server = TestServer::start(&[]).await.unwrap();
    let pcm = audio::speech_like(16_000, 1.0, 3);
    let (r, _) = collect(&server.ws_target(), &pcm, false, false, "").await;
    assert_eq!(r.error, None);
    let (st, body) = http_get(server.http, "/healthz").await.unwrap();
    assert_eq!((st, body.trim()), (200, "ok"));
    let (st, _) = http_get(server.http, "/readyz").await.unwrap();
    assert_eq!(st, 200);
    let (st, body) = http_get(server.http, "/v1/models").await.unwrap();
    assert_eq!(st, 200);
    let models: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(models["default_model"], "default");
    assert_eq!(
        models["models"][0]["channels"].as_array().unwrap().len(),
        46
    );
    // What runs the default model's graphs, as the start-up log says it: the kernel's
    // path, in bfloat16 where the CPU has it (its manifest records that it holds).
    let runs = models["models"][0]["convolutions"].as_str().unwrap();
    if std::env::var("FACESTREAM_KERNEL").as_deref() == Ok("off") {
        assert_eq!(runs, "library");
    } else {
        use facestream_server::model::kernel::{self, Isa};
        let isa = kernel::isa();
        assert!(
            runs.starts_with(&format!("facestream {}", isa.name())),
            "{runs}"
        );
        let bf16 = isa == Isa::Avx512 && kernel::bf16_available();
        assert_eq!(runs.contains(" bf16 "), bf16, "{runs}");
    }
    let (st, body) = http_get(server.http, "/metrics").await.unwrap();
    assert_eq!(st, 200);
    // Parse the exposition format: every sample line is `name{labels} value`.
    let mut families: HashMap<String, usize> = HashMap::new();
    for line in body
        .lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
    {
        let (name, value) = line
            .rsplit_once(' ')
            .unwrap_or_else(|| panic!("bad metrics line {line:?}"));
        value
            .parse::<f64>()
            .unwrap_or_else(|_| panic!("bad value in {line:?}"));
        let family = name.split('{').next().unwrap().to_owned();
        *families.entry(family).or_default() += 1;
    }
    for want in [
        "facestream_frame_latency_seconds_bucket",
        "facestream_frame_latency_seconds_count",
        "facestream_inference_seconds_bucket",
        "facestream_batch_size_bucket",
        "facestream_sessions_total",
        "facestream_frames_total",
        "facestream_audio_seconds_total",
        "facestream_active_sessions",
    ] {
        assert!(
            families.contains_key(want),
            "/metrics lacks {want}; has {:?}",
            families.keys()
        );
    }
    assert!(body.contains("transport=\"websocket\""));
    assert!(!body.contains("session_id"), "no per-session labels");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_health_and_model_list() {
    use facestream_proto::v1 as pb;
    use tonic_health::pb::{health_client::HealthClient, HealthCheckRequest};
    let server = TestServer::start(&[]).await.unwrap();
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", server.grpc))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = HealthClient::new(channel);
    let r = health
        .check(HealthCheckRequest {
            service: "facestream.v1.FaceAnimation".into(),
        })
        .await
        .unwrap();
    assert_eq!(r.into_inner().status, 1, "SERVING");
    let mut c =
        pb::face_animation_client::FaceAnimationClient::connect(format!("http://{}", server.grpc))
            .await
            .unwrap();
    let list = c
        .list_models(pb::ListModelsRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(list.default_model, "default");
    assert!(list.models[0].split);
    assert_eq!(list.models[0].state_size, 256);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn smoothing_is_an_exponential_average_of_the_raw_frames() {
    let server = TestServer::start(&[]).await.unwrap();
    let pcm = audio::speech_like(16_000, 2.0, 9);
    let run = |smoothing: f32| {
        let target = server.grpc_target();
        let pcm = pcm.clone();
        async move {
            let mut cfg = config(&pcm, false);
            cfg.smoothing = smoothing;
            let opts = SessionOptions {
                target: target.parse().unwrap(),
                config: cfg,
                chunk_ms: 20.0,
                realtime: false,
                others: vec![],
                max_reconnects: 0,
                drop_after: None,
            };
            let mut frames = vec![];
            let r = session::run(&opts, &pcm, |f, _| frames.push(f.clone())).await;
            assert_eq!(r.error, None);
            frames
        }
    };
    let raw = run(0.0).await;
    let smooth = run(0.8).await;
    assert_eq!(raw.len(), smooth.len());
    // y0 = x0; y_t = a y_(t-1) + (1 - a) x_t: no look-ahead, nothing but the past.
    let mut y = raw[0].weights.to_vec();
    assert_eq!(smooth[0].weights.as_ref(), y.as_slice());
    for (r, s) in raw.iter().zip(&smooth).skip(1) {
        for (yi, xi) in y.iter_mut().zip(r.weights.iter()) {
            *yi = 0.8 * *yi + 0.2 * xi;
        }
        for (a, b) in s.weights.iter().zip(&y) {
            assert!((a - b).abs() < 1e-6, "frame {}: {a} vs {b}", s.index);
        }
        let n: f64 = s.rotation.to_array().iter().map(|v| v * v).sum::<f64>();
        assert!((n - 1.0).abs() < 1e-9);
    }
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn onnxruntime_and_tract_without_the_kernel_give_the_kernels_frames() {
    let dir = tempdir("ort");
    let dylib = ort_dylib().unwrap();
    let dylib = dylib.to_str().unwrap();
    // The kernel in f32, against the libraries' f32.
    let tract = TestServer::start(&["--kernel", "auto", "--bf16", "none"])
        .await
        .unwrap();
    let tract_off = TestServer::start(&["--kernel", "off"]).await.unwrap();
    let ort = TestServer::start(&["--backend", "ort", "--ort-dylib", dylib])
        .await
        .unwrap();
    let ort_window =
        TestServer::start(&["--backend", "ort", "--ort-dylib", dylib, "--force-window"])
            .await
            .unwrap();
    let wav = espeak_wav(&dir, "The birch canoe slid on the smooth planks.", 22_050).unwrap();
    let pcm = audio::read(&wav, None).unwrap();
    let (ra, fa) = collect(&tract.grpc_target(), &pcm, false, false, "").await;
    check_frames(&ra, &fa, &pcm);
    for (what, server) in [
        ("onnxruntime, split", &ort),
        ("onnxruntime, window", &ort_window),
        ("tract, --kernel off", &tract_off),
    ] {
        let (rb, fb) = collect(&server.grpc_target(), &pcm, false, false, "").await;
        check_frames(&rb, &fb, &pcm);
        let mut worst = 0.0f64;
        for (a, b) in fa.iter().zip(&fb) {
            for (x, y) in a.weights.iter().zip(b.weights.iter()) {
                worst = worst.max(f64::from((x - y).abs()));
            }
            for (x, y) in a.rotation.to_array().iter().zip(&b.rotation.to_array()) {
                worst = worst.max((x - y).abs());
            }
        }
        eprintln!(
            "kernel vs {what}: worst difference {worst:.2e} over {} frames",
            fa.len()
        );
        assert!(
            worst < 1e-5,
            "{what} differs from the kernel's frames by {worst}"
        );
    }
    for s in [tract, tract_off, ort, ort_window] {
        s.stop().await.unwrap();
    }
}

#[tokio::test]
async fn a_missing_onnxruntime_library_is_a_clear_start_up_error() {
    let e = TestServer::start(&["--backend", "ort"])
        .await
        .err()
        .unwrap();
    assert!(
        format!("{e:#}").contains("--backend ort needs --ort-dylib"),
        "{e:#}"
    );
    let e = TestServer::start(&[
        "--backend",
        "ort",
        "--ort-dylib",
        "/nonexistent/libonnxruntime.so",
    ])
    .await
    .err()
    .unwrap();
    assert!(
        format!("{e:#}").contains("/nonexistent/libonnxruntime.so is not a file"),
        "{e:#}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_demo_page_is_served_and_can_be_turned_off() {
    let server = TestServer::start(&[]).await.unwrap();
    let (status, body) = http_get(server.http, "/").await.unwrap();
    assert_eq!(status, 200);
    assert!(body.contains("<title>facestream") && body.contains("/demo/app.js"));
    for path in [
        "/demo/app.js",
        "/demo/capture-worklet.js",
        "/demo/vendor/three.min.js",
        "/demo/vendor/THREE-LICENSE",
    ] {
        let (status, body) = http_get(server.http, path).await.unwrap();
        assert_eq!(status, 200, "{path}");
        assert!(!body.is_empty(), "{path}");
    }
    server.stop().await.unwrap();
    let server = TestServer::start(&["--no-demo"]).await.unwrap();
    assert_eq!(http_get(server.http, "/").await.unwrap().0, 404);
    assert_eq!(http_get(server.http, "/demo/app.js").await.unwrap().0, 404);
    assert_eq!(http_get(server.http, "/healthz").await.unwrap().0, 200);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_can_live_apart_and_browser_origins_can_be_limited() {
    let server = TestServer::start(&[
        "--metrics-addr",
        "127.0.0.1:0",
        "--allowed-origins",
        "https://app.example.com,http://localhost:3000",
    ])
    .await
    .unwrap();
    assert_eq!(http_get(server.http, "/metrics").await.unwrap().0, 404);
    let (status, body) = http_get(server.metrics.unwrap(), "/metrics").await.unwrap();
    assert_eq!(status, 200);
    assert!(
        body.contains("facestream_active_sessions") || body.contains("# TYPE"),
        "{body}"
    );
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let upgrade = |origin: Option<&'static str>| {
        let url = server.ws_target();
        async move {
            let mut req = url.into_client_request().unwrap();
            if let Some(o) = origin {
                req.headers_mut().insert("origin", o.parse().unwrap());
            }
            match tokio_tungstenite::connect_async(req).await {
                Ok(_) => 101,
                Err(tokio_tungstenite::tungstenite::Error::Http(r)) => r.status().as_u16(),
                Err(e) => panic!("{e}"),
            }
        }
    };
    assert_eq!(upgrade(Some("https://app.example.com")).await, 101);
    assert_eq!(upgrade(Some("http://localhost:3000")).await, 101);
    assert_eq!(upgrade(Some("https://evil.example.net")).await, 403);
    assert_eq!(
        upgrade(None).await,
        101,
        "no Origin: not a browser, not limited"
    );
    server.stop().await.unwrap();
}
