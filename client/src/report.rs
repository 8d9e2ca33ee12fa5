//! Latency statistics (HDR histograms) and the load report, for humans and for `--json`.

use hdrhistogram::Histogram;
use serde::Serialize;

/// Microsecond-resolution latency histogram, 1 µs to 100 s, 3 significant figures.
pub fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 100_000_000, 3).expect("constant bounds are valid")
}

pub fn record(h: &mut Histogram<u64>, seconds: f64) {
    let us = (seconds * 1e6).round().clamp(1.0, 100_000_000.0) as u64;
    h.record(us)
        .expect("value is clamped into the histogram's bounds");
}

#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Percentiles {
    pub count: u64,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub p999_ms: f64,
    pub max_ms: f64,
}

impl Percentiles {
    pub fn of(h: &Histogram<u64>) -> Self {
        if h.is_empty() {
            return Self::default();
        }
        let ms = |q: f64| h.value_at_quantile(q) as f64 / 1000.0;
        Self {
            count: h.len(),
            p50_ms: ms(0.5),
            p90_ms: ms(0.9),
            p99_ms: ms(0.99),
            p999_ms: ms(0.999),
            max_ms: h.max() as f64 / 1000.0,
        }
    }

    pub fn row(&self) -> String {
        format!(
            "p50 {:>7.2}  p90 {:>7.2}  p99 {:>7.2}  p99.9 {:>7.2}  max {:>7.2} ms",
            self.p50_ms, self.p90_ms, self.p99_ms, self.p999_ms, self.max_ms
        )
    }
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct LoadReport {
    pub target: String,
    pub sessions: usize,
    pub started: usize,
    pub refused: usize,
    pub failed: usize,
    pub completed: usize,
    pub frames_expected: u64,
    pub frames_received: u64,
    /// Frames lost: owed for the audio and never received (over every reconnection).
    pub frames_missing: u64,
    pub frames_duplicated: u64,
    pub frames_out_of_order: u64,
    pub frames_per_second: f64,
    /// New connections sessions made to go on (resumed by token or snapshot).
    pub reconnects: u64,
    pub wall_seconds: f64,
    /// Client-side: from sending the chunk that completed a frame's window to receiving it.
    pub end_to_end: Percentiles,
    /// The server's own figure, carried in each frame.
    pub server: Percentiles,
    pub time_to_first_frame: Percentiles,
    /// A few error messages, for the human reading the report.
    pub errors: Vec<String>,
}

impl LoadReport {
    /// Every error that should fail a gate: refused, failed, missing or duplicated frames.
    pub fn error_count(&self) -> u64 {
        (self.refused + self.failed) as u64
            + self.frames_missing
            + self.frames_duplicated
            + self.frames_out_of_order
    }

    pub fn human(&self) -> String {
        let mut s = String::new();
        s += &format!("target            {}\n", self.target);
        s += &format!(
            "sessions          {} asked, {} started, {} completed, {} refused, {} failed\n",
            self.sessions, self.started, self.completed, self.refused, self.failed
        );
        s += &format!(
            "frames            {} expected, {} received, {} missing, {} duplicated, {} out of order\n",
            self.frames_expected, self.frames_received, self.frames_missing, self.frames_duplicated, self.frames_out_of_order
        );
        if self.reconnects > 0 {
            s += &format!("reconnects        {}\n", self.reconnects);
        }
        s += &format!(
            "throughput        {:.1} frames/s over {:.1} s\n",
            self.frames_per_second, self.wall_seconds
        );
        s += &format!("end-to-end        {}\n", self.end_to_end.row());
        s += &format!("server latency    {}\n", self.server.row());
        s += &format!("first frame       {}\n", self.time_to_first_frame.row());
        for e in &self.errors {
            s += &format!("error             {e}\n");
        }
        s
    }
}
