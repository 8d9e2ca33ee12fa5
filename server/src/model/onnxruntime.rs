//! The onnxruntime backend (cargo feature `ort`, chosen with `--backend ort`): the same
//! graphs and the same [`Backend`] contract as tract, run by a `libonnxruntime.so` that
//! is loaded at start-up from `--ort-dylib` (the `onnxruntime` Python wheel ships one in
//! `onnxruntime/capi/`). Nothing is downloaded or linked at build time.
//!
//! Each worker thread owns its sessions, each with one intra-op thread: parallelism
//! comes from worker threads and cross-session batches, as with tract, so two workers
//! never fight over one core. onnxruntime takes any batch and column count, so there are
//! no per-bucket plans here.

use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::session::builder::GraphOptimizationLevel;
use ort::session::{Session, SessionInputValue};
use ort::value::TensorRef;

use super::{Backend, Layout, Manifest, ModelError, Runtime, FEATURE_CHANNELS, ROTATION_PARAMS};
use crate::dsp::{BINS, WINDOW_COLUMNS};

/// The library is process-wide once loaded; so is the environment sessions hang off.
static ENVIRONMENT: OnceLock<(PathBuf, ort::environment::Environment)> = OnceLock::new();

fn environment(dylib: &Path) -> Result<ort::environment::Environment, String> {
    if let Some((loaded, env)) = ENVIRONMENT.get() {
        if loaded != dylib {
            return Err(format!(
                "onnxruntime is already loaded from {}; one process uses one library",
                loaded.display()
            ));
        }
        return Ok(env.clone());
    }
    if !dylib.is_file() {
        return Err(format!(
            "--ort-dylib {} is not a file (pip install onnxruntime ships libonnxruntime.so.* in onnxruntime/capi/)",
            dylib.display()
        ));
    }
    let env = ort::init_from(dylib)
        .map_err(|e| format!("cannot load onnxruntime from {}: {e}", dylib.display()))?
        .with_name("facestream")
        .build()
        .map_err(|e| format!("onnxruntime environment: {e}"))?;
    Ok(ENVIRONMENT
        .get_or_init(|| (dylib.to_owned(), env))
        .1
        .clone())
}

/// One graph file and the names the manifest gives its inputs and outputs.
#[derive(Debug, Clone)]
struct Graph {
    path: PathBuf,
    inputs: Vec<String>,
    outputs: Vec<String>,
}

pub struct OrtRuntime {
    env: ort::environment::Environment,
    /// Present for split models only.
    column: Option<Graph>,
    /// frame.onnx for split models, window.onnx for window models.
    frame: Graph,
    width: usize,
    state_size: usize,
    expression: usize,
}

impl OrtRuntime {
    pub fn load(
        folder: &Path,
        manifest: &Manifest,
        layout: Layout,
        dylib: &Path,
    ) -> Result<Self, ModelError> {
        let env = environment(dylib).map_err(|m| ModelError::invalid(folder, m))?;
        let graph = |g: &super::manifest::GraphSpec| Graph {
            path: folder.join(&g.file),
            inputs: g.inputs.clone(),
            outputs: g.outputs.clone(),
        };
        let bug = bug!("the layout implies this graph");
        let (column, frame) = match layout {
            Layout::Split => (
                Some(graph(manifest.graphs.column.as_ref().expect(bug))),
                graph(manifest.graphs.frame.as_ref().expect(bug)),
            ),
            Layout::Window => (None, graph(manifest.graphs.window.as_ref().expect(bug))),
        };
        let runtime = Self {
            env,
            column,
            frame,
            width: layout.column_width(),
            state_size: manifest.state_size,
            expression: manifest.outputs.expression.channels.len(),
        };
        // Open the graphs once now, so a broken file fails the load, not the first frame.
        runtime
            .backend()
            .map_err(|e| ModelError::invalid(folder, e.to_string()))?;
        Ok(runtime)
    }

    fn session(&self, graph: &Graph) -> Result<Session, ModelError> {
        let fail = |e: String| {
            ModelError::Inference(format!("onnxruntime, {}: {e}", graph.path.display()))
        };
        let session = Session::builder(&self.env)
            .map_err(|e| fail(e.to_string()))?
            .with_optimization_level(GraphOptimizationLevel::Level3)
            .map_err(|e| fail(e.to_string()))?
            .with_intra_threads(1)
            .map_err(|e| fail(e.to_string()))?
            .with_inter_threads(1)
            .map_err(|e| fail(e.to_string()))?
            .with_intra_op_spinning(false)
            .map_err(|e| fail(e.to_string()))?
            .commit_from_file(&graph.path)
            .map_err(|e| fail(e.to_string()))?;
        let names: Vec<&str> = session.inputs().iter().map(|i| i.name()).collect();
        for want in &graph.inputs {
            if !names.contains(&want.as_str()) {
                return Err(fail(format!("no input named {want:?} (it has {names:?})")));
            }
        }
        Ok(session)
    }
}

impl Runtime for OrtRuntime {
    fn backend(&self) -> Result<Box<dyn Backend>, ModelError> {
        Ok(Box::new(OrtBackend {
            column: match &self.column {
                Some(g) => Some((self.session(g)?, g.clone())),
                None => None,
            },
            frame: (self.session(&self.frame)?, self.frame.clone()),
            width: self.width,
            state_size: self.state_size,
            expression: self.expression,
            staging: Vec::new(),
        }))
    }
}

pub struct OrtBackend {
    column: Option<(Session, Graph)>,
    frame: (Session, Graph),
    width: usize,
    state_size: usize,
    expression: usize,
    /// The column graph's `[1,1,128,K]` transposition or the frame graph's windows in
    /// its order (never both at once), reused from call to call.
    staging: Vec<f32>,
}

fn infer(e: ort::Error) -> ModelError {
    ModelError::Inference(format!("onnxruntime: {e}"))
}

impl Backend for OrtBackend {
    fn columns(&mut self, input: &[f32], count: usize, out: &mut [f32]) -> Result<(), ModelError> {
        assert_eq!(input.len(), count * BINS, bug!("column input size"));
        assert_eq!(
            out.len(),
            count * FEATURE_CHANNELS,
            bug!("column output size")
        );
        let (session, graph) = self
            .column
            .as_mut()
            .expect(bug!("columns() on a window model"));
        super::stage_columns(input, count, &mut self.staging);
        let spectrogram = TensorRef::from_array_view(([1usize, 1, BINS, count], &self.staging[..]))
            .map_err(infer)?;
        let outputs = session
            .run(vec![(
                Cow::from(graph.inputs[0].as_str()),
                SessionInputValue::from(spectrogram),
            )])
            .map_err(infer)?;
        let (_, feats) = outputs[graph.outputs[0].as_str()]
            .try_extract_tensor::<f32>()
            .map_err(infer)?;
        super::unstage_features(feats, count, out);
        Ok(())
    }

    fn frames(
        &mut self,
        windows: &[f32],
        state: &mut [f32],
        batch: usize,
        rotation: &mut [f32],
        expression: &mut [f32],
    ) -> Result<(), ModelError> {
        let (w, s, e) = (
            self.width * WINDOW_COLUMNS,
            self.state_size,
            self.expression,
        );
        assert_eq!(windows.len(), batch * w, bug!("window input size"));
        let (session, graph) = &mut self.frame;
        let shape = super::window_shape(self.width, batch);
        self.staging.clear();
        super::stage_windows(windows, self.width, &mut self.staging);
        let mut inputs: Vec<(Cow<str>, SessionInputValue)> = vec![(
            Cow::from(graph.inputs[0].as_str()),
            TensorRef::from_array_view((shape, &self.staging[..]))
                .map_err(infer)?
                .into(),
        )];
        if s > 0 {
            inputs.push((
                Cow::from(graph.inputs[1].as_str()),
                TensorRef::from_array_view(([batch, s], &state[..]))
                    .map_err(infer)?
                    .into(),
            ));
        }
        let outputs = session.run(inputs).map_err(infer)?;
        let get = |i: usize| -> Result<&[f32], ModelError> {
            Ok(outputs[graph.outputs[i].as_str()]
                .try_extract_tensor::<f32>()
                .map_err(infer)?
                .1)
        };
        rotation[..batch * ROTATION_PARAMS].copy_from_slice(&get(0)?[..batch * ROTATION_PARAMS]);
        expression[..batch * e].copy_from_slice(&get(1)?[..batch * e]);
        if s > 0 {
            state[..batch * s].copy_from_slice(&get(2)?[..batch * s]);
        }
        Ok(())
    }
}
