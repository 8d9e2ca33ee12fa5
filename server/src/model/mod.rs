//! Models: manifest checking, folder loading, and the small synchronous [`Backend`] trait
//! the engine's worker threads run. No tokio here: a backend is plain blocking code
//! owned by one thread.
//!
//! A model is served one of two ways, fixed when it loads ([`Layout`]):
//! - **split** (`column.onnx` + `frame.onnx`): Conv1-5 run once per new column, and the
//!   frame graph runs on a window of cached column features: about 2.2x less work;
//! - **window** (`window.onnx` only): the whole network runs on each 32-column window of
//!   spectrogram, for models that cannot be split.
//!
//! Either way the engine keeps, per session, a ring of the last 32 columns (features or
//! spectrogram) and calls [`Backend::frames`] on windows assembled from it.

pub mod conv_chain;
#[cfg(test)]
mod frame_graph_check;
pub mod frame_tail;
pub mod kernel;
pub mod manifest;
#[cfg(feature = "ort")]
pub mod onnxruntime;
pub mod tract;

use std::path::{Path, PathBuf};
use std::sync::Arc;

pub use manifest::{Architecture, Manifest};

use crate::dsp::{self, stft::StftPlan};
use crate::rig::{self, Rig, RigMap};

/// Channels of Conv5's output: the width of a cached column feature.
pub const FEATURE_CHANNELS: usize = 256;
/// Rotation parameters per frame (the quaternion's vector part).
pub const ROTATION_PARAMS: usize = 3;

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("model folder {folder}: {message}")]
    Invalid { folder: PathBuf, message: String },
    #[error("inference failed: {0}")]
    Inference(String),
}

impl ModelError {
    pub fn invalid(folder: &Path, message: impl Into<String>) -> Self {
        ModelError::Invalid {
            folder: folder.to_owned(),
            message: message.into(),
        }
    }
}

/// How a model's frames are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// column.onnx for new columns, frame.onnx on cached features.
    Split,
    /// window.onnx on the spectrogram window.
    Window,
}

impl Layout {
    /// Floats per cached column in a session's ring.
    pub fn column_width(self) -> usize {
        match self {
            Layout::Split => FEATURE_CHANNELS,
            Layout::Window => dsp::BINS,
        }
    }
}

/// The blocking inference interface, one instance per worker thread.
pub trait Backend {
    /// Conv1-5 on `count` spectrogram columns: `input` holds them one after another
    /// (`count x 128`), `out` receives their features the same way (`count x 256`).
    fn columns(&mut self, input: &[f32], count: usize, out: &mut [f32]) -> Result<(), ModelError>;

    /// One step for `batch` sessions. `windows` is `batch x 32 x width`: each window's
    /// columns oldest first, `width` floats each (256 features for a split model, 128
    /// bins for a window model), as the sessions' rings hold them; `state` is `batch x S` and is replaced by the
    /// new state; `rotation` gets `batch x 3`, `expression` gets `batch x E`.
    fn frames(
        &mut self,
        windows: &[f32],
        state: &mut [f32],
        batch: usize,
        rotation: &mut [f32],
        expression: &mut [f32],
    ) -> Result<(), ModelError>;
}

/// The frame graph's window input for `batch` sessions: `[B,256,1,32]` of cached
/// features (split), or `[B,1,128,32]` of spectrogram (window), by column `width`.
fn window_shape(width: usize, batch: usize) -> [usize; 4] {
    if width == dsp::BINS {
        [batch, 1, dsp::BINS, dsp::WINDOW_COLUMNS]
    } else {
        [batch, FEATURE_CHANNELS, 1, dsp::WINDOW_COLUMNS]
    }
}

/// Windows (`32 x width` each, as [`Backend::frames`] takes them) in the graphs'
/// `[B, width, 1, 32]` / `[B, 1, width, 32]` order, appended to `staging`.
fn stage_windows(windows: &[f32], width: usize, staging: &mut Vec<f32>) {
    let w = width * dsp::WINDOW_COLUMNS;
    let start = staging.len();
    staging.resize(start + windows.len(), 0.0);
    for (window, dst) in windows
        .chunks_exact(w)
        .zip(staging[start..].chunks_exact_mut(w))
    {
        for (j, col) in window.chunks_exact(width).enumerate() {
            for (ch, v) in col.iter().enumerate() {
                dst[ch * dsp::WINDOW_COLUMNS + j] = *v;
            }
        }
    }
}

/// Lays columns (`BINS` floats each, one after another) side by side for the column
/// graph's `[1,1,128,K]` input: frequency-major, `k` wide, columns past the input zero.
fn stage_columns(input: &[f32], k: usize, staging: &mut Vec<f32>) {
    staging.clear();
    staging.resize(dsp::BINS * k, 0.0);
    for (c, col) in input.chunks_exact(dsp::BINS).enumerate() {
        for (f, v) in col.iter().enumerate() {
            staging[f * k + c] = *v;
        }
    }
}

/// The column graph's `[1,256,1,K]` output back to one feature column after another,
/// for as many columns as `out` holds.
fn unstage_features(feats: &[f32], k: usize, out: &mut [f32]) {
    for (c, dst) in out.chunks_exact_mut(FEATURE_CHANNELS).enumerate() {
        for (ch, d) in dst.iter_mut().enumerate() {
            *d = feats[ch * k + c];
        }
    }
}

/// Makes one [`Backend`] per worker thread; shared by all of them.
pub trait Runtime: Send + Sync {
    fn backend(&self) -> Result<Box<dyn Backend>, ModelError>;

    /// Who runs the convolutions, for the start-up log: the library, or facestream's
    /// own kernel ([`conv_chain`]) on which instruction set, and which graphs.
    fn convolutions(&self) -> String {
        "library".into()
    }
}

/// One loaded model: its manifest, the shared DSP plan, and its runtime.
pub struct Model {
    pub name: String,
    pub folder: PathBuf,
    pub manifest: Manifest,
    pub layout: Layout,
    pub channels: Arc<[String]>,
    /// The retarget to ARKit's 52 (the folder's `rigs/arkit52.map`, else the built-in map
    /// for FaceWarehouse-46 models); `None`: this model serves only its own channels.
    pub arkit52: Option<Arc<RigMap>>,
    pub state_size: usize,
    pub stft: Arc<StftPlan>,
    /// The ring entry of a silent column (Conv1-5 of zeros, or zeros for a window model):
    /// a new session's window is full of it, since audio before the session is silence.
    pub silent_column: Vec<f32>,
    pub runtime: Arc<dyn Runtime>,
    /// SHA-256 of the manifest, the graphs and the layout served: a resumed snapshot's
    /// state means something only to the same network run the same way.
    pub fingerprint: [u8; 32],
}

/// The model's [`Model::fingerprint`].
fn fingerprint(folder: &Path, manifest: &Manifest, layout: Layout) -> Result<[u8; 32], ModelError> {
    let mut hash = ring::digest::Context::new(&ring::digest::SHA256);
    let g = &manifest.graphs;
    let files = std::iter::once("manifest.json").chain(
        [&g.column, &g.frame, &g.window]
            .into_iter()
            .flatten()
            .map(|s| s.file.as_str()),
    );
    for file in files {
        let bytes = std::fs::read(folder.join(file))
            .map_err(|e| ModelError::invalid(folder, format!("cannot read {file}: {e}")))?;
        hash.update(&(bytes.len() as u64).to_le_bytes());
        hash.update(&bytes);
    }
    hash.update(&[matches!(layout, Layout::Split) as u8]);
    Ok(hash
        .finish()
        .as_ref()
        .try_into()
        .expect("SHA-256 is 32 bytes"))
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model")
            .field("name", &self.name)
            .field("layout", &self.layout)
            .finish()
    }
}

/// Which inference library runs the graphs.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum BackendChoice {
    /// tract, pure Rust, always built.
    #[default]
    Tract,
    /// onnxruntime, loaded from this `libonnxruntime.so` (cargo feature `ort`).
    Onnxruntime { dylib: PathBuf },
}

/// Load choices for a runtime: which library, and the fixed batch shapes tract prepares.
#[derive(Debug, Clone)]
pub struct PlanOptions {
    pub backend: BackendChoice,
    /// Column counts with a dedicated column-graph plan.
    pub column_buckets: Vec<usize>,
    /// Batch sizes with a dedicated frame-graph plan; the largest caps a batch.
    pub frame_buckets: Vec<usize>,
    /// Serve split models through window.onnx anyway (for comparisons).
    pub force_window: bool,
    /// tract backend: run the convolutions (the column graph, the frame graph's
    /// Pool5..Conv8) with facestream's own kernel when the graphs and the CPU allow it
    /// ([`conv_chain`]); off only for comparisons.
    pub own_convolutions: bool,
    /// tract backend, with `own_convolutions`: run what follows the frame graph's
    /// convolutions (dense layers, GRU, heads) on the kernel too when the graph allows it
    /// ([`frame_tail`]); off only for comparisons.
    pub own_frame_tail: bool,
    /// Which models' kernel layers run in bfloat16 ([`kernel::Conv::use_bf16`]): a choice
    /// per model, since what it costs in accuracy is measured per model.
    pub bf16: Bf16,
}

/// Which models run in bfloat16.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum Bf16 {
    /// None: every product in f32.
    #[default]
    Off,
    /// The models whose manifest records that bfloat16 was measured to hold
    /// (`reduced_precision.bf16`), where this process can run it (the kernel's AVX-512F
    /// path with AVX512-BF16); the others, and every model elsewhere, in f32.
    WhereMeasured,
    /// These models (by manifest name), whatever their manifest says.
    Models(Vec<String>),
}

impl Bf16 {
    /// Whether a model of this manifest runs in bfloat16 under these options.
    fn takes(&self, manifest: &Manifest, options: &PlanOptions) -> bool {
        match self {
            Bf16::Off => false,
            Bf16::Models(names) => names.contains(&manifest.name),
            Bf16::WhereMeasured => {
                manifest.bf16_measured()
                    && options.backend == BackendChoice::Tract
                    && options.own_convolutions
                    && kernel::isa() == kernel::Isa::Avx512
                    && kernel::bf16_available()
            }
        }
    }
}

impl Default for PlanOptions {
    fn default() -> Self {
        Self {
            backend: BackendChoice::Tract,
            column_buckets: vec![12, 24, 48, 96, 192, 384],
            frame_buckets: vec![1, 2, 4, 8, 16, 32, 64],
            force_window: false,
            own_convolutions: true,
            own_frame_tail: true,
            bf16: Bf16::Off,
        }
    }
}

impl Model {
    pub fn load(folder: &Path, options: &PlanOptions) -> Result<Self, ModelError> {
        let manifest = Manifest::read(folder)?;
        let layout = if manifest.is_split() && !options.force_window {
            Layout::Split
        } else {
            Layout::Window
        };
        if layout == Layout::Window && manifest.graphs.window.is_none() {
            return Err(ModelError::invalid(
                folder,
                "window serving was asked for but the manifest lists no window graph",
            ));
        }
        let bf16 = options.bf16.takes(&manifest, options);
        if bf16 && options.backend != BackendChoice::Tract {
            return Err(ModelError::invalid(
                folder,
                "bfloat16 runs on facestream's kernel, which the tract backend drives; \
                 onnxruntime runs this model in f32",
            ));
        }
        let runtime: Arc<dyn Runtime> = match &options.backend {
            BackendChoice::Tract => Arc::new(tract::TractRuntime::load(
                folder, &manifest, layout, options, bf16,
            )?),
            #[cfg(feature = "ort")]
            BackendChoice::Onnxruntime { dylib } => Arc::new(onnxruntime::OrtRuntime::load(
                folder, &manifest, layout, dylib,
            )?),
            #[cfg(not(feature = "ort"))]
            BackendChoice::Onnxruntime { .. } => {
                return Err(ModelError::invalid(
                    folder,
                    "this build has no onnxruntime backend; build with `--features ort`",
                ))
            }
        };
        let silent_column = match layout {
            Layout::Window => vec![0.0; dsp::BINS],
            Layout::Split => {
                let mut out = vec![0.0; FEATURE_CHANNELS];
                runtime.backend()?.columns(&[0.0; dsp::BINS], 1, &mut out)?;
                out
            }
        };
        let arkit52 = load_arkit_map(folder, &manifest)?;
        let fingerprint = fingerprint(folder, &manifest, layout)?;
        Ok(Self {
            fingerprint,
            name: manifest.name.clone(),
            folder: folder.to_owned(),
            layout,
            channels: manifest.outputs.expression.channels.clone().into(),
            arkit52,
            state_size: manifest.state_size,
            stft: StftPlan::new(manifest.scaling(), manifest.normalisation()),
            silent_column,
            runtime,
            manifest,
        })
    }

    /// Multiply-adds of a part of the network from the manifest's `multiply_adds`
    /// (`column_per_column`, `frame`, `window`), or 0 when the manifest does not say.
    pub fn manifest_macs(&self, part: &str) -> f64 {
        self.manifest
            .multiply_adds
            .as_ref()
            .and_then(|m| m.get(part))
            .and_then(|v| v.as_f64())
            .unwrap_or(0.0)
    }

    /// The manifest's look-ahead in milliseconds, as sessions report it.
    pub fn look_ahead_ms(&self) -> f64 {
        self.manifest.look_ahead_samples as f64 * 1000.0 / f64::from(dsp::SAMPLE_RATE)
    }

    pub fn expression_channels(&self) -> usize {
        self.channels.len()
    }

    /// The rigs this model serves: its own, and ARKit's 52 when it has a map.
    pub fn rigs(&self) -> Vec<Rig> {
        let mut rigs = vec![Rig::FaceWarehouse46];
        if self.arkit52.is_some() {
            rigs.push(Rig::Arkit52);
        }
        rigs
    }

    /// Output channel names of `rig`, and those of them no model channel feeds.
    pub fn rig_channels(&self, rig: Rig) -> Option<(Arc<[String]>, &[String])> {
        match rig {
            Rig::FaceWarehouse46 => Some((Arc::clone(&self.channels), &[])),
            Rig::Arkit52 => self
                .arkit52
                .as_ref()
                .map(|m| (Arc::clone(&m.channels), m.unmapped.as_slice())),
        }
    }
}

/// The folder's own ARKit map, else the built-in one when the model's rig is
/// FaceWarehouse 46, else none.
fn load_arkit_map(folder: &Path, manifest: &Manifest) -> Result<Option<Arc<RigMap>>, ModelError> {
    let channels = &manifest.outputs.expression.channels;
    let own = folder.join(rig::MODEL_ARKIT_MAP);
    let (text, origin) = if own.is_file() {
        let text = std::fs::read_to_string(&own).map_err(|e| {
            ModelError::invalid(folder, format!("cannot read {}: {e}", own.display()))
        })?;
        (text, own.display().to_string())
    } else if manifest.outputs.expression.rig == "facewarehouse46" {
        (
            rig::BUILTIN_ARKIT_MAP.to_owned(),
            rig::BUILTIN_ARKIT_MAP_NAME.to_owned(),
        )
    } else {
        return Ok(None);
    };
    RigMap::parse(&text, &origin, channels)
        .map(|m| Some(Arc::new(m)))
        .map_err(|e| ModelError::invalid(folder, e))
}

/// Every model folder under `path`: `path` itself if it holds a manifest, else each
/// direct subfolder that does, in name order.
pub fn discover(path: &Path) -> Result<Vec<PathBuf>, ModelError> {
    if path.join("manifest.json").is_file() {
        return Ok(vec![path.to_owned()]);
    }
    let entries = std::fs::read_dir(path)
        .map_err(|e| ModelError::invalid(path, format!("cannot list model folders: {e}")))?;
    let mut found: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("manifest.json").is_file())
        .collect();
    found.sort();
    if found.is_empty() {
        return Err(ModelError::invalid(
            path,
            "holds no manifest.json, nor any subfolder with one",
        ));
    }
    Ok(found)
}
