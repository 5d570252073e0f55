//! Means and 95% confidence intervals over trials.

/// Mean, standard deviation and the 95% confidence interval of the mean (Student's t).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Estimate {
    pub mean: f64,
    pub sd: f64,
    pub ci95: [f64; 2],
    pub n: usize,
}

/// The estimate of `values`; one value has a zero-width interval.
pub fn estimate(values: &[f64]) -> Estimate {
    let n = values.len();
    let mean = values.iter().sum::<f64>() / n.max(1) as f64;
    if n < 2 {
        return Estimate { mean, sd: 0.0, ci95: [mean, mean], n };
    }
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    let sd = var.sqrt();
    let half = t975(n - 1) * sd / (n as f64).sqrt();
    Estimate { mean, sd, ci95: [mean - half, mean + half], n }
}

/// The 0.975 quantile of Student's t with `df` degrees of freedom: the standard table up to
/// 30 (three decimals), then a Cornish-Fisher expansion (error under 2e-6 there).
pub fn t975(df: usize) -> f64 {
    const TABLE: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
        2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
    ];
    const Z: f64 = 1.959_963_984_540_054;
    match df {
        0 => f64::NAN,
        1..=30 => TABLE[df - 1],
        _ => {
            let v = df as f64;
            let (z3, z5, z7) = (Z.powi(3), Z.powi(5), Z.powi(7));
            Z + (z3 + Z) / (4.0 * v)
                + (5.0 * z5 + 16.0 * z3 + 3.0 * Z) / (96.0 * v * v)
                + (3.0 * z7 + 19.0 * z5 + 17.0 * z3 - 15.0 * Z) / (384.0 * v * v * v)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The exact quantiles (SciPy's `t.ppf(0.975, df)`): the table's are rounded to three
    /// decimals; the expansion is within 2e-6 from 31 on.
    #[test]
    fn t_quantiles_are_the_exact_ones() {
        let exact = [
            (1, 12.706_204_736_174_694),
            (3, 3.182_446_305_283_708),
            (10, 2.228_138_851_986_274),
            (30, 2.042_272_456_301_238),
            (31, 2.039_513_446_396_408),
            (40, 2.021_075_390_306_273),
            (49, 2.009_575_237_129_239_2),
            (100, 1.983_971_518_523_551_8),
            (1000, 1.962_339_080_826_408_3),
            (1_000_000, 1.959_966_356_814_107),
        ];
        for (df, t) in exact {
            let within = if df <= 30 { 5e-4 } else { 1e-5 };
            assert!((t975(df) - t).abs() < within, "df {df}: {} against {t}", t975(df));
        }
        assert!(t975(0).is_nan());
    }

    #[test]
    fn estimate_of_known_values() {
        let e = estimate(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!((e.mean, e.n), (2.5, 4));
        // The sample standard deviation: sqrt(5 / 3).
        assert!((e.sd - (5.0f64 / 3.0).sqrt()).abs() < 1e-15);
        // `t975`'s own values, which the test above checks.
        let half = t975(3) * e.sd / 2.0;
        assert!((e.ci95[0] - (2.5 - half)).abs() < 1e-12 && (e.ci95[1] - (2.5 + half)).abs() < 1e-12, "{e:?}");
        // Two values: one degree of freedom.
        let e = estimate(&[1.0, 3.0]);
        assert_eq!((e.mean, e.sd), (2.0, 2.0f64.sqrt()));
        let half = t975(1) * e.sd / 2.0f64.sqrt();
        assert!((e.ci95[0] - (2.0 - half)).abs() < 1e-12 && (e.ci95[1] - (2.0 + half)).abs() < 1e-12, "{e:?}");
        // Fewer than two values: no spread, a zero-width interval.
        assert_eq!(estimate(&[7.5]), Estimate { mean: 7.5, sd: 0.0, ci95: [7.5, 7.5], n: 1 });
        assert_eq!(estimate(&[]), Estimate { mean: 0.0, sd: 0.0, ci95: [0.0, 0.0], n: 0 });
    }
}
