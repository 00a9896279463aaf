//! Branch-free `exp` and `ln` in f64 that the compiler can vectorize over arrays (the E-step
//! spends most of its time in them; libm's scalar calls block auto-vectorization).
//!
//! Accuracy (tested against std on seeded random arguments): `exp` within 5e-16 relative on
//! [−708, 709] (arguments below −708 return exp(−708) ≈ 3.3e−308 instead of a smaller
//! value, which is harmless where it is used: in sums dominated by a term equal to 1);
//! `ln` within 4e-16 · max(1, |ln x|) absolute for positive normal finite x.

const LOG2E: f64 = std::f64::consts::LOG2_E;
// fdlibm's split of ln 2: the high part has trailing zero bits, so k·LN2_HI is exact.
const LN2_HI: f64 = 6.931_471_803_691_238e-1;
const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
// 1.5·2^52: adding it rounds to an integer held in the low mantissa bits.
const SHIFTER: f64 = 6_755_399_441_055_744.0;

/// a·b + c, fused (one rounding) when `F` — only instantiate `F = true` inside functions
/// compiled with the `fma` target feature, elsewhere it is a slow library call.
#[inline(always)]
pub fn madd<const F: bool>(a: f64, b: f64, c: f64) -> f64 {
    if F {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// e^x, vectorizable; clamps x to [−708, 709]. `F`: use fused multiply-adds ([`madd`]).
#[inline(always)]
pub fn exp<const F: bool>(x: f64) -> f64 {
    let x = if x < -708.0 { -708.0 } else { x };
    let x = if x > 709.0 { 709.0 } else { x };
    let t = madd::<F>(x, LOG2E, SHIFTER);
    let kf = t - SHIFTER;
    let r = madd::<F>(-kf, LN2_LO, madd::<F>(-kf, LN2_HI, x));
    // Taylor series to degree 13 on |r| ≤ ln2/2 (truncation error < 5e-18), evaluated by
    // Estrin's scheme: a dependency depth of ~8 operations instead of Horner's 26, so the
    // loop is throughput- rather than latency-bound.
    let r2 = r * r;
    let r4 = r2 * r2;
    let r8 = r4 * r4;
    let q0 = 1.0 + r;
    let q1 = madd::<F>(r, 1.0 / 6.0, 0.5);
    let q2 = madd::<F>(r, 1.0 / 120.0, 1.0 / 24.0);
    let q3 = madd::<F>(r, 1.0 / 5_040.0, 1.0 / 720.0);
    let q4 = madd::<F>(r, 1.0 / 362_880.0, 1.0 / 40_320.0);
    let q5 = madd::<F>(r, 1.0 / 39_916_800.0, 1.0 / 3_628_800.0);
    let q6 = madd::<F>(r, 1.0 / 6_227_020_800.0, 1.0 / 479_001_600.0);
    let s0 = madd::<F>(r2, q1, q0);
    let s1 = madd::<F>(r2, q3, q2);
    let s2 = madd::<F>(r2, q5, q4);
    let t0 = madd::<F>(r4, s1, s0);
    let t1 = madd::<F>(r4, q6, s2);
    let p = madd::<F>(r8, t1, t0);
    // 2^k from the integer in t's low bits (k ∈ [−1021, 1023], a normal exponent).
    let bits = (t
        .to_bits()
        .wrapping_sub(SHIFTER.to_bits())
        .wrapping_add(1023))
        << 52;
    p * f64::from_bits(bits)
}

/// Below this argument [`exp_rel`] returns 0 (e^−40 ≈ 4.2e−18: negligible against the
/// maximum term 1 of a log-sum-exp, and far below the dead-component threshold 1e−12).
pub const EXP_REL_CUTOFF: f64 = -40.0;

/// e^x for x ≤ 0 relative to a maximum (log-sum-exp terms): exactly 0 below
/// [`EXP_REL_CUTOFF`]. Such terms are negligible against the maximum's 1, and flushing them
/// keeps responsibilities from underflowing into subnormals, whose arithmetic is slow on
/// common CPUs.
#[inline(always)]
pub fn exp_rel<const F: bool>(x: f64) -> f64 {
    let e = exp::<F>(x);
    if x < EXP_REL_CUTOFF {
        0.0
    } else {
        e
    }
}

/// ln x for positive, normal, finite x; vectorizable.
#[inline(always)]
pub fn ln<const F: bool>(x: f64) -> f64 {
    let bits = x.to_bits();
    // Biased exponent as f64 without an int→float conversion (none vectorizes on SSE2).
    let e =
        f64::from_bits(0x4330_0000_0000_0000 | (bits >> 52)) - (4_503_599_627_370_496.0 + 1023.0);
    let m = f64::from_bits((bits & 0x000f_ffff_ffff_ffff) | 0x3ff0_0000_0000_0000);
    let big = m > std::f64::consts::SQRT_2;
    let m = if big { m * 0.5 } else { m };
    let e = if big { e + 1.0 } else { e };
    // ln m = 2 atanh(s), s = (m−1)/(m+1), |s| ≤ 0.1716: series to s^19.
    let s = (m - 1.0) / (m + 1.0);
    let s2 = s * s;
    // p = Σ_{i=0..8} s2^i / (2i+3), by Estrin's scheme (see `exp`).
    let s4 = s2 * s2;
    let s8 = s4 * s4;
    let a0 = madd::<F>(s2, 1.0 / 5.0, 1.0 / 3.0);
    let a1 = madd::<F>(s2, 1.0 / 9.0, 1.0 / 7.0);
    let a2 = madd::<F>(s2, 1.0 / 13.0, 1.0 / 11.0);
    let a3 = madd::<F>(s2, 1.0 / 17.0, 1.0 / 15.0);
    let p = madd::<F>(
        s8,
        madd::<F>(s8, 1.0 / 19.0, madd::<F>(s4, a3, a2)),
        madd::<F>(s4, a1, a0),
    );
    let lnm = 2.0 * s + 2.0 * s * s2 * p;
    e * LN2_HI + (e * LN2_LO + lnm)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn exp_matches_std() {
        exp_case::<false>();
        exp_case::<true>();
    }

    #[test]
    fn ln_matches_std() {
        ln_case::<false>();
        ln_case::<true>();
    }

    fn exp_case<const F: bool>() {
        let exp = exp::<F>;
        let exp_rel = exp_rel::<F>;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut worst = 0.0f64;
        for i in 0..200_000 {
            let x: f64 = if i % 2 == 0 {
                rng.random_range(-708.0..709.0)
            } else {
                rng.random_range(-2.0..2.0)
            };
            let (a, b) = (exp(x), x.exp());
            worst = worst.max(((a - b) / b).abs());
        }
        for x in [
            0.0,
            -0.0,
            1.0,
            -1.0,
            0.5 * std::f64::consts::LN_2,
            -708.0,
            709.0,
        ] {
            worst = worst.max(((exp(x) - x.exp()) / x.exp()).abs());
        }
        assert!(worst < 5e-16, "exp relative error {worst:e}");
        assert_eq!(exp(f64::NEG_INFINITY), exp(-708.0));
        assert_eq!(exp_rel(-40.5), 0.0);
        assert_eq!(exp_rel(-1.0), exp(-1.0));
        assert_eq!(exp(-1e300), exp(-708.0));
    }

    fn ln_case<const F: bool>() {
        let ln = ln::<F>;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let mut worst = 0.0f64;
        for i in 0..200_000 {
            let x: f64 = match i % 3 {
                0 => 10f64.powf(rng.random_range(-300.0..300.0)),
                1 => rng.random_range(0.5..2.0),
                _ => rng.random_range(1.0..64.0),
            };
            let (a, b) = (ln(x), x.ln());
            worst = worst.max((a - b).abs() / b.abs().max(1.0));
        }
        for x in [
            1.0,
            2.0,
            0.5,
            std::f64::consts::SQRT_2,
            f64::MIN_POSITIVE,
            f64::MAX,
            1.0 + 1e-15,
        ] {
            worst = worst.max((ln(x) - x.ln()).abs() / x.ln().abs().max(1.0));
        }
        assert!(worst < 4e-16, "ln error {worst:e}");
        assert_eq!(ln(1.0), 0.0);
    }
}
