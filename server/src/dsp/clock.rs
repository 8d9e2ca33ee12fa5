//! Frame timing (MODELS.md, "Features"): frame `t` has timestamp `t / fps`, and its window ends
//! at the hop-grid sample at or before `round(t * 44100 / fps)`, plus the model's
//! look-ahead (whole hops; 0 for the default model). Its newest column is the one that
//! ends there, so a frame can be made as soon as that sample has arrived.

use super::{HOP, SAMPLE_RATE};

/// Exclusive end, in 44.1 kHz samples, of frame `t`'s window for a model that looks
/// `look_ahead` samples (a multiple of the hop) past the frame's time.
pub fn window_end(t: u64, fps: f64, look_ahead: u64) -> u64 {
    debug_assert_eq!(look_ahead % HOP as u64, 0);
    let centre = (t as f64 * f64::from(SAMPLE_RATE) / fps + 0.5).floor() as u64;
    (centre / HOP as u64) * HOP as u64 + look_ahead
}

/// Index of the newest column in frame `t`'s window (column `c` ends at sample `128 c`).
pub fn newest_column(t: u64, fps: f64, look_ahead: u64) -> i64 {
    (window_end(t, fps, look_ahead) / HOP as u64) as i64
}

/// Fewest new columns any frame after the first brings at `fps`. Window ends advance by
/// at least `floor(44100 / fps)` samples a frame (rounding keeps integer steps), and a
/// floor of a sum is at least the sum of the floors.
pub fn min_new_columns(fps: f64) -> usize {
    ((f64::from(SAMPLE_RATE) / fps).floor() as usize) / HOP
}

/// Frames owed for `input_samples` at `input_rate`: `ceil(D * fps)` with `D` the duration.
///
/// The small epsilon keeps exact products (1 s at 30 fps) from rounding up to one more
/// frame through floating-point noise when fps is not an integer.
pub fn frame_count(input_samples: u64, input_rate: u32, fps: f64) -> u64 {
    let frames = input_samples as f64 * fps / f64::from(input_rate);
    (frames - 1e-9).ceil().max(0.0) as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_frame_brings_at_least_the_minimum_of_new_columns() {
        for fps in [
            1.0, 10.0, 11.0, 24.0, 25.0, 29.97, 30.0, 50.0, 59.94, 60.0, 90.0, 120.0,
        ] {
            let least = (1..20_000u64)
                .map(|t| newest_column(t, fps, 0) - newest_column(t - 1, fps, 0))
                .min()
                .unwrap();
            assert!(
                least >= min_new_columns(fps) as i64,
                "fps {fps}: {least} new columns"
            );
            assert!(
                least <= min_new_columns(fps) as i64 + 1,
                "fps {fps}: bound too loose"
            );
        }
        assert_eq!(min_new_columns(30.0), 11);
    }

    #[test]
    fn window_ends_snap_down_to_the_hop_grid() {
        assert_eq!(window_end(0, 30.0, 0), 0);
        // 44100 / 30 = 1470 -> 1408 (11 * 128)
        assert_eq!(window_end(1, 30.0, 0), 1408);
        assert_eq!(window_end(30, 30.0, 0), 44032);
        for t in 0..2000 {
            let exact = t as f64 * 44100.0 / 30.0;
            let end = window_end(t, 30.0, 0) as f64;
            assert!(
                end <= exact + 0.5 && exact - end < 128.5,
                "frame {t}: {end} vs {exact}"
            );
        }
    }

    #[test]
    fn a_look_ahead_shifts_every_window_end_by_itself() {
        for fps in [24.0, 30.0, 29.97, 60.0] {
            for t in 0..500 {
                assert_eq!(window_end(t, fps, 3840), window_end(t, fps, 0) + 3840);
                assert_eq!(newest_column(t, fps, 3840), newest_column(t, fps, 0) + 30);
            }
        }
    }

    #[test]
    fn frame_count_is_ceil_of_duration_times_fps() {
        assert_eq!(frame_count(0, 16_000, 30.0), 0);
        assert_eq!(frame_count(1, 16_000, 30.0), 1);
        assert_eq!(frame_count(16_000, 16_000, 30.0), 30);
        assert_eq!(frame_count(16_001, 16_000, 30.0), 31);
        assert_eq!(frame_count(44_100, 44_100, 29.97), 30);
        assert_eq!(frame_count(1001 * 44_100, 44_100, 30000.0 / 1001.0), 30_000);
    }
}
