//! The arithmetic the lane kernel is generic over: [`Exact`] (correctly rounded operations
//! only, the scalar rollout's bits on every machine) and, on x86-64, the fast variants
//! [`Avx512Fast`] and [`Avx2Fast`] (reciprocal and reciprocal-square-root estimates refined by
//! one Newton step, fused multiply-add, a `2^x` polynomial: about 1e-7 relative error,
//! deterministic on one CPU model but not specified bit for bit across vendors).
//!
//! Every method works on whole lane arrays. The fast ones use `core::arch` intrinsics in
//! `#[inline(always)]` bodies: they are only ever inlined into the kernel entry points
//! compiled with the matching `#[target_feature]`, never called on their own.

// Index loops over `0..LANES` are the shape the vectoriser turns into SIMD.
#![allow(clippy::needless_range_loop)]

use crate::math::{select, sigmoid_lanes};

/// Teams per lane group.
pub const LANES: usize = 16;
pub type Lanes = [f32; LANES];
/// Integers per lane: rover ids, or lane masks (all ones, or 0).
pub type LaneIds = [u32; LANES];
const ZERO: Lanes = [0.0; LANES];

/// One lane row on a cache line of its own.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[repr(C, align(64))]
struct Row(Lanes);

/// A growable buffer of lane rows, each on a 64-byte boundary: a `Vec<Lanes>` is only
/// 4-byte aligned, so every 64-byte load or store of a row touched two cache lines (the
/// allocator's 16-byte blocks put them 16 or 48 bytes off). Derefs to `[Lanes]`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LaneBuf(Vec<Row>);

impl LaneBuf {
    /// Resizes to `len` rows, new ones `value`; keeps its allocation when it shrinks.
    pub fn resize(&mut self, len: usize, value: Lanes) {
        self.0.resize(len, Row(value));
    }

    /// Empties it, keeping its allocation.
    pub fn clear(&mut self) {
        self.0.clear();
    }
}

impl<'a> IntoIterator for &'a LaneBuf {
    type Item = &'a Lanes;
    type IntoIter = std::slice::Iter<'a, Lanes>;

    fn into_iter(self) -> Self::IntoIter {
        self.iter()
    }
}

impl std::ops::Deref for LaneBuf {
    type Target = [Lanes];

    fn deref(&self) -> &[Lanes] {
        // SAFETY: `Row` is `repr(C)` around one `Lanes` and exactly its size (64 bytes, no
        // padding), so `len` rows are `len` lane arrays, and more aligned than they need.
        unsafe { std::slice::from_raw_parts(self.0.as_ptr().cast::<Lanes>(), self.0.len()) }
    }
}

impl std::ops::DerefMut for LaneBuf {
    fn deref_mut(&mut self) -> &mut [Lanes] {
        // SAFETY: as in `deref`; the borrow of `self.0` is unique.
        unsafe { std::slice::from_raw_parts_mut(self.0.as_mut_ptr().cast::<Lanes>(), self.0.len()) }
    }
}

const _: () = assert!(size_of::<Row>() == size_of::<Lanes>() && align_of::<Row>() == 64);

/// The lane mask of `b`: all ones, or 0.
#[inline(always)]
pub(crate) fn lane_mask(b: bool) -> u32 {
    0u32.wrapping_sub(u32::from(b))
}

/// `a` where the lane mask `m` is all ones, `b` where it is 0, bit for bit.
#[inline(always)]
pub(crate) fn pick_bits(m: u32, a: f32, b: f32) -> f32 {
    f32::from_bits((a.to_bits() & m) | (b.to_bits() & !m))
}

/// Lane-wise operations of the rollout. The provided methods are the exact ones (correctly
/// rounded operations in the scalar rollout's order); the fast variants override the
/// arithmetic, and every wide variant overrides the data movement ([`LaneMath::transpose`],
/// [`LaneMath::below`]) with the same results.
pub trait LaneMath {
    /// The form of a value that [`LaneMath::over_distance`] takes: the value itself in the
    /// exact variants, half of it in the fast ones (their Newton step then needs no `0.5`).
    #[inline(always)]
    fn value_form(value: f32) -> f32 {
        value
    }

    /// `value / max(sqrt(d2), d_min)`, for `value` in the form [`LaneMath::value_form`] gives.
    #[inline(always)]
    fn over_distance(value: f32, mut d2: Lanes, d_min: f32) -> Lanes {
        // Plain loops, not `std::array::from_fn`, here and below: closures are not inlined by
        // force, and one compiled apart loses the kernel's target features.
        for l in 0..LANES {
            d2[l] = value / d2[l].sqrt().max(d_min);
        }
        d2
    }

    /// `acc + w * x`.
    #[inline(always)]
    fn mul_add(mut acc: Lanes, w: Lanes, x: Lanes) -> Lanes {
        for l in 0..LANES {
            acc[l] += w[l] * x[l];
        }
        acc
    }

    /// `a + b`.
    #[inline(always)]
    fn add(mut a: Lanes, b: Lanes) -> Lanes {
        for l in 0..LANES {
            a[l] += b[l];
        }
        a
    }

    /// `rx^2 + ry^2`.
    #[inline(always)]
    fn norm2(mut rx: Lanes, ry: Lanes) -> Lanes {
        for l in 0..LANES {
            rx[l] = rx[l] * rx[l] + ry[l] * ry[l];
        }
        rx
    }

    /// `(rx, ry)` in the frame of the heading `(cos, sin)`: `(rx cos + ry sin, ry cos - rx sin)`.
    #[inline(always)]
    fn rotate(rx: Lanes, ry: Lanes, cos: Lanes, sin: Lanes) -> (Lanes, Lanes) {
        let (mut u, mut v) = (ZERO, ZERO);
        for l in 0..LANES {
            u[l] = rx[l] * cos[l] + ry[l] * sin[l];
            v[l] = ry[l] * cos[l] - rx[l] * sin[l];
        }
        (u, v)
    }

    /// What [`LaneMath::bearing`] needs of a rover at `(x, y)` heading `(cos, sin)`: in the
    /// exact variants the four themselves.
    #[inline(always)]
    fn frame(x: Lanes, y: Lanes, cos: Lanes, sin: Lanes) -> [Lanes; 4] {
        [x, y, cos, sin]
    }

    /// `(u, v)` of an object at `(ox, oy)` as the rover of `frame` ([`LaneMath::frame`]) sees
    /// it: along its heading and to its left, for the quadrant alone. Exact: the difference
    /// `o - p`, then [`LaneMath::rotate`] (the scalar rollout's operations).
    #[inline(always)]
    fn bearing(frame: &[Lanes; 4], ox: Lanes, oy: Lanes) -> (Lanes, Lanes) {
        let [x, y, cos, sin] = frame;
        let (mut rx, mut ry) = (ZERO, ZERO);
        for l in 0..LANES {
            (rx[l], ry[l]) = (ox[l] - x[l], oy[l] - y[l]);
        }
        Self::rotate(rx, ry, *cos, *sin)
    }

    /// `1 / (1 + exp(-v))`.
    #[inline(always)]
    fn sigmoid(mut v: Lanes) -> Lanes {
        sigmoid_lanes(&mut v);
        v
    }

    /// Whether the lane kernel keeps the policies' weights scaled by `-log2 e`: each unit's
    /// sum then starts at its (scaled) bias and goes straight into [`LaneMath::logistic2`],
    /// with no bias added and no scaling after the sums. The exact variants keep the
    /// scalar rollout's weights and order.
    const SCALED_WEIGHTS: bool = false;

    /// `1 / (1 + 2^t)`, the sigmoid of `-t ln 2` (what a unit with scaled weights gives).
    #[inline(always)]
    fn logistic2(mut t: Lanes) -> Lanes {
        for l in 0..LANES {
            t[l] *= -std::f32::consts::LN_2;
        }
        Self::sigmoid(t)
    }

    /// The heading `(cos, sin)` after a step `(dx, dy)`: `(dx, dy) / |(dx, dy)|` where the
    /// step is longer than `min_step`, unchanged elsewhere.
    #[inline(always)]
    fn turn(dx: Lanes, dy: Lanes, min_step: f32, mut cos: Lanes, mut sin: Lanes) -> (Lanes, Lanes) {
        for l in 0..LANES {
            let len = (dx[l] * dx[l] + dy[l] * dy[l]).sqrt();
            let turn = len > min_step;
            cos[l] = select(turn, dx[l] / len, cos[l]);
            sin[l] = select(turn, dy[l] / len, sin[l]);
        }
        (cos, sin)
    }

    /// Bit `l` set where `v[l] < threshold`.
    #[inline(always)]
    fn below(v: Lanes, threshold: f32) -> u32 {
        let mut bits = 0;
        for l in 0..LANES {
            bits |= u32::from(v[l] < threshold) << l;
        }
        bits
    }

    /// `a > b ? a : b`, lane by lane (x86's `max`; what the rewards' maxima over states are).
    #[inline(always)]
    fn max(mut a: Lanes, b: Lanes) -> Lanes {
        for l in 0..LANES {
            a[l] = if a[l] > b[l] { a[l] } else { b[l] };
        }
        a
    }

    /// The lane mask (all ones, or 0) of `a[l] < b[l]`.
    #[inline(always)]
    fn less(a: &Lanes, b: &Lanes) -> LaneIds {
        let mut m = [0; LANES];
        for l in 0..LANES {
            m[l] = lane_mask(a[l] < b[l]);
        }
        m
    }

    /// The lane mask (all ones, or 0) of `ids[l] == id`.
    #[inline(always)]
    fn equal(ids: &LaneIds, id: u32) -> LaneIds {
        let mut m = [0; LANES];
        for l in 0..LANES {
            m[l] = lane_mask(ids[l] == id);
        }
        m
    }

    /// `a` where the lane mask `m` is all ones, `b` where it is 0, bit for bit.
    #[inline(always)]
    fn pick(m: &LaneIds, mut a: Lanes, b: Lanes) -> Lanes {
        for l in 0..LANES {
            a[l] = pick_bits(m[l], a[l], b[l]);
        }
        a
    }

    /// Adds `value` to the quadrant accumulator of `(u, v)` (`u` along the heading, `v` to
    /// its left), lane by lane, without branches: quadrant 1 where `u <= 0 < v`, 2 where
    /// `u < 0, v <= 0`, 3 where `u >= 0 > v`, 0 elsewhere (the fast variants: see
    /// [`Avx512Fast::add_quadrant`]). The sums come out of [`LaneMath::finish_quadrants`].
    #[inline(always)]
    fn add_quadrant(acc: &mut [Lanes; 4], u: &Lanes, v: &Lanes, value: &Lanes) {
        for l in 0..LANES {
            let (u, v, val) = (u[l], v[l], value[l]);
            // Bitwise `&`, not `&&`: no short-circuit branches inside the lane loop.
            let q1 = (u <= 0.0) & (v > 0.0);
            let q2 = (u < 0.0) & (v <= 0.0);
            let q3 = (u >= 0.0) & (v < 0.0);
            let q0 = !(q1 | q2 | q3);
            acc[0][l] += select(q0, val, 0.0);
            acc[1][l] += select(q1, val, 0.0);
            acc[2][l] += select(q2, val, 0.0);
            acc[3][l] += select(q3, val, 0.0);
        }
    }

    /// Whether [`LaneMath::add_quadrant`] keeps running totals rather than the four sums
    /// ([`Avx2Fast`]): [`LaneMath::finish_quadrants`] then takes their differences, which round
    /// at the scale of all the values, not of each quadrant's.
    const QUADRANT_TOTALS: bool = false;

    /// The four quadrant sums from what [`LaneMath::add_quadrant`] accumulated from zeros:
    /// the accumulators themselves, unless [`LaneMath::QUADRANT_TOTALS`].
    #[inline(always)]
    fn finish_quadrants(acc: [Lanes; 4]) -> [Lanes; 4] {
        acc
    }

    /// `out[place[r]][l] = rows[l * row_len + r]` for the first `rows.len() / row_len` teams
    /// `l`, zero in the other lanes, for `r < min(row_len, out.len())`: team-major weights
    /// into lane layout, each row where `place` puts it.
    #[inline(always)]
    fn transpose(rows: &[f32], row_len: usize, out: &mut [Lanes], place: &[u32]) {
        transpose_scalar(rows, row_len, out, place, 0);
    }
}

/// [`LaneMath::transpose`] of rows `from..` one float at a time.
#[inline(always)]
fn transpose_scalar(rows: &[f32], row_len: usize, out: &mut [Lanes], place: &[u32], from: usize) {
    let teams = rows.len() / row_len.max(1);
    // Row by row (contiguous stores, strided loads): a scatter per team was 17% of the kernel.
    for (r, &at) in place.iter().enumerate().take(out.len().min(row_len)).skip(from) {
        let row = &mut out[at as usize];
        for l in 0..LANES {
            row[l] = if l < teams { rows[l * row_len + r] } else { 0.0 };
        }
    }
}

/// Correctly rounded operations in the scalar rollout's order, scalar data movement.
pub struct Exact;

impl LaneMath for Exact {}

/// [`Exact`] arithmetic with AVX2 data movement: the same bits.
#[cfg(target_arch = "x86_64")]
pub struct ExactAvx2;

#[cfg(target_arch = "x86_64")]
impl LaneMath for ExactAvx2 {
    #[inline(always)]
    fn below(v: Lanes, threshold: f32) -> u32 {
        // SAFETY: only inlined into kernels compiled with AVX2 (see the module doc).
        unsafe { avx2::below(v, threshold) }
    }

    // As an intrinsic, so the lane rewards' insertion network is not vectorised across its
    // slots (see the AVX-512 `less`).
    #[inline(always)]
    fn less(a: &Lanes, b: &Lanes) -> LaneIds {
        use std::arch::x86_64::*;
        // SAFETY: only inlined into kernels compiled with AVX2 (see the module doc).
        unsafe {
            let (a, b) = (avx2::load(*a), avx2::load(*b));
            let mut out = [0; LANES];
            for h in 0..2 {
                let m = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_LT_OQ>(a[h], b[h]));
                _mm256_storeu_si256(out.as_mut_ptr().add(8 * h).cast(), m);
            }
            out
        }
    }

    // `max`, `equal` and `pick` as intrinsics too: as lane loops, `acc = max(x, acc)` on
    // memory (the lane rewards' maxima over states) became a compare and a masked store
    // (`vmaskmovps`), about 1 cycle on Intel and tens on AMD Zen 3, where it was 40% of the
    // reward scoring's time. `vmaxps` is `a > b ? a : b` (with `b` for equal values and NaNs),
    // the lane loop's bits.
    #[inline(always)]
    fn max(a: Lanes, b: Lanes) -> Lanes {
        use std::arch::x86_64::*;
        // SAFETY: only inlined into kernels compiled with AVX2 (see the module doc).
        unsafe {
            let (a, b) = (avx2::load(a), avx2::load(b));
            avx2::store([_mm256_max_ps(a[0], b[0]), _mm256_max_ps(a[1], b[1])])
        }
    }

    #[inline(always)]
    fn equal(ids: &LaneIds, id: u32) -> LaneIds {
        use std::arch::x86_64::*;
        // SAFETY: 16 readable and writable `u32`s; the caller runs with AVX2.
        unsafe {
            let id = _mm256_set1_epi32(id as i32);
            let mut out = [0; LANES];
            for h in 0..2 {
                let ids = _mm256_loadu_si256(ids.as_ptr().add(8 * h).cast());
                _mm256_storeu_si256(out.as_mut_ptr().add(8 * h).cast(), _mm256_cmpeq_epi32(ids, id));
            }
            out
        }
    }

    #[inline(always)]
    fn pick(m: &LaneIds, a: Lanes, b: Lanes) -> Lanes {
        use std::arch::x86_64::*;
        // SAFETY: as above. `blendv` takes each lane's sign bit: the masks are all ones or 0.
        unsafe {
            let (a, b) = (avx2::load(a), avx2::load(b));
            let mut out = b;
            for h in 0..2 {
                let m = _mm256_castsi256_ps(_mm256_loadu_si256(m.as_ptr().add(8 * h).cast()));
                out[h] = _mm256_blendv_ps(b[h], a[h], m);
            }
            avx2::store(out)
        }
    }

    // `mul_add` and `add` as intrinsics (a separate multiply and add, correctly rounded: the
    // same bits): written as lane loops, a loop around them (the forward pass's units) was
    // vectorised across its iterations instead, with gathers.
    #[inline(always)]
    fn mul_add(acc: Lanes, w: Lanes, x: Lanes) -> Lanes {
        use std::arch::x86_64::*;
        // SAFETY: only inlined into kernels compiled with AVX2 (see the module doc).
        unsafe {
            let (acc, w, x) = (avx2::load(acc), avx2::load(w), avx2::load(x));
            avx2::store([
                _mm256_add_ps(acc[0], _mm256_mul_ps(w[0], x[0])),
                _mm256_add_ps(acc[1], _mm256_mul_ps(w[1], x[1])),
            ])
        }
    }

    #[inline(always)]
    fn add(a: Lanes, b: Lanes) -> Lanes {
        use std::arch::x86_64::*;
        // SAFETY: as above.
        unsafe {
            let (a, b) = (avx2::load(a), avx2::load(b));
            avx2::store([_mm256_add_ps(a[0], b[0]), _mm256_add_ps(a[1], b[1])])
        }
    }

    #[inline(always)]
    fn transpose(rows: &[f32], row_len: usize, out: &mut [Lanes], place: &[u32]) {
        // SAFETY: only inlined into kernels compiled with AVX2 (see the module doc).
        unsafe { avx2::transpose(rows, row_len, out, place) }
    }
}

/// [`Exact`] arithmetic with AVX-512 data movement: the same bits.
#[cfg(target_arch = "x86_64")]
pub struct ExactAvx512;

#[cfg(target_arch = "x86_64")]
impl LaneMath for ExactAvx512 {
    // As in [`ExactAvx2`].
    #[inline(always)]
    fn mul_add(acc: Lanes, w: Lanes, x: Lanes) -> Lanes {
        use std::arch::x86_64::*;
        // SAFETY: only inlined into kernels compiled with AVX-512F (see the module doc).
        unsafe { avx512::store(_mm512_add_ps(avx512::load(acc), _mm512_mul_ps(avx512::load(w), avx512::load(x)))) }
    }

    #[inline(always)]
    fn add(a: Lanes, b: Lanes) -> Lanes {
        use std::arch::x86_64::*;
        // SAFETY: as above.
        unsafe { avx512::store(_mm512_add_ps(avx512::load(a), avx512::load(b))) }
    }

    #[inline(always)]
    fn add_quadrant(acc: &mut [Lanes; 4], u: &Lanes, v: &Lanes, value: &Lanes) {
        // SAFETY: only inlined into kernels compiled with AVX-512F (see the module doc).
        unsafe { avx512::add_quadrant(acc, u, v, value) }
    }

    // `less`, `max`, `equal` and `pick` as intrinsics: as lane loops, the lane rewards' loops
    // around them (over the slots, over the rovers) were vectorised across their iterations,
    // with gathers and scatters.
    #[inline(always)]
    fn max(a: Lanes, b: Lanes) -> Lanes {
        use std::arch::x86_64::*;
        // SAFETY: only inlined into kernels compiled with AVX-512F (see the module doc).
        unsafe { avx512::store(_mm512_max_ps(avx512::load(a), avx512::load(b))) }
    }

    #[inline(always)]
    fn less(a: &Lanes, b: &Lanes) -> LaneIds {
        use std::arch::x86_64::*;
        // SAFETY: 16 writable `u32`s; the caller runs with AVX-512F.
        unsafe { avx512::lane_masks(_mm512_cmp_ps_mask::<_CMP_LT_OQ>(avx512::load(*a), avx512::load(*b))) }
    }

    #[inline(always)]
    fn equal(ids: &LaneIds, id: u32) -> LaneIds {
        use std::arch::x86_64::*;
        // SAFETY: 16 readable and writable `u32`s; the caller runs with AVX-512F.
        unsafe {
            let ids = _mm512_loadu_si512(ids.as_ptr().cast());
            avx512::lane_masks(_mm512_cmpeq_epi32_mask(ids, _mm512_set1_epi32(id as i32)))
        }
    }

    #[inline(always)]
    fn pick(m: &LaneIds, a: Lanes, b: Lanes) -> Lanes {
        use std::arch::x86_64::*;
        // SAFETY: as above.
        unsafe {
            let m = _mm512_movepi32_mask(_mm512_loadu_si512(m.as_ptr().cast()));
            avx512::store(_mm512_mask_blend_ps(m, avx512::load(b), avx512::load(a)))
        }
    }

    #[inline(always)]
    fn below(v: Lanes, threshold: f32) -> u32 {
        // SAFETY: only inlined into kernels compiled with AVX-512F (see the module doc).
        unsafe { avx512::below(v, threshold) }
    }

    #[inline(always)]
    fn transpose(rows: &[f32], row_len: usize, out: &mut [Lanes], place: &[u32]) {
        // SAFETY: as above.
        unsafe { avx512::transpose(rows, row_len, out, place) }
    }
}

/// `2^f` on `0 <= f < 1`: `1 + f P(f)`, `P` of degree 4 fitted for the least largest relative
/// error (Lawson's iteration of weighted least squares on 4,000 Chebyshev nodes, in `f64`:
/// 8.2e-8 in exact arithmetic, about 1.2e-7 evaluated in `f32` with FMAs), highest first. With `f = t - floor(t)`, `2^t = 2^f 2^floor(t)`: one `vreduceps` gives `f` and
/// `vscalefps` takes `floor(t)` by itself.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::excessive_precision)]
const EXP2_POLY: [f32; 5] = [1.867_130_05e-3, 9.017_030_708e-3, 5.579_991_266e-2, 0.240_164_443_9, 0.693_151_295_2];
/// Sigmoid arguments are clamped to `|x log2 e| <= 100`: beyond, `f32` sigmoids are 0 or 1
/// to within 1e-30, and `2^t` stays far from overflow and subnormals.
#[cfg(target_arch = "x86_64")]
const EXP2_LIMIT: f32 = 100.0;

/// The AVX-512 fast arithmetic: `rsqrt14` / `rcp14` plus one Newton step, `scalef` for `2^n`.
///
/// Its quadrants (and [`Avx2Fast`]'s) come from two signs: 0 where `u >= 0, v >= 0`, 1 where
/// `u < 0 <= v`, 2 where `u < 0, v < 0`, 3 where `u >= 0 > v`. That is the exact quadrants
/// everywhere but on the rays `u = 0 < v` (0 here, 1 there) and `u < 0 = v` (1 here, 2
/// there), where the variant's own rounding of `(u, v)` decides anyway; an object at the
/// rover itself is in quadrant 0 in both. Each sum adds the same values in the same order
/// as in the exact variants (the others add `+0`, which leaves a sum of non-negative values
/// as it is); [`Avx2Fast`] keeps running totals instead and takes their differences.
#[cfg(target_arch = "x86_64")]
pub struct Avx512Fast;

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::{EXP2_LIMIT, EXP2_POLY, Lanes};

    #[inline(always)]
    pub(super) unsafe fn load(v: Lanes) -> __m512 {
        // SAFETY: `v` is 16 readable floats; the caller runs with AVX-512F.
        unsafe { _mm512_loadu_ps(v.as_ptr()) }
    }

    #[inline(always)]
    pub(super) unsafe fn store(x: __m512) -> Lanes {
        let mut v = [0.0; 16];
        // SAFETY: `v` is 16 writable floats; the caller runs with AVX-512F.
        unsafe { _mm512_storeu_ps(v.as_mut_ptr(), x) };
        v
    }

    /// The lane masks (all ones, or 0) of the bits of `m`.
    #[inline(always)]
    pub(super) unsafe fn lane_masks(m: __mmask16) -> super::LaneIds {
        let mut out = [0; 16];
        // SAFETY: `out` is 16 writable `u32`s; the caller runs with AVX-512F.
        unsafe { _mm512_storeu_si512(out.as_mut_ptr().cast(), _mm512_maskz_set1_epi32(m, -1)) };
        out
    }

    #[inline(always)]
    pub(super) unsafe fn below(v: Lanes, threshold: f32) -> u32 {
        // SAFETY: register-only intrinsics; the caller runs with AVX-512F.
        unsafe { _mm512_cmp_ps_mask::<_CMP_LT_OQ>(load(v), _mm512_set1_ps(threshold)) as u32 }
    }

    /// [`super::LaneMath::add_quadrant`] with mask registers: each quadrant is two compares
    /// (the second under the first's mask) and one masked add. Where a lane's quadrant differs,
    /// its accumulator is left as it is, which is what adding `+0.0` to a sum of positive
    /// values does: the same bits as the default.
    #[inline(always)]
    pub(super) unsafe fn add_quadrant(acc: &mut [Lanes; 4], u: &Lanes, v: &Lanes, value: &Lanes) {
        // SAFETY: loads and stores of whole lane arrays; the caller runs with AVX-512F.
        unsafe {
            let (u, v, value, zero) = (load(*u), load(*v), load(*value), _mm512_setzero_ps());
            let q1 = _mm512_mask_cmp_ps_mask::<_CMP_GT_OQ>(_mm512_cmp_ps_mask::<_CMP_LE_OQ>(u, zero), v, zero);
            let q2 = _mm512_mask_cmp_ps_mask::<_CMP_LE_OQ>(_mm512_cmp_ps_mask::<_CMP_LT_OQ>(u, zero), v, zero);
            let q3 = _mm512_mask_cmp_ps_mask::<_CMP_LT_OQ>(_mm512_cmp_ps_mask::<_CMP_GE_OQ>(u, zero), v, zero);
            let q0 = !(q1 | q2 | q3);
            for (a, q) in acc.iter_mut().zip([q0, q1, q2, q3]) {
                let sum = load(*a);
                *a = store(_mm512_mask_add_ps(sum, q, sum, value));
            }
        }
    }

    /// [`super::LaneMath::transpose`]: 16 x 16 blocks in registers (four shuffle stages),
    /// the rest one float at a time.
    #[inline(always)]
    pub(super) unsafe fn transpose(rows: &[f32], row_len: usize, out: &mut [Lanes], place: &[u32]) {
        let teams = rows.len() / row_len.max(1);
        if teams > 16 || rows.len() != teams * row_len {
            return super::transpose_scalar(rows, row_len, out, place, 0);
        }
        let blocks = out.len().min(row_len).min(place.len()) / 16;
        // Lanes past `teams` are zero, as in the scalar transpose: masked loads with an empty
        // mask, which touch no memory. (A loop of `teams` loads kept the rows on the stack.)
        let mut masks = [0 as __mmask16; 16];
        for m in masks.iter_mut().take(teams) {
            *m = 0xFFFF;
        }
        for b in 0..blocks {
            // SAFETY: lane l < teams reads rows[l * row_len + 16 b .. + 16], inside `rows`
            // since 16 b + 16 <= row_len; the other lanes read nothing; the caller runs with
            // AVX-512F.
            unsafe {
                // Plain loops, not `std::array::from_fn`: its closures were compiled apart,
                // without AVX-512, and every load became a function call.
                let mut r = [_mm512_setzero_ps(); 16];
                for (l, row) in r.iter_mut().enumerate() {
                    *row = _mm512_maskz_loadu_ps(masks[l], rows.as_ptr().wrapping_add(l * row_len + 16 * b));
                }
                // Stage 1, within 128-bit lanes: pairs of rows interleaved.
                let mut t = [_mm512_setzero_ps(); 16];
                for (i, x) in t.iter_mut().enumerate() {
                    let (a, c) = (r[i & !1], r[i | 1]);
                    *x = if i % 2 == 0 { _mm512_unpacklo_ps(a, c) } else { _mm512_unpackhi_ps(a, c) };
                }
                // Stage 2: u[4q + c] holds, in 128-bit lane k, column 4k + c of rows 4q..4q+4.
                let mut u = [_mm512_setzero_ps(); 16];
                for (i, x) in u.iter_mut().enumerate() {
                    let (q, c) = (i / 4, i % 4);
                    let (a, d) = (t[4 * q + c / 2], t[4 * q + 2 + c / 2]);
                    *x = if c % 2 == 0 { _mm512_shuffle_ps::<0x44>(a, d) } else { _mm512_shuffle_ps::<0xEE>(a, d) };
                }
                // Stages 3 and 4: gather the four 128-bit lanes of each column.
                for c in 0..4 {
                    let v0 = _mm512_shuffle_f32x4::<0x88>(u[c], u[4 + c]);
                    let v1 = _mm512_shuffle_f32x4::<0xDD>(u[c], u[4 + c]);
                    let w0 = _mm512_shuffle_f32x4::<0x88>(u[8 + c], u[12 + c]);
                    let w1 = _mm512_shuffle_f32x4::<0xDD>(u[8 + c], u[12 + c]);
                    let at = |k: usize| place[16 * b + k] as usize;
                    out[at(c)] = store(_mm512_shuffle_f32x4::<0x88>(v0, w0));
                    out[at(4 + c)] = store(_mm512_shuffle_f32x4::<0x88>(v1, w1));
                    out[at(8 + c)] = store(_mm512_shuffle_f32x4::<0xDD>(v0, w0));
                    out[at(12 + c)] = store(_mm512_shuffle_f32x4::<0xDD>(v1, w1));
                }
            }
        }
        super::transpose_scalar(rows, row_len, out, place, 16 * blocks);
    }

    /// `1 / sqrt(x)` for `x > 0`: estimate (relative error 2^-14) and one Newton step.
    #[inline(always)]
    pub(super) unsafe fn rsqrt(x: __m512) -> __m512 {
        // SAFETY: register-only intrinsics; the caller runs with AVX-512F.
        unsafe {
            let y = _mm512_rsqrt14_ps(x);
            let half_xy = _mm512_mul_ps(_mm512_mul_ps(_mm512_set1_ps(0.5), x), y);
            _mm512_mul_ps(y, _mm512_fnmadd_ps(half_xy, y, _mm512_set1_ps(1.5)))
        }
    }

    /// `1 / (1 + 2^t)`.
    #[inline(always)]
    pub(super) unsafe fn logistic2(t: __m512) -> __m512 {
        // SAFETY: register-only intrinsics; the caller runs with AVX-512F.
        unsafe {
            // `|t|` clamped, the sign kept: one `vrangeps` for a `max` and a `min` (immediate
            // `0b00_10`: the smaller magnitude, with the sign of `t`).
            let t = _mm512_range_ps::<0b0010>(t, _mm512_set1_ps(EXP2_LIMIT));
            // `f = t - floor(t)` (immediate: no fraction bits kept, rounding down, no
            // precision exception), exact; `scalef` multiplies by `2^floor(t)`.
            let f = _mm512_reduce_ps::<0b0000_1001>(t);
            let mut p = _mm512_set1_ps(EXP2_POLY[0]);
            for &c in &EXP2_POLY[1..] {
                p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(c));
            }
            let e = _mm512_scalef_ps(_mm512_fmadd_ps(p, f, _mm512_set1_ps(1.0)), t);
            let d = _mm512_add_ps(e, _mm512_set1_ps(1.0));
            let r = _mm512_rcp14_ps(d);
            _mm512_mul_ps(r, _mm512_fnmadd_ps(d, r, _mm512_set1_ps(2.0)))
        }
    }
}

#[cfg(target_arch = "x86_64")]
impl LaneMath for Avx512Fast {
    #[inline(always)]
    fn value_form(value: f32) -> f32 {
        0.5 * value
    }

    /// `value = v / 2`: `v / sqrt(x) = (value r) (3 - x r^2)` with `r` the estimate of
    /// `1 / sqrt(x)`: the Newton step with the value folded in.
    #[inline(always)]
    fn over_distance(value: f32, d2: Lanes, d_min: f32) -> Lanes {
        use std::arch::x86_64::*;
        // SAFETY: only inlined into kernels compiled with AVX-512F (see the module doc).
        unsafe {
            let x = _mm512_max_ps(avx512::load(d2), _mm512_set1_ps(d_min * d_min));
            let r = _mm512_rsqrt14_ps(x);
            let refine = _mm512_fnmadd_ps(_mm512_mul_ps(x, r), r, _mm512_set1_ps(3.0));
            avx512::store(_mm512_mul_ps(_mm512_mul_ps(r, _mm512_set1_ps(value)), refine))
        }
    }

    #[inline(always)]
    fn norm2(rx: Lanes, ry: Lanes) -> Lanes {
        use std::arch::x86_64::*;
        // SAFETY: as above.
        unsafe {
            let (x, y) = (avx512::load(rx), avx512::load(ry));
            avx512::store(_mm512_fmadd_ps(x, x, _mm512_mul_ps(y, y)))
        }
    }

    #[inline(always)]
    fn rotate(rx: Lanes, ry: Lanes, cos: Lanes, sin: Lanes) -> (Lanes, Lanes) {
        use std::arch::x86_64::*;
        // SAFETY: as above.
        unsafe {
            let (x, y, c, s) = (avx512::load(rx), avx512::load(ry), avx512::load(cos), avx512::load(sin));
            (
                avx512::store(_mm512_fmadd_ps(x, c, _mm512_mul_ps(y, s))),
                avx512::store(_mm512_fmsub_ps(y, c, _mm512_mul_ps(x, s))),
            )
        }
    }

    /// The rover's own position in its frame, `(a, b) = (x cos + y sin, y cos - x sin)`, and
    /// its heading: [`Avx512Fast::bearing`] then takes four operations instead of six.
    #[inline(always)]
    fn frame(x: Lanes, y: Lanes, cos: Lanes, sin: Lanes) -> [Lanes; 4] {
        let (a, b) = Self::rotate(x, y, cos, sin);
        [a, b, cos, sin]
    }

    /// In the rotated frame: `u = ox cos + (oy sin - a)`, `v = oy cos - (ox sin + b)`. The
    /// subtraction happens at the scale of the coordinates, not of the difference: `u` and `v`
    /// are within a few units in the last place of the world's size (rather than of the
    /// distance), which only moves where an object right on a quadrant's edge is counted.
    /// Only the rovers' sensing takes it: their values come from [`LaneMath::over_distance`]
    /// of the pair's difference. The POIs' values need the distance, which the rotated frame
    /// would give with the same absolute error: in a large world, a large relative one.
    #[inline(always)]
    fn bearing(frame: &[Lanes; 4], ox: Lanes, oy: Lanes) -> (Lanes, Lanes) {
        use std::arch::x86_64::*;
        // SAFETY: as above.
        unsafe {
            // Loads one by one, not `frame.map(..)`: closures lose the target features.
            let (a, b, c, s) =
                (avx512::load(frame[0]), avx512::load(frame[1]), avx512::load(frame[2]), avx512::load(frame[3]));
            let (x, y) = (avx512::load(ox), avx512::load(oy));
            let u = _mm512_fmadd_ps(x, c, _mm512_fmsub_ps(y, s, a));
            let v = _mm512_fmsub_ps(y, c, _mm512_fmadd_ps(x, s, b));
            (avx512::store(u), avx512::store(v))
        }
    }

    #[inline(always)]
    fn mul_add(acc: Lanes, w: Lanes, x: Lanes) -> Lanes {
        use std::arch::x86_64::*;
        // SAFETY: as above.
        unsafe { avx512::store(_mm512_fmadd_ps(avx512::load(w), avx512::load(x), avx512::load(acc))) }
    }

    #[inline(always)]
    fn add(a: Lanes, b: Lanes) -> Lanes {
        // One correctly rounded add either way.
        ExactAvx512::add(a, b)
    }

    #[inline(always)]
    fn sigmoid(v: Lanes) -> Lanes {
        // `0 + v k` is the product `v k`.
        Self::logistic2(Self::mul_add(ZERO, v, [-std::f32::consts::LOG2_E; LANES]))
    }

    const SCALED_WEIGHTS: bool = true;

    #[inline(always)]
    fn logistic2(t: Lanes) -> Lanes {
        // SAFETY: as above.
        unsafe { avx512::store(avx512::logistic2(avx512::load(t))) }
    }

    #[inline(always)]
    fn turn(dx: Lanes, dy: Lanes, min_step: f32, cos: Lanes, sin: Lanes) -> (Lanes, Lanes) {
        use std::arch::x86_64::*;
        // SAFETY: as above.
        unsafe {
            let (x, y) = (avx512::load(dx), avx512::load(dy));
            let d2 = _mm512_fmadd_ps(x, x, _mm512_mul_ps(y, y));
            let turn = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(d2, _mm512_set1_ps(min_step * min_step));
            // Lanes that keep their heading get a square root of `min_step^2`, not of a tiny or
            // zero `d2`: the Newton step's `0.5 d2` would be subnormal there (padding lanes of
            // a part group do not move), and a subnormal costs a microcode assist each time:
            // these few lines took 11% of the kernel's time.
            let inv = avx512::rsqrt(_mm512_max_ps(d2, _mm512_set1_ps(min_step * min_step)));
            (
                avx512::store(_mm512_mask_mul_ps(avx512::load(cos), turn, x, inv)),
                avx512::store(_mm512_mask_mul_ps(avx512::load(sin), turn, y, inv)),
            )
        }
    }
    /// Three compares, one split of `value` and four masked adds (the exact one takes six
    /// compares, four mask operations and four masked adds), in the fast quadrants (see
    /// [`Avx512Fast`]).
    #[inline(always)]
    fn add_quadrant(acc: &mut [Lanes; 4], u: &Lanes, v: &Lanes, value: &Lanes) {
        use std::arch::x86_64::*;
        // SAFETY: as above.
        unsafe {
            let (u, v, value, zero) = (avx512::load(*u), avx512::load(*v), avx512::load(*value), _mm512_setzero_ps());
            let right = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(u, zero);
            let left = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(u, zero);
            // `value` where `v >= 0`, `+0` elsewhere; and the rest, `value - upper`: exact.
            let upper = _mm512_maskz_mov_ps(_mm512_cmp_ps_mask::<_CMP_GE_OQ>(v, zero), value);
            let lower = _mm512_sub_ps(value, upper);
            for (a, (m, x)) in acc.iter_mut().zip([(right, upper), (left, upper), (left, lower), (right, lower)]) {
                let sum = avx512::load(*a);
                *a = avx512::store(_mm512_mask_add_ps(sum, m, sum, x));
            }
        }
    }

    #[inline(always)]
    fn below(v: Lanes, threshold: f32) -> u32 {
        ExactAvx512::below(v, threshold)
    }

    #[inline(always)]
    fn transpose(rows: &[f32], row_len: usize, out: &mut [Lanes], place: &[u32]) {
        ExactAvx512::transpose(rows, row_len, out, place)
    }
}

/// The AVX2 + FMA fast arithmetic: `rsqrtps` / `rcpps` (relative error 2^-12) plus one Newton
/// step, on two 8-lane halves.
#[cfg(target_arch = "x86_64")]
pub struct Avx2Fast;

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{EXP2_LIMIT, EXP2_POLY, Lanes};

    /// [`super::LaneMath::transpose`]: 8 x 8 blocks in registers (unpack, shuffle, lane
    /// permute), two per 16 teams, the rest one float at a time.
    #[inline(always)]
    pub(super) unsafe fn transpose(rows: &[f32], row_len: usize, out: &mut [Lanes], place: &[u32]) {
        let teams = rows.len() / row_len.max(1);
        if teams > 16 || rows.len() != teams * row_len {
            return super::transpose_scalar(rows, row_len, out, place, 0);
        }
        let blocks = out.len().min(row_len).min(place.len()) / 8;
        for b in 0..blocks {
            for half in 0..2 {
                // SAFETY: team 8 half + i < teams reads rows[(8 half + i) row_len + 8 b .. + 8],
                // inside `rows` since 8 b + 8 <= row_len; out[place[8 b + j]] (bounds checked)
                // has 16 floats, of which this writes 8 from 8 half. The caller runs with AVX.
                unsafe {
                    // Plain loops, not `std::array::from_fn` (see the AVX-512 transpose); teams
                    // past `teams` stay zero.
                    let mut r = [_mm256_setzero_ps(); 8];
                    for (i, row) in r.iter_mut().enumerate().take(teams.saturating_sub(8 * half)) {
                        *row = _mm256_loadu_ps(rows.as_ptr().add((8 * half + i) * row_len + 8 * b));
                    }
                    let mut t = [_mm256_setzero_ps(); 8];
                    for (i, x) in t.iter_mut().enumerate() {
                        let (a, c) = (r[i & !1], r[i | 1]);
                        *x = if i % 2 == 0 { _mm256_unpacklo_ps(a, c) } else { _mm256_unpackhi_ps(a, c) };
                    }
                    // u[4q + c] holds, in 128-bit lane k, column 4k + c of rows 4q..4q+4.
                    let mut u = [_mm256_setzero_ps(); 8];
                    for (i, x) in u.iter_mut().enumerate() {
                        let (q, c) = (i / 4, i % 4);
                        let (a, d) = (t[4 * q + c / 2], t[4 * q + 2 + c / 2]);
                        *x = if c % 2 == 0 { _mm256_shuffle_ps::<0x44>(a, d) } else { _mm256_shuffle_ps::<0xEE>(a, d) };
                    }
                    for c in 0..4 {
                        let low = _mm256_permute2f128_ps::<0x20>(u[c], u[4 + c]);
                        let high = _mm256_permute2f128_ps::<0x31>(u[c], u[4 + c]);
                        let at = |k: usize| place[8 * b + k] as usize;
                        _mm256_storeu_ps(out[at(c)].as_mut_ptr().add(8 * half), low);
                        _mm256_storeu_ps(out[at(4 + c)].as_mut_ptr().add(8 * half), high);
                    }
                }
            }
        }
        super::transpose_scalar(rows, row_len, out, place, 8 * blocks);
    }

    /// [`super::LaneMath::below`]: two compares and two sign masks.
    #[inline(always)]
    pub(super) unsafe fn below(v: Lanes, threshold: f32) -> u32 {
        // SAFETY: register-only intrinsics and `load`; the caller runs with AVX.
        unsafe {
            let ([lo, hi], t) = (load(v), _mm256_set1_ps(threshold));
            let lo = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(lo, t)) as u32;
            let hi = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(hi, t)) as u32;
            lo | (hi << 8)
        }
    }

    /// The two 8-lane halves.
    #[inline(always)]
    pub(super) unsafe fn load(v: Lanes) -> [__m256; 2] {
        // SAFETY: 8 floats from 0 and from 8 are in `v`; the caller runs with AVX.
        unsafe { [_mm256_loadu_ps(v.as_ptr()), _mm256_loadu_ps(v.as_ptr().add(8))] }
    }

    #[inline(always)]
    pub(super) unsafe fn store(x: [__m256; 2]) -> Lanes {
        let mut v = [0.0; 16];
        // SAFETY: as in `load`.
        unsafe {
            _mm256_storeu_ps(v.as_mut_ptr(), x[0]);
            _mm256_storeu_ps(v.as_mut_ptr().add(8), x[1]);
        }
        v
    }

    #[inline(always)]
    pub(super) unsafe fn rsqrt(x: __m256) -> __m256 {
        // SAFETY: register-only intrinsics; the caller runs with AVX2 and FMA.
        unsafe {
            let y = _mm256_rsqrt_ps(x);
            let half_xy = _mm256_mul_ps(_mm256_mul_ps(_mm256_set1_ps(0.5), x), y);
            _mm256_mul_ps(y, _mm256_fnmadd_ps(half_xy, y, _mm256_set1_ps(1.5)))
        }
    }

    #[inline(always)]
    pub(super) unsafe fn logistic2(t: __m256) -> __m256 {
        // SAFETY: register-only intrinsics; the caller runs with AVX2 and FMA.
        unsafe {
            let t = _mm256_min_ps(_mm256_max_ps(t, _mm256_set1_ps(-EXP2_LIMIT)), _mm256_set1_ps(EXP2_LIMIT));
            let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(t);
            let f = _mm256_sub_ps(t, n);
            let mut p = _mm256_set1_ps(EXP2_POLY[0]);
            for &c in &EXP2_POLY[1..] {
                p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(c));
            }
            let scale = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(
                _mm256_cvtps_epi32(n),
                _mm256_set1_epi32(127),
            )));
            let e = _mm256_mul_ps(_mm256_fmadd_ps(p, f, _mm256_set1_ps(1.0)), scale);
            let d = _mm256_add_ps(e, _mm256_set1_ps(1.0));
            let r = _mm256_rcp_ps(d);
            _mm256_mul_ps(r, _mm256_fnmadd_ps(d, r, _mm256_set1_ps(2.0)))
        }
    }
}

#[cfg(target_arch = "x86_64")]
impl LaneMath for Avx2Fast {
    #[inline(always)]
    fn value_form(value: f32) -> f32 {
        0.5 * value
    }

    /// As [`Avx512Fast::over_distance`].
    #[inline(always)]
    fn over_distance(value: f32, d2: Lanes, d_min: f32) -> Lanes {
        use std::arch::x86_64::*;
        // SAFETY: only inlined into kernels compiled with AVX2 and FMA (see the module doc).
        unsafe {
            // Loops over the two halves, not closures: closures are not inlined by force.
            let mut v = avx2::load(d2);
            for h in &mut v {
                let x = _mm256_max_ps(*h, _mm256_set1_ps(d_min * d_min));
                let r = _mm256_rsqrt_ps(x);
                let refine = _mm256_fnmadd_ps(_mm256_mul_ps(x, r), r, _mm256_set1_ps(3.0));
                *h = _mm256_mul_ps(_mm256_mul_ps(r, _mm256_set1_ps(value)), refine);
            }
            avx2::store(v)
        }
    }

    #[inline(always)]
    fn norm2(rx: Lanes, ry: Lanes) -> Lanes {
        use std::arch::x86_64::*;
        // SAFETY: as above.
        unsafe {
            let (x, y) = (avx2::load(rx), avx2::load(ry));
            avx2::store([
                _mm256_fmadd_ps(x[0], x[0], _mm256_mul_ps(y[0], y[0])),
                _mm256_fmadd_ps(x[1], x[1], _mm256_mul_ps(y[1], y[1])),
            ])
        }
    }

    #[inline(always)]
    fn rotate(rx: Lanes, ry: Lanes, cos: Lanes, sin: Lanes) -> (Lanes, Lanes) {
        use std::arch::x86_64::*;
        // SAFETY: as above.
        unsafe {
            let (x, y, c, s) = (avx2::load(rx), avx2::load(ry), avx2::load(cos), avx2::load(sin));
            let (mut u, mut v) = (x, y);
            for h in 0..2 {
                u[h] = _mm256_fmadd_ps(x[h], c[h], _mm256_mul_ps(y[h], s[h]));
                v[h] = _mm256_fmsub_ps(y[h], c[h], _mm256_mul_ps(x[h], s[h]));
            }
            (avx2::store(u), avx2::store(v))
        }
    }

    #[inline(always)]
    fn mul_add(acc: Lanes, w: Lanes, x: Lanes) -> Lanes {
        use std::arch::x86_64::*;
        // SAFETY: as above.
        unsafe {
            let (acc, w, x) = (avx2::load(acc), avx2::load(w), avx2::load(x));
            avx2::store([_mm256_fmadd_ps(w[0], x[0], acc[0]), _mm256_fmadd_ps(w[1], x[1], acc[1])])
        }
    }

    #[inline(always)]
    fn add(a: Lanes, b: Lanes) -> Lanes {
        // One correctly rounded add either way.
        ExactAvx2::add(a, b)
    }

    #[inline(always)]
    fn sigmoid(v: Lanes) -> Lanes {
        // `0 + v k` is the product `v k`.
        Self::logistic2(Self::mul_add(ZERO, v, [-std::f32::consts::LOG2_E; LANES]))
    }

    const SCALED_WEIGHTS: bool = true;

    #[inline(always)]
    fn logistic2(t: Lanes) -> Lanes {
        // SAFETY: as above.
        unsafe {
            let mut t = avx2::load(t);
            for h in &mut t {
                *h = avx2::logistic2(*h);
            }
            avx2::store(t)
        }
    }

    #[inline(always)]
    fn turn(dx: Lanes, dy: Lanes, min_step: f32, cos: Lanes, sin: Lanes) -> (Lanes, Lanes) {
        use std::arch::x86_64::*;
        // SAFETY: as above.
        unsafe {
            let (x, y, c, s) = (avx2::load(dx), avx2::load(dy), avx2::load(cos), avx2::load(sin));
            let (mut c_out, mut s_out) = (c, s);
            for h in 0..2 {
                let d2 = _mm256_fmadd_ps(x[h], x[h], _mm256_mul_ps(y[h], y[h]));
                let turn = _mm256_cmp_ps::<_CMP_GT_OQ>(d2, _mm256_set1_ps(min_step * min_step));
                // Not below `min_step^2`: see the AVX-512 `turn`.
                let inv = avx2::rsqrt(_mm256_max_ps(d2, _mm256_set1_ps(min_step * min_step)));
                c_out[h] = _mm256_blendv_ps(c[h], _mm256_mul_ps(x[h], inv), turn);
                s_out[h] = _mm256_blendv_ps(s[h], _mm256_mul_ps(y[h], inv), turn);
            }
            (avx2::store(c_out), avx2::store(s_out))
        }
    }

    /// The fast quadrants (see [`Avx512Fast`]) as four running totals: of quadrant 0 (`u >= 0,
    /// v >= 0`), of `v >= 0`, of `u >= 0` and of every value. Two compares, three `and`s and
    /// four adds per half, where the four sums themselves took six `and`s; the sensing loops
    /// are bound by the vector ports, so a D++ evaluation took 0.955x and 0.981x the time in
    /// two sets of alternating rounds (AMD EPYC Zen 2). The differences in
    /// [`Avx2Fast::finish_quadrants`] round at the scale of the total: the worst one-step
    /// difference from the scalar rollout went from 1.9e-6 to 2.9e-6, and 318 of 320 whole
    /// rollouts stay within 1e-3 (317 before).
    const QUADRANT_TOTALS: bool = true;

    #[inline(always)]
    fn add_quadrant(acc: &mut [Lanes; 4], u: &Lanes, v: &Lanes, value: &Lanes) {
        use std::arch::x86_64::*;
        // SAFETY: as above.
        unsafe {
            let (u, v, value, zero) = (avx2::load(*u), avx2::load(*v), avx2::load(*value), _mm256_setzero_ps());
            let mut sums = [avx2::load(acc[0]), avx2::load(acc[1]), avx2::load(acc[2]), avx2::load(acc[3])];
            for h in 0..2 {
                let right = _mm256_cmp_ps::<_CMP_GE_OQ>(u[h], zero);
                let upper = _mm256_cmp_ps::<_CMP_GE_OQ>(v[h], zero);
                let up = _mm256_and_ps(upper, value[h]);
                sums[0][h] = _mm256_add_ps(sums[0][h], _mm256_and_ps(right, up));
                sums[1][h] = _mm256_add_ps(sums[1][h], up);
                sums[2][h] = _mm256_add_ps(sums[2][h], _mm256_and_ps(right, value[h]));
                sums[3][h] = _mm256_add_ps(sums[3][h], value[h]);
            }
            *acc = [avx2::store(sums[0]), avx2::store(sums[1]), avx2::store(sums[2]), avx2::store(sums[3])];
        }
    }

    /// Quadrant 0 is its total; 1 is `(v >= 0) - q0`, 3 is `(u >= 0) - q0`, and 2 is
    /// `(all - (u >= 0)) - q1`. Quadrants 1 and 3 are exactly zero when nothing fell in them
    /// (the two totals then added the same values), quadrant 2 when nothing has `u < 0`;
    /// otherwise each is within a few units in the last place of the total.
    #[inline(always)]
    fn finish_quadrants(acc: [Lanes; 4]) -> [Lanes; 4] {
        use std::arch::x86_64::*;
        // SAFETY: as above.
        unsafe {
            let [ru, u, r, t] = [avx2::load(acc[0]), avx2::load(acc[1]), avx2::load(acc[2]), avx2::load(acc[3])];
            let (mut q1, mut q2, mut q3) = (ru, ru, ru);
            for h in 0..2 {
                q1[h] = _mm256_sub_ps(u[h], ru[h]);
                q3[h] = _mm256_sub_ps(r[h], ru[h]);
                q2[h] = _mm256_sub_ps(_mm256_sub_ps(t[h], r[h]), q1[h]);
            }
            [avx2::store(ru), avx2::store(q1), avx2::store(q2), avx2::store(q3)]
        }
    }

    #[inline(always)]
    fn below(v: Lanes, threshold: f32) -> u32 {
        ExactAvx2::below(v, threshold)
    }

    #[inline(always)]
    fn transpose(rows: &[f32], row_len: usize, out: &mut [Lanes], place: &[u32]) {
        ExactAvx2::transpose(rows, row_len, out, place)
    }
}

/// A cheap deterministic stream of uniform numbers in `[0, 1)` (xorshift) for tests.
#[cfg(test)]
pub(crate) fn uniform(seed: u64) -> impl FnMut() -> f32 {
    let mut state = seed;
    move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 40) as f32 / (1u64 << 24) as f32
    }
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;

    /// Runs `$generic::<Avx2Fast>` and `$generic::<Avx512Fast>` (with the further generic
    /// arguments in `[..]`, if any; returning `$ret`), each
    /// compiled with its features (so its body inlines with them), where the CPU has them,
    /// and hands each result to `$check(name, result)`.
    macro_rules! fast_variants {
        ($generic:ident $([$($extra:expr),*])? -> $ret:ty, $check:expr) => {{
            #[target_feature(enable = "avx2,fma")]
            fn avx2() -> $ret {
                $generic::<Avx2Fast $($(, { $extra })*)?>()
            }
            #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx2,fma")]
            fn avx512() -> $ret {
                $generic::<Avx512Fast $($(, { $extra })*)?>()
            }
            let check = $check;
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                // SAFETY: AVX2 and FMA checked just above.
                check("avx2", unsafe { avx2() });
            }
            if crate::kernel::has_avx512() {
                // SAFETY: the CPU has AVX-512F/VL/DQ, AVX2 and FMA (checked just above).
                check("avx512", unsafe { avx512() });
            }
        }};
    }

    fn check_transpose(transpose: impl Fn(&[f32], usize, &mut [Lanes], &[u32])) {
        for row_len in [1usize, 7, 8, 15, 16, 17, 40, 101, 1212] {
            // In order, and scrambled (a stride coprime to the length).
            let scrambled: Vec<u32> = (0..row_len).map(|r| ((r * 37 + 5) % row_len) as u32).collect();
            for place in [(0..row_len as u32).collect::<Vec<u32>>(), scrambled] {
                for teams in [16usize, 15, 14, 9, 8, 7, 5, 1, 0] {
                    let rows: Vec<f32> = (0..teams * row_len).map(|k| k as f32 + 0.5).collect();
                    let (mut want, mut got) = (vec![[-1.0; LANES]; row_len], vec![[-1.0; LANES]; row_len]);
                    transpose_scalar(&rows, row_len, &mut want, &place, 0);
                    for (r, &at) in place.iter().enumerate() {
                        for l in 0..LANES {
                            let value = if l < teams { rows[l * row_len + r] } else { 0.0 };
                            assert_eq!(want[at as usize][l], value, "scalar: row {r}, lane {l}");
                        }
                    }
                    transpose(&rows, row_len, &mut got, &place);
                    assert_eq!(want, got, "row_len {row_len}, teams {teams}");
                }
            }
        }
    }

    /// The overridden lane compares and selects of `M` give the default ones' bits on ties,
    /// signed zeros, infinities and NaNs.
    fn check_selects<M: LaneMath>() {
        let special = [0.0, -0.0, 1.0, -1.0, 0.5, f32::INFINITY, f32::NEG_INFINITY, 3.0e-39, 2.5, f32::NAN];
        let (mut a, mut b) = (ZERO, ZERO);
        for l in 0..LANES {
            a[l] = special[l % special.len()];
            b[l] = special[(l * 7 + 3) % special.len()];
        }
        // A tie, and signed zeros both ways round (`max` keeps the second of equal ones).
        b[5] = a[5];
        (a[6], b[6], a[7], b[7]) = (0.0, -0.0, -0.0, 0.0);
        let bits = |v: Lanes| v.map(f32::to_bits);
        assert_eq!(M::less(&a, &b), Exact::less(&a, &b));
        assert_eq!(M::less(&b, &a), Exact::less(&b, &a));
        assert_eq!(bits(M::max(a, b)), bits(Exact::max(a, b)));
        assert_eq!(bits(M::max(b, a)), bits(Exact::max(b, a)));
        let ids: LaneIds = std::array::from_fn(|l| (l % 3) as u32);
        for id in 0..4 {
            let m = M::equal(&ids, id);
            assert_eq!(m, Exact::equal(&ids, id));
            assert_eq!(bits(M::pick(&m, a, b)), bits(Exact::pick(&m, a, b)));
        }
        let m = Exact::less(&a, &b);
        assert!(m.contains(&u32::MAX) && m.contains(&0), "both kinds of lanes");
    }

    #[target_feature(enable = "avx2")]
    fn check_selects_avx2() {
        check_selects::<ExactAvx2>();
    }

    #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx2")]
    fn check_selects_avx512() {
        check_selects::<ExactAvx512>();
    }

    #[test]
    fn wide_selects_equal_the_default_ones() {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 checked just above.
            unsafe { check_selects_avx2() };
        }
        if crate::kernel::has_avx512() {
            // SAFETY: the CPU has AVX-512F/VL/DQ and AVX2 (checked just above).
            unsafe { check_selects_avx512() };
        }
    }

    /// The largest absolute error against `f64` of `M::sigmoid` on `x` in `[-120, 120]`
    /// (`LOGISTIC2 = false`), or of `M::logistic2`, what the fast kernels' units call, on
    /// `t = -x log2 e` rounded to `f32` (`true`); and the largest relative one for
    /// `x >= -16` (further down, the rounding of `x log2 e` alone is a relative
    /// `2^-24 |x|` of the sigmoid), in steps of 1/16,000, which land on the polynomial's
    /// interval ends too.
    fn activation_error<M: LaneMath, const LOGISTIC2: bool>() -> (f64, f64) {
        let (mut absolute, mut relative) = (0.0f64, 0.0f64);
        for start in (-1_920_000..1_920_000).step_by(LANES) {
            let x: Lanes = std::array::from_fn(|l| (start + l as i32) as f32 / 16_000.0);
            let t: Lanes = x.map(|x| (x as f64 * -std::f64::consts::LOG2_E) as f32);
            let got = if LOGISTIC2 { M::logistic2(t) } else { M::sigmoid(x) };
            for l in 0..LANES {
                let want =
                    if LOGISTIC2 { 1.0 / (1.0 + (t[l] as f64).exp2()) } else { 1.0 / (1.0 + (-(x[l] as f64)).exp()) };
                absolute = absolute.max((got[l] as f64 - want).abs());
                if x[l] >= -16.0 {
                    relative = relative.max((got[l] as f64 - want).abs() / want);
                }
            }
        }
        (absolute, relative)
    }

    #[test]
    #[allow(clippy::print_stderr)] // the measured errors, for `--nocapture`
    fn fast_sigmoids_are_within_a_few_ulps() {
        let check = |what: &'static str, bound: f64| {
            move |name: &str, (absolute, relative): (f64, f64)| {
                eprintln!("{name} {what}: absolute error {absolute:e}, relative {relative:e}");
                assert!(absolute < 2.5e-7 && relative < bound, "{name} {what}: errors {absolute:e}, {relative:e}");
            }
        };
        // The exact ones, for scale: their own `exp` and correctly rounded operations.
        let sigmoid = check("sigmoid", 1.2e-6);
        sigmoid("exact", activation_error::<Exact, false>());
        fast_variants!(activation_error[false] -> (f64, f64), sigmoid);
        // `1 / (1 + 2^t)` alone, without the rounding of `x log2 e`, is tighter.
        let logistic2 = check("1 / (1 + 2^t)", 7e-7);
        logistic2("exact", activation_error::<Exact, true>());
        fast_variants!(activation_error[true] -> (f64, f64), logistic2);
    }

    /// The largest relative error of `M::over_distance` (with the value in `M::value_form`)
    /// against `f64`, over squared distances from far below `d_min^2` (1e-4) to about 5e4.
    fn over_distance_error<M: LaneMath>() -> f64 {
        let (d_min, mut worst) = (1.0f32, 0.0f64);
        let mut d2 = ZERO;
        let mut next = 1e-4f64;
        for _ in 0..200_000 / LANES {
            // (Filled in a loop of its own: with `from_fn` and `powi` here, the loop
            // vectoriser of rustc 1.95 / LLVM 22 crashed on this function at opt-level 2.)
            for x in d2.iter_mut() {
                *x = next as f32;
                next *= 1.0001;
            }
            for value in [1.0f32, 0.37, 3.5] {
                let got = M::over_distance(M::value_form(value), d2, d_min);
                for l in 0..LANES {
                    let want = value as f64 / (d2[l] as f64).sqrt().max(d_min as f64);
                    worst = worst.max((got[l] as f64 - want).abs() / want);
                }
            }
        }
        worst
    }

    #[test]
    #[allow(clippy::print_stderr)] // the measured errors, for `--nocapture`
    fn fast_inverse_distances_are_within_a_few_ulps() {
        let check = |name: &str, relative: f64| {
            eprintln!("{name} value / distance: relative error {relative:e}");
            assert!(relative < 5e-7, "{name} value / distance: relative error {relative:e}");
        };
        check("exact", over_distance_error::<Exact>());
        fast_variants!(over_distance_error -> f64, check);
    }

    /// The largest error of `M::bearing` (from `M::frame`) against `f64`, in units in the
    /// last place of the world's side, for rovers and objects anywhere in worlds of side 30
    /// (the default) and 1000, and any heading.
    fn bearing_error<M: LaneMath>() -> f64 {
        let mut next = uniform(11);
        let mut worst = 0.0f64;
        for side in [30.0f32, 1000.0] {
            let ulp = (f32::from_bits(side.to_bits() + 1) - side) as f64;
            for _ in 0..40_000 / LANES {
                let (mut x, mut y, mut cos, mut sin, mut ox, mut oy) = (ZERO, ZERO, ZERO, ZERO, ZERO, ZERO);
                for l in 0..LANES {
                    (x[l], y[l], ox[l], oy[l]) = (side * next(), side * next(), side * next(), side * next());
                    let angle = std::f32::consts::TAU * next();
                    (cos[l], sin[l]) = (angle.cos(), angle.sin());
                }
                let (u, v) = M::bearing(&M::frame(x, y, cos, sin), ox, oy);
                for l in 0..LANES {
                    let (rx, ry) = (ox[l] as f64 - x[l] as f64, oy[l] as f64 - y[l] as f64);
                    let (c, s) = (cos[l] as f64, sin[l] as f64);
                    let (want_u, want_v) = (rx * c + ry * s, ry * c - rx * s);
                    worst = worst.max((u[l] as f64 - want_u).abs().max((v[l] as f64 - want_v).abs()) / ulp);
                }
            }
        }
        worst
    }

    #[test]
    #[allow(clippy::print_stderr)] // the measured errors, for `--nocapture`
    fn fast_bearings_are_within_a_few_ulps_of_the_world() {
        let check = |name: &str, worst: f64| {
            eprintln!("{name} bearing: error {worst:.2} units in the last place of the world's side");
            assert!(worst < 4.0, "{name} bearing: error {worst} units in the last place of the side");
        };
        check("exact", bearing_error::<Exact>());
        fast_variants!(bearing_error -> f64, check);
    }

    /// `M`'s quadrants against the exact ones. Each object alone lands in the exact quadrant
    /// with its value's bits (`+0` in the others), but for objects on the two rays where the
    /// fast quadrants differ, which must land where [`Avx512Fast`] says. Sixteen objects' sums
    /// are then what each quadrant got, added in order: the same bits, or with
    /// [`LaneMath::QUADRANT_TOTALS`] within the rounding of the totals and their differences
    /// (16 terms: each total within `15 u` of the lanes' sum of values, `u = 2^-24`; four
    /// totals, three differences and the reference's own rounding: `80 u` of it).
    fn check_fast_quadrants<M: LaneMath>() {
        let mut next = uniform(0x9e37_79b9_7f4a_7c15);
        // A coordinate: often exactly zero (of either sign), else anything in [-2, 2).
        let coordinate = |r: f32| match (r * 8.0) as u32 {
            0 => 0.0,
            1 => -0.0,
            _ => 4.0 * r - 2.0,
        };
        let tolerance = 80.0 * f32::EPSILON / 2.0;
        let (mut off, mut on) = (0, 0);
        for _ in 0..2000 {
            let (mut fast, mut expected, mut total) = ([ZERO; 4], [ZERO; 4], ZERO);
            for _ in 0..16 {
                let (mut u, mut v, mut value) = (ZERO, ZERO, ZERO);
                for l in 0..LANES {
                    (u[l], v[l], value[l]) = (coordinate(next()), coordinate(next()), 0.1 + next());
                }
                let (mut alone, mut exact) = ([ZERO; 4], [ZERO; 4]);
                M::add_quadrant(&mut alone, &u, &v, &value);
                let alone = M::finish_quadrants(alone);
                Exact::add_quadrant(&mut exact, &u, &v, &value);
                M::add_quadrant(&mut fast, &u, &v, &value);
                for l in 0..LANES {
                    // Values are at least 0.1: the quadrant an object went to is not zero.
                    let lands = (0..4).position(|q| alone[q][l] != 0.0).expect("the object lands somewhere");
                    let want = (0..4).position(|q| exact[q][l] != 0.0).expect("the object lands somewhere");
                    let bits: Vec<u32> = (0..4).map(|q| alone[q][l].to_bits()).collect();
                    let mut only = vec![0u32; 4];
                    only[lands] = value[l].to_bits();
                    assert_eq!(bits, only, "({}, {}): the value alone, +0 elsewhere", u[l], v[l]);
                    let ray = if u[l] == 0.0 && v[l] > 0.0 {
                        Some((0, 1))
                    } else if u[l] < 0.0 && v[l] == 0.0 {
                        Some((1, 2))
                    } else {
                        None
                    };
                    match ray {
                        Some((here, there)) => {
                            assert_eq!((lands, want), (here, there), "({}, {})", u[l], v[l]);
                            on += 1;
                        }
                        None => {
                            assert_eq!(lands, want, "({}, {}): quadrant", u[l], v[l]);
                            off += 1;
                        }
                    }
                    expected[lands][l] += value[l];
                    total[l] += value[l];
                }
            }
            let sums = M::finish_quadrants(fast);
            for q in 0..4 {
                for l in 0..LANES {
                    if M::QUADRANT_TOTALS {
                        let error = (sums[q][l] - expected[q][l]).abs();
                        assert!(error <= tolerance * total[l], "quadrant {q}: {} for {}", sums[q][l], expected[q][l]);
                    } else {
                        assert_eq!(sums[q][l].to_bits(), expected[q][l].to_bits(), "quadrant {q}");
                    }
                }
            }
        }
        assert!(on > 1000 && off > 100_000, "both kinds of objects: {on} on the rays, {off} off them");
    }

    #[test]
    fn fast_quadrants_are_the_exact_ones_off_two_rays() {
        fast_variants!(check_fast_quadrants -> (), |_: &str, ()| ());
    }

    #[test]
    fn wide_transposes_equal_the_scalar_one() {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 checked just above.
            check_transpose(|r, n, o, p| unsafe { avx2::transpose(r, n, o, p) });
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: AVX-512F checked just above.
            check_transpose(|r, n, o, p| unsafe { avx512::transpose(r, n, o, p) });
        }
    }
}
