//! What follows the frame graph's convolutions — its dense layers, the GRU and the two
//! heads — run on facestream's matrix kernel instead of tract, where the graph is made
//! only of what this runs.
//!
//! Why: after [`ConvChain::split_off`](super::conv_chain::ConvChain::split_off), tract
//! still ran this part, and at the small batches a loaded server forms (2 to 4 frames)
//! tract's per-call overhead outweighed half a million multiply-adds. Its 2 MB of
//! weights are read once per call either way; the kernel reads them once, at its
//! block-outer loop, and adds no planning or packing per call.
//!
//! The tail is interpreted from the graph, node by node, over rows of `[batch, width]`:
//! - `Gemm` (alpha = beta = 1, `transB`): a [`Conv::dense`] layer;
//! - `Tanh`, `Sigmoid`, `Relu`: element by element;
//! - `GRU` (forward, one layer, `linear_before_reset`, default activations, one step):
//!   two dense layers (input and recurrent) and the gates;
//! - `Flatten`, `Squeeze`, `Unsqueeze` (and the `Constant` axes they read): these only
//!   add or drop axes of extent 1 here, so a row is the same floats before and after.
//!
//! Anything else (an LSTM, a reshape that moves data) leaves the whole tail to tract.

use std::collections::HashMap;

use tract_onnx::pb;

use super::conv_chain::{self, floats, int, ConvChain};
use super::kernel::{self, Activation, Conv};

#[derive(Debug)]
enum Op {
    Dense {
        input: usize,
        output: usize,
        layer: Conv,
    },
    Activation {
        input: usize,
        output: usize,
        f: Activation,
    },
    /// ONNX GRU with `linear_before_reset`, gates `[z, r, h]`: `gx = W x + Wb`,
    /// `gh = R h + Rb`, `z = σ(gx_z + gh_z)`, `r = σ(gx_r + gh_r)`,
    /// `n = tanh(gx_h + r ⊙ gh_h)`, `h' = (1 - z) ⊙ n + z ⊙ h`.
    Gru {
        x: usize,
        h: usize,
        output: usize,
        hidden: usize,
        input_layer: Conv,
        recurrent_layer: Conv,
    },
}

/// A value of the tail: `batch` rows of `width` floats, `stride` apart (dense outputs are
/// padded to whole kernel blocks).
#[derive(Debug, Clone, Copy)]
struct Value {
    width: usize,
    stride: usize,
}

/// The frame graph from Conv8's output on; see the module docs.
#[derive(Debug)]
pub struct FrameTail {
    ops: Vec<Op>,
    values: Vec<Value>,
    /// Conv8's output, the tail's first input.
    input: usize,
    /// The recurrent state input, for recurrent models.
    state: Option<usize>,
    rotation: usize,
    expression: usize,
    state_out: Option<usize>,
}

/// Reused buffers, one per value (one set per worker).
#[derive(Debug, Default)]
pub struct TailScratch {
    values: Vec<Vec<f32>>,
    gates: (Vec<f32>, Vec<f32>),
}

impl FrameTail {
    /// Runs the dense layers and the GRU's products in bfloat16 where the CPU allows
    /// ([`Conv::use_bf16`]); activations, gates and the state stay in f32.
    pub fn use_bf16(&mut self) {
        for op in &mut self.ops {
            match op {
                Op::Dense { layer, .. } => layer.use_bf16(),
                Op::Gru {
                    input_layer,
                    recurrent_layer,
                    ..
                } => {
                    input_layer.use_bf16();
                    recurrent_layer.use_bf16();
                }
                Op::Activation { .. } => {}
            }
        }
    }

    /// The tail that all of `graph` is, when it is made only of what this runs: `inputs`
    /// are the features (`features` wide) and, for a recurrent model, the state
    /// (`state` wide); `outputs` are rotation, expression and, for a recurrent model, the
    /// new state, by name. None leaves the graph to tract.
    pub fn from_graph(
        graph: &pb::GraphProto,
        inputs: &[String],
        outputs: &[String],
        features: usize,
        state: usize,
    ) -> Option<Self> {
        if !ConvChain::supported() || inputs.len() != outputs.len() - 1 {
            return None;
        }
        let init: HashMap<&str, &pb::TensorProto> = graph
            .initializer
            .iter()
            .map(|t| (t.name.as_str(), t))
            .collect();
        let mut values = vec![Value {
            width: features,
            stride: features,
        }];
        let mut names: HashMap<String, usize> = HashMap::from([(inputs[0].clone(), 0)]);
        let state_value = match inputs.get(1) {
            Some(name) => {
                values.push(Value {
                    width: state,
                    stride: state,
                });
                names.insert(name.clone(), 1);
                Some(1)
            }
            None => None,
        };
        let mut constants = Vec::new();
        let mut ops = Vec::new();
        for node in &graph.node {
            let input = |k: usize| node.input.get(k).and_then(|n| names.get(n)).copied();
            match node.op_type.as_str() {
                "Constant" if node.output.len() == 1 => {
                    constants.push(node.output[0].clone());
                    continue;
                }
                "Flatten" | "Squeeze" | "Unsqueeze" => {
                    let axes_ok = node.input.get(1).is_none_or(|a| constants.contains(a));
                    let v = input(0)?;
                    if !axes_ok || node.input.len() > 2 || node.output.len() != 1 {
                        return None;
                    }
                    names.insert(node.output[0].clone(), v);
                    continue;
                }
                _ => {}
            }
            let new_value = |values: &mut Vec<Value>, width: usize, stride: usize| {
                values.push(Value { width, stride });
                values.len() - 1
            };
            match node.op_type.as_str() {
                "Gemm" => {
                    let x = input(0)?;
                    let w = init.get(node.input.get(1)?.as_str())?;
                    let bias = match node.input.get(2) {
                        Some(b) => floats(init.get(b.as_str())?)?,
                        None => vec![0.0; conv_chain::extent(*w.dims.first()?)?],
                    };
                    let attr = |name: &str| node.attribute.iter().find(|a| a.name == name);
                    let one = |name: &str| attr(name).is_none_or(|a| a.f == 1.0);
                    let (&[outputs, inputs], Value { width, stride }) = (&w.dims[..], values[x])
                    else {
                        return None;
                    };
                    let (outputs, inputs) =
                        (conv_chain::extent(outputs)?, conv_chain::extent(inputs)?);
                    let weights = floats(w)?;
                    if int(node, "transB") != Some(1)
                        || int(node, "transA").unwrap_or(0) != 0
                        || !one("alpha")
                        || !one("beta")
                        || inputs != width
                        || stride != width
                        || bias.len() != outputs
                        || weights.len() != outputs * inputs
                    {
                        return None;
                    }
                    let layer = Conv::dense(&weights, &bias, inputs, outputs);
                    let output = new_value(&mut values, outputs, layer.row());
                    ops.push(Op::Dense {
                        input: x,
                        output,
                        layer,
                    });
                    names.insert(node.output.first()?.clone(), output);
                }
                "Tanh" | "Sigmoid" | "Relu" => {
                    let x = input(0)?;
                    let f = match node.op_type.as_str() {
                        "Tanh" => Activation::Tanh,
                        "Sigmoid" => Activation::Sigmoid,
                        _ => Activation::Relu,
                    };
                    let Value { width, stride } = values[x];
                    let output = new_value(&mut values, width, stride);
                    ops.push(Op::Activation {
                        input: x,
                        output,
                        f,
                    });
                    names.insert(node.output.first()?.clone(), output);
                }
                "GRU" => {
                    let (x, h) = (input(0)?, input(5)?);
                    let hidden = conv_chain::extent(int(node, "hidden_size")?)?;
                    let plain = node.attribute.iter().all(|a| match a.name.as_str() {
                        "hidden_size" => true,
                        "linear_before_reset" => a.i == 1,
                        "direction" => a.s == b"forward",
                        "layout" => a.i == 0,
                        _ => false,
                    });
                    let no_lengths = node.input.get(4).is_none_or(|n| n.is_empty());
                    let (xw, hw) = (values[x], values[h]);
                    if int(node, "linear_before_reset") != Some(1)
                        || !plain
                        || !no_lengths
                        || xw.width != xw.stride
                        || hw.width != hidden
                        || hw.stride != hidden
                    {
                        return None;
                    }
                    let tensor = |k: usize| -> Option<Vec<f32>> {
                        floats(init.get(node.input.get(k)?.as_str())?)
                    };
                    let (w, r) = (tensor(1)?, tensor(2)?);
                    let b = match node.input.get(3).filter(|n| !n.is_empty()) {
                        Some(_) => tensor(3)?,
                        None => vec![0.0; 6 * hidden],
                    };
                    if w.len() != 3 * hidden * xw.width
                        || r.len() != 3 * hidden * hidden
                        || b.len() != 6 * hidden
                    {
                        return None;
                    }
                    let input_layer = Conv::dense(&w, &b[..3 * hidden], xw.width, 3 * hidden);
                    let recurrent_layer = Conv::dense(&r, &b[3 * hidden..], hidden, 3 * hidden);
                    if input_layer.row() != 3 * hidden {
                        return None;
                    }
                    let output = new_value(&mut values, hidden, hidden);
                    ops.push(Op::Gru {
                        x,
                        h,
                        output,
                        hidden,
                        input_layer,
                        recurrent_layer,
                    });
                    // Y ([1, 1, N, H]) and Y_h ([1, N, H]) are the same rows at one step.
                    for out in node.output.iter().filter(|o| !o.is_empty()) {
                        names.insert(out.clone(), output);
                    }
                }
                _ => return None,
            }
        }
        let value = |name: &String| names.get(name).copied();
        let (rotation, expression) = (value(&outputs[0])?, value(&outputs[1])?);
        let state_out = match outputs.get(2) {
            Some(name) => Some(value(name)?),
            None => None,
        };
        let wide = |v: Option<usize>, w: usize| v.is_none_or(|v| values[v].width == w);
        if !wide(state_out, state) || state_out.is_some() != state_value.is_some() {
            return None;
        }
        Some(Self {
            ops,
            values,
            input: 0,
            state: state_value,
            rotation,
            expression,
            state_out,
        })
    }

    /// Floats of rotation and of expression per frame.
    pub fn output_widths(&self) -> (usize, usize) {
        (
            self.values[self.rotation].width,
            self.values[self.expression].width,
        )
    }

    /// The tail on `count` frames: `features` holds Conv8's output row by row; `state`
    /// is read and replaced by the new state.
    pub fn run(
        &self,
        features: &[f32],
        state: &mut [f32],
        count: usize,
        rotation: &mut [f32],
        expression: &mut [f32],
        scratch: &mut TailScratch,
    ) {
        let buffers = &mut scratch.values;
        buffers.resize_with(self.values.len(), Vec::new);
        buffers[self.input].clear();
        buffers[self.input].extend_from_slice(features);
        if let Some(s) = self.state {
            buffers[s].clear();
            buffers[s].extend_from_slice(state);
        }
        for op in &self.ops {
            match op {
                Op::Dense {
                    input,
                    output,
                    layer,
                } => {
                    let (src, dst) = pair(buffers, *input, *output);
                    conv_chain::dense(layer, src, dst, count);
                }
                Op::Activation { input, output, f } => {
                    let (src, dst) = pair(buffers, *input, *output);
                    dst.clear();
                    dst.extend_from_slice(src);
                    kernel::activate(*f, dst);
                }
                Op::Gru {
                    x,
                    h,
                    output,
                    hidden,
                    input_layer,
                    recurrent_layer,
                } => {
                    let (gx, gh) = &mut scratch.gates;
                    conv_chain::dense(input_layer, &buffers[*x], gx, count);
                    conv_chain::dense(recurrent_layer, &buffers[*h], gh, count);
                    let (prev, next) = pair(buffers, *h, *output);
                    next.resize(count * hidden, 0.0);
                    let n3 = 3 * hidden;
                    for b in 0..count {
                        kernel::gru_gates(
                            &gx[b * n3..(b + 1) * n3],
                            &gh[b * n3..(b + 1) * n3],
                            &prev[b * hidden..(b + 1) * hidden],
                            &mut next[b * hidden..(b + 1) * hidden],
                        );
                    }
                }
            }
        }
        let take = |v: usize, out: &mut [f32]| {
            let Value { width, stride } = self.values[v];
            for (row, dst) in buffers[v]
                .chunks_exact(stride)
                .zip(out.chunks_exact_mut(width))
            {
                dst.copy_from_slice(&row[..width]);
            }
        };
        take(self.rotation, rotation);
        take(self.expression, expression);
        if let Some(v) = self.state_out {
            take(v, state);
        }
    }
}

/// Value `a` to read and value `b` to write (distinct: every op makes a new value).
fn pair(buffers: &mut [Vec<f32>], a: usize, b: usize) -> (&[f32], &mut Vec<f32>) {
    assert_ne!(a, b, bug!("an op writes its own input"));
    if a < b {
        let (lo, hi) = buffers.split_at_mut(b);
        (&lo[a], &mut hi[0])
    } else {
        let (lo, hi) = buffers.split_at_mut(a);
        (&hi[0], &mut lo[b])
    }
}

#[cfg(test)]
mod tests {
    use super::super::conv_chain::Axis;
    use super::super::frame_graph_check::{
        assert_close, chain_output, random_case, rng, tract_outputs, SHIPPED_FRAME,
    };
    use super::*;
    use tract_onnx::prelude::Framework;

    fn shipped() -> pb::ModelProto {
        tract_onnx::onnx()
            .proto_model_for_path(SHIPPED_FRAME)
            .unwrap()
    }

    fn names(g: &pb::GraphProto) -> (Vec<String>, Vec<String>) {
        (
            g.input.iter().map(|i| i.name.clone()).collect(),
            g.output.iter().map(|o| o.name.clone()).collect(),
        )
    }

    /// Chain and tail together give what tract gives for the whole shipped frame graph,
    /// at batches that fill no tile, one tile and more than one.
    #[test]
    fn the_shipped_frame_graph_runs_whole_on_the_kernel_as_tract_runs_it() {
        for isa in super::super::kernel::paths_here() {
            super::super::kernel::with_isa(
                isa,
                the_shipped_frame_graph_runs_whole_on_the_kernel_as_tract_runs_it_once,
            );
        }
    }

    fn the_shipped_frame_graph_runs_whole_on_the_kernel_as_tract_runs_it_once() {
        let whole = shipped();
        let mut rest = whole.clone();
        let g = rest.graph.as_mut().unwrap();
        let (chain, _) = ConvChain::split_off(g, Axis::Width, 32, 256).unwrap();
        let (inputs, outputs) = names(g);
        let tail = FrameTail::from_graph(g, &inputs, &outputs, 256, 256).expect("a GRU tail");
        assert_eq!(tail.output_widths(), (3, 46));
        let mut rnd = rng(11);
        for batch in [1usize, 3, 17] {
            let (feats, state) = random_case(batch, &mut rnd);
            let want = tract_outputs(&whole, &[batch, 256, 1, 32], &feats, &state);
            let mid = chain_output(&chain, &feats, batch);
            let (mut rot, mut expr, mut st) =
                (vec![0.0; batch * 3], vec![0.0; batch * 46], state.clone());
            tail.run(
                &mid,
                &mut st,
                batch,
                &mut rot,
                &mut expr,
                &mut TailScratch::default(),
            );
            assert_close(&[rot, expr, st], &want, 1e-5, &format!("batch {batch}"));
        }
    }

    /// What the tail does not run leaves the whole tail to tract.
    #[test]
    fn a_tail_with_anything_else_is_refused() {
        let mut rest = shipped();
        let g = rest.graph.as_mut().unwrap();
        ConvChain::split_off(g, Axis::Width, 32, 256).unwrap();
        let (inputs, outputs) = names(g);
        let refused = |edit: &dyn Fn(&mut pb::GraphProto)| {
            let mut g = g.clone();
            edit(&mut g);
            FrameTail::from_graph(&g, &inputs, &outputs, 256, 256).is_none()
        };
        assert!(!refused(&|_| {}), "the shipped tail itself");
        let op = |name: &'static str, to: &'static str| {
            move |g: &mut pb::GraphProto| {
                let n = g.node.iter_mut().find(|n| n.op_type == name).unwrap();
                n.op_type = to.into();
            }
        };
        assert!(refused(&op("Tanh", "Softplus")), "an unknown activation");
        assert!(
            refused(&op("Flatten", "Transpose")),
            "an op that moves data"
        );
        assert!(
            refused(&|g| {
                let gru = g.node.iter_mut().find(|n| n.op_type == "GRU").unwrap();
                let lbr = gru
                    .attribute
                    .iter_mut()
                    .find(|a| a.name == "linear_before_reset");
                lbr.unwrap().i = 0;
            }),
            "a GRU that resets before its linear map"
        );
        assert!(
            refused(&|g| {
                let gemm = g.node.iter_mut().find(|n| n.op_type == "Gemm").unwrap();
                gemm.attribute.retain(|a| a.name != "transB");
            }),
            "a Gemm whose weights are not transposed"
        );
        // A model without state but asked for one.
        assert!(FrameTail::from_graph(g, &inputs[..1], &outputs[..2], 256, 256).is_none());
    }
}
