//! PCM decoding: little-endian s16 or f32, interleaved channels averaged to mono.

/// Sample format of the client's audio bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    /// Signed 16-bit little-endian, scaled by 1/32768.
    S16le,
    /// 32-bit little-endian IEEE float, nominally in [-1, 1].
    F32le,
}

impl Encoding {
    pub fn bytes_per_sample(self) -> usize {
        match self {
            Encoding::S16le => 2,
            Encoding::F32le => 4,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Encoding::S16le => "pcm_s16le",
            Encoding::F32le => "pcm_f32le",
        }
    }
}

/// What can be wrong with a chunk of PCM.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PcmError {
    #[error("audio chunk of {len} bytes is not a whole number of {frame_bytes}-byte sample frames ({channels} channel(s) of {encoding})")]
    PartialFrame {
        len: usize,
        frame_bytes: usize,
        channels: u16,
        encoding: &'static str,
    },
    #[error("audio sample {index} of this chunk is {value}: samples must be finite")]
    NonFinite { index: usize, value: f32 },
}

/// Decodes chunks for one session; holds nothing but the format.
#[derive(Debug, Clone, Copy)]
pub struct PcmDecoder {
    encoding: Encoding,
    channels: u16,
}

impl PcmDecoder {
    pub fn new(encoding: Encoding, channels: u16) -> Self {
        assert!(
            channels > 0,
            bug!("channel count is validated before decoding")
        );
        Self { encoding, channels }
    }

    pub fn frame_bytes(&self) -> usize {
        self.encoding.bytes_per_sample() * usize::from(self.channels)
    }

    /// Appends the chunk's mono samples to `out`; returns how many sample frames it held.
    /// A chunk is checked whole before anything is appended, so a bad chunk changes nothing.
    pub fn decode(&self, bytes: &[u8], out: &mut Vec<f32>) -> Result<usize, PcmError> {
        let frame_bytes = self.frame_bytes();
        if !bytes.len().is_multiple_of(frame_bytes) {
            return Err(PcmError::PartialFrame {
                len: bytes.len(),
                frame_bytes,
                channels: self.channels,
                encoding: self.encoding.name(),
            });
        }
        let frames = bytes.len() / frame_bytes;
        let channels = usize::from(self.channels);
        let start = out.len();
        out.reserve(frames);
        let scale = 1.0 / channels as f32;
        match self.encoding {
            Encoding::S16le => {
                for frame in bytes.chunks_exact(frame_bytes) {
                    let sum: f32 = frame
                        .chunks_exact(2)
                        .map(|b| f32::from(i16::from_le_bytes([b[0], b[1]])) / 32768.0)
                        .sum();
                    out.push(sum * scale);
                }
            }
            Encoding::F32le => {
                for (i, b) in bytes.chunks_exact(4).enumerate() {
                    let v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                    if !v.is_finite() {
                        out.truncate(start);
                        return Err(PcmError::NonFinite { index: i, value: v });
                    }
                }
                // Clamped before anything else sees them: a sample of 1e37 is a client's
                // mistake, and unclamped it overflows the downmix and the resampler.
                for frame in bytes.chunks_exact(frame_bytes) {
                    let sum: f32 = frame
                        .chunks_exact(4)
                        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]).clamp(-1.0, 1.0))
                        .sum();
                    out.push(sum * scale);
                }
            }
        }
        Ok(frames)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_beyond_full_scale_is_clamped_before_the_downmix() {
        let d = PcmDecoder::new(Encoding::F32le, 2);
        let bytes: Vec<u8> = [3.0e38f32, 3.0e38, -1e37, 0.5, 0.25, 0.25]
            .iter()
            .flat_map(|s| s.to_le_bytes())
            .collect();
        let mut out = vec![];
        assert_eq!(d.decode(&bytes, &mut out).unwrap(), 3);
        assert_eq!(out, [1.0, -0.25, 0.25]);
    }

    #[test]
    fn s16_stereo_is_averaged() {
        let d = PcmDecoder::new(Encoding::S16le, 2);
        let bytes: Vec<u8> = [16384i16, -16384, 32767, 32767]
            .iter()
            .flat_map(|s| s.to_le_bytes())
            .collect();
        let mut out = vec![];
        assert_eq!(d.decode(&bytes, &mut out).unwrap(), 2);
        assert_eq!(out[0], 0.0);
        assert!((out[1] - 32767.0 / 32768.0).abs() < 1e-6);
    }

    #[test]
    fn partial_frames_and_nan_are_rejected_whole() {
        let d = PcmDecoder::new(Encoding::F32le, 1);
        let mut out = vec![];
        assert!(matches!(
            d.decode(&[0, 0, 0], &mut out),
            Err(PcmError::PartialFrame { len: 3, .. })
        ));
        let bytes: Vec<u8> = [0.5f32, f32::NAN]
            .iter()
            .flat_map(|s| s.to_le_bytes())
            .collect();
        assert!(matches!(
            d.decode(&bytes, &mut out),
            Err(PcmError::NonFinite { index: 1, .. })
        ));
        assert!(out.is_empty());
        let bytes: Vec<u8> = [0.5f32, f32::INFINITY]
            .iter()
            .flat_map(|s| s.to_le_bytes())
            .collect();
        assert!(d.decode(&bytes, &mut out).is_err());
        let d = PcmDecoder::new(Encoding::S16le, 3);
        assert!(d
            .decode(&[0; 8], &mut out)
            .unwrap_err()
            .to_string()
            .contains("6-byte"));
    }
}

#[cfg(test)]
mod properties {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2_000))]

        /// Any bytes, any format: a clear error that appends nothing, or one mono sample in
        /// [-1, 1] per whole frame.
        #[test]
        fn any_bytes_decode_to_bounded_samples_or_a_clear_error(
            bytes in proptest::collection::vec(any::<u8>(), 0..512),
            f32le in any::<bool>(),
            channels in 1u16..=8,
            before in 0usize..4,
        ) {
            let encoding = if f32le { Encoding::F32le } else { Encoding::S16le };
            let decoder = PcmDecoder::new(encoding, channels);
            let mut out = vec![0.25; before];
            match decoder.decode(&bytes, &mut out) {
                Ok(frames) => {
                    prop_assert_eq!(frames * decoder.frame_bytes(), bytes.len());
                    prop_assert_eq!(out.len(), before + frames);
                    prop_assert!(out[before..].iter().all(|s| (-1.0..=1.0).contains(s)));
                }
                Err(e) => {
                    prop_assert_eq!(out.len(), before, "a bad chunk appended samples");
                    prop_assert!(!e.to_string().is_empty());
                }
            }
        }

        /// Every finite f32, however large, comes out in [-1, 1].
        #[test]
        fn finite_floats_of_any_size_are_clamped(v in proptest::num::f32::ANY) {
            let decoder = PcmDecoder::new(Encoding::F32le, 2);
            let bytes: Vec<u8> = [v, -v].iter().flat_map(|x| x.to_le_bytes()).collect();
            let mut out = Vec::new();
            let r = decoder.decode(&bytes, &mut out);
            prop_assert_eq!(r.is_ok(), v.is_finite());
            if v.is_finite() {
                prop_assert!((-1.0..=1.0).contains(&out[0]));
            }
        }
    }
}
