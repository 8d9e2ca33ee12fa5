//! The column graph's first stage — Conv1 (one input channel) + ReLU + its 2x1 max-pool —
//! run by facestream instead of tract.
//!
//! Why: Conv1 is about 2% of the column graph's multiply-adds but tract spends a large
//! share of the graph's time on it, because a convolution over one input channel becomes
//! im2col plus a matrix product with an inner dimension of 3. Here the spectrogram
//! columns already sit side by side (`[128 bins][K columns]`), so each output row is
//! three multiply-adds over K contiguous floats: a loop the compiler vectorises.
//!
//! [`FirstConv::split_off`] recognises the stage in a column graph's protobuf (BN is
//! already folded into the convolution by the export) and removes it, so tract plans the
//! rest from the pool's output. A graph that does not start this way is left alone.

use tract_onnx::pb;

/// Conv(1 -> C, kernel (k,1), stride (s,1), padding (p,0)) + ReLU + MaxPool((2,1),(2,1)).
#[derive(Debug, Clone)]
pub struct FirstConv {
    channels: usize,
    kernel: usize,
    stride: usize,
    pad: usize,
    /// `channels x kernel`.
    weights: Vec<f32>,
    bias: Vec<f32>,
    /// Frequency positions out of the convolution; the pool halves them (floor).
    conv_positions: usize,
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
    if t.raw_data.len() % 4 != 0 {
        return None;
    }
    Some(
        t.raw_data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
    )
}

impl FirstConv {
    /// When `graph` starts with the stage on its input of `bins` frequency bins, takes
    /// it out (the graph's input becomes the pool's output, `[N, C, positions/2, K]`) and
    /// returns it; otherwise leaves `graph` as it is and returns None.
    pub fn split_off(graph: &mut pb::GraphProto, bins: usize) -> Option<Self> {
        let (conv, relu, pool) = match graph.node.get(0..3) {
            Some([c, r, p]) => (c, r, p),
            _ => return None,
        };
        let input = graph.input.first()?.name.clone();
        if conv.op_type != "Conv"
            || conv.input.first() != Some(&input)
            || relu.op_type != "Relu"
            || relu.input.first() != conv.output.first()
            || pool.op_type != "MaxPool"
            || pool.input.first() != relu.output.first()
        {
            return None;
        }
        // Nothing else may read the convolution's, the ReLU's or the graph's input.
        let private = [&input, &conv.output[0], &relu.output[0]];
        if graph.node[3..]
            .iter()
            .any(|n| n.input.iter().any(|i| private.contains(&i)))
        {
            return None;
        }
        let init = |name: &String| graph.initializer.iter().find(|t| &t.name == name);
        let w = init(conv.input.get(1)?)?;
        let [channels, 1, kernel, 1] = w.dims[..] else {
            return None;
        };
        let (channels, kernel) = (channels as usize, kernel as usize);
        let weights = floats(w)?;
        let bias = match conv.input.get(2).filter(|b| !b.is_empty()) {
            Some(b) => floats(init(b)?)?,
            None => vec![0.0; channels],
        };
        let strides = ints(conv, "strides").unwrap_or(vec![1, 1]);
        let pads = ints(conv, "pads").unwrap_or(vec![0, 0, 0, 0]);
        let dilations = ints(conv, "dilations").unwrap_or(vec![1, 1]);
        if weights.len() != channels * kernel
            || bias.len() != channels
            || int(conv, "group").unwrap_or(1) != 1
            || dilations != [1, 1]
            || strides.len() != 2
            || strides[1] != 1
            || pads.len() != 4
            || pads[0] != pads[2]
            || pads[1] != 0
            || pads[3] != 0
            || ints(pool, "kernel_shape")? != [2, 1]
            || ints(pool, "strides").unwrap_or(vec![1, 1]) != [2, 1]
            || ints(pool, "pads").is_some_and(|p| p.iter().any(|v| *v != 0))
            || ints(pool, "dilations").is_some_and(|d| d != [1, 1])
            || int(pool, "ceil_mode").unwrap_or(0) != 0
            || pool.output.len() != 1
        {
            return None;
        }
        let (stride, pad) = (strides[0] as usize, pads[0] as usize);
        let span = (bins + 2 * pad).checked_sub(kernel)?;
        let stage = FirstConv {
            channels,
            kernel,
            stride,
            pad,
            weights,
            bias,
            conv_positions: span / stride + 1,
        };
        let pooled_name = pool.output[0].clone();
        graph.node.drain(0..3);
        let first = &mut graph.input[0];
        first.name = pooled_name;
        // The caller sets the shape; the element type stays float.
        if let Some(pb::type_proto::Value::TensorType(t)) =
            first.r#type.as_mut().and_then(|t| t.value.as_mut())
        {
            t.shape = None;
        }
        Some(stage)
    }

    /// The stage's output for K columns: `[1, C, positions / 2, K]`.
    pub fn output_shape(&self, columns: usize) -> [usize; 4] {
        [1, self.channels, self.conv_positions / 2, columns]
    }

    /// `input` is `bins x columns` (frequency-major, the columns side by side); `out`
    /// gets `C x positions/2 x columns`.
    pub fn run(&self, input: &[f32], columns: usize, out: &mut [f32]) {
        let bins = input.len() / columns;
        let pooled = self.conv_positions / 2;
        assert_eq!(
            input.len(),
            bins * columns,
            "first conv input; this is a bug"
        );
        assert_eq!(
            out.len(),
            self.channels * pooled * columns,
            "first conv output; this is a bug"
        );
        let row = |f: isize| -> Option<&[f32]> {
            (f >= 0 && (f as usize) < bins)
                .then(|| &input[f as usize * columns..(f as usize + 1) * columns])
        };
        for (c, out_c) in out.chunks_exact_mut(pooled * columns).enumerate() {
            let w = &self.weights[c * self.kernel..(c + 1) * self.kernel];
            for (q, dst) in out_c.chunks_exact_mut(columns).enumerate() {
                // Two convolution positions per pooled one: the first written straight
                // into `dst`, the second folded in with max, then ReLU (max and ReLU
                // commute).
                for half in 0..2 {
                    let p = 2 * q + half;
                    let origin = (p * self.stride) as isize - self.pad as isize;
                    let mut acc = [0.0f32; 64];
                    for start in (0..columns).step_by(64) {
                        let n = (columns - start).min(64);
                        let acc = &mut acc[..n];
                        acc.fill(self.bias[c]);
                        for (j, wj) in w.iter().enumerate() {
                            if let Some(r) = row(origin + j as isize) {
                                for (a, x) in acc.iter_mut().zip(&r[start..start + n]) {
                                    *a += wj * x;
                                }
                            }
                        }
                        let d = &mut dst[start..start + n];
                        if half == 0 {
                            d.copy_from_slice(acc);
                        } else {
                            for (d, a) in d.iter_mut().zip(acc.iter()) {
                                *d = d.max(*a).max(0.0);
                            }
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The stage computed the slow, obvious way: per column, per channel, per position.
    fn reference(s: &FirstConv, input: &[f32], columns: usize) -> Vec<f32> {
        let bins = input.len() / columns;
        let pooled = s.conv_positions / 2;
        let mut out = vec![0.0; s.channels * pooled * columns];
        for k in 0..columns {
            for c in 0..s.channels {
                let conv = |p: usize| {
                    let mut v = s.bias[c];
                    for j in 0..s.kernel {
                        let f = (p * s.stride + j) as isize - s.pad as isize;
                        if f >= 0 && (f as usize) < bins {
                            v += s.weights[c * s.kernel + j] * input[f as usize * columns + k];
                        }
                    }
                    v.max(0.0)
                };
                for q in 0..pooled {
                    out[(c * pooled + q) * columns + k] = conv(2 * q).max(conv(2 * q + 1));
                }
            }
        }
        out
    }

    #[test]
    fn the_shipped_column_graph_starts_with_the_stage() {
        use tract_onnx::prelude::Framework;
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/default/column.onnx");
        let mut proto = tract_onnx::onnx().proto_model_for_path(path).unwrap();
        let g = proto.graph.as_mut().unwrap();
        let nodes = g.node.len();
        let stage = FirstConv::split_off(g, 128).expect("Conv1 + ReLU + pool recognised");
        assert_eq!(stage.output_shape(12), [1, 64, 32, 12]);
        assert_eq!(g.node.len(), nodes - 3);
        assert_eq!(g.input[0].name, "/layers/layers.1/MaxPool_output_0");
        // A second pass finds Conv2, whose input has 64 channels: not this stage.
        assert!(FirstConv::split_off(g, 32).is_none());
    }

    #[test]
    fn matches_the_plain_definition_at_any_column_count() {
        let mut seed = 7u32;
        let mut rnd = move || {
            seed = seed.wrapping_mul(1664525).wrapping_add(1013904223);
            (seed >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        };
        let stage = FirstConv {
            channels: 5,
            kernel: 3,
            stride: 2,
            pad: 1,
            weights: (0..15).map(|_| rnd()).collect(),
            bias: (0..5).map(|_| rnd()).collect(),
            conv_positions: (128 + 2 - 3) / 2 + 1,
        };
        for columns in [1, 12, 63, 64, 65, 200] {
            let input: Vec<f32> = (0..128 * columns).map(|_| rnd()).collect();
            let mut out = vec![f32::NAN; 5 * 32 * columns];
            stage.run(&input, columns, &mut out);
            let want = reference(&stage, &input, columns);
            let worst = out
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(worst < 1e-6, "{columns} columns: off by {worst}");
        }
    }
}
