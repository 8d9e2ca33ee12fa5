//! `facestream-server animate FILE -o OUT`: the live pipeline run offline on a WAV file.
//! It drives the very session code the transports use (as transport "file"), so a file
//! animated here gives the frames a live session would.

use std::io::{BufWriter, Write};
use std::time::{Duration, Instant};

use anyhow::Context;
use bytes::Bytes;
use futures::stream;
use tokio::sync::mpsc;

use crate::config::{AnimateArgs, OutputFormat};
use crate::dsp::pcm::Encoding;
use facestream_proto::output;

use crate::session::{self, ClientMessage, ServerMessage, SessionConfig, Transport};
use crate::session::{Limits, Service};

/// Reads any WAV hound understands as interleaved f32 samples.
pub fn read_wav(path: &std::path::Path) -> anyhow::Result<(Vec<f32>, u32, u16)> {
    let mut reader = hound::WavReader::open(path)
        .with_context(|| format!("cannot read WAV file {}", path.display()))?;
    let spec = reader.spec();
    let samples: Vec<f32> = match spec.sample_format {
        hound::SampleFormat::Float => reader.samples::<f32>().collect::<Result<_, _>>()?,
        hound::SampleFormat::Int => {
            let scale = 1.0 / (1u64 << (spec.bits_per_sample - 1)) as f32;
            reader
                .samples::<i32>()
                .map(|s| s.map(|v| v as f32 * scale))
                .collect::<Result<_, _>>()?
        }
    };
    Ok((samples, spec.sample_rate, spec.channels))
}

pub async fn run(args: AnimateArgs) -> anyhow::Result<()> {
    let (samples, rate, channels) = read_wav(&args.input)?;
    let format = match args.format {
        Some(f) => f,
        None => match args.output.extension().and_then(|e| e.to_str()) {
            Some("csv") => OutputFormat::Csv,
            Some("json") => OutputFormat::Json,
            _ => anyhow::bail!(
                "cannot tell the output format from {:?}: give --format json or csv",
                args.output
            ),
        },
    };
    let (engine, default) = crate::start_engine(&args.models, &args.engine)?;
    let service = Service::new(engine.handle(), default, Limits::one_file());

    // 100 ms chunks as f32le, exactly as a client would stream them.
    let frame_len = usize::from(channels);
    let chunk = (rate as usize / 10) * frame_len;
    let total_frames = samples.len() / frame_len;
    let mut messages = vec![ClientMessage::Config(SessionConfig {
        sample_rate: rate,
        encoding: Some(Encoding::F32le),
        channels: u32::from(channels),
        fps: args.fps,
        model: args.model.clone(),
        rig: args.rig.into(),
        smoothing: args.smoothing,
        output: Default::default(),
        client_label: "animate".into(),
        resume: None,
        snapshot_interval_ms: 0,
    })];
    for c in samples.chunks(chunk) {
        let bytes: Vec<u8> = c.iter().flat_map(|s| s.to_le_bytes()).collect();
        messages.push(ClientMessage::Audio(Bytes::from(bytes)));
    }
    messages.push(ClientMessage::End);
    let (tx, mut rx) = mpsc::channel(256);
    let driver = tokio::spawn(session::drive(
        service,
        Transport::File,
        None,
        stream::iter(messages.into_iter().map(Ok)),
        tx,
    ));

    let out: Box<dyn Write> = if args.output.as_os_str() == "-" {
        Box::new(std::io::stdout().lock())
    } else {
        Box::new(
            std::fs::File::create(&args.output)
                .with_context(|| format!("cannot create {}", args.output.display()))?,
        )
    };
    let mut out = BufWriter::new(out);
    let owed = crate::dsp::clock::frame_count(total_frames as u64, rate, args.fps);
    let started = Instant::now();
    let mut last_progress = Instant::now();
    let mut written = 0u64;
    while let Some(msg) = rx.recv().await {
        match msg.map_err(|e| anyhow::anyhow!("{}", e.message))? {
            ServerMessage::Started(s) => match format {
                OutputFormat::Json => write!(
                    out,
                    "{{\"model\":{},\"fps\":{},\"look_ahead_ms\":{},\"channels\":{},\"frames\":[",
                    serde_json::to_string(&s.model)?,
                    s.fps,
                    s.look_ahead_ms,
                    serde_json::to_string(&*s.channels)?
                )?,
                OutputFormat::Csv => writeln!(out, "{}", output::csv_header(&s.channels))?,
            },
            ServerMessage::Frame(f) => {
                let frame = crate::api::ws::frame(&f, f.finish_latency(Transport::File));
                match format {
                    OutputFormat::Json => {
                        let sep = if written > 0 { "," } else { "" };
                        write!(out, "{sep}\n{}", output::json(&frame))?;
                    }
                    OutputFormat::Csv => writeln!(out, "{}", output::csv_row(&frame))?,
                }
                written += 1;
                if last_progress.elapsed() > Duration::from_secs(1) {
                    last_progress = Instant::now();
                    eprintln!(
                        "animate: {written}/{owed} frames ({:.0}%)",
                        100.0 * written as f64 / owed.max(1) as f64
                    );
                }
            }
            // A file session never drains: there is no snapshot to write.
            ServerMessage::Snapshot(_) => {}
            ServerMessage::Ended(e) => {
                if format == OutputFormat::Json {
                    writeln!(out, "\n]}}")?;
                }
                eprintln!(
                    "animate: {} frames for {:.2} s of audio in {:.2} s -> {}",
                    e.frames,
                    e.audio_seconds,
                    started.elapsed().as_secs_f64(),
                    args.output.display()
                );
            }
        }
    }
    out.flush()?;
    driver.await?;
    engine.shutdown();
    Ok(())
}
