//! Elliptical transfer functions (docs/image-model.md#etf) and their analytic segment integrals (the paper's
//! eqs. 10–11), in f64.
//!
//! # How it works
//! An ETF is τ(x) = α·exp(−½ (x − μ)ᵀ Σ⁻¹ (x − μ)). With the Cholesky factor Σ = L Lᵀ and the
//! whitening map z = W (x − μ), W = L⁻¹, the quadratic form is |z|². Along a ray segment of
//! length D the features move linearly from x_f to x_b, so z moves linearly from z_f to z_b
//! and the segment's optical depth is
//!
//! ```text
//! R = α·D·M(z_f, z_b),   M = ∫₀¹ exp(−½ |z_f + t (z_b − z_f)|²) dt.
//! ```
//!
//! Splitting z into its component along the segment direction ŵ (u = z·ŵ, running from
//! u₀ = z_f·ŵ to u₁ = z_b·ŵ = u₀ + s, s = |z_b − z_f|) and the constant perpendicular
//! distance h = |z_f × ŵ| gives
//!
//! ```text
//! M = exp(−½h²)·√(π/2)·[erf(u₁/√2) − erf(u₀/√2)] / s,
//! ```
//!
//! which is the paper's form with A = s²/D², B, C the coefficients of q(λ) = Aλ² + Bλ + C;
//! C − B²/(4A) = h² is computed as a square, so it is never negative (no clamp is needed;
//! the naive difference C − B²/4A can come out negative by rounding when the segment passes
//! within √ε of the ETF centre, see `tests/suite/tf_segment.rs`).
//!
//! Three evaluation branches, each stable where it is used:
//! * **Series** when s·(1 + |u_m|) ≤ 2 (u_m the midpoint's u; this covers A → 0 and A = 0):
//!   M = exp(−½|z_m|²)·Σₖ He₂ₖ(u_m)(s/2)²ᵏ/(2k+1)!, the Taylor series of the integral about the
//!   midpoint (He = probabilists' Hermite polynomials, built by their three-term recurrence
//!   on pre-scaled values so nothing overflows). At s = 0 it is exactly exp(−½|z|²), the
//!   constant-feature value α·D·exp(−½C). No threshold jump: at the switch both branches
//!   agree to ~1e-15 relative (tested).
//! * **Same-tail** when u₀ ≥ 0 (or, mirrored, u₁ ≤ 0): erf(b) − erf(a) = erfc(a) − erfc(b) =
//!   e^{−a²}[erfcx(a) − e^{−(b−a)(b+a)} erfcx(b)], the common exponential merged with
//!   exp(−½h²) into exp(−½ q(z_near)). Nothing underflows before the result does and the
//!   bracket is a difference of two terms in (0, 1] whose ratio is ≤ e^{−δ}, δ bounded away
//!   from 0 outside the series range, so at most about one digit cancels.
//! * **Straddle** when u₀ < 0 < u₁: erf(b) + erf(−a), a sum of two positive terms.
//!
//! # Colour of a segment
//! The pixel integral (docs/image-model.md) over one segment, entered with transmittance 1, is
//! E = ∫₀ᴰ T(λ) Σⱼ τⱼ(λ) cⱼ dλ, T(λ) = exp(−∫₀^λ τ). [`segment`] returns the standard
//! pre-integrated approximation E ≈ (1 − e^{−R})·Σⱼ Rⱼ cⱼ / R, exact when the mix τⱼ/τ is
//! constant along the segment (one ETF, or constant features). Otherwise its error is
//! O(R²·δ) where δ is the change of the mix along the segment; for smooth fields δ = O(D)
//! and R = O(D), so the local error is O(D³) and the error of a whole ray O(D²).
//! [`segment_exact`] computes E by adaptive quadrature (the partial optical depths inside
//! it are the analytic ones) for tests.

//!
//! # Limitations
//! Whitened end points beyond |z| = 1e150 (a Gaussian 1e150 standard deviations away) give
//! M = 0 even if the segment between them passes the centre; with features in [0, 1] that
//! needs σ < 1e-150. The colour of a segment is the approximation above, not exact.

use super::erf::{erf, erfcx};
use super::quad;
use super::TfError;

/// Above this whitened radius the Gaussian is 0 in f64 for any practical segment
/// (exp(−½·1e300) underflows); treating it as 0 keeps squares from overflowing.
const Z_HUGE: f64 = 1e150;
/// Series branch while s·(1 + |u_m|) ≤ this (see the module docs).
pub const SERIES_KAPPA: f64 = 2.0;
/// Series terms at most (k = 0..SERIES_MAX_TERMS); at κ = 2 the 12th term is < 1e-19.
const SERIES_MAX_TERMS: usize = 16;

/// Which formula [`gauss_segment_mean_with`] uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SegmentMethod {
    /// Pick by the rule in the module docs (what production code uses).
    Auto,
    /// Force the midpoint Taylor series (accurate only for s·(1+|u_m|) ≲ 4).
    Series,
    /// Force the erf/erfcx closed form (inaccurate for s·(1+|u_m|) ≪ 1).
    Closed,
}

/// An elliptical transfer function τ(x) = opacity·exp(−½ (x − mean)ᵀ cov⁻¹ (x − mean)) with
/// its precision and whitening precomputed.
#[derive(Clone, Debug, PartialEq)]
pub struct Etf {
    /// Centre μ in normalized feature coordinates.
    pub mean: [f64; 2],
    /// Linear RGB emission colour.
    pub color: [f64; 3],
    /// Peak extinction per unit length (docs/image-model.md#etf), ≥ 0.
    pub opacity: f64,
    /// Whether renderers include this ETF.
    pub visible: bool,
    cov: [f64; 3],
    precision: [f64; 3],
    whiten: [f64; 3],
}

/// det [[a, b], [b, c]] = a·c − b² with Kahan's fma trick: correct to a few ulp of the
/// result even when the two products nearly cancel (condition numbers up to ~1e15).
pub fn det_sym2(a: f64, b: f64, c: f64) -> f64 {
    let w = b * b;
    let e = (-b).mul_add(b, w); // w − b² exactly
    let f = a.mul_add(c, -w);
    f + e
}

impl Etf {
    /// Validates and builds an ETF. `cov` is `[xx, xy, yy]`.
    ///
    /// # Errors
    /// [`TfError::Invalid`] naming the field when a value is not finite, the covariance is
    /// not symmetric positive definite, or the opacity is negative.
    pub fn new(
        mean: [f64; 2],
        cov: [f64; 3],
        color: [f64; 3],
        opacity: f64,
        visible: bool,
    ) -> Result<Self, TfError> {
        let bad = |field: &'static str, why: String| TfError::Invalid { field, why };
        if !mean.iter().all(|v| v.is_finite()) {
            return Err(bad("mean", format!("{mean:?} is not finite")));
        }
        if !color.iter().all(|v| v.is_finite()) {
            return Err(bad("color", format!("{color:?} is not finite")));
        }
        if !(opacity.is_finite() && opacity >= 0.0) {
            return Err(bad(
                "opacity",
                format!("{opacity} must be a finite extinction ≥ 0 per unit length"),
            ));
        }
        let [sxx, sxy, syy] = cov;
        if !cov.iter().all(|v| v.is_finite()) || sxx <= 0.0 || syy <= 0.0 {
            return Err(bad(
                "covariance",
                format!("{cov:?} (xx, xy, yy) needs finite entries and positive variances"),
            ));
        }
        let det = det_sym2(sxx, sxy, syy);
        // Relative determinant below 1e-15: condition beyond ~1e15, not usable in f64.
        let definite = det > 0.0 && det / (sxx * syy) > 1e-15;
        if !definite {
            return Err(bad(
                "covariance",
                format!(
                    "{cov:?} (xx, xy, yy) is not positive definite (det {det:e}, condition \
                     beyond 1e15); regularize it (add a small multiple of the identity)"
                ),
            ));
        }
        let precision = [syy / det, -sxy / det, sxx / det];
        // Σ = L Lᵀ, L = [[l00, 0], [l10, l11]]; W = L⁻¹ = [[1/l00, 0], [−l10/(l00 l11), 1/l11]].
        let l00 = sxx.sqrt();
        let l11 = (det / sxx).sqrt();
        let whiten = [1.0 / l00, -sxy / (sxx * l11), 1.0 / l11];
        Ok(Self {
            mean,
            color,
            opacity,
            visible,
            cov,
            precision,
            whiten,
        })
    }

    /// The ETF of one model component (docs/model.md#components).
    ///
    /// # Errors
    /// As [`Etf::new`]; also when the covariance matrix is not symmetric.
    pub fn from_component(c: &crate::gmm::model::Component) -> Result<Self, TfError> {
        let m = c.covariance;
        let scale = m[0][1].abs().max(m[1][0].abs()).max(f64::MIN_POSITIVE);
        if (m[0][1] - m[1][0]).abs() > 1e-12 * scale {
            return Err(TfError::Invalid {
                field: "covariance",
                why: format!("{m:?} is not symmetric"),
            });
        }
        Self::new(
            c.mean,
            [m[0][0], m[0][1], m[1][1]],
            c.color,
            c.opacity,
            c.visible,
        )
    }

    /// Covariance `[xx, xy, yy]`.
    pub fn cov(&self) -> [f64; 3] {
        self.cov
    }

    /// Precision Σ⁻¹ as `[xx, xy, yy]`.
    pub fn precision(&self) -> [f64; 3] {
        self.precision
    }

    /// Whitening W = L⁻¹ (lower triangular) as `[w00, w10, w11]`: z = (w00·dx, w10·dx + w11·dy).
    pub fn whitening(&self) -> [f64; 3] {
        self.whiten
    }

    /// z = W (x − μ); |z|² is the quadratic form.
    #[inline]
    pub fn whiten(&self, x: [f64; 2]) -> [f64; 2] {
        let dx = x[0] - self.mean[0];
        let dy = x[1] - self.mean[1];
        [
            self.whiten[0] * dx,
            self.whiten[1] * dx + self.whiten[2] * dy,
        ]
    }

    /// (x − μ)ᵀ Σ⁻¹ (x − μ), as a sum of squares (never negative).
    #[inline]
    pub fn quad_form(&self, x: [f64; 2]) -> f64 {
        let z = self.whiten(x);
        z[0] * z[0] + z[1] * z[1]
    }

    /// τ(x), the extinction per unit length at feature x.
    #[inline]
    pub fn extinction(&self, x: [f64; 2]) -> f64 {
        self.opacity * (-0.5 * self.quad_form(x)).exp()
    }
}

/// M(z_f, z_b) = ∫₀¹ exp(−½|z_f + t(z_b − z_f)|²) dt, the mean of the unit Gaussian along a
/// whitened segment, by the branch rule of the module docs. In [0, 1]; 0 for non-finite input.
pub fn gauss_segment_mean(zf: [f64; 2], zb: [f64; 2]) -> f64 {
    gauss_segment_mean_with(zf, zb, SegmentMethod::Auto)
}

/// [`gauss_segment_mean`] with the branch chosen by the caller (for tests of each branch).
pub fn gauss_segment_mean_with(zf: [f64; 2], zb: [f64; 2], method: SegmentMethod) -> f64 {
    let all = [zf[0], zf[1], zb[0], zb[1]];
    if !all.iter().all(|v| v.is_finite() && v.abs() < Z_HUGE) {
        return 0.0;
    }
    let w = [zb[0] - zf[0], zb[1] - zf[1]];
    let s = w[0].hypot(w[1]);
    let zm = [0.5 * (zf[0] + zb[0]), 0.5 * (zf[1] + zb[1])];
    if s == 0.0 {
        return (-0.5 * (zm[0] * zm[0] + zm[1] * zm[1])).exp();
    }
    let dir = [w[0] / s, w[1] / s];
    let um = zm[0] * dir[0] + zm[1] * dir[1];
    let use_series = match method {
        SegmentMethod::Auto => s * (1.0 + um.abs()) <= SERIES_KAPPA,
        SegmentMethod::Series => true,
        SegmentMethod::Closed => false,
    };
    if use_series {
        series_mean(zm, um, s)
    } else {
        closed_mean(zf, zb, dir, s)
    }
}

/// Midpoint Taylor series: exp(−½|z_m|²)·Σₖ He₂ₖ(u_m)(s/2)²ᵏ/(2k+1)!.
fn series_mean(zm: [f64; 2], um: f64, s: f64) -> f64 {
    let h = 0.5 * s;
    let a = h * um;
    let b = h * h;
    // g_n = He_n(u_m)·hⁿ obeys g_{n+1} = a·g_n − n·b·g_{n−1}.
    let mut g_prev = 1.0; // g_0
    let mut g = a; // g_1
    let mut sum = 1.0;
    let mut inv_fact = 1.0; // 1/(n+1)! for the current n
    for k in 1..=SERIES_MAX_TERMS {
        // advance from n = 2k−1 to n = 2k, then to 2k+1
        let n = (2 * k - 1) as f64;
        let g_even = a * g - n * b * g_prev; // g_{2k}
        let g_odd = a * g_even - (n + 1.0) * b * g; // g_{2k+1}
        inv_fact /= (2 * k) as f64 * (2 * k + 1) as f64;
        let term = g_even * inv_fact;
        sum += term;
        g_prev = g_even;
        g = g_odd;
        // Stop once both the even and the odd scaled values are negligible: the recurrence
        // cannot grow them again (its coefficients are ≤ 1 for s·(1+|u_m|) ≤ 2), whereas a
        // single small term may just be near a Hermite zero.
        if (g_even.abs() + g_odd.abs()) * inv_fact <= 1e-17 * sum.abs() {
            break;
        }
    }
    let qm = zm[0] * zm[0] + zm[1] * zm[1];
    // The sum is ≥ exp(−|u_m| h − h²/2) > 0 mathematically; guard rounding anyway.
    (-0.5 * qm).exp() * sum.max(0.0)
}

/// Closed form through erf/erfcx (same-tail or straddle, see the module docs).
fn closed_mean(zf: [f64; 2], zb: [f64; 2], dir: [f64; 2], s: f64) -> f64 {
    const FRAC_1_SQRT_2: f64 = std::f64::consts::FRAC_1_SQRT_2;
    let u0 = zf[0] * dir[0] + zf[1] * dir[1];
    let u1 = zb[0] * dir[0] + zb[1] * dir[1];
    // Perpendicular distance from both ends, averaged (equal in exact arithmetic).
    let h0 = zf[0] * dir[1] - zf[1] * dir[0];
    let h1 = zb[0] * dir[1] - zb[1] * dir[0];
    let h = 0.5 * (h0 + h1);
    let h2 = h * h;
    let integral = if u0 >= 0.0 || u1 <= 0.0 {
        // Same tail: near end a ≥ 0, far end b ≥ a (mirrored when both are negative).
        let (near, far) = if u0 >= 0.0 { (u0, u1) } else { (-u1, -u0) };
        let a = near * FRAC_1_SQRT_2;
        let b = far * FRAC_1_SQRT_2;
        let delta = (b - a) * (b + a);
        let bracket = (erfcx(a) - (-delta).exp() * erfcx(b)).max(0.0);
        (-0.5 * (h2 + near * near)).exp() * bracket
    } else {
        (-0.5 * h2).exp() * (erf(u1 * FRAC_1_SQRT_2) + erf(-u0 * FRAC_1_SQRT_2))
    };
    // (1/s)∫_{u0}^{u1} e^{−u²/2} du = √(π/2)·[erf difference]/s.
    const SQRT_FRAC_PI_2: f64 = 1.253_314_137_315_500_3;
    (SQRT_FRAC_PI_2 * integral / s).min(1.0)
}

/// Optical depth R = ∫₀ᴰ τ(x(λ)) dλ of one ETF over a segment of length `d` (docs/formats.md#length-unit
/// units) whose features move linearly from `xf` to `xb`. Ignores `visible`.
pub fn segment_optical_depth(etf: &Etf, xf: [f64; 2], xb: [f64; 2], d: f64) -> f64 {
    if d.is_nan() || d <= 0.0 || etf.opacity == 0.0 {
        return 0.0;
    }
    etf.opacity * d * gauss_segment_mean(etf.whiten(xf), etf.whiten(xb))
}

/// (1 − e^{−r})/r for r ≥ 0, → 1 as r → 0 without cancellation.
#[inline]
pub fn one_minus_exp_neg_over(r: f64) -> f64 {
    if r < 1e-300 {
        1.0
    } else {
        -(-r).exp_m1() / r
    }
}

/// What a segment contributes, entered with transmittance 1.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Segment {
    /// Total optical depth R = Σⱼ Rⱼ (so the segment's transmittance is e^{−R}).
    pub optical_depth: f64,
    /// Emitted linear RGB, ∫ T τ c (pre-integrated approximation or exact, see the caller).
    pub emission: [f64; 3],
}

/// Sums Rⱼ and Σ Rⱼ cⱼ over the visible ETFs.
fn depths(etfs: &[Etf], xf: [f64; 2], xb: [f64; 2], d: f64) -> (f64, [f64; 3]) {
    let mut r = 0.0;
    let mut rc = [0.0; 3];
    for e in etfs.iter().filter(|e| e.visible) {
        let rj = segment_optical_depth(e, xf, xb, d);
        r += rj;
        for (acc, c) in rc.iter_mut().zip(e.color) {
            *acc += rj * c;
        }
    }
    (r, rc)
}

/// Optical depth and emission of a segment for a set of ETFs (invisible ones skipped), with
/// the pre-integrated colour approximation E = (1 − e^{−R})·Σ Rⱼcⱼ/R (module docs).
pub fn segment(etfs: &[Etf], xf: [f64; 2], xb: [f64; 2], d: f64) -> Segment {
    let (r, rc) = depths(etfs, xf, xb, d);
    let k = one_minus_exp_neg_over(r);
    Segment {
        optical_depth: r,
        emission: rc.map(|v| v * k),
    }
}

/// The exact emission ∫₀ᴰ T(λ) Σⱼ τⱼ(x(λ)) cⱼ dλ by adaptive Gauss–Kronrod quadrature (one
/// integral per colour channel) to relative tolerance `rel_tol`; T(λ) uses the analytic
/// partial optical depths. For tests and references; slow.
pub fn segment_exact(etfs: &[Etf], xf: [f64; 2], xb: [f64; 2], d: f64, rel_tol: f64) -> Segment {
    let (r, _) = depths(etfs, xf, xb, d);
    let at = |lam: f64| -> [f64; 2] {
        let t = if d > 0.0 { lam / d } else { 0.0 };
        [xf[0] + t * (xb[0] - xf[0]), xf[1] + t * (xb[1] - xf[1])]
    };
    // Break points where each ETF's Gaussian peaks along the segment and at ±1…16 widths:
    // a GK15 rule whose nodes all miss a narrow peak reports error 0 (see `quad`).
    let mut breaks = Vec::new();
    for e in etfs.iter().filter(|e| e.visible) {
        let zf = e.whiten(xf);
        let zb = e.whiten(xb);
        let w = [zb[0] - zf[0], zb[1] - zf[1]];
        let s2 = w[0] * w[0] + w[1] * w[1];
        if s2 > 0.0 {
            let t0 = -(zf[0] * w[0] + zf[1] * w[1]) / s2;
            let width = 1.0 / s2.sqrt();
            for k in [-16.0, -8.0, -4.0, -2.0, -1.0, 0.0, 1.0, 2.0, 4.0, 8.0, 16.0] {
                breaks.push((t0 + k * width) * d);
            }
        }
    }
    // Geometric breaks towards both ends resolve a boundary layer when a peak lies just
    // outside the segment.
    for k in 1..=14 {
        let t = 10f64.powi(-k);
        breaks.extend([t * d, (1.0 - t) * d]);
    }
    let mut emission = [0.0; 3];
    for (ch, out) in emission.iter_mut().enumerate() {
        let f = |lam: f64| {
            let x = at(lam);
            let (theta, _) = depths(etfs, xf, x, lam);
            let e: f64 = etfs
                .iter()
                .filter(|e| e.visible)
                .map(|e| e.extinction(x) * e.color[ch])
                .sum();
            (-theta).exp() * e
        };
        *out = quad::integrate(f, 0.0, d, &breaks, rel_tol, 0.0, 4000).value;
    }
    Segment {
        optical_depth: r,
        emission,
    }
}
