//! `manifest.json`: what the server must know about a model folder, checked before any
//! graph is loaded. Nothing is guessed: a field the server needs and the manifest lacks
//! is an error that names the field and the file.

use std::path::Path;

use serde::Deserialize;

use super::ModelError;
use crate::dsp;

/// The manifest format this server reads.
pub const FORMAT_VERSION: u32 = 1;

#[derive(Debug, Clone, Deserialize)]
pub struct Manifest {
    pub format_version: u32,
    pub name: String,
    pub architecture: Architecture,
    pub features: FeatureSpec,
    pub state_size: usize,
    /// How far past a frame's usual window end (in 44.1 kHz samples, whole hops, at most
    /// [`dsp::MAX_LOOK_AHEAD_SAMPLES`]) the model's window reaches: a frame waits for that
    /// much more audio. 0, the default model's, is the zero look-ahead of the paper.
    #[serde(default)]
    pub look_ahead_samples: u64,
    pub outputs: Outputs,
    pub graphs: Graphs,
    /// Training data, seed, time: shown by `/v1/models`, never interpreted.
    #[serde(default)]
    pub training: Option<serde_json::Value>,
    /// Multiply-adds per part, for benchmarks.
    #[serde(default)]
    pub multiply_adds: Option<serde_json::Value>,
    /// Evaluation figures: shown by `/v1/models`, never interpreted.
    #[serde(default)]
    pub evaluation: Option<serde_json::Value>,
    /// Reduced precisions measured to hold for this model (MODELS.md, "Reduced
    /// precision"): a `bf16` entry lets `--bf16 auto` run it in bfloat16; its figures are
    /// never interpreted.
    #[serde(default)]
    pub reduced_precision: Option<ReducedPrecision>,
}

/// `reduced_precision`: what each measured precision kept, as the training code wrote it.
#[derive(Debug, Clone, Deserialize)]
pub struct ReducedPrecision {
    #[serde(default)]
    pub bf16: Option<serde_json::Value>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Architecture {
    Static,
    Gru,
    Lstm,
}

impl Architecture {
    pub fn name(self) -> &'static str {
        match self {
            Architecture::Static => "static",
            Architecture::Gru => "gru",
            Architecture::Lstm => "lstm",
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
pub struct FeatureSpec {
    pub sample_rate: u32,
    pub fft_size: usize,
    pub hop: usize,
    pub bins: usize,
    pub window_columns: usize,
    pub window: String,
    pub power_floor: f32,
    pub db_min: f32,
    pub db_max: f32,
    /// Per-session normalisation of the log spectrum (MODELS.md, "Normalisation"); absent
    /// in models trained without it.
    #[serde(default)]
    pub normalisation: Option<NormalisationSpec>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct NormalisationSpec {
    pub prior_db: Vec<f32>,
    pub gate_db: f32,
    pub prior_columns: f64,
    pub max_columns: f64,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Outputs {
    pub rotation: RotationSpec,
    pub expression: ExpressionSpec,
}

#[derive(Debug, Clone, Deserialize)]
pub struct RotationSpec {
    pub parameters: Vec<String>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct ExpressionSpec {
    pub rig: String,
    pub channels: Vec<String>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Graphs {
    pub column: Option<GraphSpec>,
    pub frame: Option<GraphSpec>,
    pub window: Option<GraphSpec>,
}

/// One ONNX graph and the names of its inputs and outputs, in the order the server feeds
/// and reads them.
#[derive(Debug, Clone, Deserialize)]
pub struct GraphSpec {
    pub file: String,
    pub inputs: Vec<String>,
    pub outputs: Vec<String>,
}

impl Manifest {
    /// Whether bfloat16 was measured to hold for this model.
    pub fn bf16_measured(&self) -> bool {
        self.reduced_precision
            .as_ref()
            .is_some_and(|r| r.bf16.as_ref().is_some_and(|v| v.is_object()))
    }

    pub fn read(folder: &Path) -> Result<Self, ModelError> {
        let path = folder.join("manifest.json");
        let text = std::fs::read_to_string(&path).map_err(|e| {
            ModelError::invalid(folder, format!("cannot read {}: {e}", path.display()))
        })?;
        let manifest: Manifest = serde_json::from_str(&text)
            .map_err(|e| ModelError::invalid(folder, format!("{}: {e}", path.display())))?;
        manifest.validate(folder)?;
        Ok(manifest)
    }

    fn validate(&self, folder: &Path) -> Result<(), ModelError> {
        let bad = |msg: String| Err(ModelError::invalid(folder, msg));
        if self.format_version != FORMAT_VERSION {
            return bad(format!(
                "manifest format_version {} is not supported (this server reads {FORMAT_VERSION})",
                self.format_version
            ));
        }
        let f = &self.features;
        let expect = [
            (
                "sample_rate",
                f.sample_rate as usize,
                dsp::SAMPLE_RATE as usize,
            ),
            ("fft_size", f.fft_size, dsp::FFT_SIZE),
            ("hop", f.hop, dsp::HOP),
            ("bins", f.bins, dsp::BINS),
            ("window_columns", f.window_columns, dsp::WINDOW_COLUMNS),
        ];
        for (name, got, want) in expect {
            if got != want {
                return bad(format!(
                    "features.{name} is {got}; this server computes {want}"
                ));
            }
        }
        if f.window != "hann_periodic" {
            return bad(format!(
                "features.window is {:?}; this server computes \"hann_periodic\"",
                f.window
            ));
        }
        // Written so that NaN fails too.
        let above = |a: f32, b: f32| a.partial_cmp(&b) == Some(std::cmp::Ordering::Greater);
        if !above(f.db_max, f.db_min) || !above(f.power_floor, 0.0) {
            return bad("features need db_max > db_min and power_floor > 0".into());
        }
        if let Some(n) = &f.normalisation {
            if n.prior_db.len() != dsp::BINS
                || !n.prior_db.iter().all(|v| v.is_finite())
                || !n.gate_db.is_finite()
            {
                return bad(format!(
                    "features.normalisation needs {} finite prior_db values and a finite gate_db",
                    dsp::BINS
                ));
            }
            if !(n.prior_columns >= 1.0
                && n.max_columns.is_finite()
                && n.prior_columns <= n.max_columns)
            {
                return bad(
                    "features.normalisation needs 1 <= prior_columns <= max_columns".into(),
                );
            }
        }
        if !self.look_ahead_samples.is_multiple_of(dsp::HOP as u64)
            || self.look_ahead_samples > dsp::MAX_LOOK_AHEAD_SAMPLES
        {
            return bad(format!(
                "look_ahead_samples is {}; it must be a multiple of the hop ({}) from 0 to {} (100 ms)",
                self.look_ahead_samples,
                dsp::HOP,
                dsp::MAX_LOOK_AHEAD_SAMPLES
            ));
        }
        let want_state = match self.architecture {
            Architecture::Static => 0,
            Architecture::Gru => 256,
            Architecture::Lstm => 512,
        };
        if self.state_size != want_state {
            return bad(format!(
                "state_size is {} but a {} model carries {want_state}",
                self.state_size,
                self.architecture.name()
            ));
        }
        if self.outputs.rotation.parameters.len() != 3 {
            return bad(format!(
                "outputs.rotation has {} parameters; expected 3",
                self.outputs.rotation.parameters.len()
            ));
        }
        if self.outputs.expression.channels.is_empty() {
            return bad("outputs.expression.channels is empty".into());
        }
        let split = self.graphs.column.is_some() && self.graphs.frame.is_some();
        if !split && self.graphs.window.is_none() {
            return bad("graphs must hold column and frame, or window".into());
        }
        if self.graphs.column.is_some() != self.graphs.frame.is_some() {
            return bad("graphs.column and graphs.frame come as a pair".into());
        }
        let stateful = self.state_size > 0;
        for (name, graph, ins, outs) in [
            ("column", &self.graphs.column, 1, 1),
            (
                "frame",
                &self.graphs.frame,
                1 + stateful as usize,
                2 + stateful as usize,
            ),
            (
                "window",
                &self.graphs.window,
                1 + stateful as usize,
                2 + stateful as usize,
            ),
        ] {
            if let Some(g) = graph {
                if g.inputs.len() != ins || g.outputs.len() != outs {
                    return bad(format!(
                        "graphs.{name} lists {} inputs and {} outputs; a {} model's {name} graph has {ins} and {outs}",
                        g.inputs.len(),
                        g.outputs.len(),
                        self.architecture.name()
                    ));
                }
                if !folder.join(&g.file).is_file() {
                    return bad(format!(
                        "graphs.{name}.file {:?} does not exist in the folder",
                        g.file
                    ));
                }
            }
        }
        Ok(())
    }

    pub fn is_split(&self) -> bool {
        self.graphs.column.is_some() && self.graphs.frame.is_some()
    }

    pub fn scaling(&self) -> dsp::stft::Scaling {
        dsp::stft::Scaling {
            power_floor: self.features.power_floor,
            db_min: self.features.db_min,
            db_max: self.features.db_max,
        }
    }

    pub fn normalisation(&self) -> Option<dsp::stft::Normalisation> {
        self.features
            .normalisation
            .as_ref()
            .map(|n| dsp::stft::Normalisation {
                prior_db: n.prior_db.clone(),
                gate_db: n.gate_db,
                prior_columns: n.prior_columns,
                max_columns: n.max_columns,
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The shipped default model's folder with its manifest edited by `edit`.
    fn folder_with(name: &str, edit: impl FnOnce(&mut serde_json::Value)) -> std::path::PathBuf {
        let src = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../models/default"));
        let dst =
            std::env::temp_dir().join(format!("facestream-manifest-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dst).unwrap();
        for g in ["column.onnx", "frame.onnx", "window.onnx"] {
            std::fs::copy(src.join(g), dst.join(g)).unwrap();
        }
        let mut m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(src.join("manifest.json")).unwrap())
                .unwrap();
        edit(&mut m);
        std::fs::write(dst.join("manifest.json"), m.to_string()).unwrap();
        dst
    }

    #[test]
    fn a_normalisation_needs_a_finite_prior_for_every_bin_and_an_ordered_weight() {
        let norm = |prior: serde_json::Value, prior_columns: f64| {
            serde_json::json!({"prior_db": prior, "gate_db": -35.0,
                               "prior_columns": prior_columns, "max_columns": 100.0})
        };
        for (case, value, ok) in [
            ("good", norm(vec![-20.0; 128].into(), 10.0), true),
            ("short", norm(vec![-20.0; 3].into(), 10.0), false),
            ("unordered", norm(vec![-20.0; 128].into(), 200.0), false),
            ("zero", norm(vec![-20.0; 128].into(), 0.0), false),
        ] {
            let dir = folder_with(&format!("norm-{case}"), |m| {
                m["features"]["normalisation"] = value
            });
            let result = Manifest::read(&dir);
            std::fs::remove_dir_all(&dir).unwrap();
            match (result, ok) {
                (Ok(m), true) => assert_eq!(m.normalisation().unwrap().prior_db.len(), 128),
                (Err(e), false) => assert!(
                    e.to_string().contains("features.normalisation needs"),
                    "{case}: unclear refusal: {e}"
                ),
                (r, _) => panic!("{case}: expected ok={ok}, got {r:?}"),
            }
        }
    }

    #[test]
    fn look_ahead_is_whole_hops_of_at_most_100_ms() {
        for (samples, ok) in [
            (0u64, true),
            (128, true),
            (4352, true),
            (4480, false),
            (1000, false),
        ] {
            let dir = folder_with(&format!("la{samples}"), |m| {
                m["look_ahead_samples"] = samples.into()
            });
            let result = Manifest::read(&dir);
            std::fs::remove_dir_all(&dir).unwrap();
            match (result, ok) {
                (Ok(m), true) => assert_eq!(m.look_ahead_samples, samples),
                (Err(e), false) => assert!(
                    e.to_string().contains("look_ahead_samples is"),
                    "{samples}: unclear refusal: {e}"
                ),
                (r, _) => panic!("{samples}: expected ok={ok}, got {r:?}"),
            }
        }
    }
}
