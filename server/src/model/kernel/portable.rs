//! The kernel in safe, portable Rust: what runs where neither AVX-512F nor AVX2+FMA
//! does (aarch64 among them), and the reference the SIMD paths are tested against.
//!
//! The loops are written on fixed-size arrays of one weight block (32 output channels),
//! so that the compiler vectorises them with whatever the target has (NEON on aarch64,
//! SSE2 on any x86-64) without a line of `unsafe`. The same functions, inlined into a
//! `#[target_feature]` function of [`super::simd`], are also the AVX2 path's activations
//! and GRU gates, where they compile to 8-lane code.

use super::{sigmoid_approx, tanh_approx, Activation, Conv, Shape, BLOCK};

/// Outputs per tile: four 32-channel accumulators stay in registers on NEON (32 of them)
/// and are cheap to spill elsewhere; each weight row read serves four outputs.
const TILE: usize = 4;

/// See [`super::conv`]; the caller has checked the layouts (`check_conv`), and every
/// access here is bounds-checked again.
pub(super) fn conv(c: &Conv, src: &[f32], from: Shape, dst: &mut [f32], to: Shape, count: usize) {
    let depth = c.kernel * c.inputs;
    let total = count * to.positions;
    let source =
        |n: usize| (n / to.positions) * from.column() + (n % to.positions) * c.stride * c.inputs;
    let target =
        |n: usize| (n / to.positions) * to.column() + (to.lead + n % to.positions) * c.outputs;
    for block in 0..c.outputs / BLOCK {
        let weights = &c.packed[block * depth * BLOCK..(block + 1) * depth * BLOCK];
        let bias: &[f32; BLOCK] = c.bias[block * BLOCK..(block + 1) * BLOCK]
            .try_into()
            .expect(bug!("a bias block is 32 floats"));
        let mut n = 0;
        while n < total {
            let valid = (total - n).min(TILE);
            let mut acc = [[0.0f32; BLOCK]; TILE];
            let inputs: [&[f32]; TILE] = std::array::from_fn(|i| {
                let s = source(n + i.min(valid - 1));
                &src[s..s + depth]
            });
            for (j, row) in weights.chunks_exact(BLOCK).enumerate() {
                let row: &[f32; BLOCK] = row.try_into().expect(bug!("a weight row is 32 floats"));
                for (a, x) in acc.iter_mut().zip(inputs.iter()) {
                    let x = x[j];
                    for m in 0..BLOCK {
                        a[m] += row[m] * x;
                    }
                }
            }
            for (i, a) in acc.iter().enumerate().take(valid) {
                let at = target(n + i) + block * BLOCK;
                let out: &mut [f32; BLOCK] = (&mut dst[at..at + BLOCK])
                    .try_into()
                    .expect(bug!("an output block is 32 floats"));
                for m in 0..BLOCK {
                    let v = a[m] + bias[m];
                    out[m] = if c.relu { v.max(0.0) } else { v };
                }
            }
            n += valid;
        }
    }
}

/// See [`super::narrow_conv_pool`]: one input channel, then the 2-wide max-pool.
#[inline(always)]
pub(super) fn narrow_conv_pool(
    c: &Conv,
    src: &[f32],
    from: Shape,
    dst: &mut [f32],
    to: Shape,
    count: usize,
) {
    for block in 0..c.outputs / BLOCK {
        let weights = &c.packed[block * c.kernel * BLOCK..(block + 1) * c.kernel * BLOCK];
        let bias: &[f32; BLOCK] = c.bias[block * BLOCK..(block + 1) * BLOCK]
            .try_into()
            .expect(bug!("a bias block is 32 floats"));
        for seq in 0..count {
            let column = &src[seq * from.column()..];
            for q in 0..to.positions {
                let mut best = [if c.relu { 0.0 } else { f32::NEG_INFINITY }; BLOCK];
                for p in [2 * q, 2 * q + 1] {
                    let mut acc = *bias;
                    for (j, row) in weights.chunks_exact(BLOCK).enumerate() {
                        let x = column[p * c.stride + j];
                        for m in 0..BLOCK {
                            acc[m] += row[m] * x;
                        }
                    }
                    for m in 0..BLOCK {
                        best[m] = best[m].max(acc[m]);
                    }
                }
                let at = seq * to.column() + (to.lead + q) * c.outputs + block * BLOCK;
                dst[at..at + BLOCK].copy_from_slice(&best);
            }
        }
    }
}

/// See [`super::activate`].
#[inline(always)]
pub(super) fn activate(f: Activation, xs: &mut [f32]) {
    match f {
        Activation::Tanh => xs.iter_mut().for_each(|x| *x = tanh_approx(*x)),
        Activation::Sigmoid => xs.iter_mut().for_each(|x| *x = sigmoid_approx(*x)),
        Activation::Relu => xs.iter_mut().for_each(|x| *x = x.max(0.0)),
    }
}

/// See [`super::gru_gates`]; the caller has checked the lengths.
#[inline(always)]
pub(super) fn gru_gates(gx: &[f32], gh: &[f32], prev: &[f32], next: &mut [f32]) {
    let h = prev.len();
    let (xz, xr, xn) = (&gx[..h], &gx[h..2 * h], &gx[2 * h..3 * h]);
    let (hz, hr, hn) = (&gh[..h], &gh[h..2 * h], &gh[2 * h..3 * h]);
    for j in 0..h {
        let z = sigmoid_approx(xz[j] + hz[j]);
        let r = sigmoid_approx(xr[j] + hr[j]);
        let n = tanh_approx(xn[j] + r * hn[j]);
        next[j] = (1.0 - z) * n + z * prev[j];
    }
}
