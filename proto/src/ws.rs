//! The WebSocket session's JSON text messages, both ways, as serde types (PROTOCOL.md,
//! "WebSocket"): the server writes and reads these, the client and the tests too, so a
//! field renamed on one side fails to compile or to parse on the other instead of being
//! read as `""` or 0.
//!
//! Server messages borrow what they carry ([`Cow`]): a frame's weights are serialised
//! from the session's buffer, not copied; a parsed message owns its fields.

use std::borrow::Cow;
use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// A text message from the client. Binary messages are audio and are not JSON.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ClientText {
    Config(Config),
    Update(Update),
    End(End),
}

/// The first message: `facestream.v1.SessionConfig` under its proto names, enums by name.
/// Unset fields are left out when written and take the server's default when read.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    #[serde(skip_serializing_if = "is_default")]
    pub sample_rate: u32,
    /// `pcm_s16le` or `pcm_f32le` (the proto's `AUDIO_ENCODING_*` names are taken too).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub encoding: Option<String>,
    #[serde(skip_serializing_if = "is_default")]
    pub channels: u32,
    #[serde(skip_serializing_if = "is_default")]
    pub fps: f64,
    #[serde(skip_serializing_if = "is_default")]
    pub model: String,
    /// `facewarehouse_46` or `arkit_52`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rig: Option<String>,
    #[serde(skip_serializing_if = "is_default")]
    pub smoothing: f32,
    /// `json` or `protobuf`: how frames come back.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub frame_encoding: Option<String>,
    #[serde(skip_serializing_if = "is_default")]
    pub client_label: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub output: Option<Controls>,
    #[serde(skip_serializing_if = "is_default")]
    pub resume_token: String,
    /// Base64 (standard alphabet, padded), as the `snapshot` message gives it.
    #[serde(skip_serializing_if = "is_default")]
    pub resume_snapshot: String,
    #[serde(skip_serializing_if = "is_default")]
    pub resume_from_frame: u64,
    #[serde(skip_serializing_if = "is_default")]
    pub snapshot_interval_ms: u32,
}

/// `facestream.v1.OutputControls` under its proto names.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Controls {
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub multipliers: BTreeMap<String, f32>,
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub offsets: BTreeMap<String, f32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub clamp: Option<bool>,
}

/// `facestream.v1.OutputUpdate`: new output controls or smoothing mid-session.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Update {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub output: Option<Controls>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub smoothing: Option<f32>,
}

/// The client has sent all its audio.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct End {}

/// A text message from the server.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ServerText<'a> {
    #[serde(borrow)]
    Started(Started<'a>),
    #[serde(borrow)]
    Snapshot(Snapshot<'a>),
    #[serde(borrow)]
    Frame(Frame<'a>),
    #[serde(borrow)]
    Ended(Ended<'a>),
    #[serde(borrow)]
    Error(ErrorText<'a>),
}

/// Where the session stands, before any frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Started<'a> {
    #[serde(borrow)]
    pub session_id: Cow<'a, str>,
    #[serde(borrow)]
    pub model: Cow<'a, str>,
    /// The names of the weights, in frame order.
    pub channels: Cow<'a, [String]>,
    pub fps: f64,
    pub look_ahead_ms: f64,
    pub resampler_delay_ms: f64,
    pub sample_rate: u32,
    /// Continues the session if this connection fails (empty: it cannot).
    #[serde(borrow)]
    pub resume_token: Cow<'a, str>,
    pub resumed: bool,
    /// The first frame this connection sends.
    pub next_frame: u64,
    /// Sample frames the session already has: audio goes on from there.
    pub audio_samples: u64,
}

/// The session's sealed state, to resume it on another replica.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Snapshot<'a> {
    /// Base64 (standard alphabet, padded).
    #[serde(borrow)]
    pub data: Cow<'a, str>,
    pub next_frame: u64,
    pub audio_samples: u64,
}

/// One video frame of the face.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame<'a> {
    pub index: u64,
    /// Seconds of audio from the session's start to the frame's time.
    pub timestamp: f64,
    pub rotation: Rotation,
    /// One per channel of `started`, in its order.
    pub weights: Cow<'a, [f32]>,
    pub head_angles: HeadAngles,
    /// The server's own latency for this frame, seconds.
    pub latency: f64,
}

/// A unit quaternion, w >= 0.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Rotation {
    pub w: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl Rotation {
    /// `[w, x, y, z]`.
    pub fn to_array(self) -> [f64; 4] {
        [self.w, self.x, self.y, self.z]
    }
}

impl HeadAngles {
    /// `[yaw, pitch, roll]`.
    pub fn to_array(self) -> [f64; 3] {
        [self.yaw, self.pitch, self.roll]
    }
}

impl Frame<'_> {
    /// The same frame, owning its weights: what a client keeps.
    pub fn into_owned(self) -> Frame<'static> {
        Frame {
            index: self.index,
            timestamp: self.timestamp,
            rotation: self.rotation,
            weights: Cow::Owned(self.weights.into_owned()),
            head_angles: self.head_angles,
            latency: self.latency,
        }
    }
}

/// The frame's rotation as yaw, pitch, roll, radians.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct HeadAngles {
    pub yaw: f64,
    pub pitch: f64,
    pub roll: f64,
}

/// The session is over: after the last frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ended<'a> {
    pub frames: u64,
    pub audio_seconds: f64,
    /// `completed`, `draining`, `idle` or `max_duration`.
    #[serde(borrow)]
    pub reason: Cow<'a, str>,
}

/// The session failed; a close frame follows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorText<'a> {
    /// The gRPC status name (`INVALID_ARGUMENT`, …).
    #[serde(borrow)]
    pub code: Cow<'a, str>,
    /// What a client does about it (PROTOCOL.md, "Reasons"); [`crate::REASON_DOMAIN`]'s
    /// word, as gRPC's `ErrorInfo` carries it.
    #[serde(borrow)]
    pub reason: Cow<'a, str>,
    #[serde(borrow)]
    pub message: Cow<'a, str>,
}

fn is_default<T: Default + PartialEq>(v: &T) -> bool {
    *v == T::default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_goes_out_and_comes_back_whole() {
        let weights = [0.1f32, 0.25, 1.0 / 3.0];
        let frame = ServerText::Frame(Frame {
            index: 7,
            timestamp: 7.0 / 30.0,
            rotation: Rotation {
                w: 1.0,
                ..Default::default()
            },
            weights: Cow::Borrowed(&weights),
            head_angles: HeadAngles::default(),
            latency: 0.002,
        });
        let text = serde_json::to_string(&frame).unwrap();
        // f32 weights in their shortest form, not as the f64 nearest them.
        assert!(
            text.contains(r#""weights":[0.1,0.25,0.33333334]"#),
            "{text}"
        );
        assert!(text.starts_with(r#"{"type":"frame","index":7,"#), "{text}");
        let back: ServerText = serde_json::from_str(&text).unwrap();
        assert_eq!(back, frame);
    }

    #[test]
    fn a_config_writes_only_what_it_sets_and_refuses_unknown_fields() {
        let config = ClientText::Config(Config {
            sample_rate: 16_000,
            encoding: Some("pcm_s16le".into()),
            ..Default::default()
        });
        let text = serde_json::to_string(&config).unwrap();
        assert_eq!(
            text,
            r#"{"type":"config","sample_rate":16000,"encoding":"pcm_s16le"}"#
        );
        assert_eq!(serde_json::from_str::<ClientText>(&text).unwrap(), config);
        let typo = r#"{"type":"config","sample_rte":16000}"#;
        let e = serde_json::from_str::<ClientText>(typo).unwrap_err();
        assert!(e.to_string().contains("sample_rte"), "{e}");
        assert_eq!(
            serde_json::to_string(&ClientText::End(End {})).unwrap(),
            r#"{"type":"end"}"#
        );
    }

    #[test]
    fn an_error_carries_its_reason() {
        let text = r#"{"type":"error","code":"INVALID_ARGUMENT","reason":"RESUME_TOKEN_UNKNOWN","message":"m"}"#;
        match serde_json::from_str::<ServerText>(text).unwrap() {
            ServerText::Error(e) => assert_eq!(e.reason, "RESUME_TOKEN_UNKNOWN"),
            other => panic!("{other:?}"),
        }
    }
}
