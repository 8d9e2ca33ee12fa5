//! Every sample rate the server accepts is prompt and cheap: at rates whose ratio to
//! 44.1 kHz has a long period (16001, 44099, 95999 Hz...), the first frame comes with the
//! audio that completes its window, not a second later, and sessions at a hundred distinct
//! odd rates cost little memory, which goes back when they end.

use std::time::Duration;

use facestream_proto::v1 as pb;
use facestream_server::metrics::ACTIVE_SESSIONS;
use facestream_tests::*;

const ODD_RATES: [u32; 5] = [8_001, 16_001, 44_099, 60_013, 95_999];

/// Input samples that complete frame `t`'s window (default model: no look-ahead).
fn window_input(t: u64, rate: u32) -> usize {
    let end = facestream_server::dsp::clock::window_end(t, 30.0, 0);
    (end * u64::from(rate)).div_ceil(44_100) as usize
}

fn tone(n: usize, rate: u32) -> Vec<f32> {
    (0..n)
        .map(|i| (i as f32 * 220.0 * std::f32::consts::TAU / rate as f32).sin() * 0.3)
        .collect()
}

/// Sends audio up to 30 ms past frame `t`'s window and nothing more (no end): frame `t`
/// must come. A resampler that holds a long chunk would keep it until more audio arrived.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_frame_comes_with_the_audio_that_completes_its_window_at_every_rate() {
    let server = TestServer::start(&[]).await.unwrap();
    for rate in ODD_RATES.into_iter().chain([8_000, 16_000, 48_000]) {
        for t in [0u64, 9] {
            let (tx, mut frames) = held_session_at(server.grpc, None, rate).await;
            let n = window_input(t, rate) + rate as usize * 30 / 1000;
            tx.send(audio_request(s16_bytes(&tone(n, rate))))
                .await
                .unwrap();
            let mut last = None;
            while last != Some(t) {
                let m = tokio::time::timeout(Duration::from_secs(10), frames.message())
                    .await
                    .unwrap_or_else(|_| {
                        panic!("{rate} Hz: frame {t} did not come within 10 s of the audio that completes its window (last: {last:?})")
                    })
                    .unwrap()
                    .unwrap_or_else(|| panic!("{rate} Hz: the stream ended"));
                if let Some(pb::animate_response::Kind::Frame(f)) = m.kind {
                    last = Some(f.index);
                }
            }
            drop(tx);
        }
    }
    server.stop().await.unwrap();
}

fn rss_kib(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmRSS in /proc/PID/status")
}

/// Holds `rates.len()` sessions, one per rate, each with 100 ms of audio in.
async fn hold_at(
    addr: std::net::SocketAddr,
    rates: impl Iterator<Item = u32>,
) -> Vec<(
    tokio::sync::mpsc::Sender<pb::AnimateRequest>,
    tonic::Streaming<pb::AnimateResponse>,
)> {
    let mut held = Vec::new();
    for rate in rates {
        let (tx, mut rx) = held_session_at(addr, None, rate).await;
        tx.send(audio_request(s16_bytes(&tone(rate as usize / 10, rate))))
            .await
            .unwrap();
        // Held once it runs: its first frame has come.
        loop {
            let msg = rx.message().await.unwrap().expect("a frame before the end");
            if matches!(msg.kind, Some(pb::animate_response::Kind::Frame(_))) {
                break;
            }
        }
        held.push((tx, rx));
    }
    held
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hundred_distinct_odd_rates_cost_little_and_give_it_back() {
    let server = ChildServer::spawn(&[
        "--models",
        default_model_dir().to_str().unwrap(),
        "--workers",
        "1",
        "--max-sessions",
        "200",
    ])
    .unwrap();
    let addr: std::net::SocketAddr = server.grpc.parse().unwrap();
    let pid = server.child.id();
    let http = server.http.as_str();
    // Memory is read once every held session runs (`hold_at` waits for a frame of each),
    // and after a set ends once its sessions are gone (the gauge at 0).
    let gone = || wait_for_metric_to(http, ACTIVE_SESSIONS, "at 0", |v| v <= 0.0);
    // Warm the process first: one session at an odd rate brings in the code and the
    // allocator's first arenas.
    drop(hold_at(addr, [12_345].into_iter()).await);
    gone().await;
    let base = rss_kib(pid);
    let first = hold_at(addr, (0..100).map(|k| 16_001 + 2 * k)).await;
    let grown = rss_kib(pid).saturating_sub(base);
    eprintln!("100 sessions at 100 distinct odd rates: +{grown} KiB");
    assert!(
        grown < 40 * 1024,
        "100 sessions at distinct odd rates took {grown} KiB"
    );
    drop(first);
    gone().await;
    // A hundred other rates after those ended: what the first ones held was given back
    // and reused, so memory does not climb rate after rate.
    let second = hold_at(addr, (0..100).map(|k| 50_001 + 2 * k)).await;
    let total = rss_kib(pid).saturating_sub(base);
    eprintln!("then 100 sessions at 100 other rates: +{total} KiB in all");
    assert!(
        total < grown * 7 / 4,
        "memory climbed with each new set of rates: +{grown} KiB, then +{total} KiB"
    );
    drop(second);
}
