//! A config checked and turned into a session's settings: ranges, the model, the rig
//! and its controls; what is out of range is refused with a message naming the field.

use std::sync::Arc;

use super::messages::SessionConfig;
use super::service::Service;
use crate::dsp::{self, pcm::Encoding};
use crate::error::Error;
use crate::model::Model;
use crate::resume;
use crate::rig::{OutputControls, Rig};

/// Highest smoothing factor: above it the face lags the voice visibly.
pub const MAX_SMOOTHING: f32 = 0.95;
/// Frame rates a session may ask for.
pub const FPS_RANGE: std::ops::RangeInclusive<f64> = resume::MIN_FPS as f64..=120.0;
/// Shortest `snapshot_interval_ms` taken: each snapshot costs a seal and its bytes.
pub const MIN_SNAPSHOT_INTERVAL_MS: u32 = 500;
/// Most interleaved channels accepted.
pub const MAX_CHANNELS: u32 = 8;
/// Longest client label kept for logs.
pub const MAX_LABEL_BYTES: usize = 128;
/// Longest model name a config may give.
pub const MAX_MODEL_NAME_BYTES: usize = 128;

/// Validated settings of a session.
#[derive(Debug, Clone)]
pub(super) struct Settings {
    pub(super) sample_rate: u32,
    pub(super) encoding: Encoding,
    pub(super) channels: u16,
    pub(super) fps: f64,
    pub(super) model: usize,
    pub(super) smoothing: f32,
    pub(super) rig: Rig,
    pub(super) controls: OutputControls,
    pub(super) label: String,
}

pub(super) fn check_smoothing(value: f32, field: &str) -> Result<f32, Error> {
    if !(0.0..=MAX_SMOOTHING).contains(&value) {
        return Err(Error::invalid(format!(
            "{field} {value} is out of range: 0 to {MAX_SMOOTHING}"
        )));
    }
    Ok(value)
}

/// Output channel names of `rig` on `model`, or why the model does not serve it.
pub(super) fn rig_channels(model: &Model, rig: Rig) -> Result<Arc<[String]>, Error> {
    model.rig_channels(rig).map(|(c, _)| c).ok_or_else(|| {
        Error::invalid(format!(
            "config.rig {}: model {:?} has no map to it; it serves {}",
            rig.name(),
            model.name,
            model
                .rigs()
                .iter()
                .map(|r| r.name())
                .collect::<Vec<_>>()
                .join(", ")
        ))
    })
}

pub(super) fn validate(service: &Service, c: SessionConfig) -> Result<Settings, Error> {
    if c.sample_rate == 0 {
        return Err(Error::invalid(
            "config.sample_rate is required (Hz, 8000 to 96000)",
        ));
    }
    if !(dsp::resample::MIN_RATE..=dsp::resample::MAX_RATE).contains(&c.sample_rate) {
        return Err(Error::invalid(format!(
            "config.sample_rate {} Hz is out of range: facestream takes {} to {} Hz",
            c.sample_rate,
            dsp::resample::MIN_RATE,
            dsp::resample::MAX_RATE
        )));
    }
    let encoding = c
        .encoding
        .ok_or_else(|| Error::invalid("config.encoding is required: pcm_s16le or pcm_f32le"))?;
    let channels = if c.channels == 0 { 1 } else { c.channels };
    if channels > MAX_CHANNELS {
        return Err(Error::invalid(format!(
            "config.channels {channels} is out of range: 1 to {MAX_CHANNELS}"
        )));
    }
    let fps = if c.fps == 0.0 { 30.0 } else { c.fps };
    if !FPS_RANGE.contains(&fps) {
        // An f64 can print as 300 digits; far out of range, the exponent says enough.
        let shown = if fps.abs() < 1e6 {
            fps.to_string()
        } else {
            format!("{fps:e}")
        };
        return Err(Error::invalid(format!(
            "config.fps {shown} is out of range: {} to {}",
            FPS_RANGE.start(),
            FPS_RANGE.end()
        )));
    }
    let smoothing = check_smoothing(c.smoothing, "config.smoothing")?;
    if c.model.len() > MAX_MODEL_NAME_BYTES {
        return Err(Error::invalid(format!(
            "config.model is longer than {MAX_MODEL_NAME_BYTES} bytes"
        )));
    }
    if c.client_label.len() > MAX_LABEL_BYTES {
        return Err(Error::invalid(format!(
            "config.client_label is longer than {MAX_LABEL_BYTES} bytes"
        )));
    }
    let model = service.find_model(&c.model)?;
    let outputs = rig_channels(&service.models()[model], c.rig)?;
    let controls =
        OutputControls::new(&c.output, &outputs, "config.output").map_err(Error::invalid)?;
    Ok(Settings {
        sample_rate: c.sample_rate,
        encoding,
        channels: channels as u16,
        fps,
        model,
        smoothing,
        rig: c.rig,
        controls,
        label: c.client_label,
    })
}
