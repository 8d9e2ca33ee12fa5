//! Protobuf <-> session types, and the one mapping from [`ErrorKind`] to a gRPC code, an
//! HTTP status and a WebSocket close code.

use facestream_proto::v1 as pb;

use crate::dsp::pcm::Encoding;
use crate::error::{Error, ErrorKind};
use crate::model::Model;
use crate::session::{
    ClientMessage, ControlRequest, FrameOut, OutputUpdate, Resume, ResumeFrom, Rig, ServerMessage,
    SessionConfig,
};

pub fn grpc_code(kind: ErrorKind) -> tonic::Code {
    match kind {
        ErrorKind::InvalidArgument => tonic::Code::InvalidArgument,
        ErrorKind::ResourceExhausted => tonic::Code::ResourceExhausted,
        ErrorKind::Unauthenticated => tonic::Code::Unauthenticated,
        ErrorKind::Unavailable => tonic::Code::Unavailable,
        ErrorKind::DeadlineExceeded => tonic::Code::DeadlineExceeded,
        ErrorKind::Internal => tonic::Code::Internal,
        ErrorKind::Cancelled => tonic::Code::Cancelled,
    }
}

pub fn http_status(kind: ErrorKind) -> axum::http::StatusCode {
    use axum::http::StatusCode as S;
    match kind {
        ErrorKind::InvalidArgument => S::BAD_REQUEST,
        ErrorKind::ResourceExhausted => S::TOO_MANY_REQUESTS,
        ErrorKind::Unauthenticated => S::UNAUTHORIZED,
        ErrorKind::Unavailable => S::SERVICE_UNAVAILABLE,
        ErrorKind::DeadlineExceeded => S::REQUEST_TIMEOUT,
        ErrorKind::Internal => S::INTERNAL_SERVER_ERROR,
        // nginx's "client closed request": never sent, since nobody is left to read it.
        ErrorKind::Cancelled => S::from_u16(499).expect("499 is a valid status code"),
    }
}

/// WebSocket close codes: the private range 4000-4999, 4000 + the HTTP status; a failure
/// inside the server is the protocol's own 1011 (internal error).
pub fn ws_close_code(kind: ErrorKind) -> u16 {
    match kind {
        ErrorKind::Internal => 1011,
        ErrorKind::Cancelled => 1001,
        _ => 4000 + http_status(kind).as_u16(),
    }
}

fn end_reason(r: crate::session::EndReason) -> pb::EndReason {
    use crate::session::EndReason as R;
    match r {
        R::Completed => pb::EndReason::Completed,
        R::Draining => pb::EndReason::Draining,
        R::Idle => pb::EndReason::Idle,
        R::MaxDuration => pb::EndReason::MaxDuration,
    }
}

/// The gRPC status name (`INVALID_ARGUMENT`, …), also used in WebSocket error messages.
pub fn code_name(kind: ErrorKind) -> &'static str {
    match kind {
        ErrorKind::InvalidArgument => "INVALID_ARGUMENT",
        ErrorKind::ResourceExhausted => "RESOURCE_EXHAUSTED",
        ErrorKind::Unauthenticated => "UNAUTHENTICATED",
        ErrorKind::Unavailable => "UNAVAILABLE",
        ErrorKind::DeadlineExceeded => "DEADLINE_EXCEEDED",
        ErrorKind::Internal => "INTERNAL",
        ErrorKind::Cancelled => "CANCELLED",
    }
}

/// The gRPC status of `e`: its code, its message, and its reason as a
/// `google.rpc.ErrorInfo` in the details (domain [`facestream_proto::REASON_DOMAIN`]).
pub fn status(e: Error) -> tonic::Status {
    use tonic_types::{ErrorDetails, StatusExt};
    let details = ErrorDetails::with_error_info(
        e.reason.name(),
        facestream_proto::REASON_DOMAIN,
        std::collections::HashMap::<String, String>::new(),
    );
    tonic::Status::with_error_details(grpc_code(e.kind), e.message, details)
}

pub fn encoding(value: i32) -> Result<Option<Encoding>, Error> {
    match pb::AudioEncoding::try_from(value) {
        Ok(pb::AudioEncoding::Unspecified) => Ok(None),
        Ok(pb::AudioEncoding::PcmS16le) => Ok(Some(Encoding::S16le)),
        Ok(pb::AudioEncoding::PcmF32le) => Ok(Some(Encoding::F32le)),
        Err(_) => Err(Error::invalid(format!(
            "config.encoding {value} is not a known AudioEncoding"
        ))),
    }
}

pub fn rig(value: i32) -> Result<Rig, Error> {
    match pb::OutputRig::try_from(value) {
        Ok(pb::OutputRig::Unspecified | pb::OutputRig::Facewarehouse46) => Ok(Rig::FaceWarehouse46),
        Ok(pb::OutputRig::Arkit52) => Ok(Rig::Arkit52),
        Err(_) => Err(Error::invalid(format!(
            "config.rig {value} is not a known OutputRig"
        ))),
    }
}

pub fn session_config(c: pb::SessionConfig) -> Result<SessionConfig, Error> {
    Ok(SessionConfig {
        sample_rate: c.sample_rate,
        encoding: encoding(c.encoding)?,
        channels: c.channels,
        fps: c.fps,
        model: c.model,
        rig: rig(c.rig)?,
        smoothing: c.smoothing,
        output: c.output.map(controls).unwrap_or_default(),
        client_label: c.client_label,
        resume: resume(c.resume_token, c.resume_snapshot, c.resume_from_frame)?,
        snapshot_interval_ms: c.snapshot_interval_ms,
    })
}

/// A config's resume fields as a resume request: none when both are empty.
pub fn resume(
    token: String,
    snapshot: impl Into<bytes::Bytes>,
    from_frame: u64,
) -> Result<Option<Resume>, Error> {
    let snapshot: bytes::Bytes = snapshot.into();
    let from = match (token.is_empty(), snapshot.is_empty()) {
        (true, true) if from_frame == 0 => return Ok(None),
        (true, true) => {
            return Err(Error::invalid(
                "config.resume_from_frame is set without resume_token or resume_snapshot",
            ))
        }
        (false, false) => {
            return Err(Error::invalid(
                "config has both resume_token and resume_snapshot; send one",
            ))
        }
        (false, true) => ResumeFrom::Token(token),
        (true, false) => ResumeFrom::Snapshot(snapshot),
    };
    Ok(Some(Resume { from, from_frame }))
}

/// Map order is not meaningful; sorting by name makes the first error reported the same
/// from one run to the next.
fn sorted(map: std::collections::HashMap<String, f32>) -> Vec<(String, f32)> {
    let mut v: Vec<_> = map.into_iter().collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

pub fn controls(c: pb::OutputControls) -> ControlRequest {
    ControlRequest {
        multipliers: sorted(c.multipliers),
        offsets: sorted(c.offsets),
        clamp: c.clamp,
    }
}

pub fn rig_value(rig: Rig) -> pb::OutputRig {
    match rig {
        Rig::FaceWarehouse46 => pb::OutputRig::Facewarehouse46,
        Rig::Arkit52 => pb::OutputRig::Arkit52,
    }
}

pub fn client_message(req: pb::AnimateRequest) -> Result<ClientMessage, Error> {
    match req.kind {
        Some(pb::animate_request::Kind::Config(c)) => Ok(ClientMessage::Config(session_config(c)?)),
        Some(pb::animate_request::Kind::Audio(a)) => Ok(ClientMessage::Audio(a.pcm.into())),
        Some(pb::animate_request::Kind::End(_)) => Ok(ClientMessage::End),
        Some(pb::animate_request::Kind::Update(u)) => Ok(ClientMessage::Update(OutputUpdate {
            output: u.output.map(controls),
            smoothing: u.smoothing,
        })),
        None => Err(Error::invalid(
            "empty AnimateRequest: set one of config, audio, update, end",
        )),
    }
}

pub fn frame(f: &FrameOut, latency: f64) -> pb::Frame {
    let [w, x, y, z] = f.rotation;
    pb::Frame {
        index: f.index,
        timestamp: f.timestamp,
        rotation: Some(pb::Quaternion { w, x, y, z }),
        weights: f.weights.clone(),
        latency,
        head_angles: Some(pb::HeadAngles {
            yaw: f.head_angles[0],
            pitch: f.head_angles[1],
            roll: f.head_angles[2],
        }),
    }
}

/// Encodes one message; frames get their latency stamped (and recorded) now, as they
/// leave.
pub fn response(msg: &ServerMessage, transport: crate::session::Transport) -> pb::AnimateResponse {
    use pb::animate_response::Kind;
    let kind = match msg {
        ServerMessage::Started(s) => Kind::Started(pb::SessionStarted {
            session_id: s.session_id.clone(),
            model: s.model.clone(),
            channels: s.channels.to_vec(),
            fps: s.fps,
            look_ahead_ms: s.look_ahead_ms,
            resampler_delay_ms: s.resampler_delay_ms,
            sample_rate: s.sample_rate,
            resume_token: s.resume_token.clone(),
            resumed: s.resumed,
            next_frame: s.next_frame,
            audio_samples: s.audio_samples,
        }),
        ServerMessage::Snapshot(snap) => Kind::Snapshot(pb::StateSnapshot {
            data: snap.data.to_vec(),
            next_frame: snap.next_frame,
            audio_samples: snap.audio_samples,
        }),
        ServerMessage::Frame(f) => Kind::Frame(frame(f, f.finish_latency(transport))),
        ServerMessage::Ended(e) => Kind::Ended(pb::SessionEnded {
            frames: e.frames,
            audio_seconds: e.audio_seconds,
            reason: end_reason(e.reason) as i32,
        }),
    };
    pb::AnimateResponse { kind: Some(kind) }
}

pub fn model_info(m: &Model) -> pb::ModelInfo {
    let description =
        serde_json::json!({ "training": m.manifest.training, "evaluation": m.manifest.evaluation });
    pb::ModelInfo {
        name: m.name.clone(),
        architecture: m.manifest.architecture.name().to_owned(),
        channels: m.channels.to_vec(),
        split: m.layout == crate::model::Layout::Split,
        state_size: m.state_size as u32,
        description: description.to_string(),
        look_ahead_ms: m.look_ahead_ms(),
        rigs: m
            .rigs()
            .into_iter()
            .filter_map(|r| {
                let (channels, unmapped) = m.rig_channels(r)?;
                Some(pb::RigInfo {
                    rig: rig_value(r) as i32,
                    channels: channels.to_vec(),
                    unmapped: unmapped.to_vec(),
                })
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::Reason;

    #[test]
    fn every_reason_is_documented_with_its_code() {
        let protocol = include_str!("../../../PROTOCOL.md");
        let mut names = std::collections::HashSet::new();
        for r in Reason::ALL {
            assert!(names.insert(r.name()), "{} twice", r.name());
            let row = format!("| `{}` | `{}` |", r.name(), code_name(r.kind()));
            assert!(protocol.contains(&row), "PROTOCOL.md has no row {row}");
            // An error of a kind takes its general reason, which is one of that kind's.
            assert_eq!(Error::new(r.kind(), "").reason.kind(), r.kind());
        }
    }
}
