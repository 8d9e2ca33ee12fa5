//! Resampling of the client's rate to 44.1 kHz, with its delay compensated: the first
//! `delay` output samples are dropped and the stream is flushed with silence at its end,
//! so output sample `j` is the signal at time `j / 44100` and timestamps hold at every rate.
//!
//! Two paths, chosen by the rate:
//!
//! - **Rates with a short period against 44.1 kHz** (8, 11.025, 12, 16, 22.05, 24, 32,
//!   48, 88.2, 96 kHz and every other rate whose ratio to 44.1 kHz repeats within 10 ms):
//!   rubato's FFT resampler (band-limited, fixed in and out chunk sizes). Its chunk is a
//!   whole period of the ratio, so at a rate like 16001 Hz it would be a whole second of
//!   audio, of delay and of buffers; those rates take the other path.
//! - **Every other rate**: rubato's asynchronous sinc resampler, with a fixed input chunk
//!   of 72 samples whatever the ratio, so what it holds back stays a few milliseconds.
//!
//! Streams share what can be shared. A rubato FFT resampler keeps its filter, its two FFT
//! plans and its work buffers once per instance, and per channel only the overlap of its
//! last chunk, a small part of the whole. So a [`ResamplerBank`]
//! keeps instances of [`GROUP_CHANNELS`] channels per input rate, and each stream leases
//! one channel of one. Processing a chunk locks that instance for its few microseconds.
//! Output is bit for bit what a resampler of its own would give. The sinc resampler keeps
//! one fractional position for all its channels, so each stream has an instance of its
//! own; what is large in it, the table of interpolated sincs, is shared by all streams at
//! the rate. Everything a rate holds is freed when its last stream goes.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, Weak};

use rubato::sinc_interpolator::{ScalarInterpolator, SincInterpolator};
use rubato::{FftFixedInOut, Resampler as _, SincFixedIn, SincInterpolationType, WindowFunction};

use super::SAMPLE_RATE;

/// Lowest input rate a session may declare (narrow-band telephony).
pub const MIN_RATE: u32 = 8_000;
/// Highest input rate a session may declare.
pub const MAX_RATE: u32 = 96_000;
/// Streams per shared resampler instance: enough that an instance's fixed 15-25 KiB is
/// under 1 KiB a stream, few enough that a server with a handful of sessions at a rate
/// does not hold much more than it uses.
pub const GROUP_CHANNELS: usize = 32;
/// Taps of the sinc filter, at the lower of the two rates. Speech features need little
/// more than the band below 8 kHz kept clean, and each tap is a multiply per output sample.
const SINC_LEN: usize = 64;
/// Sub-sample positions of the sinc table; the resampler interpolates linearly between
/// two of them.
const SINC_OVERSAMPLING: usize = 128;

#[derive(Debug, thiserror::Error)]
pub enum ResampleError {
    #[error("sample rate {0} Hz is out of range: facestream takes {MIN_RATE} to {MAX_RATE} Hz")]
    RateOutOfRange(u32),
    #[error("cannot build a resampler from {rate} Hz: {reason}")]
    Construction { rate: u32, reason: String },
}

/// Whether `rate` takes the FFT path: its ratio to 44.1 kHz repeats every
/// `rate / gcd(rate, 44100)` input samples, the FFT resampler's smallest chunk, and that
/// must be at most 10 ms of input.
fn fft_path(rate: u32) -> bool {
    let (mut a, mut b) = (rate, SAMPLE_RATE);
    while b != 0 {
        (a, b) = (b, a % b);
    }
    (rate / a) * 100 <= rate
}

/// The shared parts of a process's resamplers, by input rate. They go when their last
/// stream does.
#[derive(Default)]
pub struct ResamplerBank {
    groups: Mutex<HashMap<u32, Vec<Weak<Group>>>>,
    sincs: Mutex<HashMap<u32, Weak<ScalarInterpolator<f32>>>>,
}

impl std::fmt::Debug for ResamplerBank {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ResamplerBank")
            .field("instances", &self.instances())
            .finish()
    }
}

impl ResamplerBank {
    pub fn new() -> Self {
        Self::default()
    }

    /// A resampler from `rate` to 44.1 kHz for one stream (pass-through at 44.1 kHz).
    pub fn resampler(&self, rate: u32) -> Result<Resampler, ResampleError> {
        if !(MIN_RATE..=MAX_RATE).contains(&rate) {
            return Err(ResampleError::RateOutOfRange(rate));
        }
        let path = if rate == SAMPLE_RATE {
            Path::Through
        } else if fft_path(rate) {
            Path::Shared(self.lease(rate)?)
        } else {
            Path::Own(Box::new(OwnSinc::new(rate, self.sinc_table(rate))?))
        };
        let (skip, reach) = match &path {
            Path::Through => (0, 0.0),
            Path::Shared(l) => (l.group.chunk_out / 2, (l.group.chunk_out / 2) as f64),
            Path::Own(s) => (s.delay, s.reach),
        };
        Ok(Resampler {
            rate,
            path,
            pending: Vec::new(),
            last_chunk: Vec::new(),
            skip,
            delay: skip,
            reach,
            input_samples: 0,
            finished: false,
        })
    }

    /// A resampler in the state `state` describes ([`Resampler::state`]): a clean channel
    /// runs the last chunk again, which leaves it the overlap it had (an FFT chunk's
    /// overlap depends on that chunk alone), and the output of that run is dropped.
    pub fn restore(&self, rate: u32, state: ResamplerState) -> Result<Resampler, String> {
        let mut r = self.resampler(rate).map_err(|e| e.to_string())?;
        let chunk_in = match &r.path {
            Path::Through => 0,
            Path::Shared(lease) => lease.group.chunk_in,
            Path::Own(_) => {
                return Err(format!(
                    "{rate} Hz takes the sinc resampler, whose position cannot be restored"
                ))
            }
        };
        if !state.last_chunk.is_empty() && state.last_chunk.len() != chunk_in {
            return Err(format!(
                "the resampler's last chunk holds {} samples; at {rate} Hz a chunk is {chunk_in}",
                state.last_chunk.len()
            ));
        }
        if state.skip > r.delay || state.pending.len() as u64 > state.input_samples {
            return Err("the resampler's counts do not agree".into());
        }
        if let Path::Shared(lease) = &r.path {
            if !state.last_chunk.is_empty() {
                let mut discard = Vec::with_capacity(lease.group.chunk_out);
                lease
                    .group
                    .process(lease.channel, &state.last_chunk, &mut 0, &mut discard);
            }
        }
        r.pending = state.pending;
        r.last_chunk = state.last_chunk;
        r.skip = state.skip;
        r.input_samples = state.input_samples;
        Ok(r)
    }

    fn lease(&self, rate: u32) -> Result<Lease, ResampleError> {
        let mut groups = self.groups.lock().unwrap_or_else(|e| e.into_inner());
        groups.retain(|_, list| {
            list.retain(|g| g.strong_count() > 0);
            !list.is_empty()
        });
        let list = groups.entry(rate).or_default();
        for group in list.iter().filter_map(Weak::upgrade) {
            if let Some(channel) = group.claim() {
                return Ok(Lease { group, channel });
            }
        }
        let group = Arc::new(Group::new(rate)?);
        let channel = group.claim().expect("a new instance has free channels");
        list.push(Arc::downgrade(&group));
        Ok(Lease { group, channel })
    }

    /// The sinc table of `rate`, built by the first stream at that rate.
    fn sinc_table(&self, rate: u32) -> Arc<ScalarInterpolator<f32>> {
        let mut sincs = self.sincs.lock().unwrap_or_else(|e| e.into_inner());
        sincs.retain(|_, t| t.strong_count() > 0);
        if let Some(table) = sincs.get(&rate).and_then(Weak::upgrade) {
            return table;
        }
        let ratio = f64::from(SAMPLE_RATE) / f64::from(rate);
        let window = WindowFunction::BlackmanHarris2;
        // Below the lower of the two Nyquist frequencies, whichever way the rate goes.
        let cutoff = rubato::calculate_cutoff::<f32>(SINC_LEN, window) * (ratio.min(1.0) as f32);
        let table = Arc::new(ScalarInterpolator::new(
            SINC_LEN,
            SINC_OVERSAMPLING,
            cutoff,
            window,
        ));
        sincs.insert(rate, Arc::downgrade(&table));
        table
    }

    /// Live shared FFT instances and sinc tables, over all rates.
    pub fn instances(&self) -> usize {
        let groups = self.groups.lock().unwrap_or_else(|e| e.into_inner());
        let sincs = self.sincs.lock().unwrap_or_else(|e| e.into_inner());
        groups
            .values()
            .flatten()
            .filter(|g| g.strong_count() > 0)
            .count()
            + sincs.values().filter(|t| t.strong_count() > 0).count()
    }
}

/// One rubato instance of [`GROUP_CHANNELS`] channels and which of them are free.
struct Group {
    chunk_in: usize,
    chunk_out: usize,
    /// A chunk of silence: running it through a channel clears its overlap exactly (the
    /// transform of zeros is zeros), so the next stream on it starts clean.
    zeros: Vec<f32>,
    inner: Mutex<GroupInner>,
}

struct GroupInner {
    fft: FftFixedInOut<f32>,
    free: Vec<usize>,
    /// One channel's output of one chunk.
    out: Vec<f32>,
}

impl Group {
    fn new(rate: u32) -> Result<Self, ResampleError> {
        // About 5 ms of input per chunk: short enough to add little latency, long enough
        // for a good anti-aliasing filter (its length is the chunk length).
        let chunk = (rate as usize / 200).max(64);
        let fft =
            FftFixedInOut::<f32>::new(rate as usize, SAMPLE_RATE as usize, chunk, GROUP_CHANNELS)
                .map_err(|e| ResampleError::Construction {
                rate,
                reason: e.to_string(),
            })?;
        let (chunk_in, chunk_out) = (fft.input_frames_next(), fft.output_frames_max());
        Ok(Self {
            chunk_in,
            chunk_out,
            zeros: vec![0.0; chunk_in],
            inner: Mutex::new(GroupInner {
                fft,
                free: (0..GROUP_CHANNELS).rev().collect(),
                out: vec![0.0; chunk_out],
            }),
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, GroupInner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn claim(&self) -> Option<usize> {
        self.lock().free.pop()
    }

    /// Runs every whole chunk of `input` through `channel`, appending the output past the
    /// first `*skip` samples to `out`. Returns how many input samples were used.
    fn process(
        &self,
        channel: usize,
        input: &[f32],
        skip: &mut usize,
        out: &mut Vec<f32>,
    ) -> usize {
        let mut inner = self.lock();
        let GroupInner {
            fft,
            out: chunk_out,
            ..
        } = &mut *inner;
        let mut mask = [false; GROUP_CHANNELS];
        mask[channel] = true;
        let mut used = 0;
        while input.len() - used >= self.chunk_in {
            let mut ins: [&[f32]; GROUP_CHANNELS] = [&[]; GROUP_CHANNELS];
            ins[channel] = &input[used..used + self.chunk_in];
            let mut outs: [&mut [f32]; GROUP_CHANNELS] =
                std::array::from_fn(|_| Default::default());
            outs[channel] = &mut chunk_out[..];
            let (_, produced) = fft
                .process_into_buffer(&ins, &mut outs, Some(&mask))
                .expect(bug!("buffers are sized by the resampler itself"));
            used += self.chunk_in;
            append_past_skip(&chunk_out[..produced], skip, out);
        }
        used
    }
}

/// Appends `produced` to `out`, less what of the delay is still to drop.
fn append_past_skip(produced: &[f32], skip: &mut usize, out: &mut Vec<f32>) {
    let drop = (*skip).min(produced.len());
    *skip -= drop;
    out.extend_from_slice(&produced[drop..]);
}

/// A stream's channel of a shared instance; handed back, cleared, on drop.
struct Lease {
    group: Arc<Group>,
    channel: usize,
}

impl Drop for Lease {
    fn drop(&mut self) {
        let mut discard = Vec::with_capacity(self.group.chunk_out);
        self.group
            .process(self.channel, &self.group.zeros, &mut 0, &mut discard);
        self.group.lock().free.push(self.channel);
    }
}

/// The rate's shared sinc table, as the sinc resampler wants its interpolator.
struct SharedSincs(Arc<ScalarInterpolator<f32>>);

impl SincInterpolator<f32> for SharedSincs {
    fn get_sinc_interpolated(&self, wave: &[f32], index: usize, subindex: usize) -> f32 {
        self.0.get_sinc_interpolated(wave, index, subindex)
    }

    fn len(&self) -> usize {
        self.0.len()
    }

    fn nbr_sincs(&self) -> usize {
        self.0.nbr_sincs()
    }
}

/// A stream's own sinc resampler, run as input arrives: its output count per chunk varies
/// with the fractional position, so what is ready is known only once it is made.
struct OwnSinc {
    /// One channel; its interpolator is the rate's shared table.
    sinc: SincFixedIn<f32>,
    /// Output samples of delay to drop, in whole samples.
    delay: usize,
    /// How far past a sample the input must reach before that sample is made, in 44.1 kHz
    /// samples: the filter's half length and rubato's margin.
    reach: f64,
    /// Input samples per call, fixed for the resampler's life.
    chunk_in: usize,
    /// One chunk's output.
    chunk_out: Vec<f32>,
    /// 44.1 kHz samples made and not yet drained.
    done: Vec<f32>,
}

impl OwnSinc {
    fn new(rate: u32, table: Arc<ScalarInterpolator<f32>>) -> Result<Self, ResampleError> {
        // Input waits for a whole chunk, and a frame whose window ends in a partial one
        // waits for the client's next message: so the chunk is as short as rubato allows
        // (longer than the filter and the step at every ratio), under 10 ms at 8 kHz and
        // under 1 ms at 96 kHz. rubato's variable chunk size cannot be used instead: it
        // shifts its history by the new size, not the last one.
        let chunk_in = SINC_LEN + 8;
        let sinc = SincFixedIn::new_with_interpolator(
            f64::from(SAMPLE_RATE) / f64::from(rate),
            1.0,
            SincInterpolationType::Linear,
            Box::new(SharedSincs(table)),
            chunk_in,
            1,
        )
        .map_err(|e| ResampleError::Construction {
            rate,
            reason: e.to_string(),
        })?;
        let chunk_out = vec![0.0; sinc.output_frames_max()];
        // Output sample n is the input at (n + 1) input steps less one input sample (not
        // the half filter `output_delay` says), which makes it `ratio - 1` output samples
        // late: dropped, rounded, when upsampling; when downsampling it is under one
        // output sample early, which is left.
        let ratio = f64::from(SAMPLE_RATE) / f64::from(rate);
        let delay = (ratio - 1.0).max(0.0).round() as usize;
        // rubato makes an output only once the input reaches half the filter, a sample and
        // a step past it.
        let reach = (SINC_LEN / 2 + 2) as f64 * ratio + ratio.recip().ceil() * ratio;
        Ok(Self {
            sinc,
            delay,
            reach,
            chunk_in,
            chunk_out,
            done: Vec::new(),
        })
    }

    /// Runs every whole chunk of `input` through, appending the output past the first
    /// `*skip` samples to `out`. Returns how many input samples were used.
    fn process(&mut self, input: &[f32], skip: &mut usize, out: &mut Vec<f32>) -> usize {
        let mut used = 0;
        while input.len() - used >= self.chunk_in {
            let (_, produced) = self
                .sinc
                .process_into_buffer(
                    &[&input[used..used + self.chunk_in]],
                    &mut [&mut self.chunk_out[..]],
                    None,
                )
                .expect(bug!("buffers are sized by the resampler itself"));
            used += self.chunk_in;
            append_past_skip(&self.chunk_out[..produced], skip, out);
        }
        used
    }
}

/// How one stream's audio reaches 44.1 kHz.
enum Path {
    /// The input is already at 44.1 kHz.
    Through,
    /// A channel of a shared FFT instance.
    Shared(Lease),
    /// A sinc resampler of its own.
    Own(Box<OwnSinc>),
}

/// What a resampler on the FFT path (or pass-through) needs to go on elsewhere exactly.
#[derive(Debug, Clone, PartialEq)]
pub struct ResamplerState {
    pub input_samples: u64,
    /// Delay samples still to drop from the output.
    pub skip: usize,
    /// Input waiting, at the input rate.
    pub pending: Vec<f32>,
    /// The last chunk the FFT ran (empty before the first, and at 44.1 kHz).
    pub last_chunk: Vec<f32>,
}

/// One stream's resampler; pass-through at 44.1 kHz.
pub struct Resampler {
    rate: u32,
    path: Path,
    /// Input samples waiting for a whole resampler chunk.
    pending: Vec<f32>,
    /// The last chunk the shared FFT ran for this stream: what its overlap came from, so
    /// [`ResamplerBank::restore`] can rebuild it.
    last_chunk: Vec<f32>,
    /// Delay samples not yet dropped from the front of the output.
    skip: usize,
    delay: usize,
    /// What the delay is in time, in 44.1 kHz samples: how far past a sample the input must
    /// reach before that sample leaves (the dropped delay, or on the sinc path the
    /// filter's reach).
    reach: f64,
    input_samples: u64,
    finished: bool,
}

impl std::fmt::Debug for Resampler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Resampler")
            .field("rate", &self.rate)
            .field("delay", &self.delay)
            .finish()
    }
}

impl Resampler {
    /// The resampler's delay, in seconds: how much input past a sample must arrive before
    /// that sample leaves the resampler. Compensated, but it is real latency.
    pub fn delay_seconds(&self) -> f64 {
        self.reach / f64::from(SAMPLE_RATE)
    }

    /// What compensation cannot remove, in 44.1 kHz samples: the FFT path delays by half
    /// its output chunk, half a sample more than is dropped when that chunk is odd; the
    /// sinc path by a fraction of a sample below its whole delay.
    #[cfg(test)]
    fn residual_delay_samples(&self) -> f64 {
        match &self.path {
            Path::Through => 0.0,
            Path::Shared(l) => (l.group.chunk_out % 2) as f64 / 2.0,
            Path::Own(_) => f64::from(SAMPLE_RATE) / f64::from(self.rate) - 1.0 - self.delay as f64,
        }
    }

    pub fn input_samples(&self) -> u64 {
        self.input_samples
    }

    /// The state [`ResamplerBank::restore`] rebuilds this resampler from; `None` on the
    /// sinc path, whose fractional position rubato does not give out.
    pub fn state(&self) -> Option<ResamplerState> {
        if matches!(self.path, Path::Own(_)) || self.finished {
            return None;
        }
        Some(ResamplerState {
            input_samples: self.input_samples,
            skip: self.skip,
            pending: self.pending.clone(),
            last_chunk: self.last_chunk.clone(),
        })
    }

    /// 44.1 kHz samples owed for all the input so far, once flushed.
    pub fn output_target(&self) -> u64 {
        (self.input_samples * u64::from(SAMPLE_RATE)).div_ceil(u64::from(self.rate))
    }

    /// Takes `input`. The FFT path does not resample it yet ([`Self::drain`] does, when
    /// the output is wanted): until then it waits at its own rate, at 8-22 kHz 2-5 times
    /// smaller than the 44.1 kHz it becomes. The sinc path resamples every whole chunk now.
    pub fn defer(&mut self, input: &[f32]) {
        assert!(!self.finished, bug!("input after finish"));
        self.input_samples += input.len() as u64;
        super::extend_exact(&mut self.pending, input);
        if let Path::Own(own) = &mut self.path {
            let mut done = std::mem::take(&mut own.done);
            let used = own.process(&self.pending, &mut self.skip, &mut done);
            own.done = done;
            self.pending.drain(..used);
        }
    }

    /// 44.1 kHz samples that [`Self::drain`] would emit now.
    pub fn ready(&self) -> u64 {
        match &self.path {
            Path::Through => self.pending.len() as u64,
            Path::Shared(lease) => {
                let chunks = (self.pending.len() / lease.group.chunk_in) as u64;
                (chunks * lease.group.chunk_out as u64).saturating_sub(self.skip as u64)
            }
            Path::Own(own) => own.done.len() as u64,
        }
    }

    /// Resamples every whole chunk of deferred input, appending the output to `out`.
    pub fn drain(&mut self, out: &mut Vec<f32>) {
        self.drain_at_least(u64::MAX, out);
    }

    /// Resamples deferred input until `want` samples have been appended to `out` (or no
    /// whole chunk is left); the rest keeps waiting. Returns how many were appended: at
    /// least `want.min(self.ready())`, less than a chunk more.
    pub fn drain_at_least(&mut self, want: u64, out: &mut Vec<f32>) -> u64 {
        let start = out.len();
        let want = usize::try_from(want).unwrap_or(usize::MAX);
        match &mut self.path {
            Path::Through => {
                let n = self.pending.len().min(want);
                out.extend_from_slice(&self.pending[..n]);
                self.pending.drain(..n);
            }
            Path::Own(own) => {
                let n = own.done.len().min(want);
                out.extend_from_slice(&own.done[..n]);
                own.done.drain(..n);
            }
            Path::Shared(lease) => {
                let (chunk_in, chunk_out) = (lease.group.chunk_in, lease.group.chunk_out);
                let chunks = (want.saturating_add(self.skip).div_ceil(chunk_out))
                    .min(self.pending.len() / chunk_in);
                let used = lease.group.process(
                    lease.channel,
                    &self.pending[..chunks * chunk_in],
                    &mut self.skip,
                    out,
                );
                if used > 0 {
                    self.last_chunk.clear();
                    self.last_chunk
                        .extend_from_slice(&self.pending[used - chunk_in..used]);
                }
                self.pending.drain(..used);
            }
        }
        (out.len() - start) as u64
    }

    /// Resamples `input`, appending every 44.1 kHz sample it completes to `out` (the
    /// tests' shorthand; sessions defer and drain at frame time).
    #[cfg(test)]
    pub fn push(&mut self, input: &[f32], out: &mut Vec<f32>) {
        self.defer(input);
        self.drain(out);
    }

    /// Flushes the delayed tail with silence so that exactly [`Self::output_target`]
    /// samples have been emitted in all; `emitted` is how many were emitted before.
    pub fn finish(&mut self, emitted: u64, out: &mut Vec<f32>) {
        let start = out.len();
        self.drain(out);
        self.finished = true;
        let target = self.output_target();
        let mut total = emitted + (out.len() - start) as u64;
        while total < target {
            match &mut self.path {
                Path::Through => break,
                Path::Shared(lease) => {
                    self.pending.resize(lease.group.chunk_in, 0.0);
                    lease
                        .group
                        .process(lease.channel, &self.pending, &mut self.skip, out);
                }
                Path::Own(own) => {
                    self.pending.resize(own.chunk_in, 0.0);
                    own.process(&self.pending, &mut self.skip, out);
                }
            }
            self.pending.clear();
            total = emitted + (out.len() - start) as u64;
        }
        out.truncate(start + (target - emitted) as usize);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(rate: u32, input: &[f32], chunk: usize) -> Vec<f32> {
        let mut r = ResamplerBank::new().resampler(rate).unwrap();
        let mut out = vec![];
        for c in input.chunks(chunk) {
            r.push(c, &mut out);
        }
        let emitted = out.len() as u64;
        r.finish(emitted, &mut out);
        out
    }

    #[test]
    fn rates_out_of_range_are_refused() {
        assert!(matches!(
            ResamplerBank::new().resampler(7_999),
            Err(ResampleError::RateOutOfRange(7_999))
        ));
        assert!(ResamplerBank::new().resampler(96_001).is_err());
        for rate in [
            8_000, 11_025, 16_000, 22_050, 24_000, 32_000, 44_100, 48_000, 88_200, 96_000,
        ] {
            ResamplerBank::new().resampler(rate).unwrap();
        }
    }

    #[test]
    fn output_length_is_exact_and_independent_of_chunking() {
        for rate in [8_000u32, 16_000, 22_050, 48_000, 96_000, 16_001, 44_099] {
            let n = rate as usize / 3 + 17;
            let input: Vec<f32> = (0..n).map(|i| (i as f32 * 0.01).sin() * 0.5).collect();
            let a = run(rate, &input, 7);
            let b = run(rate, &input, 1000);
            assert_eq!(
                a.len() as u64,
                (n as u64 * 44_100).div_ceil(rate as u64),
                "rate {rate}"
            );
            assert_eq!(a, b, "rate {rate}: chunking changed the output");
        }
    }

    #[test]
    fn delay_is_compensated() {
        // A 1 kHz tone must come out in phase with the same tone at 44.1 kHz, on both paths.
        let f = 1000.0f64;
        for rate in [16_000u32, 16_001, 44_099, 95_999] {
            let input: Vec<f32> = (0..rate)
                .map(|i| {
                    (2.0 * std::f64::consts::PI * f * f64::from(i) / f64::from(rate)).sin() as f32
                })
                .collect();
            let out = run(rate, &input, 320);
            let residual = ResamplerBank::new()
                .resampler(rate)
                .unwrap()
                .residual_delay_samples();
            let mut err = 0.0f64;
            for (j, &y) in out.iter().enumerate().skip(2_000).take(40_000) {
                let x = (2.0 * std::f64::consts::PI * f * (j as f64 - residual) / 44_100.0).sin();
                err = err.max((x - f64::from(y)).abs());
            }
            assert!(err < 0.02, "rate {rate}: resampled tone is off by {err}");
        }
    }

    #[test]
    fn rates_take_the_path_their_period_allows() {
        for rate in [
            8_000, 11_025, 12_000, 16_000, 22_050, 24_000, 32_000, 48_000, 88_200, 96_000,
        ] {
            assert!(fft_path(rate), "{rate} Hz");
        }
        for rate in [16_001, 44_099, 95_999, 8_001, 47_999] {
            assert!(!fft_path(rate), "{rate} Hz");
        }
    }

    #[test]
    fn every_rate_is_prompt() {
        // However odd the rate, a 44.1 kHz sample leaves the resampler (compensated) once
        // at most 16 ms more input has arrived; exactly, the output lags by no more than
        // the reach it reports and the input still gathering into a chunk.
        for rate in [
            8_000u32, 8_001, 16_000, 16_001, 22_051, 44_099, 48_000, 60_013, 95_999, 96_000,
        ] {
            let mut r = ResamplerBank::new().resampler(rate).unwrap();
            let mut out = Vec::new();
            let step = (rate / 1000) as usize;
            let mut fed = 0usize;
            while fed < rate as usize / 2 {
                r.push(&signal(step, 1), &mut out);
                fed += step;
                let expected = fed as f64 * 44_100.0 / f64::from(rate);
                let behind = expected - out.len() as f64;
                assert!(
                    behind / 44.1 <= 16.0,
                    "rate {rate}: output {:.1} ms behind the input, after {fed} samples",
                    behind / 44.1
                );
                let gathering = r.pending.len() as f64 * 44_100.0 / f64::from(rate);
                assert!(
                    behind <= r.reach + gathering + 1.0,
                    "rate {rate}: {behind:.1} samples behind, more than the reach {:.1} and {gathering:.1} gathering",
                    r.reach
                );
            }
        }
    }

    #[test]
    fn odd_rates_share_one_table_and_free_it() {
        let bank = ResamplerBank::new();
        let streams: Vec<Resampler> = (0..10).map(|_| bank.resampler(16_001).unwrap()).collect();
        let other = bank.resampler(44_099).unwrap();
        assert_eq!(bank.instances(), 2);
        drop(streams);
        assert_eq!(bank.instances(), 1);
        drop(other);
        assert_eq!(bank.instances(), 0);
        // A new rate prunes the entries of rates no longer in use.
        let _again = bank.resampler(22_051).unwrap();
        assert_eq!(bank.sincs.lock().unwrap().len(), 1);
    }

    #[test]
    fn content_above_the_output_band_is_removed() {
        // 30 kHz at 96 kHz is above 22.05 kHz: it must not alias into the output.
        for rate in [96_000u32, 95_999] {
            let input: Vec<f32> = (0..rate)
                .map(|i| {
                    (2.0 * std::f64::consts::PI * 30_000.0 * f64::from(i) / f64::from(rate)).sin()
                        as f32
                })
                .collect();
            let out = run(rate, &input, 960);
            let rms = (out[4000..40000]
                .iter()
                .map(|x| f64::from(*x).powi(2))
                .sum::<f64>()
                / 36000.0)
                .sqrt();
            assert!(rms < 0.01, "rate {rate}: aliased energy {rms}");
        }
    }

    fn signal(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| (i as f32 * 0.013 * (seed + 1) as f32).sin() * 0.4 + (i % 7) as f32 * 0.01)
            .collect()
    }

    #[test]
    fn streams_sharing_an_instance_get_what_they_would_alone() {
        for rate in [8_000u32, 16_000, 48_000] {
            let inputs: Vec<Vec<f32>> = (0..40)
                .map(|k| signal(rate as usize / 4 + k, k as u32))
                .collect();
            let alone: Vec<Vec<f32>> = inputs.iter().map(|x| run(rate, x, 333)).collect();
            let bank = ResamplerBank::new();
            let mut streams: Vec<Resampler> = inputs
                .iter()
                .map(|_| bank.resampler(rate).unwrap())
                .collect();
            assert_eq!(
                bank.instances(),
                40usize.div_ceil(GROUP_CHANNELS),
                "rate {rate}"
            );
            let mut outs = vec![Vec::new(); inputs.len()];
            // Interleaved, with chunk sizes that differ per stream.
            let mut at = vec![0usize; inputs.len()];
            while at.iter().zip(&inputs).any(|(a, x)| a < &x.len()) {
                for (k, s) in streams.iter_mut().enumerate() {
                    let n = (50 + 37 * k).min(inputs[k].len() - at[k]);
                    s.push(&inputs[k][at[k]..at[k] + n], &mut outs[k]);
                    at[k] += n;
                }
            }
            for (k, s) in streams.iter_mut().enumerate() {
                let emitted = outs[k].len() as u64;
                s.finish(emitted, &mut outs[k]);
                assert_eq!(outs[k], alone[k], "rate {rate}, stream {k}");
            }
            drop(streams);
            assert_eq!(bank.instances(), 0, "instances outlived their streams");
        }
    }

    #[test]
    fn a_channel_handed_back_starts_clean() {
        let bank = ResamplerBank::new();
        let keep = bank.resampler(16_000).unwrap();
        let mut first = bank.resampler(16_000).unwrap();
        let mut out = Vec::new();
        // Stop mid-signal: the channel's overlap holds a loud tail.
        first.push(&vec![0.9; 1_000], &mut out);
        drop(first);
        let quiet = signal(4_000, 3);
        let mut again = bank.resampler(16_000).unwrap();
        let mut out = Vec::new();
        again.push(&quiet, &mut out);
        let emitted = out.len() as u64;
        again.finish(emitted, &mut out);
        assert_eq!(bank.instances(), 1, "the freed channel was not reused");
        assert_eq!(out, run(16_000, &quiet, 4_000));
        drop(keep);
    }

    #[test]
    fn a_restored_resampler_goes_on_bit_for_bit() {
        let bank = ResamplerBank::new();
        for rate in [8_000, 16_000, 22_050, 44_100, 48_000] {
            let input = signal(rate as usize, 3);
            let mut whole = bank.resampler(rate).unwrap();
            let mut expected = Vec::new();
            whole.push(&input, &mut expected);
            whole.finish(expected.len() as u64, &mut expected);
            for cut in [0, 1, 777, rate as usize / 3] {
                let mut first = bank.resampler(rate).unwrap();
                let mut got = Vec::new();
                first.defer(&input[..cut]);
                first.drain_at_least(cut as u64 / 2, &mut got);
                let state = first.state().expect("the FFT path can be restored");
                drop(first);
                let mut second = bank.restore(rate, state).unwrap();
                second.push(&input[cut..], &mut got);
                second.finish(got.len() as u64, &mut got);
                assert_eq!(got, expected, "{rate} Hz cut at {cut}");
            }
        }
        assert!(bank.resampler(16_001).unwrap().state().is_none());
    }

    #[test]
    fn deferred_input_drains_in_pieces_to_the_same_output() {
        for rate in [16_000u32, 44_100, 48_000, 16_001] {
            let input = signal(rate as usize / 2, 5);
            let bank = ResamplerBank::new();
            let mut r = bank.resampler(rate).unwrap();
            let mut out = Vec::new();
            let mut want = 1u64;
            for piece in input.chunks(301) {
                r.defer(piece);
                let ready = r.ready();
                let before = out.len();
                let got = r.drain_at_least(want, &mut out);
                assert_eq!(got, (out.len() - before) as u64);
                assert!(
                    got >= want.min(ready),
                    "rate {rate}: {got} < min({want}, {ready})"
                );
                assert!(got <= ready, "rate {rate}: more than was ready");
                want = (want * 7 + 13) % 1_500;
            }
            let before = out.len();
            let ready = r.ready();
            r.drain(&mut out);
            assert_eq!(
                (out.len() - before) as u64,
                ready,
                "rate {rate}: ready() was wrong"
            );
            let emitted = out.len() as u64;
            r.finish(emitted, &mut out);
            assert_eq!(out, run(rate, &input, 4_000), "rate {rate}");
        }
    }
}
