//! Output for the avatars people have: ARKit-52 retargeting, head angles, per-session
//! output controls and their mid-session update, against a real server on 127.0.0.1:0.

use facestream_client::audio;
use facestream_client::conn::Frame;
use facestream_client::session::{self, SessionOptions};
use facestream_proto::v1 as pb;
use facestream_server::rig::{RigMap, ARKIT_52};
use facestream_tests::*;
use tokio_tungstenite::tungstenite::Message;

async fn frames(
    target: &str,
    pcm: &audio::Pcm,
    arkit: bool,
    protobuf: bool,
) -> (session::SessionResult, Vec<Frame>) {
    let mut config = client_config(pcm.rate);
    config.arkit52 = arkit;
    config.protobuf_frames = protobuf;
    let opts = SessionOptions {
        target: target.parse().unwrap(),
        config,
        chunk_ms: 20.0,
        realtime: false,
        others: vec![],
        max_reconnects: 0,
        drop_after: None,
    };
    let mut out = vec![];
    let r = session::run(&opts, pcm, |f, _| out.push(f.clone())).await;
    assert_eq!(r.error, None);
    (r, out)
}

/// Mono s16 PCM as floats in [-1, 1).
fn samples_of(pcm: &audio::Pcm) -> Vec<f32> {
    pcm.bytes
        .chunks_exact(2)
        .map(|b| f32::from(i16::from_le_bytes([b[0], b[1]])) / 32768.0)
        .collect()
}

fn fw_channels() -> Vec<String> {
    let m: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(default_model_dir().join("manifest.json")).unwrap(),
    )
    .unwrap();
    serde_json::from_value(m["outputs"]["expression"]["channels"].clone()).unwrap()
}

/// Ry(yaw) · Rx(pitch) · Rz(roll) applied to `v`.
fn rotate_by_angles([yaw, pitch, roll]: [f64; 3], v: [f64; 3]) -> [f64; 3] {
    let (cz, sz) = (roll.cos(), roll.sin());
    let v = [cz * v[0] - sz * v[1], sz * v[0] + cz * v[1], v[2]];
    let (cx, sx) = (pitch.cos(), pitch.sin());
    let v = [v[0], cx * v[1] - sx * v[2], sx * v[1] + cx * v[2]];
    let (cy, sy) = (yaw.cos(), yaw.sin());
    [cy * v[0] + sy * v[2], v[1], -sy * v[0] + cy * v[2]]
}

/// `v` rotated by the unit quaternion (w, x, y, z).
fn rotate_by_quaternion(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    let [w, x, y, z] = q;
    let u = [x, y, z];
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let t = cross(u, v).map(|c| 2.0 * c);
    let c = cross(u, t);
    [0, 1, 2].map(|i| v[i] + w * t[i] + c[i])
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn arkit_sessions_get_52_retargeted_weights_and_head_angles_on_both_transports() {
    let dir = tempdir("arkit");
    let wav = espeak_wav(&dir, "Bob may pour the blue water.", 16_000).unwrap();
    let pcm = audio::read(&wav, None).unwrap();
    let server = TestServer::start(&[]).await.unwrap();
    let (rf, fw) = frames(&server.grpc_target(), &pcm, false, false).await;
    let (rg, grpc) = frames(&server.grpc_target(), &pcm, true, false).await;
    let (rj, json) = frames(&server.ws_target(), &pcm, true, false).await;
    let (rp, proto) = frames(&server.ws_target(), &pcm, true, true).await;
    assert_eq!(rf.channels, fw_channels());
    for r in [&rg, &rj, &rp] {
        assert_eq!(
            r.channels, ARKIT_52,
            "SessionStarted.channels are ARKit's, in order"
        );
        assert_eq!(
            r.indices.len(),
            fw.len(),
            "the rig does not change the frame count"
        );
    }
    let src = fw_channels();
    // The default model's own map (its articulators' gains), as the server loads it.
    let own = default_model_dir().join("rigs").join("arkit52.map");
    let map = RigMap::parse(
        &std::fs::read_to_string(&own).unwrap(),
        &own.display().to_string(),
        &src,
    )
    .unwrap();
    let s = |n: &str| src.iter().position(|c| c == n).unwrap();
    let a = |n: &str| ARKIT_52.iter().position(|c| *c == n).unwrap();
    let mut jaw_max = 0.0f32;
    for (((f, g), j), p) in fw.iter().zip(&grpc).zip(&json).zip(&proto) {
        assert_eq!(g.weights.len(), 52);
        assert_eq!(
            g.weights, j.weights,
            "gRPC vs WebSocket JSON, frame {}",
            g.index
        );
        assert_eq!(
            g.weights, p.weights,
            "gRPC vs WebSocket protobuf, frame {}",
            g.index
        );
        assert!(g.weights.iter().all(|w| (0.0..=1.0).contains(w)));
        // The served ARKit frame is the model's map of the served FaceWarehouse frame.
        let mut want = Vec::new();
        map.apply(&f.weights, &mut want);
        assert_eq!(g.weights, want, "frame {}", g.index);
        assert!(
            g.weights[a("mouthClose")] <= g.weights[a("jawOpen")],
            "frame {}: mouthClose closes the lips over the open jaw, so never past it",
            g.index
        );
        // Where ARKit and FaceWarehouse mean the same, the map reads one to one.
        for (arkit, fwname) in [
            ("eyeBlinkLeft", "EyeBlink_L"),
            ("eyeBlinkRight", "EyeBlink_R"),
            ("mouthSmileRight", "MouthSmile_R"),
            ("browInnerUp", "BrowsU_C"),
        ] {
            assert_eq!(
                g.weights[a(arkit)],
                f.weights[s(fwname)],
                "{arkit} of frame {}",
                g.index
            );
        }
        for unmapped in ["cheekPuff", "noseSneerLeft", "tongueOut"] {
            assert_eq!(g.weights[a(unmapped)], 0.0);
        }
        assert_eq!(g.rotation, f.rotation, "the rig leaves the head alone");
        jaw_max = jaw_max.max(g.weights[a("jawOpen")]);
        // The angles are the quaternion's rotation, on every transport.
        for fr in [g, j, p] {
            for v in [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]] {
                let (x, y) = (
                    rotate_by_angles(fr.head_angles.to_array(), v),
                    rotate_by_quaternion(fr.rotation.to_array(), v),
                );
                for i in 0..3 {
                    assert!(
                        (x[i] - y[i]).abs() < 1e-6,
                        "frame {}: angles {:?} vs {:?}",
                        fr.index,
                        fr.head_angles,
                        fr.rotation
                    );
                }
            }
        }
    }
    assert!(jaw_max > 0.2, "speech opens the ARKit jaw: {jaw_max}");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn model_lists_show_the_rigs_and_the_unmapped_arkit_names() {
    let server = TestServer::start(&[]).await.unwrap();
    let mut client =
        pb::face_animation_client::FaceAnimationClient::connect(format!("http://{}", server.grpc))
            .await
            .unwrap();
    let list = client
        .list_models(pb::ListModelsRequest {})
        .await
        .unwrap()
        .into_inner();
    let rigs = &list.models[0].rigs;
    assert_eq!(rigs.len(), 2);
    assert_eq!(rigs[0].rig, pb::OutputRig::Facewarehouse46 as i32);
    assert_eq!(rigs[0].channels, fw_channels());
    assert!(rigs[0].unmapped.is_empty());
    assert_eq!(rigs[1].rig, pb::OutputRig::Arkit52 as i32);
    assert_eq!(rigs[1].channels, ARKIT_52);
    let unmapped = [
        "cheekPuff",
        "cheekSquintLeft",
        "cheekSquintRight",
        "noseSneerLeft",
        "noseSneerRight",
        "tongueOut",
    ];
    assert_eq!(rigs[1].unmapped, unmapped);
    let (status, body) = http_get(server.http, "/v1/models").await.unwrap();
    assert_eq!(status, 200);
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    let rigs = &v["models"][0]["rigs"];
    assert_eq!(rigs[1]["rig"], "arkit_52");
    assert_eq!(rigs[1]["channels"].as_array().unwrap().len(), 52);
    assert_eq!(rigs[1]["unmapped"], serde_json::json!(unmapped));
    server.stop().await.unwrap();
}

fn request(kind: pb::animate_request::Kind) -> pb::AnimateRequest {
    pb::AnimateRequest { kind: Some(kind) }
}

/// Weights of each frame of a gRPC session (ARKit rig) fed `first`, then `middle`, then
/// `second`, in 20 ms chunks.
async fn grpc_weights(
    server: &TestServer,
    pcm: &[f32],
    output: Option<pb::OutputControls>,
    middle: Option<pb::OutputUpdate>,
) -> Vec<Vec<f32>> {
    let mut reqs = vec![request(pb::animate_request::Kind::Config(
        pb::SessionConfig {
            sample_rate: 16_000,
            encoding: pb::AudioEncoding::PcmS16le as i32,
            rig: pb::OutputRig::Arkit52 as i32,
            output,
            ..Default::default()
        },
    ))];
    let chunks: Vec<&[f32]> = pcm.chunks(320).collect();
    let half = chunks.len() / 2;
    for (i, c) in chunks.iter().enumerate() {
        if i == half {
            if let Some(u) = middle.clone() {
                reqs.push(request(pb::animate_request::Kind::Update(u)));
            }
        }
        reqs.push(audio_request(s16_bytes(c)));
    }
    reqs.push(end_request());
    let (resp, status) = grpc_raw(server.grpc, reqs).await.unwrap();
    assert!(status.is_none(), "{status:?}");
    resp.into_iter()
        .filter_map(|r| match r.kind {
            Some(pb::animate_response::Kind::Frame(f)) => Some(f.weights),
            _ => None,
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn output_controls_scale_offset_clamp_and_change_mid_session() {
    let server = TestServer::start(&[]).await.unwrap();
    let pcm = audio::speech_like(16_000, 3.0, 5);
    let samples = samples_of(&pcm);
    let a = |n: &str| ARKIT_52.iter().position(|c| *c == n).unwrap();
    let reference = grpc_weights(&server, &samples, None, None).await;
    let update = pb::OutputUpdate {
        output: Some(output_controls(
            &[("mouthClose", 0.5), ("jawOpen", 3.0)],
            &[("cheekPuff", -0.2)],
            Some(false),
        )),
        smoothing: None,
    };
    let got = grpc_weights(
        &server,
        &samples,
        Some(output_controls(
            &[("jawOpen", 2.0)],
            &[("eyeBlinkLeft", 0.1)],
            None,
        )),
        Some(update),
    )
    .await;
    assert_eq!(got.len(), reference.len());
    // Before the update: the config's controls, clamped; after: the update's, whole (the
    // config's jawOpen factor and blink offset are gone), unclamped.
    let before = |r: &[f32], g: &[f32]| {
        (0..52).all(|i| {
            let want = match ARKIT_52[i] {
                "jawOpen" => (r[i] * 2.0).clamp(0.0, 1.0),
                "eyeBlinkLeft" => (r[i] + 0.1).clamp(0.0, 1.0),
                _ => r[i],
            };
            (g[i] - want).abs() < 1e-6
        })
    };
    let after = |r: &[f32], g: &[f32]| {
        (0..52).all(|i| {
            let want = match ARKIT_52[i] {
                "mouthClose" => r[i] * 0.5,
                "jawOpen" => r[i] * 3.0,
                "cheekPuff" => r[i] - 0.2,
                _ => r[i],
            };
            (g[i] - want).abs() < 1e-6
        })
    };
    let switch = got
        .iter()
        .zip(&reference)
        .position(|(g, r)| !before(r, g))
        .expect("the update changed the frames");
    for (t, (g, r)) in got.iter().zip(&reference).enumerate().skip(switch) {
        assert!(after(r, g), "frame {t} after the update at {switch}");
    }
    // The update came after half the audio: it rules from about that frame on.
    let half_frames = (reference.len() / 2) as i64;
    assert!(
        (switch as i64 - half_frames).abs() <= 3,
        "switch at {switch}, half at {half_frames}"
    );
    assert!(
        got[switch..]
            .iter()
            .all(|g| (g[a("cheekPuff")] + 0.2).abs() < 1e-6),
        "unclamped: below 0"
    );
    assert!(
        reference[..switch].iter().any(|r| r[a("jawOpen")] > 0.05),
        "the jaw moves before the update, so the factor was seen"
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websocket_json_updates_change_smoothing_and_controls() {
    let server = TestServer::start(&[]).await.unwrap();
    let pcm = audio::speech_like(16_000, 2.0, 3);
    let chunks: Vec<Message> = samples_of(&pcm)
        .chunks(320)
        .map(|c| Message::binary(s16_bytes(c)))
        .collect();
    let half = chunks.len() / 2;
    let config = Message::text(
        r#"{"type":"config","sample_rate":16000,"encoding":"pcm_s16le","rig":"arkit_52"}"#,
    );
    let run = |update: Option<&str>| {
        let mut msgs = vec![config.clone()];
        msgs.extend(chunks[..half].iter().cloned());
        if let Some(u) = update {
            msgs.push(Message::text(u.to_owned()));
        }
        msgs.extend(chunks[half..].iter().cloned());
        msgs.push(Message::text(r#"{"type":"end"}"#));
        let url = server.ws_target();
        async move {
            let (texts, close) = ws_raw(&url, msgs).await.unwrap();
            assert_eq!(close, Some(1000), "{:?}", texts.last());
            texts
                .iter()
                .map(|t| serde_json::from_str::<serde_json::Value>(t).unwrap())
                .filter(|v| v["type"] == "frame")
                .map(|v| serde_json::from_value::<Vec<f32>>(v["weights"].clone()).unwrap())
                .collect::<Vec<_>>()
        }
    };
    let plain = run(None).await;
    let changed = run(Some(
        r#"{"type":"update","smoothing":0.9,"output":{"offsets":{"tongueOut":0.3}}}"#,
    ))
    .await;
    assert_eq!(plain.len(), changed.len());
    let t = ARKIT_52.iter().position(|c| *c == "tongueOut").unwrap();
    let switch = changed
        .iter()
        .position(|w| w[t] != 0.0)
        .expect("the offset shows");
    assert_eq!(
        changed[..switch],
        plain[..switch],
        "frames before the update are untouched"
    );
    assert!(changed[switch..].iter().all(|w| (w[t] - 0.3).abs() < 1e-6));
    // Smoothing 0.9 from the switch on: the smoothed jaw moves far less frame to frame.
    let j = ARKIT_52.iter().position(|c| *c == "jawOpen").unwrap();
    let motion = |f: &[Vec<f32>]| f.windows(2).map(|w| (w[1][j] - w[0][j]).abs()).sum::<f32>();
    assert!(
        motion(&changed[switch..]) < 0.5 * motion(&plain[switch..]),
        "smoothing: {} vs {}",
        motion(&changed[switch..]),
        motion(&plain[switch..])
    );
    server.stop().await.unwrap();
}

#[tokio::test]
async fn a_bad_rig_map_in_a_model_folder_stops_the_server_naming_the_line() {
    let dir = tempdir("badmap");
    let model = dir.join("m");
    std::fs::create_dir_all(model.join("rigs")).unwrap();
    for f in ["manifest.json", "column.onnx", "frame.onnx", "window.onnx"] {
        std::fs::copy(default_model_dir().join(f), model.join(f)).unwrap();
    }
    let map = model.join("rigs").join("arkit52.map");
    std::fs::write(
        &map,
        "# ours\njawOpen = JawOpen\nmouthClose = 4.5 * LipsTogether\n",
    )
    .unwrap();
    let err = TestServer::start(&["--models", model.to_str().unwrap()])
        .await
        .err()
        .map(|e| format!("{e:#}"))
        .expect("the server refuses to start");
    assert!(
        err.contains("arkit52.map:3: mouthClose: the number 4.5 is past 4"),
        "{err}"
    );
    // A good map of the folder's own replaces the built-in one.
    std::fs::write(&map, "jawOpen = 0.5 * JawOpen\n").unwrap();
    let server = TestServer::start(&["--models", model.to_str().unwrap()])
        .await
        .unwrap();
    let pcm = audio::speech_like(16_000, 1.0, 2);
    let (r, f) = frames(&server.grpc_target(), &pcm, true, false).await;
    assert_eq!(r.channels.len(), 52);
    let (_, fw) = frames(&server.grpc_target(), &pcm, false, false).await;
    let jaw = fw_channels().iter().position(|c| c == "JawOpen").unwrap();
    for (a, b) in f.iter().zip(&fw) {
        assert!((a.weights[17] - 0.5 * b.weights[jaw]).abs() < 1e-6);
        assert!(
            a.weights.iter().filter(|&&w| w != 0.0).count() <= 1,
            "only jawOpen is mapped"
        );
    }
    server.stop().await.unwrap();
}
