//! Audio to send: WAV files (any rate, any channel count), raw s16le PCM, or a generated
//! speech-like signal for load tests. Everything is held as interleaved s16le bytes.

use std::path::Path;

use anyhow::Context;

#[derive(Debug, Clone)]
pub struct Pcm {
    /// Interleaved s16le.
    pub bytes: Vec<u8>,
    pub rate: u32,
    pub channels: u32,
}

impl Pcm {
    pub fn frame_bytes(&self) -> usize {
        2 * self.channels as usize
    }
    pub fn frames(&self) -> u64 {
        (self.bytes.len() / self.frame_bytes()) as u64
    }
    pub fn seconds(&self) -> f64 {
        self.frames() as f64 / f64::from(self.rate)
    }

    /// This audio repeated (and cut) to `seconds`.
    pub fn looped(&self, seconds: f64) -> Pcm {
        let want = (seconds * f64::from(self.rate)).round() as usize * self.frame_bytes();
        let bytes = self.bytes.iter().copied().cycle().take(want).collect();
        Pcm {
            bytes,
            rate: self.rate,
            channels: self.channels,
        }
    }
}

fn to_s16(samples: impl Iterator<Item = f32>) -> Vec<u8> {
    samples
        .flat_map(|s| ((s.clamp(-1.0, 1.0) * 32767.0).round() as i16).to_le_bytes())
        .collect()
}

/// A raw file of interleaved f32le samples, held as s16le like everything else.
pub fn read_raw_f32(path: &Path, rate: u32, channels: u32) -> anyhow::Result<Pcm> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    anyhow::ensure!(
        channels >= 1 && bytes.len() % (4 * channels as usize) == 0,
        "{}: raw f32le length is not a whole number of sample frames",
        path.display()
    );
    let samples = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]));
    anyhow::ensure!(
        samples.clone().all(f32::is_finite),
        "{}: raw f32le holds NaN or infinite samples",
        path.display()
    );
    Ok(Pcm {
        bytes: to_s16(samples),
        rate,
        channels,
    })
}

/// A WAV file (integer or float samples), or raw s16le when `raw` gives (rate, channels).
pub fn read(path: &Path, raw: Option<(u32, u32)>) -> anyhow::Result<Pcm> {
    if let Some((rate, channels)) = raw {
        let bytes =
            std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        anyhow::ensure!(
            bytes.len() % (2 * channels as usize) == 0,
            "{}: raw s16le length is not a whole number of sample frames",
            path.display()
        );
        return Ok(Pcm {
            bytes,
            rate,
            channels,
        });
    }
    let mut reader = hound::WavReader::open(path)
        .with_context(|| format!("cannot read WAV file {}", path.display()))?;
    let spec = reader.spec();
    // A sample that does not decode (a file cut short) fails the read, as the server's
    // `animate` does, rather than becoming silence.
    let unreadable = || {
        format!(
            "{}: its samples do not decode (is it cut short?)",
            path.display()
        )
    };
    let samples: Vec<f32> = match spec.sample_format {
        hound::SampleFormat::Float => reader
            .samples::<f32>()
            .collect::<Result<_, _>>()
            .with_context(unreadable)?,
        hound::SampleFormat::Int => {
            let scale = 1.0 / (1u64 << (spec.bits_per_sample - 1)) as f32;
            reader
                .samples::<i32>()
                .map(|s| s.map(|v| v as f32 * scale))
                .collect::<Result<_, _>>()
                .with_context(unreadable)?
        }
    };
    let bytes = to_s16(samples.into_iter());
    Ok(Pcm {
        bytes,
        rate: spec.sample_rate,
        channels: u32::from(spec.channels),
    })
}

/// A deterministic speech-like signal: a voiced source with a wandering pitch, shaped by
/// syllable-rate envelopes (about 4 per second) and pauses, so the model works as hard
/// as on speech and the face moves.
pub fn speech_like(rate: u32, seconds: f64, seed: u64) -> Pcm {
    let n = (seconds * f64::from(rate)) as usize;
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let mut rnd = move || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((state >> 33) as f64) / (1u64 << 31) as f64
    };
    let mut out = Vec::with_capacity(n);
    let mut phase = 0.0f64;
    let f0_base = 110.0 + 90.0 * rnd();
    for i in 0..n {
        let t = i as f64 / f64::from(rate);
        let syll = (2.0 * std::f64::consts::PI * 4.1 * t).sin().max(0.0);
        let phrase = if (t % 3.0) > 2.4 { 0.0 } else { 1.0 };
        let f0 = f0_base * (1.0 + 0.1 * (2.0 * std::f64::consts::PI * 0.7 * t).sin());
        phase += 2.0 * std::f64::consts::PI * f0 / f64::from(rate);
        let mut v = 0.0;
        for h in 1..12 {
            let hf = h as f64 * f0;
            if hf > 0.45 * f64::from(rate) {
                break;
            }
            // Two formant bumps that move with the syllable.
            let f1 = 500.0 + 300.0 * syll;
            let g = (-((hf - f1) / 300.0).powi(2)).exp()
                + 0.5 * (-((hf - 1800.0) / 500.0).powi(2)).exp();
            v += g * (h as f64 * phase).sin();
        }
        let noise = (rnd() - 0.5) * 0.02;
        out.push((0.25 * v * syll * phrase + noise) as f32);
    }
    Pcm {
        bytes: to_s16(out.into_iter()),
        rate,
        channels: 1,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_wav_cut_short_is_an_error_not_silence() {
        let dir =
            std::env::temp_dir().join(format!("facestream-client-wav-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("speech.wav");
        let spec = hound::WavSpec {
            channels: 1,
            sample_rate: 16_000,
            bits_per_sample: 16,
            sample_format: hound::SampleFormat::Int,
        };
        let mut w = hound::WavWriter::create(&path, spec).unwrap();
        for k in 0..1_000 {
            w.write_sample((k % 200) as i16 * 100).unwrap();
        }
        w.finalize().unwrap();
        assert_eq!(read(&path, None).unwrap().bytes.len(), 2_000);
        // The header still promises 1000 samples; the last one and a half are gone.
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 3]).unwrap();
        let e = format!("{:#}", read(&path, None).unwrap_err());
        assert!(e.contains("speech.wav") && e.contains("cut short"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
