//! Bivariate Gaussians with their Cholesky factors precomputed, and mixtures of them.
//!
//! Covariances are stored as `[xx, xy, yy]`. The Cholesky factor L (Σ = L Lᵀ, lower) and its
//! inverse L⁻¹ (scikit-learn's `precisions_chol`, here lower triangular: Σ⁻¹ = L⁻ᵀ L⁻¹) are
//! computed once, so a log-density costs a handful of multiply-adds.

use super::error::{GmmError, Result};

/// ln(2π).
pub const LN_2PI: f64 = 1.837_877_066_409_345_5;

/// A bivariate normal distribution N(mean, cov).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Gaussian2 {
    /// Mean in normalized feature coordinates.
    pub mean: [f64; 2],
    /// Covariance as `[xx, xy, yy]`; symmetric positive definite.
    pub cov: [f64; 3],
    chol: [f64; 3],
    prec_chol: [f64; 3],
    log_det: f64,
}

impl Gaussian2 {
    /// A Gaussian with the given mean and covariance `[xx, xy, yy]`.
    ///
    /// # Errors
    /// [`GmmError::Covariance`] (with `component = usize::MAX`; see [`Gaussian2::with_index`])
    /// if the mean is not finite or the covariance is not positive definite.
    pub fn new(mean: [f64; 2], cov: [f64; 3]) -> Result<Self> {
        let bad = |what: String| GmmError::Covariance {
            component: usize::MAX,
            what,
        };
        if !(mean[0].is_finite() && mean[1].is_finite()) {
            return Err(bad(format!("mean {mean:?} is not finite")));
        }
        let [xx, xy, yy] = cov;
        if !(xx.is_finite() && xy.is_finite() && yy.is_finite()) {
            return Err(bad(format!("covariance {cov:?} is not finite")));
        }
        if xx <= 0.0 || yy <= 0.0 {
            return Err(bad(format!(
                "covariance {cov:?} has a non-positive variance"
            )));
        }
        let l11 = xx.sqrt();
        let l21 = xy / l11;
        let r = yy - l21 * l21;
        // Relative test: a Schur complement below ~eps·yy is rounding, i.e. singular.
        if !(r > yy * 1e-14) {
            return Err(bad(format!(
                "covariance {cov:?} is not positive definite (correlation ≥ 1)"
            )));
        }
        let l22 = r.sqrt();
        let a = 1.0 / l11;
        let c = 1.0 / l22;
        let b = -l21 * a * c;
        Ok(Self {
            mean,
            cov,
            chol: [l11, l21, l22],
            prec_chol: [a, b, c],
            log_det: 2.0 * (l11.ln() + l22.ln()),
        })
    }

    /// Like [`Gaussian2::new`], naming component `j` in the error.
    ///
    /// # Errors
    /// As [`Gaussian2::new`].
    pub fn with_index(mean: [f64; 2], cov: [f64; 3], j: usize) -> Result<Self> {
        Self::new(mean, cov).map_err(|e| match e {
            GmmError::Covariance { what, .. } => GmmError::Covariance { component: j, what },
            e => e,
        })
    }

    /// An isotropic Gaussian N(mean, var·I).
    ///
    /// # Errors
    /// As [`Gaussian2::new`].
    pub fn isotropic(mean: [f64; 2], var: f64) -> Result<Self> {
        Self::new(mean, [var, 0.0, var])
    }

    /// Cholesky factor L of the covariance (lower): `[l11, l21, l22]`.
    pub fn chol(&self) -> [f64; 3] {
        self.chol
    }
    /// L⁻¹ (lower, scikit-learn's `precisions_chol` transposed): `[a, b, c]` with
    /// z = L⁻¹ (x − μ) = (a·dx, b·dx + c·dy).
    pub fn prec_chol(&self) -> [f64; 3] {
        self.prec_chol
    }
    /// ln det Σ.
    pub fn log_det(&self) -> f64 {
        self.log_det
    }
    /// The precision Σ⁻¹ as `[xx, xy, yy]`.
    pub fn precision(&self) -> [f64; 3] {
        let [a, b, c] = self.prec_chol;
        [a * a + b * b, b * c, c * c]
    }
    /// Squared Mahalanobis distance (x − μ)ᵀ Σ⁻¹ (x − μ).
    #[inline]
    pub fn mahalanobis2(&self, x: [f64; 2]) -> f64 {
        let [a, b, c] = self.prec_chol;
        let dx = x[0] - self.mean[0];
        let dy = x[1] - self.mean[1];
        let z1 = a * dx;
        let z2 = b * dx + c * dy;
        z1 * z1 + z2 * z2
    }
    /// ln N(x | μ, Σ).
    #[inline]
    pub fn log_pdf(&self, x: [f64; 2]) -> f64 {
        -LN_2PI - 0.5 * self.log_det - 0.5 * self.mahalanobis2(x)
    }
    /// tr(Σ⁻¹ C) for a covariance C = `[xx, xy, yy]`.
    pub fn trace_prec(&self, c: [f64; 3]) -> f64 {
        let p = self.precision();
        p[0] * c[0] + 2.0 * p[1] * c[1] + p[2] * c[2]
    }
    /// Eigen-decomposition: (λ_major, λ_minor, unit major axis).
    pub fn eigen(&self) -> (f64, f64, [f64; 2]) {
        sym_eigen(self.cov)
    }
}

/// Eigen-decomposition of a symmetric 2×2 matrix `[xx, xy, yy]`: (λ1 ≥ λ2, unit eigenvector
/// of λ1). Uses the numerically stable half-angle form.
pub fn sym_eigen(c: [f64; 3]) -> (f64, f64, [f64; 2]) {
    let [xx, xy, yy] = c;
    let h = 0.5 * (xx - yy);
    let r = h.hypot(xy);
    let m = 0.5 * (xx + yy);
    let (l1, l2) = (m + r, m - r);
    let v = if r == 0.0 {
        [1.0, 0.0]
    } else if h >= 0.0 {
        // v ∝ (h + r, xy)
        let (p, q) = (h + r, xy);
        let n = p.hypot(q);
        [p / n, q / n]
    } else {
        let (p, q) = (xy, r - h);
        let n = p.hypot(q);
        [p / n, q / n]
    };
    (l1, l2, v)
}

/// A Gaussian mixture Σ_j weights[j] · N(comps[j]).
#[derive(Clone, Debug, PartialEq)]
pub struct Mixture {
    /// Mixing weights, non-negative, summing to 1.
    pub weights: Vec<f64>,
    /// The components.
    pub comps: Vec<Gaussian2>,
}

impl Mixture {
    /// A mixture; the weights are renormalized to sum to 1.
    ///
    /// # Errors
    /// [`GmmError::Weights`] if the lengths differ, there is no component, or a weight is
    /// negative or not finite, or all are zero.
    pub fn new(weights: Vec<f64>, comps: Vec<Gaussian2>) -> Result<Self> {
        if weights.len() != comps.len() {
            return Err(GmmError::Weights(format!(
                "{} weights for {} components",
                weights.len(),
                comps.len()
            )));
        }
        if comps.is_empty() {
            return Err(GmmError::Weights(
                "a mixture needs at least one component".into(),
            ));
        }
        if let Some((j, w)) = weights
            .iter()
            .enumerate()
            .find(|(_, w)| !(w.is_finite() && **w >= 0.0))
        {
            return Err(GmmError::Weights(format!(
                "weight {j} is {w}; weights must be finite and ≥ 0"
            )));
        }
        let sum: f64 = weights.iter().sum();
        if !(sum > 0.0 && sum.is_finite()) {
            return Err(GmmError::Weights(format!("weights sum to {sum}")));
        }
        let weights = weights.into_iter().map(|w| w / sum).collect();
        Ok(Self { weights, comps })
    }
    /// A single component with weight 1.
    pub fn single(g: Gaussian2) -> Self {
        Self {
            weights: vec![1.0],
            comps: vec![g],
        }
    }
    /// Number of components.
    pub fn k(&self) -> usize {
        self.comps.len()
    }
    /// The component means (the shifts EM accumulates about).
    pub fn means(&self) -> Vec<[f64; 2]> {
        self.comps.iter().map(|g| g.mean).collect()
    }
    /// ln p(x) = ln Σ_j π_j N(x | μ_j, Σ_j), by log-sum-exp.
    pub fn log_pdf(&self, x: [f64; 2]) -> f64 {
        let mut mx = f64::NEG_INFINITY;
        let mut lp = [0.0f64; 64];
        let mut heap = Vec::new();
        let buf: &mut [f64] = if self.k() <= 64 {
            &mut lp[..self.k()]
        } else {
            heap.resize(self.k(), 0.0);
            &mut heap
        };
        for (b, (w, g)) in buf.iter_mut().zip(self.weights.iter().zip(&self.comps)) {
            *b = w.ln() + g.log_pdf(x);
            mx = mx.max(*b);
        }
        if mx == f64::NEG_INFINITY {
            return mx;
        }
        mx + buf.iter().map(|b| (b - mx).exp()).sum::<f64>().ln()
    }
    /// Posterior responsibilities p(j | x).
    pub fn responsibilities(&self, x: [f64; 2]) -> Vec<f64> {
        let l = self.log_pdf(x);
        self.weights
            .iter()
            .zip(&self.comps)
            .map(|(w, g)| (w.ln() + g.log_pdf(x) - l).exp())
            .collect()
    }
    /// Number of free parameters (6k − 1), for BIC.
    pub fn n_params(&self) -> usize {
        6 * self.k() - 1
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn log_pdf_matches_closed_form() {
        let g = Gaussian2::new([0.3, 0.2], [0.04, 0.01, 0.02]).unwrap();
        let x = [0.5, 0.1];
        let det: f64 = 0.04 * 0.02 - 0.01 * 0.01;
        let inv = [0.02 / det, -0.01 / det, 0.04 / det];
        let d = [0.2, -0.1];
        let q = inv[0] * d[0] * d[0] + 2.0 * inv[1] * d[0] * d[1] + inv[2] * d[1] * d[1];
        let want = -LN_2PI - 0.5 * det.ln() - 0.5 * q;
        assert!((g.log_pdf(x) - want).abs() < 1e-13);
        let p = g.precision();
        for i in 0..3 {
            assert!((p[i] - inv[i]).abs() < 1e-10 * inv[i].abs().max(1.0));
        }
    }

    #[test]
    fn rejects_non_pd() {
        assert!(Gaussian2::new([0.0, 0.0], [1.0, 1.0, 1.0]).is_err());
        assert!(Gaussian2::new([0.0, 0.0], [0.0, 0.0, 1.0]).is_err());
        assert!(Gaussian2::new([f64::NAN, 0.0], [1.0, 0.0, 1.0]).is_err());
        assert!(Gaussian2::new([0.0, 0.0], [1.0, 0.0, f64::INFINITY]).is_err());
    }

    #[test]
    fn eigen_reconstructs() {
        for c in [
            [2.0, 0.5, 1.0],
            [1.0, 0.0, 3.0],
            [1.0, -0.9, 1.0],
            [1.0, 0.0, 1.0],
        ] {
            let (l1, l2, v) = sym_eigen(c);
            assert!(l1 >= l2);
            let w = [-v[1], v[0]];
            let r = [
                l1 * v[0] * v[0] + l2 * w[0] * w[0],
                l1 * v[0] * v[1] + l2 * w[0] * w[1],
                l1 * v[1] * v[1] + l2 * w[1] * w[1],
            ];
            for i in 0..3 {
                assert!((r[i] - c[i]).abs() < 1e-14, "{c:?} -> {r:?}");
            }
        }
    }

    #[test]
    fn mixture_log_pdf_far_away_is_finite() {
        let g = Gaussian2::isotropic([0.0, 0.0], 1e-12).unwrap();
        let m = Mixture::new(
            vec![0.5, 0.5],
            vec![g, Gaussian2::isotropic([1.0, 1.0], 1e-12).unwrap()],
        )
        .unwrap();
        let l = m.log_pdf([0.5, 0.5]);
        assert!(l.is_finite() && l < -1e10);
    }
}
