//! Test support: the shipped frame graph run whole by tract, the reference that the
//! kernel's chain and tail are held to.

use tract_onnx::prelude::*;

use super::conv_chain::{ChainScratch, ConvChain};

/// The default model's frame graph.
pub const SHIPPED_FRAME: &str =
    concat!(env!("CARGO_MANIFEST_DIR"), "/../models/default/frame.onnx");

/// `proto` planned by tract for a first input of `first` and a `[batch, 256]` state, run
/// on `input` and `state`: every output, flattened.
pub fn tract_outputs(
    proto: &tract_onnx::pb::ModelProto,
    first: &[usize],
    input: &[f32],
    state: &[f32],
) -> Vec<Vec<f32>> {
    let batch = first[0];
    let plan = tract_onnx::onnx()
        .model_for_proto_model(proto)
        .unwrap()
        .with_input_fact(0, f32::fact(first).into())
        .unwrap()
        .with_input_fact(1, f32::fact([batch, 256]).into())
        .unwrap()
        .into_optimized()
        .unwrap()
        .into_runnable()
        .unwrap();
    plan.run(tvec![
        Tensor::from_shape(first, input).unwrap().into_tvalue(),
        Tensor::from_shape(&[batch, 256], state)
            .unwrap()
            .into_tvalue(),
    ])
    .unwrap()
    .iter()
    .map(|t| {
        t.try_as_plain_ram()
            .unwrap()
            .as_slice::<f32>()
            .unwrap()
            .to_vec()
    })
    .collect()
}

/// Uniform floats in [-0.5, 0.5), the same from a seed every run.
pub fn rng(mut seed: u32) -> impl FnMut() -> f32 {
    move || {
        seed = seed.wrapping_mul(1664525).wrapping_add(1013904223);
        (seed >> 8) as f32 / (1u32 << 24) as f32 - 0.5
    }
}

/// `batch` random windows `[batch, 256, 1, 32]` of features as Conv5 gives them (after a
/// ReLU, so non-negative), then `batch` random states.
pub fn random_case(batch: usize, rnd: &mut impl FnMut() -> f32) -> (Vec<f32>, Vec<f32>) {
    let features = (0..batch * 256 * 32).map(|_| rnd() + 0.5).collect();
    let state = (0..batch * 256).map(|_| rnd()).collect();
    (features, state)
}

/// `chain` on windows `[batch, 256, 1, 32]`: Conv8's output, `[batch, 256]`.
pub fn chain_output(chain: &ConvChain, features: &[f32], batch: usize) -> Vec<f32> {
    let mut out = vec![0.0; batch * 256];
    chain.run(
        &by_column(features, batch),
        batch,
        &mut out,
        &mut ChainScratch::default(),
    );
    out
}

/// Windows `[batch, 256, 1, 32]` as the chain takes them: column by column.
fn by_column(features: &[f32], batch: usize) -> Vec<f32> {
    let mut out = vec![0.0; features.len()];
    for b in 0..batch {
        for c in 0..256 {
            for t in 0..32 {
                out[(b * 32 + t) * 256 + c] = features[(b * 256 + c) * 32 + t];
            }
        }
    }
    out
}

/// Largest absolute difference, output by output, within `tolerance`.
pub fn assert_close(got: &[Vec<f32>], want: &[Vec<f32>], tolerance: f32, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: outputs");
    for (k, (g, w)) in got.iter().zip(want).enumerate() {
        assert_eq!(g.len(), w.len(), "{what}: output {k} length");
        let worst = g
            .iter()
            .zip(w)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < tolerance, "{what}: output {k} off by {worst}");
    }
}
