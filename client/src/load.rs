//! `load`: N sessions, ramped up at a given rate, each streaming real-time audio for a
//! duration; a progress line every second; the report at the end.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::audio::Pcm;
use crate::report::{self, LoadReport, Percentiles};
use crate::session::{self, SessionOptions, SessionResult};

#[derive(Debug, Clone)]
pub struct LoadOptions {
    pub session: SessionOptions,
    pub sessions: usize,
    /// Sessions started per second while ramping up.
    pub ramp_per_second: f64,
    /// Print a progress line to stderr every second.
    pub progress: bool,
}

#[derive(Default)]
struct Live {
    started: AtomicUsize,
    finished: AtomicUsize,
    frames: AtomicU64,
}

pub async fn run(opts: &LoadOptions, audio: &Pcm) -> LoadReport {
    let live = Arc::new(Live::default());
    let audio = Arc::new(audio.clone());
    let begin = Instant::now();
    let mut tasks = Vec::with_capacity(opts.sessions);
    let gap = if opts.ramp_per_second > 0.0 {
        Duration::from_secs_f64(1.0 / opts.ramp_per_second)
    } else {
        Duration::ZERO
    };
    let progress = opts.progress.then(|| {
        let live = Arc::clone(&live);
        let n = opts.sessions;
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs(1));
            tick.tick().await;
            loop {
                tick.tick().await;
                eprintln!(
                    "[{:>5.1}s] sessions {}/{} started, {} finished, {} frames",
                    begin.elapsed().as_secs_f64(),
                    live.started.load(Ordering::Relaxed),
                    n,
                    live.finished.load(Ordering::Relaxed),
                    live.frames.load(Ordering::Relaxed)
                );
            }
        })
    });
    // Real clients' chunk clocks are not in phase: spread each session's start over one
    // chunk period (golden-ratio steps), or every session would send at the same instant.
    let chunk = Duration::from_secs_f64(opts.session.chunk_ms / 1000.0);
    for i in 0..opts.sessions {
        let phase = chunk.mul_f64((i as f64 * 0.618_033_988_75).fract());
        tokio::time::sleep_until((begin + gap * i as u32 + phase).into()).await;
        let live = Arc::clone(&live);
        let audio = Arc::clone(&audio);
        // Sessions take the targets in turn; each goes on to the ones after its own.
        let mut o = opts.session.clone();
        let mut all: Vec<_> = std::iter::once(o.target.clone()).chain(o.others).collect();
        let n = all.len();
        all.rotate_left(i % n);
        o.target = all.remove(0);
        o.others = all;
        tasks.push(tokio::spawn(async move {
            live.started.fetch_add(1, Ordering::Relaxed);
            let r = session::run_source(&o, session::Source::Memory(audio), |_, _| {
                live.frames.fetch_add(1, Ordering::Relaxed);
            })
            .await;
            live.finished.fetch_add(1, Ordering::Relaxed);
            r
        }));
    }
    let mut results = Vec::with_capacity(tasks.len());
    for t in tasks {
        results.push(t.await.unwrap_or_else(|e| SessionResult {
            error: Some(format!("session task failed: {e}")),
            ..Default::default()
        }));
    }
    if let Some(p) = progress {
        p.abort();
    }
    let targets: Vec<String> = std::iter::once(&opts.session.target)
        .chain(&opts.session.others)
        .map(ToString::to_string)
        .collect();
    summarize(
        &targets.join(","),
        opts.sessions,
        &results,
        begin.elapsed().as_secs_f64(),
    )
}

pub fn summarize(
    target: &str,
    sessions: usize,
    results: &[SessionResult],
    wall: f64,
) -> LoadReport {
    let (mut e2e, mut server, mut first) = (
        report::histogram(),
        report::histogram(),
        report::histogram(),
    );
    let mut rep = LoadReport {
        target: target.into(),
        sessions,
        wall_seconds: wall,
        ..Default::default()
    };
    for r in results {
        if r.refused {
            rep.refused += 1;
        } else if r.session_id.is_some() || !r.indices.is_empty() {
            rep.started += 1;
        }
        if r.error.is_some() && !r.refused {
            rep.failed += 1;
        }
        if r.error.is_none() && r.ended.is_some() {
            rep.completed += 1;
        }
        if !r.refused {
            rep.frames_expected += r.expected;
            rep.frames_missing += r.missing();
        }
        rep.frames_received += r.indices.len() as u64;
        rep.reconnects += u64::from(r.reconnects);
        rep.frames_duplicated += r.duplicated();
        rep.frames_out_of_order += r.out_of_order();
        for v in &r.end_to_end {
            report::record(&mut e2e, *v);
        }
        for v in &r.server_latency {
            report::record(&mut server, *v);
        }
        if let Some(v) = r.first_frame {
            report::record(&mut first, v);
        }
        if let Some(e) = &r.error {
            if rep.errors.len() < 5 {
                rep.errors.push(e.clone());
            }
        }
    }
    rep.frames_per_second = rep.frames_received as f64 / wall.max(1e-9);
    rep.end_to_end = Percentiles::of(&e2e);
    rep.server = Percentiles::of(&server);
    rep.time_to_first_frame = Percentiles::of(&first);
    rep
}
