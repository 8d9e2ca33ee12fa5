//! One session's signal-side state: decoding, resampling, columns, the engine step
//! between frames, smoothing, the rig's retarget and the frames kept for a resume.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Instant;

use super::messages::{FrameOut, OutputUpdate};
use super::pose::{head_angles, quaternion};
use super::validate::{check_smoothing, rig_channels, Settings};
use crate::dsp::{
    clock,
    pcm::PcmDecoder,
    resample::{Resampler, ResamplerBank},
    stft::ColumnStream,
    BINS, WINDOW_COLUMNS,
};
use crate::engine::Step;
use crate::error::Error;
use crate::model::Model;
use crate::resume;
use crate::rig::{OutputControls, Rig, RigMap};

/// Decoded input and resampled output of one chunk. Per thread rather than per session:
/// a chunk goes through them without yielding, and a session between chunks keeps only
/// its own state.
#[derive(Default)]
pub(super) struct Scratch {
    pub(super) mono: Vec<f32>,
    pub(super) resampled: Vec<f32>,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::default();
}

/// The signal-side state of one session: everything but the engine round trip.
pub struct Session {
    pub(super) settings: Settings,
    pub(super) model: Arc<Model>,
    pub(super) model_name: Arc<str>,
    pub(super) decoder: PcmDecoder,
    pub(super) resampler: Resampler,
    pub(super) columns: ColumnStream,
    /// The engine step, present between frames (it travels to the engine and back).
    /// Made at the first frame, so that an idle session holds no ring.
    pub(super) step: Option<Step>,
    pub(super) next_frame: u64,
    /// 44.1 kHz samples emitted by the resampler so far.
    pub(super) resampled: u64,
    /// Smoothed rotation parameters and weights of the previous frame.
    pub(super) smooth_rotation: [f32; 3],
    pub(super) smooth_weights: Vec<f32>,
    /// The retarget to the session's rig; `None` sends the model's own channels.
    pub(super) retarget: Option<Arc<RigMap>>,
    /// The output rig's channel names, in frame order.
    pub(super) output_channels: Arc<[String]>,
    pub(super) ended: bool,
    /// The last frames made, at most `replay` of them: what a resume by token sends
    /// again, since frames in flight when a connection fails are lost with it.
    pub(super) recent: VecDeque<FrameOut>,
    pub(super) replay: usize,
    /// Audio already counted in `facestream_audio_seconds_total` (a resumed session
    /// counts each second once).
    pub(super) audio_reported: f64,
    /// When the session began (Unix ms), on whatever connection and replica: it travels
    /// with a parked session and in its snapshot, so `--max-session-secs` bounds the
    /// session's whole life, not each connection's.
    pub(super) born_unix_ms: u64,
}

impl std::fmt::Debug for Session {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Session")
            .field("next_frame", &self.next_frame)
            .finish()
    }
}

impl Session {
    pub(super) fn new(
        settings: Settings,
        model: Arc<Model>,
        resamplers: &ResamplerBank,
    ) -> Result<Self, Error> {
        let resampler = resamplers
            .resampler(settings.sample_rate)
            .map_err(|e| Error::invalid(e.to_string()))?;
        let retarget = match settings.rig {
            Rig::FaceWarehouse46 => None,
            Rig::Arkit52 => model.arkit52.clone(),
        };
        let output_channels = rig_channels(&model, settings.rig)?;
        Ok(Self {
            retarget,
            output_channels,
            decoder: PcmDecoder::new(settings.encoding, settings.channels),
            resampler,
            // Columns up to 0 are silence, which the step's ring supplies.
            columns: ColumnStream::new(Arc::clone(&model.stft), 1),
            step: None,
            next_frame: 0,
            resampled: 0,
            smooth_rotation: [0.0; 3],
            smooth_weights: vec![0.0; model.expression_channels()],
            settings,
            model_name: model.name.as_str().into(),
            model,
            ended: false,
            recent: VecDeque::new(),
            replay: 0,
            audio_reported: 0.0,
            born_unix_ms: resume::unix_ms(),
        })
    }

    /// How long the session has lived, over all its connections.
    pub(super) fn age(&self) -> std::time::Duration {
        std::time::Duration::from_millis(resume::unix_ms().saturating_sub(self.born_unix_ms))
    }

    /// Keeps the last `frames` frames for a resume by token to send again.
    pub(super) fn keep_recent(&mut self, frames: usize) {
        self.replay = frames;
        self.recent.truncate(frames);
    }

    /// Whether the session can continue on another connection: not ended, and its
    /// resampler's state can be saved (not the sinc path).
    pub fn resumable(&self) -> bool {
        !self.ended && self.resampler.state().is_some()
    }
}

impl Session {
    /// Audio in; nothing is kept from a chunk that fails. It waits, decoded, at its own
    /// rate until a frame needs it ([`Self::begin_frame`]).
    pub fn feed(&mut self, pcm: &[u8]) -> Result<(), Error> {
        SCRATCH.with_borrow_mut(|Scratch { mono, .. }| {
            mono.clear();
            self.decoder
                .decode(pcm, mono)
                .map_err(|e| Error::invalid(e.to_string()))?;
            self.resampler.defer(mono);
            Ok(())
        })
    }

    /// Resamples at least `want` samples of the audio waiting (what the next window
    /// lacks) and hands them to the column STFT; the rest waits at the input rate.
    pub(super) fn pull_audio(&mut self, want: u64) {
        SCRATCH.with_borrow_mut(|Scratch { resampled, .. }| {
            resampled.clear();
            self.resampler.drain_at_least(want, resampled);
            self.resampled += resampled.len() as u64;
            self.columns.push(resampled);
        });
    }

    /// End of audio: flush the resampler and pad silence to the last owed frame's window
    /// (look-ahead included: past the audio, the model sees silence).
    pub fn end(&mut self) {
        self.ended = true;
        SCRATCH.with_borrow_mut(|Scratch { resampled, .. }| {
            resampled.clear();
            self.resampler.finish(self.resampled, resampled);
            self.resampled += resampled.len() as u64;
            self.columns.push(resampled);
        });
        let owed = self.owed();
        if owed > 0 {
            let need = clock::window_end(owed - 1, self.settings.fps, self.look_ahead());
            let have = self.columns.available();
            if need > have {
                self.columns.push(&vec![0.0; (need - have) as usize]);
            }
        }
    }

    /// The model's look-ahead in 44.1 kHz samples: every window ends this far past its
    /// frame's time, so every frame waits for this much more audio.
    pub(super) fn look_ahead(&self) -> u64 {
        self.model.manifest.look_ahead_samples
    }

    /// Frames owed for the audio received so far.
    pub fn owed(&self) -> u64 {
        clock::frame_count(
            self.resampler.input_samples(),
            self.settings.sample_rate,
            self.settings.fps,
        )
    }

    /// Whether the next frame can be made now.
    pub fn frame_ready(&self) -> bool {
        self.next_frame < self.owed()
            && clock::window_end(self.next_frame, self.settings.fps, self.look_ahead())
                <= self.columns.available() + self.resampler.ready()
    }

    /// Takes the step for the next frame, with the new columns its window needs, written
    /// into `columns` (an empty buffer from
    /// [`EngineHandle::column_buffer`](crate::engine::EngineHandle::column_buffer)).
    pub fn begin_frame(&mut self, columns: Vec<f32>) -> Step {
        let mut step = self.step.take().unwrap_or_else(|| {
            assert_eq!(
                self.next_frame, 0,
                bug!("a frame is begun only after the last one finished")
            );
            Step::new(self.settings.model, &self.model, self.settings.fps)
        });
        #[cfg(feature = "fault-injection")]
        {
            step.panic_in_worker = self.settings.label == "fault:panic-in-inference";
        }
        let end = clock::window_end(self.next_frame, self.settings.fps, self.look_ahead());
        self.pull_audio(end.saturating_sub(self.columns.available()));
        let last = clock::newest_column(self.next_frame, self.settings.fps, self.look_ahead());
        let keep_from = last - WINDOW_COLUMNS as i64 + 1;
        debug_assert!(columns.is_empty());
        step.new_columns = columns;
        if last >= self.columns.next_column() {
            self.columns
                .take_columns(last, keep_from, &mut step.new_columns);
        }
        debug_assert!(step.new_columns.len() <= WINDOW_COLUMNS * BINS);
        step
    }

    /// The output rig's channel names, in the order of each frame's weights.
    pub fn output_channels(&self) -> &Arc<[String]> {
        &self.output_channels
    }

    /// Applies an update to the frames made from now on; on error nothing changes.
    pub fn update(&mut self, update: &OutputUpdate) -> Result<(), Error> {
        let smoothing = update
            .smoothing
            .map(|s| check_smoothing(s, "update.smoothing"))
            .transpose()?;
        if let Some(request) = &update.output {
            self.settings.controls =
                OutputControls::new(request, &self.output_channels, "update.output")
                    .map_err(Error::invalid)?;
        }
        if let Some(s) = smoothing {
            self.settings.smoothing = s;
        }
        Ok(())
    }

    /// Takes the step back from the engine and turns its outputs into the frame.
    pub fn finish_frame(&mut self, step: Step, audio_arrived: Instant) -> FrameOut {
        let a = self.settings.smoothing;
        if a > 0.0 && self.next_frame > 0 {
            for (s, x) in self.smooth_rotation.iter_mut().zip(step.rotation) {
                *s = a * *s + (1.0 - a) * x;
            }
            for (s, x) in self.smooth_weights.iter_mut().zip(&step.expression) {
                *s = a * *s + (1.0 - a) * x;
            }
        } else {
            self.smooth_rotation = step.rotation;
            self.smooth_weights.copy_from_slice(&step.expression);
        }
        let mut weights = match &self.retarget {
            Some(map) => {
                let mut out = Vec::with_capacity(map.channels.len());
                map.apply(&self.smooth_weights, &mut out);
                out
            }
            None => self.smooth_weights.clone(),
        };
        self.settings.controls.apply(&mut weights);
        let rotation = quaternion(self.smooth_rotation);
        let frame = FrameOut {
            index: self.next_frame,
            timestamp: self.next_frame as f64 / self.settings.fps,
            rotation,
            head_angles: head_angles(rotation),
            weights,
            audio_arrived,
            model: Arc::clone(&self.model_name),
        };
        self.next_frame += 1;
        self.step = Some(step);
        if self.replay > 0 {
            self.keep(&frame);
        }
        frame
    }

    /// Keeps a copy of `frame` among the recent ones, in the oldest one's buffers once
    /// they are all in use: no allocation per frame.
    pub(super) fn keep(&mut self, frame: &FrameOut) {
        let oldest = (self.recent.len() == self.replay)
            .then(|| self.recent.pop_front())
            .flatten();
        let kept = match oldest {
            Some(mut old) => {
                old.index = frame.index;
                old.timestamp = frame.timestamp;
                old.rotation = frame.rotation;
                old.head_angles = frame.head_angles;
                old.weights.clone_from(&frame.weights);
                old.audio_arrived = frame.audio_arrived;
                old
            }
            None => frame.clone(),
        };
        self.recent.push_back(kept);
    }

    pub fn frames_made(&self) -> u64 {
        self.next_frame
    }

    pub fn audio_seconds(&self) -> f64 {
        self.resampler.input_samples() as f64 / f64::from(self.settings.sample_rate)
    }
}
