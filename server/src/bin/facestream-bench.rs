//! `facestream-bench`: the engine's speed, side by side in one run, against the
//! onnxruntime baseline a user would write (window.onnx, batch 1, one thread) and this
//! CPU's fp32 peak. See BENCHMARKS.md.
//!
//! Each engine row runs N simulated sessions in a closed loop on one inference thread:
//! every session submits a frame's step (12 new columns of spectrogram, its ring and its
//! state), waits for it, and submits the next. µs per session-frame is wall time divided
//! by frames made; the p99 is of one frame's round trip (which includes its batch).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use clap::Parser;
use facestream_server::engine::{BatchPolicy, Engine, EngineOptions, Scheduling};
use facestream_server::model::kernel::{self, Isa};
use facestream_server::model::{BackendChoice, Layout, Model, PlanOptions};

/// The watch the 1-session rows are compared with when the engine's default is to sleep.
const WATCH: Duration = Duration::from_micros(100);

/// Benchmark the inference engine against onnxruntime and the CPU's fp32 peak.
#[derive(Debug, Parser)]
struct Args {
    /// Model folder (or a folder of them: the first is used).
    #[arg(long, default_value = facestream_server::config::DEFAULT_MODELS_DIR)]
    models: PathBuf,
    /// Seconds per row.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    /// Session counts for the batched split rows.
    #[arg(long, value_delimiter = ',', default_value = "1,8,32,64")]
    sessions: Vec<usize>,
    /// Skip the onnxruntime baseline (no Python).
    #[arg(long)]
    no_baseline: bool,
    /// Python interpreter for the baseline.
    #[arg(long, default_value = "python3")]
    python: String,
    /// Rounds of all rows (baseline included); the table gives each row's median over
    /// rounds, and each ratio is the median of the ratios within a round. On a shared,
    /// noisy machine 3 rounds give steadier ratios than one long one.
    #[arg(long, default_value_t = 1)]
    rounds: usize,
    /// libonnxruntime.so for the rows of facestream's ort backend (builds with
    /// `--features ort`); default: the one the baseline's onnxruntime wheel runs.
    #[arg(long, env = "FACESTREAM_ORT_DYLIB")]
    ort_dylib: Option<PathBuf>,
    /// The kernel's paths to bench side by side (avx512, avx2, portable); default: every
    /// one this CPU runs.
    #[arg(long, value_delimiter = ',')]
    kernels: Vec<String>,
    /// How long the engine's worker watches an empty queue before it sleeps, in
    /// microseconds, as the server's `--idle-spin-us`; each kernel path's 1-session row
    /// is also run beside it with the other choice (0, or 100 when this is 0).
    #[arg(long, default_value_t = facestream_server::config::DEFAULT_IDLE_SPIN_US)]
    idle_spin_us: u64,
}

struct Row {
    name: String,
    /// The fp32 peak of the registers this row runs on (GFLOP/s), for its "% of peak".
    peak_gflops: f64,
    per_frame_us: f64,
    p99_us: f64,
    frames_per_s: f64,
    macs_per_frame: f64,
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Columns a 30 fps frame brings: 44100 / 30 / 128 = 11.5, so 12 (the heavier case).
const NEW_COLUMNS: usize = 12;
/// The frame rate the steps stand for (it sets how many columns a session keeps).
const FPS: f64 = 30.0;

fn engine_row(
    model: &Arc<Model>,
    sessions: usize,
    seconds: f64,
    idle_spin: Duration,
    name: String,
) -> Row {
    let engine = Engine::start(
        vec![Arc::clone(model)],
        EngineOptions {
            workers: 1,
            policy: BatchPolicy {
                max_batch: 64,
                max_wait: Duration::ZERO,
            },
            queue_capacity: 1 << 16,
            idle_spin,
            // The rows compare engines and kernels under one policy; what the server's
            // `--inference-scheduling` changes is read with `capacity` against a server.
            scheduling: Scheduling::Inherit,
        },
    )
    .expect("engine starts");
    let handle = engine.handle();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    let (mut lat, wall) = rt.block_on(async {
        let start = Instant::now();
        let deadline = start + Duration::from_secs_f64(seconds);
        let mut tasks = Vec::new();
        for s in 0..sessions {
            let handle = handle.clone();
            tasks.push(tokio::spawn(async move {
                let mut step = handle.new_step(0, FPS);
                let mut lat = Vec::new();
                let mut k = s as u32 + 1;
                while Instant::now() < deadline {
                    step.new_columns = handle.column_buffer();
                    for _ in 0..NEW_COLUMNS * 128 {
                        k = k.wrapping_mul(1664525).wrapping_add(1013904223);
                        step.new_columns.push((k >> 8) as f32 / (1u32 << 24) as f32);
                    }
                    let t = Instant::now();
                    step = handle.step(step).await.expect("step");
                    lat.push(t.elapsed().as_secs_f64() * 1e6);
                }
                lat
            }));
        }
        let mut all = Vec::new();
        for t in tasks {
            all.extend(t.await.expect("task"));
        }
        (all, start.elapsed().as_secs_f64())
    });
    let caught = handle.frames_caught_watching();
    engine.shutdown();
    let frames = lat.len() as f64;
    if caught > 0 {
        eprintln!("{name}: a watching worker caught {caught} of {frames} frames");
    }
    let col = model.manifest_macs("column_per_column");
    let macs_per_frame = match model.layout {
        Layout::Split => NEW_COLUMNS as f64 * col + model.manifest_macs("frame"),
        Layout::Window => model.manifest_macs("window"),
    };
    Row {
        name,
        peak_gflops: kernel::fma_peak_gflops().0,
        per_frame_us: wall / frames * 1e6,
        p99_us: percentile(&mut lat, 0.99),
        frames_per_s: frames / wall,
        macs_per_frame,
    }
}

/// Median µs of one `Backend::columns` call on `columns` columns and of one
/// `Backend::frames` call on `batch` windows: where a frame's time goes, without the engine.
fn graph_times(model: &Model, columns: usize, batch: usize, seconds: f64) -> (f64, f64) {
    let mut backend = model.runtime.backend().expect("backend");
    let input: Vec<f32> = (0..columns * 128).map(|i| (i % 97) as f32 / 97.0).collect();
    let mut feats = vec![0.0; columns * model.layout.column_width()];
    let width = model.layout.column_width() * 32;
    let windows: Vec<f32> = (0..batch * width).map(|i| (i % 89) as f32 / 89.0).collect();
    let mut state = vec![0.0; batch * model.state_size];
    let (mut rot, mut expr) = (
        vec![0.0; batch * 3],
        vec![0.0; batch * model.expression_channels()],
    );
    let time = |f: &mut dyn FnMut()| {
        let end = Instant::now() + Duration::from_secs_f64(seconds / 2.0);
        let mut v = Vec::new();
        while Instant::now() < end || v.len() < 20 {
            let t = Instant::now();
            f();
            v.push(t.elapsed().as_secs_f64() * 1e6);
        }
        percentile(&mut v, 0.5)
    };
    let col = if model.layout == Layout::Split {
        time(&mut || {
            backend
                .columns(&input, columns, &mut feats)
                .expect("columns")
        })
    } else {
        0.0
    };
    let frame = time(&mut || {
        backend
            .frames(&windows, &mut state, batch, &mut rot, &mut expr)
            .expect("frames")
    });
    (col, frame)
}

/// fp32 FMA throughput of one core, GFLOP/s (2 flops per FMA).
fn fma_peak() -> (f64, &'static str) {
    facestream_server::model::kernel::fma_peak_gflops()
}

fn sessions(n: usize) -> &'static str {
    if n == 1 {
        "session"
    } else {
        "sessions"
    }
}

/// One run of the onnxruntime baseline (`bench/ort_baseline.py`) as a row, with the
/// `libonnxruntime.so` its wheel runs.
fn baseline_row(
    args: &Args,
    folder: &std::path::Path,
    split: &Model,
) -> anyhow::Result<(Row, Option<PathBuf>)> {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../bench/ort_baseline.py");
    let out = std::process::Command::new(&args.python)
        .arg(script)
        .arg(folder)
        .args(["--seconds", &args.seconds.to_string()])
        .output()?;
    anyhow::ensure!(
        out.status.success(),
        "onnxruntime baseline failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let line = String::from_utf8_lossy(&out.stdout)
        .lines()
        .find(|l| l.starts_with('{'))
        .unwrap_or("{}")
        .to_owned();
    let v: serde_json::Value = serde_json::from_str(&line)?;
    let median = v["median_us"].as_f64().unwrap_or(f64::NAN);
    let dylib = v["dylib"].as_str().map(PathBuf::from);
    let row = Row {
        peak_gflops: kernel::fma_peak_gflops().0,
        name: format!(
            "onnxruntime {} window.onnx, batch 1",
            v["onnxruntime"].as_str().unwrap_or("?")
        ),
        per_frame_us: median,
        p99_us: v["p99_us"].as_f64().unwrap_or(f64::NAN),
        frames_per_s: 1e6 / median,
        macs_per_frame: split.manifest_macs("window"),
    };
    Ok((row, dylib))
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let folder = facestream_server::model::discover(&args.models)?
        .into_iter()
        .next()
        .expect("discover returns at least one");
    let load = |options: PlanOptions| Model::load(&folder, &options).map(Arc::new);
    let split = load(PlanOptions::default())?;
    let window = load(PlanOptions {
        force_window: true,
        ..PlanOptions::default()
    })?;
    let isas: Vec<Isa> = if args.kernels.is_empty() {
        Isa::on_this_cpu()
    } else {
        args.kernels
            .iter()
            .map(|k| {
                Isa::ALL
                    .into_iter()
                    .find(|i| i.name().starts_with(k.as_str()))
                    .ok_or_else(|| {
                        anyhow::anyhow!("--kernels: unknown path {k} (avx512, avx2, portable)")
                    })
            })
            .collect::<anyhow::Result<_>>()?
    };
    for isa in &isas {
        kernel::select(*isa).map_err(anyhow::Error::msg)?;
    }
    kernel::select(isas[0]).map_err(anyhow::Error::msg)?;
    let (peak, isa) = fma_peak();
    println!(
        "model {} ({}), one inference thread; fp32 peak of one core: {peak:.1} GFLOP/s ({isa})",
        split.name,
        folder.display()
    );
    anyhow::ensure!(args.rounds >= 1, "--rounds must be at least 1");
    let tract_columns = load(PlanOptions {
        own_convolutions: false,
        ..PlanOptions::default()
    })?;
    let tail_in_tract = load(PlanOptions {
        own_frame_tail: false,
        ..PlanOptions::default()
    })?;
    // The bfloat16 rows run where they can: the AVX-512F path on a CPU with AVX512-BF16.
    let bf16 = match isas.contains(&Isa::Avx512) && kernel::bf16_available() {
        true => Some(load(PlanOptions {
            bf16: facestream_server::model::Bf16::Models(vec![split.name.clone()]),
            ..PlanOptions::default()
        })?),
        false => {
            eprintln!(
                "no bfloat16 rows: this CPU has no AVX512-BF16, or --kernels left out avx512"
            );
            None
        }
    };
    let mut baseline_dylib: Option<PathBuf> = None;
    let mut ort_models: Option<(Arc<Model>, Arc<Model>)> = None;
    // rounds[r] = (this round's peak, its rows in table order).
    let mut rounds: Vec<(f64, Vec<Row>)> = Vec::new();
    let spin = Duration::from_micros(args.idle_spin_us);
    for round in 0..args.rounds {
        if args.rounds > 1 {
            eprintln!("round {} of {}", round + 1, args.rounds);
        }
        let peak = if round == 0 { peak } else { fma_peak().0 };
        let mut rows: Vec<Row> = Vec::new();
        if !args.no_baseline {
            let (row, dylib) = baseline_row(&args, &folder, &split)?;
            rows.push(row);
            baseline_dylib = baseline_dylib.or(dylib);
        }
        rows.push(engine_row(
            &window,
            1,
            args.seconds,
            spin,
            "facestream window path, 1 session".into(),
        ));
        for &isa in &isas {
            kernel::select(isa).map_err(anyhow::Error::msg)?;
            for &n in &args.sessions {
                rows.push(engine_row(
                    &split,
                    n,
                    args.seconds,
                    spin,
                    format!(
                        "facestream split path ({}), {n} {}",
                        isa.name(),
                        sessions(n)
                    ),
                ));
                if n == 1 {
                    let (other, how) = if spin.is_zero() {
                        let us = WATCH.as_micros();
                        (
                            WATCH,
                            format!("worker watches the queue (--idle-spin-us {us})"),
                        )
                    } else {
                        (
                            Duration::ZERO,
                            "worker sleeps at once (--idle-spin-us 0)".into(),
                        )
                    };
                    rows.push(engine_row(
                        &split,
                        1,
                        args.seconds,
                        other,
                        format!("facestream split path ({}), 1 session, {how}", isa.name()),
                    ));
                }
            }
        }
        if let Some(bf16) = &bf16 {
            kernel::select(Isa::Avx512).map_err(anyhow::Error::msg)?;
            for &n in &args.sessions {
                rows.push(engine_row(
                    bf16,
                    n,
                    args.seconds,
                    spin,
                    format!("facestream split path (avx512f, bf16), {n} {}", sessions(n)),
                ));
            }
        }
        kernel::select(isas[0]).map_err(anyhow::Error::msg)?;
        for &n in &args.sessions {
            rows.push(engine_row(
                &tract_columns,
                n,
                args.seconds,
                spin,
                format!(
                    "facestream split path, {n} {}, graphs in tract",
                    sessions(n)
                ),
            ));
        }
        for &n in &args.sessions {
            rows.push(engine_row(
                &tail_in_tract,
                n,
                args.seconds,
                spin,
                format!(
                    "facestream split path, {n} {}, frame tail (dense, GRU, heads) in tract",
                    sessions(n)
                ),
            ));
        }
        let ort_dylib = args.ort_dylib.clone().or(baseline_dylib.clone());
        match (cfg!(feature = "ort"), &ort_dylib) {
            (true, Some(dylib)) => {
                if ort_models.is_none() {
                    let ort = |force_window| {
                        Model::load(
                            &folder,
                            &PlanOptions {
                                backend: BackendChoice::Onnxruntime {
                                    dylib: dylib.clone(),
                                },
                                force_window,
                                ..PlanOptions::default()
                            },
                        )
                        .map(Arc::new)
                    };
                    ort_models = Some((ort(true)?, ort(false)?));
                }
                let (ort_window, ort_split) = ort_models.as_ref().expect("loaded above");
                rows.push(engine_row(
                    ort_window,
                    1,
                    args.seconds,
                    spin,
                    "facestream + onnxruntime backend, window path, 1 session".into(),
                ));
                for &n in &args.sessions {
                    rows.push(engine_row(
                        ort_split,
                        n,
                        args.seconds,
                        spin,
                        format!(
                            "facestream + onnxruntime backend, split path, {n} {}",
                            sessions(n)
                        ),
                    ));
                }
            }
            (true, None) if round == 0 => {
                eprintln!("no libonnxruntime.so known (--ort-dylib): ort backend rows skipped")
            }
            (false, _) if round == 0 => {
                eprintln!("built without `--features ort`: ort backend rows skipped")
            }
            _ => {}
        }
        rounds.push((peak, rows));
    }
    let ort_dylib = args.ort_dylib.clone().or(baseline_dylib);
    // Where the split path's time goes, each graph called directly (no engine, no queue).
    let mut profile = vec![
        ("tract backend, graphs in facestream", Arc::clone(&split)),
        (
            "tract backend, convolutions in facestream, tail in tract",
            Arc::clone(&tail_in_tract),
        ),
        ("tract backend, graphs in tract", Arc::clone(&tract_columns)),
    ];
    if let (true, Some(dylib)) = (cfg!(feature = "ort"), &ort_dylib) {
        profile.push((
            "onnxruntime",
            Arc::new(Model::load(
                &folder,
                &PlanOptions {
                    backend: BackendChoice::Onnxruntime {
                        dylib: dylib.clone(),
                    },
                    ..PlanOptions::default()
                },
            )?),
        ));
    }
    println!("\nSplit path, each graph alone (median µs per call; per frame = column graph on 12·B columns / B + frame graph on B / B):\n");
    println!("| backend | B | column graph, 12·B columns | frame graph, batch B | per frame |");
    println!("|---|---|---|---|---|");
    for (name, model) in &profile {
        for b in [1usize, 8, 32] {
            let (c, f) = graph_times(model, NEW_COLUMNS * b, b, args.seconds.min(2.0));
            println!(
                "| {name} | {b} | {c:.0} | {f:.0} | {:.0} |",
                (c + f) / b as f64
            );
        }
    }
    let median = |mut v: Vec<f64>| percentile(&mut v, 0.5);
    let count = rounds[0].1.len();
    if args.rounds > 1 {
        println!(
            "\nMedians over {} rounds (ratios: the median of each round's ratio):",
            args.rounds
        );
    }
    println!("\n| configuration | µs per session-frame | p99 frame round trip, µs | session-frames/s per core | M mult-adds per frame | % of fp32 peak | vs onnxruntime |");
    println!("|---|---|---|---|---|---|---|");
    for i in 0..count {
        let of =
            |f: &dyn Fn(f64, &[Row]) -> f64| median(rounds.iter().map(|(p, r)| f(*p, r)).collect());
        let r = &rounds[0].1[i];
        let per_frame = of(&|_, rows| rows[i].per_frame_us);
        let p99 = of(&|_, rows| rows[i].p99_us);
        let fps = of(&|_, rows| rows[i].frames_per_s);
        let pct = of(&|_, rows| {
            let gflops = 2.0 * rows[i].macs_per_frame * rows[i].frames_per_s / 1e9;
            let peak = rows[i].peak_gflops;
            if peak > 0.0 {
                100.0 * gflops / peak
            } else {
                f64::NAN
            }
        });
        let ratio = match args.no_baseline {
            true => "-".to_owned(),
            false => format!(
                "{:.2}x",
                of(&|_, rows| rows[i].frames_per_s / rows[0].frames_per_s)
            ),
        };
        println!(
            "| {} | {per_frame:.0} | {p99:.0} | {fps:.0} | {:.2} | {pct:.1}% | {ratio} |",
            r.name,
            r.macs_per_frame / 1e6,
        );
    }
    Ok(())
}
