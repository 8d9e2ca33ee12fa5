//! Output rigs: the model's own channels (FaceWarehouse 46) or Apple ARKit's 52
//! blendshapes, reached through a retarget map that is data, not code.
//!
//! A map file says, line by line, how each ARKit channel is made from the model's:
//!
//! ```text
//! # comments and blank lines are ignored
//! jawOpen = JawOpen                          one to one
//! mouthPucker = 1.5 * LipsPucker             a gain
//! browInnerUp = 0.5 * BrowsU_C + 0.5 * BrowsU_L   a weighted sum
//! cheekPuff = 0.1                            a constant
//! mouthClose = min(LipsTogether, jawOpen)    at most what an earlier line made
//! mouthRollLower = LipsLowerClose * (1 - JawOpen)   a product
//! ```
//!
//! The formula after `=`:
//!
//! ```text
//! formula := product (('+' | '-') product)*
//! product := factor ('*' factor)*
//! factor  := number | name | '(' formula ')' | ('min' | 'max') '(' formula (',' formula)* ')'
//! name    := a channel of the model, or an ARKit channel an earlier line made
//! ```
//!
//! Numbers are written without a sign and lie in [0, [`MAX_NUMBER`]]. Lines are computed
//! in the file's order, each clamped to [0, 1] before a later line reads it; so ARKit's
//! correctives (`mouthClose` at most `jawOpen`) are written as what they are. An ARKit
//! channel no line names is 0 and listed as unmapped. The map is checked when the server
//! starts: an unknown name on either side, a name that is both, a channel used before
//! its line or named twice, a number out of range or a line that does not parse stops
//! the server with the file and line. The map shipped in the binary
//! (`server/rigs/arkit52.map`) serves any FaceWarehouse-46 model; a model folder's own
//! `rigs/arkit52.map` replaces it for that model.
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

/// Largest number a map may write: a gain past it would saturate the channel on a
/// quarter of its input's range, which is a typo more often than a wish.
pub const MAX_NUMBER: f32 = 4.0;

/// One output channel's formula, as parsed.
#[derive(Debug, Clone, PartialEq)]
enum Expr {
    Number(f32),
    /// A model channel, by index.
    Model(usize),
    /// An ARKit channel an earlier line made, by its slot in [`ARKIT_52`].
    Output(usize),
    Add(Box<Expr>, Box<Expr>),
    Sub(Box<Expr>, Box<Expr>),
    Mul(Box<Expr>, Box<Expr>),
    Min(Vec<Expr>),
    Max(Vec<Expr>),
}

impl Expr {
    fn eval(&self, model: &[f32], out: &[f32]) -> f32 {
        match self {
            Expr::Number(x) => *x,
            Expr::Model(i) => model[*i],
            Expr::Output(i) => out[*i],
            Expr::Add(a, b) => a.eval(model, out) + b.eval(model, out),
            Expr::Sub(a, b) => a.eval(model, out) - b.eval(model, out),
            Expr::Mul(a, b) => a.eval(model, out) * b.eval(model, out),
            Expr::Min(v) => v
                .iter()
                .map(|e| e.eval(model, out))
                .fold(f32::INFINITY, f32::min),
            Expr::Max(v) => v
                .iter()
                .map(|e| e.eval(model, out))
                .fold(f32::NEG_INFINITY, f32::max),
        }
    }
}

/// A recursive-descent reader of one line's right-hand side (grammar in the module docs).
struct Reader<'a> {
    text: &'a str,
    at: usize,
    /// Model channel name -> index.
    model: &'a HashMap<&'a str, usize>,
    /// ARKit slots earlier lines have made.
    made: &'a [bool],
}

impl Reader<'_> {
    fn skip_space(&mut self) {
        while self.text[self.at..].starts_with(' ') || self.text[self.at..].starts_with('\t') {
            self.at += 1;
        }
    }

    fn peek(&mut self) -> Option<char> {
        self.skip_space();
        self.text[self.at..].chars().next()
    }

    fn eat(&mut self, c: char) -> bool {
        if self.peek() == Some(c) {
            self.at += c.len_utf8();
            true
        } else {
            false
        }
    }

    fn sum(&mut self) -> Result<Expr, String> {
        let mut e = self.product()?;
        loop {
            if self.eat('+') {
                e = Expr::Add(Box::new(e), Box::new(self.product()?));
            } else if self.eat('-') {
                e = Expr::Sub(Box::new(e), Box::new(self.product()?));
            } else {
                return Ok(e);
            }
        }
    }

    fn product(&mut self) -> Result<Expr, String> {
        let mut e = self.factor()?;
        while self.eat('*') {
            e = Expr::Mul(Box::new(e), Box::new(self.factor()?));
        }
        Ok(e)
    }

    fn factor(&mut self) -> Result<Expr, String> {
        match self.peek() {
            None => Err("the formula ends where a term should be".into()),
            Some('(') => {
                self.at += 1;
                let e = self.sum()?;
                if !self.eat(')') {
                    return Err("a '(' is not closed".into());
                }
                Ok(e)
            }
            Some(c) if c.is_ascii_digit() || c == '.' => {
                let len = self.text[self.at..]
                    .find(|c: char| !(c.is_ascii_digit() || c == '.'))
                    .unwrap_or(self.text.len() - self.at);
                let word = &self.text[self.at..self.at + len];
                self.at += len;
                let x: f32 = word
                    .parse()
                    .map_err(|_| format!("{word:?} is not a number"))?;
                if x > MAX_NUMBER {
                    return Err(format!("the number {x} is past {MAX_NUMBER}"));
                }
                Ok(Expr::Number(x))
            }
            Some(c) if c.is_ascii_alphabetic() || c == '_' => {
                let len = self.text[self.at..]
                    .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
                    .unwrap_or(self.text.len() - self.at);
                let word = &self.text[self.at..self.at + len];
                self.at += len;
                if (word == "min" || word == "max") && self.eat('(') {
                    let mut args = vec![self.sum()?];
                    while self.eat(',') {
                        args.push(self.sum()?);
                    }
                    if !self.eat(')') {
                        return Err(format!("{word}( is not closed"));
                    }
                    return Ok(if word == "min" {
                        Expr::Min(args)
                    } else {
                        Expr::Max(args)
                    });
                }
                let model = self.model.get(word).copied();
                let output = ARKIT_52.iter().position(|a| *a == word);
                match (model, output) {
                    (Some(_), Some(_)) => Err(format!(
                        "{word:?} is both a channel of the model and an ARKit channel"
                    )),
                    (Some(i), None) => Ok(Expr::Model(i)),
                    (None, Some(i)) if self.made[i] => Ok(Expr::Output(i)),
                    (None, Some(_)) => Err(format!("{word} is used before the line that makes it")),
                    (None, None) => Err(format!("{word:?} is not a channel of the model")),
                }
            }
            Some(c) => Err(format!("{c:?} cannot start a term")),
        }
    }
}

/// A checked retarget from a model's channels to ARKit's 52.
#[derive(Debug, Clone)]
pub struct RigMap {
    /// The output channel names, in output order (ARKit's).
    pub channels: Arc<[String]>,
    /// Output channels no line of the map names: always 0.
    pub unmapped: Vec<String>,
    /// (output slot, formula) in the file's order, so a line may use what an earlier
    /// line made.
    formulas: Vec<(usize, Expr)>,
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
        let mut made = vec![false; ARKIT_52.len()];
        let mut formulas = Vec::new();
        for (n, raw) in text.lines().enumerate() {
            let at = |msg: String| format!("{origin}:{}: {msg}", n + 1);
            let line = raw.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let (name, expr) = line
                .split_once('=')
                .ok_or_else(|| at(format!("{line:?} is not `arkitName = formula`")))?;
            let name = name.trim();
            let slot = ARKIT_52
                .iter()
                .position(|a| *a == name)
                .ok_or_else(|| at(format!("{name:?} is not one of ARKit's 52 blendshapes")))?;
            if made[slot] {
                return Err(at(format!("{name} is mapped a second time")));
            }
            let mut reader = Reader {
                text: expr,
                at: 0,
                model: &index,
                made: &made,
            };
            let formula = reader.sum().map_err(|e| at(format!("{name}: {e}")))?;
            if let Some(c) = reader.peek() {
                return Err(at(format!(
                    "{name}: {c:?} where the formula should end, in {:?}",
                    expr.trim()
                )));
            }
            made[slot] = true;
            formulas.push((slot, formula));
        }
        let unmapped = ARKIT_52
            .iter()
            .zip(&made)
            .filter(|(_, m)| !**m)
            .map(|(n, _)| (*n).to_owned())
            .collect();
        Ok(Self {
            channels: ARKIT_52.iter().map(|n| (*n).to_owned()).collect(),
            unmapped,
            formulas,
        })
    }

    /// The output weights of one frame of model weights, into `out` (zeros first: an
    /// unmapped channel stays 0). Each formula's value is clamped to [0, 1] before a
    /// later line reads it.
    pub fn apply(&self, model: &[f32], out: &mut Vec<f32>) {
        out.clear();
        out.resize(ARKIT_52.len(), 0.0);
        for (slot, formula) in &self.formulas {
            let v = formula.eval(model, out);
            out[*slot] = if v.is_nan() { 0.0 } else { v.clamp(0.0, 1.0) };
        }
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
    fn the_built_in_map_keeps_arkits_mouth_correctives() {
        let source = fw46();
        let map = RigMap::parse(BUILTIN_ARKIT_MAP, BUILTIN_ARKIT_MAP_NAME, &source).unwrap();
        let ch = |n: &str| source.iter().position(|c| c == n).unwrap();
        let at = |out: &[f32], n: &str| out[ARKIT_52.iter().position(|a| *a == n).unwrap()];
        let mut out = Vec::new();
        // A closure posed from the neutral face: the jaw shuts, the lips close over what is left.
        let mut model = vec![0.0; source.len()];
        model[ch("LipsTogether")] = 1.0;
        model[ch("JawOpen")] = 0.2;
        model[ch("MouthPress_L")] = 0.35;
        map.apply(&model, &mut out);
        assert!(at(&out, "jawOpen") < 0.1, "{}", at(&out, "jawOpen"));
        assert_eq!(at(&out, "mouthClose"), at(&out, "jawOpen"));
        assert_eq!(at(&out, "mouthPressLeft"), 0.35);
        // An open vowel: lips apart, no closure and no press over the open jaw.
        let mut model = vec![0.0; source.len()];
        model[ch("JawOpen")] = 0.7;
        model[ch("LipsTogether")] = 0.03;
        model[ch("MouthPress_L")] = 0.2;
        model[ch("LipsLowerClose")] = 0.2;
        map.apply(&model, &mut out);
        assert!(at(&out, "jawOpen") > 0.65);
        assert!(at(&out, "mouthClose") < 0.03);
        assert!(at(&out, "mouthPressLeft") <= 0.03);
        assert!(at(&out, "mouthRollLower") < 0.07);
        // Whatever the model says, mouthClose never exceeds jawOpen.
        let mut x = 0x2545_f491_u32;
        for _ in 0..2000 {
            for w in model.iter_mut() {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                *w = (x % 1001) as f32 / 1000.0;
            }
            map.apply(&model, &mut out);
            assert!(at(&out, "mouthClose") <= at(&out, "jawOpen"));
            assert!(out.iter().all(|w| (0.0..=1.0).contains(w)));
        }
    }

    #[test]
    fn sums_products_minima_and_earlier_lines_are_computed_and_clamped() {
        let src: Vec<String> = ["A", "B"].iter().map(|s| s.to_string()).collect();
        let map = RigMap::parse(
            "jawOpen = 0.5 * A + 0.5*B # both\nmouthClose = A + B\ncheekPuff = 0.25\n\n\
             tongueOut = 0.5 * A + 0.1\nmouthFunnel = min(A, jawOpen) - 0.1\n\
             mouthPucker = A * (1 - B)\nmouthRollLower = max(B - A, 0.05, 0.5 * B)\n\
             mouthLeft = B - A\nmouthRight = 4 * B",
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
        assert!(
            (at("mouthFunnel") - 0.5).abs() < 1e-6,
            "min(0.8, jawOpen 0.6) - 0.1"
        );
        assert!((at("mouthPucker") - 0.48).abs() < 1e-6, "0.8 * (1 - 0.4)");
        assert!(
            (at("mouthRollLower") - 0.2).abs() < 1e-6,
            "max(-0.4, 0.05, 0.2)"
        );
        assert_eq!(at("mouthLeft"), 0.0, "below 0 is clamped");
        assert_eq!(at("mouthRight"), 1.0);
        assert_eq!(map.unmapped.len(), 43);
        // A later line reads an earlier one after its clamp.
        let map = RigMap::parse("jawOpen = A + B\nmouthClose = jawOpen", "t.map", &src).unwrap();
        let mut later = Vec::new();
        map.apply(&[0.8, 0.4], &mut later);
        assert_eq!(
            later[ARKIT_52.iter().position(|a| *a == "mouthClose").unwrap()],
            1.0
        );
    }

    #[test]
    fn a_bad_map_is_refused_with_its_line() {
        let src: Vec<String> = ["A", "jawLeft"].iter().map(|s| s.to_string()).collect();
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
                "jawOpen = 4.5 * A",
                "t.map:1: jawOpen: the number 4.5 is past 4",
            ),
            (
                "jawOpen = -0.5 * A",
                "t.map:1: jawOpen: '-' cannot start a term",
            ),
            (
                "jawOpen = A\njawOpen = A",
                "t.map:2: jawOpen is mapped a second time",
            ),
            (
                "jawOpen A",
                "t.map:1: \"jawOpen A\" is not `arkitName = formula`",
            ),
            (
                "jawOpen = A +",
                "t.map:1: jawOpen: the formula ends where a term should be",
            ),
            (
                "jawOpen = x * A",
                "t.map:1: jawOpen: \"x\" is not a channel of the model",
            ),
            (
                "jawOpen = 1..2",
                "t.map:1: jawOpen: \"1..2\" is not a number",
            ),
            (
                "jawOpen = A A",
                "t.map:1: jawOpen: 'A' where the formula should end",
            ),
            (
                "jawOpen = min(A, 0.5",
                "t.map:1: jawOpen: min( is not closed",
            ),
            (
                "jawOpen = (A",
                "t.map:1: jawOpen: a '(' is not closed",
            ),
            (
                "mouthClose = min(A, jawOpen)\njawOpen = A",
                "t.map:1: mouthClose: jawOpen is used before the line that makes it",
            ),
            (
                "mouthClose = jawLeft",
                "t.map:1: mouthClose: \"jawLeft\" is both a channel of the model and an ARKit channel",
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
