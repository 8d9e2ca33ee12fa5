//! The column graph — Conv1..Conv5 with their ReLUs and pools — run by facestream's own
//! matrix kernel instead of tract, on CPUs with AVX-512F.
//!
//! Why: these convolutions are 70% of a frame's multiply-adds, and tract reaches about a
//! quarter of this CPU's peak on them (im2col, then tiles it picks for skinny shapes),
//! onnxruntime about three quarters. Every kernel is `(k,1)` over frequency, so each
//! column is an independent 1-D signal, and the whole graph is one matrix product per
//! layer once the data is laid out for it:
//!
//! - activations are `[column][position][channel]`, channels innermost, with the zero
//!   padding a layer reads stored around each column's positions. An output position then
//!   reads `kernel x channels` contiguous floats: the product's right-hand column, in
//!   place, with no im2col copy;
//! - the product runs over all columns at once (N = columns x positions), so batching
//!   sessions widens it rather than multiplying small calls;
//! - weights are packed once at load in the order the kernel streams them, 32 output
//!   channels (two AVX-512 registers) per block; the kernel keeps a 32x12 block of
//!   outputs in 24 registers and adds bias and ReLU as it stores them.
//!
//! [`ConvChain::from_graph`] accepts a column graph only when it is exactly such a chain
//! (BN folded into the convolutions by the export; Conv, optional ReLU, optional 2x1
//! max-pool, repeated) ending in `[N,256,1,K]`; anything else stays with tract.

// The kernel is AVX-512 intrinsics on raw pointers; the only unsafe code in the crate
// outside the bench's peak loop, and every block says why its reads stay in bounds.
#![allow(unsafe_code)]

use tract_onnx::pb;

/// Output channels per weight block: two 16-float registers.
const BLOCK: usize = 32;
/// Outputs (column, position pairs) per kernel call.
const TILE: usize = 12;
/// Columns taken through the whole chain at a time: Conv1's output for 32 columns is
/// 512 KiB, which stays in this CPU's L2; 384 at once ran 12% slower per column.
const CHUNK: usize = 32;

#[derive(Debug)]
struct Conv {
    inputs: usize,
    outputs: usize,
    kernel: usize,
    stride: usize,
    pad: usize,
    relu: bool,
    /// `[outputs/32][kernel*inputs][32]`: block `b`, row `j*inputs + i`, lane `m` is the
    /// weight from input channel `i` at tap `j` to output channel `32b + m`.
    packed: Vec<f32>,
    bias: Vec<f32>,
}

#[derive(Debug)]
enum Stage {
    Conv(Conv),
    /// Max over positions `2q` and `2q+1` (kernel 2, stride 2, floor).
    Pool,
}

/// Positions, channels and stored padding of one activation buffer.
#[derive(Debug, Clone, Copy)]
struct Shape {
    positions: usize,
    channels: usize,
    /// Zero positions stored before and after each column's, for the next convolution.
    lead: usize,
    trail: usize,
}

impl Shape {
    fn stored(&self) -> usize {
        self.lead + self.positions + self.trail
    }
    /// Floats per column.
    fn column(&self) -> usize {
        self.stored() * self.channels
    }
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

fn ints(node: &pb::NodeProto, name: &str) -> Option<Vec<i64>> {
    node.attribute
        .iter()
        .find(|a| a.name == name)
        .map(|a| a.ints.clone())
}

fn int(node: &pb::NodeProto, name: &str) -> Option<i64> {
    node.attribute.iter().find(|a| a.name == name).map(|a| a.i)
}

fn floats(t: &pb::TensorProto) -> Option<Vec<f32>> {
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

/// A `(k,1)` convolution node with its weights, if it is one this chain runs.
fn conv_of(graph: &pb::GraphProto, node: &pb::NodeProto, inputs: usize) -> Option<Conv> {
    let init = |name: &String| graph.initializer.iter().find(|t| &t.name == name);
    let w = init(node.input.get(1)?)?;
    let [outputs, cin, kernel, 1] = w.dims[..] else {
        return None;
    };
    let (outputs, kernel) = (outputs as usize, kernel as usize);
    let weights = floats(w)?;
    let bias = match node.input.get(2).filter(|b| !b.is_empty()) {
        Some(b) => floats(init(b)?)?,
        None => vec![0.0; outputs],
    };
    let strides = ints(node, "strides").unwrap_or(vec![1, 1]);
    let pads = ints(node, "pads").unwrap_or(vec![0, 0, 0, 0]);
    let dilations = ints(node, "dilations").unwrap_or(vec![1, 1]);
    if cin as usize != inputs
        || outputs % BLOCK != 0
        || weights.len() != outputs * inputs * kernel
        || bias.len() != outputs
        || int(node, "group").unwrap_or(1) != 1
        || dilations != [1, 1]
        || strides.len() != 2
        || strides[0] < 1
        || strides[1] != 1
        || pads.len() != 4
        || pads[0] != pads[2]
        || pads[1] != 0
        || pads[3] != 0
        || ints(node, "kernel_shape").is_some_and(|k| k != [kernel as i64, 1])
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
        stride: strides[0] as usize,
        pad: pads[0] as usize,
        relu: false,
        packed,
        bias,
    })
}

fn is_pair_pool(node: &pb::NodeProto) -> bool {
    ints(node, "kernel_shape").as_deref() == Some(&[2, 1])
        && ints(node, "strides").unwrap_or(vec![1, 1]) == [2, 1]
        && !ints(node, "pads").is_some_and(|p| p.iter().any(|v| *v != 0))
        && ints(node, "dilations").is_none_or(|d| d == [1, 1])
        && int(node, "ceil_mode").unwrap_or(0) == 0
}

impl ConvChain {
    /// True where the kernel can run: the chain is only offered on such CPUs.
    pub fn supported() -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            std::arch::is_x86_feature_detected!("avx512f")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    }

    /// The chain that `graph` is, on columns of `bins` frequency bins, when it is one
    /// ending in `channels` features at one position; None leaves the graph to tract.
    pub fn from_graph(graph: &pb::GraphProto, bins: usize, channels: usize) -> Option<Self> {
        let mut current = graph.input.first()?.name.clone();
        let mut stages = Vec::new();
        let mut shapes = vec![Shape {
            positions: bins,
            channels: 1,
            lead: 0,
            trail: 0,
        }];
        for node in &graph.node {
            if node.input.first() != Some(&current) || node.output.len() != 1 {
                return None;
            }
            let here = *shapes.last()?;
            match node.op_type.as_str() {
                "Conv" => {
                    let conv = conv_of(graph, node, here.channels)?;
                    let span = (here.positions + 2 * conv.pad).checked_sub(conv.kernel)?;
                    let positions = span / conv.stride + 1;
                    // The input keeps the padding this convolution reads.
                    let last = *shapes.last()?;
                    let reach = (positions - 1) * conv.stride + conv.kernel;
                    *shapes.last_mut()? = Shape {
                        lead: conv.pad,
                        trail: reach.saturating_sub(conv.pad + last.positions),
                        ..last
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
                    _ => return None,
                },
                "MaxPool" if is_pair_pool(node) && here.positions >= 2 => {
                    shapes.push(Shape {
                        positions: here.positions / 2,
                        ..here
                    });
                    stages.push(Stage::Pool);
                }
                _ => return None,
            }
            current = node.output[0].clone();
        }
        let out = shapes.last()?;
        let is_output = graph.output.len() == 1 && graph.output[0].name == current;
        (is_output && out.positions == 1 && out.channels == channels && !stages.is_empty())
            .then_some(Self { stages, shapes })
    }

    /// Features of `count` columns: `input` is `count x bins` (one column after
    /// another), `out` gets `count x channels` the same way.
    pub fn run(&self, input: &[f32], count: usize, out: &mut [f32], scratch: &mut ChainScratch) {
        let first = self.shapes[0];
        let last = *self.shapes.last().expect("a chain has shapes");
        assert_eq!(
            input.len(),
            count * first.positions,
            "chain input; this is a bug"
        );
        assert_eq!(
            out.len(),
            count * last.channels,
            "chain output; this is a bug"
        );
        assert!(
            Self::supported(),
            "conv chain without AVX-512F; this is a bug"
        );
        let (bins, channels) = (first.positions, last.channels);
        for (cols, feats) in input
            .chunks(CHUNK * bins)
            .zip(out.chunks_mut(CHUNK * channels))
        {
            self.run_chunk(cols, cols.len() / bins, feats, scratch);
        }
    }

    fn run_chunk(&self, input: &[f32], count: usize, out: &mut [f32], scratch: &mut ChainScratch) {
        let (first, last) = (
            self.shapes[0],
            *self.shapes.last().expect("a chain has shapes"),
        );
        let (mut src, mut dst) = (&mut scratch.a, &mut scratch.b);
        place(src, first, count, |k| {
            &input[k * first.positions..(k + 1) * first.positions]
        });
        for (i, stage) in self.stages.iter().enumerate() {
            let (from, to) = (self.shapes[i], self.shapes[i + 1]);
            dst.clear();
            dst.resize(count * to.column(), 0.0);
            match stage {
                Stage::Conv(c) => {
                    // SAFETY: `supported()` was checked above; the buffers have the
                    // sizes `from` and `to` describe for `count` columns.
                    #[cfg(target_arch = "x86_64")]
                    unsafe {
                        conv_avx512(c, src, from, dst, to, count)
                    }
                }
                Stage::Pool => pool(src, from, dst, to, count),
            }
            std::mem::swap(&mut src, &mut dst);
        }
        out.copy_from_slice(&src[..count * last.channels]);
    }
}

/// Writes each column's values into `buf` with `shape`'s zero padding around them.
fn place<'a>(buf: &mut Vec<f32>, shape: Shape, count: usize, column: impl Fn(usize) -> &'a [f32]) {
    buf.clear();
    buf.resize(count * shape.column(), 0.0);
    for k in 0..count {
        let start = k * shape.column() + shape.lead * shape.channels;
        buf[start..start + shape.positions * shape.channels].copy_from_slice(column(k));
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

/// One convolution over all columns: output `n = column * positions + p` reads the
/// `kernel * inputs` floats from stored position `p * stride` of its column.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn conv_avx512(
    c: &Conv,
    src: &[f32],
    from: Shape,
    dst: &mut [f32],
    to: Shape,
    count: usize,
) {
    let depth = c.kernel * c.inputs;
    let total = count * to.positions;
    let source = |n: usize| -> usize {
        let (k, p) = (n / to.positions, n % to.positions);
        k * from.column() + p * c.stride * c.inputs
    };
    let target = |n: usize| -> usize {
        let (k, p) = (n / to.positions, n % to.positions);
        k * to.column() + (to.lead + p) * c.outputs
    };
    // Every read stays inside `src`: the stored padding covers the kernel's reach.
    debug_assert!(total == 0 || source(total - 1) + depth <= src.len());
    let mut n = 0;
    while n < total {
        let valid = (total - n).min(TILE);
        let mut b = [src.as_ptr(); TILE];
        let mut d = [0usize; TILE];
        for i in 0..TILE {
            // A short tile repeats its last output; only `valid` are stored.
            let m = n + i.min(valid - 1);
            b[i] = src.as_ptr().add(source(m));
            d[i] = target(m);
        }
        for block in 0..c.outputs / BLOCK {
            let a = c.packed.as_ptr().add(block * depth * BLOCK);
            let bias = c.bias.as_ptr().add(block * BLOCK);
            let out = dst.as_mut_ptr().add(block * BLOCK);
            tile(depth, a, &b, bias, c.relu, out, &d[..valid]);
        }
        n += TILE;
    }
}

/// A 32x12 block of outputs: `a` is the packed weight block, `b` the 12 right-hand
/// columns; output `i` goes to `out + d[i]` (32 channels) for the `d` given.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn tile(
    depth: usize,
    a: *const f32,
    b: &[*const f32; TILE],
    bias: *const f32,
    relu: bool,
    out: *mut f32,
    d: &[usize],
) {
    use std::arch::x86_64::*;
    let mut lo = [_mm512_setzero_ps(); TILE];
    let mut hi = [_mm512_setzero_ps(); TILE];
    // Pointers advance rather than being recomputed, so the loop carries no
    // multiplications (and no overflow checks in test builds).
    let mut a = a;
    let mut b = *b;
    for _ in 0..depth {
        let a0 = _mm512_loadu_ps(a);
        let a1 = _mm512_loadu_ps(a.add(16));
        a = a.add(BLOCK);
        for i in 0..TILE {
            let x = _mm512_set1_ps(*b[i]);
            b[i] = b[i].add(1);
            lo[i] = _mm512_fmadd_ps(a0, x, lo[i]);
            hi[i] = _mm512_fmadd_ps(a1, x, hi[i]);
        }
    }
    let (b0, b1) = (_mm512_loadu_ps(bias), _mm512_loadu_ps(bias.add(16)));
    let floor = if relu {
        _mm512_setzero_ps()
    } else {
        _mm512_set1_ps(f32::NEG_INFINITY)
    };
    for (i, &at) in d.iter().enumerate() {
        _mm512_storeu_ps(out.add(at), _mm512_max_ps(_mm512_add_ps(lo[i], b0), floor));
        _mm512_storeu_ps(
            out.add(at + 16),
            _mm512_max_ps(_mm512_add_ps(hi[i], b1), floor),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rng(mut seed: u32) -> impl FnMut() -> f32 {
        move || {
            seed = seed.wrapping_mul(1664525).wrapping_add(1013904223);
            (seed >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        }
    }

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
        if !ConvChain::supported() {
            eprintln!("skipped: no AVX-512F here, the chain is never used");
            return;
        }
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
        let convs = chain
            .stages
            .iter()
            .filter(|s| matches!(s, Stage::Conv(_)))
            .count();
        let pools = chain.stages.len() - convs;
        assert_eq!((convs, pools), (5, 2));
        let positions: Vec<usize> = chain.shapes.iter().map(|s| s.positions).collect();
        assert_eq!(positions, [128, 64, 32, 16, 8, 4, 2, 1]);
    }

    #[test]
    fn the_shipped_column_graph_gives_what_tract_gives() {
        use tract_onnx::prelude::*;
        if !ConvChain::supported() {
            eprintln!("skipped: no AVX-512F here, the chain is never used");
            return;
        }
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
}
