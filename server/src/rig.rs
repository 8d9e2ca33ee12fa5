//! Output rigs: the model's own channels (FaceWarehouse 46) or Apple ARKit's 52
//! blendshapes, reached through a retarget map that is data, not code.
//!
//! A map file says, line by line, how each ARKit channel is made from the model's:
//!
//! ```text
//! # comments and blank lines are ignored
//! jawOpen = JawOpen                          one to one
//! mouthClose = 0.8 * LipsTogether            a weighted channel
//! browInnerUp = 0.5 * BrowsU_C + 0.5 * BrowsU_L   a weighted sum
//! cheekPuff = 0.1                            a constant
//! ```
//!
//! Weights and constants lie in [0, 1]; a sum is clamped to [0, 1]. An ARKit channel no
//! line names is 0 and listed as unmapped. The map is checked when the server starts: an
//! unknown name on either side, a channel named twice, a weight outside [0, 1] or a line
//! that does not parse stops the server with the file and line. The map shipped in the
//! binary (`server/rigs/arkit52.map`) serves any FaceWarehouse-46 model; a model folder's
//! own `rigs/arkit52.map` replaces it for that model.
//!
//! After the rig, a session's [`OutputControls`] scale, offset and clamp each output
//! channel, as Audio2Face-3D clients expect to set them.

use std::collections::HashMap;
use std::sync::Arc;

/// Apple ARKit's blendshapes, in the order of Unreal's `EARFaceBlendShape` (the order
/// Live Link Face sends them).
pub const ARKIT_52: [&str; 52] = [
    "eyeBlinkLeft",
    "eyeLookDownLeft",
    "eyeLookInLeft",
    "eyeLookOutLeft",
    "eyeLookUpLeft",
    "eyeSquintLeft",
    "eyeWideLeft",
    "eyeBlinkRight",
    "eyeLookDownRight",
    "eyeLookInRight",
    "eyeLookOutRight",
    "eyeLookUpRight",
    "eyeSquintRight",
    "eyeWideRight",
    "jawForward",
    "jawLeft",
    "jawRight",
    "jawOpen",
    "mouthClose",
    "mouthFunnel",
    "mouthPucker",
    "mouthLeft",
    "mouthRight",
    "mouthSmileLeft",
    "mouthSmileRight",
    "mouthFrownLeft",
    "mouthFrownRight",
    "mouthDimpleLeft",
    "mouthDimpleRight",
    "mouthStretchLeft",
    "mouthStretchRight",
    "mouthRollLower",
    "mouthRollUpper",
    "mouthShrugLower",
    "mouthShrugUpper",
    "mouthPressLeft",
    "mouthPressRight",
    "mouthLowerDownLeft",
    "mouthLowerDownRight",
    "mouthUpperUpLeft",
    "mouthUpperUpRight",
    "browDownLeft",
    "browDownRight",
    "browInnerUp",
    "browOuterUpLeft",
    "browOuterUpRight",
    "cheekPuff",
    "cheekSquintLeft",
    "cheekSquintRight",
    "noseSneerLeft",
    "noseSneerRight",
    "tongueOut",
];

/// The ARKit map every FaceWarehouse-46 model gets unless its folder has its own.
pub const BUILTIN_ARKIT_MAP: &str = include_str!("../rigs/arkit52.map");
/// Where the built-in map comes from, for error messages.
pub const BUILTIN_ARKIT_MAP_NAME: &str = "server/rigs/arkit52.map (built in)";
/// A model folder's own ARKit map, relative to the folder.
pub const MODEL_ARKIT_MAP: &str = "rigs/arkit52.map";

/// Output rig of the expression weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Rig {
    /// The model's own channels, as it makes them.
    #[default]
    FaceWarehouse46,
    /// Apple ARKit's 52, through the model's retarget map.
    Arkit52,
}

impl Rig {
    /// The rig's name in `/v1/models` and logs.
    pub fn name(self) -> &'static str {
        match self {
            Rig::FaceWarehouse46 => "facewarehouse_46",
            Rig::Arkit52 => "arkit_52",
        }
    }
}

/// One output channel of a map: a clamped sum of weighted model channels and a constant.
#[derive(Debug, Clone, PartialEq)]
struct Target {
    /// (model channel index, weight)
    terms: Vec<(usize, f32)>,
    constant: f32,
}

/// A checked retarget from a model's channels to ARKit's 52.
#[derive(Debug, Clone)]
pub struct RigMap {
    /// The output channel names, in output order (ARKit's).
    pub channels: Arc<[String]>,
    /// Output channels no line of the map names: always 0.
    pub unmapped: Vec<String>,
    /// One per output channel, in order.
    targets: Vec<Target>,
}

impl RigMap {
    /// Parses and checks a map from `source` channels to ARKit's 52; `origin` names the
    /// file in errors, which also give the line.
    pub fn parse(text: &str, origin: &str, source: &[String]) -> Result<Self, String> {
        let index: HashMap<&str, usize> = source
            .iter()
            .enumerate()
            .map(|(i, n)| (n.as_str(), i))
            .collect();
        let mut targets: Vec<Option<Target>> = vec![None; ARKIT_52.len()];
        for (n, raw) in text.lines().enumerate() {
            let at = |msg: String| format!("{origin}:{}: {msg}", n + 1);
            let line = raw.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let (name, expr) = line
                .split_once('=')
                .ok_or_else(|| at(format!("{line:?} is not `arkitName = expression`")))?;
            let name = name.trim();
            let slot = ARKIT_52
                .iter()
                .position(|a| *a == name)
                .ok_or_else(|| at(format!("{name:?} is not one of ARKit's 52 blendshapes")))?;
            if targets[slot].is_some() {
                return Err(at(format!("{name} is mapped a second time")));
            }
            let mut target = Target {
                terms: Vec::new(),
                constant: 0.0,
            };
            for term in expr.split('+') {
                let term = term.trim();
                if term.is_empty() {
                    return Err(at(format!("{name}: an empty term in {:?}", expr.trim())));
                }
                let unit = |v: &str, what: &str| -> Result<f32, String> {
                    let x: f32 = v.trim().parse().map_err(|_| {
                        at(format!("{name}: {what} {:?} is not a number", v.trim()))
                    })?;
                    if !(0.0..=1.0).contains(&x) {
                        return Err(at(format!("{name}: {what} {x} is outside [0, 1]")));
                    }
                    Ok(x)
                };
                let (weight, channel) = match term.split_once('*') {
                    Some((w, c)) => (unit(w, "weight")?, Some(c.trim())),
                    None if term.starts_with(|c: char| c.is_ascii_digit() || c == '.') => {
                        target.constant += unit(term, "constant")?;
                        (0.0, None)
                    }
                    None => (1.0, Some(term)),
                };
                if let Some(channel) = channel {
                    let i = *index.get(channel).ok_or_else(|| {
                        at(format!("{name}: {channel:?} is not a channel of the model"))
                    })?;
                    target.terms.push((i, weight));
                }
            }
            if target.constant > 1.0 {
                return Err(at(format!("{name}: the constants add up past 1")));
            }
            targets[slot] = Some(target);
        }
        let unmapped = ARKIT_52
            .iter()
            .zip(&targets)
            .filter(|(_, t)| t.is_none())
            .map(|(n, _)| (*n).to_owned())
            .collect();
        Ok(Self {
            channels: ARKIT_52.iter().map(|n| (*n).to_owned()).collect(),
            unmapped,
            targets: targets
                .into_iter()
                .map(|t| {
                    t.unwrap_or(Target {
                        terms: Vec::new(),
                        constant: 0.0,
                    })
                })
                .collect(),
        })
    }

    /// The output weights of one frame of model weights, into `out` (cleared first).
    pub fn apply(&self, model: &[f32], out: &mut Vec<f32>) {
        out.clear();
        out.extend(self.targets.iter().map(|t| {
            let sum = t.constant + t.terms.iter().map(|&(i, w)| w * model[i]).sum::<f32>();
            sum.clamp(0.0, 1.0)
        }));
    }
}

/// Most a strength multiplier may scale a channel by.
pub const MAX_MULTIPLIER: f32 = 10.0;
/// Largest offset, either way.
pub const MAX_OFFSET: f32 = 1.0;

/// Per-channel strength and offset as a client names them, before they are checked
/// against the session's output channels.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ControlRequest {
    /// Output channel name → factor (default 1).
    pub multipliers: Vec<(String, f32)>,
    /// Output channel name → added after the factor (default 0).
    pub offsets: Vec<(String, f32)>,
    /// Clamp each output weight to [0, 1] after multipliers and offsets; `None` keeps
    /// the default, on.
    pub clamp: Option<bool>,
}

/// A session's checked output controls: `w * multiplier + offset`, then clamped.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputControls {
    multipliers: Vec<f32>,
    offsets: Vec<f32>,
    clamp: bool,
    /// Whether any channel is changed at all: the common case skips the pass.
    identity: bool,
}

impl OutputControls {
    /// Multipliers and offsets by output channel, and whether weights are clamped.
    pub fn parts(&self) -> (&[f32], &[f32], bool) {
        (&self.multipliers, &self.offsets, self.clamp)
    }

    /// Controls of `channels` outputs from [`Self::parts`], checked as a request is.
    pub fn from_parts(
        channels: usize,
        multipliers: Vec<f32>,
        offsets: Vec<f32>,
        clamp: bool,
    ) -> Result<Self, String> {
        if multipliers.len() != channels || offsets.len() != channels {
            return Err(format!(
                "output controls for {} and {} channels; the rig has {channels}",
                multipliers.len(),
                offsets.len()
            ));
        }
        let in_range = multipliers
            .iter()
            .all(|m| (0.0..=MAX_MULTIPLIER).contains(m))
            && offsets
                .iter()
                .all(|o| (-MAX_OFFSET..=MAX_OFFSET).contains(o));
        if !in_range {
            return Err("output controls out of range".into());
        }
        let identity =
            clamp && multipliers.iter().all(|&m| m == 1.0) && offsets.iter().all(|&o| o == 0.0);
        Ok(Self {
            multipliers,
            offsets,
            clamp,
            identity,
        })
    }

    /// No change: multipliers 1, offsets 0, clamped.
    pub fn identity(channels: usize) -> Self {
        Self {
            multipliers: vec![1.0; channels],
            offsets: vec![0.0; channels],
            clamp: true,
            identity: true,
        }
    }

    /// Checks a request against the output channel names; `field` prefixes errors
    /// (`config.output`, `update.output`). Channels the request does not name keep
    /// factor 1 and offset 0.
    pub fn new(request: &ControlRequest, channels: &[String], field: &str) -> Result<Self, String> {
        let mut c = Self::identity(channels.len());
        let find = |name: &str, what: &str| {
            channels.iter().position(|n| n == name).ok_or_else(|| {
                format!(
                    "{field}.{what}: {:?} is not an output channel of this session (its rig has {}; see SessionStarted.channels)",
                    crate::error::truncate(name),
                    channels.len()
                )
            })
        };
        for (name, m) in &request.multipliers {
            let i = find(name, "multipliers")?;
            if !m.is_finite() || !(0.0..=MAX_MULTIPLIER).contains(m) {
                return Err(format!(
                    "{field}.multipliers[{name}] = {m} is outside 0 to {MAX_MULTIPLIER}"
                ));
            }
            c.multipliers[i] = *m;
        }
        for (name, o) in &request.offsets {
            let i = find(name, "offsets")?;
            if !o.is_finite() || !(-MAX_OFFSET..=MAX_OFFSET).contains(o) {
                return Err(format!(
                    "{field}.offsets[{name}] = {o} is outside -{MAX_OFFSET} to {MAX_OFFSET}"
                ));
            }
            c.offsets[i] = *o;
        }
        c.clamp = request.clamp.unwrap_or(true);
        c.identity = c.clamp
            && c.multipliers.iter().all(|&m| m == 1.0)
            && c.offsets.iter().all(|&o| o == 0.0);
        Ok(c)
    }

    /// Applies the controls in place.
    pub fn apply(&self, weights: &mut [f32]) {
        if self.identity {
            return;
        }
        for ((w, m), o) in weights.iter_mut().zip(&self.multipliers).zip(&self.offsets) {
            *w = *w * m + o;
            if self.clamp {
                *w = w.clamp(0.0, 1.0);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fw46() -> Vec<String> {
        let m: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../models/default/manifest.json"
            ))
            .unwrap(),
        )
        .unwrap();
        m["outputs"]["expression"]["channels"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap().to_owned())
            .collect()
    }

    #[test]
    fn the_built_in_map_covers_arkit_but_for_the_channels_facewarehouse_lacks() {
        let map = RigMap::parse(BUILTIN_ARKIT_MAP, BUILTIN_ARKIT_MAP_NAME, &fw46()).unwrap();
        assert_eq!(map.channels.len(), 52);
        assert_eq!(
            map.unmapped,
            [
                "cheekPuff",
                "cheekSquintLeft",
                "cheekSquintRight",
                "noseSneerLeft",
                "noseSneerRight",
                "tongueOut"
            ]
        );
        let source = fw46();
        let mut model = vec![0.0; source.len()];
        model[source.iter().position(|n| n == "JawOpen").unwrap()] = 0.7;
        model[source.iter().position(|n| n == "MouthSmile_L").unwrap()] = 0.4;
        let mut out = Vec::new();
        map.apply(&model, &mut out);
        let at = |n: &str| out[ARKIT_52.iter().position(|a| *a == n).unwrap()];
        assert_eq!(at("jawOpen"), 0.7);
        assert_eq!(at("mouthSmileLeft"), 0.4);
        assert_eq!(at("mouthSmileRight"), 0.0);
        assert_eq!(out.iter().filter(|&&w| w != 0.0).count(), 2);
    }

    #[test]
    fn sums_weights_and_constants_and_clamps() {
        let src: Vec<String> = ["A", "B"].iter().map(|s| s.to_string()).collect();
        let map = RigMap::parse(
            "jawOpen = 0.5 * A + 0.5*B # both\nmouthClose = A + B\ncheekPuff = 0.25\n\ntongueOut = 0.5 * A + 0.1",
            "t.map",
            &src,
        )
        .unwrap();
        let mut out = Vec::new();
        map.apply(&[0.8, 0.4], &mut out);
        let at = |n: &str| out[ARKIT_52.iter().position(|a| *a == n).unwrap()];
        assert!((at("jawOpen") - 0.6).abs() < 1e-6);
        assert_eq!(at("mouthClose"), 1.0, "a sum past 1 is clamped");
        assert_eq!(at("cheekPuff"), 0.25);
        assert!((at("tongueOut") - 0.5).abs() < 1e-6);
        assert_eq!(map.unmapped.len(), 48);
    }

    #[test]
    fn a_bad_map_is_refused_with_its_line() {
        let src: Vec<String> = ["A"].iter().map(|s| s.to_string()).collect();
        for (text, want) in [
            (
                "jawOpen = A\njawOpne = A",
                "t.map:2: \"jawOpne\" is not one of ARKit's 52",
            ),
            (
                "# c\n\njawOpen = Z",
                "t.map:3: jawOpen: \"Z\" is not a channel of the model",
            ),
            (
                "jawOpen = 1.5 * A",
                "t.map:1: jawOpen: weight 1.5 is outside [0, 1]",
            ),
            (
                "jawOpen = -0.5 * A",
                "t.map:1: jawOpen: weight -0.5 is outside [0, 1]",
            ),
            (
                "jawOpen = A\njawOpen = A",
                "t.map:2: jawOpen is mapped a second time",
            ),
            (
                "jawOpen A",
                "t.map:1: \"jawOpen A\" is not `arkitName = expression`",
            ),
            ("jawOpen = A +", "t.map:1: jawOpen: an empty term"),
            (
                "jawOpen = x * A",
                "t.map:1: jawOpen: weight \"x\" is not a number",
            ),
            (
                "jawOpen = 0.7 + 0.6",
                "t.map:1: jawOpen: the constants add up past 1",
            ),
        ] {
            let err = RigMap::parse(text, "t.map", &src).unwrap_err();
            assert!(err.starts_with(want), "{text:?}: {err}");
        }
    }

    #[test]
    fn controls_scale_offset_and_clamp_named_channels() {
        let names: Vec<String> = ["a", "b", "c"].iter().map(|s| s.to_string()).collect();
        let request = ControlRequest {
            multipliers: vec![("a".into(), 2.0)],
            offsets: vec![("b".into(), -0.25)],
            clamp: None,
        };
        let c = OutputControls::new(&request, &names, "config.output").unwrap();
        let mut w = [0.6, 0.1, 0.5];
        c.apply(&mut w);
        assert_eq!(w, [1.0, 0.0, 0.5]);
        let unclamped = OutputControls::new(
            &ControlRequest {
                clamp: Some(false),
                ..request
            },
            &names,
            "config.output",
        )
        .unwrap();
        let mut w = [0.6, 0.1, 0.5];
        unclamped.apply(&mut w);
        assert!((w[0] - 1.2).abs() < 1e-6 && (w[1] + 0.15).abs() < 1e-6 && w[2] == 0.5);
        let mut w = [0.6, 0.1, 0.5];
        OutputControls::identity(3).apply(&mut w);
        assert_eq!(w, [0.6, 0.1, 0.5]);
    }

    #[test]
    fn bad_controls_are_refused_by_name() {
        let names: Vec<String> = ["a"].iter().map(|s| s.to_string()).collect();
        let bad = |multipliers: Vec<(String, f32)>, offsets: Vec<(String, f32)>| {
            OutputControls::new(
                &ControlRequest {
                    multipliers,
                    offsets,
                    clamp: None,
                },
                &names,
                "update.output",
            )
            .unwrap_err()
        };
        assert!(bad(vec![("z".into(), 1.0)], vec![])
            .starts_with("update.output.multipliers: \"z\" is not an output channel"));
        assert!(bad(vec![], vec![("z".into(), 0.0)]).starts_with("update.output.offsets: \"z\""));
        assert!(bad(vec![("a".into(), f32::NAN)], vec![]).contains("outside 0 to 10"));
        assert!(bad(vec![("a".into(), -1.0)], vec![]).contains("outside 0 to 10"));
        assert!(bad(vec![], vec![("a".into(), f32::INFINITY)]).contains("outside -1 to 1"));
        let long = "x".repeat(10_000);
        assert!(
            bad(vec![(long, 1.0)], vec![]).len() < 300,
            "a long name is cut"
        );
    }
}
