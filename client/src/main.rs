use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use facestream_client::audio::{self, Pcm};
use facestream_client::capacity::{self, CapacityOptions};
use facestream_client::conn::ClientConfig;
use facestream_client::load::{self, LoadOptions};
use facestream_client::report::{self, Percentiles};
use facestream_client::session::{self, SessionOptions};
use facestream_client::Target;
use facestream_proto::output;

/// Stream audio to a facestream server, load-test it, and find its capacity.
#[derive(Debug, Parser)]
#[command(name = "facestream-client", version)]
struct Cli {
    #[command(flatten)]
    common: Common,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Clone, Args)]
struct Common {
    /// Server: grpc://HOST:PORT or ws://HOST:PORT/v1/animate; grpcs:// and wss:// for TLS
    /// (checked against the system's roots and --ca-cert; port 443 when none is given).
    /// Give it again (or comma-separated) for replicas: `load` spreads sessions over
    /// them, and a drained session resumes on the next.
    #[arg(
        long,
        global = true,
        env = "FACESTREAM_TARGET",
        value_delimiter = ',',
        default_value = "grpc://127.0.0.1:50051"
    )]
    target: Vec<Target>,
    /// New connections a session may make to go on after its connection fails (resumed
    /// by its token) or a drain ends it (resumed from its snapshot on the next --target).
    /// Audio files only: standard input cannot be sent again.
    #[arg(long, global = true, default_value_t = 3)]
    max_reconnects: u32,
    /// Drop each session's connection once, after this many seconds of audio, as a
    /// network failure would: to try resuming.
    #[arg(long, global = true, value_name = "SECONDS")]
    drop_after_secs: Option<f64>,
    /// Ask the server for a snapshot of each session every this many seconds (it needs
    /// --resume-key): a session whose server dies goes on from its last one on the next
    /// --target, and loses no frame.
    #[arg(long, global = true, value_name = "SECONDS")]
    snapshot_interval_secs: Option<f64>,
    /// Video frames per second to ask for.
    #[arg(long, global = true, default_value_t = 30.0)]
    fps: f64,
    /// Audio per chunk, in milliseconds.
    #[arg(long, global = true, default_value_t = 20.0)]
    chunk_ms: f64,
    /// Model name (default: the server's default).
    #[arg(long, global = true, default_value = "")]
    model: String,
    /// API key, sent as `authorization: Bearer KEY`.
    #[arg(long, global = true, env = "FACESTREAM_API_KEY")]
    api_key: Option<String>,
    /// TLS targets: also trust the PEM certificate(s) in this file (a private CA or a
    /// self-signed server).
    #[arg(long, global = true, env = "FACESTREAM_CA_CERT")]
    ca_cert: Option<PathBuf>,
    /// WebSocket: ask for binary protobuf frames instead of JSON.
    #[arg(long, global = true)]
    protobuf_frames: bool,
    /// Output rig to ask for: the model's own channels (default) or ARKit's 52
    /// blendshapes (the default with --live-link).
    #[arg(long, global = true, value_enum)]
    rig: Option<RigArg>,
    /// Print the summary as JSON on stdout.
    #[arg(long, global = true)]
    json: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum RawEncoding {
    S16le,
    F32le,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum RigArg {
    Facewarehouse46,
    Arkit52,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Stream one file and write the frames it gets back.
    Stream(StreamArgs),
    /// Many real-time sessions at once; fails (exit 1) on errors or a p99 over the bound.
    Load(LoadArgs),
    /// Find the most real-time sessions the server holds within a p99 bound.
    Capacity(CapacityArgs),
}

#[derive(Debug, Args)]
struct StreamArgs {
    /// WAV file (any rate, any channels), a raw PCM file with --rate, or `-`: raw PCM from
    /// standard input (with --rate), sent as it arrives, e.g. from `arecord`.
    file: PathBuf,
    /// Raw input (a file or `-`): its sample rate, Hz.
    #[arg(long, alias = "raw-rate")]
    rate: Option<u32>,
    /// Raw input: interleaved channels.
    #[arg(long, alias = "raw-channels", default_value_t = 1)]
    channels: u32,
    /// Raw input: sample encoding.
    #[arg(long, value_enum, default_value_t = RawEncoding::S16le)]
    encoding: RawEncoding,
    /// Send as fast as possible instead of in real time (files; standard input is sent as
    /// it arrives).
    #[arg(long)]
    fast: bool,
    /// Also send each frame to this Live Link Face receiver (Unreal's Apple ARKit Face
    /// plugin, default port 11111) as a UDP datagram, at the frame cadence; the session
    /// asks for the ARKit-52 rig.
    #[arg(long, value_name = "HOST:PORT")]
    live_link: Option<String>,
    /// The Live Link subject name Unreal lists.
    #[arg(long, default_value = "facestream")]
    subject: String,
    /// Write frames here: .csv for CSV, anything else JSON lines; `-` is stdout.
    #[arg(short, long)]
    output: Option<PathBuf>,
}

#[derive(Debug, Clone, Args)]
struct LoadArgs {
    /// Concurrent sessions.
    #[arg(long, default_value_t = 10)]
    sessions: usize,
    /// Seconds of audio each session streams (in real time).
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// Sessions started per second while ramping up (0: all at once).
    #[arg(long, default_value_t = 50.0)]
    ramp: f64,
    /// Audio to stream, looped to the duration (default: a generated speech-like signal).
    #[arg(long)]
    audio: Option<PathBuf>,
    /// Sample rate of the generated signal.
    #[arg(long, default_value_t = 16_000)]
    rate: u32,
    /// Errors (refused or failed sessions, missing or duplicated frames) allowed before exit 1.
    #[arg(long, default_value_t = 0)]
    max_errors: u64,
    /// Exit 1 when the server's p99 frame latency exceeds this many milliseconds.
    #[arg(long)]
    p99_ms: Option<f64>,
    /// No progress line.
    #[arg(long)]
    quiet: bool,
}

#[derive(Debug, Args)]
struct CapacityArgs {
    #[command(flatten)]
    load: LoadArgs,
    /// First session count tried.
    #[arg(long, default_value_t = 10)]
    start: usize,
    /// Session count added per step.
    #[arg(long, default_value_t = 10)]
    step: usize,
    /// Largest session count tried.
    #[arg(long, default_value_t = 1000)]
    max: usize,
    /// Bisect between the last passing and the first failing step.
    #[arg(long)]
    bisect: bool,
    /// p99 bound on the server's frame latency, ms.
    #[arg(long = "bound-ms", default_value_t = 10.0)]
    bound_ms: f64,
    /// Write the curve as an SVG plot here.
    #[arg(long, default_value = "capacity.svg")]
    plot: PathBuf,
}

fn client_config(c: &Common, pcm: &Pcm) -> ClientConfig {
    ClientConfig {
        sample_rate: pcm.rate,
        channels: pcm.channels,
        float: false,
        fps: c.fps,
        model: c.model.clone(),
        smoothing: 0.0,
        arkit52: c.rig == Some(RigArg::Arkit52),
        protobuf_frames: c.protobuf_frames,
        api_key: c.api_key.clone(),
        resume: None,
        snapshot_interval_ms: c
            .snapshot_interval_secs
            .map_or(0, |s| (s * 1000.0).round() as u32),
    }
}

fn load_audio(a: &LoadArgs) -> anyhow::Result<Pcm> {
    let base = match &a.audio {
        Some(p) => audio::read(p, None)?,
        None => audio::speech_like(a.rate, a.duration.min(30.0), 7),
    };
    Ok(base.looped(a.duration))
}

/// One session's options from the command line: the first target, the rest to go on to.
fn session_options(c: &Common, config: ClientConfig, realtime: bool) -> SessionOptions {
    SessionOptions {
        target: c.target[0].clone(),
        others: c.target[1..].to_vec(),
        config,
        chunk_ms: c.chunk_ms,
        realtime,
        max_reconnects: c.max_reconnects,
        drop_after: c.drop_after_secs,
    }
}

fn load_options(c: &Common, a: &LoadArgs, pcm: &Pcm) -> LoadOptions {
    LoadOptions {
        session: session_options(c, client_config(c, pcm), true),
        sessions: a.sessions,
        ramp_per_second: a.ramp,
        progress: !a.quiet,
    }
}

async fn stream(c: &Common, a: &StreamArgs) -> anyhow::Result<bool> {
    let stdin = a.file.as_os_str() == "-";
    let (source, mut config) = if stdin {
        let rate = a
            .rate
            .context("`stream -` reads raw PCM: give its --rate (and --channels, --encoding)")?;
        anyhow::ensure!(a.channels >= 1, "--channels must be at least 1");
        let config = ClientConfig {
            sample_rate: rate,
            channels: a.channels,
            float: a.encoding == RawEncoding::F32le,
            ..client_config(
                c,
                &Pcm {
                    bytes: vec![],
                    rate,
                    channels: a.channels,
                },
            )
        };
        let reader: Box<dyn tokio::io::AsyncRead + Send + Unpin> = Box::new(tokio::io::stdin());
        (session::Source::Reader(reader), config)
    } else {
        let raw = a.rate.map(|r| (r, a.channels));
        anyhow::ensure!(
            raw.is_some() || a.encoding == RawEncoding::S16le,
            "--encoding is for raw input (with --rate); a WAV file says its own"
        );
        let pcm = match a.encoding {
            RawEncoding::S16le => audio::read(&a.file, raw)?,
            RawEncoding::F32le => {
                audio::read_raw_f32(&a.file, a.rate.unwrap_or_default(), a.channels)?
            }
        };
        let config = client_config(c, &pcm);
        (session::Source::Memory(std::sync::Arc::new(pcm)), config)
    };
    let live_link = match &a.live_link {
        None => None,
        Some(addr) => {
            anyhow::ensure!(
                c.rig != Some(RigArg::Facewarehouse46),
                "--live-link sends ARKit's 52 blendshapes: leave out --rig facewarehouse46"
            );
            config.arkit52 = true;
            let to = tokio::net::lookup_host(addr.as_str())
                .await
                .with_context(|| format!("--live-link {addr:?} is not HOST:PORT"))?
                .next()
                .with_context(|| format!("--live-link {addr:?} resolves to no address"))?;
            Some(facestream_client::livelink::LiveLink::start(to, a.subject.clone(), c.fps).await?)
        }
    };
    let opts = session_options(c, config, !a.fast);
    let mut out: Option<Box<dyn Write>> = match &a.output {
        None => None,
        Some(p) if p.as_os_str() == "-" => Some(Box::new(std::io::stdout())),
        Some(p) => Some(Box::new(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("cannot create {}", p.display()))?,
        ))),
    };
    let csv = a
        .output
        .as_ref()
        .is_some_and(|p| p.extension().is_some_and(|e| e == "csv"));
    let mut header_done = false;
    let mut write_err = None;
    let r = session::run_source(&opts, source, |f, channels| {
        if let Some(l) = &live_link {
            l.send(f);
        }
        let Some(w) = out.as_mut() else { return };
        let res = if csv {
            let header = if header_done {
                Ok(())
            } else {
                header_done = true;
                writeln!(w, "{}", output::csv_header(channels))
            };
            header.and_then(|()| writeln!(w, "{}", output::csv_row(f)))
        } else {
            writeln!(w, "{}", output::json(f))
        };
        if let Err(e) = res {
            write_err.get_or_insert(e);
        }
    })
    .await;
    if let Some(w) = out.as_mut() {
        w.flush()?;
    }
    if let Some(e) = write_err {
        return Err(e).context("writing frames");
    }
    let live_link_packets = match live_link {
        Some(l) => Some(l.finish().await?),
        None => None,
    };
    for w in &r.warnings {
        eprintln!("warning: {w}");
    }

    let rep = load::summarize(&c.target[0].to_string(), 1, std::slice::from_ref(&r), 0.0);
    let mut e2e = report::histogram();
    r.end_to_end
        .iter()
        .for_each(|v| report::record(&mut e2e, *v));
    let summary = serde_json::json!({
        "session_id": r.session_id, "frames_expected": r.expected, "frames_received": r.indices.len(),
        "frames_missing": r.missing(), "frames_duplicated": r.duplicated(), "audio_seconds": r.audio_seconds,
        "reconnects": r.reconnects, "live_link_packets": live_link_packets,
        "time_to_first_frame_ms": r.first_frame.map(|v| v * 1000.0), "end_to_end": Percentiles::of(&e2e),
        "server": rep.server, "error": r.error,
    });
    if c.json {
        println!("{summary}");
    } else {
        eprintln!(
            "stream: {} frames of {} expected for {:.2} s of audio; first frame after {:.1} ms\nend-to-end  {}\nserver      {}",
            r.indices.len(),
            r.expected,
            r.audio_seconds,
            r.first_frame.unwrap_or(f64::NAN) * 1000.0,
            Percentiles::of(&e2e).row(),
            rep.server.row()
        );
        if r.reconnects > 0 {
            eprintln!("resumed over {} new connections", r.reconnects);
        }
        if let Some(e) = &r.error {
            eprintln!("error: {e}");
        }
    }
    Ok(r.error.is_none() && r.missing() == 0 && r.duplicated() == 0)
}

async fn run(mut cli: Cli) -> anyhow::Result<bool> {
    cli.common.target = std::mem::take(&mut cli.common.target)
        .into_iter()
        .map(|t| t.with_ca_cert(cli.common.ca_cert.as_deref()))
        .collect::<anyhow::Result<_>>()?;
    anyhow::ensure!(!cli.common.target.is_empty(), "--target is empty");
    if let Some(d) = cli.common.drop_after_secs {
        anyhow::ensure!(
            d.is_finite() && d >= 0.0,
            "--drop-after-secs must be 0 or more"
        );
    }
    if let Some(s) = cli.common.snapshot_interval_secs {
        anyhow::ensure!(
            s.is_finite() && s > 0.0 && s * 1000.0 <= f64::from(u32::MAX),
            "--snapshot-interval-secs must be more than 0"
        );
    }
    let c = &cli.common;
    anyhow::ensure!(
        c.chunk_ms > 0.0 && c.chunk_ms <= 10_000.0,
        "--chunk-ms must be in (0, 10000]"
    );
    match &cli.command {
        Command::Stream(a) => stream(c, a).await,
        Command::Load(a) => {
            let pcm = load_audio(a)?;
            let rep = load::run(&load_options(c, a, &pcm), &pcm).await;
            if c.json {
                println!("{}", serde_json::to_string_pretty(&rep)?);
            } else {
                print!("{}", rep.human());
            }
            let mut ok = rep.error_count() <= a.max_errors;
            if let Some(bound) = a.p99_ms {
                if rep.server.p99_ms > bound {
                    eprintln!(
                        "server p99 {:.2} ms exceeds the bound of {bound} ms",
                        rep.server.p99_ms
                    );
                    ok = false;
                }
            }
            if rep.error_count() > a.max_errors {
                eprintln!(
                    "{} errors exceed the allowed {}",
                    rep.error_count(),
                    a.max_errors
                );
            }
            Ok(ok)
        }
        Command::Capacity(a) => {
            let pcm = load_audio(&a.load)?;
            let mut lo = load_options(c, &a.load, &pcm);
            lo.progress = false;
            let opts = CapacityOptions {
                load: lo,
                start: a.start,
                step: a.step,
                max: a.max,
                p99_ms: a.bound_ms,
                bisect: a.bisect,
            };
            let quiet = a.load.quiet;
            let rep = capacity::run(&opts, &pcm, |p| {
                if !quiet {
                    eprintln!(
                        "capacity: {} sessions: server p99 {:.2} ms, end-to-end p99 {:.2} ms, {} errors -> {}",
                        p.sessions,
                        p.server_p99_ms,
                        p.end_to_end_p99_ms,
                        p.errors,
                        if p.pass { "pass" } else { "fail" }
                    )
                }
            })
            .await;
            std::fs::write(&a.plot, rep.svg())
                .with_context(|| format!("cannot write {}", a.plot.display()))?;
            if c.json {
                println!("{}", serde_json::to_string_pretty(&rep)?);
            } else {
                print!("{}", rep.table());
                println!("plot: {}", a.plot.display());
            }
            Ok(rep.capacity > 0)
        }
    }
}

#[tokio::main]
async fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli).await {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}
