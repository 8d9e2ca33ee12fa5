use std::sync::Arc;
use std::time::Instant;

use crate::dsp::{clock, pcm::Encoding, resample::ResamplerBank};
use crate::model::Model;
use crate::rig::{OutputControls, Rig};

use super::messages::FrameOut;
use super::pose::{head_angles, quaternion};
use super::state::Session;
use super::validate::Settings;
use crate::model::PlanOptions;

/// The default model's graphs with the given look-ahead in its manifest.
fn model_with_look_ahead(look_ahead: u64) -> Arc<Model> {
    let folder = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../models/default"));
    let mut model = Model::load(folder, &PlanOptions::default()).expect("the shipped model loads");
    model.manifest.look_ahead_samples = look_ahead;
    Arc::new(model)
}

fn session(model: Arc<Model>, bank: &ResamplerBank) -> Session {
    let settings = Settings {
        sample_rate: 44_100,
        encoding: Encoding::S16le,
        channels: 1,
        fps: 30.0,
        model: 0,
        smoothing: 0.0,
        rig: Rig::FaceWarehouse46,
        controls: OutputControls::identity(46),
        label: String::new(),
    };
    Session::new(settings, model, bank).unwrap()
}

#[test]
fn the_frames_kept_for_a_resume_are_the_last_ones_made() {
    let bank = ResamplerBank::new();
    let mut s = session(model_with_look_ahead(0), &bank);
    s.keep_recent(3);
    let pcm: Vec<u8> = (0..44_100)
        .flat_map(|i| ((i % 200) as i16 * 50).to_le_bytes())
        .collect();
    s.feed(&pcm).unwrap();
    let mut made = vec![];
    while s.frame_ready() {
        let step = s.begin_frame(Vec::new());
        made.push(s.finish_frame(step, Instant::now()));
    }
    assert!(made.len() > 3, "{} frames", made.len());
    let view = |f: &FrameOut| (f.index, f.weights.clone(), f.rotation);
    let kept: Vec<_> = s.recent.iter().map(view).collect();
    let last: Vec<_> = made[made.len() - 3..].iter().map(view).collect();
    assert_eq!(kept, last);
}

/// Feeds `total` samples of 44.1 kHz audio in chunks of `chunk`, then ends; returns,
/// for each frame, how many input samples had arrived when it became ready (`None`
/// for the frames only the end of audio released).
fn readiness(look_ahead: u64, total: usize, chunk: usize) -> Vec<Option<usize>> {
    let bank = ResamplerBank::new();
    let mut s = session(model_with_look_ahead(look_ahead), &bank);
    let mut ready_at = vec![];
    let mut fed = 0;
    let drain = |s: &mut Session, at: Option<usize>, ready_at: &mut Vec<Option<usize>>| {
        while s.frame_ready() {
            let step = s.begin_frame(Vec::new());
            s.finish_frame(step, Instant::now());
            ready_at.push(at);
        }
    };
    while fed < total {
        let n = chunk.min(total - fed);
        let pcm: Vec<u8> = (0..n)
            .flat_map(|i| (((fed + i) % 200) as i16 * 50).to_le_bytes())
            .collect();
        s.feed(&pcm).unwrap();
        fed += n;
        drain(&mut s, Some(fed), &mut ready_at);
    }
    s.end();
    drain(&mut s, None, &mut ready_at);
    assert_eq!(s.frames_made(), s.owed());
    ready_at
}

/// Ry(yaw) · Rx(pitch) · Rz(roll) as a quaternion (w, x, y, z).
fn from_angles([yaw, pitch, roll]: [f64; 3]) -> [f64; 4] {
    let mul = |a: [f64; 4], b: [f64; 4]| {
        [
            a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
            a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
            a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
            a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
        ]
    };
    let (y, p, r) = (yaw / 2.0, pitch / 2.0, roll / 2.0);
    let q = mul(
        mul([y.cos(), 0.0, y.sin(), 0.0], [p.cos(), p.sin(), 0.0, 0.0]),
        [r.cos(), 0.0, 0.0, r.sin()],
    );
    if q[0] < 0.0 {
        q.map(|v| -v)
    } else {
        q
    }
}

#[test]
fn head_angles_rebuild_the_quaternion_and_are_twice_the_vector_part_when_small() {
    for angles in [
        [0.3, -0.2, 0.1],
        [-1.2, 0.7, -0.4],
        [2.5, 0.1, 3.0],
        [0.0, 1.4, 0.0],
    ] {
        let got = head_angles(from_angles(angles));
        for (g, w) in got.iter().zip(angles) {
            assert!((g - w).abs() < 1e-9, "{angles:?} -> {got:?}");
        }
    }
    let q = quaternion([0.01, 0.02, -0.005]);
    let [yaw, pitch, roll] = head_angles(q);
    assert!(
        (pitch - 0.02).abs() < 1e-3 && (yaw - 0.04).abs() < 1e-3 && (roll + 0.01).abs() < 1e-3,
        "{:?}",
        [yaw, pitch, roll]
    );
}

#[test]
fn a_look_ahead_model_sends_each_frame_once_its_look_ahead_has_arrived() {
    let look = 3_840; // 30 hops, 87 ms
    let total = 44_100 + 1_000; // not a whole number of frames
    let chunk = 128;
    for (l, ready) in [
        (0, readiness(0, total, chunk)),
        (look, readiness(look, total, chunk)),
    ] {
        // Exactly ceil(D * fps) frames, look-ahead or not.
        assert_eq!(
            ready.len() as u64,
            clock::frame_count(total as u64, 44_100, 30.0),
            "look-ahead {l}"
        );
        for (t, at) in ready.iter().enumerate() {
            let t = t as u64;
            // The earliest a frame may go: its time has come (it is owed) and its
            // window, look-ahead included, is in.
            let due = (clock::window_end(t, 30.0, l) as usize)
                .max((t as f64 * 44_100.0 / 30.0).floor() as usize + 1);
            match at {
                Some(at) => {
                    assert!(
                        *at >= due,
                        "look-ahead {l}: frame {t} sent at {at} samples, before {due}"
                    );
                    assert!(
                        *at < due + chunk,
                        "look-ahead {l}: frame {t} waited past {due} (sent at {at})"
                    );
                }
                // Only frames whose window reaches past the audio wait for the end.
                None => assert!(
                    due > total,
                    "look-ahead {l}: frame {t} (due at {due}) waited for the end"
                ),
            }
        }
    }
    let with = readiness(look, total, chunk);
    assert_eq!(
        with[0],
        Some(look as usize),
        "the first frame waits for its look-ahead"
    );
    // The end of audio releases the frames whose look-ahead reaches past the audio.
    let flushed = with.iter().filter(|a| a.is_none()).count();
    assert!(
        (2..=3).contains(&flushed),
        "{flushed} frames released by the end of audio"
    );
    assert_eq!(
        readiness(0, total, chunk)
            .iter()
            .filter(|a| a.is_none())
            .count(),
        0
    );
}
