//! An Audio2Face-3D-compatible endpoint:
//! `nvidia_ace.services.a2f_controller.v1.A2FControllerService/ProcessAudioStream`, so
//! NVIDIA's A2F-3D clients drive a facestream session unchanged.
//!
//! One call is one clip. In: `audio_stream_header` (s16le mono, 8-96 kHz; blendshape
//! multipliers, offsets and clamping by ARKit name in A2F's PascalCase), then
//! `audio_with_emotion` chunks, then `end_of_audio`. Out: the stream header (the 52 ARKit
//! names in PascalCase, the joint `Head`, the audio header, the wall-clock start), one
//! `animation_data` per frame (its weights and head rotation at time code `index / 30`,
//! with the input audio that frame covers echoed back at its own time code), any audio
//! left at the end, the `END_OF_A2F_AUDIO_PROCESSING` event and a SUCCESS status; then
//! the call ends, without waiting for the client to half-close (A2F clients do not).
//! Emotion inputs, face parameters and controls of A2F's tongue shapes are accepted and
//! ignored, and an INFO status after the header says so. A failure is an ERROR status with the reason, then the gRPC status.
//!
//! The session itself is the one both other transports run ([`session::drive`]).

use std::collections::HashMap;
use std::pin::Pin;
use std::sync::{Arc, Mutex};

use facestream_proto::a2f::{animation, audio, controller, messages, status};
use futures::{Stream, StreamExt};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::task::TaskTracker;
use tonic::{Request, Response, Status, Streaming};

use super::convert;
use crate::dsp::pcm::Encoding;
use crate::error::Error;
use crate::rig::{Rig, ARKIT_52};
use crate::session::Service;
use crate::session::{
    self, ClientMessage, ControlRequest, ServerMessage, SessionConfig, Transport,
};

/// Frames per second of an A2F session (A2F clients do not choose one).
pub const A2F_FPS: f64 = 30.0;
/// The joint the head rotation is reported on.
pub const HEAD_JOINT: &str = "Head";

type A2fResponse = Result<messages::A2f3dAnimationDataStream, Status>;
type ResponseStream = Pin<Box<dyn Stream<Item = A2fResponse> + Send>>;

pub struct A2fApi {
    service: Arc<Service>,
    /// Session tasks, waited for at shutdown.
    tracker: TaskTracker,
}

impl A2fApi {
    pub fn new(service: Arc<Service>, tracker: TaskTracker) -> Self {
        Self { service, tracker }
    }
}

/// ARKit's camelCase name in A2F's PascalCase (`jawOpen` → `JawOpen`).
pub fn pascal(name: &str) -> String {
    let mut c = name.chars();
    c.next()
        .map(|f| f.to_ascii_uppercase().to_string() + c.as_str())
        .unwrap_or_default()
}

/// The blend shapes Audio2Face-3D outputs beyond ARKit's 52 (its tongue; `TongueOut` is
/// ARKit's own). NVIDIA's shipped configs set multipliers and offsets for them; facestream
/// outputs none, so they are accepted, change nothing, and the client is told once.
pub const A2F_TONGUE: [&str; 16] = [
    "TongueTipUp",
    "TongueTipDown",
    "TongueTipLeft",
    "TongueTipRight",
    "TongueRollUp",
    "TongueRollDown",
    "TongueRollLeft",
    "TongueRollRight",
    "TongueUp",
    "TongueDown",
    "TongueLeft",
    "TongueRight",
    "TongueIn",
    "TongueStretch",
    "TongueWide",
    "TongueNarrow",
];

/// What the session needs from the header, and what the response header echoes.
struct Header {
    config: SessionConfig,
    audio: audio::AudioHeader,
    /// What was sent that has no effect here (emotion or face parameters, controls of
    /// A2F's tongue shapes): accepted, and the client is told in one INFO status.
    ignored: Vec<String>,
}

fn header(h: messages::AudioWithEmotionStreamHeader) -> Result<Header, Error> {
    let a = h.audio_header.ok_or_else(|| {
        Error::invalid("audio_stream_header.audio_header is required (PCM, 1 channel, 16 bits)")
    })?;
    if a.bits_per_sample != 16 {
        return Err(Error::invalid(format!(
            "audio_header.bits_per_sample {} is not supported: send 16-bit PCM (s16le)",
            a.bits_per_sample
        )));
    }
    if a.channel_count != 1 {
        return Err(Error::invalid(format!(
            "audio_header.channel_count {} is not supported: send mono",
            a.channel_count
        )));
    }
    let names: HashMap<String, &str> = ARKIT_52.iter().map(|n| (pascal(n), *n)).collect();
    let mut output = ControlRequest::default();
    let mut tongue: Vec<String> = vec![];
    if let Some(b) = h.blendshape_params {
        let mut rename = |map: HashMap<String, f32>,
                          field: &str|
         -> Result<Vec<(String, f32)>, Error> {
            let mut v = vec![];
            for (k, x) in map {
                match names.get(&k) {
                    Some(n) => v.push(((*n).to_owned(), x)),
                    None if A2F_TONGUE.contains(&k.as_str()) => {
                        if !tongue.contains(&k) {
                            tongue.push(k);
                        }
                    }
                    None => {
                        return Err(Error::invalid(format!(
                            "blendshape_params.{field}: {:?} is neither one of the 52 names in the stream header nor one of Audio2Face-3D's tongue shapes",
                            k.chars().take(64).collect::<String>()
                        )))
                    }
                }
            }
            v.sort_by(|a, b| a.0.cmp(&b.0));
            Ok(v)
        };
        output.multipliers = rename(b.bs_weight_multipliers, "bs_weight_multipliers")?;
        output.offsets = rename(b.bs_weight_offsets, "bs_weight_offsets")?;
        output.clamp = b.enable_clamping_bs_weight;
    }
    let mut ignored: Vec<String> = vec![];
    if h.emotion_params.is_some() {
        ignored.push("emotion_params".into());
    }
    if h.emotion_post_processing_params.is_some() {
        ignored.push("emotion_post_processing_params".into());
    }
    if h.face_params.is_some() {
        ignored.push("face_params".into());
    }
    if !tongue.is_empty() {
        tongue.sort();
        ignored.push(format!(
            "blendshape_params for {} (Audio2Face-3D's tongue shapes, which facestream does not output)",
            tongue.join(", ")
        ));
    }
    Ok(Header {
        config: SessionConfig {
            sample_rate: a.samples_per_second,
            encoding: Some(Encoding::S16le),
            channels: 1,
            fps: A2F_FPS,
            model: String::new(),
            rig: Rig::Arkit52,
            smoothing: 0.0,
            output,
            client_label: "a2f".into(),
            resume: None,
            snapshot_interval_ms: 0,
        },
        audio: a,
        ignored,
    })
}

/// The input audio, kept until the frames that cover it have echoed it back.
#[derive(Default)]
struct Echo {
    /// Bytes received and not yet echoed.
    pending: Vec<u8>,
    /// Samples echoed so far.
    echoed: u64,
    /// Emotions arrived with the audio: ignored, and said so once.
    emotions: bool,
}

/// Per-call state the inbound and outbound halves share.
#[derive(Default)]
struct Call {
    echo: Echo,
    header: Option<(audio::AudioHeader, Vec<String>)>,
}

fn status_message(
    code: status::status::Code,
    message: impl Into<String>,
) -> messages::A2f3dAnimationDataStream {
    messages::A2f3dAnimationDataStream {
        stream_part: Some(messages::a2f3d_animation_data_stream::StreamPart::Status(
            status::Status {
                code: code as i32,
                message: message.into(),
            },
        )),
    }
}

fn part(
    p: messages::a2f3d_animation_data_stream::StreamPart,
) -> messages::A2f3dAnimationDataStream {
    messages::A2f3dAnimationDataStream {
        stream_part: Some(p),
    }
}

/// The echoed audio up to sample `upto` (or all of it), at its time code.
fn take_audio(call: &Mutex<Call>, upto: Option<u64>) -> Option<animation::AudioWithTimeCode> {
    let mut call = call.lock().unwrap_or_else(|p| p.into_inner());
    let rate = call.header.as_ref().map(|h| h.0.samples_per_second)?;
    let e = &mut call.echo;
    let have = (e.pending.len() / 2) as u64;
    let n = upto.map_or(have, |u| u.saturating_sub(e.echoed).min(have));
    if n == 0 {
        return None;
    }
    let bytes: Vec<u8> = e.pending.drain(..(2 * n) as usize).collect();
    let time_code = e.echoed as f64 / f64::from(rate);
    e.echoed += n;
    Some(animation::AudioWithTimeCode {
        time_code,
        audio_buffer: bytes,
    })
}

/// One session message as the A2F stream parts it becomes.
fn encode(msg: &ServerMessage, call: &Mutex<Call>) -> Vec<messages::A2f3dAnimationDataStream> {
    use messages::a2f3d_animation_data_stream::StreamPart;
    match msg {
        ServerMessage::Started(s) => {
            let (audio_header, ignored) = {
                let c = call.lock().unwrap_or_else(|p| p.into_inner());
                c.header.clone().unwrap_or_default()
            };
            let start = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs_f64())
                .unwrap_or_default();
            let mut out = vec![part(StreamPart::AnimationDataStreamHeader(
                messages::A2f3dAnimationDataStreamHeader {
                    audio_header: Some(audio_header),
                    skel_animation_header: Some(animation::SkelAnimationHeader {
                        blend_shapes: s.channels.iter().map(|n| pascal(n)).collect(),
                        joints: vec![HEAD_JOINT.into()],
                    }),
                    start_time_code_since_epoch: start,
                },
            ))];
            if !ignored.is_empty() {
                out.push(status_message(
                    status::status::Code::Info,
                    format!(
                        "accepted and ignored, since facestream's model takes no emotion or face parameters and outputs no tongue: {}",
                        ignored.join("; ")
                    ),
                ));
            }
            out
        }
        ServerMessage::Frame(f) => {
            // Latency is recorded as the frame leaves, as on the other transports.
            f.finish_latency(Transport::A2f);
            let rate = {
                let c = call.lock().unwrap_or_else(|p| p.into_inner());
                c.header.as_ref().map_or(0, |h| h.0.samples_per_second)
            };
            let end = ((f.index + 1) as f64 * f64::from(rate) / A2F_FPS).round() as u64;
            let [w, x, y, z] = f.rotation;
            vec![part(StreamPart::AnimationData(animation::AnimationData {
                skel_animation: Some(animation::SkelAnimation {
                    blend_shape_weights: vec![animation::FloatArrayWithTimeCode {
                        time_code: f.timestamp,
                        values: f.weights.clone(),
                    }],
                    rotations: vec![animation::QuatFArrayWithTimeCode {
                        time_code: f.timestamp,
                        values: vec![animation::QuatF {
                            real: w as f32,
                            i: x as f32,
                            j: y as f32,
                            k: z as f32,
                        }],
                    }],
                    ..Default::default()
                }),
                audio: take_audio(call, Some(end)),
                ..Default::default()
            }))]
        }
        // Never made for this transport (it has no resume).
        ServerMessage::Snapshot(_) => vec![],
        ServerMessage::Ended(ended) => {
            let mut out = vec![];
            if let Some(rest) = take_audio(call, None) {
                out.push(part(StreamPart::AnimationData(animation::AnimationData {
                    audio: Some(rest),
                    ..Default::default()
                })));
            }
            let emotions = call.lock().unwrap_or_else(|p| p.into_inner()).echo.emotions;
            out.push(part(StreamPart::Event(messages::Event {
                event_type: messages::EventType::EndOfA2fAudioProcessing as i32,
                metadata: None,
            })));
            // A session ended early (a drain, a time limit) is followed by its error,
            // which says so; only a completed one is a success.
            if ended.reason == session::EndReason::Completed {
                out.push(status_message(
                    status::status::Code::Success,
                    if emotions {
                        "done; the emotions sent with the audio were ignored"
                    } else {
                        "done"
                    },
                ));
            }
            out
        }
    }
}

/// One request as a session message.
fn decode(
    req: messages::AudioWithEmotionStream,
    call: &Mutex<Call>,
) -> Result<ClientMessage, Error> {
    use messages::audio_with_emotion_stream::StreamPart;
    let mut c = call.lock().unwrap_or_else(|p| p.into_inner());
    match req.stream_part {
        Some(StreamPart::AudioStreamHeader(h)) => {
            if c.header.is_some() {
                return Err(Error::invalid(
                    "a second audio_stream_header: a stream takes exactly one, first",
                ));
            }
            let h = header(h)?;
            c.header = Some((h.audio, h.ignored));
            Ok(ClientMessage::Config(h.config))
        }
        Some(StreamPart::AudioWithEmotion(a)) => {
            if c.header.is_none() {
                return Err(Error::invalid(
                    "audio before the audio_stream_header: the header comes first",
                ));
            }
            c.echo.emotions |= !a.emotions.is_empty();
            c.echo.pending.extend_from_slice(&a.audio_buffer);
            Ok(ClientMessage::Audio(a.audio_buffer.into()))
        }
        Some(StreamPart::EndOfAudio(_)) => {
            if c.header.is_none() {
                return Err(Error::invalid(
                    "end_of_audio before the audio_stream_header: the header comes first",
                ));
            }
            Ok(ClientMessage::End)
        }
        None => Err(Error::invalid(
            "empty AudioWithEmotionStream: set audio_stream_header, audio_with_emotion or end_of_audio",
        )),
    }
}

#[tonic::async_trait]
impl controller::a2f_controller_service_server::A2fControllerService for A2fApi {
    type ProcessAudioStreamStream = ResponseStream;

    async fn process_audio_stream(
        &self,
        request: Request<Streaming<messages::AudioWithEmotionStream>>,
    ) -> Result<Response<ResponseStream>, Status> {
        let key = super::grpc::bearer_key(request.metadata());
        let call = Arc::new(Mutex::new(Call::default()));
        let inbound_call = Arc::clone(&call);
        let inbound = request.into_inner().map(move |r| match r {
            Ok(req) => decode(req, &inbound_call),
            Err(status) => Err(super::grpc::inbound_error(&status)),
        });
        let (tx, rx) = mpsc::channel(64);
        self.tracker.spawn(session::drive(
            Arc::clone(&self.service),
            Transport::A2f,
            key,
            Box::pin(inbound),
            tx,
        ));
        let out = ReceiverStream::new(rx).flat_map(move |msg| {
            let parts: Vec<A2fResponse> = match msg {
                Ok(m) => encode(&m, &call).into_iter().map(Ok).collect(),
                Err(e) => vec![
                    Ok(status_message(
                        status::status::Code::Error,
                        e.message.clone(),
                    )),
                    Err(convert::status(e)),
                ],
            };
            futures::stream::iter(parts)
        });
        Ok(Response::new(Box::pin(out)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arkit_names_in_pascal_case() {
        assert_eq!(pascal("jawOpen"), "JawOpen");
        assert_eq!(pascal("eyeBlinkLeft"), "EyeBlinkLeft");
        assert_eq!(pascal(""), "");
    }

    fn audio_header(bits: u32, channels: u32) -> messages::AudioWithEmotionStreamHeader {
        messages::AudioWithEmotionStreamHeader {
            audio_header: Some(audio::AudioHeader {
                audio_format: 0,
                channel_count: channels,
                samples_per_second: 16_000,
                bits_per_sample: bits,
            }),
            ..Default::default()
        }
    }

    #[test]
    fn headers_are_checked_and_their_controls_renamed() {
        assert!(header(audio_header(24, 1))
            .err()
            .unwrap()
            .message
            .contains("bits_per_sample 24"));
        assert!(header(audio_header(16, 2))
            .err()
            .unwrap()
            .message
            .contains("channel_count 2"));
        let mut h = audio_header(16, 1);
        h.blendshape_params = Some(messages::BlendShapeParameters {
            bs_weight_multipliers: [("JawOpen".to_owned(), 1.5)].into(),
            bs_weight_offsets: [("MouthClose".to_owned(), 0.1)].into(),
            enable_clamping_bs_weight: Some(false),
        });
        h.emotion_params = Some(Default::default());
        let got = header(h).unwrap();
        assert_eq!(got.config.output.multipliers, [("jawOpen".to_owned(), 1.5)]);
        assert_eq!(got.config.output.offsets, [("mouthClose".to_owned(), 0.1)]);
        assert_eq!(got.config.output.clamp, Some(false));
        assert_eq!(got.config.rig, Rig::Arkit52);
        assert_eq!(got.ignored, ["emotion_params"]);
        let mut h = audio_header(16, 1);
        h.blendshape_params = Some(messages::BlendShapeParameters {
            bs_weight_multipliers: [("jawOpen".to_owned(), 1.5)].into(),
            ..Default::default()
        });
        let e = header(h).err().unwrap().message;
        assert!(
            e.contains("\"jawOpen\" is neither one of the 52 names"),
            "{e}"
        );
        // NVIDIA's shipped configs: the 52 and A2F's tongue shapes, all accepted.
        let mut h = audio_header(16, 1);
        h.blendshape_params = Some(messages::BlendShapeParameters {
            bs_weight_multipliers: [
                ("JawOpen".to_owned(), 1.0),
                ("TongueStretch".to_owned(), 1.0),
            ]
            .into(),
            bs_weight_offsets: [
                ("TongueTipUp".to_owned(), 0.0),
                ("TongueOut".to_owned(), 0.0),
            ]
            .into(),
            enable_clamping_bs_weight: Some(false),
        });
        let got = header(h).unwrap();
        assert_eq!(got.config.output.multipliers, [("jawOpen".to_owned(), 1.0)]);
        assert_eq!(got.config.output.offsets, [("tongueOut".to_owned(), 0.0)]);
        assert_eq!(got.ignored.len(), 1);
        assert!(
            got.ignored[0].contains("TongueStretch, TongueTipUp"),
            "{:?}",
            got.ignored
        );
    }
}
