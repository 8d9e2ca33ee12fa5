//! The tract backend: fixed-shape plans per batch-size bucket (tract optimises fixed
//! shapes much better than symbolic ones on graphs this small), built once at load and shared
//! by every worker; each worker owns its own tract states.
//!
//! A batch that does not fill its bucket is padded with zeros; the padding's outputs are
//! discarded. Which buckets a batch is cut into is decided by what each plan was measured
//! to cost when it was built ([`Chunks`]): a larger plan is not always cheaper per row than
//! several smaller ones (it depends on the CPU: BENCHMARKS.md), and batching must never
//! make a frame dearer than running it alone. Column work is laid out as all sessions'
//! new columns side by side on the time axis, `[1, 1, 128, K]`: Conv1-5 never mix
//! columns, so one convolution over K columns equals K separate ones, and it is one large
//! product instead of K small ones.
//! Unless `--kernel off`, the convolutions do not reach tract at all: facestream's own
//! kernel (AVX-512F, AVX2+FMA or portable, the best the CPU has) runs the column graph and the frame graph's Pool5..Conv8 (`conv_chain`), and the
//! rest of the frame graph (dense layers, GRU, heads: `frame_tail`) where it is made of
//! what that runs; otherwise tract plans the rest.

use std::path::Path;
use std::sync::Arc;

use tract_onnx::prelude::*;

use super::conv_chain::{Axis, ChainScratch, ConvChain};
use super::frame_tail::{FrameTail, TailScratch};
use super::{
    manifest::GraphSpec, Backend, Layout, Manifest, ModelError, Runtime, FEATURE_CHANNELS,
    ROTATION_PARAMS,
};
use crate::dsp::{BINS, WINDOW_COLUMNS};

type Plan = Arc<TypedSimplePlan>;

/// Plans for one graph, one per bucket size, ascending, and how to cut a batch into them.
struct PlanSet {
    buckets: Vec<(usize, Plan)>,
    chunks: Chunks,
}

/// How a batch of `n` rows (columns, or frames) is cut into the plans' fixed sizes: the
/// cut whose measured cost is least, padding included. A plain value, tested on its own.
#[derive(Debug, Clone)]
struct Chunks {
    /// The plans' sizes, ascending.
    sizes: Vec<usize>,
    /// `first[m]`: the index of the plan to run first on `m` rows, for `m` up to the
    /// largest size.
    first: Vec<usize>,
    /// The plan to repeat while more rows than the largest size remain: the least cost
    /// per row.
    bulk: usize,
}

impl Chunks {
    /// `plans`: each plan's size and its measured cost (any unit), ascending by size.
    fn new(plans: &[(usize, f64)]) -> Self {
        assert!(
            plans
                .iter()
                .all(|&(n, c)| n > 0 && c.is_finite() && c >= 0.0),
            bug!("plan costs are measured, for plans of at least one row")
        );
        let sizes: Vec<usize> = plans.iter().map(|p| p.0).collect();
        if sizes.is_empty() {
            // A graph whose whole work runs on the kernel: nothing is ever cut.
            return Self {
                sizes,
                first: Vec::new(),
                bulk: 0,
            };
        }
        let largest = *sizes.iter().max().expect("not empty");
        // least[m]: the least cost of m rows; first[m]: the plan that starts it.
        let mut least = vec![0.0f64; largest + 1];
        let mut first = vec![0usize; largest + 1];
        for m in 1..=largest {
            let (ix, cost) = plans
                .iter()
                .enumerate()
                .map(|(i, &(n, c))| (i, c + least[m.saturating_sub(n)]))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .expect("not empty");
            least[m] = cost;
            first[m] = ix;
        }
        let bulk = plans
            .iter()
            .enumerate()
            .min_by(|a, b| (a.1 .1 / a.1 .0 as f64).total_cmp(&(b.1 .1 / b.1 .0 as f64)))
            .map(|(i, _)| i)
            .expect("not empty");
        Self { sizes, first, bulk }
    }

    /// The plan to run next on `remaining` rows (> 0): its index and its size (which may
    /// exceed `remaining`: the rest is padding).
    fn next(&self, remaining: usize) -> (usize, usize) {
        assert!(
            !self.sizes.is_empty(),
            bug!("a batch cut for a graph without plans")
        );
        let ix = self.first.get(remaining).copied().unwrap_or(self.bulk);
        (ix, self.sizes[ix])
    }
}

/// Who runs a split model's column graph.
enum ColumnRunner {
    Tract(PlanSet),
    /// facestream's own kernel (see `conv_chain`), shared by every worker.
    Chain(Arc<ConvChain>),
}

pub struct TractRuntime {
    /// Present for split models only.
    column: Option<ColumnRunner>,
    /// frame.onnx's temporal convolutions, when facestream runs them (see `conv_chain`);
    /// `frame` then plans the rest of the graph, from Conv8's output.
    frame_chain: Option<Arc<ConvChain>>,
    /// The rest of frame.onnx after `frame_chain`, when facestream runs it too (see
    /// `frame_tail`); `frame` then has no plans.
    frame_tail: Option<Arc<FrameTail>>,
    /// frame.onnx for split models, window.onnx for window models.
    frame: PlanSet,
    /// Floats per column in a window: 256 features or 128 bins.
    width: usize,
    /// The kernel's layers carry bfloat16 weights (`PlanOptions::bf16`); they run
    /// in bfloat16 where the CPU and the path in use allow it.
    bf16: bool,
    state_size: usize,
    expression: usize,
}

fn tract_err<'a>(folder: &'a Path, what: &str) -> impl Fn(TractError) -> ModelError + 'a {
    let what = what.to_owned();
    move |e| ModelError::invalid(folder, format!("{what}: {e:#}"))
}

fn read_proto(folder: &Path, graph: &GraphSpec) -> Result<tract_onnx::pb::ModelProto, ModelError> {
    tract_onnx::onnx()
        .proto_model_for_path(folder.join(&graph.file))
        .map_err(tract_err(folder, &format!("cannot load {}", graph.file)))
}

/// A graph file as tract's inference model, with the manifest's input and output names
/// selected; `inputs` are the manifest's unless a chain was split off the graph.
fn load_graph(
    folder: &Path,
    graph: &GraphSpec,
    proto: &tract_onnx::pb::ModelProto,
    inputs: &[String],
) -> Result<InferenceModel, ModelError> {
    let mut model = tract_onnx::onnx()
        .model_for_proto_model(proto)
        .map_err(tract_err(folder, &format!("cannot load {}", graph.file)))?;
    model.set_input_names(inputs).map_err(tract_err(
        folder,
        &format!("{}: inputs {:?}", graph.file, inputs),
    ))?;
    model
        .select_outputs_by_name(&graph.outputs)
        .map_err(tract_err(
            folder,
            &format!("{}: outputs {:?}", graph.file, graph.outputs),
        ))?;
    Ok(model)
}

/// The frame graph for tract, with its leading temporal convolutions (Pool5..Conv8) split
/// off into a [`ConvChain`] when `own` and the graph allows it, and what follows them as
/// a [`FrameTail`] when it is one (states `state` wide).
fn frame_graph(
    folder: &Path,
    graph: &GraphSpec,
    own: bool,
    own_tail: bool,
    state: usize,
) -> Result<(InferenceModel, Option<ConvChain>, Option<FrameTail>), ModelError> {
    let mut proto = read_proto(folder, graph)?;
    let mut inputs = graph.inputs.clone();
    let (mut chain, mut tail) = (None, None);
    if let Some(g) = proto.graph.as_mut().filter(|_| own) {
        if g.input.first().map(|i| &i.name) == inputs.first() {
            if let Some((c, name)) =
                ConvChain::split_off(g, Axis::Width, WINDOW_COLUMNS, FEATURE_CHANNELS)
            {
                inputs[0] = name;
                tail = own_tail
                    .then(|| {
                        FrameTail::from_graph(
                            g,
                            &inputs,
                            &graph.outputs,
                            c.output_channels(),
                            state,
                        )
                    })
                    .flatten();
                chain = Some(c);
            }
        }
    }
    Ok((load_graph(folder, graph, &proto, &inputs)?, chain, tail))
}

/// The column graph as a [`ConvChain`], when it is one whose input and output are the
/// ones the manifest names.
fn column_chain(folder: &Path, graph: &GraphSpec) -> Result<Option<ConvChain>, ModelError> {
    let proto = read_proto(folder, graph)?;
    let Some(g) = proto.graph.as_ref() else {
        return Ok(None);
    };
    let named = g.input.first().map(|i| &i.name) == graph.inputs.first()
        && g.output.iter().map(|o| &o.name).eq(graph.outputs.iter());
    Ok(named
        .then(|| ConvChain::from_graph(g, BINS, FEATURE_CHANNELS))
        .flatten())
}

fn build_plans(
    folder: &Path,
    graph: &GraphSpec,
    proto: InferenceModel,
    buckets: &[usize],
    shapes: impl Fn(usize) -> Vec<Vec<usize>> + Sync,
    expect_out: impl Fn(usize) -> Vec<Vec<usize>> + Sync,
) -> Result<PlanSet, ModelError> {
    let build = |size: usize| -> Result<(usize, Plan), ModelError> {
        let mut m = proto.clone();
        for (i, shape) in shapes(size).into_iter().enumerate() {
            m.set_input_fact(i, f32::fact(&shape).into())
                .map_err(tract_err(folder, &format!("{}: input {i}", graph.file)))?;
        }
        let typed = m.into_optimized().map_err(tract_err(
            folder,
            &format!("{}: cannot plan batch {size}", graph.file),
        ))?;
        for (i, want) in expect_out(size).into_iter().enumerate() {
            let fact = typed
                .output_fact(i)
                .map_err(tract_err(folder, &graph.file))?;
            let got: Option<Vec<usize>> = fact.shape.as_concrete().map(|s| s.to_vec());
            if got.as_deref() != Some(&want[..]) {
                return Err(ModelError::invalid(
                    folder,
                    format!(
                        "{}: output {:?} has shape {:?}, expected {:?}",
                        graph.file, graph.outputs[i], fact.shape, want
                    ),
                ));
            }
        }
        let plan = typed
            .into_runnable()
            .map_err(tract_err(folder, &graph.file))?;
        Ok((size, plan))
    };
    // What one run of a plan costs: the least of a few runs on zeros (inputs do not change
    // a plan's work), measured one plan at a time so that they do not compete for cores.
    let cost = |size: usize, plan: &Plan| -> Result<f64, ModelError> {
        let mut state = TypedSimpleState::new(plan).map_err(tract_err(folder, &graph.file))?;
        let inputs = || -> Result<TVec<TValue>, ModelError> {
            shapes(size)
                .iter()
                .map(|shape| {
                    Tensor::zero::<f32>(shape)
                        .map(|t| t.into_tvalue())
                        .map_err(tract_err(folder, &graph.file))
                })
                .collect()
        };
        let mut least = f64::INFINITY;
        for _ in 0..PLAN_TIMINGS {
            let feed = inputs()?;
            let t = std::time::Instant::now();
            state.run(feed).map_err(tract_err(folder, &graph.file))?;
            least = least.min(t.elapsed().as_secs_f64());
        }
        Ok(least)
    };
    // Plans are independent: build them on all cores to keep start-up short.
    let mut buckets: Vec<usize> = buckets.to_vec();
    buckets.sort_unstable();
    buckets.dedup();
    let results: Vec<Result<(usize, Plan), ModelError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = buckets
            .iter()
            .map(|&b| scope.spawn(move || build(b)))
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("plan building panicked"))
            .collect()
    });
    let buckets = results.into_iter().collect::<Result<Vec<_>, _>>()?;
    let costs = buckets
        .iter()
        .map(|(size, plan)| Ok((*size, cost(*size, plan)?)))
        .collect::<Result<Vec<_>, ModelError>>()?;
    let chunks = Chunks::new(&costs);
    Ok(PlanSet { buckets, chunks })
}

/// Runs of each plan timed at load; the least counts (the first warms the plan up).
const PLAN_TIMINGS: usize = 4;

impl TractRuntime {
    pub fn load(
        folder: &Path,
        manifest: &Manifest,
        layout: Layout,
        options: &super::PlanOptions,
        bf16: bool,
    ) -> Result<Self, ModelError> {
        let s = manifest.state_size;
        let e = manifest.outputs.expression.channels.len();
        let width = layout.column_width();
        let frame_out = move |b: usize| {
            let mut v = vec![vec![b, ROTATION_PARAMS], vec![b, e]];
            if s > 0 {
                v.push(vec![b, s]);
            }
            v
        };
        // The frame graph's inputs for batch `b`, its first being `first`.
        let frame_in = move |b: usize, first: Vec<usize>| {
            let mut v = vec![first];
            if s > 0 {
                v.push(vec![b, s]);
            }
            v
        };
        let (mut frame_chain, mut frame_tail) = (None, None);
        let (column, frame) = match layout {
            Layout::Split => {
                let cg = manifest
                    .graphs
                    .column
                    .as_ref()
                    .expect(bug!("split layout implies a column graph"));
                let fg = manifest
                    .graphs
                    .frame
                    .as_ref()
                    .expect(bug!("split layout implies a frame graph"));
                let own = options.own_convolutions && ConvChain::supported();
                let mut chain = match own {
                    true => column_chain(folder, cg)?,
                    false => None,
                };
                if let Some(c) = chain.as_mut().filter(|_| bf16) {
                    c.use_bf16();
                }
                let column = match chain {
                    Some(chain) => ColumnRunner::Chain(Arc::new(chain)),
                    None => ColumnRunner::Tract(build_plans(
                        folder,
                        cg,
                        load_graph(folder, cg, &read_proto(folder, cg)?, &cg.inputs)?,
                        &options.column_buckets,
                        |k| vec![vec![1, 1, BINS, k]],
                        |k| vec![vec![1, FEATURE_CHANNELS, 1, k]],
                    )?),
                };
                let (model, mut frame_convs, mut tail) =
                    frame_graph(folder, fg, own, options.own_frame_tail, s)?;
                if bf16 {
                    if let Some(c) = frame_convs.as_mut() {
                        c.use_bf16();
                    }
                    if let Some(t) = tail.as_mut() {
                        t.use_bf16();
                    }
                }
                let after_chain = frame_convs.as_ref().map(|c| c.output_channels());
                // With the tail on the kernel too, tract has nothing left to plan.
                let buckets: &[usize] = match tail {
                    Some(_) => &[],
                    None => &options.frame_buckets,
                };
                let frame = build_plans(
                    folder,
                    fg,
                    model,
                    buckets,
                    |b| match after_chain {
                        Some(c) => frame_in(b, vec![b, c, 1, 1]),
                        None => frame_in(b, super::window_shape(FEATURE_CHANNELS, b).to_vec()),
                    },
                    frame_out,
                )?;
                frame_chain = frame_convs.map(Arc::new);
                frame_tail = tail.map(Arc::new);
                (Some(column), frame)
            }
            Layout::Window => {
                let wg = manifest
                    .graphs
                    .window
                    .as_ref()
                    .expect(bug!("window layout implies a window graph"));
                (
                    None,
                    build_plans(
                        folder,
                        wg,
                        load_graph(folder, wg, &read_proto(folder, wg)?, &wg.inputs)?,
                        &options.frame_buckets,
                        |b| frame_in(b, super::window_shape(BINS, b).to_vec()),
                        frame_out,
                    )?,
                )
            }
        };
        Ok(Self {
            column,
            frame_chain,
            frame_tail,
            frame,
            width,
            bf16,
            state_size: s,
            expression: e,
        })
    }
}

impl Runtime for TractRuntime {
    fn convolutions(&self) -> String {
        let column = matches!(self.column, Some(ColumnRunner::Chain(_)));
        let which = match (column, &self.frame_chain, &self.frame_tail) {
            (true, Some(_), Some(_)) => "column and frame graphs",
            (true, Some(_), None) => "column graph, frame graph convolutions",
            (true, None, _) => "column graph",
            (false, Some(_), _) => "frame graph",
            (false, None, _) => return "library".into(),
        };
        let isa = super::kernel::isa();
        let bf16 =
            self.bf16 && isa == super::kernel::Isa::Avx512 && super::kernel::bf16_available();
        let precision = if bf16 { " bf16" } else { "" };
        format!("facestream {}{precision} ({which})", isa.name())
    }

    fn backend(&self) -> Result<Box<dyn Backend>, ModelError> {
        let states = |set: &PlanSet| -> Result<Vec<TypedSimpleState>, ModelError> {
            set.buckets
                .iter()
                .map(|(_, p)| {
                    TypedSimpleState::new(p).map_err(|e| ModelError::Inference(format!("{e:#}")))
                })
                .collect()
        };
        let column = match &self.column {
            Some(ColumnRunner::Tract(set)) => Some(ColumnWorker::Tract {
                states: states(set)?,
                chunks: set.chunks.clone(),
            }),
            Some(ColumnRunner::Chain(chain)) => Some(ColumnWorker::Chain(Arc::clone(chain))),
            None => None,
        };
        Ok(Box::new(TractBackend {
            column,
            frame_states: states(&self.frame)?,
            frame_chain: self.frame_chain.clone(),
            frame_tail: self.frame_tail.clone(),
            scratch: ChainScratch::default(),
            tail_scratch: TailScratch::default(),
            runtime: TractRuntimeRef {
                frame_chunks: self.frame.chunks.clone(),
                width: self.width,
                state_size: self.state_size,
                expression: self.expression,
            },
            staging: Vec::new(),
            state_staging: Vec::new(),
        }))
    }
}

/// A worker's share of its runtime's [`ColumnRunner`].
enum ColumnWorker {
    Tract {
        /// One per plan, index for index with `chunks`' sizes.
        states: Vec<TypedSimpleState>,
        chunks: Chunks,
    },
    Chain(Arc<ConvChain>),
}

/// What a backend needs to know of its runtime, without holding it.
struct TractRuntimeRef {
    frame_chunks: Chunks,
    width: usize,
    state_size: usize,
    expression: usize,
}

pub struct TractBackend {
    /// Present for split models only.
    column: Option<ColumnWorker>,
    frame_chain: Option<Arc<ConvChain>>,
    frame_tail: Option<Arc<FrameTail>>,
    /// The chains' reused buffers (one chain runs at a time).
    scratch: ChainScratch,
    tail_scratch: TailScratch,
    frame_states: Vec<TypedSimpleState>,
    runtime: TractRuntimeRef,
    /// Reused input buffers: the column graph's `[1,1,128,K]` transposition, then the
    /// frame graph's padded windows, or the frame chain's output (never two at once).
    staging: Vec<f32>,
    /// Reused padded state input of the frame graph.
    state_staging: Vec<f32>,
}

fn infer(e: TractError) -> ModelError {
    ModelError::Inference(format!("{e:#}"))
}

fn slice(v: &TValue) -> Result<&[f32], ModelError> {
    v.try_as_plain_ram()
        .and_then(|p| p.as_slice::<f32>())
        .map_err(infer)
}

impl Backend for TractBackend {
    fn columns(&mut self, input: &[f32], count: usize, out: &mut [f32]) -> Result<(), ModelError> {
        assert_eq!(input.len(), count * BINS, bug!("column input size"));
        assert_eq!(
            out.len(),
            count * FEATURE_CHANNELS,
            bug!("column output size")
        );
        let (states, chunks) = match &mut self.column {
            Some(ColumnWorker::Chain(chain)) => {
                chain.run(input, count, out, &mut self.scratch);
                return Ok(());
            }
            Some(ColumnWorker::Tract { states, chunks }) => (states, chunks),
            None => panic!(bug!("columns asked of a window model")),
        };
        let mut done = 0;
        while done < count {
            let (ix, bucket) = chunks.next(count - done);
            let n = bucket.min(count - done);
            // [1,1,128,K]: frequency-major, columns side by side; padding columns are zero.
            super::stage_columns(
                &input[done * BINS..(done + n) * BINS],
                bucket,
                &mut self.staging,
            );
            let tensor = Tensor::from_shape(&[1, 1, BINS, bucket], &self.staging).map_err(infer)?;
            let outputs = states[ix].run(tvec![tensor.into_tvalue()]).map_err(infer)?;
            super::unstage_features(
                slice(&outputs[0])?,
                bucket,
                &mut out[done * FEATURE_CHANNELS..(done + n) * FEATURE_CHANNELS],
            );
            done += n;
        }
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
        let rt = &self.runtime;
        let (w, s, e) = (rt.width * WINDOW_COLUMNS, rt.state_size, rt.expression);
        assert_eq!(windows.len(), batch * w, bug!("window input size"));
        if let (Some(chain), Some(tail)) = (&self.frame_chain, &self.frame_tail) {
            // Any batch in one pass: the kernel has no buckets.
            let c = chain.output_channels();
            self.staging.resize(batch * c, 0.0);
            chain.run(
                windows,
                batch,
                &mut self.staging[..batch * c],
                &mut self.scratch,
            );
            tail.run(
                &self.staging[..batch * c],
                state,
                batch,
                rotation,
                expression,
                &mut self.tail_scratch,
            );
            return Ok(());
        }
        let mut done = 0;
        while done < batch {
            let (ix, bucket) = rt.frame_chunks.next(batch - done);
            let n = bucket.min(batch - done);
            // Padding rows stay zero; the buffers are reused from call to call.
            let rows = &windows[done * w..(done + n) * w];
            self.staging.clear();
            let first = match &self.frame_chain {
                Some(chain) => {
                    let c = chain.output_channels();
                    self.staging.resize(bucket * c, 0.0);
                    chain.run(rows, n, &mut self.staging[..n * c], &mut self.scratch);
                    Tensor::from_shape(&[bucket, c, 1, 1], &self.staging)
                }
                None => {
                    super::stage_windows(rows, rt.width, &mut self.staging);
                    self.staging.resize(bucket * w, 0.0);
                    Tensor::from_shape(&super::window_shape(rt.width, bucket), &self.staging)
                }
            };
            let mut inputs: TVec<TValue> = tvec![first.map_err(infer)?.into_tvalue()];
            if s > 0 {
                self.state_staging.clear();
                self.state_staging
                    .extend_from_slice(&state[done * s..(done + n) * s]);
                self.state_staging.resize(bucket * s, 0.0);
                inputs.push(
                    Tensor::from_shape(&[bucket, s], &self.state_staging)
                        .map_err(infer)?
                        .into_tvalue(),
                );
            }
            let outputs = self.frame_states[ix].run(inputs).map_err(infer)?;
            rotation[done * ROTATION_PARAMS..(done + n) * ROTATION_PARAMS]
                .copy_from_slice(&slice(&outputs[0])?[..n * ROTATION_PARAMS]);
            expression[done * e..(done + n) * e].copy_from_slice(&slice(&outputs[1])?[..n * e]);
            if s > 0 {
                state[done * s..(done + n) * s].copy_from_slice(&slice(&outputs[2])?[..n * s]);
            }
            done += n;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::super::{Model, PlanOptions};
    use super::{Chunks, ConvChain};

    /// The sizes of the plans `chunks` runs on `n` rows, in order, and what they cost.
    fn cut(chunks: &Chunks, plans: &[(usize, f64)], mut n: usize) -> (Vec<usize>, f64) {
        let (mut sizes, mut cost) = (Vec::new(), 0.0);
        while n > 0 {
            let (ix, size) = chunks.next(n);
            assert_eq!(plans[ix].0, size);
            sizes.push(size);
            cost += plans[ix].1;
            n = n.saturating_sub(size);
        }
        (sizes, cost)
    }

    /// A large plan that costs more than its rows in small ones is not used: the batch is
    /// cut into the small ones, so no row costs more than it does alone.
    #[test]
    fn a_batch_is_cut_into_the_plans_that_cost_least() {
        let slow_large = [(12, 1.0), (24, 2.2), (96, 20.0)];
        let chunks = Chunks::new(&slow_large);
        assert_eq!(cut(&chunks, &slow_large, 96).0, vec![12; 8]);
        assert_eq!(cut(&chunks, &slow_large, 5).0, vec![12]);
        let fast_large = [(12, 1.0), (96, 5.0)];
        let chunks = Chunks::new(&fast_large);
        assert_eq!(cut(&chunks, &fast_large, 96).0, vec![96]);
        // Padding counts: 13 rows take two 12s (2.0), not one 96 (5.0).
        assert_eq!(cut(&chunks, &fast_large, 13).0, vec![12, 12]);
        // Past the largest plan, the cheapest per row repeats, then the rest is cut.
        assert_eq!(cut(&chunks, &fast_large, 200).0, vec![96, 96, 12]);
    }

    /// For any measured costs, every batch costs at most what its rows cost in the
    /// smallest plan, and exactly the least of every possible cut.
    #[test]
    fn no_cut_costs_more_than_the_least_possible() {
        let mut seed = 12345u64;
        let mut rand = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 33) as f64 / (1u64 << 31) as f64
        };
        for _ in 0..200 {
            let plans: Vec<(usize, f64)> = [1usize, 2, 4, 8, 16]
                .iter()
                .map(|&n| (n, n as f64 * (0.3 + 1.5 * rand())))
                .collect();
            let chunks = Chunks::new(&plans);
            // least[m] by brute force over every sequence of plans (m small).
            let mut least = vec![0.0f64; 41];
            for m in 1..=40 {
                least[m] = plans
                    .iter()
                    .map(|&(n, c)| c + least[m.saturating_sub(n)])
                    .fold(f64::INFINITY, f64::min);
            }
            for (m, want) in least.iter().enumerate().take(17).skip(1) {
                let (_, cost) = cut(&chunks, &plans, m);
                assert!(
                    (cost - want).abs() < 1e-9,
                    "{plans:?}, {m} rows: {cost} against {want}"
                );
                assert!(cost <= m as f64 * plans[0].1 + 1e-9);
            }
            for m in 17..=40 {
                let (_, cost) = cut(&chunks, &plans, m);
                assert!(cost <= m as f64 * plans[0].1 + 1e-9, "{plans:?}, {m} rows");
            }
        }
    }

    /// The default model takes the fast path wherever the CPU allows it, and the switch
    /// for comparisons really turns it off: a change to the graphs or to the chain's
    /// grammar that silently fell back to tract would show here, not only in speed.
    #[test]
    fn the_default_model_runs_its_convolutions_on_the_kernel_where_it_can() {
        let folder =
            std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../models/default"));
        let fast = Model::load(folder, &PlanOptions::default()).unwrap();
        let isa = super::super::kernel::isa().name();
        assert!(
            ConvChain::supported(),
            "some path of the kernel runs on every CPU"
        );
        assert_eq!(
            fast.runtime.convolutions(),
            format!("facestream {isa} (column and frame graphs)")
        );
        let tail_in_tract = PlanOptions {
            own_frame_tail: false,
            ..PlanOptions::default()
        };
        let want = format!("facestream {isa} (column graph, frame graph convolutions)");
        assert_eq!(
            Model::load(folder, &tail_in_tract)
                .unwrap()
                .runtime
                .convolutions(),
            want
        );
        let plain = PlanOptions {
            own_convolutions: false,
            ..PlanOptions::default()
        };
        assert_eq!(
            Model::load(folder, &plain).unwrap().runtime.convolutions(),
            "library"
        );
    }
}
