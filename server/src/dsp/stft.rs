//! The column STFT (MODELS.md, "Features"): column `c` is the 256-sample periodic-Hann window
//! over samples `[128 c - 256, 128 c)` (silence before the stream began), bins 0..127 of
//! its power, in dB against a fixed reference, mapped to [0, 1] by the manifest's affine
//! map and clamped. The FFT plan and window are built once per process and shared; a
//! stream owns only the samples not yet consumed. The FFT's work buffers are per thread:
//! a column is computed start to finish without yielding, so streams on one thread can
//! take turns with them, and hundreds of idle streams do not each keep 3 KiB of them.

use std::cell::RefCell;
use std::sync::Arc;

use realfft::num_complex::Complex;
use realfft::{RealFftPlanner, RealToComplex};

use super::{BINS, FFT_SIZE, HOP};

/// The fixed log-power scaling; its constants come from the model manifest.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scaling {
    /// Added to the power before the log, so silence maps to a finite (clamped) value.
    pub power_floor: f32,
    /// dB that maps to 0.
    pub db_min: f32,
    /// dB that maps to 1.
    pub db_max: f32,
}

impl Scaling {
    #[inline]
    pub fn apply(&self, power: f32) -> f32 {
        let db = 10.0 * (power + self.power_floor).log10();
        ((db - self.db_min) / (self.db_max - self.db_min)).clamp(0.0, 1.0)
    }
}

/// What every stream of one model shares: the FFT plan, the window, the scaling.
pub struct StftPlan {
    fft: Arc<dyn RealToComplex<f32>>,
    window: Vec<f32>,
    scaling: Scaling,
}

impl std::fmt::Debug for StftPlan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StftPlan")
            .field("scaling", &self.scaling)
            .finish()
    }
}

impl StftPlan {
    pub fn new(scaling: Scaling) -> Arc<Self> {
        let fft = RealFftPlanner::<f32>::new().plan_fft_forward(FFT_SIZE);
        let window = (0..FFT_SIZE)
            .map(|k| {
                (0.5 - 0.5 * (2.0 * std::f64::consts::PI * k as f64 / FFT_SIZE as f64).cos()) as f32
            })
            .collect();
        Arc::new(Self {
            fft,
            window,
            scaling,
        })
    }
}

/// The FFT's input, output and scratch: the same sizes for every plan (`FFT_SIZE`).
#[derive(Default)]
struct WorkBuffers {
    frame: Vec<f32>,
    spectrum: Vec<Complex<f32>>,
    scratch: Vec<Complex<f32>>,
}

thread_local! {
    static WORK: RefCell<WorkBuffers> = RefCell::default();
}

/// One stream's column maker: turns the 44.1 kHz signal into scaled columns in order.
pub struct ColumnStream {
    plan: Arc<StftPlan>,
    /// Samples from absolute index `base` on; older ones are no longer needed.
    signal: Vec<f32>,
    base: i64,
    /// Next column not yet emitted (or skipped).
    next: i64,
}

impl std::fmt::Debug for ColumnStream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ColumnStream")
            .field("base", &self.base)
            .field("next", &self.next)
            .finish()
    }
}

impl ColumnStream {
    /// A stream whose first column is `first` (usually column 1: the columns at and
    /// before 0 are silence, which the caller has already).
    pub fn new(plan: Arc<StftPlan>, first: i64) -> Self {
        let base = HOP as i64 * first - FFT_SIZE as i64;
        // Samples before 0 are silence: hold them as zeros so every column reads one slice.
        let signal = vec![0.0; (-base).max(0) as usize];
        let base = base.min(0);
        Self {
            plan,
            signal,
            base,
            next: first,
        }
    }

    /// 44.1 kHz samples received so far (absolute index one past the newest).
    pub fn available(&self) -> u64 {
        (self.base + self.signal.len() as i64).max(0) as u64
    }

    pub fn push(&mut self, samples: &[f32]) {
        super::extend_exact(&mut self.signal, samples);
    }

    /// The stream's whole state: the absolute index of its first held sample, its next
    /// column, and the samples held.
    pub fn parts(&self) -> (i64, i64, &[f32]) {
        (self.base, self.next, &self.signal)
    }

    /// A stream in the state [`Self::parts`] gave, or why those parts cannot be one.
    pub fn from_parts(
        plan: Arc<StftPlan>,
        base: i64,
        next: i64,
        signal: Vec<f32>,
    ) -> Result<Self, String> {
        // `take_columns` keeps at least the overlap into `next`; the silence held before
        // the stream's start is under one FFT long.
        let keep = HOP as i64 * next - FFT_SIZE as i64;
        if next < 1 || base > keep || base < -(FFT_SIZE as i64) {
            return Err(format!(
                "the column stream's positions do not agree (first sample {base}, next column {next})"
            ));
        }
        Ok(Self {
            plan,
            signal,
            base,
            next,
        })
    }

    /// Next column that `take_columns` will consider.
    pub fn next_column(&self) -> i64 {
        self.next
    }

    /// Emits columns `next..=last` into `out` (BINS floats each), computing only those
    /// at or after `keep_from`: older ones would fall out of the window unused.
    /// Returns how many were written. Every sample they need must have arrived.
    pub fn take_columns(&mut self, last: i64, keep_from: i64, out: &mut Vec<f32>) -> usize {
        assert!(
            HOP as i64 * last <= self.base + self.signal.len() as i64,
            bug!("column {} needs samples not yet received"),
            last
        );
        let mut written = 0;
        WORK.with_borrow_mut(|work| {
            let fft = &self.plan.fft;
            if work.frame.len() != FFT_SIZE {
                work.frame = fft.make_input_vec();
                work.spectrum = fft.make_output_vec();
                work.scratch = fft.make_scratch_vec();
            }
            let scaling = self.plan.scaling;
            for c in self.next.max(keep_from)..=last {
                let start = (HOP as i64 * c - FFT_SIZE as i64 - self.base) as usize;
                for ((f, s), w) in work
                    .frame
                    .iter_mut()
                    .zip(&self.signal[start..start + FFT_SIZE])
                    .zip(&self.plan.window)
                {
                    *f = s * w;
                }
                fft.process_with_scratch(&mut work.frame, &mut work.spectrum, &mut work.scratch)
                    .expect(bug!("buffers come from a plan of this size"));
                out.extend(
                    work.spectrum[..BINS]
                        .iter()
                        .map(|z| scaling.apply(z.norm_sqr())),
                );
                written += 1;
            }
        });
        self.next = self.next.max(last + 1);
        // The next column starts 128 samples after this one did.
        let keep = HOP as i64 * self.next - FFT_SIZE as i64;
        if keep > self.base {
            let drop = ((keep - self.base) as usize).min(self.signal.len());
            self.signal.drain(..drop);
            self.base += drop as i64;
            // Between frames a stream holds only the overlap into the next column (and
            // what arrived past this frame's window); the room a frame needed goes back.
            self.signal.shrink_to_fit();
        }
        written
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SCALING: Scaling = Scaling {
        power_floor: 1e-10,
        db_min: -60.0,
        db_max: 40.0,
    };

    #[test]
    fn silence_is_zero_and_a_full_scale_tone_is_near_the_top() {
        let plan = StftPlan::new(SCALING);
        let mut s = ColumnStream::new(plan, 1);
        s.push(&vec![0.0; 1024]);
        let mut out = vec![];
        assert_eq!(s.take_columns(8, 1, &mut out), 8);
        assert!(out.iter().all(|&v| v == 0.0));
        // Bin 16 of a 256-point FFT at 44.1 kHz.
        let f = 16.0 * 44_100.0 / 256.0;
        let tone: Vec<f32> = (1024..4096)
            .map(|i| (2.0 * std::f64::consts::PI * f * i as f64 / 44_100.0).sin() as f32)
            .collect();
        s.push(&tone);
        out.clear();
        s.take_columns(30, 30, &mut out);
        // |X| = 64 for a unit sine under a 256-point Hann: 36.1 dB.
        let expect = (36.12 + 60.0) / 100.0;
        assert!((out[16] - expect).abs() < 1e-3, "{}", out[16]);
        assert!(out[40] < 0.2, "far bins stay low: {}", out[40]);
    }

    #[test]
    fn columns_do_not_depend_on_how_the_signal_arrives() {
        let signal: Vec<f32> = (0..5000)
            .map(|i| ((i * 7919 % 1000) as f32 / 1000.0 - 0.5) * 0.3)
            .collect();
        let make = |pieces: usize| {
            let mut s = ColumnStream::new(StftPlan::new(SCALING), 1);
            let mut out = vec![];
            for chunk in signal.chunks(pieces) {
                s.push(chunk);
                let last = s.available() as i64 / HOP as i64;
                s.take_columns(last, 0, &mut out);
            }
            out
        };
        assert_eq!(make(1), make(5000));
        assert_eq!(make(333), make(128));
    }
}
