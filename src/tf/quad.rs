//! Globally adaptive Gauss–Kronrod quadrature (G7/K15, as QUADPACK's QAG with key 2): the
//! f64 reference integrator for segment integrals in tests and in the exact segment colour.
//!
//! The interval with the largest error estimate is bisected until the summed estimate is
//! below `max(abs_tol, rel_tol·|I|)` or `max_intervals` is reached. Break points let a caller
//! put nodes where the integrand has structure (a narrow Gaussian peak) that a first
//! 15-point rule could step over.

// QUADPACK's 33-digit tables are kept verbatim for traceability.
#[allow(clippy::excessive_precision)]
/// Kronrod abscissae on [−1, 1] (non-negative half, descending; index 7 is the centre).
const XGK: [f64; 8] = [
    0.991_455_371_120_812_639_206_854_697_526_329,
    0.949_107_912_342_758_524_526_189_684_047_851,
    0.864_864_423_359_769_072_789_712_788_640_926,
    0.741_531_185_599_394_439_863_864_773_280_788,
    0.586_087_235_467_691_130_294_144_845_693_013,
    0.405_845_151_377_397_166_906_606_412_076_961,
    0.207_784_955_007_898_467_600_689_403_773_245,
    0.0,
];
#[allow(clippy::excessive_precision)]
/// Kronrod weights for `XGK`.
const WGK: [f64; 8] = [
    0.022_935_322_010_529_224_963_732_008_058_970,
    0.063_092_092_629_978_553_290_700_663_189_204,
    0.104_790_010_322_250_183_839_876_322_541_518,
    0.140_653_259_715_525_918_745_189_590_510_238,
    0.169_004_726_639_267_902_826_583_426_598_550,
    0.190_350_578_064_785_409_913_256_402_421_014,
    0.204_432_940_075_298_892_414_161_999_234_649,
    0.209_482_141_084_727_828_012_999_174_891_714,
];
#[allow(clippy::excessive_precision)]
/// Gauss weights for the odd-indexed Kronrod abscissae `XGK[1], XGK[3], XGK[5], XGK[7]`.
const WG: [f64; 4] = [
    0.129_484_966_168_869_693_270_611_432_679_082,
    0.279_705_391_489_276_667_901_467_771_423_780,
    0.381_830_050_505_118_944_950_369_775_488_975,
    0.417_959_183_673_469_387_755_102_040_816_327,
];

/// Result of an adaptive integration.
#[derive(Clone, Copy, Debug)]
pub struct Quadrature {
    /// The integral estimate (Kronrod sums).
    pub value: f64,
    /// Summed |Kronrod − Gauss| error estimate.
    pub error: f64,
    /// Intervals used.
    pub intervals: usize,
}

/// One 15-point Kronrod rule with its embedded 7-point Gauss rule on [a, b]:
/// (Kronrod estimate, |Kronrod − Gauss|).
pub fn gk15<F: FnMut(f64) -> f64>(f: &mut F, a: f64, b: f64) -> (f64, f64) {
    let c = 0.5 * (a + b);
    let h = 0.5 * (b - a);
    let fc = f(c);
    let mut k = WGK[7] * fc;
    let mut g = WG[3] * fc;
    for i in 0..7 {
        let dx = h * XGK[i];
        let s = f(c - dx) + f(c + dx);
        k += WGK[i] * s;
        if i % 2 == 1 {
            g += WG[i / 2] * s;
        }
    }
    (k * h, ((k - g) * h).abs())
}

/// Integrates `f` over [a, b] (a < b), first split at the sorted `breaks` inside (a, b).
pub fn integrate<F: FnMut(f64) -> f64>(
    mut f: F,
    a: f64,
    b: f64,
    breaks: &[f64],
    rel_tol: f64,
    abs_tol: f64,
    max_intervals: usize,
) -> Quadrature {
    let mut pts: Vec<f64> = std::iter::once(a)
        .chain(breaks.iter().copied().filter(|&t| t > a && t < b))
        .chain(std::iter::once(b))
        .collect();
    pts.sort_by(f64::total_cmp);
    pts.dedup();
    // (a, b, value, error)
    let mut parts: Vec<(f64, f64, f64, f64)> = pts
        .windows(2)
        .map(|w| {
            let (v, e) = gk15(&mut f, w[0], w[1]);
            (w[0], w[1], v, e)
        })
        .collect();
    loop {
        let value: f64 = parts.iter().map(|p| p.2).sum();
        let error: f64 = parts.iter().map(|p| p.3).sum();
        if error <= abs_tol.max(rel_tol * value.abs()) || parts.len() >= max_intervals {
            return Quadrature {
                value,
                error,
                intervals: parts.len(),
            };
        }
        let (imax, _) = parts
            .iter()
            .enumerate()
            .max_by(|x, y| x.1 .3.total_cmp(&y.1 .3))
            .expect("at least one interval");
        let (a0, b0, _, _) = parts[imax];
        let m = 0.5 * (a0 + b0);
        if !(m > a0 && m < b0) {
            // The interval cannot be split further in f64: accept what we have.
            return Quadrature {
                value,
                error,
                intervals: parts.len(),
            };
        }
        let (v1, e1) = gk15(&mut f, a0, m);
        let (v2, e2) = gk15(&mut f, m, b0);
        parts[imax] = (a0, m, v1, e1);
        parts.push((m, b0, v2, e2));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rule_is_exact_for_degree_22_polynomials() {
        // K15 integrates polynomials of degree ≤ 22 exactly; G7 those of degree ≤ 13.
        for deg in 0..=22 {
            let (k, _) = gk15(&mut |x: f64| x.powi(deg), 0.0, 1.0);
            let exact = 1.0 / (deg as f64 + 1.0);
            assert!((k - exact).abs() < 1e-15, "degree {deg}: {k} vs {exact}");
        }
        let wsum: f64 = 2.0 * WGK[..7].iter().sum::<f64>() + WGK[7];
        assert!((wsum - 2.0).abs() < 1e-15);
        let gsum: f64 = 2.0 * WG[..3].iter().sum::<f64>() + WG[3];
        assert!((gsum - 2.0).abs() < 1e-15);
    }

    #[test]
    fn adaptive_finds_a_narrow_peak_given_a_break() {
        let s = 1e-4;
        let f = |x: f64| (-0.5 * ((x - 0.3) / s).powi(2)).exp();
        // Without breaks every node of [0.3, 1] sits > 20σ from the peak: the estimate there is
        // 0 with error 0 — the reason callers must pass breaks around narrow features.
        let breaks: Vec<f64> = [-16.0, -8.0, -4.0, -2.0, -1.0, 0.0, 1.0, 2.0, 4.0, 8.0, 16.0]
            .iter()
            .map(|k| 0.3 + k * s)
            .collect();
        let q = integrate(f, 0.0, 1.0, &breaks, 1e-14, 0.0, 1000);
        let exact = s * (2.0 * std::f64::consts::PI).sqrt();
        assert!(
            (q.value / exact - 1.0).abs() < 1e-13,
            "{} vs {exact}",
            q.value
        );
    }
}
