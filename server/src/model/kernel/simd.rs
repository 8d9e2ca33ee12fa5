//! The SIMD kernels, AVX-512F (with its bfloat16 variant, AVX512-BF16) and AVX2+FMA: the
//! only unsafe code in facestream.
//!
//! The safety argument, once: every `unsafe` operation here is either a call of a
//! `#[target_feature]` function (`avx512f`, `avx512f,avx512bf16`, or `avx2,fma`), or a
//! load, store or offset of a raw pointer into a slice.
//! - The calls: each public function asserts [`has`] for its instruction set before it
//!   calls into this module's functions of that target feature, and those call only each
//!   other, the intrinsics of that set and the portable module's `#[inline(always)]` loops
//!   (safe code, compiled here for the wider registers).
//! - The pointers: each public function asserts, in O(1) and in every build, that the
//!   furthest read and the furthest write its inner function makes are inside the slices
//!   it was given (`check_conv`, and the length checks of the GRU gates). The inner
//!   functions' accesses are monotonic in their loop indices, so the furthest one bounds
//!   them all; each `# Safety` section says which extents it relies on.
//!
//! A failed check is a bug in facestream, never the client's input: it panics, which the
//! engine contains (the batch fails with INTERNAL, the worker restarts).

#![allow(unsafe_code)]
#![deny(unsafe_op_in_unsafe_fn)]

use super::{check_conv, portable, span, Activation, Conv, Isa, Shape, NARROW_TAPS};
#[cfg(target_arch = "x86_64")]
use super::{round_to_bf16, BLOCK, WIDE};

/// Whether this CPU has `isa` (std caches the answer). The portable path runs anywhere.
pub fn has(isa: Isa) -> bool {
    match isa {
        Isa::Portable => true,
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => {
            std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
        }
        #[cfg(not(target_arch = "x86_64"))]
        Isa::Avx512 | Isa::Avx2 => false,
    }
}

/// Whether this CPU has AVX512-BF16 (beside AVX-512F, which its functions also use).
pub fn has_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        has(Isa::Avx512) && std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

fn require(isa: Isa) {
    assert!(
        has(isa),
        bug!("a SIMD kernel called on a CPU without its instructions")
    );
}

/// The furthest read of a convolution's last output past its sequence's start.
fn conv_reach(c: &Conv, to: Shape) -> usize {
    let depth = span(c.kernel, c.inputs, 0);
    span(
        to.positions.saturating_sub(1),
        span(c.stride, c.inputs, 0),
        depth,
    )
}

/// The furthest read of a narrow convolution-and-pool's last output.
fn narrow_reach(c: &Conv, to: Shape) -> usize {
    assert!(
        c.inputs == 1 && c.kernel <= NARROW_TAPS,
        bug!("a narrow convolution with more than one input or too many taps")
    );
    span(
        span(to.positions, 2, 0).saturating_sub(1),
        c.stride,
        c.kernel,
    )
}

/// One convolution over `count` sequences laid out as `from` into `dst` laid out as
/// `to`, on `isa` (AVX-512F or AVX2+FMA; see [`super::conv`]).
pub fn conv(
    isa: Isa,
    c: &Conv,
    src: &[f32],
    from: Shape,
    dst: &mut [f32],
    to: Shape,
    count: usize,
) {
    require(isa);
    check_conv(c, src, from, dst, to, count, conv_reach(c, to));
    match isa {
        Isa::Portable => portable::conv(c, src, from, dst, to, count),
        // SAFETY: the CPU has AVX-512F (`require`), and `check_conv` bounds every read of
        // `src` and write of `dst` that `conv_avx512` makes, as its `# Safety` asks.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { conv_avx512(c, src, from, dst, to, count) },
        // SAFETY: the CPU has AVX2 and FMA, and the same bounds hold for `conv_avx2`.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { conv_avx2(c, src, from, dst, to, count) },
        #[cfg(not(target_arch = "x86_64"))]
        _ => unreachable!("require() refused it"),
    }
}

thread_local! {
    /// Each worker's input of the layer in hand, rounded to bfloat16 for
    /// [`conv_bf16`]: kept between calls so that a frame allocates nothing.
    static BF16_INPUT: std::cell::RefCell<Vec<u16>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// [`conv`] in bfloat16 on AVX512-BF16: `weights` is `c`'s [`Conv::bf16`] packing; the
/// inputs the call reads are rounded to bfloat16 first, the sums kept in f32.
pub fn conv_bf16(
    c: &Conv,
    weights: &[u32],
    src: &[f32],
    from: Shape,
    dst: &mut [f32],
    to: Shape,
    count: usize,
) {
    assert!(
        has_bf16(),
        bug!("the bfloat16 kernel called on a CPU without AVX512-BF16")
    );
    let reach = conv_reach(c, to);
    check_conv(c, src, from, dst, to, count, reach);
    let pairs = (c.kernel * c.inputs).div_ceil(2);
    assert_eq!(
        weights.len(),
        span(c.outputs / super::BLOCK, pairs, 0) * super::BLOCK,
        bug!("bfloat16 weights of a convolution")
    );
    if count == 0 || to.positions == 0 {
        return;
    }
    // What the calls read: up to the last output's reads, and one more for a depth that is
    // odd (its last pair's second input, multiplied by a zero weight).
    let read = span(count - 1, from.column(), reach);
    BF16_INPUT.with_borrow_mut(|input| {
        // Every entry but the last is overwritten below, so only the length is set (no
        // zeroing pass over the whole input on every call); the last is the odd depth's 0.
        input.truncate(read + 1);
        input.resize(read + 1, 0);
        input[read] = 0;
        #[cfg(target_arch = "x86_64")]
        {
            // SAFETY: the CPU has AVX-512F (`has_bf16`); the loop indexes with bounds checks.
            unsafe { round_avx512(&src[..read], &mut input[..read]) };
            // SAFETY: the CPU has AVX-512F and AVX512-BF16; `check_conv` bounded the reads
            // of the last output (`read` inputs, all converted, plus the one more
            // allocated) and its writes; `weights` has `outputs/32 · pairs · 32` entries.
            unsafe { conv_bf16_avx512(c, weights, input, from, dst, to, count) };
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (weights, dst, input);
    });
}

/// # Safety
///
/// The CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn round_avx512(src: &[f32], dst: &mut [u16]) {
    round_to_bf16(src, dst)
}

/// # Safety
///
/// As [`conv_avx512`], with AVX512-BF16 too, `src` holding the inputs as bfloat16 (one
/// more than the last output reads, for an odd depth's last pair) and `weights` the
/// `outputs/32 · ceil(depth/2) · 32` pairs of [`Conv::bf16`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn conv_bf16_avx512(
    c: &Conv,
    weights: &[u32],
    src: &[u16],
    from: Shape,
    dst: &mut [f32],
    to: Shape,
    count: usize,
) {
    let pairs = (c.kernel * c.inputs).div_ceil(2);
    let out = dst.as_mut_ptr();
    for_each_tile(c, from, to, count, BLOCK, [WIDE, 8, 4], |t| {
        // SAFETY: every `t.src[i]` is an output's first read, `2·pairs` inputs of which
        // lie within `src` (the caller converted the last output's reads and one more);
        // block `t.lane / 32` of `weights` is `pairs` rows of 32; `t.lane + 32 <= outputs
        // = bias.len()`; each `t.dst[i] + 32` is within an output's write, which the
        // caller bounds.
        unsafe {
            let b: [*const u16; WIDE] = std::array::from_fn(|i| src.as_ptr().add(t.src[i]));
            let (a, bias, d) = (
                weights.as_ptr().add(t.lane / BLOCK * pairs * BLOCK),
                c.bias.as_ptr().add(t.lane),
                &t.dst[..t.valid],
            );
            match t.width {
                WIDE => tile_bf16::<WIDE>(pairs, a, &b, bias, c.relu, out, d),
                8 => tile_bf16::<8>(pairs, a, first(&b), bias, c.relu, out, d),
                _ => tile_bf16::<4>(pairs, a, first(&b), bias, c.relu, out, d),
            }
        }
    });
}

/// [`tile`] in bfloat16: each step multiplies a pair of weight rows with a pair of inputs
/// (one `vdpbf16ps` per 16 outputs), `pairs` steps.
///
/// # Safety
///
/// The CPU has AVX-512F and AVX512-BF16; `a` points at `pairs·32` readable pairs, each
/// `b[i]` at `2·pairs` readable inputs, `bias` at 32 floats, and each `out + d[i]` at 32
/// writable ones; `d.len() ≤ T`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
#[inline]
unsafe fn tile_bf16<const T: usize>(
    pairs: usize,
    a: *const u32,
    b: &[*const u16; T],
    bias: *const f32,
    relu: bool,
    out: *mut f32,
    d: &[usize],
) {
    use std::arch::x86_64::*;
    let mut lo = [_mm512_setzero_ps(); T];
    let mut hi = [_mm512_setzero_ps(); T];
    let mut a = a;
    let mut b = *b;
    for _ in 0..pairs {
        // SAFETY: `a` advances 32 pairs and each `b[i]` two inputs per step, `pairs`
        // times, within the extents the caller guarantees; an input pair may start at an
        // odd index, hence the unaligned read. The casts between vector types of one size
        // reinterpret bits.
        unsafe {
            let a0: __m512bh = std::mem::transmute(_mm512_loadu_si512(a as *const __m512i));
            let a1: __m512bh = std::mem::transmute(_mm512_loadu_si512(a.add(16) as *const __m512i));
            _mm_prefetch::<_MM_HINT_T0>(a.wrapping_add(8 * BLOCK) as *const i8);
            _mm_prefetch::<_MM_HINT_T0>(a.wrapping_add(8 * BLOCK + 16) as *const i8);
            a = a.add(BLOCK);
            for i in 0..T {
                let pair = (b[i] as *const i32).read_unaligned();
                let x: __m512bh = std::mem::transmute(_mm512_set1_epi32(pair));
                b[i] = b[i].add(2);
                lo[i] = _mm512_dpbf16_ps(lo[i], a0, x);
                hi[i] = _mm512_dpbf16_ps(hi[i], a1, x);
            }
        }
    }
    // SAFETY: `bias` has 32 floats; each `out + d[i]` 32 writable ones.
    unsafe { store_tile(&lo, &hi, bias, relu, out, d) }
}

/// A convolution with one input channel and the 2-wide max-pool after it, in one pass
/// (see [`super::narrow_conv_pool`]).
pub fn narrow_conv_pool(
    isa: Isa,
    c: &Conv,
    src: &[f32],
    from: Shape,
    dst: &mut [f32],
    to: Shape,
    count: usize,
) {
    require(isa);
    check_conv(c, src, from, dst, to, count, narrow_reach(c, to));
    match isa {
        Isa::Portable => portable::narrow_conv_pool(c, src, from, dst, to, count),
        // SAFETY: AVX-512F is present, and `check_conv` bounds every read and write of
        // `narrow_conv_pool_avx512`, as its `# Safety` asks.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { narrow_conv_pool_avx512(c, src, from, dst, to, count) },
        // SAFETY: AVX2 and FMA are present; the function is the portable loop (indexed
        // with bounds checks) compiled for them.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { narrow_conv_pool_avx2(c, src, from, dst, to, count) },
        #[cfg(not(target_arch = "x86_64"))]
        _ => unreachable!("require() refused it"),
    }
}

/// `f` on every element of `xs` (absolute error under 1e-6).
pub fn activate(isa: Isa, f: Activation, xs: &mut [f32]) {
    require(isa);
    match isa {
        Isa::Portable => portable::activate(f, xs),
        // SAFETY: AVX-512F is present; the function indexes `xs` with bounds checks.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { activate_impl(f, xs) },
        // SAFETY: AVX2 and FMA are present; the same bounds-checked loop.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { activate_avx2(f, xs) },
        #[cfg(not(target_arch = "x86_64"))]
        _ => unreachable!("require() refused it"),
    }
}

/// One step of an ONNX GRU for one frame (see [`super::gru_gates`]).
pub fn gru_gates(isa: Isa, gx: &[f32], gh: &[f32], prev: &[f32], next: &mut [f32]) {
    let hidden = prev.len();
    assert!(
        gx.len() == 3 * hidden && gh.len() == 3 * hidden && next.len() == hidden,
        bug!("GRU gates")
    );
    require(isa);
    match isa {
        Isa::Portable => portable::gru_gates(gx, gh, prev, next),
        // SAFETY: AVX-512F is present; the function indexes its slices with bounds checks.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { gru_impl(gx, gh, prev, next) },
        // SAFETY: AVX2 and FMA are present; the same bounds-checked loop.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { gru_avx2(gx, gh, prev, next) },
        #[cfg(not(target_arch = "x86_64"))]
        _ => unreachable!("require() refused it"),
    }
}

/// # Safety
///
/// The CPU has AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn activate_avx2(f: Activation, xs: &mut [f32]) {
    portable::activate(f, xs)
}

/// # Safety
///
/// The CPU has AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gru_avx2(gx: &[f32], gh: &[f32], prev: &[f32], next: &mut [f32]) {
    portable::gru_gates(gx, gh, prev, next)
}

/// # Safety
///
/// The CPU has AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn narrow_conv_pool_avx2(
    c: &Conv,
    src: &[f32],
    from: Shape,
    dst: &mut [f32],
    to: Shape,
    count: usize,
) {
    portable::narrow_conv_pool(c, src, from, dst, to, count)
}

/// Outputs per AVX2 tile: 6 outputs of 16 channels are 12 of the 16 vector registers,
/// beside the two of the weight row and one broadcast.
#[cfg(target_arch = "x86_64")]
const WIDE2: usize = 6;

/// Outputs up to which an AVX2 convolution reads whole weight rows ([`rows_avx2`]): three
/// outputs of 32 channels are 12 of the 16 vector registers, beside the four of the row.
#[cfg(target_arch = "x86_64")]
const FEW2: usize = 3;

/// One tile of a convolution's outputs, as offsets: `width` outputs (the last
/// `width - valid` repeat the last valid one and are not stored) of `lanes` channels of
/// one 32-channel weight block.
#[cfg(target_arch = "x86_64")]
struct TilePlan {
    /// Into `packed`: the block's first row, at this tile's first lane.
    weights: usize,
    /// Into `bias` and into each output's 32-channel run: the tile's first lane.
    lane: usize,
    width: usize,
    valid: usize,
    /// Into the input: each output's first read.
    src: [usize; WIDE],
    /// Into the output: each output's first write (its first lane's).
    dst: [usize; WIDE],
}

/// Every tile of one convolution, weight blocks outside and outputs inside, so each block
/// is read from memory once per call and then from cache (what bounds a frame graph at
/// batch 1, where every weight serves one output or a few). Tiles are `widths[0]` wide;
/// the rest (a frame graph at batch 1 has few outputs per layer) go in `widths[1]` or
/// `widths[2]`, so little is computed only to be discarded. Both SIMD paths walk the
/// outputs this way; only their tiles differ.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn for_each_tile(
    c: &Conv,
    from: Shape,
    to: Shape,
    count: usize,
    lanes: usize,
    widths: [usize; 3],
    mut f: impl FnMut(&TilePlan),
) {
    let depth = c.kernel * c.inputs;
    let total = count * to.positions;
    let source =
        |n: usize| (n / to.positions) * from.column() + (n % to.positions) * c.stride * c.inputs;
    let target =
        |n: usize| (n / to.positions) * to.column() + (to.lead + n % to.positions) * c.outputs;
    for block in 0..c.outputs / BLOCK {
        for part in 0..BLOCK / lanes {
            let lane = block * BLOCK + part * lanes;
            let mut n = 0;
            while n < total {
                let left = total - n;
                let width = if left > widths[1] {
                    widths[0]
                } else if left > widths[2] {
                    widths[1]
                } else {
                    widths[2]
                };
                let valid = left.min(width);
                let mut t = TilePlan {
                    weights: block * depth * BLOCK + part * lanes,
                    lane,
                    width,
                    valid,
                    src: [0; WIDE],
                    dst: [0; WIDE],
                };
                for i in 0..width {
                    let m = n + i.min(valid - 1);
                    t.src[i] = source(m);
                    t.dst[i] = target(m) + lane;
                }
                f(&t);
                n += valid;
            }
        }
    }
}

/// # Safety
///
/// As [`conv_avx512`], with AVX2 and FMA instead of AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn conv_avx2(c: &Conv, src: &[f32], from: Shape, dst: &mut [f32], to: Shape, count: usize) {
    let depth = c.kernel * c.inputs;
    let out = dst.as_mut_ptr();
    if count * to.positions <= FEW2 {
        // At most three outputs in all (a frame graph's layers at batch 1, its narrowest
        // in small batches): each weight serves one output or a few, so the weights'
        // stream from memory is the cost. Whole 32-channel rows keep it one
        // sequential run per block, and no output is computed twice.
        for_each_tile(c, from, to, count, BLOCK, [FEW2, 2, 1], |t| {
            // SAFETY: as below, with whole rows: `t.weights` is a block's first row
            // (depth rows of 32 floats inside `packed`), `t.lane + 32 <= outputs =
            // bias.len()` (`outputs` is a multiple of 32 and `t.lane` a block's first),
            // and each `t.dst[i] + 32` is within an output's write.
            unsafe {
                let b: [*const f32; WIDE] = std::array::from_fn(|i| src.as_ptr().add(t.src[i]));
                let (a, bias, d) = (
                    c.packed.as_ptr().add(t.weights),
                    c.bias.as_ptr().add(t.lane),
                    &t.dst[..t.valid],
                );
                match t.width {
                    FEW2 => rows_avx2::<FEW2>(depth, a, first(&b), bias, c.relu, out, d),
                    2 => rows_avx2::<2>(depth, a, first(&b), bias, c.relu, out, d),
                    _ => rows_avx2::<1>(depth, a, first(&b), bias, c.relu, out, d),
                }
            }
        });
        return;
    }
    // Each 32-channel block is walked as two halves of 16, so the weights keep their
    // one packing.
    for_each_tile(c, from, to, count, 16, [WIDE2, 4, 2], |t| {
        // SAFETY: every `t.src[i]` is an output's first read, `depth` floats of which lie
        // within `src` (the caller bounds the last output's); `t.weights` is a block's
        // row at this half (depth rows of 32 floats, 16 read each, inside `packed`);
        // `t.lane + 16 <= outputs = bias.len()`; each `t.dst[i] + 16` is within an
        // output's write, which the caller bounds.
        unsafe {
            let b: [*const f32; WIDE] = std::array::from_fn(|i| src.as_ptr().add(t.src[i]));
            let (a, bias, d) = (
                c.packed.as_ptr().add(t.weights),
                c.bias.as_ptr().add(t.lane),
                &t.dst[..t.valid],
            );
            match t.width {
                WIDE2 => tile_avx2::<WIDE2>(depth, a, first(&b), bias, c.relu, out, d),
                4 => tile_avx2::<4>(depth, a, first(&b), bias, c.relu, out, d),
                _ => tile_avx2::<2>(depth, a, first(&b), bias, c.relu, out, d),
            }
        }
    });
}

/// A 16xT block of outputs on AVX2: `a` points at the first of `depth` weight rows of 32
/// floats, of which the first 16 are this half's; `b` the T right-hand columns; output
/// `i` goes to `out + d[i]` (16 channels).
///
/// # Safety
///
/// The CPU has AVX2 and FMA; `a` points at `(depth-1)·32 + 16` readable floats, each
/// `b[i]` at `depth`, `bias` at 16, and each `out + d[i]` at 16 writable ones; `d.len() ≤ T`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn tile_avx2<const T: usize>(
    depth: usize,
    a: *const f32,
    b: &[*const f32; T],
    bias: *const f32,
    relu: bool,
    out: *mut f32,
    d: &[usize],
) {
    use std::arch::x86_64::*;
    let mut lo = [_mm256_setzero_ps(); T];
    let mut hi = [_mm256_setzero_ps(); T];
    let mut a = a;
    let mut b = *b;
    for _ in 0..depth {
        // SAFETY: `a` advances one row (32 floats) and each `b[i]` one float per step,
        // `depth` times, within the extents the caller guarantees.
        unsafe {
            let a0 = _mm256_loadu_ps(a);
            let a1 = _mm256_loadu_ps(a.add(8));
            _mm_prefetch::<_MM_HINT_T0>(a.wrapping_add(8 * BLOCK) as *const i8);
            a = a.add(BLOCK);
            for i in 0..T {
                let x = _mm256_broadcast_ss(&*b[i]);
                b[i] = b[i].add(1);
                lo[i] = _mm256_fmadd_ps(a0, x, lo[i]);
                hi[i] = _mm256_fmadd_ps(a1, x, hi[i]);
            }
        }
    }
    // SAFETY: `bias` has 16 floats; each `out + d[i]` 16 writable ones.
    unsafe {
        let (b0, b1) = (_mm256_loadu_ps(bias), _mm256_loadu_ps(bias.add(8)));
        let floor = if relu {
            _mm256_setzero_ps()
        } else {
            _mm256_set1_ps(f32::NEG_INFINITY)
        };
        for (i, &at) in d.iter().enumerate() {
            _mm256_storeu_ps(out.add(at), _mm256_max_ps(_mm256_add_ps(lo[i], b0), floor));
            _mm256_storeu_ps(
                out.add(at + 8),
                _mm256_max_ps(_mm256_add_ps(hi[i], b1), floor),
            );
        }
    }
}

/// A 32xT block of outputs on AVX2, for layers of at most [`FEW2`] outputs: `a` points
/// at the first of `depth` weight rows of 32 floats, read whole; `b` the T right-hand
/// columns; output `i` goes to `out + d[i]` (32 channels). Each output sums its products
/// in the order [`tile_avx2`] does, so a frame is the same alone or in a batch.
///
/// # Safety
///
/// The CPU has AVX2 and FMA; `a` points at `depth·32` readable floats, each `b[i]` at
/// `depth`, `bias` at 32, and each `out + d[i]` at 32 writable ones; `d.len() ≤ T`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn rows_avx2<const T: usize>(
    depth: usize,
    a: *const f32,
    b: &[*const f32; T],
    bias: *const f32,
    relu: bool,
    out: *mut f32,
    d: &[usize],
) {
    use std::arch::x86_64::*;
    let mut acc = [[_mm256_setzero_ps(); 4]; T];
    let mut a = a;
    let mut b = *b;
    for _ in 0..depth {
        // SAFETY: `a` advances one row (32 floats) and each `b[i]` one float per step,
        // `depth` times, within the extents the caller guarantees.
        unsafe {
            let w: [__m256; 4] = std::array::from_fn(|q| _mm256_loadu_ps(a.add(8 * q)));
            _mm_prefetch::<_MM_HINT_T0>(a.wrapping_add(8 * BLOCK) as *const i8);
            _mm_prefetch::<_MM_HINT_T0>(a.wrapping_add(8 * BLOCK + 16) as *const i8);
            a = a.add(BLOCK);
            for i in 0..T {
                let x = _mm256_broadcast_ss(&*b[i]);
                b[i] = b[i].add(1);
                for q in 0..4 {
                    acc[i][q] = _mm256_fmadd_ps(w[q], x, acc[i][q]);
                }
            }
        }
    }
    // SAFETY: `bias` has 32 floats; each `out + d[i]` 32 writable ones.
    unsafe {
        let floor = if relu {
            _mm256_setzero_ps()
        } else {
            _mm256_set1_ps(f32::NEG_INFINITY)
        };
        for (sums, &at) in acc.iter().zip(d) {
            for (q, &sum) in sums.iter().enumerate() {
                let v = _mm256_add_ps(sum, _mm256_loadu_ps(bias.add(8 * q)));
                _mm256_storeu_ps(out.add(at + 8 * q), _mm256_max_ps(v, floor));
            }
        }
    }
}

/// # Safety
///
/// The CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn activate_impl(f: Activation, xs: &mut [f32]) {
    portable::activate(f, xs)
}

/// # Safety
///
/// The CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gru_impl(gx: &[f32], gh: &[f32], prev: &[f32], next: &mut [f32]) {
    portable::gru_gates(gx, gh, prev, next)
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
unsafe fn conv_avx512(
    c: &Conv,
    src: &[f32],
    from: Shape,
    dst: &mut [f32],
    to: Shape,
    count: usize,
) {
    let depth = c.kernel * c.inputs;
    let out = dst.as_mut_ptr();
    for_each_tile(c, from, to, count, BLOCK, [WIDE, 8, 4], |t| {
        // SAFETY: every `t.src[i]` is an output's first read, `depth` floats of which lie
        // within `src` (the caller bounds the last output's); `t.weights` is a block's
        // first row (depth rows of 32 floats inside `packed`); `t.lane + 32 <= outputs =
        // bias.len()`; each `t.dst[i] + 32` is within an output's write, which the caller
        // bounds.
        unsafe {
            let b: [*const f32; WIDE] = std::array::from_fn(|i| src.as_ptr().add(t.src[i]));
            let (a, bias, d) = (
                c.packed.as_ptr().add(t.weights),
                c.bias.as_ptr().add(t.lane),
                &t.dst[..t.valid],
            );
            match t.width {
                WIDE => tile::<WIDE>(depth, a, &b, bias, c.relu, out, d),
                8 => tile::<8>(depth, a, first(&b), bias, c.relu, out, d),
                _ => tile::<4>(depth, a, first(&b), bias, c.relu, out, d),
            }
        }
    });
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
unsafe fn narrow_conv_pool_avx512(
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
fn first<const N: usize, P>(b: &[*const P; WIDE]) -> &[*const P; N] {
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
    unsafe { store_tile(&lo, &hi, bias, relu, out, d) }
}

/// Stores a 32xT tile's sums with the bias added and, with `relu`, ReLU.
///
/// # Safety
///
/// The CPU has AVX-512F; `bias` points at 32 readable floats and each `out + d[i]` at 32
/// writable ones; `d.len() ≤ T`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn store_tile<const T: usize>(
    lo: &[std::arch::x86_64::__m512; T],
    hi: &[std::arch::x86_64::__m512; T],
    bias: *const f32,
    relu: bool,
    out: *mut f32,
    d: &[usize],
) {
    use std::arch::x86_64::*;
    // SAFETY: the extents the caller guarantees.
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

/// This core's fp32 FMA throughput in GFLOP/s (2 flops per FMA) with the registers of
/// `isa` (the portable path's are measured as AVX2's where the CPU has it, else not at
/// all): the bench's reference for "% of peak". FMA loops with 12 independent
/// accumulators, enough to hide the FMA latency.
pub fn fma_peak_gflops(isa: Isa) -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        if isa == Isa::Avx512 && has(Isa::Avx512) {
            // SAFETY: the CPU has AVX-512F.
            return unsafe { peak_avx512() };
        }
        if has(Isa::Avx2) {
            // SAFETY: the CPU has AVX2 and FMA.
            return unsafe { peak_avx2() };
        }
    }
    let _ = isa;
    0.0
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
