//! High-precision references for verification: double-double arithmetic (≈ 32 significant
//! digits), the error functions computed with it by methods independent of Cody's rational
//! approximations, and the ETF quadratic form evaluated without cancellation.
//!
//! Nothing here is fast; it exists so that tests (and the continuum reference renderer)
//! can measure the f64 and f32 production code against something clearly more accurate.
//!
//! Double-double follows Dekker (1971) and Hida, Li & Bailey's QD library: a value is the
//! unevaluated sum `hi + lo` with |lo| ≤ ½ ulp(hi); products use an exact `fma` residual.

use std::ops::{Add, Div, Mul, Neg, Sub};

/// A double-double number `hi + lo`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Dd {
    /// Leading part (the value rounded to f64).
    pub hi: f64,
    /// Trailing part.
    pub lo: f64,
}

#[inline]
fn two_sum(a: f64, b: f64) -> (f64, f64) {
    let s = a + b;
    let bb = s - a;
    (s, (a - (s - bb)) + (b - bb))
}

#[inline]
fn quick_two_sum(a: f64, b: f64) -> (f64, f64) {
    let s = a + b;
    (s, b - (s - a))
}

#[inline]
fn two_prod(a: f64, b: f64) -> (f64, f64) {
    let p = a * b;
    (p, a.mul_add(b, -p))
}

impl Dd {
    /// Exactly `x`.
    pub const fn from_f64(x: f64) -> Self {
        Self { hi: x, lo: 0.0 }
    }
    /// The value rounded to f64.
    pub fn to_f64(self) -> f64 {
        self.hi + self.lo
    }
    /// π to double-double precision.
    pub const PI: Self = Self {
        hi: std::f64::consts::PI,
        lo: 1.224_646_799_147_353_2e-16,
    };
    /// ln 2 to double-double precision.
    pub const LN2: Self = Self {
        hi: std::f64::consts::LN_2,
        lo: 2.319_046_813_846_299_6e-17,
    };

    /// Square root (one Newton correction of the f64 root).
    pub fn sqrt(self) -> Self {
        if self.hi <= 0.0 {
            return Self::from_f64(0.0);
        }
        let s = self.hi.sqrt();
        let (p, e) = two_prod(s, s);
        let r = (self - Self { hi: p, lo: e }).to_f64();
        let (h, l) = quick_two_sum(s, r / (2.0 * s));
        Self { hi: h, lo: l }
    }

    /// exp(self), relative error ≈ 1e-29: argument reduction by k·ln2 and by 2¹⁰, Taylor series, repeated squaring.
    pub fn exp(self) -> Self {
        if self.hi < -745.2 {
            return Self::from_f64(0.0);
        }
        if self.hi > 709.7 {
            return Self::from_f64(f64::INFINITY);
        }
        let k = (self.hi / std::f64::consts::LN_2).round();
        let r = (self - Self::LN2 * Self::from_f64(k)) * Self::from_f64(1.0 / 1024.0);
        // |r| ≤ ln2/2048 < 3.4e-4: 12 Taylor terms reach 1e-50.
        let mut term = Self::from_f64(1.0);
        let mut sum = Self::from_f64(1.0);
        for n in 1..=12 {
            term = term * r / Self::from_f64(n as f64);
            sum = sum + term;
        }
        for _ in 0..10 {
            sum = sum * sum;
        }
        // Scale by 2^k in two halves so that neither factor under- or overflows early.
        let k = k as i32;
        let k1 = k / 2;
        let k2 = k - k1;
        let f1 = 2f64.powi(k1);
        let f2 = 2f64.powi(k2);
        Self {
            hi: sum.hi * f1 * f2,
            lo: sum.lo * f1 * f2,
        }
    }
}

impl Add for Dd {
    type Output = Self;
    fn add(self, y: Self) -> Self {
        let (s, e) = two_sum(self.hi, y.hi);
        let (t, f) = two_sum(self.lo, y.lo);
        let (s, e) = quick_two_sum(s, e + t);
        let (hi, lo) = quick_two_sum(s, e + f);
        Self { hi, lo }
    }
}

impl Neg for Dd {
    type Output = Self;
    fn neg(self) -> Self {
        Self {
            hi: -self.hi,
            lo: -self.lo,
        }
    }
}

impl Sub for Dd {
    type Output = Self;
    fn sub(self, y: Self) -> Self {
        self + (-y)
    }
}

impl Mul for Dd {
    type Output = Self;
    fn mul(self, y: Self) -> Self {
        let (p, e) = two_prod(self.hi, y.hi);
        let e = e + (self.hi * y.lo + self.lo * y.hi);
        let (hi, lo) = quick_two_sum(p, e);
        Self { hi, lo }
    }
}

impl Div for Dd {
    type Output = Self;
    fn div(self, y: Self) -> Self {
        let q1 = self.hi / y.hi;
        let r = self - y * Self::from_f64(q1);
        let q2 = r.hi / y.hi;
        let r = r - y * Self::from_f64(q2);
        let q3 = r.hi / y.hi;
        let (h, l) = quick_two_sum(q1, q2);
        Self { hi: h, lo: l } + Self::from_f64(q3)
    }
}

fn dd(x: f64) -> Dd {
    Dd::from_f64(x)
}

/// 2/√π in double-double.
fn two_over_sqrt_pi() -> Dd {
    dd(2.0) / Dd::PI.sqrt()
}

/// erf(x) by its Maclaurin series in double-double, for |x| ≤ 3 (the alternating series
/// loses at most log10(e^{x²}) ≈ 4 of its 32 digits there).
pub fn erf_series_dd(x: f64) -> Dd {
    let x2 = dd(x) * dd(x);
    let mut power = dd(x); // x^{2n+1} (−1)^n / n!
    let mut sum = dd(x);
    for n in 1..200 {
        power = -(power * x2) / dd(n as f64);
        let term = power / dd((2 * n + 1) as f64);
        sum = sum + term;
        if term.hi.abs() < 1e-34 * sum.hi.abs() {
            break;
        }
    }
    sum * two_over_sqrt_pi()
}

/// erfcx(x) = exp(x²) erfc(x) for x ≥ 2 by the Laplace continued fraction
/// erfc(x) = exp(−x²)/√π · 1/(x + (1/2)/(x + 1/(x + (3/2)/(x + …)))), evaluated backwards
/// with 4000 levels in double-double (converged to far below f64 resolution for x ≥ 2).
pub fn erfcx_cf_dd(x: f64) -> Dd {
    let xd = dd(x);
    let mut t = xd;
    for k in (1..4000).rev() {
        t = xd + dd(k as f64 * 0.5) / t;
    }
    dd(1.0) / (Dd::PI.sqrt() * t)
}

/// erf(x) in double-double for any x (series for |x| ≤ 3, continued fraction beyond).
pub fn erf_dd(x: f64) -> Dd {
    if x.abs() <= 3.0 {
        erf_series_dd(x)
    } else {
        let c = erfc_dd(x.abs());
        let r = dd(1.0) - c;
        if x < 0.0 {
            -r
        } else {
            r
        }
    }
}

/// erfc(x) in double-double for any x.
pub fn erfc_dd(x: f64) -> Dd {
    if x >= 2.0 {
        erfcx_cf_dd(x) * (-(dd(x) * dd(x))).exp()
    } else if x <= -2.0 {
        dd(2.0) - erfcx_cf_dd(-x) * (-(dd(x) * dd(x))).exp()
    } else {
        dd(1.0) - erf_series_dd(x)
    }
}

/// erfcx(x) in double-double for any x with x² < 709.
pub fn erfcx_dd(x: f64) -> Dd {
    let e = (dd(x) * dd(x)).exp();
    if x >= 2.0 {
        erfcx_cf_dd(x)
    } else if x <= -2.0 {
        dd(2.0) * e - erfcx_cf_dd(-x)
    } else {
        e * (dd(1.0) - erf_series_dd(x))
    }
}

/// The ETF quadratic form (x − μ)ᵀ Σ⁻¹ (x − μ) for the f64 inputs taken as exact, evaluated
/// in double-double through the adjugate: (Σyy dx² − 2Σxy dx dy + Σxx dy²)/det Σ. Accurate to
/// ≈ 1e-30·cond(Σ) relative, i.e. exact in f64 terms for any condition below 1e12.
pub fn quad_form_dd(mean: [f64; 2], cov: [f64; 3], x: [f64; 2]) -> Dd {
    let dx = dd(x[0]) - dd(mean[0]);
    let dy = dd(x[1]) - dd(mean[1]);
    quad_form_delta_dd(cov, dx, dy)
}

/// As [`quad_form_dd`] but for a double-double offset (dx, dy) = x − μ.
pub fn quad_form_delta_dd(cov: [f64; 3], dx: Dd, dy: Dd) -> Dd {
    let (sxx, sxy, syy) = (dd(cov[0]), dd(cov[1]), dd(cov[2]));
    let det = sxx * syy - sxy * sxy;
    let num = syy * dx * dx - dd(2.0) * sxy * dx * dy + sxx * dy * dy;
    num / det
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dd_arithmetic_is_exact_beyond_f64() {
        // (1 + 2^-60)² − 1 = 2^-59 + 2^-120: invisible in f64, kept by double-double.
        let a = dd(1.0) + dd(2f64.powi(-60));
        let b = a * a - dd(1.0);
        assert!((b.hi - 2f64.powi(-59)).abs() < 2f64.powi(-110));
        let third = dd(1.0) / dd(3.0);
        let back = third * dd(3.0) - dd(1.0);
        assert!(back.to_f64().abs() < 1e-31);
        let s = dd(2.0).sqrt();
        assert!((s * s - dd(2.0)).to_f64().abs() < 1e-31);
    }

    #[test]
    fn dd_exp_matches_identities() {
        // exp(1)·exp(−1) = 1 and exp(ln 2) = 2 to ~1e-28 (ten squarings amplify the 1e-32
        // rounding of the reduced series 1024-fold).
        let e = dd(1.0).exp();
        assert!((e * dd(-1.0).exp() - dd(1.0)).to_f64().abs() < 1e-28);
        assert!((Dd::LN2.exp() - dd(2.0)).to_f64().abs() < 1e-28);
        assert!((e.hi - std::f64::consts::E).abs() <= f64::EPSILON * 3.0);
        let big = dd(-700.0).exp();
        assert!((big.hi / (-700f64).exp() - 1.0).abs() < 1e-14);
    }

    #[test]
    fn series_and_continued_fraction_agree_where_both_apply() {
        for &x in &[2.0, 2.5, 3.0] {
            let a = dd(1.0) - erf_series_dd(x);
            let b = erfcx_cf_dd(x) * (-(dd(x) * dd(x))).exp();
            let rel = ((a - b) / b).to_f64().abs();
            assert!(rel < 1e-24, "x={x}: rel {rel:e}");
        }
    }
}
