//! Frames as files: `facestream-server animate -o` and `facestream-client stream -o` both
//! write these, so a file reads the same whichever made it (README, "Frame files").
//!
//! - JSON: each frame is the WebSocket `frame` message's object without its `type`
//!   ([`json`]); the client writes one per line, `animate` a document around them.
//! - CSV: [`csv_header`] then one [`csv_row`] per frame.

use crate::ws::Frame;

/// The CSV header: `index,timestamp,qw,qx,qy,qz,yaw,pitch,roll,latency`, then one column
/// per channel, named as the session's `started` names them.
pub fn csv_header(channels: &[String]) -> String {
    let mut line = String::from("index,timestamp,qw,qx,qy,qz,yaw,pitch,roll,latency");
    for c in channels {
        line.push(',');
        line.push_str(c);
    }
    line
}

/// One frame as a CSV row under [`csv_header`]; numbers in their shortest exact form.
pub fn csv_row(f: &Frame) -> String {
    use std::fmt::Write as _;
    let (r, a) = (f.rotation, f.head_angles);
    let mut line = format!(
        "{},{},{},{},{},{},{},{},{},{}",
        f.index, f.timestamp, r.w, r.x, r.y, r.z, a.yaw, a.pitch, a.roll, f.latency
    );
    for w in f.weights.iter() {
        let _ = write!(line, ",{w}");
    }
    line
}

/// One frame as a JSON object.
pub fn json(f: &Frame) -> String {
    serde_json::to_string(f).expect("a frame serialises")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ws::{HeadAngles, Rotation};
    use std::borrow::Cow;

    #[test]
    fn a_row_has_a_value_under_every_header_column() {
        let channels = vec!["JawOpen".to_owned(), "LipsPucker".to_owned()];
        let f = Frame {
            index: 3,
            timestamp: 0.1,
            rotation: Rotation {
                w: 1.0,
                ..Default::default()
            },
            weights: Cow::Owned(vec![0.5, 0.1]),
            head_angles: HeadAngles::default(),
            latency: 0.002,
        };
        let header = csv_header(&channels);
        let row = csv_row(&f);
        assert_eq!(header.split(',').count(), row.split(',').count());
        assert!(header.ends_with(",latency,JawOpen,LipsPucker"), "{header}");
        assert_eq!(row, "3,0.1,1,0,0,0,0,0,0,0.002,0.5,0.1");
        let back: Frame = serde_json::from_str(&json(&f)).unwrap();
        assert_eq!(back, f);
    }
}
