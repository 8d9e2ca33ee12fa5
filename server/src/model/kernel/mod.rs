//! facestream's compute kernel: the model's convolutions, dense layers, activations and
//! GRU gates on AVX-512F, for [`ConvChain`](super::conv_chain::ConvChain) and
//! [`FrameTail`](super::frame_tail::FrameTail).
//!
//! This file holds what the kernel works on (packed weights, activation layouts) and the
//! branch-free math it inlines; [`avx512`] holds the intrinsics, the crate's only unsafe
//! code, behind safe functions. Each of those checks, in O(1) and in every build, that
//! the CPU has AVX-512F and that every read and write it is about to make lies inside
//! the slices it was given, so a wrong caller panics (a bug, contained like any other)
//! and never reads or writes out of bounds. `--kernel off` (`PlanOptions`) leaves every
//! graph to tract instead.

mod avx512;

pub use avx512::{activate, available, conv, fma_peak_gflops, gru_gates, narrow_conv_pool};

/// Output channels per weight block: two 16-float registers.
pub const BLOCK: usize = 32;
/// Outputs (sequence, position pairs) per kernel call: 32x12 outputs fill 24 of the 32
/// vector registers. Remainders take 8 or 4.
pub const WIDE: usize = 12;
/// Taps [`narrow_conv_pool`] keeps in registers.
pub const NARROW_TAPS: usize = 8;

/// A convolution along one axis (or a dense layer: one tap at one position) with its
/// weights packed for the kernel.
#[derive(Debug)]
pub struct Conv {
    pub inputs: usize,
    /// A multiple of [`BLOCK`].
    pub outputs: usize,
    pub kernel: usize,
    pub stride: usize,
    pub pad: usize,
    pub relu: bool,
    /// `[outputs/32][kernel*inputs][32]`: block `b`, row `j*inputs + i`, lane `m` is the
    /// weight from input channel `i` at tap `j` to output channel `32b + m`.
    pub packed: Vec<f32>,
    pub bias: Vec<f32>,
}

/// Positions, channels and stored padding of one activation buffer: sequences one after
/// another, each `lead + positions + trail` positions of `channels` floats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shape {
    pub positions: usize,
    pub channels: usize,
    /// Zero positions stored before and after each sequence's, for the next convolution.
    pub lead: usize,
    pub trail: usize,
}

impl Shape {
    pub fn stored(&self) -> usize {
        self.lead + self.positions + self.trail
    }

    /// Floats per sequence.
    pub fn column(&self) -> usize {
        self.stored() * self.channels
    }
}

/// An element-wise activation of the frame graph's tail.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Tanh,
    Sigmoid,
    Relu,
}

/// e^x, relative error under 5e-7 for x in [-87, 88] (clamped there). Branch-free so
/// that inside an AVX-512 function a loop of it compiles to 16 lanes at a time; libm's
/// `expf` is a call per element.
#[inline(always)]
pub fn exp_approx(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // ln 2 in two parts, so that `n * LN2_HI` is exact.
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let x = x.clamp(-87.0, 88.0);
    let n = (x * LOG2E + 0.5).floor();
    let r = x - n * LN2_HI - n * LN2_LO;
    // Taylor to degree 6 on |r| <= ln2/2: the next term is under 1.2e-7.
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    p * f32::from_bits(((n as i32 + 127) << 23) as u32)
}

#[inline(always)]
pub fn sigmoid_approx(x: f32) -> f32 {
    1.0 / (1.0 + exp_approx(-x))
}

#[inline(always)]
pub fn tanh_approx(x: f32) -> f32 {
    1.0 - 2.0 / (exp_approx(2.0 * x) + 1.0)
}

/// `a * b + c`, and `None` past `usize`: the bounds checks' arithmetic, which must not
/// wrap into a small number that passes.
fn span(a: usize, b: usize, c: usize) -> usize {
    a.checked_mul(b)
        .and_then(|x| x.checked_add(c))
        .expect(bug!("a kernel call's extent overflows usize"))
}

/// The checks every convolution call makes before touching memory: the weights fit the
/// layer, the layouts fit the weights, and the furthest read and write of `count`
/// sequences lie inside `src` and `dst`.
fn check_conv(
    c: &Conv,
    src: &[f32],
    from: Shape,
    dst: &[f32],
    to: Shape,
    count: usize,
    reach: usize,
) {
    assert!(
        c.outputs.is_multiple_of(BLOCK) && c.kernel >= 1 && c.stride >= 1,
        bug!("a convolution's geometry")
    );
    assert_eq!(
        c.packed.len(),
        span(c.outputs, c.kernel * c.inputs, 0),
        bug!("packed weights of a convolution")
    );
    assert_eq!(c.bias.len(), c.outputs, bug!("a convolution's bias"));
    assert!(
        from.channels == c.inputs && to.channels == c.outputs,
        bug!("a convolution's layouts and its channels")
    );
    if count == 0 || to.positions == 0 {
        return;
    }
    assert!(
        span(count - 1, from.column(), reach) <= src.len(),
        bug!("a convolution would read past its input")
    );
    let last_write = span(to.lead + to.positions, c.outputs, 0);
    assert!(
        span(count - 1, to.column(), last_write) <= dst.len(),
        bug!("a convolution would write past its output")
    );
}

/// For the kernel's tests: whether it can run here. On a CPU without AVX-512F a test that
/// needs it fails, unless `FACESTREAM_TEST_NO_AVX512=1` says the machine has none; then
/// it is skipped, and says so.
#[cfg(test)]
pub fn testable() -> bool {
    if available() {
        return true;
    }
    if std::env::var_os("FACESTREAM_TEST_NO_AVX512").is_some_and(|v| v == "1") {
        eprintln!("SKIPPED: this CPU has no AVX-512F (FACESTREAM_TEST_NO_AVX512=1)");
        return false;
    }
    panic!(
        "this test runs facestream's AVX-512F kernel, which this CPU lacks; set \
         FACESTREAM_TEST_NO_AVX512=1 to skip the kernel's tests on such a machine"
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_activations_stay_within_a_millionth_of_libm() {
        if !testable() {
            return;
        }
        let xs: Vec<f32> = (-40_000..=40_000)
            .map(|i| i as f32 * 5e-4)
            .chain([-1e30, -100.0, -88.5, 88.5, 100.0, 1e30, 0.0, -0.0])
            .collect();
        for (f, exact) in [
            (Activation::Tanh, (|x: f32| x.tanh()) as fn(f32) -> f32),
            (Activation::Sigmoid, |x: f32| 1.0 / (1.0 + (-x).exp())),
            (Activation::Relu, |x: f32| x.max(0.0)),
        ] {
            let mut got = xs.clone();
            activate(f, &mut got);
            let worst = got
                .iter()
                .zip(&xs)
                .map(|(g, &x)| (g - exact(x)).abs())
                .fold(0.0f32, f32::max);
            assert!(worst < 1e-6, "{f:?}: off by {worst}");
        }
        for x in [
            -87.0f32, -20.0, -1.0, -1e-3, 0.0, 0.3, 1.0, 10.0, 50.0, 88.0,
        ] {
            let rel = (exp_approx(x) / x.exp() - 1.0).abs();
            assert!(rel < 5e-7, "exp({x}): relative error {rel}");
        }
    }

    #[test]
    #[should_panic(expected = "would read past its input")]
    fn a_call_that_would_read_out_of_bounds_panics_instead() {
        if !testable() {
            panic!("would read past its input (skipped: no AVX-512F)");
        }
        let c = Conv {
            inputs: 4,
            outputs: 32,
            kernel: 3,
            stride: 1,
            pad: 1,
            relu: false,
            packed: vec![0.0; 32 * 3 * 4],
            bias: vec![0.0; 32],
        };
        let from = Shape {
            positions: 8,
            channels: 4,
            lead: 1,
            trail: 1,
        };
        let to = Shape {
            positions: 8,
            channels: 32,
            lead: 0,
            trail: 0,
        };
        // One float short of two sequences' input.
        let src = vec![0.0; 2 * from.column() - 1];
        let mut dst = vec![0.0; 2 * to.column()];
        conv(&c, &src, from, &mut dst, to, 2);
    }

    #[test]
    #[should_panic(expected = "would write past its output")]
    fn a_call_that_would_write_out_of_bounds_panics_instead() {
        if !testable() {
            panic!("would write past its output (skipped: no AVX-512F)");
        }
        let c = Conv {
            inputs: 1,
            outputs: 32,
            kernel: 3,
            stride: 2,
            pad: 1,
            relu: true,
            packed: vec![0.0; 32 * 3],
            bias: vec![0.0; 32],
        };
        let from = Shape {
            positions: 16,
            channels: 1,
            lead: 1,
            trail: 1,
        };
        let to = Shape {
            positions: 4,
            channels: 32,
            lead: 0,
            trail: 0,
        };
        let src = vec![0.0; 3 * from.column()];
        let mut dst = vec![0.0; 3 * to.column() - 16];
        narrow_conv_pool(&c, &src, from, &mut dst, to, 3);
    }
}
