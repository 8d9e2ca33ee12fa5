//! Test support: the shipped frame graph run whole by tract, the reference that the
//! kernel's chain and tail are held to.

use tract_onnx::prelude::*;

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

/// Windows `[batch, 256, 1, 32]` as the chain takes them: column by column.
pub fn by_column(features: &[f32], batch: usize) -> Vec<f32> {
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
