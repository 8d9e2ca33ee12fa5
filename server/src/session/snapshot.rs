//! The snapshot body: a session's whole state, written and read field by field
//! (PROTOCOL.md, "State snapshot"; the envelope, its MAC and version are `crate::resume`'s),
//! sealed at a drain or on the config's interval.

use std::sync::Arc;

use super::messages::{StateSnapshot, Transport};
use super::service::Service;
use super::state::Session;
use super::validate::{
    rig_channels, Settings, FPS_RANGE, MAX_CHANNELS, MAX_SMOOTHING, MIN_SNAPSHOT_INTERVAL_MS,
};
use crate::dsp::{self, pcm::Encoding, stft::ColumnStream};
use crate::engine::Step;
use crate::error::Error;
use crate::metrics as m;
use crate::resume::{self, Reader, SnapshotError, Writer};
use crate::rig::{OutputControls, Rig};

impl Session {
    /// The session's state as a snapshot body (PROTOCOL.md, "State snapshot"); `None`
    /// when it cannot resume.
    pub(super) fn snapshot_body(&self, id: &str, tenant: &str) -> Option<Vec<u8>> {
        let r = self.resampler.state()?;
        if self.ended {
            return None;
        }
        let s = &self.settings;
        let mut w = Writer::default();
        w.u64(resume::unix_ms());
        w.u64(self.born_unix_ms);
        w.str(id);
        w.str(tenant);
        w.str(&self.model.name);
        w.bytes32(&self.model.fingerprint);
        w.u32(s.sample_rate);
        w.u8(match s.encoding {
            Encoding::S16le => 1,
            Encoding::F32le => 2,
        });
        w.u16(s.channels);
        w.f64(s.fps);
        w.u8(match s.rig {
            Rig::FaceWarehouse46 => 1,
            Rig::Arkit52 => 2,
        });
        w.f32(s.smoothing);
        let (multipliers, offsets, clamp) = s.controls.parts();
        w.f32s(multipliers);
        w.f32s(offsets);
        w.u8(clamp as u8);
        w.str(&s.label);
        w.u64(self.next_frame);
        w.u64(self.resampled);
        w.u64(r.input_samples);
        w.u32(r.skip as u32);
        w.f32s(&r.pending);
        w.f32s(&r.last_chunk);
        let (base, next, signal) = self.columns.parts();
        w.i64(base);
        w.i64(next);
        w.f32s(signal);
        // Only a normalising model's streams have a running mean: the bodies of the others
        // are as they were before normalisation existed.
        if let Some(m) = self.columns.running_mean() {
            w.u64(m.speech_columns);
            for &v in &m.mean {
                w.f64(v);
            }
        }
        match &self.step {
            None => w.u8(0),
            Some(step) => {
                w.u8(1);
                let (data, head, len, seen) = step.ring.parts();
                w.u32(head as u32);
                w.u32(len as u32);
                w.u64(seen as u64);
                w.f32s(data);
                w.f32s(&step.state);
            }
        }
        for v in self.smooth_rotation {
            w.f32(v);
        }
        w.f32s(&self.smooth_weights);
        Some(w.0)
    }

    /// The session a snapshot body holds, checked against this server's models; with its
    /// id and tenant.
    pub(super) fn from_snapshot(
        service: &Service,
        body: &[u8],
    ) -> Result<(Self, String, String), SnapshotError> {
        let bad = |m: String| SnapshotError::Mismatch(m);
        let mut r = Reader::new(body);
        resume::check_age(r.u64()?, service.parked().window())?;
        let born_unix_ms = r.u64()?;
        let id = r.str()?;
        let tenant = r.str()?;
        let model_name = r.str()?;
        let fingerprint = r.bytes32()?;
        let index = service
            .models()
            .iter()
            .position(|m| m.name == model_name)
            .ok_or_else(|| {
                bad(format!(
                    "it was made by model {:?}, which this server does not serve",
                    crate::error::truncate(&model_name)
                ))
            })?;
        let model = Arc::clone(&service.models()[index]);
        if model.fingerprint != fingerprint {
            return Err(bad(format!(
                "it was made by another build of model {model_name:?} (its graphs or manifest differ here)"
            )));
        }
        let sample_rate = r.u32()?;
        let encoding = match r.u8()? {
            1 => Encoding::S16le,
            2 => Encoding::F32le,
            e => return Err(bad(format!("unknown encoding {e}"))),
        };
        let channels = r.u16()?;
        let fps = r.f64()?;
        let rig = match r.u8()? {
            1 => Rig::FaceWarehouse46,
            2 => Rig::Arkit52,
            g => return Err(bad(format!("unknown rig {g}"))),
        };
        let smoothing = r.f32()?;
        if !(dsp::resample::MIN_RATE..=dsp::resample::MAX_RATE).contains(&sample_rate)
            || !(1..=MAX_CHANNELS as u16).contains(&channels)
            || !FPS_RANGE.contains(&fps)
            || !(0.0..=MAX_SMOOTHING).contains(&smoothing)
        {
            return Err(bad("its settings are out of range".into()));
        }
        let outputs = rig_channels(&model, rig).map_err(|e| bad(e.message))?;
        let (multipliers, offsets) = (r.f32s()?, r.f32s()?);
        let clamp = r.u8()? != 0;
        let controls =
            OutputControls::from_parts(outputs.len(), multipliers, offsets, clamp).map_err(bad)?;
        let label = r.str()?;
        let settings = Settings {
            sample_rate,
            encoding,
            channels,
            fps,
            model: index,
            smoothing,
            rig,
            controls,
            label,
        };
        let mut session = Session::new(settings, Arc::clone(&model), service.resamplers())
            .map_err(|e| bad(e.message))?;
        session.born_unix_ms = born_unix_ms;
        session.next_frame = r.u64()?;
        session.resampled = r.u64()?;
        let state = dsp::resample::ResamplerState {
            input_samples: r.u64()?,
            skip: r.u32()? as usize,
            pending: r.f32s()?,
            last_chunk: r.f32s()?,
        };
        session.resampler = service
            .resamplers()
            .restore(sample_rate, state)
            .map_err(bad)?;
        let (base, next) = (r.i64()?, r.i64()?);
        let signal = r.f32s()?;
        let mean = match model.stft.normalisation() {
            None => None,
            Some(norm) => {
                let speech_columns = r.u64()?;
                let mean = (0..norm.prior_db.len())
                    .map(|_| r.f64())
                    .collect::<Result<Vec<_>, _>>()?;
                Some(dsp::stft::RunningMean {
                    mean,
                    speech_columns,
                })
            }
        };
        session.columns =
            ColumnStream::from_parts(Arc::clone(&model.stft), base, next, signal, mean)
                .map_err(bad)?;
        session.step = match r.u8()? {
            0 => None,
            1 => {
                let (head, len, seen) = (r.u32()? as usize, r.u32()? as usize, r.u64()? as usize);
                let mut step = Step::new(index, &model, fps);
                step.ring = crate::engine::ColumnRing::from_parts(
                    model.layout.column_width(),
                    fps,
                    r.f32s()?,
                    head,
                    len,
                    seen,
                )
                .map_err(bad)?;
                step.state = r.f32s()?;
                if step.state.len() != model.state_size {
                    return Err(bad(format!(
                        "its recurrent state has {} values; model {model_name:?} has {}",
                        step.state.len(),
                        model.state_size
                    )));
                }
                Some(step)
            }
            _ => return Err(SnapshotError::Truncated),
        };
        for v in &mut session.smooth_rotation {
            *v = r.f32()?;
        }
        session.smooth_weights = r.f32s()?;
        r.finish()?;
        let owed = session.owed();
        if session.smooth_weights.len() != model.expression_channels()
            || session.next_frame > owed
            || (session.step.is_none() != (session.next_frame == 0))
            || session.resampled > session.resampler.output_target()
        {
            return Err(bad("its counts do not agree with each other".into()));
        }
        Ok((session, id, tenant))
    }
}

/// The session's state, sealed for a resume on any replica with the same key; `cause`
/// labels the count (`drain` or `interval`).
pub(super) fn seal(
    service: &Service,
    session: &Session,
    id: &str,
    tenant: &str,
    cause: &'static str,
) -> StateSnapshot {
    let body = session
        .snapshot_body(id, tenant)
        .expect(bug!("a snapshot is asked for only of a resumable session"));
    let key = service
        .resume_key()
        .expect(bug!("a snapshot is asked for only with a key"));
    ::metrics::counter!(m::SNAPSHOTS_TOTAL, "cause" => cause).increment(1);
    StateSnapshot {
        data: key.seal(&body).into(),
        next_frame: session.frames_made(),
        audio_samples: session.resampler.input_samples(),
    }
}

/// Why a config's `snapshot_interval_ms` cannot be had on this server, if it cannot.
/// Checked before a resume takes its session, so a refusal leaves it where it was.
pub(super) fn check_snapshot_interval(service: &Service, interval_ms: u32) -> Result<(), Error> {
    if interval_ms == 0 {
        return Ok(());
    }
    if service.resume_key().is_none() {
        return Err(Error::invalid(
            "config.snapshot_interval_ms: this server makes no snapshots (it runs without --resume-key)",
        ));
    }
    let window = service.limits.resume_window;
    if window.is_zero() {
        return Err(Error::invalid(
            "config.snapshot_interval_ms: resuming is off on this server (--resume-window-secs 0)",
        ));
    }
    let longest = u32::try_from(window.as_millis()).unwrap_or(u32::MAX);
    if !(MIN_SNAPSHOT_INTERVAL_MS..=longest).contains(&interval_ms) {
        return Err(Error::invalid(format!(
            "config.snapshot_interval_ms {interval_ms} is out of range: {MIN_SNAPSHOT_INTERVAL_MS} to {longest} (a snapshot older than this server's resume window is refused)"
        )));
    }
    Ok(())
}

/// Frames between the snapshots `interval_ms` asks for (`None`: none asked), or why
/// this session cannot have them.
pub(super) fn snapshot_every(
    transport: Transport,
    session: &Session,
    interval_ms: u32,
) -> Result<Option<u64>, Error> {
    if interval_ms == 0 {
        return Ok(None);
    }
    if !(session.resumable() && transport.resumes()) {
        return Err(Error::invalid(format!(
            "config.snapshot_interval_ms: a session at {} Hz cannot resume, so it has no snapshots (PROTOCOL.md, \"Resuming a session\")",
            session.settings.sample_rate
        )));
    }
    let frames = (f64::from(interval_ms) / 1000.0 * session.settings.fps).ceil() as u64;
    Ok(Some(frames.max(1)))
}
