//! The AVX-512F kernel: the only unsafe code in facestream.
//!
//! The safety argument, once: every `unsafe` operation here is either a call of an
//! `avx512f` function (or, for the bench's peak loop, an `avx2,fma` one), or a load,
//! store or offset of a raw pointer into a slice.
//! - The calls: each public function asserts [`available`] before it calls into this
//!   module's `#[target_feature(enable = "avx512f")]` functions, and those call only each
//!   other and the intrinsics.
//! - The pointers: each public function asserts, in O(1) and in every build, that the
//!   furthest read and the furthest write its inner function makes are inside the slices
//!   it was given (`check_conv`, and the length checks of [`gru_gates`]). The inner
//!   functions' accesses are monotonic in their loop indices, so the furthest one bounds
//!   them all; each `# Safety` section says which extents it relies on.
//!
//! A failed check is a bug in facestream, never the client's input: it panics, which the
//! engine contains (the batch fails with INTERNAL, the worker restarts).

#![allow(unsafe_code)]
#![deny(unsafe_op_in_unsafe_fn)]

use super::{check_conv, span, Activation, Conv, Shape, NARROW_TAPS};
#[cfg(target_arch = "x86_64")]
use super::{sigmoid_approx, tanh_approx, BLOCK, WIDE};

/// Whether this CPU runs the kernel (std caches the answer).
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

fn require() {
    assert!(
        available(),
        bug!("the AVX-512F kernel called on a CPU without it")
    );
}

/// One convolution over `count` sequences laid out as `from` into `dst` laid out as
/// `to`: output position `p` of a sequence reads the `kernel * inputs` floats from its
/// stored position `p * stride`; bias and (when `c.relu`) ReLU are applied as it is
/// stored. Only the `to.positions` positions are written, not the padding.
pub fn conv(c: &Conv, src: &[f32], from: Shape, dst: &mut [f32], to: Shape, count: usize) {
    require();
    let depth = span(c.kernel, c.inputs, 0);
    let reach = span(
        to.positions.saturating_sub(1),
        span(c.stride, c.inputs, 0),
        depth,
    );
    check_conv(c, src, from, dst, to, count, reach);
    // SAFETY: AVX-512F is present (`require`), and `check_conv` bounds every read of
    // `src` and write of `dst` that `conv_impl` makes, as its `# Safety` asks.
    #[cfg(target_arch = "x86_64")]
    unsafe {
        conv_impl(c, src, from, dst, to, count)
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
    require();
    assert!(
        c.inputs == 1 && c.kernel <= NARROW_TAPS,
        bug!("a narrow convolution with more than one input or too many taps")
    );
    let reach = span(
        span(to.positions, 2, 0).saturating_sub(1),
        c.stride,
        c.kernel,
    );
    check_conv(c, src, from, dst, to, count, reach);
    // SAFETY: AVX-512F is present, and `check_conv` bounds every read and write of
    // `narrow_conv_pool_impl`, as its `# Safety` asks.
    #[cfg(target_arch = "x86_64")]
    unsafe {
        narrow_conv_pool_impl(c, src, from, dst, to, count)
    }
}

/// `f` on every element of `xs`, 16 at a time (absolute error under 1e-6).
pub fn activate(f: Activation, xs: &mut [f32]) {
    require();
    // SAFETY: AVX-512F is present; the function indexes `xs` with bounds checks.
    #[cfg(target_arch = "x86_64")]
    unsafe {
        activate_impl(f, xs)
    }
}

/// One step of an ONNX GRU (`linear_before_reset`, gates `[z, r, h]`) for one frame:
/// `gx = W x + Wb` and `gh = R h + Rb` (3 x hidden each), `prev` the state, `next` the
/// new one: `z = σ(gx_z + gh_z)`, `r = σ(gx_r + gh_r)`, `n = tanh(gx_h + r ⊙ gh_h)`,
/// `h' = (1 - z) ⊙ n + z ⊙ h`.
pub fn gru_gates(gx: &[f32], gh: &[f32], prev: &[f32], next: &mut [f32]) {
    let hidden = prev.len();
    assert!(
        gx.len() == 3 * hidden && gh.len() == 3 * hidden && next.len() == hidden,
        bug!("GRU gates")
    );
    require();
    // SAFETY: AVX-512F is present; the function indexes its slices with bounds checks.
    #[cfg(target_arch = "x86_64")]
    unsafe {
        gru_impl(gx, gh, prev, next)
    }
}

/// # Safety
///
/// The CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn activate_impl(f: Activation, xs: &mut [f32]) {
    match f {
        Activation::Tanh => xs.iter_mut().for_each(|x| *x = tanh_approx(*x)),
        Activation::Sigmoid => xs.iter_mut().for_each(|x| *x = sigmoid_approx(*x)),
        Activation::Relu => xs.iter_mut().for_each(|x| *x = x.max(0.0)),
    }
}

/// # Safety
///
/// The CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gru_impl(gx: &[f32], gh: &[f32], prev: &[f32], next: &mut [f32]) {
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

/// # Safety
///
/// The CPU has AVX-512F; `c.packed` holds `outputs * kernel * inputs` floats and
/// `c.bias` `outputs` (a multiple of 32); for `count > 0`, `src` holds at least
/// `(count-1)·from.column() + (to.positions-1)·stride·inputs + kernel·inputs` floats
/// (the last output's reads end there) and `dst` at least
/// `(count-1)·to.column() + (to.lead + to.positions)·outputs` (the last output's writes).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn conv_impl(c: &Conv, src: &[f32], from: Shape, dst: &mut [f32], to: Shape, count: usize) {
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
    // Weight blocks outside, outputs inside: each block (up to 128 KiB) is read from
    // memory once per call and then from cache, which is what bounds a frame graph at
    // batch 1, where every weight serves one output or a few.
    for block in 0..c.outputs / BLOCK {
        // SAFETY: block < outputs/32, so these offsets are inside `packed` (whose block
        // is depth·32 floats), `bias` and the first output row of `dst`.
        let (a, bias, out) = unsafe {
            (
                c.packed.as_ptr().add(block * depth * BLOCK),
                c.bias.as_ptr().add(block * BLOCK),
                dst.as_mut_ptr().add(block * BLOCK),
            )
        };
        let mut n = 0;
        while n < total {
            // Tiles of 12; the rest (a frame graph at batch 1 has 8, 4 and 1 outputs in
            // its layers) in tiles of 8 or 4, so little is computed only to be discarded.
            let left = total - n;
            let width = match left {
                l if l > 8 => WIDE,
                l if l > 4 => 8,
                _ => 4,
            };
            let valid = left.min(width);
            let mut b = [src.as_ptr(); WIDE];
            let mut d = [0usize; WIDE];
            for i in 0..width {
                // A short tile repeats its last output; only `valid` are stored.
                let m = n + i.min(valid - 1);
                // SAFETY: m < total, and `source(m) + depth` is at most the last
                // output's read end, which the caller bounds by `src.len()`.
                b[i] = unsafe { src.as_ptr().add(source(m)) };
                d[i] = target(m);
            }
            let d = &d[..valid];
            // SAFETY: each `b` has `depth` floats after it in `src` (above); `a` has
            // depth·32 in `packed`, `bias` 32; each `out + d[i]` has 32 floats inside
            // `dst` (target(m) + block·32 + 32 ≤ the last output's write end).
            unsafe {
                match width {
                    WIDE => tile::<WIDE>(depth, a, &b, bias, c.relu, out, d),
                    8 => tile::<8>(depth, a, first(&b), bias, c.relu, out, d),
                    _ => tile::<4>(depth, a, first(&b), bias, c.relu, out, d),
                }
            }
            n += valid;
        }
    }
}

/// # Safety
///
/// The CPU has AVX-512F; `c.inputs` is 1, `c.kernel` at most [`NARROW_TAPS`];
/// `c.packed` holds `outputs * kernel` floats and `c.bias` `outputs` (a multiple of 32);
/// for `count > 0`, `src` holds at least
/// `(count-1)·from.column() + (2·to.positions - 1)·stride + kernel` floats and `dst` at
/// least `(count-1)·to.column() + (to.lead + to.positions)·outputs`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn narrow_conv_pool_impl(
    c: &Conv,
    src: &[f32],
    from: Shape,
    dst: &mut [f32],
    to: Shape,
    count: usize,
) {
    use std::arch::x86_64::*;
    let floor = if c.relu { 0.0 } else { f32::NEG_INFINITY };
    let floor = _mm512_set1_ps(floor);
    for block in 0..c.outputs / BLOCK {
        let mut w = [[_mm512_setzero_ps(); 2]; NARROW_TAPS];
        for (j, wj) in w.iter_mut().enumerate().take(c.kernel) {
            // SAFETY: (block·kernel + j)·32 + 32 ≤ outputs·kernel = packed.len().
            *wj = unsafe {
                let at = c.packed.as_ptr().add((block * c.kernel + j) * BLOCK);
                [_mm512_loadu_ps(at), _mm512_loadu_ps(at.add(16))]
            };
        }
        // SAFETY: block·32 + 32 ≤ outputs = bias.len().
        let bias = unsafe {
            let at = c.bias.as_ptr().add(block * BLOCK);
            [_mm512_loadu_ps(at), _mm512_loadu_ps(at.add(16))]
        };
        for seq in 0..count {
            for q in 0..to.positions {
                let mut best = [floor; 2];
                for p in [2 * q, 2 * q + 1] {
                    let mut acc = bias;
                    for (j, wj) in w.iter().enumerate().take(c.kernel) {
                        // SAFETY: seq·column + p·stride + j is below the read end the
                        // caller bounds (p ≤ 2·positions - 1, j < kernel).
                        let x =
                            unsafe { *src.as_ptr().add(seq * from.column() + p * c.stride + j) };
                        let v = _mm512_set1_ps(x);
                        acc[0] = _mm512_fmadd_ps(wj[0], v, acc[0]);
                        acc[1] = _mm512_fmadd_ps(wj[1], v, acc[1]);
                    }
                    best = [
                        _mm512_max_ps(best[0], acc[0]),
                        _mm512_max_ps(best[1], acc[1]),
                    ];
                }
                // SAFETY: the 32 floats at seq·to.column() + (lead + q)·outputs + block·32
                // end at or before the write end the caller bounds.
                unsafe {
                    let at = dst
                        .as_mut_ptr()
                        .add(seq * to.column() + (to.lead + q) * c.outputs + block * BLOCK);
                    _mm512_storeu_ps(at, best[0]);
                    _mm512_storeu_ps(at.add(16), best[1]);
                }
            }
        }
    }
}

/// The first `N` of a tile's pointers.
#[cfg(target_arch = "x86_64")]
fn first<const N: usize>(b: &[*const f32; WIDE]) -> &[*const f32; N] {
    b[..N]
        .try_into()
        .expect(bug!("a tile is at most WIDE wide"))
}

/// A 32xT block of outputs: `a` is the packed weight block, `b` the T right-hand
/// columns; output `i` goes to `out + d[i]` (32 channels) for the `d` given.
///
/// # Safety
///
/// The CPU has AVX-512F; `a` points at `depth·32` readable floats, each `b[i]` at
/// `depth`, `bias` at 32, and each `out + d[i]` at 32 writable ones; `d.len() ≤ T`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn tile<const T: usize>(
    depth: usize,
    a: *const f32,
    b: &[*const f32; T],
    bias: *const f32,
    relu: bool,
    out: *mut f32,
    d: &[usize],
) {
    use std::arch::x86_64::*;
    let mut lo = [_mm512_setzero_ps(); T];
    let mut hi = [_mm512_setzero_ps(); T];
    // Pointers advance rather than being recomputed, so the loop carries no
    // multiplications (and no overflow checks in test builds).
    let mut a = a;
    let mut b = *b;
    for _ in 0..depth {
        // SAFETY: `a` and each `b[i]` advance `depth` times within the extents the
        // caller guarantees: 32 floats of `a`, one of each `b[i]`, per step.
        unsafe {
            let a0 = _mm512_loadu_ps(a);
            let a1 = _mm512_loadu_ps(a.add(16));
            // Weight blocks of the frame graph (96-128 KiB) do not stay in L1 from tile
            // to tile, so rows are fetched 8 ahead. A prefetch never faults, and the
            // wrapping offset makes no claim that the address is in bounds.
            _mm_prefetch::<_MM_HINT_T0>(a.wrapping_add(8 * BLOCK) as *const i8);
            _mm_prefetch::<_MM_HINT_T0>(a.wrapping_add(8 * BLOCK + 16) as *const i8);
            a = a.add(BLOCK);
            for i in 0..T {
                let x = _mm512_set1_ps(*b[i]);
                b[i] = b[i].add(1);
                lo[i] = _mm512_fmadd_ps(a0, x, lo[i]);
                hi[i] = _mm512_fmadd_ps(a1, x, hi[i]);
            }
        }
    }
    // SAFETY: `bias` has 32 floats; each `out + d[i]` 32 writable ones.
    unsafe {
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
}

/// This core's fp32 FMA throughput in GFLOP/s (2 flops per FMA), and the instruction set
/// measured: the bench's reference for "% of peak". FMA loops with 12 independent
/// accumulators, enough to hide the FMA latency.
pub fn fma_peak_gflops() -> (f64, &'static str) {
    #[cfg(target_arch = "x86_64")]
    {
        if available() {
            // SAFETY: the CPU has AVX-512F.
            return (unsafe { peak_avx512() }, "avx512f");
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU has AVX2 and FMA.
            return (unsafe { peak_avx2() }, "avx2+fma");
        }
    }
    (0.0, "unknown")
}

#[cfg(target_arch = "x86_64")]
const PEAK_ROUNDS: u64 = 20_000_000;

/// # Safety
///
/// The CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn peak_avx512() -> f64 {
    use std::arch::x86_64::*;
    let b = _mm512_set1_ps(0.999_999);
    let c = _mm512_set1_ps(1e-7);
    let mut acc = [_mm512_set1_ps(1.0); 12];
    let t = std::time::Instant::now();
    for _ in 0..PEAK_ROUNDS {
        for a in acc.iter_mut() {
            *a = _mm512_fmadd_ps(*a, b, c);
        }
    }
    let dt = t.elapsed().as_secs_f64();
    std::hint::black_box(acc);
    (PEAK_ROUNDS * 12) as f64 * 16.0 * 2.0 / dt / 1e9
}

/// # Safety
///
/// The CPU has AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn peak_avx2() -> f64 {
    use std::arch::x86_64::*;
    let b = _mm256_set1_ps(0.999_999);
    let c = _mm256_set1_ps(1e-7);
    let mut acc = [_mm256_set1_ps(1.0); 12];
    let t = std::time::Instant::now();
    for _ in 0..PEAK_ROUNDS {
        for a in acc.iter_mut() {
            *a = _mm256_fmadd_ps(*a, b, c);
        }
    }
    let dt = t.elapsed().as_secs_f64();
    std::hint::black_box(acc);
    (PEAK_ROUNDS * 12) as f64 * 8.0 * 2.0 / dt / 1e9
}
