//! facestream's compute kernel: the model's convolutions, dense layers, activations and
//! GRU gates, for [`ConvChain`](super::conv_chain::ConvChain) and
//! [`FrameTail`](super::frame_tail::FrameTail), on every CPU.
//!
//! One safe API, three instruction sets behind it ([`Isa`]): AVX-512F and AVX2+FMA
//! microkernels in [`simd`] (the crate's only unsafe code), and [`portable`], safe Rust
//! that the compiler vectorises for whatever it targets (NEON on aarch64). The best the
//! CPU has is chosen at start ([`select`]; `--kernel` may name one, or `off` to leave
//! every graph to tract). This file holds what the kernel works on (packed weights,
//! activation layouts), the choice, and the branch-free math the paths inline. Every
//! path checks, in O(1) and in every build, that every read and write it is about to make
//! lies inside the slices it was given, so a wrong caller panics (a bug, contained like
//! any other) and never reads or writes out of bounds.

mod portable;
mod simd;

use std::sync::atomic::{AtomicU8, Ordering};

/// The instruction sets the kernel runs on, best first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    Avx512,
    Avx2,
    Portable,
}

impl Isa {
    pub const ALL: [Isa; 3] = [Isa::Avx512, Isa::Avx2, Isa::Portable];

    pub fn name(self) -> &'static str {
        match self {
            Isa::Avx512 => "avx512f",
            Isa::Avx2 => "avx2+fma",
            Isa::Portable => "portable",
        }
    }

    /// Whether this CPU runs it.
    pub fn available(self) -> bool {
        simd::has(self)
    }

    /// The best this CPU runs.
    pub fn best() -> Isa {
        Isa::ALL
            .into_iter()
            .find(|i| i.available())
            .expect(bug!("the portable path runs anywhere"))
    }

    /// Every instruction set this CPU runs, best first.
    pub fn on_this_cpu() -> Vec<Isa> {
        Isa::ALL.into_iter().filter(|i| i.available()).collect()
    }
}

/// The process's choice: 0 = not chosen yet (the best is taken at first use).
static CHOSEN: AtomicU8 = AtomicU8::new(0);

fn code(isa: Isa) -> u8 {
    match isa {
        Isa::Avx512 => 1,
        Isa::Avx2 => 2,
        Isa::Portable => 3,
    }
}

thread_local! {
    /// A test's own choice, so that tests of different paths can run side by side.
    static THIS_THREAD: std::cell::Cell<Option<Isa>> = const { std::cell::Cell::new(None) };
}

/// Chooses the instruction set every later kernel call of this process runs on; an error
/// when this CPU lacks it.
pub fn select(isa: Isa) -> Result<(), String> {
    if !isa.available() {
        return Err(format!(
            "this CPU cannot run the kernel's {} path (it runs: {})",
            isa.name(),
            Isa::on_this_cpu()
                .iter()
                .map(|i| i.name())
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    CHOSEN.store(code(isa), Ordering::Relaxed);
    Ok(())
}

/// The instruction set kernel calls run on now.
pub fn isa() -> Isa {
    if let Some(isa) = THIS_THREAD.with(|t| t.get()) {
        return isa;
    }
    match CHOSEN.load(Ordering::Relaxed) {
        1 => Isa::Avx512,
        2 => Isa::Avx2,
        3 => Isa::Portable,
        _ => Isa::best(),
    }
}

/// Runs `f` with this thread's kernel calls on `isa` (tests and the bench compare paths
/// in one process this way).
pub fn with_isa<R>(isa: Isa, f: impl FnOnce() -> R) -> R {
    assert!(
        isa.available(),
        "{} is not available on this CPU",
        isa.name()
    );
    let before = THIS_THREAD.with(|t| t.replace(Some(isa)));
    let out = f();
    THIS_THREAD.with(|t| t.set(before));
    out
}

/// True: some path of the kernel runs on every CPU (the portable one at least).
pub fn available() -> bool {
    true
}

/// One convolution over `count` sequences laid out as `from` into `dst` laid out as
/// `to`: output position `p` of a sequence reads the `kernel * inputs` floats from its
/// stored position `p * stride`; bias and (when `c.relu`) ReLU are applied as it is
/// stored. Only the `to.positions` positions are written, not the padding.
///
/// A layer with bfloat16 weights ([`Conv::use_bf16`]) runs in bfloat16 where the path in
/// use is AVX-512F and the CPU has AVX512-BF16, in f32 everywhere else.
pub fn conv(c: &Conv, src: &[f32], from: Shape, dst: &mut [f32], to: Shape, count: usize) {
    let isa = isa();
    match &c.bf16 {
        Some(weights) if isa == Isa::Avx512 && simd::has_bf16() => {
            simd::conv_bf16(c, weights, src, from, dst, to, count)
        }
        _ => simd::conv(isa, c, src, from, dst, to, count),
    }
}

/// A convolution with one input channel and the 2-wide max-pool after it, in one pass:
/// pooled position `q` is the max of convolution positions `2q` and `2q + 1`.
pub fn narrow_conv_pool(
    c: &Conv,
    src: &[f32],
    from: Shape,
    dst: &mut [f32],
    to: Shape,
    count: usize,
) {
    simd::narrow_conv_pool(isa(), c, src, from, dst, to, count)
}

/// `f` on every element of `xs` (absolute error under 1e-6).
pub fn activate(f: Activation, xs: &mut [f32]) {
    simd::activate(isa(), f, xs)
}

/// One step of an ONNX GRU (`linear_before_reset`, gates `[z, r, h]`) for one frame:
/// `gx = W x + Wb` and `gh = R h + Rb` (3 x hidden each), `prev` the state, `next` the
/// new one: `z = σ(gx_z + gh_z)`, `r = σ(gx_r + gh_r)`, `n = tanh(gx_h + r ⊙ gh_h)`,
/// `h' = (1 - z) ⊙ n + z ⊙ h`.
pub fn gru_gates(gx: &[f32], gh: &[f32], prev: &[f32], next: &mut [f32]) {
    simd::gru_gates(isa(), gx, gh, prev, next)
}

/// This core's fp32 FMA throughput in GFLOP/s with the registers of the path in use.
pub fn fma_peak_gflops() -> (f64, &'static str) {
    let isa = isa();
    (simd::fma_peak_gflops(isa), isa.name())
}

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
    /// The same weights rounded to bfloat16 for the reduced-precision path
    /// ([`Conv::use_bf16`]), None for full precision. `[outputs/32][depth/2 rounded
    /// up][32]`: each u32 holds the weights of rows `2r` (low half) and `2r + 1` (high
    /// half, zero past the last row) of lane `m`, the pair one AVX512-BF16 dot product
    /// multiplies with a pair of inputs.
    pub bf16: Option<Vec<u32>>,
}

impl Conv {
    /// Runs this layer's products in bfloat16 (inputs and weights rounded to 8 bits of
    /// mantissa, sums kept in f32) where the CPU has AVX512-BF16 and the AVX-512F path is
    /// in use; elsewhere it keeps running in f32. Twice the products per instruction and
    /// half the weight bytes, for an error that [`Conv::use_bf16`]'s callers measure per
    /// model before they choose it.
    pub fn use_bf16(&mut self) {
        let depth = self.kernel * self.inputs;
        let pairs = depth.div_ceil(2);
        let mut packed = vec![0u32; self.outputs / BLOCK * pairs * BLOCK];
        for block in 0..self.outputs / BLOCK {
            for row in 0..depth {
                for lane in 0..BLOCK {
                    let w = to_bf16(self.packed[(block * depth + row) * BLOCK + lane]) as u32;
                    let at = (block * pairs + row / 2) * BLOCK + lane;
                    packed[at] |= if row % 2 == 0 { w } else { w << 16 };
                }
            }
        }
        self.bf16 = Some(packed);
    }
}

/// Whether this CPU runs [`Conv::use_bf16`] layers in bfloat16 (AVX512-BF16).
pub fn bf16_available() -> bool {
    simd::has_bf16()
}

/// `x` rounded to the nearest bfloat16 (ties to even), as its bits: the top half of the
/// f32's. NaN stays NaN (the rounding could carry it into infinity).
#[inline(always)]
pub fn to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    let rounded = bits.wrapping_add(0x7fff + ((bits >> 16) & 1)) >> 16;
    if x.is_nan() {
        ((bits >> 16) | 0x40) as u16
    } else {
        rounded as u16
    }
}

/// `src` rounded to bfloat16 into `dst` (same length), a loop the compiler vectorises
/// (inside the AVX-512F function that calls it, the only path with bfloat16 products).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn round_to_bf16(src: &[f32], dst: &mut [u16]) {
    for (d, &x) in dst.iter_mut().zip(src) {
        *d = to_bf16(x);
    }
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

/// For the kernel's tests: every path this CPU runs, each said as it is tested, so a run
/// shows which were (a CPU without AVX-512F tests AVX2 and the portable path; one without
/// AVX2 the portable path alone).
#[cfg(test)]
pub fn paths_here() -> Vec<Isa> {
    let paths = Isa::on_this_cpu();
    eprintln!(
        "kernel paths tested on this CPU: {}",
        paths
            .iter()
            .map(|i| i.name())
            .collect::<Vec<_>>()
            .join(", ")
    );
    paths
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs `f` on every path this CPU has and returns the panic message of each (None
    /// when it did not panic).
    fn panics_on_each(f: impl Fn() + std::panic::RefUnwindSafe) -> Vec<(Isa, Option<String>)> {
        paths_here()
            .into_iter()
            .map(|isa| {
                let r = std::panic::catch_unwind(|| with_isa(isa, &f));
                let msg = r.err().map(|e| {
                    e.downcast_ref::<String>()
                        .cloned()
                        .or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()))
                        .unwrap_or_default()
                });
                (isa, msg)
            })
            .collect()
    }

    /// Layers (inputs, outputs, kernel, stride, positions, sequences) whose output counts
    /// exercise every tile width (12/8/4 on AVX-512, 6/4/2 on AVX2, 4 on the portable
    /// path) and their remainders, with odd and even depths and strides.
    const CASES: &[(usize, usize, usize, usize, usize, usize)] = &[
        (5, 64, 3, 1, 13, 3),
        (96, 32, 3, 2, 7, 1),
        (256, 64, 1, 1, 1, 5),
        (7, 32, 4, 4, 2, 11),
        // A frame graph's layers at batch 1: one, two or three outputs in all.
        (256, 64, 1, 1, 1, 1),
        (40, 96, 2, 1, 2, 1),
        (96, 32, 3, 2, 1, 3),
    ];

    /// A layer of random weights for `case`, its input and output layouts (`lead` and
    /// `trail` positions of padding stored around each output) and a random input.
    fn random_layer(
        seed: &mut u64,
        (inputs, outputs, kernel, stride, positions, count): (
            usize,
            usize,
            usize,
            usize,
            usize,
            usize,
        ),
        relu: bool,
        lead: usize,
    ) -> (Conv, Shape, Shape, Vec<f32>) {
        let c = Conv {
            inputs,
            outputs,
            kernel,
            stride,
            pad: 0,
            relu,
            packed: (0..outputs * kernel * inputs).map(|_| lcg(seed)).collect(),
            bias: (0..outputs).map(|_| lcg(seed)).collect(),
            bf16: None,
        };
        let from = Shape {
            positions: (positions - 1) * stride + kernel,
            channels: inputs,
            lead: 0,
            trail: 0,
        };
        let to = Shape {
            positions,
            channels: outputs,
            lead,
            trail: lead,
        };
        let src = (0..count * from.column()).map(|_| lcg(seed)).collect();
        (c, from, to, src)
    }

    fn lcg(seed: &mut u64) -> f32 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    #[test]
    fn the_activations_stay_within_a_millionth_of_libm() {
        let xs: Vec<f32> = (-40_000..=40_000)
            .map(|i| i as f32 * 5e-4)
            .chain([-1e30, -100.0, -88.5, 88.5, 100.0, 1e30, 0.0, -0.0])
            .collect();
        for isa in paths_here() {
            for (f, exact) in [
                (Activation::Tanh, (|x: f32| x.tanh()) as fn(f32) -> f32),
                (Activation::Sigmoid, |x: f32| 1.0 / (1.0 + (-x).exp())),
                (Activation::Relu, |x: f32| x.max(0.0)),
            ] {
                let mut got = xs.clone();
                with_isa(isa, || activate(f, &mut got));
                let worst = got
                    .iter()
                    .zip(&xs)
                    .map(|(g, &x)| (g - exact(x)).abs())
                    .fold(0.0f32, f32::max);
                assert!(worst < 1e-6, "{}: {f:?}: off by {worst}", isa.name());
            }
        }
        for x in [
            -87.0f32, -20.0, -1.0, -1e-3, 0.0, 0.3, 1.0, 10.0, 50.0, 88.0,
        ] {
            let rel = (exp_approx(x) / x.exp() - 1.0).abs();
            assert!(rel < 5e-7, "exp({x}): relative error {rel}");
        }
    }

    #[test]
    fn every_path_computes_the_same_convolutions_and_gates() {
        let mut seed = 7u64;
        for &case in CASES {
            let (c, from, to, src) = random_layer(&mut seed, case, case.0 % 2 == 1, 1);
            let (inputs, outputs, kernel, stride, positions, count) = case;
            let outs: Vec<(Isa, Vec<f32>)> = paths_here()
                .into_iter()
                .map(|isa| {
                    let mut dst = vec![0.0; count * to.column()];
                    with_isa(isa, || conv(&c, &src, from, &mut dst, to, count));
                    (isa, dst)
                })
                .collect();
            // The reference: the definition, in f64.
            for k in 0..count {
                for p in 0..positions {
                    for o in 0..outputs {
                        let mut v = c.bias[o] as f64;
                        for j in 0..kernel {
                            for i in 0..inputs {
                                let w = c.packed[(o / BLOCK) * kernel * inputs * BLOCK
                                    + (j * inputs + i) * BLOCK
                                    + o % BLOCK];
                                v += w as f64
                                    * src[k * from.column() + (p * stride + j) * inputs + i] as f64;
                            }
                        }
                        if c.relu {
                            v = v.max(0.0);
                        }
                        for (isa, dst) in &outs {
                            let got = dst[k * to.column() + (to.lead + p) * outputs + o] as f64;
                            assert!(
                                (got - v).abs() < 1e-4,
                                "{}: output {o} at {p} of {k}: {got} vs {v}",
                                isa.name()
                            );
                        }
                    }
                }
            }
        }
        let h = 48;
        let gx: Vec<f32> = (0..3 * h).map(|_| 3.0 * lcg(&mut seed)).collect();
        let gh: Vec<f32> = (0..3 * h).map(|_| 3.0 * lcg(&mut seed)).collect();
        let prev: Vec<f32> = (0..h).map(|_| lcg(&mut seed)).collect();
        let states: Vec<Vec<f32>> = paths_here()
            .into_iter()
            .map(|isa| {
                let mut next = vec![0.0; h];
                with_isa(isa, || gru_gates(&gx, &gh, &prev, &mut next));
                next
            })
            .collect();
        for s in &states[1..] {
            assert!(s.iter().zip(&states[0]).all(|(a, b)| (a - b).abs() < 1e-6));
        }
    }

    /// A session's frame must not depend on who shares its batch: a layer's first
    /// sequence gives the same bits alone as among many, on every path (the SIMD paths
    /// take other tiles for few outputs than for many).
    #[test]
    fn a_sequence_is_the_same_alone_or_in_a_batch() {
        let mut seed = 5u64;
        for case in [(256, 64, 1, 1, 1, 9), (40, 96, 2, 1, 2, 7)] {
            let (c, from, to, src) = random_layer(&mut seed, case, true, 1);
            let count = case.5;
            for isa in paths_here() {
                let mut batch = vec![0.0; count * to.column()];
                let mut alone = vec![0.0; to.column()];
                with_isa(isa, || {
                    conv(&c, &src, from, &mut batch, to, count);
                    conv(&c, &src[..from.column()], from, &mut alone, to, 1);
                });
                assert_eq!(alone, batch[..to.column()], "{}", isa.name());
            }
        }
    }

    #[test]
    fn bfloat16_layers_stay_within_bfloat16_rounding_of_the_exact_sums() {
        let mut seed = 11u64;
        for &case in CASES {
            let (mut c, from, to, src) = random_layer(&mut seed, case, false, 0);
            let (inputs, _, kernel, _, _, count) = case;
            let mut exact = vec![0.0; count * to.column()];
            with_isa(Isa::Portable, || {
                conv(&c, &src, from, &mut exact, to, count)
            });
            c.use_bf16();
            for isa in paths_here() {
                let mut got = vec![0.0; count * to.column()];
                with_isa(isa, || conv(&c, &src, from, &mut got, to, count));
                if isa == Isa::Avx512 && bf16_available() {
                    // Each product carries two roundings of 2^-9: the sum is off by at
                    // most depth · 2^-8 here (|w|, |x| < 1), and by far less on average.
                    let depth = (kernel * inputs) as f32;
                    let worst = got
                        .iter()
                        .zip(&exact)
                        .map(|(g, e)| (g - e).abs())
                        .fold(0.0f32, f32::max);
                    assert!(worst > 0.0, "the bfloat16 path ran in f32");
                    assert!(worst < depth / 256.0, "{inputs}x{kernel}: off by {worst}");
                    let mean = got
                        .iter()
                        .zip(&exact)
                        .map(|(g, e)| (g - e).abs())
                        .sum::<f32>()
                        / got.len() as f32;
                    assert!(
                        mean < depth.sqrt() / 256.0,
                        "{inputs}x{kernel}: mean {mean}"
                    );
                } else {
                    // Without AVX512-BF16 (or on another path) the layer runs in f32.
                    assert!(
                        got.iter().zip(&exact).all(|(g, e)| (g - e).abs() < 1e-4),
                        "{}: a bfloat16 layer must run in f32 here",
                        isa.name()
                    );
                }
            }
        }
        eprintln!(
            "bfloat16 path on this CPU: {}",
            if bf16_available() {
                "AVX512-BF16, tested"
            } else {
                "absent (the f32 fallback tested)"
            }
        );
    }

    #[test]
    fn a_call_that_would_read_out_of_bounds_panics_instead() {
        let c = Conv {
            inputs: 4,
            outputs: 32,
            kernel: 3,
            stride: 1,
            pad: 1,
            relu: false,
            packed: vec![0.0; 32 * 3 * 4],
            bias: vec![0.0; 32],
            bf16: None,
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
        for (isa, msg) in panics_on_each(|| {
            let mut dst = vec![0.0; 2 * to.column()];
            conv(&c, &src, from, &mut dst, to, 2);
        }) {
            let msg = msg.unwrap_or_default();
            assert!(
                msg.contains("would read past its input"),
                "{}: {msg:?}",
                isa.name()
            );
        }
    }

    #[test]
    fn a_call_that_would_write_out_of_bounds_panics_instead() {
        let c = Conv {
            inputs: 1,
            outputs: 32,
            kernel: 3,
            stride: 2,
            pad: 1,
            relu: true,
            packed: vec![0.0; 32 * 3],
            bias: vec![0.0; 32],
            bf16: None,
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
        for (isa, msg) in panics_on_each(|| {
            let mut dst = vec![0.0; 3 * to.column() - 16];
            narrow_conv_pool(&c, &src, from, &mut dst, to, 3);
        }) {
            let msg = msg.unwrap_or_default();
            assert!(
                msg.contains("would write past its output"),
                "{}: {msg:?}",
                isa.name()
            );
        }
    }
}
