//! A 2×2 covariance as an ellipse: Σ = R(θ) diag(r₁², r₂²) R(θ)ᵀ with radii r₁ ≥ r₂ > 0
//! (the standard deviations along the major and minor axes) and θ the angle of the major axis
//! from the x (value) axis, counter-clockwise towards y (gradient magnitude). The precision
//! Σ⁻¹ has the same axes with radii 1/r₁, 1/r₂; this is the paper's eq. 12 (Σ⁻¹ decomposed
//! into a rotation and a scaling), which is how scaling and rotation act on an ETF.
//!
//! # How it works
//! For Σ = [[a, b], [b, c]], with m = (a + c)/2, h = (a − c)/2 and ρ = hypot(h, b):
//! λ₁ = m + ρ (a sum of non-negative terms: no cancellation), λ₂ = det Σ / λ₁ with the
//! determinant from [`det_sym2`] (Kahan's fma trick), so even at
//! condition 1e12 the small eigenvalue keeps nearly full relative accuracy, where m − ρ would
//! lose every digit. θ = ½·atan2(b, h) ∈ (−π/2, π/2].
//!
//! **Nearly circular ellipses.** When ρ ≤ [`CIRCLE_GAP`]·λ₁ (4ε) the axis direction is
//! decided by rounding noise in the entries; θ is then set to exactly 0 (major axis along
//! x), so exact and noisy circles decompose alike. Nothing blows up above that gap either:
//! atan2 is bounded, and the reconstruction error of a wrong θ is (λ₁ − λ₂)·|δθ| ≤ 2ρ, i.e.
//! at rounding level wherever θ itself is ill-determined.
//!
//! **Back to Σ** ([`Ellipse::covariance`]): xx = λ₁cos²θ + λ₂sin²θ, yy = λ₁sin²θ + λ₂cos²θ,
//! xy = (λ₁ − λ₂) sinθ cosθ. The matrix is exactly symmetric by construction (one xy value
//! for both places). Radii are first clamped ([`clamp_radii`]): r₂ ≥ r₁/√[`MAX_CONDITION`] and
//! both within [[`RADIUS_MIN`], [`RADIUS_MAX`]]. With condition ≤ 1e12 the rounding of the
//! entries (≈ ε·λ₁ each) perturbs det Σ by ≈ 1e-15·λ₁², far below λ₁λ₂ ≥ 1e-12·λ₁², so the
//! result is positive definite and accepted by [`Etf::new`](crate::tf::etf::Etf::new)
//! (which needs det/(xx·yy) > 1e-15); the randomized tests check this at every angle.
//!
//! # Limitations
//! Covariances more elongated than [`MAX_CONDITION`] are made rounder when rebuilt (their
//! minor radius is raised to the floor); decomposition itself is exact for any SPD input.

use crate::tf::etf::det_sym2;
use std::f64::consts::{FRAC_PI_2, PI};

/// Largest condition number λ₁/λ₂ a rebuilt covariance may have (radius ratio 1e6).
pub const MAX_CONDITION: f64 = 1e12;
/// Smallest radius (standard deviation) a rebuilt covariance may have: variances stay
/// ≥ 1e-120 and determinants ≥ 1e-240, normal f64 numbers whose inverses are finite. Features
/// live in [0, 1], so this never limits a meaningful ETF.
pub const RADIUS_MIN: f64 = 1e-60;
/// Largest radius a rebuilt covariance may have (variances ≤ 1e120, determinants ≤ 1e240).
pub const RADIUS_MAX: f64 = 1e60;
/// Relative eigenvalue half-gap ρ/λ₁ at or below which an ellipse counts as a circle and
/// θ = 0 (4ε: the rounding level of the entries, where the axis is noise). Snapping moves
/// the rebuilt Σ by at most 2ρ ≤ 8ε·λ₁.
pub const CIRCLE_GAP: f64 = 4.0 * f64::EPSILON;

/// Why a matrix has no ellipse.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum EllipseError {
    /// An entry is NaN or infinite.
    #[error("{0:?} has a non-finite entry; give finite numbers")]
    NotFinite([[f64; 2]; 2]),
    /// The off-diagonal entries differ by more than 1e-12 relative.
    #[error("{0:?} is not symmetric; make [0][1] equal [1][0]")]
    NotSymmetric([[f64; 2]; 2]),
    /// Not positive definite (a variance or the determinant is ≤ 0).
    #[error(
        "{0:?} is not positive definite (variances must be > 0 and xx·yy > xy²); \
         regularize it (add a small multiple of the identity)"
    )]
    NotDefinite([[f64; 2]; 2]),
}

/// An ellipse: radii (major first) and the major axis angle; see the module docs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ellipse {
    /// Standard deviations along the major and minor axes, `radii[0] ≥ radii[1] > 0`.
    pub radii: [f64; 2],
    /// Angle of the major axis in radians from +x towards +y, in (−π/2, π/2].
    pub angle: f64,
}

/// Symmetric 2×2 eigen decomposition: (λ_big, λ_small, angle of λ_big's eigenvector).
fn sym_eig(m: [[f64; 2]; 2]) -> Result<(f64, f64, f64), EllipseError> {
    let (a, b, c) = (m[0][0], m[0][1], m[1][1]);
    if !m.iter().flatten().all(|v| v.is_finite()) {
        return Err(EllipseError::NotFinite(m));
    }
    let scale = m[0][1].abs().max(m[1][0].abs()).max(f64::MIN_POSITIVE);
    if (m[0][1] - m[1][0]).abs() > 1e-12 * scale {
        return Err(EllipseError::NotSymmetric(m));
    }
    if a <= 0.0 || c <= 0.0 {
        return Err(EllipseError::NotDefinite(m));
    }
    // Halve before adding so a + c cannot overflow.
    let mid = 0.5 * a + 0.5 * c;
    let half = 0.5 * a - 0.5 * c;
    let rho = half.hypot(b);
    let big = mid + rho;
    let det = det_sym2(a, b, c);
    if det.is_nan() || det <= 0.0 || !big.is_finite() {
        return Err(EllipseError::NotDefinite(m));
    }
    let small = (det / big).min(big);
    if small.is_nan() || small <= 0.0 {
        return Err(EllipseError::NotDefinite(m));
    }
    let angle = if rho <= CIRCLE_GAP * big {
        0.0
    } else {
        wrap_angle(0.5 * b.atan2(half))
    };
    Ok((big, small, angle))
}

/// `angle` reduced modulo π into (−π/2, π/2] (an axis has no direction).
pub fn wrap_angle(angle: f64) -> f64 {
    if angle > -FRAC_PI_2 && angle <= FRAC_PI_2 {
        return angle;
    }
    let r = (angle + FRAC_PI_2).rem_euclid(PI) - FRAC_PI_2;
    // rem_euclid gives [0, π): map the −π/2 end to +π/2.
    if r <= -FRAC_PI_2 {
        r + PI
    } else {
        r
    }
}

/// Radii clamped to the rebuild limits: both into [[`RADIUS_MIN`], [`RADIUS_MAX`]], then the
/// smaller raised to at least larger/√[`MAX_CONDITION`]. Order is kept; NaN becomes
/// [`RADIUS_MIN`].
pub fn clamp_radii(radii: [f64; 2]) -> [f64; 2] {
    let c = |r: f64| {
        if r.is_nan() {
            RADIUS_MIN
        } else {
            r.clamp(RADIUS_MIN, RADIUS_MAX)
        }
    };
    let [mut r0, mut r1] = [c(radii[0]), c(radii[1])];
    let floor = r0.max(r1) / MAX_CONDITION.sqrt();
    if r0 < floor {
        r0 = floor;
    }
    if r1 < floor {
        r1 = floor;
    }
    [r0, r1]
}

/// Σ = λ_u u uᵀ + λ_w w wᵀ with u = (cos θ, sin θ), w = (−sin θ, cos θ), from radii (any
/// order: `radii[0]` along u) after [`clamp_radii`]. Exactly symmetric.
pub fn compose(radii: [f64; 2], angle: f64) -> [[f64; 2]; 2] {
    let [r0, r1] = clamp_radii(radii);
    let (l0, l1) = (r0 * r0, r1 * r1);
    let (s, c) = angle.sin_cos();
    let xx = l0 * c * c + l1 * s * s;
    let yy = l0 * s * s + l1 * c * c;
    let xy = (l0 - l1) * s * c;
    [[xx, xy], [xy, yy]]
}

impl Ellipse {
    /// Decomposes a covariance Σ.
    ///
    /// # Errors
    /// [`EllipseError`] when Σ is not finite, not symmetric (1e-12 relative) or not positive
    /// definite.
    pub fn from_covariance(cov: [[f64; 2]; 2]) -> Result<Self, EllipseError> {
        let (big, small, angle) = sym_eig(cov)?;
        Ok(Self {
            radii: [big.sqrt(), small.sqrt()],
            angle,
        })
    }

    /// Decomposes a precision Σ⁻¹ (eq. 12): the major axis of the ellipse is the eigenvector
    /// of the *smallest* precision eigenvalue.
    ///
    /// # Errors
    /// As [`Ellipse::from_covariance`].
    pub fn from_precision(prec: [[f64; 2]; 2]) -> Result<Self, EllipseError> {
        let (big, small, angle_big) = sym_eig(prec)?;
        let circle = (big - small) <= 2.0 * CIRCLE_GAP * big;
        Ok(Self {
            radii: [1.0 / small.sqrt(), 1.0 / big.sqrt()],
            angle: if circle {
                0.0
            } else {
                wrap_angle(angle_big + FRAC_PI_2)
            },
        })
    }

    /// Σ rebuilt from the (clamped, see [`clamp_radii`]) radii and the angle: exactly
    /// symmetric and positive definite.
    pub fn covariance(&self) -> [[f64; 2]; 2] {
        compose(self.radii, self.angle)
    }

    /// Σ⁻¹ rebuilt the same way, radii 1/r (from the clamped radii).
    pub fn precision(&self) -> [[f64; 2]; 2] {
        let [r0, r1] = clamp_radii(self.radii);
        let (p0, p1) = (1.0 / (r0 * r0), 1.0 / (r1 * r1));
        let (s, c) = self.angle.sin_cos();
        let xx = p0 * c * c + p1 * s * s;
        let yy = p0 * s * s + p1 * c * c;
        let xy = (p0 - p1) * s * c;
        [[xx, xy], [xy, yy]]
    }

    /// Unit vectors of the major and minor axes: (cos θ, sin θ) and (−sin θ, cos θ).
    pub fn axes(&self) -> [[f64; 2]; 2] {
        let (s, c) = self.angle.sin_cos();
        [[c, s], [-s, c]]
    }
}
