//! GPU flow quantities (`glsl/features/flow.comp`) against their f64 twin
//! (`features::flow::VectorField::quantity`), with validation on and no leaks.
//! Guards: `features::flow::gpu`.
//!
//! Tolerance: the kernel differences f32 vectors, so each quantity agrees with the f64 twin to
//! a few f32 roundings of its own scale: |gpu − cpu| ≤ 2e-5 · scale, where the scale is the
//! largest |u| (magnitude), ‖J‖ (vorticity) or ‖J‖² (Q, λ2) over the grid, J the velocity
//! gradient (Frobenius norm). A quantity that vanishes on a field (λ2 of a single column) is
//! then held to the rounding of the tensor it is computed from, not to its own zero.

use crate::support;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use voxmix::features::flow::gpu::flow_quantity_gpu;
use voxmix::features::flow::{FlowQuantity, VectorField};

const TOL: f64 = 2e-5;

/// A smooth random field: a sum of a few seeded sinusoidal modes per component.
fn random_field(seed: u64, dims: [usize; 3], spacing: [f64; 3]) -> VectorField {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let modes: Vec<([f64; 3], [f64; 3], f64)> = (0..4)
        .map(|_| {
            let k = [
                rng.random_range(-0.6..0.6),
                rng.random_range(-0.6..0.6),
                rng.random_range(-0.6..0.6),
            ];
            let a = [
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            ];
            (k, a, rng.random_range(0.0..std::f64::consts::TAU))
        })
        .collect();
    VectorField::from_fn(dims, spacing, "random", |x| {
        let mut u = [0.0; 3];
        for (k, a, ph) in &modes {
            let arg = k[0] * x[0] + k[1] * x[1] + k[2] * x[2] + ph;
            u[0] += a[0] * arg.sin();
            u[1] += a[1] * (1.3 * arg).cos();
            u[2] += a[2] * (0.7 * arg).sin();
        }
        u
    })
}

/// The natural scale of a quantity on a field (see the module docs).
fn scale_of(field: &VectorField, q: FlowQuantity) -> f64 {
    let [nx, ny, nz] = field.dims;
    let mut umax = 0.0f64;
    let mut jmax = 0.0f64;
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let u = field.data[field.index(i, j, k)];
                umax = umax.max((u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).sqrt());
                let t = field.gradient_tensor(i, j, k);
                let f: f64 = t.iter().flatten().map(|x| x * x).sum();
                jmax = jmax.max(f.sqrt());
            }
        }
    }
    match q {
        FlowQuantity::Magnitude => umax,
        FlowQuantity::Vorticity => jmax,
        FlowQuantity::QCriterion | FlowQuantity::Lambda2 => jmax * jmax,
    }
}

fn compare(field: &VectorField, slab_bytes: Option<u64>) {
    let ctx = support::gpu();
    for q in FlowQuantity::ALL {
        let cpu = field.quantity(q);
        let (gpu, _) = flow_quantity_gpu(&ctx, field, q, slab_bytes).expect("flow kernel");
        assert_eq!(gpu.len(), cpu.len());
        let scale = scale_of(field, q);
        assert!(
            scale > 0.0,
            "{}: a test field must not be constant",
            q.name()
        );
        let mut worst = 0.0f64;
        for (i, (g, c)) in gpu.iter().zip(&cpu).enumerate() {
            assert!(g.is_finite(), "{} at {i}: {g}", q.name());
            worst = worst.max((*g as f64 - c).abs());
        }
        assert!(
            worst <= TOL * scale,
            "{} on {:?}: max |gpu − cpu| = {worst:e}, scale {scale:e}",
            q.name(),
            field.dims
        );
    }
    support::assert_clean(&ctx);
}

#[test]
fn random_fields_match_the_f64_twin_across_slabs() {
    let dims = [13, 11, 9];
    let field = random_field(7, dims, [0.7, 1.3, 0.9]);
    // One slab, then slabs of three layers (so every slab edge needs its halo layers).
    compare(&field, None);
    compare(&field, Some(12 * 5 * (dims[0] * dims[1]) as u64));
}

#[test]
fn single_layer_and_single_column_grids() {
    compare(&random_field(8, [17, 9, 1], [1.0, 0.5, 2.0]), None);
    compare(&random_field(9, [1, 1, 12], [1.0, 1.0, 0.25]), None);
}

/// Solid-body rotation has a repeated eigenvalue of S² + Ω²: the kernel's λ2 stays at f32
/// precision there (−ω² within 5e-6 relative, a few f32 roundings), in a frame tilted off the grid axes.
#[test]
fn lambda2_is_accurate_at_a_repeated_eigenvalue() {
    let w = 1.5;
    let axis = {
        let a = [0.3f64, -0.5, 0.81];
        let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
        [a[0] / n, a[1] / n, a[2] / n]
    };
    let field = VectorField::from_fn([8, 7, 6], [1.0, 1.0, 1.0], "tilted rotation", |x| {
        let r = [x[0] - 3.5, x[1] - 3.0, x[2] - 2.5];
        [
            w * (axis[1] * r[2] - axis[2] * r[1]),
            w * (axis[2] * r[0] - axis[0] * r[2]),
            w * (axis[0] * r[1] - axis[1] * r[0]),
        ]
    });
    let ctx = support::gpu();
    let (l2, _) = flow_quantity_gpu(&ctx, &field, FlowQuantity::Lambda2, None).expect("flow");
    let (qc, _) = flow_quantity_gpu(&ctx, &field, FlowQuantity::QCriterion, None).expect("flow");
    let (vort, _) = flow_quantity_gpu(&ctx, &field, FlowQuantity::Vorticity, None).expect("flow");
    for i in 0..l2.len() {
        assert!(
            ((l2[i] as f64) + w * w).abs() <= 5e-6 * w * w,
            "λ2[{i}] = {}",
            l2[i]
        );
        assert!(
            ((qc[i] as f64) - w * w).abs() <= 5e-6 * w * w,
            "Q[{i}] = {}",
            qc[i]
        );
        assert!(
            ((vort[i] as f64) - 2.0 * w).abs() <= 5e-6 * w,
            "|ω|[{i}] = {}",
            vort[i]
        );
    }
    support::assert_clean(&ctx);
}
