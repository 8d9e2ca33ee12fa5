//! Live Link Face over UDP: each received frame as the datagram the iPhone app sends, so
//! Unreal's Apple ARKit Face plugin (and a MetaHuman behind it) moves with the voice.
//!
//! One datagram per frame, every number big-endian:
//!
//! | bytes | field |
//! |---|---|
//! | 1 | version, 6 |
//! | 4 + n | device id: i32 byte length, then UTF-8 (a UUID, 36 bytes) |
//! | 4 + n | subject name: i32 byte length, then UTF-8 |
//! | 4 | frame number, i32 (the frame's index) |
//! | 4 | subframe, f32 (0) |
//! | 4 + 4 | frame rate numerator, denominator, i32 |
//! | 1 | value count, 61 |
//! | 61 × 4 | f32: the 52 ARKit weights in `EARFaceBlendShape` order, head yaw, pitch, roll, then left and right eye yaw, pitch, roll (radians) |
//!
//! The eye angles are 0: the model makes the eyeLook blendshapes, not gaze angles, and a
//! rig fed both would turn the eyes twice. Datagrams go out at the frame cadence: frame
//! `t` leaves when it arrives or at `t / fps` after frame 0 left, whichever is later, so
//! a burst (a file sent fast) plays at its true speed.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use anyhow::Context;
use tokio::net::UdpSocket;
use tokio::sync::mpsc;

use crate::conn::Frame;

/// The only packet version Unreal's plugin accepts.
pub const VERSION: u8 = 6;
/// Values per packet: 52 weights, 3 head angles, 6 eye angles.
pub const VALUES: usize = 61;
/// ARKit weights per packet.
pub const WEIGHTS: usize = 52;

/// Encodes one frame; `weights` are the 52 ARKit weights in order.
pub fn encode(
    device_id: &str,
    subject: &str,
    frame: u64,
    fps: (i32, i32),
    weights: &[f32],
    head: [f64; 3],
) -> anyhow::Result<Vec<u8>> {
    anyhow::ensure!(
        weights.len() == WEIGHTS,
        "Live Link needs ARKit's 52 weights, the frame has {}",
        weights.len()
    );
    let mut out = Vec::with_capacity(1 + 8 + device_id.len() + subject.len() + 17 + VALUES * 4);
    out.push(VERSION);
    for s in [device_id, subject] {
        out.extend_from_slice(&(s.len() as i32).to_be_bytes());
        out.extend_from_slice(s.as_bytes());
    }
    // Live Link frame numbers are i32: a session past 2^31 frames wraps.
    out.extend_from_slice(&((frame % (1 << 31)) as i32).to_be_bytes());
    out.extend_from_slice(&0f32.to_be_bytes());
    out.extend_from_slice(&fps.0.to_be_bytes());
    out.extend_from_slice(&fps.1.to_be_bytes());
    out.push(VALUES as u8);
    let values = weights
        .iter()
        .copied()
        .chain(head.iter().map(|&a| a as f32))
        .chain([0.0; 6]);
    for v in values {
        out.extend_from_slice(&v.to_be_bytes());
    }
    Ok(out)
}

/// A frame rate as Live Link's rational: whole rates over 1, others over 1000.
pub fn frame_rate(fps: f64) -> (i32, i32) {
    if fps.fract() == 0.0 {
        (fps as i32, 1)
    } else {
        ((fps * 1000.0).round() as i32, 1000)
    }
}

/// Sends frames to one Live Link receiver at their cadence, from a task of its own so
/// the session never waits for it.
pub struct LiveLink {
    tx: mpsc::UnboundedSender<Frame>,
    task: tokio::task::JoinHandle<anyhow::Result<u64>>,
}

impl LiveLink {
    /// Binds a UDP socket for `to` and starts the sender; `subject` is the name Unreal
    /// lists the source under.
    pub async fn start(to: SocketAddr, subject: String, fps: f64) -> anyhow::Result<Self> {
        let bind: SocketAddr = if to.is_ipv4() {
            "0.0.0.0:0".parse()?
        } else {
            "[::]:0".parse()?
        };
        let socket = UdpSocket::bind(bind)
            .await
            .context("cannot open a UDP socket for Live Link")?;
        socket
            .connect(to)
            .await
            .with_context(|| format!("cannot address Live Link receiver {to}"))?;
        let device = uuid::Uuid::new_v4().to_string();
        let rate = frame_rate(fps);
        let (tx, mut rx) = mpsc::unbounded_channel::<Frame>();
        let task = tokio::spawn(async move {
            let mut first: Option<(Instant, u64)> = None;
            let mut sent = 0u64;
            while let Some(f) = rx.recv().await {
                let (t0, i0) = *first.get_or_insert((Instant::now(), f.index));
                let due = t0 + Duration::from_secs_f64(f.index.saturating_sub(i0) as f64 / fps);
                tokio::time::sleep_until(due.into()).await;
                let packet = encode(
                    &device,
                    &subject,
                    f.index,
                    rate,
                    &f.weights,
                    f.head_angles.to_array(),
                )?;
                // A receiver that is not up yet refuses datagrams (ICMP port
                // unreachable): Live Link is fire and forget, so that is not an error.
                match socket.send(&packet).await {
                    Ok(_) => sent += 1,
                    Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => {}
                    Err(e) => return Err(e).context("sending a Live Link packet"),
                }
            }
            Ok(sent)
        });
        Ok(Self { tx, task })
    }

    /// Queues a frame.
    pub fn send(&self, frame: &Frame) {
        let _ = self.tx.send(frame.clone());
    }

    /// Waits until every queued frame has gone; the count of datagrams sent.
    pub async fn finish(self) -> anyhow::Result<u64> {
        drop(self.tx);
        self.task.await.context("the Live Link sender panicked")?
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An independent reading of the layout above.
    fn decode(p: &[u8]) -> (u8, String, String, i32, f32, i32, i32, Vec<f32>) {
        let mut at = 0;
        let mut take = |n: usize| {
            let s = &p[at..at + n];
            at += n;
            s.to_vec()
        };
        let version = take(1)[0];
        let string = |take: &mut dyn FnMut(usize) -> Vec<u8>| {
            let n = i32::from_be_bytes(take(4).try_into().unwrap()) as usize;
            String::from_utf8(take(n)).unwrap()
        };
        let device = string(&mut take);
        let subject = string(&mut take);
        let i32_of = |b: Vec<u8>| i32::from_be_bytes(b.try_into().unwrap());
        let frame = i32_of(take(4));
        let sub = f32::from_be_bytes(take(4).try_into().unwrap());
        let num = i32_of(take(4));
        let den = i32_of(take(4));
        let count = take(1)[0] as usize;
        let values = (0..count)
            .map(|_| f32::from_be_bytes(take(4).try_into().unwrap()))
            .collect();
        assert_eq!(at, p.len(), "nothing after the values");
        (version, device, subject, frame, sub, num, den, values)
    }

    #[test]
    fn a_packet_is_the_layout_byte_for_byte() {
        let weights: Vec<f32> = (0..52).map(|i| i as f32 / 100.0).collect();
        let p = encode("0123", "face", 7, (30, 1), &weights, [0.1, -0.2, 0.3]).unwrap();
        assert_eq!(&p[..5], &[6, 0, 0, 0, 4]);
        assert_eq!(&p[5..9], b"0123");
        assert_eq!(&p[9..13], &[0, 0, 0, 4]);
        assert_eq!(&p[13..17], b"face");
        assert_eq!(&p[17..21], &[0, 0, 0, 7]);
        assert_eq!(&p[21..25], &[0, 0, 0, 0]);
        assert_eq!(&p[25..33], &[0, 0, 0, 30, 0, 0, 0, 1]);
        assert_eq!(p[33], 61);
        assert_eq!(&p[34 + 17 * 4..34 + 18 * 4], &0.17f32.to_be_bytes());
        assert_eq!(p.len(), 34 + 61 * 4);
        let (v, d, s, f, sub, num, den, values) = decode(&p);
        assert_eq!(
            (v, d.as_str(), s.as_str(), f, sub, num, den),
            (6, "0123", "face", 7, 0.0, 30, 1)
        );
        assert_eq!(&values[..52], &weights[..]);
        assert_eq!(&values[52..55], &[0.1, -0.2, 0.3]);
        assert_eq!(&values[55..], &[0.0; 6]);
        assert!(encode("0123", "face", 7, (30, 1), &weights[..46], [0.0; 3]).is_err());
    }

    #[test]
    fn frame_rates_are_rationals() {
        assert_eq!(frame_rate(30.0), (30, 1));
        assert_eq!(frame_rate(29.97), (29970, 1000));
    }
}
