//! The error function family in f64: `erf`, `erfc` and the scaled complementary error
//! function `erfcx(x) = exp(x²)·erfc(x)`, the last being what the segment integral needs in
//! the far tails (a difference of two `erfc` values that both underflow is a difference of
//! two `erfcx` values times one common, separately computed exponential).
//!
//! # Algorithm
//! W. J. Cody, "Rational Chebyshev approximations for the error function", Math. Comp. 23
//! (1969) 631–638, in the arrangement of Cody's netlib SPECFUN routine CALERF (public
//! domain; coefficients are Cody's published near-minimax values):
//!
//! * |x| ≤ 0.46875: erf(x) = x·A(x²)/B(x²) (rational, degree 4/4);
//! * 0.46875 < |x| ≤ 4: erfcx(|x|) = C(|x|)/D(|x|) (rational, degree 8/8);
//! * |x| > 4: erfcx(|x|) = (1/√π − z·P(z)/Q(z))/|x| with z = 1/x² (degree 5/5).
//!
//! Where `erfc` needs `exp(−x²)`, the square is split as x = x̃ + (x − x̃) with x̃ = ⌊16x⌋/16,
//! so `x̃²` is exact and `exp(−x̃²)·exp(−(x − x̃)(x + x̃))` carries no rounding of x² into
//! the exponent (Cody's trick).
//!
//! # Accuracy
//! `tests/suite/tf_erf.rs` checks the three functions against a double-double reference over a
//! dense sweep of [−6, 26.5] plus the branch boundaries: relative error at most 6e-16 (erf),
//! 1e-15 (erfc; x > 26.54 returns 0, where the value underflows) and 1e-15 (erfcx, on
//! [−6, 1e8]). The rational approximations themselves are accurate to better than 1e-18
//! (Cody), so the error is rounding only.
//!
//! The same algorithm in f32 arithmetic, as the shaders run it, is [`crate::tf::shader`].

/// Cody's coefficient tables (shared with the f32 shader variant).
// Published values are kept digit for digit (18 significant) for traceability to Cody's
// tables, even where f64 cannot hold them all.
#[allow(clippy::excessive_precision)]
pub mod cody {
    /// erf numerator coefficients, |x| ≤ 0.46875 (Cody's A, the last is the x⁸ term).
    pub const A: [f64; 5] = [
        3.161_123_743_870_565_6,
        113.864_154_151_050_156,
        377.485_237_685_302_021,
        3_209.377_589_138_469_47,
        0.185_777_706_184_603_153,
    ];
    /// erf denominator coefficients, |x| ≤ 0.46875 (Cody's B).
    pub const B: [f64; 4] = [
        23.601_290_952_344_120_9,
        244.024_637_934_444_173,
        1_282.616_526_077_372_28,
        2_844.236_833_439_170_62,
    ];
    /// erfcx numerator coefficients, 0.46875 < x ≤ 4 (Cody's C).
    pub const C: [f64; 9] = [
        0.564_188_496_988_670_089,
        8.883_149_794_388_375_94,
        66.119_190_637_141_629_5,
        298.635_138_197_400_131,
        881.952_221_241_769_090,
        1_712.047_612_634_070_58,
        2_051.078_377_826_071_47,
        1_230.339_354_797_997_25,
        2.153_115_354_744_038_46e-8,
    ];
    /// erfcx denominator coefficients, 0.46875 < x ≤ 4 (Cody's D).
    pub const D: [f64; 8] = [
        15.744_926_110_709_834_7,
        117.693_950_891_312_499,
        537.181_101_862_009_858,
        1_621.389_574_566_690_19,
        3_290.799_235_733_459_63,
        4_362.619_090_143_247_16,
        3_439.367_674_143_721_64,
        1_230.339_354_803_749_42,
    ];
    /// Asymptotic-range numerator coefficients, x > 4 (Cody's P).
    pub const P: [f64; 6] = [
        0.305_326_634_961_232_344,
        0.360_344_899_949_804_439,
        0.125_781_726_111_229_246,
        0.016_083_785_148_742_276_6,
        6.587_491_615_298_378_03e-4,
        0.016_315_387_137_302_097_8,
    ];
    /// Asymptotic-range denominator coefficients, x > 4 (Cody's Q).
    pub const Q: [f64; 5] = [
        2.568_520_192_289_822_42,
        1.872_952_849_923_460_47,
        0.527_905_102_951_428_412,
        0.060_518_341_312_441_319_1,
        0.002_335_204_976_268_691_85,
    ];
}
use cody::{A, B, C, D, P, Q};

/// 1/√π.
#[allow(clippy::excessive_precision)]
pub const FRAC_1_SQRT_PI: f64 = 0.564_189_583_547_756_286_95;
/// Boundary between the small-argument and the middle range.
const THRESH: f64 = 0.468_75;
/// Above this erfc(x) underflows to 0 (IEEE double).
const XBIG: f64 = 26.543;
/// Above this erfcx(x) = 1/(√π x) to machine precision.
const XHUGE: f64 = 6.71e7;
/// Below this erfcx(x) = 2·exp(x²) overflows.
const XNEG: f64 = -26.628_735_713_751_4;

/// erf(x)/x for |x| ≤ 0.46875 as a rational in x².
#[inline]
fn small_ratio(z: f64) -> f64 {
    let num = (((A[4] * z + A[0]) * z + A[1]) * z + A[2]) * z + A[3];
    let den = (((z + B[0]) * z + B[1]) * z + B[2]) * z + B[3];
    num / den
}

/// erfcx(y) for y > 0.46875 (y ≥ 0 assumed; no exponential involved).
#[inline]
fn erfcx_pos_large(y: f64) -> f64 {
    if y <= 4.0 {
        let mut num = C[8] * y;
        let mut den = y;
        for i in 0..7 {
            num = (num + C[i]) * y;
            den = (den + D[i]) * y;
        }
        (num + C[7]) / (den + D[7])
    } else if y >= XHUGE {
        FRAC_1_SQRT_PI / y
    } else {
        let z = 1.0 / (y * y);
        let mut num = P[5] * z;
        let mut den = z;
        for i in 0..4 {
            num = (num + P[i]) * z;
            den = (den + Q[i]) * z;
        }
        let r = z * (num + P[4]) / (den + Q[4]);
        (FRAC_1_SQRT_PI - r) / y
    }
}

/// exp(−y²) without rounding y² into the exponent (Cody's split, see the module docs).
#[inline]
pub fn exp_neg_sq(y: f64) -> f64 {
    let yt = (y * 16.0).trunc() / 16.0;
    let del = (y - yt) * (y + yt);
    (-yt * yt).exp() * (-del).exp()
}

/// exp(+y²) with the same split as [`exp_neg_sq`]; overflows to +∞ for |y| > 26.64.
#[inline]
fn exp_pos_sq(y: f64) -> f64 {
    let yt = (y * 16.0).trunc() / 16.0;
    let del = (y - yt) * (y + yt);
    (yt * yt).exp() * del.exp()
}

/// The error function erf(x) = 2/√π ∫₀ˣ exp(−t²) dt. NaN in, NaN out.
pub fn erf(x: f64) -> f64 {
    let y = x.abs();
    if y <= THRESH {
        return x * small_ratio(y * y);
    }
    if y.is_nan() {
        return f64::NAN;
    }
    let c = if y >= XBIG {
        0.0
    } else {
        erfcx_pos_large(y) * exp_neg_sq(y)
    };
    // (½ − c) + ½ rounds better than 1 − c for c near ½ (Cody).
    let r = (0.5 - c) + 0.5;
    if x < 0.0 {
        -r
    } else {
        r
    }
}

/// The complementary error function erfc(x) = 1 − erf(x), accurate in relative terms in
/// the right tail (0 for x ≥ 26.543, where it underflows).
pub fn erfc(x: f64) -> f64 {
    let y = x.abs();
    if y <= THRESH {
        return 1.0 - x * small_ratio(y * y);
    }
    if y.is_nan() {
        return f64::NAN;
    }
    let c = if y >= XBIG {
        0.0
    } else {
        erfcx_pos_large(y) * exp_neg_sq(y)
    };
    if x < 0.0 {
        2.0 - c
    } else {
        c
    }
}

/// The scaled complementary error function erfcx(x) = exp(x²)·erfc(x). Positive,
/// decreasing, ≈ 1/(√π x) for large x; for x < −26.63 it overflows and returns
/// `f64::MAX` (never ∞, so products with an underflowing exponential stay finite).
pub fn erfcx(x: f64) -> f64 {
    let y = x.abs();
    if y <= THRESH {
        let z = y * y;
        return z.exp() * (1.0 - x * small_ratio(z));
    }
    if y.is_nan() {
        return f64::NAN;
    }
    if x < XNEG {
        return f64::MAX;
    }
    let r = erfcx_pos_large(y);
    if x < 0.0 {
        let e = exp_pos_sq(y);
        (e + e) - r
    } else {
        r
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn known_values() {
        // Reference values from Abramowitz & Stegun table 7.1 / DLMF, 16+ digits.
        let cases = [
            (0.5, 0.520_499_877_813_046_5),
            (1.0, 0.842_700_792_949_714_9),
            (2.0, 0.995_322_265_018_952_7),
        ];
        for (x, e) in cases {
            assert!((erf(x) - e).abs() < 2e-16, "erf({x})");
            assert!((erf(-x) + e).abs() < 2e-16, "erf(-{x})");
        }
        // erfc(5) = 1.5374597944280348e-12 (DLMF), relative check.
        assert!((erfc(5.0) / 1.537_459_794_428_034_8e-12 - 1.0).abs() < 1e-15);
        assert_eq!(erf(0.0), 0.0);
        assert_eq!(erfc(30.0), 0.0);
        assert!(erfcx(-30.0).is_finite());
        assert!(erf(f64::NAN).is_nan());
    }
}
