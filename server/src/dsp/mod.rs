//! Signal processing: everything between the client's PCM bytes and the model's input
//! columns. Synchronous and allocation-light; it never touches tokio or the network.
//!
//! - [`pcm`]: decode s16le / f32le, downmix interleaved channels, reject NaN and infinities;
//! - [`resample`]: any rate from 8 to 96 kHz to the internal 44.1 kHz, delay compensated;
//! - [`stft`]: the column STFT (256-sample Hann, hop 128) with the fixed-reference scaling;
//! - [`clock`]: which frame needs which columns, and how many frames a stream is owed.
//!
//! The constants here are the ones MODELS.md describes and every model manifest repeats;
//! the model loader refuses a manifest that disagrees.

pub mod clock;
pub mod pcm;
pub mod resample;
pub mod stft;

/// Internal signal rate: every session's audio is resampled to this.
pub const SAMPLE_RATE: u32 = 44_100;
/// Samples between consecutive spectrogram columns.
pub const HOP: usize = 128;
/// FFT length of one column.
pub const FFT_SIZE: usize = 256;
/// Frequency bins kept per column (the Nyquist bin is dropped).
pub const BINS: usize = 128;
/// Columns in one frame's window (about 96 ms).
pub const WINDOW_COLUMNS: usize = 32;
/// The most look-ahead a model may declare: 100 ms at 44.1 kHz.
pub const MAX_LOOK_AHEAD_SAMPLES: u64 = 4_410;

/// Samples up to which a stream's buffers grow exactly (0.37 s at 44.1 kHz).
const EXACT_GROWTH_LIMIT: usize = 16_384;

/// Appends `more` to a stream's buffer. A live stream holds about one chunk and one
/// frame: grow to exactly that (a doubled buffer would stay doubled, for every session),
/// and amortise only past it, in a burst.
fn extend_exact(buf: &mut Vec<f32>, more: &[f32]) {
    if buf.len() + more.len() <= EXACT_GROWTH_LIMIT {
        buf.reserve_exact(more.len());
    }
    buf.extend_from_slice(more);
}
