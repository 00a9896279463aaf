//! The CPU reference ray caster against closed forms, against its continuum reference, and
//! for the conventions of docs/image-model.md and docs/camera.md. Prints the measured convergence table.
#![allow(clippy::unwrap_used)] // tests may unwrap

use voxmix::render::camera::{intersect_box, Camera, Projection};
use voxmix::render::cpu::{
    reference_ray, render, render_ray, render_reference, CpuParams, FeatureVolume, Integration,
    ReferenceParams,
};
use voxmix::tf::Etf;

fn etf(mean: [f64; 2], cov: [f64; 3], color: [f64; 3], opacity: f64) -> Etf {
    Etf::new(mean, cov, color, opacity, true).expect("valid test ETF")
}

fn ortho_along_z(extent: [f64; 3], w: u32, h: u32) -> Camera {
    let c = [extent[0] / 2.0, extent[1] / 2.0, extent[2] / 2.0];
    Camera {
        projection: Projection::Orthographic,
        position: [c[0], c[1], -10.0],
        focal_point: c,
        view_up: [0.0, 1.0, 0.0],
        view_angle_deg: 30.0,
        parallel_scale: Some(extent[1] * 0.6),
        width: w,
        height: h,
    }
    .validated("test")
    .unwrap()
}

#[test]
fn constant_field_is_exact_beer_lambert() {
    // Constant features: τ and the colour mix are constant along every ray, so both
    // integrators are exact: rgb = c̄·(1 − e^{−τL}) + e^{−τL}·bg.
    let dims = [7, 5, 4];
    let spacing = [1.0, 1.5, 0.7];
    let feats = vec![[0.4f32, 0.2f32]; 7 * 5 * 4];
    let vol = FeatureVolume::new(dims, spacing, &feats).unwrap();
    let etfs = [
        etf([0.45, 0.25], [0.01, 0.002, 0.02], [1.0, 0.2, 0.1], 0.6),
        etf([0.3, 0.1], [0.02, -0.004, 0.01], [0.1, 0.3, 1.0], 0.9),
    ];
    let x = [f64::from(0.4f32), f64::from(0.2f32)];
    let taus: Vec<f64> = etfs.iter().map(|e| e.extinction(x)).collect();
    let tau: f64 = taus.iter().sum();
    let mix: Vec<f64> = (0..3)
        .map(|c| {
            etfs.iter()
                .zip(&taus)
                .map(|(e, t)| t * e.color[c])
                .sum::<f64>()
                / tau
        })
        .collect();
    let bg = [0.2, 0.4, 0.6, 1.0];
    let cam = Camera::default_for_box(vol.extent(), 16, 12);
    let mut hits = 0;
    for integration in [Integration::Analytic, Integration::Numeric] {
        let p = CpuParams {
            step: 0.37,
            integration,
            termination: 0.0,
            background: bg,
        };
        for v in 0..12 {
            for u in 0..16 {
                let ray = cam.ray(u, v);
                let len = intersect_box(ray.origin, ray.direction, [0.0; 3], vol.extent())
                    .map_or(0.0, |(a, b)| (b - a) / vol.unit());
                hits += usize::from(len > 0.0);
                let t = (-tau * len).exp();
                let got = render_ray(&vol, &etfs, &ray, &p);
                for c in 0..3 {
                    let want = mix[c] * (1.0 - t) + t * bg[c];
                    assert!(
                        (got[c] - want).abs() < 1e-13,
                        "{integration:?} ({u},{v}) ch{c}: {} vs {want}",
                        got[c]
                    );
                }
                assert!((got[3] - 1.0).abs() < 1e-15);
            }
        }
        let rp = ReferenceParams {
            max_substep: 1.0 / 16.0,
            background: bg,
        };
        let ray = cam.ray(8, 6);
        let (a, b) = intersect_box(ray.origin, ray.direction, [0.0; 3], vol.extent()).unwrap();
        let t = (-tau * (b - a) / vol.unit()).exp();
        let r = reference_ray(&vol, &etfs, &ray, &rp);
        assert!(
            (r[0] - (mix[0] * (1.0 - t) + t * bg[0])).abs() < 1e-8,
            "reference {} vs {}",
            r[0],
            mix[0] * (1.0 - t) + t * bg[0]
        );
    }
    assert!(
        hits > 100,
        "the default camera should see the box in most pixels ({hits})"
    );
    // The image path (f32 output) agrees with the per-ray path.
    let img = render(
        &vol,
        &etfs,
        &cam,
        &CpuParams {
            termination: 0.0,
            background: bg,
            ..CpuParams::default()
        },
    )
    .unwrap();
    let direct = render_ray(
        &vol,
        &etfs,
        &cam.ray(3, 4),
        &CpuParams {
            termination: 0.0,
            background: bg,
            ..CpuParams::default()
        },
    );
    for (got, want) in img.get(3, 4).iter().zip(direct) {
        assert!((f64::from(*got) - want).abs() < 1e-6);
    }
}

/// A smooth 12³ feature field with structure on the scale of a few voxels.
fn smooth_volume() -> (Vec<[f32; 2]>, [usize; 3]) {
    let n = 12;
    let mut f = Vec::with_capacity(n * n * n);
    for k in 0..n {
        for j in 0..n {
            for i in 0..n {
                let (x, y, z) = (i as f64, j as f64, k as f64);
                let v = 0.5 + 0.35 * (0.4 * x + 0.3 * y).sin() * (0.25 * z).cos();
                let g = 0.3 + 0.2 * (0.3 * x - 0.2 * z).cos();
                f.push([v as f32, g as f32]);
            }
        }
    }
    (f, [n, n, n])
}

fn smooth_etfs() -> Vec<Etf> {
    vec![
        etf([0.75, 0.35], [0.006, 0.001, 0.004], [1.0, 0.5, 0.1], 0.8),
        etf([0.3, 0.25], [0.008, -0.002, 0.006], [0.1, 0.4, 1.0], 0.5),
        etf([0.55, 0.45], [0.003, 0.0, 0.003], [0.2, 1.0, 0.3], 1.2),
    ]
}

fn max_err(a: &[[f64; 4]], b: &[[f64; 4]]) -> f64 {
    a.iter()
        .zip(b)
        .flat_map(|(p, q)| (0..3).map(move |c| (p[c] - q[c]).abs()))
        .fold(0.0, f64::max)
}

#[test]
fn convergence_orders_and_analytic_beats_numeric() {
    let (feats, dims) = smooth_volume();
    let vol = FeatureVolume::new(dims, [1.0, 1.0, 1.0], &feats).unwrap();
    let etfs = smooth_etfs();
    let mut cam = Camera::default_for_box(vol.extent(), 10, 10);
    cam.view_up = [0.1, 1.0, 0.05]; // oblique rays cross cells at irregular places
    let cam = cam.validated("test").unwrap();
    let rays: Vec<_> = (0..10)
        .flat_map(|v| (0..10).map(move |u| (u, v)))
        .map(|(u, v)| cam.ray(u, v))
        .collect();
    let rp = ReferenceParams {
        max_substep: 1.0 / 32.0,
        ..ReferenceParams::default()
    };
    let reference: Vec<[f64; 4]> = rays
        .iter()
        .map(|r| reference_ray(&vol, &etfs, r, &rp))
        .collect();
    let rp2 = ReferenceParams {
        max_substep: 1.0 / 64.0,
        ..rp
    };
    let reference2: Vec<[f64; 4]> = rays
        .iter()
        .map(|r| reference_ray(&vol, &etfs, r, &rp2))
        .collect();
    let ref_err = max_err(&reference, &reference2);
    let brightest = reference
        .iter()
        .map(|p| p[0].max(p[1]).max(p[2]))
        .fold(0.0, f64::max);
    assert!(brightest > 0.1, "test field too faint ({brightest})");
    let steps = [1.0, 0.5, 0.25, 0.125];
    let mut errs = [[0.0f64; 4]; 2];
    for (m, integration) in [Integration::Analytic, Integration::Numeric]
        .into_iter()
        .enumerate()
    {
        for (i, &step) in steps.iter().enumerate() {
            let p = CpuParams {
                step,
                integration,
                termination: 0.0,
                ..CpuParams::default()
            };
            let img: Vec<[f64; 4]> = rays
                .iter()
                .map(|r| render_ray(&vol, &etfs, r, &p))
                .collect();
            errs[m][i] = max_err(&img, &reference);
        }
    }
    let order = |e: &[f64; 4], i: usize| (e[i] / e[i + 1]).log2();
    println!("reference self-difference (1/32 vs 1/64): {ref_err:.2e}; brightest {brightest:.3}");
    println!("{:>8} {:>12} {:>12}", "step", "analytic", "numeric");
    for (i, s) in steps.iter().enumerate() {
        println!("{s:>8} {:>12.3e} {:>12.3e}", errs[0][i], errs[1][i]);
    }
    let oa: Vec<f64> = (0..3).map(|i| order(&errs[0], i)).collect();
    let on: Vec<f64> = (0..3).map(|i| order(&errs[1], i)).collect();
    println!("observed orders analytic {oa:.2?}, numeric {on:.2?}");
    assert!(
        ref_err < 0.01 * errs[0][3],
        "reference not converged enough: {ref_err:e}"
    );
    assert!(
        oa[1] > 1.7 && oa[2] > 1.7,
        "analytic should be second order: {oa:?}"
    );
    assert!(
        on[1] > 0.8 && on[1] < 1.3 && on[2] > 0.8 && on[2] < 1.3,
        "numeric should be first order: {on:?}"
    );
    // Analytic at step d beats numeric at d/4 (d = 0.5 and 1).
    assert!(
        errs[0][1] < errs[1][3],
        "analytic 0.5: {} vs numeric 0.125: {}",
        errs[0][1],
        errs[1][3]
    );
    assert!(
        errs[0][0] < errs[1][2],
        "analytic 1: {} vs numeric 0.25: {}",
        errs[0][0],
        errs[1][2]
    );
}

#[test]
fn early_termination_costs_at_most_a_thousandth() {
    // A dense dim front slab, a bright back: cutting rays at T < 1e-3 drops < 1e-3.
    let n = 10;
    let mut feats = Vec::new();
    for k in 0..n {
        for _ in 0..n * n {
            feats.push(if k < 5 { [0.2f32, 0.1f32] } else { [0.8, 0.1] });
        }
    }
    let vol = FeatureVolume::new([n, n, n], [1.0; 3], &feats).unwrap();
    let etfs = [
        etf([0.2, 0.1], [0.01, 0.0, 0.01], [0.1, 0.1, 0.1], 1.6),
        etf([0.8, 0.1], [0.01, 0.0, 0.01], [1.0, 1.0, 1.0], 2.0),
    ];
    let cam = ortho_along_z(vol.extent(), 8, 8);
    let full = render(
        &vol,
        &etfs,
        &cam,
        &CpuParams {
            termination: 0.0,
            ..CpuParams::default()
        },
    )
    .unwrap();
    let cut = render(&vol, &etfs, &cam, &CpuParams::default()).unwrap();
    let mut max_d = 0.0f32;
    let mut differs = false;
    for (a, b) in full.rgba.iter().zip(&cut.rgba) {
        for c in 0..3 {
            max_d = max_d.max((a[c] - b[c]).abs());
            differs |= a[c] != b[c];
        }
    }
    println!("early termination max difference {max_d:.2e}");
    assert!(
        differs,
        "termination never triggered; make the front slab denser"
    );
    assert!(max_d <= 1e-3, "{max_d}");
}

#[test]
fn image_orientation_follows_spec_conventions() {
    // A bright block at small x and large y. Looking along +z with view_up +y: up is +y, so
    // it appears at the top; right = +z × +y = −x, so small x appears on the RIGHT.
    let n = 8;
    let mut feats = vec![[0.0f32, 0.0f32]; n * n * n];
    for k in 0..n {
        for j in 5..n {
            for i in 0..3 {
                feats[i + n * (j + n * k)] = [0.8, 0.5];
            }
        }
    }
    let vol = FeatureVolume::new([n, n, n], [1.0; 3], &feats).unwrap();
    let etfs = [etf([0.8, 0.5], [0.002, 0.0, 0.002], [1.0, 1.0, 1.0], 5.0)];
    let cam = ortho_along_z(vol.extent(), 20, 20);
    let img = render(&vol, &etfs, &cam, &CpuParams::default()).unwrap();
    let quad = |us: std::ops::Range<u32>, vs: std::ops::Range<u32>| {
        let mut s = 0.0;
        for v in vs.clone() {
            for u in us.clone() {
                s += img.get(u, v)[0];
            }
        }
        s / (us.len() * vs.len()) as f32
    };
    let (tl, tr, bl, br) = (
        quad(0..10, 0..10),
        quad(10..20, 0..10),
        quad(0..10, 10..20),
        quad(10..20, 10..20),
    );
    println!("quadrant means tl {tl:.3} tr {tr:.3} bl {bl:.3} br {br:.3}");
    assert!(
        tr > 0.15 && tr > 10.0 * tl.max(bl).max(br),
        "expected the block top-right"
    );
    // Perspective from the default camera agrees.
    let cam = Camera::default_for_box(vol.extent(), 20, 20);
    let img = render(&vol, &etfs, &cam, &CpuParams::default()).unwrap();
    assert!(img.get(14, 5)[0] > 0.5 && img.get(5, 14)[0] < 0.01);
}

#[test]
fn trilinear_sampling_and_clamping() {
    let dims = [3, 2, 2];
    let feats: Vec<[f32; 2]> = (0..12).map(|i| [i as f32, (i * i) as f32]).collect();
    let vol = FeatureVolume::new(dims, [2.0, 1.0, 0.5], &feats).unwrap();
    // Voxel centres reproduce voxel values.
    for k in 0..2 {
        for j in 0..2 {
            for i in 0..3 {
                let p = [
                    (i as f64 + 0.5) * 2.0,
                    j as f64 + 0.5,
                    (k as f64 + 0.5) * 0.5,
                ];
                let f = vol.sample(p);
                let idx = i + 3 * (j + 2 * k);
                assert_eq!(f, [idx as f64, (idx * idx) as f64]);
            }
        }
    }
    // Midway between voxel 0 and 1 along x.
    assert_eq!(vol.sample([2.0, 0.5, 0.25])[0], 0.5);
    // Outside the centre box: clamped to the edge (corner voxel 0, and beyond the box).
    assert_eq!(vol.sample([0.0, 0.0, 0.0]), [0.0, 0.0]);
    assert_eq!(vol.sample([-5.0, -5.0, -5.0]), [0.0, 0.0]);
    assert_eq!(vol.sample([100.0, 100.0, 100.0]), [11.0, 121.0]);
    // A singleton axis is constant along it.
    let one = [[0.3f32, 0.6f32]];
    let v1 = FeatureVolume::new([1, 1, 1], [1.0; 3], &one).unwrap();
    assert_eq!(
        v1.sample([0.9, 0.1, 0.5]),
        [f64::from(0.3f32), f64::from(0.6f32)]
    );
}

#[test]
fn missing_the_box_gives_background_and_bad_inputs_are_errors() {
    let feats = vec![[0.5f32, 0.5f32]; 8];
    let vol = FeatureVolume::new([2, 2, 2], [1.0; 3], &feats).unwrap();
    let etfs = [etf([0.5, 0.5], [0.01, 0.0, 0.01], [1.0, 0.0, 0.0], 3.0)];
    let mut cam = Camera::default_for_box(vol.extent(), 4, 4);
    cam.focal_point = [1.0, 1.0, -100.0]; // looking away from the box
    let cam = cam.validated("test").unwrap();
    let bg = [0.25, 0.5, 0.75, 1.0];
    let img = render(
        &vol,
        &etfs,
        &cam,
        &CpuParams {
            background: bg,
            ..CpuParams::default()
        },
    )
    .unwrap();
    assert!(img.rgba.iter().all(|p| *p == [0.25, 0.5, 0.75, 1.0]));
    // A transparent background leaves alpha = 1 − T.
    let cam = Camera::default_for_box(vol.extent(), 4, 4);
    let img = render(
        &vol,
        &etfs,
        &cam,
        &CpuParams {
            background: [0.0; 4],
            ..CpuParams::default()
        },
    )
    .unwrap();
    let centre = img.get(2, 2);
    assert!(centre[3] > 0.5 && centre[3] < 1.0 && (centre[0] - centre[3]).abs() < 1e-6);

    let bad = |p: CpuParams, field: &str| {
        let e = render(&vol, &etfs, &cam, &p).unwrap_err().to_string();
        assert!(e.contains(field), "{e}");
    };
    bad(
        CpuParams {
            step: 0.0,
            ..CpuParams::default()
        },
        "step",
    );
    bad(
        CpuParams {
            step: f64::NAN,
            ..CpuParams::default()
        },
        "step",
    );
    bad(
        CpuParams {
            termination: 1.0,
            ..CpuParams::default()
        },
        "termination",
    );
    bad(
        CpuParams {
            background: [0.0, 0.0, f64::NAN, 1.0],
            ..CpuParams::default()
        },
        "background",
    );
    let e = render_reference(
        &vol,
        &etfs,
        &cam,
        &ReferenceParams {
            max_substep: 0.0,
            ..ReferenceParams::default()
        },
    )
    .unwrap_err();
    assert!(e.to_string().contains("max_substep"));
    assert!(FeatureVolume::new([2, 2, 2], [1.0; 3], &feats[..7])
        .unwrap_err()
        .to_string()
        .contains("7 feature vectors"));
    assert!(FeatureVolume::new([2, 2, 0], [1.0; 3], &[]).is_err());
    assert!(FeatureVolume::new([2, 2, 2], [1.0, 0.0, 1.0], &feats)
        .unwrap_err()
        .to_string()
        .contains("spacing"));
    let nan = vec![[f32::NAN, 0.0]; 8];
    assert!(FeatureVolume::new([2, 2, 2], [1.0; 3], &nan)
        .unwrap_err()
        .to_string()
        .contains("feature 0"));
}

#[test]
fn invisible_etfs_do_not_render() {
    let feats = vec![[0.5f32, 0.5f32]; 8];
    let vol = FeatureVolume::new([2, 2, 2], [1.0; 3], &feats).unwrap();
    let mut e = etf([0.5, 0.5], [0.01, 0.0, 0.01], [1.0, 0.0, 0.0], 3.0);
    e.visible = false;
    let cam = Camera::default_for_box(vol.extent(), 4, 4);
    for integration in [Integration::Analytic, Integration::Numeric] {
        let img = render(
            &vol,
            &[e.clone()],
            &cam,
            &CpuParams {
                integration,
                ..CpuParams::default()
            },
        )
        .unwrap();
        assert!(img.rgba.iter().all(|p| *p == [0.0, 0.0, 0.0, 1.0]));
    }
}
