//! Elementary functions built only from correctly rounded operations (`+ - * /`, `sqrt`,
//! comparisons, conversions), so they give the same bits on every IEEE machine and
//! vectorise in the lane kernels. No FMA: Rust never contracts `a * b + c`.

/// `exp(x)` in `f32`, Cephes' `expf` scheme: `x = n ln2 + r` (Cody-Waite split), a degree-6
/// polynomial for `exp(r)` on `|r| <= ln2 / 2`, and `2^n` built from its bits. Relative
/// error about 1e-7 on the clamped range `[-87.3, 88.3]`; beyond it the result saturates.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Round to nearest (even) by the 1.5 * 2^23 trick: exact for |t| < 2^22, vectorises
    // without SSE4.1.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.3, 88.3);
    let n = (x * LOG2E + ROUND) - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 0.166_666_65;
    p = p * r + 0.5;
    let y = p * (r * r) + r + 1.0;
    let scale = f32::from_bits(((n as i32 + 127) as u32) << 23);
    y * scale
}

/// `1 / (1 + exp(-x))`.
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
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
}
