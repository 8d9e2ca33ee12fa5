//! The model's convolutions — the column graph's Conv1..Conv5 and the frame graph's
//! Pool5..Conv8, with their ReLUs and pools — run by facestream's own matrix kernel
//! instead of tract, on every CPU (the kernel's AVX-512F, AVX2+FMA or portable path).
//!
//! Why: these convolutions are most of a frame's multiply-adds, and tract's general
//! convolution (im2col, then tiles it picks for skinny shapes) leaves much of the CPU's
//! peak unused on them (BENCHMARKS.md).
//! Every kernel runs along one axis (`(k,1)` over frequency, `(1,k)` over time), so each
//! column (or frame window) is an independent 1-D signal, and each layer is one matrix
//! product once the data is laid out for it:
//!
//! - activations are `[sequence][position][channel]`, channels innermost, with the zero
//!   padding a layer reads stored around each sequence's positions. An output position
//!   then reads `kernel x channels` contiguous floats: the product's right-hand column,
//!   in place, with no im2col copy;
//! - the product runs over all sequences at once (N = sequences x positions), so batching
//!   sessions widens it rather than multiplying small calls;
//! - weights are packed once at load in the order the kernel streams them, 32 output
//!   channels (two AVX-512 registers, four AVX2 ones) per block; the AVX-512 kernel keeps
//!   a 32x12 block of outputs in 24 registers, the AVX2 one a 16x6 block in 12, and both
//!   add bias and ReLU as they store them. Blocks are the
//!   outer loop, so a frame graph at batch 1 (bound by reading its 2.6 MB of weights)
//!   reads each weight once;
//! - Conv1 (one input channel, so a product of depth 3) and its pool are one pass.
//!
//! [`ConvChain::from_graph`] takes a whole column graph, [`ConvChain::split_off`] the
//! leading convolutions of a frame graph, and only when they are exactly such a chain
//! (BN folded into the convolutions by the export; Conv, optional ReLU, optional 2-wide
//! max-pool, repeated, down to one position); anything else stays with tract.

use tract_onnx::pb;

pub(super) use super::kernel::Conv;
use super::kernel::{self, Shape, BLOCK, NARROW_TAPS};

/// Columns taken through the whole chain at a time: Conv1's output for 32 columns is
/// 512 KiB, which stays in L2; larger chunks spill it and run slower per column.
const CHUNK: usize = 32;

#[derive(Debug)]
enum Stage {
    Conv(Conv),
    /// Max over positions `2q` and `2q+1` (kernel 2, stride 2, floor).
    Pool,
    /// A convolution with one input channel and the pool after it, in one pass (Conv1):
    /// as a matrix product its depth is only the kernel, so the general kernel would
    /// spend its time storing, and the pool would read it all again.
    NarrowConvPool(Conv),
}

/// Conv1..Conv5 as facestream runs them; see the module docs.
#[derive(Debug)]
pub struct ConvChain {
    stages: Vec<Stage>,
    /// `shapes[i]` is stage `i`'s input; the last is the chain's output.
    shapes: Vec<Shape>,
}

/// Two reused activation buffers (one per worker), so a call allocates nothing.
#[derive(Debug, Default)]
pub struct ChainScratch {
    a: Vec<f32>,
    b: Vec<f32>,
}

pub(super) fn ints(node: &pb::NodeProto, name: &str) -> Option<Vec<i64>> {
    node.attribute
        .iter()
        .find(|a| a.name == name)
        .map(|a| a.ints.clone())
}

pub(super) fn int(node: &pb::NodeProto, name: &str) -> Option<i64> {
    node.attribute.iter().find(|a| a.name == name).map(|a| a.i)
}

/// The largest dimension, kernel, stride or padding the kernel takes from a graph.
/// Larger (or negative) values are no model of this network; refusing them keeps every
/// extent the kernel computes far from overflow.
const MAX_EXTENT: usize = 1 << 16;

/// A graph's dimension or attribute as a size: positive and at most [`MAX_EXTENT`].
pub(super) fn extent(v: i64) -> Option<usize> {
    usize::try_from(v)
        .ok()
        .filter(|v| (1..=MAX_EXTENT).contains(v))
}

pub(super) fn floats(t: &pb::TensorProto) -> Option<Vec<f32>> {
    const FLOAT: i32 = 1;
    if t.data_type != FLOAT {
        return None;
    }
    if !t.float_data.is_empty() {
        return Some(t.float_data.clone());
    }
    if !t.raw_data.len().is_multiple_of(4) {
        return None;
    }
    Some(
        t.raw_data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
    )
}

/// The one spatial axis a chain's kernels run along; the other has extent 1 (time in
/// the frame graph) or holds independent columns side by side (the column graph).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Axis {
    /// Kernels `(k,1)`: frequency, in the column graph.
    Height,
    /// Kernels `(1,k)`: time, in the frame graph.
    Width,
}

impl Axis {
    /// A 2-D attribute (kernel, stride) with `along` on this axis and `across` on the other.
    fn pair(self, along: i64, across: i64) -> [i64; 2] {
        match self {
            Axis::Height => [along, across],
            Axis::Width => [across, along],
        }
    }
    /// ONNX pads `[h0, w0, h1, w1]` with `p` on both ends of this axis, 0 on the other.
    fn pads(self, p: i64) -> [i64; 4] {
        match self {
            Axis::Height => [p, 0, p, 0],
            Axis::Width => [0, p, 0, p],
        }
    }
}

/// A convolution node along `axis` with its weights, if it is one this chain runs.
fn conv_of(
    graph: &pb::GraphProto,
    node: &pb::NodeProto,
    axis: Axis,
    inputs: usize,
) -> Option<Conv> {
    let init = |name: &String| graph.initializer.iter().find(|t| &t.name == name);
    let w = init(node.input.get(1)?)?;
    let (outputs, cin, kernel) = match (axis, &w.dims[..]) {
        (Axis::Height, &[o, i, k, 1]) | (Axis::Width, &[o, i, 1, k]) => (o, i, k),
        _ => return None,
    };
    let (outputs, cin, kernel) = (extent(outputs)?, extent(cin)?, extent(kernel)?);
    let weights = floats(w)?;
    let bias = match node.input.get(2).filter(|b| !b.is_empty()) {
        Some(b) => floats(init(b)?)?,
        None => vec![0.0; outputs],
    };
    let stride = match (axis, ints(node, "strides").as_deref()) {
        (_, None) => 1,
        (Axis::Height, Some(&[h, 1])) => extent(h)?,
        (Axis::Width, Some(&[1, w])) => extent(w)?,
        _ => return None,
    };
    let pad = match ints(node, "pads").as_deref() {
        None => 0,
        Some(p) => {
            let along = if axis == Axis::Height {
                p.first()
            } else {
                p.get(1)
            };
            let along = *along?;
            if p != axis.pads(along) {
                return None;
            }
            // Padding of a kernel's reach or more would read only zeros at the edges.
            usize::try_from(along).ok().filter(|&p| p < kernel)?
        }
    };
    if cin != inputs
        || !outputs.is_multiple_of(BLOCK)
        || weights.len() != outputs * inputs * kernel
        || bias.len() != outputs
        || int(node, "group").unwrap_or(1) != 1
        || ints(node, "dilations").is_some_and(|d| d != [1, 1])
        || ints(node, "kernel_shape").is_some_and(|k| k != axis.pair(kernel as i64, 1))
    {
        return None;
    }
    let depth = kernel * inputs;
    let mut packed = vec![0.0; outputs * depth];
    for o in 0..outputs {
        for i in 0..inputs {
            for j in 0..kernel {
                let (block, lane) = (o / BLOCK, o % BLOCK);
                packed[(block * depth + j * inputs + i) * BLOCK + lane] =
                    weights[(o * inputs + i) * kernel + j];
            }
        }
    }
    Some(Conv {
        inputs,
        outputs,
        kernel,
        stride,
        pad,
        relu: false,
        packed,
        bias,
        bf16: None,
    })
}

impl Conv {
    /// A fully connected layer as a convolution of one tap at one position. `weights`
    /// is `[outputs][inputs]` (an ONNX Gemm with `transB`), padded with zero rows to
    /// whole blocks of 32 outputs.
    pub(super) fn dense(weights: &[f32], bias: &[f32], inputs: usize, outputs: usize) -> Self {
        assert_eq!(weights.len(), inputs * outputs, bug!("dense weights"));
        assert_eq!(bias.len(), outputs, bug!("dense bias"));
        let padded = outputs.div_ceil(BLOCK) * BLOCK;
        let mut packed = vec![0.0; padded * inputs];
        for o in 0..outputs {
            for i in 0..inputs {
                packed[((o / BLOCK) * inputs + i) * BLOCK + o % BLOCK] = weights[o * inputs + i];
            }
        }
        let mut full_bias = bias.to_vec();
        full_bias.resize(padded, 0.0);
        Conv {
            inputs,
            outputs: padded,
            kernel: 1,
            stride: 1,
            pad: 0,
            relu: false,
            packed,
            bias: full_bias,
            bf16: None,
        }
    }

    /// Floats per output row: the outputs, padded to whole blocks.
    pub(super) fn row(&self) -> usize {
        self.outputs
    }
}

/// A [`Conv::dense`] layer on `count` rows of `inputs` floats, one after another, into
/// `count` rows of [`Conv::row`] floats.
pub(super) fn dense(c: &Conv, src: &[f32], dst: &mut Vec<f32>, count: usize) {
    assert_eq!(src.len(), count * c.inputs, bug!("dense input"));
    dst.resize(count * c.outputs, 0.0);
    let shape = |channels| Shape {
        positions: 1,
        channels,
        lead: 0,
        trail: 0,
    };
    kernel::conv(c, src, shape(c.inputs), dst, shape(c.outputs), count);
}

fn is_pair_pool(node: &pb::NodeProto, axis: Axis) -> bool {
    ints(node, "kernel_shape").as_deref() == Some(&axis.pair(2, 1))
        && ints(node, "strides").unwrap_or(vec![1, 1]) == axis.pair(2, 1)
        && ints(node, "pads").is_none_or(|p| p.iter().all(|v| *v == 0))
        && ints(node, "dilations").is_none_or(|d| d == [1, 1])
        && int(node, "ceil_mode").unwrap_or(0) == 0
}

/// The chain at the start of `graph`: its stages and shapes, how many nodes it takes,
/// and the name of its output. `positions` and `channels` describe the graph's input.
fn leading_chain(
    graph: &pb::GraphProto,
    axis: Axis,
    positions: usize,
    channels: usize,
) -> Option<(ConvChain, usize, String)> {
    let mut current = graph.input.first()?.name.clone();
    let mut stages = Vec::new();
    let mut shapes = vec![Shape {
        positions,
        channels,
        lead: 0,
        trail: 0,
    }];
    let mut taken = 0;
    for node in &graph.node {
        if node.input.first() != Some(&current) || node.output.len() != 1 {
            break;
        }
        let here = *shapes.last()?;
        match node.op_type.as_str() {
            "Conv" => {
                let Some(conv) = conv_of(graph, node, axis, here.channels) else {
                    break;
                };
                let Some(span) = (here.positions + 2 * conv.pad).checked_sub(conv.kernel) else {
                    break;
                };
                let positions = span / conv.stride + 1;
                // The input keeps the padding this convolution reads.
                let reach = (positions - 1) * conv.stride + conv.kernel;
                *shapes.last_mut()? = Shape {
                    lead: conv.pad,
                    trail: reach.saturating_sub(conv.pad + here.positions),
                    ..here
                };
                shapes.push(Shape {
                    positions,
                    channels: conv.outputs,
                    lead: 0,
                    trail: 0,
                });
                stages.push(Stage::Conv(conv));
            }
            "Relu" => match stages.last_mut() {
                Some(Stage::Conv(c)) if !c.relu => c.relu = true,
                _ => break,
            },
            "MaxPool" if is_pair_pool(node, axis) && here.positions >= 2 => {
                shapes.push(Shape {
                    positions: here.positions / 2,
                    ..here
                });
                stages.push(Stage::Pool);
            }
            _ => break,
        }
        taken += 1;
        current = node.output[0].clone();
    }
    // Conv1 and its pool become one stage; the convolution's own output is never stored.
    let mut i = 0;
    while i + 1 < stages.len() {
        let narrow =
            matches!(&stages[i], Stage::Conv(c) if c.inputs == 1 && c.kernel <= NARROW_TAPS);
        if narrow && matches!(stages[i + 1], Stage::Pool) {
            stages.remove(i + 1);
            let Stage::Conv(c) = stages.remove(i) else {
                unreachable!("checked above")
            };
            stages.insert(i, Stage::NarrowConvPool(c));
            shapes.remove(i + 1);
        }
        i += 1;
    }
    let out = shapes.last()?;
    (out.positions == 1 && stages.iter().any(|s| matches!(s, Stage::Conv(_)))).then_some((
        ConvChain { stages, shapes },
        taken,
        current,
    ))
}

impl ConvChain {
    /// True where the kernel can run: the chain is only offered on such CPUs.
    pub fn supported() -> bool {
        kernel::available()
    }

    /// The chain that all of `graph` is, on columns of `bins` frequency bins, when it is
    /// one ending in `channels` features at one position; None leaves it to tract.
    pub fn from_graph(graph: &pb::GraphProto, bins: usize, channels: usize) -> Option<Self> {
        let (chain, taken, output) = leading_chain(graph, Axis::Height, bins, 1)?;
        let whole =
            taken == graph.node.len() && graph.output.len() == 1 && graph.output[0].name == output;
        (whole && chain.output_channels() == channels).then_some(chain)
    }

    /// Takes the chain that `graph` starts with, on `positions x channels` of input along
    /// `axis`, out of it: the graph's first input becomes the chain's output,
    /// `[N, C, 1, 1]`, and its name is returned with the chain. None (graph untouched)
    /// when there is no such chain, or something else reads inside it.
    pub fn split_off(
        graph: &mut pb::GraphProto,
        axis: Axis,
        positions: usize,
        channels: usize,
    ) -> Option<(Self, String)> {
        let (chain, taken, output) = leading_chain(graph, axis, positions, channels)?;
        let input = graph.input.first()?.name.clone();
        let mut private = vec![input];
        private.extend(graph.node[..taken].iter().map(|n| n.output[0].clone()));
        private.pop();
        let read_inside = graph.node[taken..]
            .iter()
            .any(|n| n.input.iter().any(|i| private.contains(i)))
            || graph
                .output
                .iter()
                .any(|o| private.contains(&o.name) || o.name == output);
        if taken == graph.node.len() || read_inside {
            return None;
        }
        graph.node.drain(..taken);
        let first = &mut graph.input[0];
        first.name = output.clone();
        // The caller sets the shape; the element type stays float.
        if let Some(pb::type_proto::Value::TensorType(t)) =
            first.r#type.as_mut().and_then(|t| t.value.as_mut())
        {
            t.shape = None;
        }
        Some((chain, output))
    }

    /// Runs the chain's convolutions in bfloat16 where the CPU allows
    /// ([`Conv::use_bf16`]); the first layer's narrow convolution (one input channel,
    /// a few taps) stays in f32.
    pub fn use_bf16(&mut self) {
        for stage in &mut self.stages {
            if let Stage::Conv(c) = stage {
                c.use_bf16();
            }
        }
    }

    /// Channels of the chain's output (at one position).
    pub fn output_channels(&self) -> usize {
        self.shapes.last().map_or(0, |s| s.channels)
    }

    /// Floats of one sequence's input (`channels x positions`).
    pub fn input_len(&self) -> usize {
        self.shapes[0].positions * self.shapes[0].channels
    }

    /// The chain on `count` independent sequences (columns of the column graph, frames
    /// of the frame graph): `input` holds one after another, each `positions x channels`
    /// (a window's columns of features, oldest first; a column's bins); `out` gets each
    /// one's output channels the same way.
    pub fn run(&self, input: &[f32], count: usize, out: &mut [f32], scratch: &mut ChainScratch) {
        let (each_in, each_out) = (self.input_len(), self.output_channels());
        assert_eq!(input.len(), count * each_in, bug!("chain input"));
        assert_eq!(out.len(), count * each_out, bug!("chain output"));
        for (part, dst) in input
            .chunks(CHUNK * each_in)
            .zip(out.chunks_mut(CHUNK * each_out))
        {
            self.run_chunk(part, part.len() / each_in, dst, scratch);
        }
    }

    fn run_chunk(&self, input: &[f32], count: usize, out: &mut [f32], scratch: &mut ChainScratch) {
        let (mut src, mut dst) = (&mut scratch.a, &mut scratch.b);
        // A first stage that reads no padding (the frame graph's Pool5) reads the input
        // where it is: at batch 16 that is 512 KiB not copied per call.
        let in_place = self.shapes[0].lead == 0 && self.shapes[0].trail == 0;
        if !in_place {
            place(src, self.shapes[0], input);
        }
        for (i, stage) in self.stages.iter().enumerate() {
            let (from, to) = (self.shapes[i], self.shapes[i + 1]);
            let source: &[f32] = if i == 0 && in_place { input } else { src };
            // Every stored position is written below except the padding: zero only that
            // (zeroing whole buffers cost a sixth of the chain's time).
            dst.resize(count * to.column(), 0.0);
            let (c, col) = (to.channels, to.column());
            for seq in dst[..count * col].chunks_exact_mut(col) {
                seq[..to.lead * c].fill(0.0);
                seq[(to.lead + to.positions) * c..].fill(0.0);
            }
            match stage {
                Stage::Pool => pool(source, from, dst, to, count),
                Stage::Conv(c) => kernel::conv(c, source, from, dst, to, count),
                Stage::NarrowConvPool(c) => {
                    kernel::narrow_conv_pool(c, source, from, dst, to, count)
                }
            }
            std::mem::swap(&mut src, &mut dst);
        }
        out.copy_from_slice(&src[..out.len()]);
    }
}

/// Lays sequences (`positions x channels` each, one after another) out as the chain
/// works on them, with `shape`'s zero padding around each.
fn place(buf: &mut Vec<f32>, shape: Shape, input: &[f32]) {
    let each = shape.positions * shape.channels;
    let count = input.len() / each;
    let lead = shape.lead * shape.channels;
    buf.resize(count * shape.column(), 0.0);
    for (seq, stored) in input
        .chunks_exact(each)
        .zip(buf.chunks_exact_mut(shape.column()))
    {
        stored[..lead].fill(0.0);
        stored[lead..lead + each].copy_from_slice(seq);
        stored[lead + each..].fill(0.0);
    }
}

fn pool(src: &[f32], from: Shape, dst: &mut [f32], to: Shape, count: usize) {
    let c = from.channels;
    for k in 0..count {
        let s = &src[k * from.column() + from.lead * c..];
        let d = &mut dst[k * to.column() + to.lead * c..];
        for q in 0..to.positions {
            let (a, b) = (
                &s[2 * q * c..(2 * q + 1) * c],
                &s[(2 * q + 1) * c..(2 * q + 2) * c],
            );
            for ((d, a), b) in d[q * c..(q + 1) * c].iter_mut().zip(a).zip(b) {
                *d = a.max(*b);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::frame_graph_check::rng;
    use super::*;

    /// A conv node with random weights, added to `g` as initializers.
    fn conv_node(
        g: &mut pb::GraphProto,
        rnd: &mut impl FnMut() -> f32,
        name: &str,
        input: &str,
        (cin, cout, k, s, p): (usize, usize, usize, usize, usize),
    ) -> pb::NodeProto {
        let tensor =
            |n: String, dims: Vec<i64>, len: usize, rnd: &mut dyn FnMut() -> f32| pb::TensorProto {
                name: n,
                dims,
                data_type: 1,
                float_data: (0..len).map(|_| rnd()).collect(),
                ..Default::default()
            };
        let w = format!("{name}.w");
        let b = format!("{name}.b");
        g.initializer.push(tensor(
            w.clone(),
            vec![cout as i64, cin as i64, k as i64, 1],
            cout * cin * k,
            rnd,
        ));
        g.initializer
            .push(tensor(b.clone(), vec![cout as i64], cout, rnd));
        let attr = |n: &str, v: Vec<i64>| pb::AttributeProto {
            name: n.into(),
            ints: v,
            ..Default::default()
        };
        pb::NodeProto {
            op_type: "Conv".into(),
            input: vec![input.into(), w, b],
            output: vec![name.into()],
            attribute: vec![
                attr("kernel_shape", vec![k as i64, 1]),
                attr("strides", vec![s as i64, 1]),
                attr("pads", vec![p as i64, 0, p as i64, 0]),
            ],
            ..Default::default()
        }
    }

    fn simple(op: &str, input: &str, output: &str) -> pb::NodeProto {
        let mut n = pb::NodeProto {
            op_type: op.into(),
            input: vec![input.into()],
            output: vec![output.into()],
            ..Default::default()
        };
        if op == "MaxPool" {
            for (name, v) in [("kernel_shape", vec![2, 1]), ("strides", vec![2, 1])] {
                n.attribute.push(pb::AttributeProto {
                    name: name.into(),
                    ints: v,
                    ..Default::default()
                });
            }
        }
        n
    }

    /// The graph evaluated the obvious way, on one column of `[channel][position]`.
    fn reference(g: &pb::GraphProto, column: &[f32]) -> Vec<f32> {
        let mut x: Vec<Vec<f32>> = vec![column.to_vec()];
        let init =
            |n: &String| floats(g.initializer.iter().find(|t| &t.name == n).unwrap()).unwrap();
        for node in &g.node {
            x = match node.op_type.as_str() {
                "Conv" => {
                    let w = init(&node.input[1]);
                    let b = init(&node.input[2]);
                    let k = ints(node, "kernel_shape").unwrap()[0] as isize;
                    let s = ints(node, "strides").unwrap()[0] as isize;
                    let p = ints(node, "pads").unwrap()[0] as isize;
                    let (cin, len) = (x.len(), x[0].len() as isize);
                    let positions = ((len + 2 * p - k) / s + 1) as usize;
                    (0..b.len())
                        .map(|o| {
                            (0..positions)
                                .map(|q| {
                                    let mut v = b[o];
                                    for i in 0..cin {
                                        for j in 0..k {
                                            let f = q as isize * s + j - p;
                                            if (0..len).contains(&f) {
                                                v += w[(o * cin + i) * k as usize + j as usize]
                                                    * x[i][f as usize];
                                            }
                                        }
                                    }
                                    v
                                })
                                .collect()
                        })
                        .collect()
                }
                "Relu" => x
                    .iter()
                    .map(|c| c.iter().map(|v| v.max(0.0)).collect())
                    .collect(),
                _ => x
                    .iter()
                    .map(|c| c.chunks_exact(2).map(|p| p[0].max(p[1])).collect())
                    .collect(),
            };
        }
        x.into_iter().flatten().collect()
    }

    #[test]
    fn matches_the_plain_definition_at_any_column_count() {
        for isa in super::super::kernel::paths_here() {
            super::super::kernel::with_isa(
                isa,
                matches_the_plain_definition_at_any_column_count_once,
            );
        }
    }

    fn matches_the_plain_definition_at_any_column_count_once() {
        let mut rnd = rng(11);
        let mut g = pb::GraphProto::default();
        g.input.push(pb::ValueInfoProto {
            name: "x".into(),
            ..Default::default()
        });
        // Odd sizes on purpose: 19 bins, pads 0-2, a stride-3 layer, a pool that drops
        // a position, kernels wider than their stride.
        {
            let n = conv_node(&mut g, &mut rnd, "c1", "x", (1, 32, 3, 1, 1));
            g.node.push(n);
        }
        g.node.push(simple("Relu", "c1", "r1"));
        g.node.push(simple("MaxPool", "r1", "p1"));
        {
            let n = conv_node(&mut g, &mut rnd, "c2", "p1", (32, 64, 4, 3, 2));
            g.node.push(n);
        }
        {
            let n = conv_node(&mut g, &mut rnd, "c3", "c2", (64, 96, 3, 2, 0));
            g.node.push(n);
        }
        g.node.push(simple("Relu", "c3", "r3"));
        g.output.push(pb::ValueInfoProto {
            name: "r3".into(),
            ..Default::default()
        });
        // 19 -> 19 -> pool 9 -> (9+4-4)/3+1 = 4 -> (4-3)/2+1 = 1.
        let chain = ConvChain::from_graph(&g, 19, 96).expect("a chain");
        let mut scratch = ChainScratch::default();
        for count in [1, 5, 11, 12, 13, 40] {
            let input: Vec<f32> = (0..19 * count).map(|_| rnd()).collect();
            let mut out = vec![f32::NAN; 96 * count];
            chain.run(&input, count, &mut out, &mut scratch);
            for k in 0..count {
                let want = reference(&g, &input[k * 19..(k + 1) * 19]);
                let got = &out[k * 96..(k + 1) * 96];
                let worst = got
                    .iter()
                    .zip(&want)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0f32, f32::max);
                assert!(worst < 1e-5, "{count} columns, column {k}: off by {worst}");
            }
        }
        // Not a chain: a graph output that is not the last node's, or a node reading
        // something other than its predecessor.
        let mut h = g.clone();
        h.output[0].name = "c3".into();
        assert!(ConvChain::from_graph(&h, 19, 96).is_none());
        let mut h = g.clone();
        h.node[3].input[0] = "r1".into();
        assert!(ConvChain::from_graph(&h, 19, 96).is_none());
        assert!(ConvChain::from_graph(&g, 19, 64).is_none());
    }

    #[test]
    fn the_shipped_column_graph_is_a_chain() {
        use tract_onnx::prelude::Framework;
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/default/column.onnx");
        let proto = tract_onnx::onnx().proto_model_for_path(path).unwrap();
        let g = proto.graph.as_ref().unwrap();
        let chain = ConvChain::from_graph(g, 128, 256).expect("Conv1-5 recognised");
        let kinds: Vec<&str> = chain
            .stages
            .iter()
            .map(|s| match s {
                Stage::Conv(_) => "conv",
                Stage::Pool => "pool",
                Stage::NarrowConvPool(_) => "conv+pool",
            })
            .collect();
        assert_eq!(kinds, ["conv+pool", "conv", "pool", "conv", "conv", "conv"]);
        let positions: Vec<usize> = chain.shapes.iter().map(|s| s.positions).collect();
        assert_eq!(positions, [128, 32, 16, 8, 4, 2, 1]);
    }

    #[test]
    fn the_shipped_column_graph_gives_what_tract_gives() {
        for isa in super::super::kernel::paths_here() {
            super::super::kernel::with_isa(
                isa,
                the_shipped_column_graph_gives_what_tract_gives_once,
            );
        }
    }

    fn the_shipped_column_graph_gives_what_tract_gives_once() {
        use tract_onnx::prelude::*;
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/default/column.onnx");
        let proto = tract_onnx::onnx().proto_model_for_path(path).unwrap();
        let chain = ConvChain::from_graph(proto.graph.as_ref().unwrap(), 128, 256).unwrap();
        let mut rnd = rng(3);
        let mut scratch = ChainScratch::default();
        // 45 columns: a full chunk, a partial one, and a partial tile in each.
        let count = 45;
        // Spectrogram-like input: [0, 1], as the STFT's scaling gives.
        let input: Vec<f32> = (0..128 * count).map(|_| rnd() + 0.5).collect();
        let mut got = vec![f32::NAN; 256 * count];
        chain.run(&input, count, &mut got, &mut scratch);
        let plan = tract_onnx::onnx()
            .model_for_path(path)
            .unwrap()
            .with_input_fact(0, f32::fact([1, 1, 128, count]).into())
            .unwrap()
            .into_optimized()
            .unwrap()
            .into_runnable()
            .unwrap();
        let mut side_by_side = vec![0.0f32; 128 * count];
        for k in 0..count {
            for f in 0..128 {
                side_by_side[f * count + k] = input[k * 128 + f];
            }
        }
        let x = Tensor::from_shape(&[1, 1, 128, count], &side_by_side).unwrap();
        let y = plan.run(tvec![x.into_tvalue()]).unwrap();
        let want = y[0].try_as_plain_ram().unwrap().as_slice::<f32>().unwrap();
        let mut worst = 0.0f32;
        for k in 0..count {
            for c in 0..256 {
                worst = worst.max((got[k * 256 + c] - want[c * count + k]).abs());
            }
        }
        assert!(worst < 1e-5, "off by {worst}");
    }

    #[test]
    fn the_shipped_frame_graph_gives_what_tract_gives_with_its_convolutions_split_off() {
        for isa in super::super::kernel::paths_here() {
            super::super::kernel::with_isa(isa, split_off_once);
        }
    }

    fn split_off_once() {
        use super::super::frame_graph_check::{
            assert_close, chain_output, random_case, tract_outputs, SHIPPED_FRAME,
        };
        use tract_onnx::prelude::Framework;
        let batch = 3;
        let whole = tract_onnx::onnx()
            .proto_model_for_path(SHIPPED_FRAME)
            .unwrap();
        let mut rest = whole.clone();
        let g = rest.graph.as_mut().unwrap();
        let (chain, name) = ConvChain::split_off(g, Axis::Width, 32, 256).expect("Pool5..Conv8");
        assert_eq!(g.input[0].name, name);
        assert_eq!(g.node[0].op_type, "Flatten");
        let convs = chain
            .stages
            .iter()
            .filter(|s| matches!(s, Stage::Conv(_)))
            .count();
        assert_eq!((convs, chain.stages.len()), (3, 4));

        let (feats, state) = random_case(batch, &mut rng(5));
        let want = tract_outputs(&whole, &[batch, 256, 1, 32], &feats, &state);
        let mid = chain_output(&chain, &feats, batch);
        let got = tract_outputs(&rest, &[batch, 256, 1, 1], &mid, &state);
        assert_eq!(got.len(), 3, "rotation, expression, state");
        assert_close(&got, &want, 1e-5, "chain + tract's rest");
        // A graph that reads inside the chain keeps it.
        let mut peeking = whole.clone();
        let g = peeking.graph.as_mut().unwrap();
        let inside = g.node[2].output[0].clone();
        g.output.push(pb::ValueInfoProto {
            name: inside,
            ..Default::default()
        });
        let nodes = g.node.len();
        assert!(ConvChain::split_off(g, Axis::Width, 32, 256).is_none());
        assert_eq!(g.node.len(), nodes);
    }

    #[test]
    fn odd_or_hostile_attributes_are_no_chain_never_a_huge_size() {
        let mut rnd = rng(5);
        type Edit = fn(&mut pb::NodeProto, &mut pb::GraphProto);
        let edits: [(&str, Edit); 6] = [
            ("nothing (the control)", |_, _| {}),
            ("negative pads", |n, _| {
                n.attribute[2].ints = vec![-1, 0, -1, 0]
            }),
            ("pads past the kernel", |n, _| {
                n.attribute[2].ints = vec![3, 0, 3, 0]
            }),
            ("zero stride", |n, _| n.attribute[1].ints = vec![0, 1]),
            ("negative stride", |n, _| n.attribute[1].ints = vec![-2, 1]),
            ("a negative weight dimension", |_, g| {
                g.initializer[0].dims[2] = -3
            }),
        ];
        for (what, edit) in edits {
            let mut g = pb::GraphProto::default();
            g.input.push(pb::ValueInfoProto {
                name: "x".into(),
                ..Default::default()
            });
            let mut n = conv_node(&mut g, &mut rnd, "c1", "x", (1, 32, 3, 1, 1));
            edit(&mut n, &mut g);
            g.node.push(n);
            g.output.push(pb::ValueInfoProto {
                name: "c1".into(),
                ..Default::default()
            });
            let control = what.starts_with("nothing");
            assert_eq!(
                ConvChain::from_graph(&g, 1, 32).is_some(),
                control,
                "{what}: taken as a chain, or the control not"
            );
        }
    }
}
