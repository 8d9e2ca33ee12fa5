//! The Audio2Face-3D-compatible endpoint end to end: a whole clip through
//! `A2FControllerService/ProcessAudioStream` on a real server, compared with the same
//! audio through facestream's own API.

use std::time::Duration;

use facestream_client::audio;
use facestream_proto::a2f::{audio as a2f_audio, controller, messages};
use facestream_proto::v1 as pb;
use facestream_server::rig::ARKIT_52;
use facestream_tests::*;
use messages::a2f3d_animation_data_stream::StreamPart as Out;
use messages::audio_with_emotion_stream::StreamPart as In;
use tokio::sync::mpsc;

fn header(
    rate: u32,
    bits: u32,
    params: Option<messages::BlendShapeParameters>,
) -> messages::AudioWithEmotionStream {
    messages::AudioWithEmotionStream {
        stream_part: Some(In::AudioStreamHeader(
            messages::AudioWithEmotionStreamHeader {
                audio_header: Some(a2f_audio::AudioHeader {
                    audio_format: 0,
                    channel_count: 1,
                    samples_per_second: rate,
                    bits_per_sample: bits,
                }),
                blendshape_params: params,
                ..Default::default()
            },
        )),
    }
}

fn chunk(pcm: &[u8], emotions: bool) -> messages::AudioWithEmotionStream {
    messages::AudioWithEmotionStream {
        stream_part: Some(In::AudioWithEmotion(messages::AudioWithEmotion {
            audio_buffer: pcm.to_vec(),
            emotions: if emotions {
                vec![messages::EmotionWithTimeCode {
                    time_code: 0.0,
                    emotion: [("joy".to_owned(), 0.5)].into(),
                }]
            } else {
                vec![]
            },
        })),
    }
}

fn end() -> messages::AudioWithEmotionStream {
    messages::AudioWithEmotionStream {
        stream_part: Some(In::EndOfAudio(Default::default())),
    }
}

/// Sends `requests` and, like NVIDIA's client, never half-closes: the request stream
/// stays open until the server has ended the call. Returns the parts and the final
/// status (None: OK).
async fn process(
    addr: std::net::SocketAddr,
    requests: Vec<messages::AudioWithEmotionStream>,
) -> (Vec<Out>, Option<tonic::Status>) {
    let mut client =
        controller::a2f_controller_service_client::A2fControllerServiceClient::connect(format!(
            "http://{addr}"
        ))
        .await
        .unwrap();
    let (tx, rx) = mpsc::channel(1024);
    for r in requests {
        tx.send(r).await.unwrap();
    }
    let mut stream = client
        .process_audio_stream(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let mut out = vec![];
    let status = loop {
        match tokio::time::timeout(Duration::from_secs(30), stream.message())
            .await
            .expect("the server ends the call by itself")
        {
            Ok(Some(m)) => out.push(m.stream_part.unwrap()),
            Ok(None) => break None,
            Err(s) => break Some(s),
        }
    };
    drop(tx);
    (out, status)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_whole_clip_through_the_a2f_endpoint_matches_the_arkit_session() {
    let dir = tempdir("a2f");
    let wav = espeak_wav(&dir, "Please pass me the blue bowl of soup.", 16_000).unwrap();
    let pcm = audio::read(&wav, None).unwrap();
    let server = TestServer::start(&[]).await.unwrap();
    let mut reqs = vec![header(
        16_000,
        16,
        Some(messages::BlendShapeParameters {
            bs_weight_multipliers: [("MouthSmileLeft".to_owned(), 2.0)].into(),
            bs_weight_offsets: [("TongueOut".to_owned(), 0.05)].into(),
            enable_clamping_bs_weight: None,
        }),
    )];
    // Odd chunk sizes, as a client streaming a file would send.
    reqs.extend(pcm.bytes.chunks(2 * 1_777).map(|c| chunk(c, false)));
    reqs.push(end());
    let (parts, status) = process(server.grpc, reqs).await;
    assert!(status.is_none(), "{status:?}");

    // The reference: the same audio through facestream's own API, ARKit rig.
    let mut cfg = pb::SessionConfig {
        sample_rate: 16_000,
        encoding: pb::AudioEncoding::PcmS16le as i32,
        rig: pb::OutputRig::Arkit52 as i32,
        ..Default::default()
    };
    cfg.output = Some(pb::OutputControls {
        multipliers: [("mouthSmileLeft".to_owned(), 2.0)].into(),
        offsets: [("tongueOut".to_owned(), 0.05)].into(),
        clamp: None,
    });
    let mut reference = vec![pb::AnimateRequest {
        kind: Some(pb::animate_request::Kind::Config(cfg)),
    }];
    reference.extend(pcm.bytes.chunks(640).map(|c| audio_request(c.to_vec())));
    reference.push(end_request());
    let (resp, st) = grpc_raw(server.grpc, reference).await.unwrap();
    assert!(st.is_none());
    let frames: Vec<pb::Frame> = resp
        .into_iter()
        .filter_map(|r| match r.kind {
            Some(pb::animate_response::Kind::Frame(f)) => Some(f),
            _ => None,
        })
        .collect();

    let Out::AnimationDataStreamHeader(h) = &parts[0] else {
        panic!("header first: {:?}", parts[0])
    };
    let skel = h.skel_animation_header.as_ref().unwrap();
    let pascal: Vec<String> = ARKIT_52
        .iter()
        .map(|n| n[..1].to_uppercase() + &n[1..])
        .collect();
    assert_eq!(skel.blend_shapes, pascal);
    assert_eq!(skel.blend_shapes[17], "JawOpen");
    assert_eq!(skel.joints, ["Head"]);
    assert_eq!(h.audio_header.as_ref().unwrap().samples_per_second, 16_000);
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64();
    assert!((now - h.start_time_code_since_epoch).abs() < 60.0);

    let n = parts.len();
    assert!(
        matches!(&parts[n - 2], Out::Event(e) if e.event_type == messages::EventType::EndOfA2fAudioProcessing as i32)
    );
    assert!(
        matches!(&parts[n - 1], Out::Status(s) if s.code == 0),
        "{:?}",
        parts[n - 1]
    );
    let data: Vec<_> = parts[1..n - 2]
        .iter()
        .map(|p| match p {
            Out::AnimationData(d) => d,
            other => panic!("animation data between header and event: {other:?}"),
        })
        .collect();
    let anim: Vec<_> = data
        .iter()
        .filter_map(|d| d.skel_animation.as_ref())
        .collect();
    assert_eq!(anim.len(), frames.len(), "one animation_data per frame");
    assert_eq!(
        anim.len() as u64,
        ((pcm.frames() as f64 * 30.0 / 16_000.0) - 1e-9).ceil() as u64
    );
    for (t, (a, f)) in anim.iter().zip(&frames).enumerate() {
        let w = &a.blend_shape_weights[0];
        assert!(
            (w.time_code - t as f64 / 30.0).abs() < 1e-9,
            "time codes count frames"
        );
        assert_eq!(
            w.values, f.weights,
            "frame {t}: the same weights as the ARKit session"
        );
        let q = &a.rotations[0].values[0];
        let r = f.rotation.as_ref().unwrap();
        assert_eq!(
            (q.real, q.i, q.j, q.k),
            (r.w as f32, r.x as f32, r.y as f32, r.z as f32)
        );
        assert!(
            (w.values[51] - 0.05).abs() < 1e-6,
            "the header's TongueOut offset"
        );
    }
    // The audio comes back whole, in order, with its time codes.
    let mut echoed = vec![];
    for d in &data {
        if let Some(a) = &d.audio {
            assert!((a.time_code - (echoed.len() / 2) as f64 / 16_000.0).abs() < 1e-9);
            echoed.extend_from_slice(&a.audio_buffer);
        }
    }
    assert_eq!(echoed, pcm.bytes, "the input audio echoed back exactly");

    // Counted as transport "a2f" (the metrics are the test process's, shared with other
    // tests that run at the same time: at least this session).
    let (_, metrics) = http_get(server.http, "/metrics").await.unwrap();
    let completed = metrics
        .lines()
        .find(|l| {
            l.starts_with(r#"facestream_sessions_total{transport="a2f",outcome="completed"}"#)
        })
        .and_then(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .unwrap_or(0.0);
    assert!(completed >= 1.0, "{metrics}");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a2f_bad_headers_get_an_error_status_and_emotions_an_info() {
    let server = TestServer::start(&[]).await.unwrap();
    let pcm = audio::speech_like(16_000, 1.0, 4);
    for (reqs, want) in [
        (vec![header(16_000, 24, None)], "bits_per_sample 24"),
        (
            vec![chunk(&pcm.bytes[..640], false)],
            "audio before the audio_stream_header",
        ),
        (
            vec![header(
                16_000,
                16,
                Some(messages::BlendShapeParameters {
                    bs_weight_multipliers: [("Jaw".to_owned(), 1.0)].into(),
                    ..Default::default()
                }),
            )],
            "\"Jaw\" is neither one of the 52 names",
        ),
        (
            vec![header(4_000, 16, None)],
            "sample_rate 4000 Hz is out of range",
        ),
    ] {
        let (parts, status) = process(server.grpc, reqs).await;
        let status = status.expect("the call fails");
        assert_eq!(status.code(), tonic::Code::InvalidArgument);
        assert!(status.message().contains(want), "{}", status.message());
        assert!(
            matches!(parts.last(), Some(Out::Status(s)) if s.code == 3 && s.message.contains(want)),
            "{parts:?}"
        );
    }
    let mut with_emotions = vec![header(16_000, 16, None)];
    with_emotions.push(messages::AudioWithEmotionStream {
        stream_part: Some(In::AudioStreamHeader(Default::default())),
    });
    let (_, status) = process(server.grpc, with_emotions).await;
    assert!(status
        .unwrap()
        .message()
        .contains("a second audio_stream_header"));
    let mut h = header(16_000, 16, None);
    if let Some(In::AudioStreamHeader(x)) = &mut h.stream_part {
        x.emotion_params = Some(Default::default());
    }
    let (parts, status) = process(server.grpc, vec![h, chunk(&pcm.bytes, true), end()]).await;
    assert!(status.is_none(), "{status:?}");
    assert!(
        matches!(&parts[1], Out::Status(s) if s.code == 1 && s.message.contains("accepted and ignored") && s.message.contains("emotion_params")),
        "{:?}",
        parts[1]
    );
    assert!(
        matches!(parts.last(), Some(Out::Status(s)) if s.code == 0 && s.message.contains("emotions sent with the audio were ignored"))
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a2f_sessions_count_against_max_sessions() {
    let server = TestServer::start(&["--max-sessions", "1"]).await.unwrap();
    // One facestream session holds the only place (config sent, no end).
    let (tx, _held) = held_session(server.grpc, None).await;
    let (parts, status) = process(server.grpc, vec![header(16_000, 16, None), end()]).await;
    assert_eq!(status.unwrap().code(), tonic::Code::ResourceExhausted);
    assert!(matches!(parts.last(), Some(Out::Status(s)) if s.code == 3));
    drop(tx);
    server.stop().await.unwrap();
}
