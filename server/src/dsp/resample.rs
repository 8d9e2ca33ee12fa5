//! Resampling of the client's rate to 44.1 kHz with rubato's FFT resampler (band-limited,
//! fixed in and out chunk sizes), with its delay compensated: the first `delay` output
//! samples are dropped and the stream is flushed with silence at its end, so output sample
//! `j` is the signal at time `j / 44100` and timestamps hold at every rate.

use rubato::{FftFixedInOut, Resampler as _};

use super::SAMPLE_RATE;

/// Lowest input rate a session may declare (narrow-band telephony).
pub const MIN_RATE: u32 = 8_000;
/// Highest input rate a session may declare.
pub const MAX_RATE: u32 = 96_000;

#[derive(Debug, thiserror::Error)]
pub enum ResampleError {
    #[error("sample rate {0} Hz is out of range: facestream takes {MIN_RATE} to {MAX_RATE} Hz")]
    RateOutOfRange(u32),
    #[error("cannot build a resampler from {rate} Hz: {reason}")]
    Construction { rate: u32, reason: String },
}

/// One stream's resampler; pass-through at 44.1 kHz.
pub struct Resampler {
    rate: u32,
    /// None when the input is already at 44.1 kHz.
    fft: Option<Box<FftFixedInOut<f32>>>,
    /// Input samples waiting for a whole resampler chunk.
    pending: Vec<f32>,
    /// One channel's output of one chunk, reused.
    chunk_out: Vec<Vec<f32>>,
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
    pub fn new(rate: u32) -> Result<Self, ResampleError> {
        if !(MIN_RATE..=MAX_RATE).contains(&rate) {
            return Err(ResampleError::RateOutOfRange(rate));
        }
        let fft = if rate == SAMPLE_RATE {
            None
        } else {
            // About 5 ms of input per chunk: short enough to add little latency, long
            // enough for a good anti-aliasing filter (its length is the chunk length).
            let chunk = (rate as usize / 200).max(64);
            let fft = FftFixedInOut::<f32>::new(rate as usize, SAMPLE_RATE as usize, chunk, 1)
                .map_err(|e| ResampleError::Construction {
                    rate,
                    reason: e.to_string(),
                })?;
            Some(Box::new(fft))
        };
        let delay = fft.as_ref().map_or(0, |f| f.output_delay());
        let chunk_out = vec![vec![0.0; fft.as_ref().map_or(0, |f| f.output_frames_max())]];
        Ok(Self {
            rate,
            fft,
            pending: Vec::new(),
            chunk_out,
            skip: delay,
            delay,
            input_samples: 0,
            finished: false,
        })
    }

    /// The resampler's delay, in seconds: how much input past a sample must arrive before
    /// that sample leaves the resampler. Compensated, but it is real latency.
    pub fn delay_seconds(&self) -> f64 {
        self.delay as f64 / f64::from(SAMPLE_RATE)
    }

    /// What compensation cannot remove: the FFT resampler delays by half its output chunk,
    /// which is half a sample more than is dropped when that chunk is odd (11 µs at most).
    pub fn residual_delay_samples(&self) -> f64 {
        self.fft
            .as_ref()
            .map_or(0.0, |f| (f.output_frames_max() % 2) as f64 / 2.0)
    }

    pub fn input_samples(&self) -> u64 {
        self.input_samples
    }

    /// 44.1 kHz samples owed for all the input so far, once flushed.
    pub fn output_target(&self) -> u64 {
        (self.input_samples * u64::from(SAMPLE_RATE)).div_ceil(u64::from(self.rate))
    }

    /// Resamples `input`, appending every 44.1 kHz sample it completes to `out`.
    pub fn push(&mut self, input: &[f32], out: &mut Vec<f32>) {
        assert!(!self.finished, "push after finish; this is a bug");
        self.input_samples += input.len() as u64;
        let Some(fft) = self.fft.as_mut() else {
            out.extend_from_slice(input);
            return;
        };
        self.pending.extend_from_slice(input);
        let chunk = fft.input_frames_next();
        let mut used = 0;
        while self.pending.len() - used >= chunk {
            let (_, produced) = fft
                .process_into_buffer(
                    &[&self.pending[used..used + chunk]],
                    &mut self.chunk_out,
                    None,
                )
                .expect("buffers are sized by the resampler itself; this is a bug");
            used += chunk;
            let produced = &self.chunk_out[0][..produced];
            let drop = self.skip.min(produced.len());
            self.skip -= drop;
            out.extend_from_slice(&produced[drop..]);
        }
        self.pending.drain(..used);
    }

    /// Flushes the delayed tail with silence so that exactly [`Self::output_target`]
    /// samples have been emitted in all; `emitted` is how many were emitted before.
    pub fn finish(&mut self, emitted: u64, out: &mut Vec<f32>) {
        self.finished = true;
        let target = self.output_target();
        let Some(fft) = self.fft.as_mut() else {
            return;
        };
        let start = out.len();
        let mut total = emitted;
        let chunk = fft.input_frames_next();
        while total < target {
            self.pending.resize(chunk, 0.0);
            let (_, produced) = fft
                .process_into_buffer(&[&self.pending[..]], &mut self.chunk_out, None)
                .expect("buffers are sized by the resampler itself; this is a bug");
            self.pending.clear();
            let produced = &self.chunk_out[0][..produced];
            let drop = self.skip.min(produced.len());
            self.skip -= drop;
            out.extend_from_slice(&produced[drop..]);
            total = emitted + (out.len() - start) as u64;
        }
        out.truncate(start + (target - emitted) as usize);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(rate: u32, input: &[f32], chunk: usize) -> Vec<f32> {
        let mut r = Resampler::new(rate).unwrap();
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
            Resampler::new(7_999),
            Err(ResampleError::RateOutOfRange(7_999))
        ));
        assert!(Resampler::new(96_001).is_err());
        for rate in [
            8_000, 11_025, 16_000, 22_050, 24_000, 32_000, 44_100, 48_000, 88_200, 96_000,
        ] {
            Resampler::new(rate).unwrap();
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
        let residual = Resampler::new(16_000).unwrap().residual_delay_samples();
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
}
