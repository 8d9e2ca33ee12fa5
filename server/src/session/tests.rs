use std::sync::Arc;
use std::time::Instant;

use crate::dsp::{clock, pcm::Encoding, resample::ResamplerBank};
use crate::model::Model;
use crate::rig::{OutputControls, Rig};

use super::messages::FrameOut;
use super::pose::{head_angles, quaternion};
use super::state::Session;
use super::validate::Settings;
use crate::model::PlanOptions;

/// The default model's graphs with the given look-ahead in its manifest.
fn model_with_look_ahead(look_ahead: u64) -> Arc<Model> {
    let folder = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../models/default"));
    let mut model = Model::load(folder, &PlanOptions::default()).expect("the shipped model loads");
    model.manifest.look_ahead_samples = look_ahead;
    Arc::new(model)
}

fn session(model: Arc<Model>, bank: &ResamplerBank) -> Session {
    let settings = Settings {
        sample_rate: 44_100,
        encoding: Encoding::S16le,
        channels: 1,
        fps: 30.0,
        model: 0,
        smoothing: 0.0,
        rig: Rig::FaceWarehouse46,
        controls: OutputControls::identity(46),
        label: String::new(),
    };
    Session::new(settings, model, bank).unwrap()
}

#[test]
fn the_frames_kept_for_a_resume_are_the_last_ones_made() {
    let bank = ResamplerBank::new();
    let mut s = session(model_with_look_ahead(0), &bank);
    s.keep_recent(3);
    let pcm: Vec<u8> = (0..44_100)
        .flat_map(|i| ((i % 200) as i16 * 50).to_le_bytes())
        .collect();
    s.feed(&pcm).unwrap();
    let mut made = vec![];
    while s.frame_ready() {
        let step = s.begin_frame(Vec::new());
        made.push(s.finish_frame(step, Instant::now()));
    }
    assert!(made.len() > 3, "{} frames", made.len());
    let view = |f: &FrameOut| (f.index, f.weights.clone(), f.rotation);
    let kept: Vec<_> = s.recent.iter().map(view).collect();
    let last: Vec<_> = made[made.len() - 3..].iter().map(view).collect();
    assert_eq!(kept, last);
}

/// Feeds `total` samples of 44.1 kHz audio in chunks of `chunk`, then ends; returns,
/// for each frame, how many input samples had arrived when it became ready (`None`
/// for the frames only the end of audio released).
fn readiness(look_ahead: u64, total: usize, chunk: usize) -> Vec<Option<usize>> {
    let bank = ResamplerBank::new();
    let mut s = session(model_with_look_ahead(look_ahead), &bank);
    let mut ready_at = vec![];
    let mut fed = 0;
    let drain = |s: &mut Session, at: Option<usize>, ready_at: &mut Vec<Option<usize>>| {
        while s.frame_ready() {
            let step = s.begin_frame(Vec::new());
            s.finish_frame(step, Instant::now());
            ready_at.push(at);
        }
    };
    while fed < total {
        let n = chunk.min(total - fed);
        let pcm: Vec<u8> = (0..n)
            .flat_map(|i| (((fed + i) % 200) as i16 * 50).to_le_bytes())
            .collect();
        s.feed(&pcm).unwrap();
        fed += n;
        drain(&mut s, Some(fed), &mut ready_at);
    }
    s.end();
    drain(&mut s, None, &mut ready_at);
    assert_eq!(s.frames_made(), s.owed());
    ready_at
}

/// Ry(yaw) · Rx(pitch) · Rz(roll) as a quaternion (w, x, y, z).
fn from_angles([yaw, pitch, roll]: [f64; 3]) -> [f64; 4] {
    let mul = |a: [f64; 4], b: [f64; 4]| {
        [
            a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
            a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
            a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
            a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
        ]
    };
    let (y, p, r) = (yaw / 2.0, pitch / 2.0, roll / 2.0);
    let q = mul(
        mul([y.cos(), 0.0, y.sin(), 0.0], [p.cos(), p.sin(), 0.0, 0.0]),
        [r.cos(), 0.0, 0.0, r.sin()],
    );
    if q[0] < 0.0 {
        q.map(|v| -v)
    } else {
        q
    }
}

#[test]
fn head_angles_rebuild_the_quaternion_and_are_twice_the_vector_part_when_small() {
    for angles in [
        [0.3, -0.2, 0.1],
        [-1.2, 0.7, -0.4],
        [2.5, 0.1, 3.0],
        [0.0, 1.4, 0.0],
    ] {
        let got = head_angles(from_angles(angles));
        for (g, w) in got.iter().zip(angles) {
            assert!((g - w).abs() < 1e-9, "{angles:?} -> {got:?}");
        }
    }
    let q = quaternion([0.01, 0.02, -0.005]);
    let [yaw, pitch, roll] = head_angles(q);
    assert!(
        (pitch - 0.02).abs() < 1e-3 && (yaw - 0.04).abs() < 1e-3 && (roll + 0.01).abs() < 1e-3,
        "{:?}",
        [yaw, pitch, roll]
    );
}

#[test]
fn a_look_ahead_model_sends_each_frame_once_its_look_ahead_has_arrived() {
    let look = 3_840; // 30 hops, 87 ms
    let total = 44_100 + 1_000; // not a whole number of frames
    let chunk = 128;
    for (l, ready) in [
        (0, readiness(0, total, chunk)),
        (look, readiness(look, total, chunk)),
    ] {
        // Exactly ceil(D * fps) frames, look-ahead or not.
        assert_eq!(
            ready.len() as u64,
            clock::frame_count(total as u64, 44_100, 30.0),
            "look-ahead {l}"
        );
        for (t, at) in ready.iter().enumerate() {
            let t = t as u64;
            // The earliest a frame may go: its time has come (it is owed) and its
            // window, look-ahead included, is in.
            let due = (clock::window_end(t, 30.0, l) as usize)
                .max((t as f64 * 44_100.0 / 30.0).floor() as usize + 1);
            match at {
                Some(at) => {
                    assert!(
                        *at >= due,
                        "look-ahead {l}: frame {t} sent at {at} samples, before {due}"
                    );
                    assert!(
                        *at < due + chunk,
                        "look-ahead {l}: frame {t} waited past {due} (sent at {at})"
                    );
                }
                // Only frames whose window reaches past the audio wait for the end.
                None => assert!(
                    due > total,
                    "look-ahead {l}: frame {t} (due at {due}) waited for the end"
                ),
            }
        }
    }
    let with = readiness(look, total, chunk);
    assert_eq!(
        with[0],
        Some(look as usize),
        "the first frame waits for its look-ahead"
    );
    // The end of audio releases the frames whose look-ahead reaches past the audio.
    let flushed = with.iter().filter(|a| a.is_none()).count();
    assert!(
        (2..=3).contains(&flushed),
        "{flushed} frames released by the end of audio"
    );
    assert_eq!(
        readiness(0, total, chunk)
            .iter()
            .filter(|a| a.is_none())
            .count(),
        0
    );
}

/// The driver's timeouts in paused time: tokio's clock moves only when every task waits,
/// straight to the next timer, so a minute's timeout is tested in no time, whatever the
/// machine's load. (It also moves while the engine's threads compute, which no timer
/// sees: bounds are exact only where the session waits on the client.)
mod timeouts {
    use std::sync::Arc;
    use std::time::Duration;

    use bytes::Bytes;
    use futures::channel::mpsc::{unbounded, UnboundedSender};
    use tokio::sync::mpsc;
    use tokio::time::Instant;

    use super::model_with_look_ahead;
    use crate::dsp::pcm::Encoding;
    use crate::engine::{BatchPolicy, Engine, EngineOptions};
    use crate::error::{Error, ErrorKind};
    use crate::rig::Rig;
    use crate::session::{
        self, ClientMessage, EndReason, Limits, ServerMessage, Service, SessionConfig, Transport,
    };

    fn service(limits: Limits) -> (Engine, Arc<Service>) {
        let engine = Engine::start(
            vec![model_with_look_ahead(0)],
            EngineOptions {
                workers: 1,
                policy: BatchPolicy {
                    max_batch: 8,
                    max_wait: Duration::ZERO,
                },
                queue_capacity: 64,
                idle_spin: Duration::ZERO,
                scheduling: crate::engine::Scheduling::Inherit,
            },
        )
        .unwrap();
        let service = Service::new(engine.handle(), 0, limits);
        (engine, service)
    }

    fn limits() -> Limits {
        Limits {
            max_sessions: 4,
            ready_max_sessions: None,
            max_chunk_bytes: 1 << 20,
            config_timeout: Duration::from_secs(10),
            idle_timeout: Duration::from_secs(60),
            send_timeout: Duration::from_secs(10),
            max_session: None,
            resume_window: Duration::ZERO,
        }
    }

    fn config() -> ClientMessage {
        ClientMessage::Config(SessionConfig {
            sample_rate: 16_000,
            encoding: Some(Encoding::S16le),
            channels: 1,
            fps: 30.0,
            model: String::new(),
            rig: Rig::FaceWarehouse46,
            smoothing: 0.0,
            output: Default::default(),
            client_label: "paused".into(),
            resume: None,
            snapshot_interval_ms: 0,
        })
    }

    /// 20 ms of a tone, as a client sends it.
    fn chunk() -> ClientMessage {
        let pcm: Vec<u8> = (0..320)
            .flat_map(|i| (((i % 40) as i16 - 20) * 500).to_le_bytes())
            .collect();
        ClientMessage::Audio(Bytes::from(pcm))
    }

    /// Runs a session on `input`'s messages; every message it sends, with the virtual
    /// time it was sent at, from the start.
    async fn run(
        limits: Limits,
        feed: impl FnOnce(UnboundedSender<Result<ClientMessage, Error>>) -> tokio::task::JoinHandle<()>,
    ) -> Vec<(Duration, Result<ServerMessage, Error>)> {
        let (_engine, service) = service(limits);
        let (tx, rx) = unbounded();
        let (out_tx, mut out_rx) = mpsc::channel(1024);
        let t0 = Instant::now();
        let feeder = feed(tx);
        let driver = tokio::spawn(session::drive(service, Transport::File, None, rx, out_tx));
        let mut got = vec![];
        while let Some(m) = out_rx.recv().await {
            got.push((t0.elapsed(), m));
        }
        driver.await.unwrap();
        feeder.abort();
        got
    }

    fn ended(
        got: &[(Duration, Result<ServerMessage, Error>)],
    ) -> (Duration, EndReason, Option<ErrorKind>) {
        let (at, reason) = got
            .iter()
            .find_map(|(at, m)| match m {
                Ok(ServerMessage::Ended(e)) => Some((*at, e.reason)),
                _ => None,
            })
            .expect("the session says it ended");
        let error = got
            .iter()
            .find_map(|(_, m)| m.as_ref().err().map(|e| e.kind));
        (at, reason, error)
    }

    #[tokio::test(start_paused = true)]
    async fn a_stream_without_a_config_is_ended_at_the_config_timeout() {
        let got = run(limits(), |tx| {
            tokio::spawn(async move {
                // Holds the stream open, sending nothing.
                std::future::pending::<()>().await;
                drop(tx);
            })
        })
        .await;
        let [(at, Err(e))] = &got[..] else {
            panic!("{got:?}")
        };
        assert_eq!(e.kind, ErrorKind::DeadlineExceeded);
        assert!(e.message.contains("no config within 10 s"), "{}", e.message);
        assert!(
            *at >= Duration::from_secs(10) && *at < Duration::from_millis(10_050),
            "{at:?}"
        );
    }

    #[tokio::test(start_paused = true)]
    async fn a_session_without_audio_is_ended_at_the_idle_timeout_from_its_last_chunk() {
        let got = run(limits(), |tx| {
            tokio::spawn(async move {
                tx.unbounded_send(Ok(config())).unwrap();
                for _ in 0..50 {
                    tx.unbounded_send(Ok(chunk())).unwrap();
                    tokio::time::sleep(Duration::from_millis(20)).await;
                }
                // A second of audio, then silence on an open stream.
                std::future::pending::<()>().await;
                drop(tx);
            })
        })
        .await;
        let (at, reason, error) = ended(&got);
        assert_eq!(reason, EndReason::Idle);
        assert_eq!(error, Some(ErrorKind::DeadlineExceeded));
        // The last chunk went at 0.98 s; the session ends 60 s after it.
        assert!(
            at >= Duration::from_millis(60_980) && at < Duration::from_millis(61_100),
            "{at:?}"
        );
        let frames = got
            .iter()
            .filter(|(_, m)| matches!(m, Ok(ServerMessage::Frame(_))))
            .count();
        assert_eq!(frames, 30, "a second of audio's frames, all of them");
    }

    #[tokio::test(start_paused = true)]
    async fn a_session_that_goes_on_is_ended_at_its_maximum_length() {
        let got = run(
            Limits {
                max_session: Some(Duration::from_secs(90)),
                ..limits()
            },
            |tx| {
                tokio::spawn(async move {
                    tx.unbounded_send(Ok(config())).unwrap();
                    // Real-time audio for longer than the limit.
                    loop {
                        if tx.unbounded_send(Ok(chunk())).is_err() {
                            return;
                        }
                        tokio::time::sleep(Duration::from_millis(20)).await;
                    }
                })
            },
        )
        .await;
        let (at, reason, error) = ended(&got);
        assert_eq!(reason, EndReason::MaxDuration);
        assert_eq!(error, Some(ErrorKind::DeadlineExceeded));
        assert!(at >= Duration::from_secs(90), "{at:?}");
    }

    /// In real time: paused time stands still while the engine computes, so a backlog
    /// never ages there.
    #[tokio::test]
    async fn audio_that_is_always_waiting_does_not_outlast_the_maximum_length() {
        // Four minutes of audio queued at once, as a client sends a file faster than it
        // is animated: a 0.2 s limit still ends the session, long before its audio does.
        let got = run(
            Limits {
                max_session: Some(Duration::from_millis(200)),
                ..limits()
            },
            |tx| {
                tx.unbounded_send(Ok(config())).unwrap();
                for _ in 0..12_000 {
                    tx.unbounded_send(Ok(chunk())).unwrap();
                }
                tokio::spawn(async move {
                    std::future::pending::<()>().await;
                    drop(tx);
                })
            },
        )
        .await;
        let (_, reason, _) = ended(&got);
        assert_eq!(reason, EndReason::MaxDuration);
        let frames = got
            .iter()
            .filter(|(_, m)| matches!(m, Ok(ServerMessage::Frame(_))))
            .count();
        assert!(
            frames < 7200,
            "{frames} frames: the session ran its whole audio"
        );
    }
}
