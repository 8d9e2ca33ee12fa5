//! Resampling of the client's rate to 44.1 kHz with rubato's FFT resampler (band-limited,
//! fixed in and out chunk sizes), with its delay compensated: the first `delay` output
//! samples are dropped and the stream is flushed with silence at its end, so output sample
//! `j` is the signal at time `j / 44100` and timestamps hold at every rate.
//!
//! Streams share resamplers. A rubato FFT resampler keeps its filter, its two FFT plans
//! and its work buffers once per instance, and per channel only the overlap of its last
//! chunk: 23 KiB per instance at 16 kHz, 1.7 KiB per channel. So a [`ResamplerBank`]
//! keeps instances of [`GROUP_CHANNELS`] channels per input rate, and each stream leases
//! one channel of one. Processing a chunk locks that instance for its few microseconds.
//! Output is bit for bit what a resampler of its own would give.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, Weak};

use rubato::{FftFixedInOut, Resampler as _};

use super::SAMPLE_RATE;

/// Lowest input rate a session may declare (narrow-band telephony).
pub const MIN_RATE: u32 = 8_000;
/// Highest input rate a session may declare.
pub const MAX_RATE: u32 = 96_000;
/// Streams per shared resampler instance: enough that an instance's fixed 15-25 KiB is
/// under 1 KiB a stream, few enough that a server with a handful of sessions at a rate
/// does not hold much more than it uses.
pub const GROUP_CHANNELS: usize = 32;

#[derive(Debug, thiserror::Error)]
pub enum ResampleError {
    #[error("sample rate {0} Hz is out of range: facestream takes {MIN_RATE} to {MAX_RATE} Hz")]
    RateOutOfRange(u32),
    #[error("cannot build a resampler from {rate} Hz: {reason}")]
    Construction { rate: u32, reason: String },
}

/// The shared resamplers of a process, by input rate. Instances go when their last
/// stream does.
#[derive(Default)]
pub struct ResamplerBank {
    groups: Mutex<HashMap<u32, Vec<Weak<Group>>>>,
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
        let lease = if rate == SAMPLE_RATE {
            None
        } else {
            Some(self.lease(rate)?)
        };
        let delay = lease.as_ref().map_or(0, |l| l.group.chunk_out / 2);
        Ok(Resampler {
            rate,
            lease,
            pending: Vec::new(),
            skip: delay,
            delay,
            input_samples: 0,
            finished: false,
        })
    }

    fn lease(&self, rate: u32) -> Result<Lease, ResampleError> {
        let mut groups = self.groups.lock().unwrap_or_else(|e| e.into_inner());
        let list = groups.entry(rate).or_default();
        list.retain(|g| g.strong_count() > 0);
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

    /// Live shared instances, over all rates.
    pub fn instances(&self) -> usize {
        let groups = self.groups.lock().unwrap_or_else(|e| e.into_inner());
        groups
            .values()
            .flatten()
            .filter(|g| g.strong_count() > 0)
            .count()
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
                .expect("buffers are sized by the resampler itself; this is a bug");
            used += self.chunk_in;
            let produced = &chunk_out[..produced];
            let drop = (*skip).min(produced.len());
            *skip -= drop;
            out.extend_from_slice(&produced[drop..]);
        }
        used
    }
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

/// One stream's resampler; pass-through at 44.1 kHz.
pub struct Resampler {
    rate: u32,
    /// None when the input is already at 44.1 kHz.
    lease: Option<Lease>,
    /// Input samples waiting for a whole resampler chunk.
    pending: Vec<f32>,
    /// Delay samples not yet dropped from the front of the output.
    skip: usize,
    delay: usize,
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
        self.delay as f64 / f64::from(SAMPLE_RATE)
    }

    /// What compensation cannot remove: the FFT resampler delays by half its output chunk,
    /// which is half a sample more than is dropped when that chunk is odd (11 µs at most).
    pub fn residual_delay_samples(&self) -> f64 {
        self.lease
            .as_ref()
            .map_or(0.0, |l| (l.group.chunk_out % 2) as f64 / 2.0)
    }

    pub fn input_samples(&self) -> u64 {
        self.input_samples
    }

    /// 44.1 kHz samples owed for all the input so far, once flushed.
    pub fn output_target(&self) -> u64 {
        (self.input_samples * u64::from(SAMPLE_RATE)).div_ceil(u64::from(self.rate))
    }

    /// Takes `input` without resampling it yet; [`Self::drain`] does, when the output is
    /// wanted. Until then it waits at its own rate: at 8-22 kHz that is 2-5 times smaller
    /// than the 44.1 kHz it becomes.
    pub fn defer(&mut self, input: &[f32]) {
        assert!(!self.finished, "input after finish; this is a bug");
        self.input_samples += input.len() as u64;
        super::extend_exact(&mut self.pending, input);
    }

    /// 44.1 kHz samples that [`Self::drain`] would emit now.
    pub fn ready(&self) -> u64 {
        let Some(lease) = &self.lease else {
            return self.pending.len() as u64;
        };
        let chunks = (self.pending.len() / lease.group.chunk_in) as u64;
        (chunks * lease.group.chunk_out as u64).saturating_sub(self.skip as u64)
    }

    /// Resamples every whole chunk of deferred input, appending the output to `out`.
    pub fn drain(&mut self, out: &mut Vec<f32>) {
        self.drain_at_least(u64::MAX, out);
    }

    /// Resamples deferred input until `want` samples have been appended to `out` (or no
    /// whole chunk is left); the rest keeps waiting at the input rate. Returns how many
    /// were appended: at least `want.min(self.ready())`, less than a chunk more.
    pub fn drain_at_least(&mut self, want: u64, out: &mut Vec<f32>) -> u64 {
        let start = out.len();
        let Some(lease) = &self.lease else {
            let n = self
                .pending
                .len()
                .min(usize::try_from(want).unwrap_or(usize::MAX));
            out.extend_from_slice(&self.pending[..n]);
            self.pending.drain(..n);
            return n as u64;
        };
        let (chunk_in, chunk_out) = (lease.group.chunk_in, lease.group.chunk_out as u64);
        let chunks = (want.saturating_add(self.skip as u64).div_ceil(chunk_out))
            .min((self.pending.len() / chunk_in) as u64) as usize;
        let used = lease.group.process(
            lease.channel,
            &self.pending[..chunks * chunk_in],
            &mut self.skip,
            out,
        );
        self.pending.drain(..used);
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
        let Some(lease) = &self.lease else {
            return;
        };
        let mut total = emitted + (out.len() - start) as u64;
        while total < target {
            self.pending.resize(lease.group.chunk_in, 0.0);
            lease
                .group
                .process(lease.channel, &self.pending, &mut self.skip, out);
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
        for rate in [8_000u32, 16_000, 22_050, 48_000, 96_000] {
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
        // A 1 kHz tone at 16 kHz must come out in phase with the same tone at 44.1 kHz.
        let f = 1000.0f64;
        let input: Vec<f32> = (0..16_000)
            .map(|i| (2.0 * std::f64::consts::PI * f * i as f64 / 16_000.0).sin() as f32)
            .collect();
        let out = run(16_000, &input, 320);
        let residual = ResamplerBank::new()
            .resampler(16_000)
            .unwrap()
            .residual_delay_samples();
        let mut err = 0.0f64;
        for (j, &y) in out.iter().enumerate().skip(2_000).take(40_000) {
            let x = (2.0 * std::f64::consts::PI * f * (j as f64 - residual) / 44_100.0).sin();
            err = err.max((x - f64::from(y)).abs());
        }
        assert!(err < 0.02, "resampled tone is off by {err}");
    }

    #[test]
    fn content_above_the_output_band_is_removed() {
        // 30 kHz at 96 kHz is above 22.05 kHz: it must not alias into the output.
        let input: Vec<f32> = (0..96_000)
            .map(|i| (2.0 * std::f64::consts::PI * 30_000.0 * i as f64 / 96_000.0).sin() as f32)
            .collect();
        let out = run(96_000, &input, 960);
        let rms = (out[4000..40000]
            .iter()
            .map(|x| f64::from(*x).powi(2))
            .sum::<f64>()
            / 36000.0)
            .sqrt();
        assert!(rms < 0.01, "aliased energy {rms}");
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
    fn deferred_input_drains_in_pieces_to_the_same_output() {
        for rate in [16_000u32, 44_100, 48_000] {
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
