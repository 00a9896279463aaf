//! Derived quantities of a 3-vector field on a regular grid (docs/features.md#flow-quantities):
//! speed |u|, vorticity magnitude |∇×u|, the Q-criterion and λ2, in f64.
//!
//! How it works: the velocity-gradient tensor J (J[a][b] = ∂u_a/∂x_b) at each grid point comes
//! from the same finite differences as the scalar gradient of [`super`] — second-order central
//! differences inside, first-order one-sided differences on the faces, 0 along an axis with a
//! single sample — but in world units (the grid spacing as given), so that the quantities carry
//! their physical units (1/s for vorticity, 1/s² for Q and λ2 when u is in m/s and x in m).
//! With S = (J + Jᵀ)/2 and Ω = (J − Jᵀ)/2:
//! - vorticity ω = (J[2][1] − J[1][2], J[0][2] − J[2][0], J[1][0] − J[0][1]), and |ω|;
//! - Q = ½(‖Ω‖² − ‖S‖²) (Frobenius norms), positive where rotation dominates strain;
//! - λ2 = the middle eigenvalue of S² + Ω² (Jeong & Hussain), negative inside a vortex core.
//!
//! The eigenvalues of the symmetric 3 × 3 matrix use the closed trigonometric form; its
//! argument is clamped to [−1, 1] so that rounding never produces a NaN, and a diagonal matrix
//! (no off-diagonal mass) is read off directly. Next to a repeated eigenvalue the form loses
//! half the digits (error ~√ε·‖M‖, about 1e-8 relative in f64), which is still below the f32
//! rounding of the GPU kernel; the kernel itself uses Jacobi rotations, whose error stays ~ε·‖M‖.
//!
//! Linear fields are differentiated exactly (the differences of a linear function are exact at
//! every point, faces included), which the tests use for solid-body rotation, shear and strain;
//! smooth nonlinear fields converge at second order inside.
//!
//! [`gpu::flow_quantity_gpu`] computes the same quantities on the GPU; this module is its f64 twin.

pub mod gpu;

use super::FeatureError;
use crate::volume::{VectorData, Volume, VoxelData};

/// A quantity derived from a 3-vector field.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FlowQuantity {
    /// |u|.
    Magnitude,
    /// |∇ × u|.
    Vorticity,
    /// Q = ½(‖Ω‖² − ‖S‖²).
    QCriterion,
    /// The middle eigenvalue of S² + Ω².
    Lambda2,
}

impl FlowQuantity {
    /// Every quantity, in the order the command line lists them.
    pub const ALL: [FlowQuantity; 4] = [
        FlowQuantity::Magnitude,
        FlowQuantity::Vorticity,
        FlowQuantity::QCriterion,
        FlowQuantity::Lambda2,
    ];

    /// The name used on the command line and in model files.
    pub fn name(self) -> &'static str {
        match self {
            FlowQuantity::Magnitude => "magnitude",
            FlowQuantity::Vorticity => "vorticity",
            FlowQuantity::QCriterion => "q-criterion",
            FlowQuantity::Lambda2 => "lambda2",
        }
    }

    /// Parses [`FlowQuantity::name`].
    pub fn from_name(s: &str) -> Option<FlowQuantity> {
        FlowQuantity::ALL.into_iter().find(|q| q.name() == s)
    }

    /// The quantity's unit, given the units of u and of length.
    pub fn unit(self, velocity: &str, length: &str) -> String {
        match self {
            FlowQuantity::Magnitude => velocity.to_string(),
            FlowQuantity::Vorticity => format!("{velocity}/{length}"),
            FlowQuantity::QCriterion | FlowQuantity::Lambda2 => {
                format!("({velocity}/{length})²")
            }
        }
    }

    /// The quantity at one point, from the velocity u and its gradient tensor J.
    pub fn eval(self, u: [f64; 3], j: &Mat3) -> f64 {
        match self {
            FlowQuantity::Magnitude => norm3(u),
            FlowQuantity::Vorticity => norm3(vorticity(j)),
            FlowQuantity::QCriterion => q_criterion(j),
            FlowQuantity::Lambda2 => lambda2(j),
        }
    }
}

/// A 3 × 3 matrix, row-major: `m[a][b]`.
pub type Mat3 = [[f64; 3]; 3];

/// A 3-vector field on a regular grid, x fastest.
#[derive(Clone, Debug)]
pub struct VectorField {
    /// Number of grid points along x, y, z.
    pub dims: [usize; 3],
    /// Grid spacing along x, y, z in world units (all > 0).
    pub spacing: [f64; 3],
    /// The vectors, x fastest.
    pub data: Vec<[f64; 3]>,
    /// Where the field came from, for messages.
    pub source: String,
}

impl VectorField {
    /// Builds a field by sampling `f` at the world positions (i·sx, j·sy, k·sz).
    pub fn from_fn(
        dims: [usize; 3],
        spacing: [f64; 3],
        source: &str,
        f: impl Fn([f64; 3]) -> [f64; 3],
    ) -> VectorField {
        let mut data = Vec::with_capacity(dims[0] * dims[1] * dims[2]);
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    data.push(f([
                        i as f64 * spacing[0],
                        j as f64 * spacing[1],
                        k as f64 * spacing[2],
                    ]));
                }
            }
        }
        VectorField {
            dims,
            spacing,
            data,
            source: source.to_string(),
        }
    }

    /// Linear index of grid point (i, j, k).
    #[inline]
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.dims[0] * (j + self.dims[1] * k)
    }

    /// The velocity-gradient tensor at grid point (i, j, k): `J[a][b] = ∂u_a/∂x_b`.
    pub fn gradient_tensor(&self, i: usize, j: usize, k: usize) -> Mat3 {
        let p = [i, j, k];
        let mut jac = [[0.0; 3]; 3];
        for b in 0..3 {
            let n = self.dims[b];
            if n < 2 {
                continue;
            }
            let h = self.spacing[b];
            let at = |q: usize| {
                let mut c = p;
                c[b] = q;
                self.data[self.index(c[0], c[1], c[2])]
            };
            let (lo, hi, den) = if p[b] == 0 {
                (at(0), at(1), h)
            } else if p[b] == n - 1 {
                (at(n - 2), at(n - 1), h)
            } else {
                (at(p[b] - 1), at(p[b] + 1), 2.0 * h)
            };
            for a in 0..3 {
                jac[a][b] = (hi[a] - lo[a]) / den;
            }
        }
        jac
    }

    /// The quantity at every grid point, x fastest.
    pub fn quantity(&self, q: FlowQuantity) -> Vec<f64> {
        let mut out = Vec::with_capacity(self.data.len());
        for k in 0..self.dims[2] {
            for j in 0..self.dims[1] {
                for i in 0..self.dims[0] {
                    let u = self.data[self.index(i, j, k)];
                    let jac = if q == FlowQuantity::Magnitude {
                        [[0.0; 3]; 3]
                    } else {
                        self.gradient_tensor(i, j, k)
                    };
                    out.push(q.eval(u, &jac));
                }
            }
        }
        out
    }
}

impl VectorField {
    /// The field read by [`crate::volume::open_vectors`].
    ///
    /// # Errors
    /// [`FeatureError::TooLarge`] when the component count is not 3 per grid point.
    pub fn from_data(d: VectorData) -> Result<VectorField, FeatureError> {
        let n = d.dims[0] * d.dims[1] * d.dims[2];
        if d.values.len() != 3 * n {
            return Err(FeatureError::TooLarge(format!(
                "{}: VECTORS `{}` holds {} numbers, not 3 per grid point of {}×{}×{}",
                d.source,
                d.field,
                d.values.len(),
                d.dims[0],
                d.dims[1],
                d.dims[2]
            )));
        }
        Ok(VectorField {
            dims: d.dims,
            spacing: d.spacing,
            data: d
                .values
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect(),
            source: format!("`{}` in {}", d.field, d.source),
        })
    }

    /// The scalar volume of quantity `q` (f64 voxels, the field's grid and spacing): the x axis
    /// of a feature space such as Q × |∇Q|, which the value × gradient pipeline then takes as
    /// its value. A grid point whose quantity is not finite (a NaN velocity nearby) is a
    /// missing voxel.
    pub fn quantity_volume(&self, q: FlowQuantity) -> Volume {
        Volume {
            dims: self.dims,
            spacing: self.spacing,
            data: VoxelData::F64(self.quantity(q)),
            source: format!("{} of {}", q.name(), self.source),
        }
    }
}

fn norm3(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// The vorticity vector ∇ × u from the gradient tensor.
pub fn vorticity(j: &Mat3) -> [f64; 3] {
    [j[2][1] - j[1][2], j[0][2] - j[2][0], j[1][0] - j[0][1]]
}

/// Q = ½(‖Ω‖² − ‖S‖²) from the gradient tensor.
///
/// Expanded, ‖Ω‖² − ‖S‖² = −Σ_ab J[a][b]·J[b][a], which needs no intermediate tensors and
/// loses nothing to cancellation between the two norms.
pub fn q_criterion(j: &Mat3) -> f64 {
    let mut s = 0.0;
    for a in 0..3 {
        for b in 0..3 {
            s += j[a][b] * j[b][a];
        }
    }
    -0.5 * s
}

/// λ2: the middle eigenvalue of S² + Ω² from the gradient tensor.
pub fn lambda2(j: &Mat3) -> f64 {
    let mut s = [[0.0; 3]; 3];
    let mut w = [[0.0; 3]; 3];
    for a in 0..3 {
        for b in 0..3 {
            s[a][b] = 0.5 * (j[a][b] + j[b][a]);
            w[a][b] = 0.5 * (j[a][b] - j[b][a]);
        }
    }
    let mut m = [[0.0; 3]; 3];
    for a in 0..3 {
        for b in 0..3 {
            let mut acc = 0.0;
            for c in 0..3 {
                acc += s[a][c] * s[c][b] + w[a][c] * w[c][b];
            }
            m[a][b] = acc;
        }
    }
    // S² + Ω² is symmetric up to rounding; symmetrize so the closed form applies.
    for a in 0..3 {
        for b in (a + 1)..3 {
            let v = 0.5 * (m[a][b] + m[b][a]);
            m[a][b] = v;
            m[b][a] = v;
        }
    }
    symmetric_eigenvalues(&m)[1]
}

/// The eigenvalues of a symmetric 3 × 3 matrix in ascending order (closed trigonometric form).
pub fn symmetric_eigenvalues(m: &Mat3) -> [f64; 3] {
    let p1 = m[0][1] * m[0][1] + m[0][2] * m[0][2] + m[1][2] * m[1][2];
    let mut e = if p1 == 0.0 {
        [m[0][0], m[1][1], m[2][2]]
    } else {
        let q = (m[0][0] + m[1][1] + m[2][2]) / 3.0;
        let d = [m[0][0] - q, m[1][1] - q, m[2][2] - q];
        let p2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + 2.0 * p1;
        let p = (p2 / 6.0).sqrt();
        if p == 0.0 {
            [q, q, q]
        } else {
            let b = |a: usize, c: usize| {
                if a == c {
                    d[a] / p
                } else {
                    m[a][c] / p
                }
            };
            let det = b(0, 0) * (b(1, 1) * b(2, 2) - b(1, 2) * b(2, 1))
                - b(0, 1) * (b(1, 0) * b(2, 2) - b(1, 2) * b(2, 0))
                + b(0, 2) * (b(1, 0) * b(2, 1) - b(1, 1) * b(2, 0));
            let r = (0.5 * det).clamp(-1.0, 1.0);
            let phi = r.acos() / 3.0;
            let hi = q + 2.0 * p * phi.cos();
            let lo = q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos();
            [lo, 3.0 * q - hi - lo, hi]
        }
    };
    e.sort_by(f64::total_cmp);
    e
}

#[cfg(test)]
mod tests {
    use super::*;

    fn max_abs_err(field: &VectorField, q: FlowQuantity, truth: impl Fn([f64; 3]) -> f64) -> f64 {
        let vals = field.quantity(q);
        let mut worst: f64 = 0.0;
        for k in 0..field.dims[2] {
            for j in 0..field.dims[1] {
                for i in 0..field.dims[0] {
                    let x = [
                        i as f64 * field.spacing[0],
                        j as f64 * field.spacing[1],
                        k as f64 * field.spacing[2],
                    ];
                    let v = vals[field.index(i, j, k)];
                    assert!(v.is_finite(), "{} at {i},{j},{k} is {v}", q.name());
                    worst = worst.max((v - truth(x)).abs());
                }
            }
        }
        worst
    }

    /// Solid-body rotation about z at rate ω, on an anisotropic grid: vorticity 2ω, Q = ω², λ2 = −ω²,
    /// exactly (a linear field), faces included.
    #[test]
    fn solid_body_rotation_is_exact() {
        let w = 1.7;
        let f = VectorField::from_fn([9, 7, 5], [0.5, 1.25, 2.0], "rotation", |x| {
            [-w * (x[1] - 3.0), w * (x[0] - 2.0), 0.0]
        });
        let tol = 1e-12;
        assert!(max_abs_err(&f, FlowQuantity::Vorticity, |_| 2.0 * w) < tol);
        assert!(max_abs_err(&f, FlowQuantity::QCriterion, |_| w * w) < tol);
        assert!(max_abs_err(&f, FlowQuantity::Lambda2, |_| -w * w) < tol);
        assert!(
            max_abs_err(&f, FlowQuantity::Magnitude, |x| {
                w * ((x[0] - 2.0).powi(2) + (x[1] - 3.0).powi(2)).sqrt()
            }) < tol
        );
    }

    /// Pure strain u = (a x, −a y, 0): no vorticity, Q = −a² < 0, λ2 = a² > 0 (no vortex).
    #[test]
    fn pure_strain_has_negative_q() {
        let a = 0.8;
        let f = VectorField::from_fn([6, 6, 4], [1.0, 0.5, 1.0], "strain", |x| {
            [a * x[0], -a * x[1], 0.0]
        });
        let tol = 1e-12;
        assert!(max_abs_err(&f, FlowQuantity::Vorticity, |_| 0.0) < tol);
        assert!(max_abs_err(&f, FlowQuantity::QCriterion, |_| -a * a) < tol);
        assert!(max_abs_err(&f, FlowQuantity::Lambda2, |_| a * a) < tol);
    }

    /// Simple shear u = (γ y, 0, 0): vorticity γ, and rotation and strain balance: Q = 0, λ2 = 0.
    #[test]
    fn simple_shear_balances() {
        let g = 2.5;
        let f = VectorField::from_fn([5, 8, 3], [0.3, 0.7, 1.1], "shear", |x| {
            [g * x[1], 0.0, 0.0]
        });
        let tol = 1e-12;
        assert!(max_abs_err(&f, FlowQuantity::Vorticity, |_| g) < tol);
        assert!(max_abs_err(&f, FlowQuantity::QCriterion, |_| 0.0) < tol);
        assert!(max_abs_err(&f, FlowQuantity::Lambda2, |_| 0.0) < tol);
    }

    /// A Lamb–Oseen vortex (circulation Γ, core radius r_c) about the grid's centre line:
    /// vorticity ω_z = Γ/(π r_c²)·exp(−r²/r_c²). Central differences converge at second order:
    /// inside (away from the faces) the error is below C·h² and halving h divides it by about 4.
    #[test]
    fn lamb_oseen_vortex_converges_at_second_order() {
        let (gamma, rc) = (3.0, 1.0);
        let err_at = |h: f64| {
            let n = (8.0 / h).round() as usize + 1;
            let c = 4.0;
            let f = VectorField::from_fn([n, n, 3], [h, h, h], "lamb-oseen", |x| {
                let (dx, dy) = (x[0] - c, x[1] - c);
                let r2 = dx * dx + dy * dy;
                // u_θ / r, with its removable singularity at r = 0 taken by its series.
                let s = if r2 < 1e-8 {
                    gamma / (2.0 * std::f64::consts::PI * rc * rc) * (1.0 - r2 / (2.0 * rc * rc))
                } else {
                    -gamma / (2.0 * std::f64::consts::PI * r2) * (-r2 / (rc * rc)).exp_m1()
                };
                [-s * dy, s * dx, 0.0]
            });
            let vals = f.quantity(FlowQuantity::Vorticity);
            let mut worst: f64 = 0.0;
            for j in 1..n - 1 {
                for i in 1..n - 1 {
                    let (dx, dy) = (i as f64 * h - c, j as f64 * h - c);
                    let truth = gamma / (std::f64::consts::PI * rc * rc)
                        * (-(dx * dx + dy * dy) / (rc * rc)).exp();
                    worst = worst.max((vals[f.index(i, j, 1)] - truth).abs());
                }
            }
            worst
        };
        let (e1, e2) = (err_at(0.2), err_at(0.1));
        let peak = gamma / (std::f64::consts::PI * rc * rc);
        assert!(e1 < 0.05 * peak, "h = 0.2: error {e1} vs peak {peak}");
        let ratio = e1 / e2;
        assert!(
            (3.5..4.5).contains(&ratio),
            "error ratio {ratio} (e1 {e1}, e2 {e2})"
        );
    }

    /// The eigenvalue closed form against known spectra, including repeated and diagonal cases.
    #[test]
    fn symmetric_eigenvalues_known_spectra() {
        let diag = [[3.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 2.0]];
        assert_eq!(symmetric_eigenvalues(&diag), [-1.0, 2.0, 3.0]);
        let iso = [[2.0, 1e-300, 0.0], [1e-300, 2.0, 0.0], [0.0, 0.0, 2.0]];
        let e = symmetric_eigenvalues(&iso);
        assert!(e.iter().all(|v| (v - 2.0).abs() < 1e-12), "{e:?}");
        // [[2,1,0],[1,2,0],[0,0,5]]: eigenvalues 1, 3, 5.
        let m = [[2.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, 5.0]];
        let e = symmetric_eigenvalues(&m);
        for (got, want) in e.iter().zip([1.0, 3.0, 5.0]) {
            assert!((got - want).abs() < 1e-12, "{e:?}");
        }
        // A rotated diagonal matrix keeps its spectrum.
        let (c, s) = (0.6f64, 0.8f64);
        let r = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
        let d = [-4.0, 0.5, 7.0];
        let mut rot = [[0.0; 3]; 3];
        for a in 0..3 {
            for b in 0..3 {
                rot[a][b] = (0..3).map(|k| r[a][k] * d[k] * r[b][k]).sum();
            }
        }
        let e = symmetric_eigenvalues(&rot);
        for (got, want) in e.iter().zip(d) {
            assert!((got - want).abs() < 1e-12, "{e:?}");
        }
    }

    /// A repeated eigenvalue in a rotated frame, the trigonometric form's worst case.
    #[test]
    fn repeated_eigenvalue_in_a_rotated_frame() {
        let (c, s) = (0.28f64, 0.96f64);
        let r = [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]];
        let d = [-2.0, -2.0, 0.0];
        let mut m = [[0.0; 3]; 3];
        for a in 0..3 {
            for b in 0..3 {
                m[a][b] = (0..3).map(|k| r[a][k] * d[k] * r[b][k]).sum();
            }
        }
        let e = symmetric_eigenvalues(&m);
        for (got, want) in e.iter().zip([-2.0, -2.0, 0.0]) {
            assert!((got - want).abs() < 1e-7, "{e:?}");
        }
    }

    #[test]
    fn names_round_trip() {
        for q in FlowQuantity::ALL {
            assert_eq!(FlowQuantity::from_name(q.name()), Some(q));
        }
        assert_eq!(FlowQuantity::from_name("vorticity-z"), None);
        assert_eq!(FlowQuantity::QCriterion.unit("m/s", "m"), "(m/s/m)²");
    }
}
