//! The column STFT (MODELS.md, "Features"): column `c` is the 256-sample periodic-Hann window
//! over samples `[128 c - 256, 128 c)` (silence before the stream began), bins 0..127 of
//! its power, in dB against a fixed reference, mapped to [0, 1] by the manifest's affine
//! map and clamped; with a model's [`Normalisation`], each bin is first moved by the
//! stream's running mean of its speech (MODELS.md, "Normalisation"). The FFT plan and window are built once per process and shared; a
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
        self.scale_db(self.db(power))
    }

    /// Log power against the fixed reference.
    #[inline]
    pub fn db(&self, power: f32) -> f32 {
        10.0 * (power + self.power_floor).log10()
    }

    /// dB mapped to [0, 1].
    #[inline]
    pub fn scale_db(&self, db: f32) -> f32 {
        ((db - self.db_min) / (self.db_max - self.db_min)).clamp(0.0, 1.0)
    }
}

/// Per-session normalisation of the log spectrum (MODELS.md, "Normalisation"): a stream
/// keeps a running mean of each bin's dB over its speech columns and scales
/// `dB - mean + prior_db`, so a new voice, microphone or room is moved onto the training
/// corpus's long-term spectrum as the session goes, using no sample after the column.
#[derive(Debug, Clone, PartialEq)]
pub struct Normalisation {
    /// The training corpus's mean dB per bin over its speech: where the mean starts and
    /// where every session is moved to.
    pub prior_db: Vec<f32>,
    /// A column whose energy (dB of its bins' mean power) is at or below this is not
    /// speech: it neither moves the mean nor counts.
    pub gate_db: f32,
    /// Weight of the prior in speech columns: the mean moves by `1 / (prior_columns + n)`.
    pub prior_columns: f64,
    /// The step never falls below `1 / max_columns`, so the mean keeps following a
    /// session whose voice or room changes.
    pub max_columns: f64,
}

/// One stream's state of its [`Normalisation`].
#[derive(Debug, Clone, PartialEq)]
pub struct RunningMean {
    /// Mean dB per bin; f64 so a long session's updates do not drift from the training code.
    pub mean: Vec<f64>,
    /// Speech columns so far.
    pub speech_columns: u64,
}

impl RunningMean {
    fn new(norm: &Normalisation) -> Self {
        Self {
            mean: norm.prior_db.iter().map(|&v| f64::from(v)).collect(),
            speech_columns: 0,
        }
    }
}

/// What every stream of one model shares: the FFT plan, the window, the scaling.
pub struct StftPlan {
    fft: Arc<dyn RealToComplex<f32>>,
    window: Vec<f32>,
    scaling: Scaling,
    normalisation: Option<Normalisation>,
}

impl std::fmt::Debug for StftPlan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StftPlan")
            .field("scaling", &self.scaling)
            .field("normalised", &self.normalisation.is_some())
            .finish()
    }
}

impl StftPlan {
    pub fn new(scaling: Scaling, normalisation: Option<Normalisation>) -> Arc<Self> {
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
            normalisation,
        })
    }

    pub fn normalisation(&self) -> Option<&Normalisation> {
        self.normalisation.as_ref()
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
    /// The running mean, when the plan normalises.
    mean: Option<RunningMean>,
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
        let mean = plan.normalisation.as_ref().map(RunningMean::new);
        Self {
            plan,
            signal,
            base,
            next: first,
            mean,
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

    /// The running mean, when the plan normalises: the rest of the stream's state.
    pub fn running_mean(&self) -> Option<&RunningMean> {
        self.mean.as_ref()
    }

    /// A stream in the state [`Self::parts`] and [`Self::running_mean`] gave, or why those
    /// parts cannot be one.
    pub fn from_parts(
        plan: Arc<StftPlan>,
        base: i64,
        next: i64,
        signal: Vec<f32>,
        mean: Option<RunningMean>,
    ) -> Result<Self, String> {
        // `take_columns` keeps at least the overlap into `next`; the silence held before
        // the stream's start is under one FFT long.
        let keep = HOP as i64 * next - FFT_SIZE as i64;
        if next < 1 || base > keep || base < -(FFT_SIZE as i64) {
            return Err(format!(
                "the column stream's positions do not agree (first sample {base}, next column {next})"
            ));
        }
        match (&plan.normalisation, &mean) {
            (None, None) => {}
            (Some(norm), Some(m))
                if m.mean.len() == norm.prior_db.len() && m.mean.iter().all(|v| v.is_finite()) => {}
            (Some(_), Some(_)) => return Err("the running mean is not one of this model's".into()),
            (Some(_), None) => return Err("the model normalises but no running mean came".into()),
            (None, Some(_)) => {
                return Err("a running mean came for a model that does not normalise".into())
            }
        }
        Ok(Self {
            plan,
            signal,
            base,
            next,
            mean,
        })
    }

    /// Next column that `take_columns` will consider.
    pub fn next_column(&self) -> i64 {
        self.next
    }

    /// Emits columns `next..=last` into `out` (BINS floats each), only those at or
    /// after `keep_from`: older ones would fall out of the window unused (they are not
    /// computed at all unless the running mean needs them). Returns how many were
    /// written. Every sample they need must have arrived.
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
            let from = match self.mean {
                Some(_) => self.next,
                None => self.next.max(keep_from),
            };
            for c in from..=last {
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
                let spectrum = &work.spectrum[..BINS];
                match (&mut self.mean, &self.plan.normalisation) {
                    (Some(mean), Some(norm)) => {
                        let kept = c >= keep_from;
                        normalise(spectrum, scaling, norm, mean, kept.then_some(&mut *out));
                        written += kept as usize;
                    }
                    _ => {
                        out.extend(spectrum.iter().map(|z| scaling.apply(z.norm_sqr())));
                        written += 1;
                    }
                }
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

/// One column through the normalisation: moves the mean when the column is speech, and
/// appends its scaled bins to `out` when it is kept.
fn normalise(
    spectrum: &[Complex<f32>],
    scaling: Scaling,
    norm: &Normalisation,
    mean: &mut RunningMean,
    out: Option<&mut Vec<f32>>,
) {
    let mut db = [0.0f32; BINS];
    let mut power_sum = 0.0f64;
    for (d, z) in db.iter_mut().zip(spectrum) {
        let p = z.norm_sqr();
        power_sum += f64::from(p);
        *d = scaling.db(p);
    }
    let energy_db = 10.0 * (power_sum / BINS as f64 + f64::from(scaling.power_floor)).log10();
    if energy_db > f64::from(norm.gate_db) {
        mean.speech_columns += 1;
        let step = 1.0 / (norm.prior_columns + mean.speech_columns as f64).min(norm.max_columns);
        for (m, &d) in mean.mean.iter_mut().zip(&db) {
            *m += step * (f64::from(d) - *m);
        }
    }
    if let Some(out) = out {
        out.extend(
            db.iter()
                .zip(&mean.mean)
                .zip(&norm.prior_db)
                .map(|((&d, &m), &p)| scaling.scale_db((f64::from(d) - m + f64::from(p)) as f32)),
        );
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
        let plan = StftPlan::new(SCALING, None);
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
            let mut s = ColumnStream::new(StftPlan::new(SCALING, None), 1);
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

    /// A normalisation whose prior sits 6 dB under `signal`'s own spectrum, with a prior
    /// weight short enough that the test's signals reach `max_columns`.
    fn normalised_plan(signal: &[f32]) -> Arc<StftPlan> {
        let mut s = ColumnStream::new(StftPlan::new(SCALING, None), 1);
        s.push(signal);
        let last = s.available() as i64 / HOP as i64;
        let mut out = vec![];
        let n = s.take_columns(last, 1, &mut out);
        let prior_db = (0..BINS)
            .map(|k| {
                let mean = (0..n).map(|c| out[c * BINS + k]).sum::<f32>() / n as f32;
                mean * (SCALING.db_max - SCALING.db_min) + SCALING.db_min - 6.0
            })
            .collect();
        StftPlan::new(
            SCALING,
            Some(Normalisation {
                prior_db,
                gate_db: -60.0,
                prior_columns: 4.0,
                max_columns: 12.0,
            }),
        )
    }

    fn noise(len: usize, gain: f32) -> Vec<f32> {
        (0..len)
            .map(|i| ((i * 7919 % 1000) as f32 / 1000.0 - 0.5) * gain)
            .collect()
    }

    /// All columns from 1 on, pushed in pieces of `piece`, each batch from `keep_from`.
    fn stream(plan: &Arc<StftPlan>, signal: &[f32], piece: usize, skip: i64) -> Vec<f32> {
        let mut s = ColumnStream::new(Arc::clone(plan), 1);
        let mut out = vec![];
        for chunk in signal.chunks(piece) {
            s.push(chunk);
            let last = s.available() as i64 / HOP as i64;
            s.take_columns(last, last - skip, &mut out);
        }
        out
    }

    #[test]
    fn a_normalised_stream_moves_each_bin_by_its_running_mean_wherever_its_pieces_end() {
        let signal = noise(8000, 0.3);
        let plan = normalised_plan(&signal);
        let plain = stream(&StftPlan::new(SCALING, None), &signal, 8000, 1000);
        let normalised = stream(&plan, &signal, 8000, 1000);
        assert_eq!(plain.len(), normalised.len());
        // The prior is 6 dB under this signal: once the mean has moved onto the signal,
        // every bin not clamped comes out 6 dB (0.06) lower than unnormalised.
        let last = plain.len() / BINS - 1;
        for k in 0..BINS {
            let (p, n) = (plain[last * BINS + k], normalised[last * BINS + k]);
            if p > 0.1 && p < 0.9 {
                assert!((p - n - 0.06).abs() < 0.03, "bin {k}: {p} -> {n}");
            }
        }
        assert_eq!(normalised, stream(&plan, &signal, 333, 1000));
        assert_eq!(normalised, stream(&plan, &signal, 1, 1000));
    }

    #[test]
    fn columns_a_frame_does_not_keep_still_move_the_running_mean() {
        let signal = noise(8000, 0.3);
        let plan = normalised_plan(&signal);
        let all = stream(&plan, &signal, 1280, 1000);
        // Keeping only the newest column of each 10-column piece (and of the short last
        // one) must give exactly those columns of the full stream.
        let newest = stream(&plan, &signal, 1280, 0);
        let columns = all.len() / BINS;
        let kept: Vec<f32> = (1..=columns)
            .filter(|c| c % 10 == 0 || *c == columns)
            .flat_map(|c| all[(c - 1) * BINS..c * BINS].to_vec())
            .collect();
        assert_eq!(newest, kept);
    }

    #[test]
    fn a_normalised_stream_resumes_from_its_parts() {
        let signal = noise(9000, 0.2);
        let plan = normalised_plan(&signal);
        let whole = stream(&plan, &signal, 9000, 1000);
        let mut a = ColumnStream::new(Arc::clone(&plan), 1);
        let mut out = vec![];
        a.push(&signal[..4000]);
        a.take_columns(4000 / HOP as i64, 1, &mut out);
        let (base, next, held) = a.parts();
        let mean = a.running_mean().cloned();
        assert!(mean.as_ref().unwrap().speech_columns > 0);
        let mut b =
            ColumnStream::from_parts(Arc::clone(&plan), base, next, held.to_vec(), mean).unwrap();
        b.push(&signal[4000..]);
        b.take_columns(9000 / HOP as i64, 1, &mut out);
        assert_eq!(out, whole);
        let (base, next, held) = b.parts();
        let refused = ColumnStream::from_parts(Arc::clone(&plan), base, next, held.to_vec(), None)
            .unwrap_err();
        assert!(refused.contains("no running mean"), "{refused}");
    }

    #[test]
    fn silence_is_not_speech_and_stays_zero_under_normalisation() {
        let mut plan = normalised_plan(&noise(8000, 0.3));
        Arc::get_mut(&mut plan)
            .unwrap()
            .normalisation
            .as_mut()
            .unwrap()
            .gate_db = -35.0;
        let mut s = ColumnStream::new(Arc::clone(&plan), 1);
        s.push(&vec![0.0; 4096]);
        let mut out = vec![];
        s.take_columns(32, 1, &mut out);
        assert!(out.iter().all(|&v| v == 0.0));
        assert_eq!(s.running_mean().unwrap().speech_columns, 0);
    }
}
