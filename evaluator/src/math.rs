//! Elementary functions built only from correctly rounded operations (`+ - * /`, `sqrt`,
//! comparisons, conversions), so they give the same bits on every IEEE machine and
//! vectorise in the lane kernels. No FMA: Rust never contracts `a * b + c`.

/// `exp(x)` in `f32`, Cephes' `expf` scheme: `x = n ln2 + r` (Cody-Waite split), a degree-6
/// polynomial for `exp(r)` on `|r| <= ln2 / 2`, and `2^n` built from its bits. Relative
/// error about 1e-7 on the clamped range `[-87.3, 88.3]`; beyond it the result saturates.
#[inline(always)]
#[allow(clippy::manual_clamp)] // max/min, not clamp: the same NaN behaviour as the lane version
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Round to nearest (even) by the 1.5 * 2^23 trick: exact for |t| < 2^22, vectorises
    // without SSE4.1.
    const ROUND: f32 = 12_582_912.0;
    // max/min rather than clamp: the lane version below uses the same, NaN included.
    let x = x.max(-87.3).min(88.3);
    let shifted = x * LOG2E + ROUND;
    let n = shifted - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 0.166_666_65;
    p = p * r + 0.5;
    let y = p * (r * r) + r + 1.0;
    // `shifted`'s low mantissa bits hold n itself (its ulp is 1): integer ops build 2^n, where
    // a float-to-int conversion would not vectorise (Rust's `as` saturates).
    let n_bits = shifted.to_bits().wrapping_sub(ROUND.to_bits());
    let scale = f32::from_bits(n_bits.wrapping_add(127) << 23);
    y * scale
}

/// `1 / (1 + exp(-x))`.
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// [`sigmoid`] of every lane, in place: the same operations in the same order per lane, split
/// into whole-array stages that the compiler vectorises (one loop holding all of `exp` it
/// does not).
#[inline(always)]
#[allow(clippy::manual_clamp, clippy::needless_range_loop)] // see `exp`; index loops vectorise
pub fn sigmoid_lanes<const L: usize>(v: &mut [f32; L]) {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0;
    let mut x = [0.0f32; L];
    let mut shifted = [0.0f32; L];
    let mut r = [0.0f32; L];
    let mut p = [0.0f32; L];
    for l in 0..L {
        x[l] = (-v[l]).max(-87.3).min(88.3);
    }
    for l in 0..L {
        shifted[l] = x[l] * LOG2E + ROUND;
    }
    for l in 0..L {
        let n = shifted[l] - ROUND;
        r[l] = (x[l] - n * LN2_HI) - n * LN2_LO;
    }
    for l in 0..L {
        let mut q = 1.987_569_1e-4f32;
        q = q * r[l] + 1.398_199_9e-3;
        q = q * r[l] + 8.333_452e-3;
        q = q * r[l] + 4.166_579_6e-2;
        q = q * r[l] + 0.166_666_65;
        q = q * r[l] + 0.5;
        p[l] = q * (r[l] * r[l]) + r[l] + 1.0;
    }
    for l in 0..L {
        let n_bits = shifted[l].to_bits().wrapping_sub(ROUND.to_bits());
        let scale = f32::from_bits(n_bits.wrapping_add(127) << 23);
        v[l] = 1.0 / (1.0 + p[l] * scale);
    }
}

/// `if mask { a } else { b }` by bits: always a blend, never a branch.
#[inline(always)]
pub fn select(mask: bool, a: f32, b: f32) -> f32 {
    let m = (mask as u32).wrapping_neg();
    f32::from_bits((a.to_bits() & m) | (b.to_bits() & !m))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_accurate() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let got = exp(x) as f64;
            let want = (x as f64).exp();
            worst = worst.max(((got - want) / want).abs());
            x += 0.0137;
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert_eq!(exp(0.0), 1.0);
        assert!(sigmoid(-200.0) >= 0.0 && sigmoid(200.0) == 1.0);
        assert!((sigmoid(0.0) - 0.5).abs() < 1e-7);
    }

    #[test]
    fn lane_sigmoid_has_the_scalar_bits() {
        let mut x = [0.0f32; 64];
        for (k, v) in x.iter_mut().enumerate() {
            *v = (k as f32 - 32.0) * 3.7 + 0.01;
        }
        x[0] = f32::NAN;
        x[1] = f32::INFINITY;
        x[2] = f32::NEG_INFINITY;
        x[3] = -0.0;
        let mut lanes = x;
        sigmoid_lanes(&mut lanes);
        for (a, b) in x.iter().zip(&lanes) {
            assert_eq!(sigmoid(*a).to_bits(), b.to_bits(), "x = {a}");
        }
    }
}
